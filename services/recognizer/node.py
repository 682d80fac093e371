"""Recognizer node: proposals in, SemanticResult out; the feature queryable; model hot swap and rollback.

Inputs / outputs (keys from common/keys.py):

- ``<prefix>/cam/<camera>/proposals`` (ProposalSet) -> ``<prefix>/cam/<camera>/semantic`` (SemanticResult), one per
  frame. Keep-newest by default: when the node falls behind, older sets are skipped and counted (`skipped`).
- ``<prefix>/recognizer/<instance>/features`` queryable: FeatureRequest -> FeatureReply ([fc7_RGB, fc7_D], float16).
  Live frames first: requests are answered on a thread of their own at a lower OS priority
  (``feature_nice``), and each batch waits (at most ``feature_yield_s``) while a frame is being recognised
  (`LiveFirst`), so a labeler recomputing every stored proposal's features after a deploy does not make the
  live stream drop frames.
- ``<prefix>/models/announce`` (ModelAnnouncement): ``deploy`` fetches the weights by `fetch_key`, loads them in a
  background thread beside the running model and stages them; the main loop switches between two frames, so no
  message is lost and the only pause is the batch in flight. ``rollback`` returns to the previous version (or
  the named one). ``registered`` is ignored.
- ``<prefix>/recognizer/<instance>/control`` queryable: ``?action=rollback[;version=V]``, ``?action=status``,
  ``?action=deploy;version=V[;fetch_key=K]``; reply `Ack` whose data is a `RecognizerState`
  (common/protocols/control.py: `ControlClient` and the server).

Weights come from the trainer's registry through `common.protocols.registry.RegistryClient` (chunked,
size and sha256 checked before loading: the announced sha256, else the registry's);
``keys.model_fetch("deployed")`` gives the registry's deployed version (asked once at start). Nothing is
loaded unless a ``model_trust.trusted_keys`` key signed it (common/signing.py): an announcement must name a
weights key under ``keys.model_fetch`` and carry a valid signature (checked before fetching); a control
request or the start-up fetch uses the registry record's signature; the downloaded bytes must then match the
signed sha256 and size. Anything else is logged, counted (``models_refused``) and ignored. The feature
queryable is `common.protocols.features`' server: a request that does not decode gets a FeatureReply whose
``error`` names the field.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any, Literal

import numpy as np
from pydantic import Field

from common.bus import Bus, BusError, Delivery, Publisher
from common.config import ServiceConfig
from common.dataflow import INSTANCE, Input, Output, Queries, Serves, cfg
from common.messages import (
    Ack,
    FeatureReply,
    FeatureRequest,
    ModelAnnouncement,
    ProposalSet,
    RegistryRecord,
    RegistryVersion,
    SemanticResult,
    WeightsChunk,
    WeightsChunkRequest,
)
from common.protocols import control
from common.protocols import features as feature_protocol
from common.protocols.control import ControlClient, ControlReply, RecognizerState
from common.protocols.registry import RegistryClient
from common.service import Service, lower_thread_priority
from common.signing import ModelTrust, SignatureError, check_blob
from services.recognizer.core import ModelSlot, Recognizer, RecognizerConfig
from services.recognizer.priority import LiveFirst


class RecognizerNodeConfig(ServiceConfig):
    camera: str = Field("*", description="camera id to serve, '*' for every camera")
    net: RecognizerConfig = Field(
        default_factory=RecognizerConfig, description="model and inference settings"
    )
    keep_newest: bool = Field(True, description="skip older proposal sets when behind (else queue them all)")
    queue_depth: int = Field(64, ge=1, description="proposal sets buffered when keep_newest is false")
    follow_announcements: bool = Field(True, description="hot-swap to models the trainer announces")
    fetch_deployed_on_start: bool = Field(
        True, description="ask the registry for its deployed model at start"
    )
    deployed_check_s: float = Field(
        10.0,
        ge=0,
        description="ask the registry this often which model it deployed; a change no announcement brought is "
        "followed (0 = only at start)",
    )
    fetch_timeout_s: float = Field(30.0, gt=0, description="per chunk query")
    model_trust: ModelTrust = Field(
        default_factory=ModelTrust, description="whose signed models to load (common/signing.py)"
    )
    serve_features: bool = True
    feature_yield_s: float = Field(
        0.5,
        ge=0,
        description="a feature batch waits at most this long for the live stream to pause (0: never waits)",
    )
    feature_quiet_s: float = Field(
        0.0, ge=0, description="... the stream has paused once no frame has ended for this long"
    )
    feature_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="the feature thread's nice increment: bulk requests take the CPU live frames leave (0: off)",
    )

    @property
    def proposals_delivery(self) -> str:
        return "latest" if self.keep_newest else "reliable"


FEATURE_JOB_TIMEOUT_S = 300.0  # a handler gives up on the feature thread (a stopping node) after this long


class RecognizerNode(Service):
    name = "recognizer"
    config_class = RecognizerNodeConfig
    ports = (
        Input("proposals", ProposalSet, cfg("proposals_delivery"), camera=cfg("camera"), doc="keep_newest"),
        Output("semantic", SemanticResult, Delivery.LATEST, camera=cfg("camera"), doc="camera of the set"),
        Input(
            "model_announce", ModelAnnouncement, Delivery.NEWEST, doc="when follow_announcements; newest wins"
        ),
        Serves("features", FeatureRequest, FeatureReply, instance=INSTANCE, doc="when serve_features"),
        Serves("recognizer_control", None, Ack, instance=INSTANCE, doc="?action=status|rollback|deploy"),
        Queries(
            "model_fetch",
            WeightsChunkRequest,
            WeightsChunk,
            doc="the announced fetch_key; 'deployed' at start",
        ),
        Queries(
            "model_registry_api",
            RegistryVersion,
            RegistryRecord,
            verb=("show",),
            doc="the deployed version, every deployed_check_s",
        ),
    )

    def __init__(self, bus: Bus, config: RecognizerNodeConfig, core: Recognizer | None = None):
        super().__init__(bus, config)
        self.config: RecognizerNodeConfig = config
        self.core = core or Recognizer(config.net)
        self._semantic: dict[str, Publisher[SemanticResult]] = {}
        self._jobs: queue.Queue[ModelAnnouncement | None] = queue.Queue()
        self._loader: threading.Thread | None = None
        # loaded versions kept for an instant rollback (active + previous)
        self._slots: dict[str, ModelSlot] = {}
        self.swap_log: list[dict[str, Any]] = []
        self.max_frame_ms = 0.0
        self.registry = RegistryClient(bus, config.fetch_timeout_s)  # weights download
        self._registry_deployed: str | None = None  # the registry's deployed version as last heard
        self._deployed_known = False  # a first check only learns it (unless the start fetch already did)
        self.model_verifier = config.model_trust.verifier(bus.keys.prefix)
        self.live_first = LiveFirst(config.feature_yield_s, config.feature_quiet_s)
        # feature requests are answered on one thread of their own, at a lower priority (feature_nice)
        self._feature_jobs: queue.Queue[tuple[FeatureRequest, Future] | None] = queue.Queue()
        self._feature_thread: threading.Thread | None = None

    # --- setup ---------------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg = self.config
        if not cfg.model_trust.trusted_keys and not cfg.model_trust.allow_unsigned:
            self.log.warning("model_trust.trusted_keys is empty: no model will be loaded from the registry")
        delivery = Delivery(cfg.proposals_delivery)
        depth = 1 if cfg.keep_newest else cfg.queue_depth
        self.proposals = self.input(self.keys.proposals(cfg.camera), ProposalSet, delivery, depth=depth)
        if cfg.follow_announcements:
            # newest of each publisher wins: a burst costs one fetch, and never waits in Zenoh's threads
            self.announcements = self.input(
                self.keys.model_announce(), ModelAnnouncement, Delivery.NEWEST, depth=16
            )
            self._loader = threading.Thread(
                target=self._announcement_loop, name="recognizer-loader", daemon=True
            )
            self._loader.start()
        if cfg.serve_features:
            self._feature_thread = threading.Thread(
                target=self._feature_loop, name="recognizer-features", daemon=True
            )
            self._feature_thread.start()
            serve = feature_protocol.server(
                self.bus.codec,
                self._on_features,
                lambda: self.core.model_version,
                on_refused=self.record_error,
            )
            self.serve(self.keys.features(self.instance), serve)
        self.serve(
            self.keys.recognizer_control(self.instance),
            control.server(self._state, self._on_rollback, self._on_deploy),
        )
        self._remember(self.core.active)

    def teardown(self) -> None:
        self._jobs.put(None)
        self._feature_jobs.put(None)
        if self._loader is not None:
            self._loader.join(timeout=5.0)
        if self._feature_thread is not None:
            self._feature_thread.join(timeout=5.0)

    def _publisher(self, camera: str) -> Publisher[SemanticResult]:
        pub = self._semantic.get(camera)
        if pub is None:
            pub = self.output(self.keys.semantic(camera), SemanticResult, Delivery.LATEST)
            self._semantic[camera] = pub
        return pub

    # --- main loop -----------------------------------------------------------------------------------
    def loop(self) -> None:
        for pset in self.receive(self.proposals):
            with self.handling(pset), self.live_first.live():
                self.handle(pset)
            self.skipped = self.proposals.stats.dropped + self.proposals.stats.lost

    def handle(self, pset: ProposalSet) -> SemanticResult:
        t0 = time.perf_counter()
        before = self.core.active.version
        result = self.core.recognize(pset)  # a staged model becomes active here, between two frames
        if result.model_version != before:
            self.swap_log.append(
                {"from": before, "to": result.model_version, "seq": pset.seq, "stamp": time.time()}
            )
            self.log.info(
                "switched model %s -> %s at %s seq %d", before, result.model_version, pset.camera_id, pset.seq
            )
        self._publisher(pset.camera_id).put(result)
        ms = (time.perf_counter() - t0) * 1e3
        self.max_frame_ms = max(self.max_frame_ms, ms)
        self.count("frames")
        self.count("proposals", len(result.results))
        self.count("unusable", sum(not r.usable for r in result.results))
        return result

    def status(self):  # type: ignore[override]
        st = super().status()
        st.counters.update(
            model_is_default=float(self.core.active.is_default),
            swaps=float(self.core.counters.get("swaps", 0)),
            max_frame_ms=self.max_frame_ms,
            feature_batches_waited=float(self.live_first.waits),
            feature_batches_ran_beside=float(self.live_first.timeouts),
        )
        st.counters[f"model:{self.core.active.version}"] = 1.0
        return st

    # --- features ------------------------------------------------------------------------------------
    def _on_features(self, msg: FeatureRequest) -> FeatureReply:
        fut: Future[FeatureReply] = Future()
        self._feature_jobs.put((msg, fut))
        return fut.result(timeout=FEATURE_JOB_TIMEOUT_S)

    def _feature_loop(self) -> None:
        if self.config.feature_nice and not lower_thread_priority(self.config.feature_nice):
            self.log.info("feature thread: the OS does not lower a thread's priority here")
        while (job := self._feature_jobs.get()) is not None:
            msg, fut = job
            try:
                fut.set_result(self._features(msg))
            except BaseException as e:  # the request's handler raises it (logged and answered there)
                fut.set_exception(e)

    def _features(self, msg: FeatureRequest) -> FeatureReply:
        try:
            feats, version, dims = self.core.features_with_version(
                msg.rgb_crops, msg.depth_crops, msg.depth_scale, between=self.live_first.wait
            )
        except ValueError as e:
            self.record_error(f"features: {e}")
            return FeatureReply(
                request_id=msg.request_id,
                model_version=self.core.model_version,
                features=np.zeros((0, 0), np.float16),
                block_dims=(0, 0),
                error=str(e),
            )
        self.count("feature_requests")
        self.count("feature_crops", len(feats))
        return FeatureReply(request_id=msg.request_id, model_version=version, features=feats, block_dims=dims)

    # --- models --------------------------------------------------------------------------------------
    def _remember(self, slot: ModelSlot) -> None:
        self._slots[slot.version] = slot
        keep = {self.core.active.version, slot.version}
        if self.core.previous is not None:
            keep.add(self.core.previous.version)
        for v in list(self._slots):
            if v not in keep:
                del self._slots[v]

    def _fetch_deployed(self) -> None:
        """At start: adopt the registry's deployed model when a registry answers (else keep the default)."""
        self._deployed_known = True  # from now on every deployed version the checks see is followed
        try:
            blob, record = self.registry.fetch_bytes(self.keys.model_fetch("deployed"))
        except BusError as e:
            self.log.info("no deployed model fetched at start (%s); running %s", e, self.core.active.version)
            return
        try:
            self._verify_weights(record, blob)
        except SignatureError as e:
            self._refuse(f"deployed model: {e}")
            return
        slot = self.core.load_slot(blob, version=record.version or None)
        self._remember(slot)
        self.core.stage(slot)
        self._registry_deployed = record.version or None
        self.log.info("staged the registry's deployed model %s", slot.version)

    def _check_deployed(self) -> None:
        """Follow the registry's deployed version when it changed and no announcement said so: an announcement
        is sent once, and a link that dropped while a loaded machine stalled past the lease loses it. Only a
        change is followed, so a rollback asked of this recognizer alone is not undone."""
        try:
            version = self.registry.show("deployed").version
        except BusError as e:  # no registry, or nothing deployed yet
            self.log.debug("deployed check: %s", e)
            return
        # fetch_deployed_on_start off: what is deployed now is not ours to follow
        if not self._deployed_known:
            self._deployed_known, self._registry_deployed = True, version
        elif version != self._registry_deployed:
            self._registry_deployed = version
            if version != self.core.active.version:
                self.count("deploys_caught_up")
                self.log.info(
                    "the registry deployed %s without an announcement reaching us: following", version
                )
                self._fetch(version, "deploy", {})

    def _announcement_loop(self) -> None:
        if self.config.fetch_deployed_on_start:
            with self.handling("fetch deployed"):
                self._fetch_deployed()
        next_check = time.monotonic()  # the first check at once
        while self.running:
            ann = self.announcements.recv(0.2)
            if ann is None and self.config.deployed_check_s > 0 and time.monotonic() >= next_check:
                next_check = time.monotonic() + self.config.deployed_check_s
                with self.handling("deployed check"):
                    self._check_deployed()
            if ann is not None:
                refusal = self.model_verifier.screen(ann, self.keys.model_fetch(ann.version or "deployed"))
                if refusal and ann.action != "registered":
                    self._refuse(f"model_announce: {refusal}")
                    continue
                if ann.action == "deploy" and ann.version:  # a trusted announcement: the registry's word
                    self._deployed_known, self._registry_deployed = True, ann.version
            else:
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    continue
                if job is None:
                    return
                ann = job
            with self.handling(ann):
                try:
                    self.apply_announcement(ann)
                except SignatureError as e:
                    self._refuse(f"model {ann.version}: {e}")

    def _refuse(self, why: str) -> None:
        self.count("models_refused")
        self.record_error(why)
        self.log.warning("refused a model: %s", why)

    def _verify_weights(self, signed: Any, blob: bytes) -> None:
        """The statement (announcement or registry record) verifies with a trusted key and names these bytes."""
        self.model_verifier.check(signed)
        if not self.config.model_trust.allow_unsigned:
            check_blob(blob, signed)

    def apply_announcement(self, ann: ModelAnnouncement) -> str:
        """Load (fetching if needed) and stage the announced version; returns what was done. Runs off the main loop."""
        if ann.action == "registered":
            return "ignored: registered only"
        active = self.core.active
        if ann.action == "rollback" and not ann.version:
            prev = self.core.rollback()
            self._remember(prev)
            return f"staged rollback to {prev.version}"
        if ann.version == active.version:
            return f"already running {ann.version}"
        slot = self._slots.get(ann.version)
        if slot is None:
            t0 = time.perf_counter()
            key = ann.fetch_key or self.keys.model_fetch(ann.version)
            self.model_verifier.check_fetch_key(key)
            blob, record = self.registry.fetch_bytes(key, ann.sha256)
            # a bus announcement was verified before the fetch; a control request has only the registry's word
            signed = ann if ann.signature else record
            if signed.version != ann.version and not self.config.model_trust.allow_unsigned:
                raise SignatureError(f"the registry sent {signed.version!r} for {ann.version!r}")
            self._verify_weights(signed, blob)
            slot = self.core.load_slot(blob, version=ann.version)
            slot.meta.setdefault("rgb_init", ann.rgb_init)
            self.count("models_loaded")
            self.log.info(
                "loaded %s (%d bytes) in %.0f ms", ann.version, len(blob), (time.perf_counter() - t0) * 1e3
            )
        self._remember(slot)
        self.core.stage(slot)
        return f"staged {ann.action} to {slot.version}"

    def _state(self) -> RecognizerState:
        core = self.core
        return RecognizerState(
            instance=self.instance,
            model_version=core.active.version,
            model_is_default=core.active.is_default,
            previous=core.previous.version if core.previous else None,
            arch=core.active.model.arch,
            classes=core.active.classes,
        )

    def _fetch(self, version: str, action: str, params: Mapping[str, str]) -> None:
        """A version not loaded here: fetched like an announced one, in the loader thread."""
        self._jobs.put(
            ModelAnnouncement(
                version=version,
                action=action,  # type: ignore[arg-type]
                arch=self.core.active.model.arch,
                classes=self.core.active.classes,
                fetch_key=params.get("fetch_key", ""),
            )
        )

    def _on_rollback(self, params: Mapping[str, str]) -> str:
        version = params.get("version", "")
        if version and version in self._slots:
            self._remember(self._slots[version])
            self.core.stage(self._slots[version])
            return f"staged rollback to {version}"
        if version:
            self._fetch(version, "rollback", params)
            return f"fetching {version} for rollback"
        prev = self.core.rollback()  # ValueError when there is none: refused
        self._remember(prev)
        return f"staged rollback to {prev.version}"

    def _on_deploy(self, params: Mapping[str, str]) -> str:
        version = params.get("version", "")
        if not version:
            raise ValueError("deploy: parameter 'version' is required")
        self._fetch(version, "deploy", params)
        return f"fetching {version}"


def request_rollback(
    bus: Bus, instance: str = "*", version: str = "", timeout: float = 5.0
) -> list[ControlReply]:
    """Ask running recognizers to roll back; returns one reply per recognizer that answered."""
    return ControlClient(bus, timeout).rollback(instance, version)


def announce_rollback(
    bus: Bus, version: str = "", arch: Literal["paper", "lite"] = "lite", classes: list[str] | None = None
) -> ModelAnnouncement:
    ann = ModelAnnouncement(version=version, action="rollback", arch=arch, classes=list(classes or []))
    bus.publisher(bus.keys.model_announce(), ModelAnnouncement).put(ann)
    return ann
