"""Probit likelihood p(y | f) = Phi(y f), y in {-1, +1}, with the EP moment matching of GPML eq. 3.58."""

from __future__ import annotations

import math

import torch

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class Probit:
    @staticmethod
    def log_cdf(z: torch.Tensor) -> torch.Tensor:
        return torch.special.log_ndtr(z)

    @staticmethod
    def pdf_over_cdf(z: torch.Tensor) -> torch.Tensor:
        """N(z) / Phi(z), computed in log space so it stays finite far into the left tail."""
        return torch.exp(-0.5 * z * z - _LOG_SQRT_2PI - torch.special.log_ndtr(z))

    def moments(
        self, y: torch.Tensor, mu_cav: torch.Tensor, var_cav: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Moments of Phi(y f) N(f | mu_cav, var_cav): log Z_hat, mean mu_hat and variance var_hat."""
        s = torch.sqrt(1.0 + var_cav)
        z = y * mu_cav / s
        r = self.pdf_over_cdf(z)
        mu_hat = mu_cav + y * var_cav * r / s
        var_hat = var_cav - var_cav * var_cav * r * (z + r) / (1.0 + var_cav)
        return self.log_cdf(z), mu_hat, var_hat

    @staticmethod
    def predict(mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """p(y = +1 | x) = Phi(mean / sqrt(1 + var)) for a Gaussian latent (GPML eq. 3.82)."""
        return torch.special.ndtr(mean / torch.sqrt(1.0 + var))
