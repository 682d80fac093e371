"""The trainer node: claims jobs from the labeler's queue, trains, registers, announces, serves the registry.

Protocols (typed, all over `Bus.request`, so they work across machines with no shared file system; both
sides live in common/protocols/, docs/PROTOCOL.md has the messages):

* job queue (served by the labeler): `common.protocols.jobs.JobQueueClient` claims a job, renews its lease
  every ``heartbeat_s`` and completes or fails it. A refused heartbeat means the lease was lost (someone
  else owns the job now): the trainer drops it at the next iteration.
* crops (served by the labeler): `common.protocols.crops.CropClient.job_crops` pages through the job's
  samples.
* registry (served here by `RegistryServer`): list / show / promote / rollback and the chunked weights
  download (`common.protocols.registry`); promote and rollback publish a `ModelAnnouncement` the
  recognizers hot-swap to.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.bus import Bus, BusError, Delivery
from common.config import ServiceConfig
from common.dataflow import Output, Queries, Serves
from common.keys import Keys
from common.messages import (
    CropPage,
    CropPageRequest,
    JobReply,
    ModelAnnouncement,
    ModelInfo,
    RegistryList,
    RegistryListing,
    RegistryRecord,
    RegistryVersion,
    TrainJob,
    TrainProgress,
    WeightsChunk,
    WeightsChunkRequest,
)
from common.protocols import registry as registry_protocol
from common.protocols.base import Refused
from common.protocols.crops import CropClient
from common.protocols.jobs import JobQueueClient
from common.service import Service
from services.trainer.registry import DEFAULT_CHUNK_BYTES, ModelRecord, ModelRegistry, RegistryError

if TYPE_CHECKING:
    from services.trainer.core import TrainerSettings


class TrainerCoreConfig(BaseModel):
    """The core's settings a deployment chooses (`TrainerSettings`, services/trainer/core.py), checked."""

    model_config = ConfigDict(extra="forbid")
    work_dir: Path = Field(Path("runs/trainer/work"), description="per-job checkpoints (resume after a kill)")
    rgb_init: Literal["auto", "imagenet", "synthetic", "random"] = Field("auto", description="see core.py")
    device: str = Field("auto", description="auto (cuda when available) | cpu | cuda | cuda:N")
    imagenet_vgg16_path: Path | None = None
    rgb_pretrained: Path | None = None
    depth_pretrained: Path | None = None
    iterations_scale: float = Field(1.0, gt=0)

    def to_core(self) -> TrainerSettings:
        from services.trainer.core import TrainerSettings  # torch: imported when the node starts

        return TrainerSettings(**self.model_dump())


class TrainerConfig(ServiceConfig):
    flat_compat = (
        "settings",
    )  # `work_dir = ...` at the top level of an older file still means settings.work_dir
    registry_dir: Path = Field(Path("runs/trainer/registry"), description="durable model registry")
    signing_key: Path | None = Field(
        None,
        description="ed25519 key that signs every model (`weaksight trainer keygen`); default "
        "<registry_dir>/signing.key, created with its .pub when missing",
    )
    settings: TrainerCoreConfig = Field(
        default_factory=TrainerCoreConfig, description="where jobs train, how nets start, on which device"
    )
    lease_s: float = Field(60.0, gt=0, description="job lease; a silent trainer loses its job after this")
    heartbeat_s: float = Field(10.0, gt=0, description="lease renewal period (well under lease_s)")
    poll_s: float = Field(2.0, gt=0, description="wait between claims when the queue is empty")
    crop_batch: int = Field(64, ge=1, le=512, description="proposals per crop query (page) to the labeler")
    chunk_bytes: int = Field(DEFAULT_CHUNK_BYTES, ge=1024, description="registry fetch chunk size")
    auto_deploy: bool = Field(True, description="promote each trained model and announce action=deploy")
    serve_registry: bool = True
    progress_interval_s: float = Field(1.0, gt=0, description="TrainProgress message period")
    progress_bar: bool = True
    torch_threads: int = Field(0, ge=0, description="0: torch's default")
    seed: int = 0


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
        signature=rec.signature,
        signer=rec.signer,
    )


# --------------------------------------------------------------------------------------------- the node


def model_info(rec: ModelRecord) -> ModelInfo:
    return ModelInfo(**asdict(rec))


class RegistryServer:
    """Serves a registry's weights (chunked) and its list/show/promote/rollback API on the bus."""

    def __init__(
        self, bus: Bus, registry: ModelRegistry, chunk_bytes: int = DEFAULT_CHUNK_BYTES, announce=None
    ):
        self.bus, self.registry, self.chunk_bytes = bus, registry, chunk_bytes
        self.announce = announce or bus.publisher(bus.keys.model_announce(), ModelAnnouncement)
        keys, codec = bus.keys, bus.codec
        api = registry_protocol.api_server(
            codec,
            self.on_list,
            {"show": self.on_show, "promote": self.on_promote, "rollback": self.on_rollback},
            (RegistryError,),
        )
        self._stops = [
            bus.serve(keys.model_fetch("*"), registry_protocol.weights_server(codec, self.on_chunk))
        ]
        self._stops += [bus.serve(keys.model_registry_api(verb), h) for verb, h in api.items()]

    def on_chunk(self, version: str, req: WeightsChunkRequest) -> WeightsChunk:
        # describe resolves deployed / latest; a RegistryError names an unknown version or a bad index
        d = self.registry.describe(version, self.chunk_bytes)
        rec = ModelInfo(**d["record"])
        return WeightsChunk(
            version=rec.version,
            index=req.index,
            num_chunks=d["num_chunks"],
            chunk_bytes=self.chunk_bytes,
            size_bytes=rec.size_bytes,
            sha256=rec.sha256,
            data=self.registry.read_chunk(rec.version, req.index, self.chunk_bytes),
            record=rec if req.index == 0 else None,
        )

    def on_list(self, _req: RegistryList) -> RegistryListing:
        return RegistryListing(
            models=[model_info(r) for r in self.registry.list()], deployed=self.registry.deployed()
        )

    def on_show(self, req: RegistryVersion) -> ModelInfo:
        return model_info(self.registry.show(req.version or "latest"))

    def on_promote(self, req: RegistryVersion) -> ModelInfo:
        rec = self.registry.promote(req.version or "latest")
        self.announce.put(announcement(rec, self.bus.keys, "deploy"))
        return model_info(rec)

    def on_rollback(self, req: RegistryVersion) -> ModelInfo:
        rec = self.registry.rollback(req.version or None)
        self.announce.put(announcement(rec, self.bus.keys, "rollback"))
        return model_info(rec)

    def close(self) -> None:
        for s in self._stops:
            s()


class TrainerNode(Service):
    name = "trainer"
    config_class = TrainerConfig
    ports = (
        Queries("job_queue", None, JobReply, verb=("claim", "heartbeat", "complete", "fail")),
        Queries("labeler_api", CropPageRequest, CropPage, verb=("crops",), doc="a job's crops, page by page"),
        Output("train_progress", TrainProgress, Delivery.RELIABLE, doc="per job"),
        Output("model_announce", ModelAnnouncement, Delivery.RELIABLE, doc="deploy / registered / rollback"),
        Serves("model_fetch", WeightsChunkRequest, WeightsChunk, doc="chunk i of a version (serve_registry)"),
        Serves(
            "model_registry_api",
            (RegistryList, RegistryVersion),
            (RegistryListing, RegistryRecord),
            verb=("list", "show", "promote", "rollback"),
        ),
    )

    def __init__(self, bus: Bus, config: TrainerConfig):
        super().__init__(bus, config)
        self.config: TrainerConfig = config

    def setup(self) -> None:
        import torch

        from services.trainer.core import TrainerCore

        if self.config.torch_threads:
            torch.set_num_threads(self.config.torch_threads)
        self.registry = ModelRegistry(self.config.registry_dir, self.config.signing_key)
        self.log.info("models are signed by %s (%s)", self.registry.signer.public, self.registry.signing_key)
        self.core = TrainerCore(self.registry, self.config.settings.to_core())
        self.queue = JobQueueClient(self.bus, self.instance)
        self.crops = CropClient(self.bus)
        self.announce = self.output(self.keys.model_announce(), ModelAnnouncement)
        self.server = (
            RegistryServer(self.bus, self.registry, self.config.chunk_bytes, self.announce)
            if self.config.serve_registry
            else None
        )
        self.current_job: str | None = None
        self.lost_lease = threading.Event()
        if self.server is not None:
            self._announce_deployed()

    def _announce_deployed(self) -> None:
        """Say which model is deployed as soon as the registry is served: a recognizer that started first
        (its fetch of 'deployed' went unanswered) adopts it from this instead of staying on its default."""
        version = self.registry.deployed()
        if version:
            self.announce.put(announcement(self.registry.show(version), self.bus.keys, "deploy"))
            self.log.info("registry serves %s as deployed", version)

    def teardown(self) -> None:
        if self.server is not None:
            self.server.close()

    # --- one job ----------------------------------------------------------------------------------
    def _heartbeat(self, job: TrainJob, done: threading.Event) -> None:
        while not done.wait(self.config.heartbeat_s):
            try:
                self.queue.heartbeat(job.job_id, self.config.lease_s)
            except Refused as e:
                self.log.warning("job %s: lease lost (%s); stopping it", job.job_id, e)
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
            crops = self.crops.job_crops(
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
            self.queue.complete(job.job_id, rec.version, model_info(rec))
            self.count("jobs_done")
            return rec.version
        except JobCancelled as e:
            self.log.info("%s", e)
            return None
        except Exception as e:
            self.record_error(f"job {job.job_id}: {type(e).__name__}: {e}")
            self.log.exception("job %s failed", job.job_id)
            try:
                self.queue.fail(job.job_id, f"{type(e).__name__}: {e}")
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
