"""The labeler node: stores every proposal it hears, answers labelling/queue requests, publishes labels and jobs.

Inputs (drained round-robin, several per turn: a flood on one cannot starve the other)
    ``keys.proposals(camera)`` ProposalSet, RELIABLE (BLOCK publisher; ``ingest_depth`` sets in memory, the
    rest in a disk spill, in order, so Zenoh's threads never wait). Sets already waiting are committed
    together (group commit, at most ``ingest_batch``); features are computed afterwards in a worker thread,
    never on the ingest path. At start every stored proposal without features (and not recorded as failed)
    is queued for them again (the queue of a killed labeler is rebuilt from the store).
    ``keys.model_announce()`` ModelAnnouncement, NEWEST (the newest announcement of each publisher wins: a
    burst of them costs one recompute): on ``deploy``/``rollback`` the features of every stored proposal are
    recomputed in batch with the recognizer's new model (progress bar in the log console).
    Only announcements whose weights key is under ``keys.model_fetch`` and whose signature verifies with a
    ``model_trust.trusted_keys`` key are followed; others are logged, counted (``models_refused``), ignored.

Outputs (RELIABLE, published after the commit)
    ``keys.labels()`` LabelEvent; ``keys.train_jobs(job_id)`` TrainJob (on enqueue and every state change);
    ``keys.proposal_acks(camera)`` ProposalAck: the ``set_id`` of every set stored (new or already stored),
    which the segmenter's outbox waits for before it forgets a set.

Requests: services/labeler/handlers.py answers them (the labeler API's Ack verbs, the typed crop pages and
the job queue of common/protocols/) by calling a `services.labeler.api.LocalLabeler` on this node's core;
its docstring has the table. `services.labeler.api.RemoteLabeler` is the client side.
"""

from __future__ import annotations

import queue as queue_mod
import threading
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.bus import Bus, Delivery
from common.config import ServiceConfig
from common.dataflow import Input, Output, Queries, Serves, cfg
from common.limits import MAX_ACK_IDS, MAX_FEATURE_ATTEMPTS
from common.messages import (
    Ack,
    CropPage,
    CropPageRequest,
    FeatureReply,
    FeatureRequest,
    JobReply,
    LabelEvent,
    Message,
    ModelAnnouncement,
    ProposalAck,
    ProposalSet,
    TrainJob,
)
from common.protocols.base import ProtocolError, Refused
from common.service import Service, lower_thread_priority
from common.signing import ModelTrust
from services.labeler.api import LocalLabeler
from services.labeler.core import DEFAULT_LOG_ALPHA_BOUND, DEFAULT_TAU, Labeler, LabelerSettings
from services.labeler.features import bus_feature_fn, compute_features
from services.labeler.handlers import LabelerHandlers
from services.labeler.propagation import MAX_REFIT_ROUNDS, REFIT_MIN_PROB, REFIT_PER_CLASS
from services.labeler.queue import DEFAULT_LEASE_S
from services.labeler.store import LabelerError
from services.labeler.tracks import DEFAULT_RADIUS_M

FEATURE_RETRY_S = 5.0  # wait before asking a recognizer again after a failed feature request


def _transient(e: Exception) -> bool:
    """Nobody answered (no recognizer yet, a timeout): not the proposals' fault, so no attempt is counted."""
    return isinstance(e, ProtocolError) and not isinstance(e, Refused)


class LabelerCoreConfig(BaseModel):
    """The core's settings a deployment chooses (`LabelerSettings`, services/labeler/core.py), checked."""

    model_config = ConfigDict(extra="forbid")
    durability: Literal["full", "normal"] = Field("full", description="the store's fsync policy (store/)")
    tau: float = Field(DEFAULT_TAU, gt=0, le=1)
    policy: Literal["argmax", "reject"] = "argmax"
    controlled: bool = Field(False, description="restrict a captured video's proposals to its category")
    rule: Literal["exclusive", "ovr"] = Field("exclusive", description="multi-class rule (propagation.py)")
    tracks: bool = Field(True, description="one decision per object track (same object across frames)")
    track_radius_m: float = Field(DEFAULT_RADIUS_M, gt=0, description="track linking distance, metres")
    refit_rounds: int = Field(
        1,
        ge=0,
        le=MAX_REFIT_ROUNDS,
        description="refits on the surest decisions too (0: the paper's one fit)",
    )
    refit_min_prob: float = Field(REFIT_MIN_PROB, gt=0, le=1, description="a refit seed's least probability")
    refit_per_class: int = Field(REFIT_PER_CLASS, ge=0, description="most refit seeds per category")
    optimize: bool = True
    gpc_max_iter: int = Field(60, ge=0)
    gpc_log_alpha_bound: float = Field(
        DEFAULT_LOG_ALPHA_BOUND,
        gt=0,
        description="ML-II keeps each block's log signal variance within +-this",
    )
    device: str = "cpu"
    feature_dtype: Literal["float16", "float32"] = "float16"
    feature_batch: int = Field(64, ge=1, description="crops per feature request")
    lease_s: float = Field(DEFAULT_LEASE_S, gt=0)
    eta: float = Field(1.0, ge=0, le=1)
    preset: str = "cpu"
    arch: Literal["paper", "lite"] = "lite"
    enqueue_after_propagate: bool = True

    def to_core(self) -> LabelerSettings:
        # the node computes features itself (its feature thread), never inside ingest
        return LabelerSettings(**self.model_dump(), features_on_ingest=False)


class LabelerConfig(ServiceConfig):
    flat_compat = ("settings",)  # `tau = 0.7` at the top level of an older file still means settings.tau
    store: Path = Field(Path("labeler-store"), description="store folder (SQLite + blobs + features)")
    camera: str = Field("*", description="camera id to take proposals from ('*' = every camera)")
    recognizer: str = Field("*", description="recognizer instance answering feature requests")
    feature_timeout_s: float = Field(60.0, gt=0)
    features: bool = Field(True, description="compute features of new proposals through the recognizer")
    feature_nice: int = Field(
        10, ge=0, le=19, description="the feature thread's nice increment: background work (0: off)"
    )
    settings: LabelerCoreConfig = Field(
        default_factory=LabelerCoreConfig, description="store, propagation and job settings of the core"
    )
    ingest_depth: int = Field(64, ge=1, description="proposal sets buffered before the segmenter is slowed")
    ingest_batch: int = Field(32, ge=1, description="most proposal sets stored in one transaction")
    web: bool = Field(True, description="serve the labelling web page")
    web_host: str = "127.0.0.1"
    web_port: int = Field(8765, ge=0, le=65535)
    web_token: str | None = Field(
        None, description="login token of the page; needed beyond loopback (one is made and logged if unset)"
    )
    recordings: list[Path] = Field(
        default_factory=list, description="MCAP recordings whose frames the page shows proposals in"
    )
    model_trust: ModelTrust = Field(
        default_factory=ModelTrust,
        description="whose signed models to follow and accept as job results (common/signing.py)",
    )


def settings_from(cfg: LabelerConfig) -> LabelerSettings:
    return cfg.settings.to_core()


API_VERBS = ("ingest", "label", "undo", "list", "show", "propagate", "enqueue", "suggest", "report")
API_VERBS += ("jobs", "capture")
QUEUE_VERBS = ("claim", "heartbeat", "complete", "fail")


class LabelerNode(Service):
    name = "labeler"
    config_class = LabelerConfig
    ports = (
        Input("proposals", ProposalSet, Delivery.RELIABLE, camera=cfg("camera")),
        Input(
            "model_announce", ModelAnnouncement, Delivery.NEWEST, doc="deploy/rollback: recompute features"
        ),
        Output("labels", LabelEvent, Delivery.RELIABLE),
        Output("proposal_acks", ProposalAck, Delivery.RELIABLE, doc="set ids stored, per camera"),
        Output("train_jobs", TrainJob, Delivery.RELIABLE, doc="on enqueue and every state change"),
        Serves("labeler_api", None, Ack, verb=API_VERBS, doc="handlers.py; ingest/label carry a body"),
        Serves("labeler_api", CropPageRequest, CropPage, verb=("crops",), doc="a job's crops, page by page"),
        Serves("job_queue", None, JobReply, verb=QUEUE_VERBS),
        Queries("features", FeatureRequest, FeatureReply, instance=cfg("recognizer"), doc="when features"),
    )

    def __init__(self, bus: Bus, config: LabelerConfig, core: Labeler | None = None):
        super().__init__(bus, config)
        self.cfg = config
        self.core = core
        self.web = None
        self._pending: queue_mod.Queue = queue_mod.Queue()
        self._deploy: queue_mod.Queue = queue_mod.Queue()
        self._worker: threading.Thread | None = None

    # --- setup ----------------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg, k = self.cfg, self.keys
        if self.core is None:
            ffn = bus_feature_fn(self.bus, cfg.recognizer, cfg.feature_timeout_s) if cfg.features else None
            self.core = Labeler(cfg.store, settings_from(cfg), feature_fn=ffn)
        self.proposals = self.input(
            k.proposals(cfg.camera), ProposalSet, Delivery.RELIABLE, depth=cfg.ingest_depth
        )
        self.models = self.input(k.model_announce(), ModelAnnouncement, Delivery.NEWEST, depth=16)
        self.labels_out = self.output(k.labels(), LabelEvent)
        self._job_pubs: dict[str, Any] = {}
        self._ack_pubs: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self.core.listeners.append(self._publish)
        self.model_verifier = cfg.model_trust.verifier(k.prefix)
        if not cfg.model_trust.trusted_keys and not cfg.model_trust.allow_unsigned:
            self.log.warning(
                "model_trust.trusted_keys is empty: every model announcement and job result is refused"
            )
        self.api = LocalLabeler(self.core, publish=self._publish, models=self.model_verifier)
        handlers = LabelerHandlers(
            self.api, ingest=lambda pset: self._ingest_many([pset])[0], on_refused=self._refused
        )
        for key, handler, body in handlers.routes(k, self.bus.codec):
            self.serve(key, handler, body)
        if self.core.feature_fn is not None:
            self._queue_missing_features()
        self._worker = threading.Thread(target=self._feature_worker, name="labeler-features", daemon=True)
        self._worker.start()
        if cfg.web:
            from common.recording import FrameLookup, RecordingError
            from services.labeler.web import LabelerWeb

            frames = None
            try:
                frames = FrameLookup(cfg.recordings, self.keys.prefix) if cfg.recordings else None
            except RecordingError as e:  # the page still serves crops
                self.record_error(f"recordings: {e}")
                self.log.warning("labelling page without frames: %s", e)
            try:
                self.web = LabelerWeb(self.core, cfg.web_host, cfg.web_port, frames, cfg.web_token).start()
                self.log.info("labelling page at %s", self.web.url)
            except LabelerError as e:  # a busy port must not stop the store from taking proposals
                self.record_error(str(e))
                self.log.warning("labelling page not served: %s (set web_port)", e)

    def teardown(self) -> None:
        if self.web is not None:
            self.web.stop()
        # the feature worker may be inside a zenoh query: let it finish before the store and session close
        worker = getattr(self, "_worker", None)
        if worker is not None and worker.is_alive():
            worker.join(timeout=10.0)
        if self.core is not None:
            self.core.close()

    def _publish(self, msg: Message) -> None:
        with self._pub_lock:
            if isinstance(msg, LabelEvent):
                self.labels_out.put(msg)
            elif isinstance(msg, TrainJob):
                pub = self._job_pubs.get(msg.job_id)
                if pub is None:
                    pub = self._job_pubs[msg.job_id] = self.output(self.keys.train_jobs(msg.job_id), TrainJob)
                pub.put(msg)
                self.count("jobs_published")

    def _refused(self, detail: str) -> None:
        self.count("bad_requests")

    # --- loop: ingest ---------------------------------------------------------------------------------
    def loop(self) -> None:
        per_turn = [self.cfg.ingest_batch, 4]
        for sub, batch in self.receive_fair([self.proposals, self.models], per_turn):
            if sub is self.proposals:  # group commit: what was waiting goes in one transaction
                try:
                    self._ingest_many(batch)
                except Exception:  # one bad set must not cost the others: store them one by one
                    for one in batch:
                        with self.handling(one):
                            self._ingest_many([one])
                continue
            # every announcement is screened before the newest trusted one is followed (the inbox coalesces
            # per publisher, so one sender's announcements never replace another's)
            deploys = [a for a in batch if a.action in ("deploy", "rollback") and self._trusted(a)]
            if deploys:
                ann = deploys[-1]
                self.log.info("model %s %s: recomputing stored features", ann.version, ann.action)
                self._deploy.put(ann.version)

    def _trusted(self, ann: ModelAnnouncement) -> bool:
        """A model announcement under our registry prefix, signed by a trusted key; else counted and ignored."""
        refusal = self.model_verifier.screen(ann, self.keys.model_fetch(ann.version or "deployed"))
        if refusal:
            self.count("models_refused")
            self.record_error(f"model_announce: {refusal}")
            self.log.warning("ignoring a model announcement: %s", refusal)
        return not refusal

    def _ingest_many(self, psets: list[ProposalSet]) -> list[dict[str, Any]]:
        out = []
        for res in self.core.ingest_many(psets):
            self.count("proposals_stored", len(res.new))
            self.count("proposals_duplicate", len(res.duplicate))
            if res.new and self.core.feature_fn is not None:
                self._pending.put(res.new)
            out.append({"new": res.new, "duplicate": res.duplicate})
        self.count("ingest_commits")
        self._ack(psets)
        return out

    def _ack(self, psets: list[ProposalSet]) -> None:
        """Tell each set's segmenter outbox it is stored (after the commit; a lost ack means a resend and a
        duplicate, never a loss)."""
        by_camera: dict[str, list[str]] = {}
        for p in psets:
            if p.set_id:
                by_camera.setdefault(p.camera_id, []).append(p.set_id)
        with self._pub_lock:
            for camera, ids in by_camera.items():
                pub = self._ack_pubs.get(camera)
                if pub is None:
                    pub = self._ack_pubs[camera] = self.output(self.keys.proposal_acks(camera), ProposalAck)
                for i in range(0, len(ids), MAX_ACK_IDS):  # the contract's bound on one ack
                    pub.put(ProposalAck(set_ids=ids[i : i + MAX_ACK_IDS], labeler=self.instance))
                self.count("sets_acked", len(ids))

    def _queue_missing_features(self) -> None:
        """Every stored proposal without features of the current model goes back on the feature queue,
        except those recorded as failed (store.feature_failed: poison, given up on, never retried)."""
        rows = self.core.store.all_rows()
        fm = self.core.features.current()
        if fm is not None and rows:
            have = fm.has([rid - 1 for rid, _ in rows])
            missing = [pid for (_, pid), h in zip(rows, have, strict=True) if not h]
        else:
            missing = [pid for _, pid in rows]
        given_up = {f["proposal_id"] for f in self.core.store.feature_failed()}
        if given_up:
            n = len(missing)
            missing = [pid for pid in missing if pid not in given_up]
            self.count("features_resume_skipped_failed", n - len(missing))
        step = 4 * self.cfg.settings.feature_batch
        for i in range(0, len(missing), step):
            self._pending.put(missing[i : i + step])
        self.count("features_resumed", len(missing))
        if missing:
            self.log.info("%d stored proposals without features: queued for them", len(missing))

    def _feature_worker(self) -> None:
        """Features of new proposals (batched) and full recomputes after a deploy, off the ingest path, at a
        lower OS priority (`feature_nice`): minutes of work after a deploy, beside a live stream."""
        lower_thread_priority(self.cfg.feature_nice)
        while self.running:
            try:
                version = self._deploy.get_nowait()
            except queue_mod.Empty:
                version = None
            if version is not None:
                self._recompute(version)
                continue
            ids: list[str] = []
            try:
                ids.extend(self._pending.get(timeout=0.2))
                while len(ids) < 4 * self.cfg.settings.feature_batch:
                    ids.extend(self._pending.get_nowait())
            except queue_mod.Empty:
                pass
            if not ids:
                continue
            try:
                info = self._features_of(ids)
                self.count("features_computed", info["computed"])
            except Exception as e:
                self.record_error(f"features: {e}")
                self.count("feature_failures")
                if _transient(e):  # no recognizer yet: keep the ids, try again later
                    self._pending.put(ids)
                    self.stop_event.wait(FEATURE_RETRY_S)
                else:  # a recognizer refused the batch, or a crop does not read: find which proposal
                    self._one_by_one(ids)

    def _compute(
        self, ids: list[str] | None, expected_version: str | None, progress: bool = False
    ) -> dict[str, Any]:
        """The missing features of `ids` (all stored proposals if None), in the node's batch size."""
        return compute_features(
            self.core.store,
            self.core.features,
            self.core.feature_fn,
            only_missing=True,
            batch_size=self.cfg.settings.feature_batch,
            progress=progress,
            ids=ids,
            expected_version=expected_version,
        )

    def _features_of(self, ids: list[str]) -> dict[str, Any]:
        # the current version as the expected one saves a probe request per batch
        info = self._compute(ids, self.core.features.current_version)
        if self.core.features.current_version is None and info["model_version"]:
            self.core.features.set_current(info["model_version"])
        return info

    def _one_by_one(self, ids: list[str]) -> None:
        """After a refused batch: each proposal alone; one that keeps failing is recorded as failed after
        MAX_FEATURE_ATTEMPTS tries (store.feature_failed) instead of being retried forever."""
        retry = []
        for pid in ids:
            try:
                self.count("features_computed", self._features_of([pid])["computed"])
            except Exception as e:
                if _transient(e):
                    retry.append(pid)
                elif self.core.store.note_feature_failure(pid, str(e), MAX_FEATURE_ATTEMPTS):
                    self.count("features_failed")
                    self.log.warning(
                        "features of %s failed %d times, giving up: %s", pid, MAX_FEATURE_ATTEMPTS, e
                    )
                else:
                    retry.append(pid)
        if retry:
            self._pending.put(retry)
            self.stop_event.wait(FEATURE_RETRY_S)

    def _recompute(self, version: str, attempts: int = 30) -> None:
        if self.core.feature_fn is None:
            self.log.warning(
                "model %s deployed but features are off (features=false): nothing recomputed", version
            )
            return
        for _ in range(attempts):
            if not self.running:
                return
            try:
                info = self._compute(None, version, progress=True)
            except Exception as e:
                self.record_error(f"recompute for {version}: {e}")
                self.stop_event.wait(FEATURE_RETRY_S)
                continue
            if info["model_version"] in (version, None) and info["complete"]:
                self.count("recomputes")
                self.log.info("features of %d proposals now from model %s", info["n_proposals"], version)
                return
            self.stop_event.wait(2.0)  # the recognizer has not switched to the new model yet
        self.record_error(f"recompute: the recognizer never answered with model {version}")
