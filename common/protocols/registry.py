"""The trainer's model registry on the bus: list / show / promote / rollback, and chunked weights download.

* ``keys.model_registry_api("list")``: `RegistryList` -> `RegistryListing`;
  ``keys.model_registry_api("show" | "promote" | "rollback")``: `RegistryVersion` -> `RegistryRecord`
  (promote and rollback also publish a `ModelAnnouncement` that recognizers hot-swap to).
* ``keys.model_fetch(version)`` (the announcement's ``fetch_key``; ``version`` may be ``deployed`` or
  ``latest``): `WeightsChunkRequest(index)` -> `WeightsChunk`. Chunk 0 carries the record and resolves an
  alias: the client asks for the other chunks under the resolved version, so a deploy in the middle of a
  download cannot mix two files. The client checks the assembled size and sha256.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from common.bus import Bus, Request
from common.codec import Codec
from common.messages import (
    ModelInfo,
    RegistryList,
    RegistryListing,
    RegistryRecord,
    RegistryVersion,
    WeightsChunk,
    WeightsChunkRequest,
)
from common.protocols.base import ProtocolError, call, handler, refuse_with


class WeightsError(ProtocolError):
    """A download that does not add up: wrong size, wrong sha256, chunks of another file."""


class RegistryClient:
    def __init__(self, bus: Bus, timeout: float | None = None):
        self.bus, self.timeout = bus, timeout

    # --- the registry api ------------------------------------------------------------------------------
    def list(self) -> RegistryListing:
        return call(
            self.bus, self.bus.keys.model_registry_api("list"), RegistryList(), RegistryListing, self.timeout
        )

    def _version(self, verb: str, version: str) -> ModelInfo:
        key = self.bus.keys.model_registry_api(verb)
        rep = call(self.bus, key, RegistryVersion(version=version), RegistryRecord, self.timeout)
        if rep.record is None:
            raise ProtocolError(f"{key}: the reply carries no record")
        return rep.record

    def show(self, version: str = "latest") -> ModelInfo:
        return self._version("show", version)

    def promote(self, version: str = "latest") -> ModelInfo:
        return self._version("promote", version)

    def rollback(self, version: str = "") -> ModelInfo:
        return self._version("rollback", version)

    # --- weights ---------------------------------------------------------------------------------------
    def chunks(self, fetch_key: str) -> Iterator[WeightsChunk]:
        """Every chunk of the file at `fetch_key`, in order (the first one carries the record)."""
        if not fetch_key:
            raise ProtocolError("fetch_key: empty; the announcement does not say where the weights are")
        first = call(self.bus, fetch_key, WeightsChunkRequest(index=0), WeightsChunk, self.timeout)
        if first.num_chunks < 1:
            raise WeightsError(f"{fetch_key}: num_chunks={first.num_chunks} in the first chunk")
        yield first
        key = fetch_key.rsplit("/", 1)[0] + "/" + first.version if first.version else fetch_key
        for i in range(1, first.num_chunks):
            c = call(self.bus, key, WeightsChunkRequest(index=i), WeightsChunk, self.timeout)
            if c.index != i or c.sha256 != first.sha256:
                raise WeightsError(f"{key}: chunk {i}/{first.num_chunks} is chunk {c.index} of another file")
            yield c

    def _assemble(self, fetch_key: str, expected_sha256: str, write: Callable[[bytes], object]) -> ModelInfo:
        h, size, first = hashlib.sha256(), 0, None
        for c in self.chunks(fetch_key):
            first = first or c
            h.update(c.data)
            size += len(c.data)
            write(c.data)
        assert first is not None  # chunks() yields at least one or raises
        want = expected_sha256 or first.sha256
        if size != first.size_bytes:
            raise WeightsError(f"{fetch_key}: got {size} bytes, the registry says {first.size_bytes}")
        if want and h.hexdigest() != want:
            raise WeightsError(
                f"{fetch_key}: sha256 {h.hexdigest()[:12]}... does not match the expected {want[:12]}..."
            )
        # a server may leave the record out: what the chunks say is the record then
        info = dict(version=first.version, arch="", classes=[], sha256=first.sha256, size_bytes=size)
        return first.record or ModelInfo(**info)

    def fetch_bytes(self, fetch_key: str, expected_sha256: str = "") -> tuple[bytes, ModelInfo]:
        """The whole weights file in memory, size and sha256 checked (`expected_sha256`, else the registry's)."""
        parts: list[bytes] = []
        rec = self._assemble(fetch_key, expected_sha256, parts.append)
        return b"".join(parts), rec

    def fetch_file(self, fetch_key: str, dest: str | Path, expected_sha256: str = "") -> ModelInfo:
        """Stream the weights into `dest` (written whole or not at all); returns the registry's record."""
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + f".part{os.getpid()}")
        try:
            with open(tmp, "wb") as f:
                rec = self._assemble(fetch_key, expected_sha256, f.write)
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)
        return rec


def api_server(
    codec: Codec,
    list_fn: Callable[[RegistryList], RegistryListing],
    version_fns: dict[str, Callable[[RegistryVersion], ModelInfo]],
    errors: tuple[type[BaseException], ...] = (ValueError,),
) -> dict[str, Callable[[Request], object]]:
    """{verb: Bus.serve handler} for ``keys.model_registry_api(verb)``: list plus show/promote/rollback."""
    out: dict[str, Callable[[Request], object]] = {
        "list": handler(codec, RegistryList, list_fn, refuse_with(RegistryListing), errors)
    }
    for verb, fn in version_fns.items():
        out[verb] = handler(
            codec,
            RegistryVersion,
            lambda m, fn=fn: RegistryRecord(record=fn(m)),
            refuse_with(RegistryRecord),
            errors,
        )
    return out


def weights_server(
    codec: Codec,
    fn: Callable[[str, WeightsChunkRequest], WeightsChunk],
    errors: tuple[type[BaseException], ...] = (ValueError,),
) -> Callable[[Request], WeightsChunk]:
    """The Bus.serve handler for ``keys.model_fetch("*")``: ``fn(version from the key, request)``."""

    def handle(req: Request) -> WeightsChunk:
        version = req.key.rsplit("/", 1)[-1]
        return handler(
            codec, WeightsChunkRequest, lambda m: fn(version, m), refuse_with(WeightsChunk), errors
        )(req)

    return handle
