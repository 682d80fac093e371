"""The labeler node: stores every proposal it hears, answers labelling/queue requests, publishes labels and jobs.

Inputs
    ``keys.proposals(camera)`` ProposalSet, RELIABLE (BLOCK + bounded FIFO: a slow store slows the segmenter
    down, nothing is dropped). Sets already waiting are committed together (group commit, at most
    ``ingest_batch``); features are computed afterwards in a worker thread, never on the ingest path.
    ``keys.model_announce()`` ModelAnnouncement: on ``deploy``/``rollback`` the features of every stored
    proposal are recomputed in batch with the recognizer's new model (progress bar in the log console).

Outputs (RELIABLE, published after the commit)
    ``keys.labels()`` LabelEvent; ``keys.train_jobs(job_id)`` TrainJob (on enqueue and every state change).

Requests (``Bus.request``; the reply is an ``Ack`` sent after the fact is committed, ``ok=False`` with a
``detail`` naming the bad field/value on bad input). Parameters go in the selector (``key?a=1;b=x``, values
URL-quoted); a request body is a message where noted.

==========================  ===================  =========================================================
key                         body                 parameters -> ``Ack.data``
==========================  ===================  =========================================================
labeler_api("ingest")       ProposalSet          -> {new: [ids], duplicate: [ids]}  (acked after commit)
labeler_api("label")        LabelEvent           (label None removes) -> {event_id, n}
labeler_api("undo")         -                    event_id?, source?, user? -> {event_id, proposal_ids}
labeler_api("list")         -                    video?, filter?, label?, order?, offset?, limit? -> {total,
                                                 offset, items: [proposal summaries with label and gp]}
labeler_api("show")         -                    id (proposal id) -> {item, history}
labeler_api("crops")        -                    job (job id) or ids (comma separated), offset=0, limit=64
                                                 -> {job_id, total, offset, next_offset (None at the end),
                                                 items: [{proposal_id, label, source, confidence, depth_scale,
                                                 box, rgb: (S,S,3) uint8, depth: (S,S) uint16}]}
labeler_api("propagate")    -                    tau?, enqueue? (1/0), controlled? (1/0: apply the declared
                                                 captures) -> the propagation report (+ job_id)
labeler_api("enqueue")      -                    eta?, preset?, arch? -> {job: TrainJob summary}
labeler_api("suggest")      -                    n?, video? -> {items: [{proposal_id, score, method}]}
labeler_api("report")       -                    -> n_proposals, features_missing, label counts, last propagation, jobs
labeler_api("jobs")         -                    state? -> {jobs: [summaries]}
labeler_api("capture")      -                    video, label? -> {video, label, captures}: the category a
                                                 training video was recorded with (controlled capture)
job_queue("claim")          -                    trainer, lease_s? -> {job: TrainJob or None}
job_queue("heartbeat")      -                    job, trainer, lease_s? -> {job}
job_queue("complete")       -                    job, trainer, model -> {job}
job_queue("fail")           -                    job, trainer, error, requeue? -> {job}
==========================  ===================  =========================================================

A trainer's loop: ``claim`` -> for offset in 0, 64, ...: ``crops?job=ID;offset=..`` until ``next_offset`` is None,
``heartbeat`` every lease/3 seconds while training -> ``complete?model=VERSION`` (or ``fail``).
docs/LABELER.md has the same, with an example.
"""

from __future__ import annotations

import queue as queue_mod
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

from pydantic import Field

from common.bus import Bus, Delivery, Request
from common.config import ServiceConfig
from common.messages import Ack, LabelEvent, Message, ModelAnnouncement, ProposalSet, TrainJob
from common.service import Service
from services.labeler.core import DEFAULT_TAU, Labeler, LabelerSettings
from services.labeler.features import FeatureError, bus_feature_fn, compute_features
from services.labeler.queue import DEFAULT_LEASE_S, QueueError
from services.labeler.store import LabelerError
from services.labeler.tracks import DEFAULT_RADIUS_M

CROPS_PAGE = 64  # crops per 'crops' reply by default
CROPS_MAX = 512
FEATURE_RETRY_S = 5.0  # wait before asking a recognizer again after a failed feature request


class LabelerConfig(ServiceConfig):
    store: Path = Field(Path("labeler-store"), description="store folder (SQLite + blobs + features)")
    camera: str = Field("*", description="camera id to take proposals from ('*' = every camera)")
    recognizer: str = Field("*", description="recognizer instance answering feature requests")
    feature_timeout_s: float = Field(60.0, gt=0)
    features: bool = Field(True, description="compute features of new proposals through the recognizer")
    durability: str = Field("full", pattern="^(full|normal)$")
    tau: float = Field(DEFAULT_TAU, gt=0, le=1)
    policy: str = Field("argmax", pattern="^(argmax|reject)$")
    controlled: bool = Field(False, description="restrict a captured video's proposals to its category")
    rule: str = Field(
        "exclusive", pattern="^(exclusive|ovr)$", description="multi-class rule (propagation.py)"
    )
    tracks: bool = Field(True, description="one decision per object track (same object across frames)")
    track_radius_m: float = Field(DEFAULT_RADIUS_M, gt=0, description="track linking distance, metres")
    optimize: bool = True
    gpc_max_iter: int = Field(60, ge=0)
    device: str = "cpu"
    feature_dtype: str = Field("float16", pattern="^(float16|float32)$")
    feature_batch: int = Field(64, ge=1)
    lease_s: float = Field(DEFAULT_LEASE_S, gt=0)
    eta: float = Field(1.0, ge=0, le=1)
    preset: str = "cpu"
    arch: str = Field("lite", pattern="^(paper|lite)$")
    enqueue_after_propagate: bool = True
    ingest_depth: int = Field(64, ge=1, description="proposal sets buffered before the segmenter is slowed")
    ingest_batch: int = Field(32, ge=1, description="most proposal sets stored in one transaction")
    web: bool = Field(True, description="serve the labelling web page")
    web_host: str = "127.0.0.1"
    web_port: int = Field(8765, ge=0, le=65535)


def settings_from(cfg: LabelerConfig) -> LabelerSettings:
    return LabelerSettings(
        tau=cfg.tau,
        policy=cfg.policy,
        optimize=cfg.optimize,
        gpc_max_iter=cfg.gpc_max_iter,
        device=cfg.device,
        durability=cfg.durability,
        feature_dtype=cfg.feature_dtype,
        feature_batch=cfg.feature_batch,
        features_on_ingest=False,
        lease_s=cfg.lease_s,
        eta=cfg.eta,
        enqueue_after_propagate=cfg.enqueue_after_propagate,
        preset=cfg.preset,
        arch=cfg.arch,
        controlled=cfg.controlled,
        rule=cfg.rule,
        tracks=cfg.tracks,
        track_radius_m=cfg.track_radius_m,
    )


def params(req: Request) -> dict[str, str]:
    return {k: unquote(v) for k, v in req.params.items()}


def selector(key: str, **kw: Any) -> str:
    """key?k=v;... with URL-quoted values (the client side of the parameter convention)."""
    parts = [f"{k}={quote(str(v), safe='')}" for k, v in kw.items() if v is not None]
    return key + ("?" + ";".join(parts) if parts else "")


def _int(p: dict[str, str], name: str, default: int | None = None) -> int | None:
    if name not in p or p[name] == "":
        return default
    try:
        return int(p[name])
    except ValueError:
        raise LabelerError(f"{name}: expected an integer, got {p[name]!r}") from None


def _float(p: dict[str, str], name: str, default: float | None = None) -> float | None:
    if name not in p or p[name] == "":
        return default
    try:
        return float(p[name])
    except ValueError:
        raise LabelerError(f"{name}: expected a number, got {p[name]!r}") from None


def _job_summary(job: TrainJob) -> dict[str, Any]:
    d = job.model_dump(mode="json", exclude={"samples"})
    d["n_samples"] = len(job.samples)
    return d


class LabelerNode(Service):
    name = "labeler"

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
        self.models = self.input(k.model_announce(), ModelAnnouncement, Delivery.RELIABLE, depth=16)
        self.labels_out = self.output(k.labels(), LabelEvent)
        self._job_pubs: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self.core.listeners.append(self._publish)
        api = {
            "ingest": (self._api_ingest, ProposalSet),
            "label": (self._api_label, LabelEvent),
            "undo": (self._api_undo, None),
            "list": (self._api_list, None),
            "show": (self._api_show, None),
            "crops": (self._api_crops, None),
            "propagate": (self._api_propagate, None),
            "enqueue": (self._api_enqueue, None),
            "suggest": (self._api_suggest, None),
            "report": (self._api_report, None),
            "jobs": (self._api_jobs, None),
            "capture": (self._api_capture, None),
        }
        for verb, (fn, typ) in api.items():
            self.serve(k.labeler_api(verb), self._acked(fn), typ)
        for verb, fn in (
            ("claim", self._q_claim),
            ("heartbeat", self._q_heartbeat),
            ("complete", self._q_complete),
            ("fail", self._q_fail),
        ):
            self.serve(k.job_queue(verb), self._acked(fn), None)
        self._worker = threading.Thread(target=self._feature_worker, name="labeler-features", daemon=True)
        self._worker.start()
        if cfg.web:
            from services.labeler.web import LabelerWeb

            try:
                self.web = LabelerWeb(self.core, cfg.web_host, cfg.web_port).start()
                self.log.info("labelling page at %s", self.web.url)
            except OSError as e:  # a busy port must not stop the store from taking proposals
                self.record_error(f"web: cannot listen on {cfg.web_host}:{cfg.web_port}: {e}")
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

    def _acked(self, fn):
        """Run a handler; bad input becomes Ack(ok=False, detail=...) instead of a transport error."""

        def handler(req: Request) -> Ack:
            try:
                return fn(req)
            except (LabelerError, QueueError, FeatureError) as e:
                self.count("bad_requests")
                return Ack(ok=False, detail=str(e))

        return handler

    # --- loop: ingest ---------------------------------------------------------------------------------
    def loop(self) -> None:
        while self.running:
            pset = self.proposals.recv(0.1)
            if pset is not None:
                batch = [pset]  # group commit: whatever else is already waiting goes in the same transaction
                while len(batch) < self.cfg.ingest_batch:
                    more = self.proposals.recv(0.0)
                    if more is None:
                        break
                    batch.append(more)
                try:
                    self._ingest_many(batch)
                except Exception:  # one bad set must not cost the others: store them one by one
                    for one in batch:
                        with self.handling(one):
                            self._ingest_many([one])
            ann = self.models.recv(0.0)
            if ann is not None and ann.action in ("deploy", "rollback"):
                self.log.info("model %s %s: recomputing stored features", ann.version, ann.action)
                self._deploy.put(ann.version)

    def _ingest_many(self, psets: list[ProposalSet]) -> list[dict[str, Any]]:
        out = []
        for res in self.core.ingest_many(psets):
            self.count("proposals_stored", len(res.new))
            self.count("proposals_duplicate", len(res.duplicate))
            if res.new and self.core.feature_fn is not None:
                self._pending.put(res.new)
            out.append({"new": res.new, "duplicate": res.duplicate})
        self.count("ingest_commits")
        return out

    def _feature_worker(self) -> None:
        """Features of new proposals (batched) and full recomputes after a deploy, off the ingest path."""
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
                while len(ids) < 4 * self.cfg.feature_batch:
                    ids.extend(self._pending.get_nowait())
            except queue_mod.Empty:
                pass
            if not ids:
                continue
            try:
                info = compute_features(
                    self.core.store,
                    self.core.features,
                    self.core.feature_fn,
                    only_missing=True,
                    batch_size=self.cfg.feature_batch,
                    progress=False,
                    ids=ids,
                    expected_version=self.core.features.current_version,  # saves a probe request per batch
                )
                if self.core.features.current_version is None and info["model_version"]:
                    self.core.features.set_current(info["model_version"])
                self.count("features_computed", info["computed"])
            except Exception as e:  # no recognizer yet: keep the ids, try again later
                self.record_error(f"features: {e}")
                self.count("feature_failures")
                self._pending.put(ids)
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
                info = compute_features(
                    self.core.store,
                    self.core.features,
                    self.core.feature_fn,
                    only_missing=True,
                    batch_size=self.cfg.feature_batch,
                    progress=True,
                    expected_version=version,
                )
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

    # --- labeler api ----------------------------------------------------------------------------------
    def _api_ingest(self, req: Request) -> Ack:
        if not isinstance(req.msg, ProposalSet):
            raise LabelerError("ingest: the request body must be a ProposalSet")
        return Ack(ok=True, data=self._ingest_many([req.msg])[0])

    def _api_label(self, req: Request) -> Ack:
        ev = req.msg
        if not isinstance(ev, LabelEvent):
            raise LabelerError("label: the request body must be a LabelEvent")
        out = self.core.label(
            ev.proposal_ids, ev.label, ev.source, ev.user, ev.confidence, ev.gp_model_id, event_id=ev.event_id
        )
        return Ack(
            ok=True,
            detail=f"labelled {len(ev.proposal_ids)}",
            data={"event_id": out.event_id, "n": len(ev.proposal_ids)},
        )

    def _api_undo(self, req: Request) -> Ack:
        p = params(req)
        info = self.core.undo(p.get("event_id") or None, p.get("source") or None, p.get("user") or None)
        return Ack(ok=True, detail=f"undid {info['event_id']}", data=info)

    def _api_list(self, req: Request) -> Ack:
        p = params(req)
        res = self.core.list_items(
            p.get("video"),
            p.get("filter", "all"),
            p.get("label"),
            p.get("order", "ingest"),
            _int(p, "offset", 0),
            _int(p, "limit", 100),
        )
        return Ack(ok=True, data=res)

    def _api_show(self, req: Request) -> Ack:
        pid = params(req).get("id", "")
        rec = self.core.store.get(pid)
        return Ack(ok=True, data={"item": rec.to_dict(), "history": self.core.store.history(pid)})

    def _api_crops(self, req: Request) -> Ack:
        p = params(req)
        offset, limit = _int(p, "offset", 0), _int(p, "limit", CROPS_PAGE)
        if limit < 1 or limit > CROPS_MAX or offset < 0:
            raise LabelerError(
                f"limit/offset: need 1 <= limit <= {CROPS_MAX} and offset >= 0, got {limit}/{offset}"
            )
        store = self.core.store
        if p.get("job"):
            job = self.core.queue.get(p["job"])
            samples = [(s.proposal_id, s.label, s.source, s.confidence) for s in job.samples]
        elif p.get("ids"):
            ids = [i for i in p["ids"].split(",") if i]
            store.check_ids(ids)
            samples = [
                (r.proposal_id, r.label, r.label_source, r.label_confidence) for r in store.query(ids=ids)
            ]
        else:
            raise LabelerError("crops: give job=<job id> or ids=<id,id,...>")
        page = samples[offset : offset + limit]
        recs = {r.proposal_id: r for r in store.query(ids=[s[0] for s in page])} if page else {}
        items = []
        for pid, lab, src, conf in page:
            r = recs[pid]
            rgb, dep = store.crops(r)
            items.append(
                {
                    "proposal_id": pid,
                    "label": lab,
                    "source": src,
                    "confidence": conf,
                    "depth_scale": r.depth_scale,
                    "box": list(r.box),
                    "rgb": rgb,
                    "depth": dep,
                }
            )
        nxt = offset + len(page) if offset + len(page) < len(samples) else None
        self.count("crops_served", len(items))
        return Ack(
            ok=True,
            data={
                "job_id": p.get("job"),
                "total": len(samples),
                "offset": offset,
                "next_offset": nxt,
                "items": items,
            },
        )

    def _api_propagate(self, req: Request) -> Ack:
        p = params(req)
        enq, ctl = _int(p, "enqueue"), _int(p, "controlled")
        rep = self.core.propagate(
            _float(p, "tau"),
            enqueue=None if enq is None else bool(enq),
            controlled=None if ctl is None else bool(ctl),
        )
        return Ack(ok=True, detail=f"assigned {rep['n_assigned']} of {rep['n_proposals']}", data=rep)

    def _api_enqueue(self, req: Request) -> Ack:
        p = params(req)
        job = self.core.enqueue_job(_float(p, "eta"), p.get("preset") or None, p.get("arch") or None)
        return Ack(ok=True, detail=f"queued {job.job_id}", data={"job": _job_summary(job)})

    def _api_suggest(self, req: Request) -> Ack:
        p = params(req)
        return Ack(ok=True, data={"items": self.core.suggest(_int(p, "n", 20), p.get("video") or None)})

    def _api_report(self, req: Request) -> Ack:
        return Ack(ok=True, data=self.core.report())

    def _api_capture(self, req: Request) -> Ack:
        """video, label (empty clears): what a training video was recorded with (controlled capture)."""
        p = params(req)
        (video,) = self._need(p, "video")
        return Ack(ok=True, data=self.core.capture(video, p.get("label") or None))

    def _api_jobs(self, req: Request) -> Ack:
        p = params(req)
        return Ack(ok=True, data={"jobs": self.core.queue.list(p.get("state") or None)})

    # --- job queue --------------------------------------------------------------------------------------
    def _job_ack(self, job: TrainJob | None, what: str) -> Ack:
        if job is not None:
            self._publish(job)
        return Ack(ok=True, detail=what, data={"job": None if job is None else job.model_dump(mode="json")})

    def _need(self, p: dict[str, str], *names: str) -> list[str]:
        missing = [n for n in names if not p.get(n)]
        if missing:
            raise QueueError(f"{missing[0]}: missing parameter")
        return [p[n] for n in names]

    def _q_claim(self, req: Request) -> Ack:
        p = params(req)
        (trainer,) = self._need(p, "trainer")
        job = self.core.queue.claim(trainer, _float(p, "lease_s"))
        return self._job_ack(job, "claimed" if job else "no job")

    def _q_heartbeat(self, req: Request) -> Ack:
        p = params(req)
        job_id, trainer = self._need(p, "job", "trainer")
        return Ack(
            ok=True,
            data={"job": _job_summary(self.core.queue.heartbeat(job_id, trainer, _float(p, "lease_s")))},
        )

    def _q_complete(self, req: Request) -> Ack:
        p = params(req)
        job_id, trainer, model = self._need(p, "job", "trainer", "model")
        return self._job_ack(self.core.queue.complete(job_id, trainer, model), "done")

    def _q_fail(self, req: Request) -> Ack:
        p = params(req)
        job_id, trainer = self._need(p, "job", "trainer")
        job = self.core.queue.fail(job_id, trainer, p.get("error", ""), bool(_int(p, "requeue", 0)))
        return self._job_ack(job, job.state)


class LabelerClient:
    """The other side of the API (CLI, trainer): typed helpers over Bus.request; raises on ok=False."""

    def __init__(self, bus: Bus, timeout: float | None = None):
        self.bus, self.keys, self.timeout = bus, bus.keys, timeout

    def call(
        self, key: str, body: Message | None = None, timeout: float | None = None, **kw: Any
    ) -> dict[str, Any]:
        ack = self.bus.request_one(selector(key, **kw), body, Ack, timeout or self.timeout)
        if not ack.ok:
            raise LabelerError(ack.detail)
        return ack.data

    def api(
        self, verb: str, body: Message | None = None, timeout: float | None = None, **kw: Any
    ) -> dict[str, Any]:
        return self.call(self.keys.labeler_api(verb), body, timeout, **kw)

    def queue(self, verb: str, **kw: Any) -> dict[str, Any]:
        return self.call(self.keys.job_queue(verb), None, None, **kw)

    def label(
        self, ids: list[str], label: str | None, source: str = "manual", user: str = ""
    ) -> dict[str, Any]:
        return self.api("label", LabelEvent(proposal_ids=ids, label=label, source=source, user=user))  # type: ignore[arg-type]

    def crops(self, job_id: str, page: int = CROPS_PAGE):
        """Every (sample dict with rgb/depth arrays) of a job, page by page."""
        offset: int | None = 0
        while offset is not None:
            d = self.api("crops", job=job_id, offset=offset, limit=page)
            yield from d["items"]
            offset = d["next_offset"]

    def claim(self, trainer: str, lease_s: float | None = None) -> TrainJob | None:
        d = self.queue("claim", trainer=trainer, lease_s=lease_s)
        return None if d["job"] is None else TrainJob.model_validate(d["job"])


def make_node(cfg: LabelerConfig, bus: Bus | None = None) -> LabelerNode:
    from common.bus import open_bus

    return LabelerNode(bus or open_bus(cfg.bus), cfg)


def wait_for(pred, timeout: float = 5.0, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())
