"""The trainer node: claims jobs from the labeler's queue, trains, registers, announces, serves the registry.

Protocols (all over `Bus.request`, so they work across machines with no shared file system):

Job queue (served by the labeler on ``keys.job_queue(verb)``; parameters in the selector, ``key?a=1;b=x`` with
URL-quoted values; reply: one `Ack`, ``data["job"]`` a TrainJob dict) -- services/labeler/node.py's table:
    claim       ``trainer, lease_s`` -> job (None, or ``ok=False``, when nothing is queued). A job whose lease
                ran out (trainer killed, network gone) is queued again and can be claimed by anyone.
    heartbeat   ``job, trainer, lease_s``; ``ok=False`` when the lease was lost (the trainer then drops the
                job at the next iteration: someone else owns it now).
    complete    ``job, trainer, model`` (the registry version).
    fail        ``job, trainer, error, requeue``.

Crops (served by the labeler on ``keys.labeler_api("crops")``), paged: ``job, offset, limit`` -> ``{total,
    offset, next_offset (None at the end), items: [{proposal_id, depth_scale, rgb (S,S,3) uint8, depth (S,S)
    uint16, ...}]}``.

Registry (served here): ``keys.model_fetch(version)`` with params ``op=describe`` -> `Ack` whose data is
    {"record", "chunk_bytes", "num_chunks"}; ``op=chunk;index=i`` -> the raw bytes of chunk i. `fetch_model`
    is the client: it checks the size and sha256 of what it assembled. ``keys.model_registry_api(verb)``:
    list | show (``version=``) | promote (``version=``) | rollback (``version=`` optional); promote and
    rollback publish a `ModelAnnouncement` the recognizers hot-swap to.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import numpy as np
from pydantic import Field

from common.bus import Bus, BusError, Delivery, Request
from common.config import ServiceConfig
from common.dataflow import Output, Queries, Serves
from common.keys import Keys
from common.messages import Ack, ModelAnnouncement, TrainJob, TrainProgress
from common.service import Service
from services.trainer.registry import DEFAULT_CHUNK_BYTES, ModelRecord, ModelRegistry, RegistryError


class TrainerConfig(ServiceConfig):
    registry_dir: Path = Field(Path("runs/trainer/registry"), description="durable model registry")
    work_dir: Path = Field(Path("runs/trainer/work"), description="per-job checkpoints (resume after a kill)")
    lease_s: float = Field(60.0, gt=0, description="job lease; a silent trainer loses its job after this")
    heartbeat_s: float = Field(10.0, gt=0, description="lease renewal period (well under lease_s)")
    poll_s: float = Field(2.0, gt=0, description="wait between claims when the queue is empty")
    crop_batch: int = Field(64, ge=1, le=512, description="proposals per crop query (page) to the labeler")
    chunk_bytes: int = Field(DEFAULT_CHUNK_BYTES, ge=1024, description="registry fetch chunk size")
    auto_deploy: bool = Field(True, description="promote each trained model and announce action=deploy")
    serve_registry: bool = True
    progress_interval_s: float = Field(1.0, gt=0, description="TrainProgress message period")
    progress_bar: bool = True
    rgb_init: str = Field("auto", pattern="^(auto|imagenet|synthetic|random)$", description="see core.py")
    device: str = Field("auto", description="auto (cuda when available) | cpu | cuda | cuda:N")
    imagenet_vgg16_path: Path | None = None
    rgb_pretrained: Path | None = None
    depth_pretrained: Path | None = None
    iterations_scale: float = Field(1.0, gt=0)
    torch_threads: int = Field(0, ge=0, description="0: torch's default")
    seed: int = 0


# ------------------------------------------------------------------------------------------------ clients


def selector(key: str, **kw: Any) -> str:
    """``key?k=v;...`` with URL-quoted values (the labeler's parameter convention)."""
    parts = [f"{k}={quote(str(v), safe='')}" for k, v in kw.items() if v is not None]
    return key + ("?" + ";".join(parts) if parts else "")


def _params(req: Request) -> dict[str, str]:
    return {k: unquote(v) for k, v in req.params.items()}


class JobQueueClient:
    """The trainer's side of the labeler's durable job queue."""

    def __init__(self, bus: Bus, trainer_id: str, timeout: float | None = None):
        self.bus, self.keys, self.trainer_id, self.timeout = bus, bus.keys, trainer_id, timeout

    def _ack(self, verb: str, **params: Any) -> Ack:
        return self.bus.request_one(selector(self.keys.job_queue(verb), **params), None, Ack, self.timeout)

    def claim(self, lease_s: float) -> TrainJob | None:
        ack = self._ack("claim", trainer=self.trainer_id, lease_s=lease_s)
        if not ack.ok or not ack.data.get("job"):
            return None
        return TrainJob.model_validate(ack.data["job"])

    def heartbeat(self, job_id: str, lease_s: float) -> bool:
        return self._ack("heartbeat", job=job_id, trainer=self.trainer_id, lease_s=lease_s).ok

    def complete(self, job: TrainJob, version: str) -> bool:
        return self._ack("complete", job=job.job_id, trainer=self.trainer_id, model=version).ok

    def fail(self, job: TrainJob, error: str, requeue: bool = False) -> bool:
        return self._ack(
            "fail", job=job.job_id, trainer=self.trainer_id, error=error[:1000], requeue=int(requeue)
        ).ok


class JobQueueServer:
    """Serves the queue protocol above for any queue with the labeler's `JobQueue` methods (claim / heartbeat /
    complete / fail, raising ValueError when the trainer lost the job): tests, and single-process setups."""

    def __init__(self, bus: Bus, queue: Any):
        self.bus, self.queue = bus, queue
        self._stop = bus.serve(bus.keys.job_queue("*"), self.handle)

    def handle(self, req: Request) -> Ack:
        verb = req.key.rsplit("/", 1)[-1]
        p = _params(req)
        lease = float(p["lease_s"]) if p.get("lease_s") else None
        try:
            if verb == "claim":
                job = self.queue.claim(p.get("trainer", ""), lease)
            elif verb == "heartbeat":
                job = self.queue.heartbeat(p.get("job", ""), p.get("trainer", ""), lease)
            elif verb == "complete":
                job = self.queue.complete(p.get("job", ""), p.get("trainer", ""), p.get("model", ""))
            elif verb == "fail":
                job = self.queue.fail(
                    p.get("job", ""),
                    p.get("trainer", ""),
                    p.get("error", ""),
                    bool(int(p.get("requeue") or 0)),
                )
            else:
                return Ack(ok=False, detail=f"verb: {verb!r} is not claim, heartbeat, complete or fail")
        except ValueError as e:
            return Ack(ok=False, detail=str(e))
        return Ack(ok=True, data={"job": None if job is None else job.model_dump(mode="json")})

    def close(self) -> None:
        self._stop()


class CropServer:
    """Serves the labeler's paged crop protocol from `job_samples(job_id) -> [proposal ids]` and
    `get(proposal_ids) -> {id: (rgb, depth, depth_scale)}` (tests, single-process setups)."""

    def __init__(self, bus: Bus, job_samples: Any, get: Any):
        self.job_samples, self.get = job_samples, get
        self._stop = bus.serve(bus.keys.labeler_api("crops"), self.handle)

    def handle(self, req: Request) -> Ack:
        p = _params(req)
        ids = list(self.job_samples(p.get("job", "")))
        offset, limit = int(p.get("offset") or 0), int(p.get("limit") or 64)
        page = ids[offset : offset + limit]
        found = self.get(page)
        if any(i not in found for i in page):
            return Ack(
                ok=False, detail=f"crops: unknown proposal(s) {[i for i in page if i not in found][:3]}"
            )
        items = [
            {"proposal_id": i, "rgb": found[i][0], "depth": found[i][1], "depth_scale": found[i][2]}
            for i in page
        ]
        nxt = offset + len(page) if offset + len(page) < len(ids) else None
        return Ack(ok=True, data={"total": len(ids), "offset": offset, "next_offset": nxt, "items": items})

    def close(self) -> None:
        self._stop()


def fetch_crops(
    bus: Bus, job_id: str, page: int = 64, timeout: float | None = None, progress: Any = None
) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """{proposal_id: (rgb_crop, depth_crop, depth_scale)} of a job's samples from the labeler, page by page."""
    out: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
    key = bus.keys.labeler_api("crops")
    offset: int | None = 0
    while offset is not None:
        ack = bus.request_one(selector(key, job=job_id, offset=offset, limit=page), None, Ack, timeout)
        if not ack.ok:
            raise BusError(f"{key}: the labeler refused the crop request: {ack.detail}")
        for c in ack.data.get("items", []):
            out[str(c["proposal_id"])] = (
                np.asarray(c["rgb"]),
                np.asarray(c["depth"]),
                float(c["depth_scale"]),
            )
        nxt = ack.data.get("next_offset")
        offset = None if nxt is None else int(nxt)
        if progress is not None:
            progress(len(out), int(ack.data.get("total", len(out))))
    return out


def fetch_model(bus: Bus, fetch_key: str, dest: str | Path, timeout: float | None = None) -> dict[str, Any]:
    """Download a registered model over the bus into `dest`; checks size and sha256. Returns the record."""
    desc = bus.request_one(fetch_key + "?op=describe", None, Ack, timeout)
    if not desc.ok:
        raise BusError(f"{fetch_key}: {desc.detail}")
    rec, n = desc.data["record"], int(desc.data["num_chunks"])
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + f".part{os.getpid()}")
    h = hashlib.sha256()
    size = 0
    with open(tmp, "wb") as f:
        for i in range(n):
            replies = bus.request_raw(f"{fetch_key}?op=chunk;index={i}", None, timeout)
            if not replies:
                raise BusError(f"{fetch_key}: no reply for chunk {i}/{n}")
            _key, data, err = replies[0]
            if err or data is None:
                raise BusError(f"{fetch_key}: chunk {i}: {err}")
            h.update(data)
            size += len(data)
            f.write(data)
    if size != rec["size_bytes"] or h.hexdigest() != rec["sha256"]:
        tmp.unlink(missing_ok=True)
        raise BusError(
            f"{fetch_key}: fetched {size} bytes with sha256 {h.hexdigest()[:12]}, expected "
            f"{rec['size_bytes']} / {rec['sha256'][:12]}"
        )
    os.replace(tmp, dest)
    return rec


def announcement(rec: ModelRecord, keys: Keys, action: str = "deploy") -> ModelAnnouncement:
    return ModelAnnouncement(
        version=rec.version,
        action=action,
        arch=rec.arch,
        classes=rec.classes,
        created=rec.created,
        parent=rec.parent,
        job_id=rec.job_id,
        sha256=rec.sha256,
        size_bytes=rec.size_bytes,
        fetch_key=keys.model_fetch(rec.version),
        metrics={k: float(v) for k, v in rec.metrics.items()},
        rgb_init=rec.rgb_init,
    )


# --------------------------------------------------------------------------------------------- the node


class RegistryServer:
    """Serves a registry's weights (chunked) and its list/show/promote/rollback API on the bus."""

    def __init__(
        self, bus: Bus, registry: ModelRegistry, chunk_bytes: int = DEFAULT_CHUNK_BYTES, announce=None
    ):
        self.bus, self.registry, self.chunk_bytes = bus, registry, chunk_bytes
        self.announce = announce or bus.publisher(bus.keys.model_announce(), ModelAnnouncement)
        self._stops = [
            bus.serve(bus.keys.model_fetch("*"), self.on_fetch),
            bus.serve(bus.keys.model_registry_api("*"), self.on_api),
        ]

    def on_fetch(self, req: Request) -> Any:
        version = req.key.rsplit("/", 1)[-1]
        op = req.params.get("op", "describe")
        try:
            if op == "describe":
                return Ack(ok=True, data=self.registry.describe(version, self.chunk_bytes))
            if op == "chunk":
                return self.registry.read_chunk(version, int(req.params.get("index", "-1")), self.chunk_bytes)
        except RegistryError as e:
            return Ack(ok=False, detail=str(e))
        return Ack(ok=False, detail=f"op: {op!r} is not describe or chunk")

    def on_api(self, req: Request) -> Ack:
        verb = req.key.rsplit("/", 1)[-1]
        v = req.params.get("version") or None
        try:
            if verb == "list":
                return Ack(
                    ok=True,
                    data={
                        "models": [asdict(r) for r in self.registry.list()],
                        "deployed": self.registry.deployed(),
                    },
                )
            if verb == "show":
                return Ack(ok=True, data={"record": asdict(self.registry.show(v or "latest"))})
            if verb in ("promote", "rollback"):
                rec = self.registry.promote(v or "latest") if verb == "promote" else self.registry.rollback(v)
                self.announce.put(
                    announcement(rec, self.bus.keys, "deploy" if verb == "promote" else "rollback")
                )
                return Ack(ok=True, data={"record": asdict(rec)})
        except RegistryError as e:
            return Ack(ok=False, detail=str(e))
        return Ack(ok=False, detail=f"verb: {verb!r} is not list, show, promote or rollback")

    def close(self) -> None:
        for s in self._stops:
            s()


class TrainerNode(Service):
    name = "trainer"
    config_class = TrainerConfig
    ports = (
        Queries("job_queue", None, Ack, verb=("claim", "heartbeat", "complete", "fail")),
        Queries("labeler_api", None, Ack, verb=("crops",), doc="a job's crops, page by page"),
        Output("train_progress", TrainProgress, Delivery.RELIABLE, doc="per job"),
        Output("model_announce", ModelAnnouncement, Delivery.RELIABLE, doc="deploy / registered / rollback"),
        Serves("model_fetch", None, (Ack, bytes), doc="?op=describe | op=chunk;index=i (serve_registry)"),
        Serves("model_registry_api", None, Ack, verb=("list", "show", "promote", "rollback")),
    )

    def __init__(self, bus: Bus, config: TrainerConfig):
        super().__init__(bus, config)
        self.config: TrainerConfig = config

    def setup(self) -> None:
        import torch

        from services.trainer.core import TrainerCore, TrainerSettings

        if self.config.torch_threads:
            torch.set_num_threads(self.config.torch_threads)
        self.registry = ModelRegistry(self.config.registry_dir)
        settings = TrainerSettings(
            work_dir=self.config.work_dir,
            rgb_init=self.config.rgb_init,
            imagenet_vgg16_path=self.config.imagenet_vgg16_path,
            rgb_pretrained=self.config.rgb_pretrained,
            depth_pretrained=self.config.depth_pretrained,
            iterations_scale=self.config.iterations_scale,
            device=self.config.device,
        )
        self.core = TrainerCore(self.registry, settings)
        self.queue = JobQueueClient(self.bus, self.instance)
        self.announce = self.output(self.keys.model_announce(), ModelAnnouncement)
        self.server = (
            RegistryServer(self.bus, self.registry, self.config.chunk_bytes, self.announce)
            if self.config.serve_registry
            else None
        )
        self.current_job: str | None = None
        self.lost_lease = threading.Event()

    def teardown(self) -> None:
        if self.server is not None:
            self.server.close()

    # --- one job ----------------------------------------------------------------------------------
    def _heartbeat(self, job: TrainJob, done: threading.Event) -> None:
        while not done.wait(self.config.heartbeat_s):
            try:
                if not self.queue.heartbeat(job.job_id, self.config.lease_s):
                    self.log.warning("job %s: lease lost; stopping it", job.job_id)
                    self.lost_lease.set()
                    return
            except BusError as e:  # the labeler may be restarting; the lease covers short gaps
                self.log.warning("job %s: heartbeat failed: %s", job.job_id, e)

    def run_job(self, job: TrainJob) -> str | None:
        """Train one claimed job to completion; returns the registered version (None when stopped)."""
        from services.trainer.core import JobCancelled

        self.current_job = job.job_id
        self.lost_lease.clear()
        done = threading.Event()
        hb = threading.Thread(target=self._heartbeat, args=(job, done), name="trainer-heartbeat", daemon=True)
        hb.start()
        prog = self.bus.publisher(self.keys.train_progress(job.job_id), TrainProgress)
        bar = _Bar(self.config.progress_bar)
        last = [0.0]

        def progress(stage: str, it: int, total: int, loss: float) -> None:
            bar.update(stage, it, total, loss)
            now = time.time()
            if now - last[0] >= self.config.progress_interval_s or it == total:
                last[0] = now
                prog.put(
                    TrainProgress(
                        job_id=job.job_id, trainer=self.instance, stage=stage, step=it, total=total, loss=loss
                    )
                )

        try:
            prog.put(
                TrainProgress(
                    job_id=job.job_id,
                    trainer=self.instance,
                    stage="fetch",
                    step=0,
                    total=len(job.samples),
                    message="fetching crops",
                )
            )
            crops = fetch_crops(
                self.bus,
                job.job_id,
                self.config.crop_batch,
                progress=lambda i, n: bar.update("fetch", i, n, float("nan")),
            )
            res = self.core.run_job(
                job,
                crops,
                progress,
                lambda: self.lost_lease.is_set() or not self.running,
                seed=self.config.seed,
            )
            rec = res.record
            if self.config.auto_deploy:
                rec = self.registry.promote(rec.version)
            self.announce.put(
                announcement(rec, self.keys, "deploy" if self.config.auto_deploy else "registered")
            )
            prog.put(
                TrainProgress(
                    job_id=job.job_id,
                    trainer=self.instance,
                    stage="done",
                    step=1,
                    total=1,
                    message=f"registered {rec.version}",
                )
            )
            self.queue.complete(job, rec.version)
            self.count("jobs_done")
            return rec.version
        except JobCancelled as e:
            self.log.info("%s", e)
            return None
        except Exception as e:
            self.record_error(f"job {job.job_id}: {type(e).__name__}: {e}")
            self.log.exception("job %s failed", job.job_id)
            try:
                self.queue.fail(job, f"{type(e).__name__}: {e}")
            except BusError:
                pass
            self.count("jobs_failed")
            return None
        finally:
            done.set()
            bar.close()
            self.current_job = None

    def loop(self) -> None:
        while self.running:
            try:
                job = self.queue.claim(self.config.lease_s)
            except BusError as e:
                self.log.debug("claim: %s", e)
                job = None
            if job is None:
                self.stop_event.wait(self.config.poll_s)
                continue
            self.log.info("claimed job %s (%d samples, preset %s)", job.job_id, len(job.samples), job.preset)
            self.run_job(job)


class _Bar:
    """A rich progress bar per stage when attached to a terminal; silent otherwise."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and os.isatty(2)
        self.progress = None
        self.tasks: dict[str, Any] = {}
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("loss {task.fields[loss]:.3f}"),
                TimeRemainingColumn(),
            )
            self.progress.start()

    def update(self, stage: str, it: int, total: int, loss: float) -> None:
        if self.progress is None:
            return
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(stage, total=total, loss=float("nan"))
        self.progress.update(self.tasks[stage], completed=it, loss=loss)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
