"""What every part of the store shares: the error type and the names of the policies and label sources."""

from __future__ import annotations

from typing import Literal

Durability = Literal["full", "normal"]  # the fsync policy (see the package docstring)
LabelSource = Literal["manual", "gp", "import"]
SOURCES = ("manual", "gp", "import")


class LabelerError(ValueError):
    """Bad input to the labeler (unknown proposal id, unknown class, malformed file...): the text says which."""
