"""Gaussian-process classification with Expectation Propagation (GPML algorithms 3.5/3.6), batched in torch."""

from .ep import EPError, EPState, run_ep
from .kernels import RBF, ProductRBF
from .likelihoods import Probit
from .model import BinaryGPC, GPCConfig, OneVsRestGPC

__all__ = [
    "RBF",
    "BinaryGPC",
    "EPError",
    "EPState",
    "GPCConfig",
    "OneVsRestGPC",
    "Probit",
    "ProductRBF",
    "run_ep",
]
