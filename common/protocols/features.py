"""A recognizer's features of a batch of crops (labeler -> recognizer): `FeatureRequest` -> `FeatureReply`.

Key ``keys.features(instance)`` (``*``: any recognizer; the first good reply wins). The reply's ``error``
(not ``ok``/``detail``: FeatureReply predates the other protocols) says why a request was refused.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.bus import Bus, Request
from common.codec import Codec
from common.messages import FeatureReply, FeatureRequest
from common.protocols.base import ProtocolError, Refused, handler

Features = tuple[np.ndarray, str, tuple[int, int]]  # (B, d) features, model version, block dims


class FeatureClient:
    def __init__(self, bus: Bus, instance: str = "*", timeout: float | None = None):
        self.bus, self.key, self.timeout = bus, bus.keys.features(instance), timeout

    def features(self, rgb: np.ndarray, depth: np.ndarray, depth_scale: float) -> Features:
        req = FeatureRequest(rgb_crops=rgb, depth_crops=depth, depth_scale=depth_scale)
        replies = self.bus.request(self.key, req, FeatureReply, self.timeout)
        errors = []
        for r in replies:
            if r.error:
                errors.append(r.error)
            elif r.features.shape[0] != len(rgb):
                errors.append(f"{len(r.features)} features for {len(rgb)} crops")
            else:
                return np.asarray(r.features), r.model_version, (int(r.block_dims[0]), int(r.block_dims[1]))
        if not replies:
            raise ProtocolError(f"{self.key}: no recognizer answered the feature request (is one running?)")
        # a recognizer answered and refused these crops: the request, not the network, is at fault
        raise Refused(f"{self.key}: feature request failed: {'; '.join(errors)}")

    __call__ = features  # a FeatureFn (services/labeler/features.py)


def server(
    codec: Codec,
    fn: Callable[[FeatureRequest], FeatureReply],
    model_version: Callable[[], str],
    errors: tuple[type[BaseException], ...] = (ValueError,),
    on_refused: Callable[[str], None] | None = None,
) -> Callable[[Request], FeatureReply]:
    """The Bus.serve handler for ``keys.features(instance)``; refusals carry the serving model's version."""

    def refuse(detail: str) -> FeatureReply:
        empty = np.zeros((0, 0), np.float16)
        return FeatureReply(
            request_id="", model_version=model_version(), features=empty, block_dims=(0, 0), error=detail
        )

    return handler(codec, FeatureRequest, fn, refuse, errors, on_refused)
