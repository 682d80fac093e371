"""Request parameters of the labeler, checked in one place whichever way they came.

The bus API (handlers.py: selector values) and the web page (web.py: query strings) both hand over text;
`int_param` / `float_param` / `need` read it with one error wording. `ListQuery` is what to list, built from
keywords (the core, `LocalLabeler`, `RemoteLabeler`, the CLI) or from text parameters, and checked when it
is made, so every path refuses the same bad value with the same text.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

from services.labeler.store import LabelerError

FILTERS = ("all", "unlabelled", "labelled", "manual", "gp", "uncertain")
ORDERS = ("ingest", "suggest")
DEFAULT_LIMIT = 100


def _number(p: Mapping[str, str], name: str, default: Any, cast: Callable[[str], Any], what: str) -> Any:
    if p.get(name) in (None, ""):
        return default
    try:
        return cast(p[name])
    except ValueError:
        raise LabelerError(f"{name}: expected {what}, got {p[name]!r}") from None


def int_param(p: Mapping[str, str], name: str, default: int | None = None) -> int | None:
    """``p[name]`` as an integer; absent or empty: `default`."""
    return _number(p, name, default, int, "an integer")


def float_param(p: Mapping[str, str], name: str, default: float | None = None) -> float | None:
    """``p[name]`` as a number; absent or empty: `default`."""
    return _number(p, name, default, float, "a number")


def need(p: Mapping[str, str], *names: str) -> list[str]:
    """The values of required parameters, in order; the first missing one is refused by name."""
    missing = [n for n in names if not p.get(n)]
    if missing:
        raise LabelerError(f"{missing[0]}: missing parameter")
    return [p[n] for n in names]


@dataclass(frozen=True)
class ListQuery:
    """Which proposal summaries to list (see `Labeler.list_items`); an empty video or label means any.

    filter: all | unlabelled (no label at all) | labelled | manual (manual/import) | gp | uncertain (the last
    propagation left it unassigned, or more than one category passed tau). label: current label class.
    order: ingest | suggest (most informative first, see `Labeler.suggest`)."""

    video: str | None = None
    filter: str = "all"
    label: str | None = None
    order: str = "ingest"
    offset: int = 0
    limit: int = DEFAULT_LIMIT

    def __post_init__(self) -> None:
        object.__setattr__(self, "video", self.video or None)
        object.__setattr__(self, "label", self.label or None)
        if self.filter not in FILTERS:
            raise LabelerError(f"filter: expected one of {', '.join(FILTERS)}, got {self.filter!r}")
        if self.order not in ORDERS:
            raise LabelerError(f"order: expected 'ingest' or 'suggest', got {self.order!r}")
        if self.limit < 1 or self.offset < 0:
            raise LabelerError(
                f"limit/offset: need limit >= 1 and offset >= 0, got {self.limit}/{self.offset}"
            )

    @classmethod
    def from_params(cls, p: Mapping[str, str], limit: int = DEFAULT_LIMIT) -> ListQuery:
        """From text parameters (a bus selector, a query string); `limit` is the default page size."""
        return cls(
            p.get("video"),
            p.get("filter", "all"),
            p.get("label"),
            p.get("order", "ingest"),
            int_param(p, "offset", 0),  # type: ignore[arg-type]
            int_param(p, "limit", limit),  # type: ignore[arg-type]
        )

    def params(self) -> dict[str, str | int | None]:
        """The fields as request parameters (None ones are left out of a selector)."""
        return asdict(self)
