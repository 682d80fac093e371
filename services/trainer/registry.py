"""The model registry: versioned, immutable model artifacts with metadata, durable on the trainer's disk.

Layout::

    <root>/registry.json              {"format", "deployed", "stack": [deploys], "history": [{version, action, stamp}]}
    <root>/models/<version>/model.pt  the checkpoint file, read-only once written
    <root>/models/<version>/meta.json ModelRecord as JSON, read-only, with its ed25519 signature
    <root>/signing.key, signing.pub   the registry's signing key pair when no other key is given (0600)

Versions are ``v0001``, ``v0002``... allocated under an exclusive file lock, so two trainers on one machine
never collide. A version directory is written under a temporary name and renamed into place, so a crash never
leaves a half-registered model; files are made read-only and their sha256 recorded (``verify`` rechecks it).
``promote`` sets the deployed version; ``rollback`` returns to the version deployed before it. Other machines
fetch weights through the node's queryable in chunks (`describe` / `read_chunk` are the transport-free part).

Every artifact is signed (common/signing.py): ``register`` stores the signature of the model statement
(version, sha256, size, arch, classes) and the signer's public key in meta.json; a version registered before
signing existed is signed when it is read (ed25519 signatures are deterministic, so this is the same
signature every time). Recognizers and labelers trust the public key, never the announcement's word.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.signing import ModelSigner

FORMAT = "weaksight-registry/1"
MODEL_FILE = "model.pt"
META_FILE = "meta.json"
DEFAULT_CHUNK_BYTES = 4 * 1024 * 1024  # a ~0.5 GB paper net is ~130 replies; each fits Zenoh's SHM pool
_VERSION = re.compile(r"^v(\d{4,})$")
ALIASES = ("deployed", "latest")


class RegistryError(ValueError):
    """Unknown version, bad metadata, a corrupted artifact; the text names the version or field."""


@dataclass
class ModelRecord:
    version: str
    arch: str
    classes: list[str]
    created: float = field(default_factory=time.time)
    job_id: str | None = None
    snapshot_id: str = ""
    parent: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    rgb_init: str = ""
    sha256: str = ""
    size_bytes: int = 0
    file: str = MODEL_FILE
    extra: dict[str, Any] = field(default_factory=dict)
    signature: str = ""
    signer: str = ""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelRecord:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


SIGNING_KEY = "signing.key"


class ModelRegistry:
    def __init__(self, root: str | Path, signing_key: str | Path | None = None):
        """`signing_key`: the ed25519 private key that signs artifacts (created with its .pub when missing);
        default ``<root>/signing.key``."""
        self.root = Path(root)
        self.models = self.root / "models"
        self.models.mkdir(parents=True, exist_ok=True)
        self.signing_key = Path(signing_key) if signing_key else self.root / SIGNING_KEY
        self.signer = ModelSigner.load_or_create(self.signing_key)
        self._index = self.root / "registry.json"
        if not self._index.exists():
            with self._locked():
                if not self._index.exists():
                    _write_json_atomic(
                        self._index, {"format": FORMAT, "deployed": None, "stack": [], "history": []}
                    )

    # --- locking and index ----------------------------------------------------------------------------
    @contextmanager
    def _locked(self) -> Iterator[None]:
        with open(self.root / ".lock", "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _read_index(self) -> dict[str, Any]:
        idx = json.loads(self._index.read_text())
        if idx.get("format") != FORMAT:
            raise RegistryError(f"registry.json format: {idx.get('format')!r} is not {FORMAT!r}")
        return idx

    def versions(self) -> list[str]:
        out = [p.name for p in self.models.iterdir() if _VERSION.match(p.name) and (p / META_FILE).exists()]
        return sorted(out, key=lambda v: int(v[1:]))

    # --- write ----------------------------------------------------------------------------------------
    def register(self, model_file: str | Path, record: ModelRecord | dict[str, Any]) -> ModelRecord:
        """Copy `model_file` in as a new immutable version; `record.version/sha256/size` are filled in."""
        src = Path(model_file)
        if not src.is_file():
            raise RegistryError(f"model_file: {str(src)!r} is not a file")
        rec = ModelRecord.from_dict(record) if isinstance(record, dict) else record
        if not rec.classes:
            raise RegistryError("record.classes: empty; a model must name its classes")
        if rec.arch not in ("paper", "lite"):
            raise RegistryError(f"record.arch: {rec.arch!r} is not 'paper' or 'lite'")
        with self._locked():
            existing = self.versions()
            n = int(existing[-1][1:]) + 1 if existing else 1
            version = f"v{n:04d}"
            tmp = self.models / f".{version}.tmp{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            dst = tmp / MODEL_FILE
            shutil.copyfile(src, dst)
            with open(dst, "rb+") as f:
                os.fsync(f.fileno())
            rec.version = version
            rec.sha256 = sha256_file(dst)
            rec.size_bytes = dst.stat().st_size
            rec.file = MODEL_FILE
            if rec.parent is None:
                rec.parent = self._read_index().get("deployed")
            rec.signature, rec.signer = self.signer.sign_model(rec)
            _write_json_atomic(tmp / META_FILE, asdict(rec))
            for p in (dst, tmp / META_FILE):
                os.chmod(p, 0o444)
            os.rename(tmp, self.models / version)
            idx = self._read_index()
            idx["history"].append({"version": version, "action": "registered", "stamp": time.time()})
            _write_json_atomic(self._index, idx)
        return rec

    def promote(self, version: str) -> ModelRecord:
        rec = self.show(version)
        with self._locked():
            idx = self._read_index()
            idx["deployed"] = rec.version
            idx.setdefault("stack", []).append(rec.version)
            idx["history"].append({"version": rec.version, "action": "deploy", "stamp": time.time()})
            _write_json_atomic(self._index, idx)
        return rec

    def rollback(self, to: str | None = None) -> ModelRecord:
        """Deploy `to`, or pop the current deployment and return to the one deployed before it."""
        with self._locked():
            idx = self._read_index()
            stack = idx.setdefault("stack", [])
            if to is None:
                if len(stack) < 2:
                    raise RegistryError(f"rollback: no version was deployed before {idx.get('deployed')!r}")
                stack.pop()
                rec = self.show(stack[-1])
            else:
                rec = self.show(to)
                stack.append(rec.version)
            idx["deployed"] = rec.version
            idx["history"].append({"version": rec.version, "action": "rollback", "stamp": time.time()})
            _write_json_atomic(self._index, idx)
        return rec

    # --- read -----------------------------------------------------------------------------------------
    def resolve(self, version: str) -> str:
        if version == "deployed":
            v = self._read_index().get("deployed")
            if v is None:
                raise RegistryError("version 'deployed': no version has been promoted yet")
            return v
        if version == "latest":
            vs = self.versions()
            if not vs:
                raise RegistryError("version 'latest': the registry is empty")
            return vs[-1]
        if not _VERSION.match(version) or not (self.models / version / META_FILE).exists():
            raise RegistryError(f"version: {version!r} is not in the registry at {self.root}")
        return version

    def show(self, version: str) -> ModelRecord:
        v = self.resolve(version)
        rec = ModelRecord.from_dict(json.loads((self.models / v / META_FILE).read_text()))
        if not rec.signature:  # registered before signing: sign what was recorded then
            rec.signature, rec.signer = self.signer.sign_model(rec)
        return rec

    def list(self) -> list[ModelRecord]:
        return [self.show(v) for v in self.versions()]

    def deployed(self) -> str | None:
        return self._read_index().get("deployed")

    def history(self) -> list[dict[str, Any]]:
        return list(self._read_index()["history"])

    def path(self, version: str) -> Path:
        return self.models / self.resolve(version) / MODEL_FILE

    def verify(self, version: str) -> bool:
        """The file is the one recorded, and the record's signature is this registry's key's."""
        from common.signing import ModelTrust, SignatureError

        rec = self.show(version)
        try:
            ModelTrust(trusted_keys=[self.signer.public]).verifier("").check(rec)
        except SignatureError:
            return False
        return sha256_file(self.path(rec.version)) == rec.sha256

    # --- chunked serving (transport-free; the node's queryable calls these) ------------------------------
    def describe(self, version: str, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> dict[str, Any]:
        rec = self.show(version)
        n_chunks = max(1, -(-rec.size_bytes // chunk_bytes))
        return {"record": asdict(rec), "chunk_bytes": chunk_bytes, "num_chunks": n_chunks}

    def read_chunk(self, version: str, index: int, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> bytes:
        rec = self.show(version)
        n_chunks = max(1, -(-rec.size_bytes // chunk_bytes))
        if not 0 <= index < n_chunks:
            raise RegistryError(f"chunk: index {index} is outside 0..{n_chunks - 1} for {rec.version}")
        with open(self.path(rec.version), "rb") as f:
            f.seek(index * chunk_bytes)
            return f.read(chunk_bytes)
