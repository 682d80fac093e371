"""`shared:NAME[#variant]`: one of the real samples in ../shared/data/ by folder name, read by its own layout."""

from __future__ import annotations

import os
from pathlib import Path

from services.bridge.readers.base import Reader, SourceError

KIND = "shared"


def shared_data_dir() -> Path:
    """The real samples: $WEAKSIGHT_SHARED_DATA, else ../shared/data beside the project root."""
    env = os.environ.get("WEAKSIGHT_SHARED_DATA")
    if env:
        return Path(env)
    root = Path(__file__).resolve().parents[3]
    return root.parent / "shared" / "data"


def from_spec(arg: str, variant: str = "") -> Reader:
    from services.bridge.readers import sniff_reader  # the sample's own layout decides the reader

    base = shared_data_dir()
    if not arg or not (base / arg).is_dir():
        known = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        raise SourceError(
            f"shared: {arg!r} is not a sample folder in {base}; known: {', '.join(known) or 'none'}"
        )
    return sniff_reader(base / arg, variant)
