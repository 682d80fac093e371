"""Stored crops, page by page (trainer, demo -> labeler): a job's samples, or given proposal ids.

Key ``keys.labeler_api("crops")``; request `CropPageRequest`, reply `CropPage` (``next_offset`` None after
the last page). A trainer pages through its job with ``job_id``; ``proposal_ids`` returns those proposals
with their current labels.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np

from common.bus import Bus, Request
from common.codec import Codec
from common.messages import CROP_PAGE, CropItem, CropPage, CropPageRequest
from common.protocols.base import call, handler, refuse_with

Progress = Callable[[int, int], None]  # (crops so far, total)


def iter_pages(
    page_fn: Callable[[CropPageRequest], CropPage],
    job_id: str = "",
    proposal_ids: Sequence[str] = (),
    page: int = CROP_PAGE,
) -> Iterator[CropPage]:
    """Every page of a crop request, through any page function (a client's, or a local labeler's)."""
    offset: int | None = 0
    while offset is not None:
        rep = page_fn(
            CropPageRequest(job_id=job_id, proposal_ids=list(proposal_ids), offset=offset, limit=page)
        )
        yield rep
        offset = rep.next_offset


class CropClient:
    def __init__(self, bus: Bus, timeout: float | None = None):
        self.bus, self.timeout = bus, timeout

    def page(self, req: CropPageRequest) -> CropPage:
        return call(self.bus, self.bus.keys.labeler_api("crops"), req, CropPage, self.timeout)

    def pages(
        self, job_id: str = "", proposal_ids: Sequence[str] = (), page: int = CROP_PAGE
    ) -> Iterator[CropPage]:
        return iter_pages(self.page, job_id, proposal_ids, page)

    def items(
        self, job_id: str = "", proposal_ids: Sequence[str] = (), page: int = CROP_PAGE
    ) -> Iterator[CropItem]:
        for rep in self.pages(job_id, proposal_ids, page):
            yield from rep.items

    def job_crops(
        self, job_id: str, page: int = CROP_PAGE, progress: Progress | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
        """{proposal_id: (rgb_crop, depth_crop, depth_scale)} of a job's samples (what the trainer trains on)."""
        out: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
        for rep in self.pages(job_id, (), page):
            for c in rep.items:
                out[c.proposal_id] = (np.asarray(c.rgb), np.asarray(c.depth), float(c.depth_scale))
            if progress is not None:
                progress(len(out), rep.total)
        return out


def server(
    codec: Codec,
    fn: Callable[[CropPageRequest], CropPage],
    errors: tuple[type[BaseException], ...] = (ValueError,),
    on_refused: Callable[[str], None] | None = None,
) -> Callable[[Request], CropPage]:
    """The Bus.serve handler for ``keys.labeler_api("crops")``."""
    return handler(codec, CropPageRequest, fn, refuse_with(CropPage), errors, on_refused)
