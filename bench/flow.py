"""`weaksight bench flow burst|restart`: reliable delivery under a flood and across a labeler kill -9.

Every service is a real OS process on loopback (a router, the labeler, and for `restart` a bridge, the
segmenter and a recognizer); the bench process publishes, taps and asks like any other participant.

* ``burst``: a 4 fps ProposalSet stream to the labeler; in the middle, a separate process publishes 2,000
  small valid messages as fast as it can on one key (``--key announce``: ModelAnnouncements, as the attack
  of issue 15; ``--key proposals``: 2,000 one-proposal ProposalSets, every one of which must be stored). A
  querier asks the labeler API (`report`) every 0.1 s throughout. Figures: reliable messages lost (proposals
  sent minus proposals stored), API latency (median, p99, max, answers slower than 1 s, unanswered), and the
  labeler's inbox counters (spilled, coalesced, overflow).
* ``restart``: bridge (synthetic, 4 fps) -> segmenter (outbox on) -> labeler + recognizer (features). The
  labeler is killed with SIGKILL mid-stream and started again ``--down`` seconds later on the same store.
  By default the recognizer starts only after the restart, so every proposal stored before the kill is
  still waiting for features when the labeler dies (the case whose features were never computed).
  After the stream the bench waits for the outbox to drain and every feature to be computed. Figures:
  proposal sets lost (sets the bench tapped whose proposals are not all in the store), proposals the
  segmenter published minus those stored, proposals without features, the outbox's counters.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from bench.procs import free_port, spawn, stop_all
from common.bus import BusConfig, BusError, Delivery, ZenohBus
from common.messages import Ack, ModelAnnouncement, ProposalSet, ServiceStatus, new_id
from common.report import print_table, write_report

app = typer.Typer(
    help="Reliable delivery: a 2,000-message burst, and a labeler kill -9.", no_args_is_help=True
)
PY = [sys.executable, "-m", "weaksight.cli"]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
START_TIMEOUT_S = 180.0  # fresh processes import torch and compile numba kernels on a busy machine


def _wait_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the router did not listen on {port} within {timeout:.0f} s") from None
            time.sleep(0.1)


class Cluster:
    """A router and services as OS processes, their logs in one folder; everything killed at the end."""

    def __init__(self, root: Path):
        self.root = root
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        # clients of one router, as the multi-host deployment: all of a service's traffic on one link
        self.flags = ["--connect", self.endpoint, "--no-multicast", "--mode", "client"]
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("router", [*PY, "router", "--listen", self.endpoint, "--no-multicast"])
        _wait_port(int(self.endpoint.rsplit(":", 1)[1]), 60.0)  # clients do not retry their first connect
        self.bus = ZenohBus(BusConfig(mode="client", connect=[self.endpoint], multicast_scouting=False))

    def start(self, name: str, args: list[str]) -> None:
        self.procs[name] = spawn(args, self.root / f"{name}.log", ENV)

    def service(self, name: str, *args: str) -> None:
        self.start(name, [*PY, name, "run", *self.flags, "--instance", f"bench-{name}", *args])

    def wait_alive(self, *names: str, timeout: float = START_TIMEOUT_S) -> float:
        t0 = time.monotonic()
        while True:
            alive = {k.split("/")[-2] for k in self.bus.alive(self.bus.keys.alive(), timeout=0.5)}
            if set(names) <= alive:
                return time.monotonic() - t0
            for n in names:
                if n in self.procs and self.procs[n].poll() is not None:
                    raise RuntimeError(f"{n} exited with {self.procs[n].returncode}; see {self.root / n}.log")
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(f"{sorted(set(names) - alive)} not alive after {timeout:.0f} s")
            time.sleep(0.2)

    def status(self, name: str) -> ServiceStatus | None:
        try:
            return self.bus.request_one(self.bus.keys.status(name, f"bench-{name}"), None, ServiceStatus, 5.0)
        except BusError:
            return None

    def api(self, verb: str, timeout: float = 5.0) -> Ack | None:
        try:
            return self.bus.request_one(self.bus.keys.labeler_api(verb), None, Ack, timeout)
        except BusError:
            return None

    def kill9(self, name: str) -> None:
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait()

    def close(self) -> None:
        stop_all(reversed(list(self.procs.values())))
        self.bus.close()


def _wait(cond: Any, timeout: float, every: float = 0.5) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(every)
    return bool(cond())


def _counters(st: ServiceStatus | None, *names: str) -> dict[str, float]:
    if st is None:
        return {}
    return {k.replace("weaksight/", ""): v for k, v in st.counters.items() if any(n in k for n in names)}


class _Querier:
    """Asks the labeler API every `every` s in its own thread; keeps each answer's latency (None: none)."""

    def __init__(self, cluster: Cluster, every: float = 0.1):
        self.cluster, self.every = cluster, every
        self.latencies: list[float | None] = []
        self.answered_at: list[float] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            t0 = time.perf_counter()
            ack = self.cluster.api("report", timeout=5.0)
            ok = ack is not None and ack.ok
            self.latencies.append(time.perf_counter() - t0 if ok else None)
            if ok:
                self.answered_at.append(time.perf_counter())
            self.stop.wait(self.every)

    def figures(self) -> dict[str, Any]:
        self.stop.set()
        self.thread.join(10)
        got = np.array([x for x in self.latencies if x is not None])
        return {
            "api_queries": len(self.latencies),
            "api_unanswered": sum(x is None for x in self.latencies),
            "api_over_1s": int((got > 1.0).sum()),
            "api_median_ms": round(float(np.median(got)) * 1e3, 1) if len(got) else None,
            "api_p99_ms": round(float(np.percentile(got, 99)) * 1e3, 1) if len(got) else None,
            "api_max_ms": round(float(got.max()) * 1e3, 1) if len(got) else None,
            # the longest time without an answer: a stalled API shows here even when queries time out
            "api_longest_gap_s": round(float(np.diff(self.answered_at).max()), 2)
            if len(self.answered_at) > 1
            else None,
        }


def _burst_messages(key: str, n: int) -> tuple[str, list[Any]]:
    from common.keys import Keys
    from synth.proposals import fake_proposal_set

    k = Keys()
    if key == "announce":
        msgs = [
            ModelAnnouncement(version=f"burst{i}", action="registered", arch="lite", classes=["a", "b"])
            for i in range(n)
        ]
        return k.model_announce(), msgs
    if key == "proposals":
        msgs = []
        for i in range(n):
            pset, _ = fake_proposal_set(i, n=1, camera="burst", video="burst")
            pset.set_id = new_id()
            msgs.append(pset)
        return k.proposals("burst"), msgs
    raise typer.BadParameter(f"--key: expected announce or proposals, got {key!r}")


@app.command("publish-burst", hidden=True)
def publish_burst(endpoint: str, key: str = "announce", n: int = 2000, ready: Path | None = None) -> None:
    """(helper process) Publish `n` messages on one key as fast as possible, BLOCK, then linger."""
    zkey, msgs = _burst_messages(key, n)
    bus = ZenohBus(BusConfig(mode="client", connect=[endpoint], multicast_scouting=False))
    pub = bus.publisher(zkey, type(msgs[0]), Delivery.RELIABLE)
    payloads = [pub.encode(m) for m in msgs]
    time.sleep(1.0)  # routes to the labeler's subscription
    if ready is not None:
        ready.write_text("go")
    t0 = time.perf_counter()
    for p in payloads:
        pub.put_payload(p)
    print(f"published {n} in {time.perf_counter() - t0:.4f} s ({sum(map(len, payloads))} bytes)", flush=True)
    time.sleep(3.0)  # let the last samples leave before the session closes
    bus.close()


def run_burst(
    key: str = "announce", n: int = 2000, seconds: float = 10.0, fps: float = 4.0
) -> dict[str, Any]:
    from synth.proposals import fake_proposal_set

    root = Path(tempfile.mkdtemp(prefix="ws-bench-flow-burst-"))
    cl = Cluster(root)
    try:
        cl.service(
            "labeler", "--set", f"store={root / 'store'}", "--set", "web=false", "--set", "features=false"
        )
        cl.wait_alive("labeler")
        stream = cl.bus.publisher(cl.bus.keys.proposals("bench"), ProposalSet, Delivery.RELIABLE)
        time.sleep(1.0)
        querier = _Querier(cl)
        burst_at, sent, expected = seconds / 3, 0, 0
        burst_proc, t0 = None, time.monotonic()
        while time.monotonic() - t0 < seconds:
            if burst_proc is None and time.monotonic() - t0 >= burst_at:
                args = [
                    sys.executable,
                    "-m",
                    "bench.flow",
                    "publish-burst",
                    cl.endpoint,
                    "--key",
                    key,
                    "--n",
                    str(n),
                ]
                burst_proc = subprocess.Popen(args, env=ENV, stdout=subprocess.PIPE, text=True)
            pset, _ = fake_proposal_set(sent, n=3, camera="bench", video="stream")
            pset.set_id = new_id()
            stream.put(pset)
            sent, expected = sent + 1, expected + len(pset.proposals)
            time.sleep(max(0.0, t0 + sent / fps - time.monotonic()))
        burst_out, _ = burst_proc.communicate(timeout=120) if burst_proc else ("", None)
        if key == "proposals":
            expected += n
        stored = lambda: (cl.api("report") or Ack(ok=False)).data.get("n_proposals", -1)  # noqa: E731
        drained = _wait(lambda: stored() >= expected, 120)
        api = querier.figures()
        st = cl.status("labeler")
        n_stored = stored()
        return {
            "key": key,
            "burst_messages": n,
            "burst_publisher": burst_out.strip(),
            "stream_sets": sent,
            "reliable_proposals_sent": expected,
            "reliable_proposals_stored": n_stored,
            "reliable_lost": expected - n_stored,
            "drained": drained,
            **api,
            "labeler_counters": _counters(st, "spilled", "overflow", "coalesced", "lost", "busy"),
            "labeler_errors": None if st is None else st.errors,
            "logs": str(root),
        }
    finally:
        cl.close()


def run_restart(
    seconds: float = 30.0,
    fps: float = 4.0,
    kill_at: float = 10.0,
    down: float = 2.0,
    late_recognizer: bool = True,
) -> dict[str, Any]:
    from services.labeler.store import ProposalStore

    root = Path(tempfile.mkdtemp(prefix="ws-bench-flow-restart-"))
    cl = Cluster(root)
    store = root / "store"
    labeler = ["--set", f"store={store}", "--set", "web=false"]
    try:
        recognizer = ["--set", "net.arch=lite", "--set", "net.device=cpu"]
        if not late_recognizer:
            cl.service("recognizer", *recognizer)
        cl.service("labeler", *labeler)
        cl.service("segmenter", "--set", f"outbox={root / 'outbox'}")
        cl.wait_alive("labeler", "segmenter", *(() if late_recognizer else ("recognizer",)))
        tap = cl.bus.subscribe(cl.bus.keys.proposals("*"), ProposalSet, Delivery.RELIABLE, depth=4096)
        time.sleep(1.0)
        frames = int(seconds * fps)
        source = "synthetic:frames=16,width=320,height=240,objects=4"
        cl.start(
            "bridge",
            [*PY, "bridge", "run", *cl.flags, "--source", source, "--rate", str(fps), "--loop"]
            + ["--max-frames", str(frames), "--camera-id", "bench"],
        )
        sets: dict[str, list[str]] = {}
        t_first = None
        killed = down_s = waiting_at_kill = None
        deadline = time.monotonic() + seconds + START_TIMEOUT_S
        while cl.procs["bridge"].poll() is None and time.monotonic() < deadline:
            m = tap.recv(0.2)
            if m is not None and m.proposals:
                sets[m.set_id] = [p.proposal_id for p in m.proposals]
                t_first = t_first or time.monotonic()
            if t_first and killed is None and time.monotonic() - t_first >= kill_at:
                waiting_at_kill = (cl.api("report") or Ack(ok=False)).data.get("features_missing")
                cl.kill9("labeler")
                killed = time.monotonic()
                time.sleep(down)
                cl.service("labeler", *labeler)
                cl.wait_alive("labeler")
                down_s = round(time.monotonic() - killed, 2)
                if late_recognizer:  # features only now: every proposal stored before the kill was waiting
                    cl.service("recognizer", *recognizer)
        while (m := tap.recv(1.0)) is not None:
            if m.proposals:
                sets[m.set_id] = [p.proposal_id for p in m.proposals]
        cl.wait_alive("labeler", "recognizer")
        seg = lambda: cl.status("segmenter")  # noqa: E731
        drained = _wait(lambda: (s := seg()) is not None and s.counters.get("outbox.pending", 1) == 0, 120)
        report = lambda: (cl.api("report") or Ack(ok=False)).data  # noqa: E731
        featured = _wait(lambda: report().get("features_missing", -1) == 0, 300, 1.0)
        rep, seg_st, lab_st = report(), seg(), cl.status("labeler")
        cl.procs["labeler"].terminate()
        cl.procs["labeler"].wait(30)
        ps = ProposalStore(store, create=False)
        have = {r.proposal_id for r in ps.query()}
        ps.close()
        lost_sets = [s for s, ids in sets.items() if not set(ids) <= have]
        published = int(seg_st.counters.get("proposals", 0)) if seg_st else -1
        return {
            "frames": frames,
            "sets_tapped": len(sets),
            "labeler_killed_at_s": kill_at,
            "labeler_restarted_after_s": down,
            "labeler_down_s": down_s,  # kill -9 -> the new process's liveliness token
            "proposals_waiting_for_features_at_kill": waiting_at_kill,
            "late_recognizer": late_recognizer,
            "proposal_sets_lost": len(lost_sets),
            "proposals_published": published,
            "proposals_stored": len(have),
            "proposals_lost": published - len(have) if published >= 0 else None,
            "proposals_without_features": rep.get("features_missing"),
            "outbox_drained": drained,
            "features_complete": featured,
            "outbox": _counters(seg_st, "outbox."),
            "labeler_counters": _counters(
                lab_st, "features_resumed", "features_computed", "spilled", "overflow"
            ),
            "logs": str(root),
        }
    finally:
        cl.close()


JsonOpt = Annotated[Path | None, typer.Option("--json", help="write the figures as JSON here")]


def _show(name: str, figures: dict[str, Any], json: Path | None, settings: dict[str, Any]) -> None:
    flat = {}
    for k, v in figures.items():
        if isinstance(v, dict):
            flat.update({f"{k}.{a}": b for a, b in v.items()})
        else:
            flat[k] = v
    print_table(f"bench flow {name}", [{"figure": k, "value": v} for k, v in flat.items()])
    write_report(json, f"flow-{name}", figures, settings)


@app.command("burst")
def burst(
    key: Annotated[str, typer.Option(help="announce | proposals")] = "announce",
    n: Annotated[int, typer.Option(help="messages in the burst")] = 2000,
    seconds: Annotated[float, typer.Option(help="length of the 4 fps stream")] = 10.0,
    json: JsonOpt = None,
) -> None:
    """A burst of N messages on one key during a 4 fps ProposalSet stream: losses and API latency."""
    _show("burst", run_burst(key, n, seconds), json, {"key": key, "n": n, "seconds": seconds})


@app.command("restart")
def restart(
    seconds: Annotated[float, typer.Option(help="length of the 4 fps stream")] = 30.0,
    kill_at: Annotated[float, typer.Option(help="kill -9 the labeler this long after the first set")] = 10.0,
    down: Annotated[float, typer.Option(help="seconds before it is started again")] = 2.0,
    late_recognizer: Annotated[
        bool, typer.Option(help="start the recognizer only after the restart (all features wait)")
    ] = True,
    json: JsonOpt = None,
) -> None:
    """kill -9 of the labeler mid-stream and a restart: sets lost, proposals without features."""
    figures = run_restart(seconds, 4.0, kill_at, down, late_recognizer)
    settings = {"seconds": seconds, "kill_at": kill_at, "down": down, "late_recognizer": late_recognizer}
    _show("restart", figures, json, settings)


if __name__ == "__main__":
    app()
