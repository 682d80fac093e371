"""`synthetic[:k=v,...]`: the synthetic world's table-top video (synth), e.g. `synthetic:frames=20,seed=3`;
a tiny built-in table-top when the synth package is not installed."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.dataset import Intrinsics
from services.bridge.readers.base import MM, RawFrame, Reader, SourceError, indices

KIND = "synthetic"


@dataclass
class SynthOptions:
    """`synthetic:k=v,...` options (names as synth.iter_video_frames, `objects` = num_objects)."""

    frames: int = 20
    seed: int = 0
    split: str = "train"
    objects: int = 6
    width: int = 960
    height: int = 540
    noise: bool = True
    categories: list[str] | None = None


def _parse_kv(text: str, what: str) -> dict[str, str]:
    out = {}
    for part in filter(None, text.split(",")):
        k, sep, v = part.partition("=")
        if not sep:
            raise SourceError(f"{what}: option {part!r} must look like key=value")
        out[k.strip()] = v.strip()
    return out


def parse_synth_options(text: str) -> SynthOptions:
    opts = SynthOptions()
    for k, v in _parse_kv(text, "synthetic").items():
        if k not in SynthOptions.__dataclass_fields__:
            raise SourceError(
                f"synthetic: unknown option {k!r}; known: {', '.join(SynthOptions.__dataclass_fields__)}"
            )
        try:
            if k == "categories":
                opts.categories = [c for c in v.split("+") if c]
            elif k == "split":
                opts.split = v
            elif k == "noise":
                opts.noise = v.lower() in ("1", "true", "yes", "on")
            else:
                setattr(opts, k, int(v))
        except ValueError:
            raise SourceError(f"synthetic: option {k}={v!r} is not an integer") from None
    return opts


class SyntheticReader(Reader):
    """The synthetic world's table-top video (synth), rendered lazily and cached for loops.

    Rendering a 540x960 frame costs ~0.3 s, so a replay faster than that only reaches full rate on later
    loops; the cache holds at most `frames` frames (~2.6 MB each)."""

    name = "synthetic"

    def __init__(self, options: SynthOptions | None = None):
        self.options = o = options or SynthOptions()
        self.depth_scale = MM
        try:
            from synth import iter_video_frames
        except ImportError:  # the synthetic-world package is optional at this layer
            self.intrinsics, self.fps, self._iter = _tabletop_fallback(o)
            self.video = f"tabletop-{o.seed}"
        else:
            try:
                K, manifest, it = iter_video_frames(
                    split=o.split,
                    categories=o.categories,
                    num_objects=o.objects,
                    num_frames=o.frames,
                    seed=o.seed,
                    width=o.width,
                    height=o.height,
                    noise=o.noise,
                )
            except ValueError as e:
                raise SourceError(f"synthetic: {e}") from None
            self.intrinsics, self.fps, self._iter = K, float(manifest.fps), it
            self.depth_scale = float(manifest.depth_scale)
            self.video = manifest.camera_id
        self._cache: list[RawFrame] = []

    def __len__(self) -> int:
        return self.options.frames

    def _get(self, i: int) -> RawFrame:
        while len(self._cache) <= i:
            vf = next(self._iter)
            self._cache.append(
                RawFrame(vf.index, vf.color, vf.depth, self.intrinsics, self.depth_scale, vf.pose, self.video)
            )
        return self._cache[i]

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for i in indices(self.options.frames, start, stop, stride):
            yield self._get(i)


def _tabletop_fallback(o: SynthOptions) -> tuple[Intrinsics, float, Iterator[Any]]:
    """A tiny built-in table-top (a tilted plane and a few boxes) for when synth is not installed."""
    from common.dataset import VideoFrame

    w, h = o.width, o.height
    f = 0.56 * w  # about the Kinect v2 colour camera's field of view
    K = Intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    rng = np.random.default_rng(o.seed)
    boxes = [
        (rng.uniform(0.15, 0.85) * w, rng.uniform(0.3, 0.8) * h, rng.uniform(0.05, 0.12) * w)
        for _ in range(4)
    ]
    colours = rng.integers(40, 230, size=(len(boxes), 3))

    def frames() -> Iterator[VideoFrame]:
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        for i in range(o.frames):
            shift = 4.0 * i  # the camera pans a little per frame
            table = 1.0 + 0.6 * (1.0 - v / h)  # a plane seen from above at an angle: far at the top
            depth = table.copy()
            color = np.dstack([160 + 20 * np.sin(u / 40.0), 130 + 0 * u, 100 + 0 * u]).astype(np.float32)
            for (bx, by, s), c in zip(boxes, colours, strict=True):
                m = (np.abs(u - bx - shift) < s / 2) & (np.abs(v - by) < s / 2)
                depth[m] -= 0.08
                color[m] = c
            if o.noise:
                depth += rng.normal(0, 0.002, depth.shape).astype(np.float32)
            yield VideoFrame(
                index=i, color=np.clip(color, 0, 255).astype(np.uint8), depth=(depth / MM).astype(np.uint16)
            )

    return K, 5.0, frames()


def from_spec(arg: str, variant: str = "") -> Reader:
    return SyntheticReader(parse_synth_options(arg))
