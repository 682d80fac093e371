"""`weaksight labeler ...`: run the node, serve the page, and work on the labels.

Commands that read or change labels go through one labeler API (services/labeler/api.py): `LocalLabeler`
directly on a store folder (``--store DIR``: no bus, e.g. on a copy of the data or while no labeler runs)
or `RemoteLabeler` over the bus against a running labeler (``--connect EP`` or multicast discovery; the
node then also publishes the LabelEvents). A running node and a CLI may share a
store folder (SQLite WAL allows it), but only changes made through the node are published.

    weaksight labeler run [--config F] [--set store=DIR] ...      the node (ingest, API, queue, page)
    weaksight labeler serve-web --store DIR [--port 8765]         the page on a store, without a bus
    weaksight labeler list   [--store DIR] [--filter unlabelled] [--video V] [--label C] [--order suggest]
    weaksight labeler show   ID --store DIR
    weaksight labeler label  ID [ID ...] --class C [--store DIR]   (--remove takes the label away)
    weaksight labeler import FILE.csv|FILE.json [--store DIR] [--ground-truth]
    weaksight labeler ground-truth DATASET --store DIR             true classes from GT maps (synthetic world)
    weaksight labeler undo   [--event E] [--source manual] [--store DIR]
    weaksight labeler export-coco OUT.json --store DIR [--include-unlabelled]
    weaksight labeler propagate [--tau 0.7] [--store DIR] [--enqueue]
    weaksight labeler jobs   [--state queued] [--store DIR]
    weaksight labeler report [--store DIR] [--json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from common.cli import add_run_command, setup_logging
from services.labeler.api import LabelerAPI, LocalLabeler
from services.labeler.node import LabelerNode

app = typer.Typer(
    help="Labeler: proposal store, labelling, GPC propagation, train jobs.", no_args_is_help=True
)
out = Console()
err = Console(stderr=True)


add_run_command(app, LabelerNode, help="Run the labeler node.")

StoreOpt = Annotated[Path | None, typer.Option("--store", help="work directly on this store folder (no bus)")]
ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", "-e", help="zenoh endpoint of the network")
]
NoMcastOpt = Annotated[bool, typer.Option("--no-multicast", help="switch multicast scouting off")]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="key prefix")]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="seconds to wait for the labeler's reply")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print JSON instead of a table")]


def _open(
    store: Path | None, connect: list[str] | None, no_multicast: bool, prefix: str, timeout: float
) -> LabelerAPI:
    """The labeler API: on a store folder (no bus) or against a running labeler over the bus."""
    if store is not None:
        from services.labeler.api import LocalLabeler
        from services.labeler.core import Labeler
        from services.labeler.store import DB_NAME

        if not (store / DB_NAME).exists():
            _fail(f"--store {store}: no labeler store there (missing {DB_NAME})")
        return LocalLabeler(Labeler(store), owns_core=True, progress=True)
    from common.bus import BusConfig, BusError, open_bus
    from services.labeler.api import RemoteLabeler

    try:
        bus = open_bus(
            BusConfig(connect=list(connect or []), multicast_scouting=not no_multicast, prefix=prefix)
        )
    except (BusError, ValueError) as e:
        _fail(str(e))
    return RemoteLabeler(bus, timeout, owns_bus=True)


def _fail(text: str) -> None:
    # no markup (an error may quote "annotations[3]"), no wrapping (scripts grep it)
    err.print(f"labeler: {text}", style="red", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _guard(fn):
    """Bad input and an unreachable labeler end with a clear message and exit code 2, not a traceback."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a: Any, **kw: Any) -> Any:
        from common.bus import BusError
        from services.labeler.features import FeatureError
        from services.labeler.queue import QueueError
        from services.labeler.store import LabelerError

        try:
            return fn(*a, **kw)
        except (LabelerError, QueueError, FeatureError, BusError) as e:
            _fail(str(e))

    return wrapper


def _target(store, connect, no_multicast, prefix, timeout) -> LabelerAPI:
    return _open(store, connect, no_multicast, prefix, timeout)


@app.command("serve-web")
@_guard
def serve_web(
    store: Annotated[Path, typer.Option("--store", help="store folder")],
    host: Annotated[str, typer.Option(help="address to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="port (0 = any free port)")] = 8765,
    token: Annotated[
        str | None, typer.Option(help="login token (needed beyond loopback; made and printed if not given)")
    ] = None,
    recording: Annotated[
        list[Path] | None,
        typer.Option("--recording", help="MCAP recording(s) holding the full frames (`weaksight record`)"),
    ] = None,
) -> None:
    """Serve the labelling page on a store folder (no bus)."""
    import threading

    from common.recording import FrameLookup
    from services.labeler.core import Labeler
    from services.labeler.store import LabelerError
    from services.labeler.web import LabelerWeb

    setup_logging()
    frames = FrameLookup(recording) if recording else None
    if not 0 <= port <= 65535:
        _fail(f"--port: {port} is not a TCP port (0-65535)")
    core = Labeler(store)
    try:
        web = LabelerWeb(core, host, port, frames, token).start()
    except LabelerError:
        core.close()
        raise
    login = f"?token={web.guard.token}" if web.guard.generated else ""
    err.print(f"labelling page at {web.url}{login} (Ctrl-C to stop)", markup=False)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        web.stop()
        core.close()


@app.command("list")
@_guard
def list_(
    store: StoreOpt = None,
    video: Annotated[str | None, typer.Option(help="only this video")] = None,
    filter: Annotated[str, typer.Option(help="all|unlabelled|labelled|manual|gp|uncertain")] = "all",
    label: Annotated[str | None, typer.Option("--label", help="only this current class")] = None,
    order: Annotated[str, typer.Option(help="ingest|suggest")] = "ingest",
    limit: Annotated[int, typer.Option(help="rows to show")] = 50,
    offset: Annotated[int, typer.Option(help="rows to skip")] = 0,
    as_json: JsonOpt = False,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """List stored proposals with their labels and GP decisions."""
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        res = t.list_items(video, filter, label, order, offset, limit)
    if as_json:
        json.dump(res, sys.stdout, default=str)
        sys.stdout.write("\n")
        return
    tab = Table(title=f"{res['total']} proposals (showing {len(res['items'])} from {res['offset']})")
    tab.add_column("proposal_id", no_wrap=True)
    for col in ("video", "label", "source", "conf", "GP top", "GP p", "reason"):
        tab.add_column(col)
    for it in res["items"]:
        g = it.get("gp") or {}
        conf = it.get("label_confidence")
        tab.add_row(
            it["proposal_id"],
            it["video"],
            it.get("label") or "-",
            it.get("label_source") or "-",
            "" if conf is None else f"{conf:.2f}",
            g.get("top", ""),
            "" if not g else f"{g['confidence']:.2f}",
            g.get("reason", ""),
        )
    out.print(tab)


@app.command()
@_guard
def show(
    proposal_id: Annotated[str, typer.Argument(help="proposal id")],
    store: StoreOpt = None,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """One proposal: provenance, box, label and its full label history."""
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        d = t.show(proposal_id)
    json.dump(d, sys.stdout, indent=1, default=str)
    sys.stdout.write("\n")


@app.command()
@_guard
def label(
    proposal_ids: Annotated[list[str], typer.Argument(help="one or more proposal ids")],
    cls: Annotated[str | None, typer.Option("--class", "-c", help="category name")] = None,
    remove: Annotated[bool, typer.Option("--remove", help="take the label away instead")] = False,
    user: Annotated[str, typer.Option(help="who labels")] = "cli",
    store: StoreOpt = None,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Label one or many proposals (a manual label)."""
    if (cls is None) == (not remove):
        _fail("label: give --class NAME, or --remove")
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        ev = t.label(proposal_ids, cls, "manual", user)["event_id"]
    out.print(f"labelled {len(proposal_ids)} as {cls or '(none)'} (event {ev})")


@app.command()
@_guard
def capture(
    video: Annotated[str, typer.Argument(help="video name, as proposals record it")],
    category: Annotated[
        str | None, typer.Argument(help="the one category the video holds; omit to clear")
    ] = None,
    store: StoreOpt = None,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Declare what a training video was recorded with (the paper's controlled capture): propagation then
    lets the category's binary GPC alone decide on that video's proposals."""
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        res = t.capture(video, category)
    typer.echo(json.dumps(res))


@app.command("import")
@_guard
def import_(
    path: Annotated[Path, typer.Argument(help="labels CSV (proposal_id,label[,confidence]) or COCO JSON")],
    ground_truth: Annotated[bool, typer.Option("--ground-truth", help="store as known true classes")] = False,
    user: Annotated[str, typer.Option(help="who imports")] = "import",
    store: StoreOpt = None,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 30.0,
) -> None:
    """Import labels from a CSV or a COCO file (source 'import'), or ground truth for the precision report."""
    from services.labeler.coco import import_file, read_label_csv

    with _target(store, connect, no_multicast, prefix, timeout) as t:
        if isinstance(t, LocalLabeler):
            res = import_file(t.core.store, path, user=user, as_ground_truth=ground_truth)
        else:
            if ground_truth or path.suffix.lower() != ".csv":
                _fail(
                    "import: over the bus only label CSVs are supported; use --store for COCO or ground truth"
                )
            from common.categories import CATEGORIES

            items = read_label_csv(path, CATEGORIES)
            groups: dict[str | None, list[str]] = {}
            for pid, lab, _ in items:
                groups.setdefault(lab, []).append(pid)
            for lab, ids in groups.items():
                t.label(ids, lab, "import", user)
            res = {"labelled": len(items), "events": len(groups)}
    out.print(json.dumps(res))


@app.command("ground-truth")
@_guard
def ground_truth(
    dataset: Annotated[
        Path, typer.Argument(help="dataset or video folder with instance/ and category/ maps")
    ],
    store: Annotated[Path, typer.Option("--store", help="store folder")],
    min_iou: Annotated[float, typer.Option(help="overlap a proposal needs with an instance")] = 0.5,
) -> None:
    """Known true classes of stored proposals from ground-truth maps (for the GP precision report)."""
    from services.labeler.core import Labeler
    from services.labeler.groundtruth import ground_truth_from_videos

    core = Labeler(store)
    try:
        gt = ground_truth_from_videos(core.store, dataset, min_iou)
        n = core.store.set_ground_truth(gt) if gt else 0
    finally:
        core.close()
    objects = sum(v is not None for v in gt.values())
    out.print(f"ground truth for {n} proposals ({objects} on an object, {n - objects} background)")


@app.command()
@_guard
def undo(
    event: Annotated[str | None, typer.Option("--event", help="this event (default: the latest)")] = None,
    source: Annotated[
        str | None, typer.Option(help="the latest event of this source: manual|gp|import")
    ] = None,
    store: StoreOpt = None,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Undo a label event: its proposals fall back to their previous labels."""
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        info = t.undo(event, source)
    out.print(f"undid {info['source']} event {info['event_id']} ({len(info['proposal_ids'])} proposals)")


@app.command("export-coco")
@_guard
def export_coco(
    path: Annotated[Path, typer.Argument(help="output JSON")],
    store: Annotated[Path, typer.Option("--store", help="store folder")],
    include_unlabelled: Annotated[
        bool, typer.Option(help="also proposals without a label (category 0)")
    ] = False,
    video: Annotated[str | None, typer.Option(help="only this video")] = None,
) -> None:
    """Export proposals and labels as COCO instances JSON (RLE masks, our extra fields)."""
    from services.labeler.coco import write_coco
    from services.labeler.core import Labeler

    core = Labeler(store)
    try:
        n = write_coco(core.store, path, include_unlabelled=include_unlabelled, video=video)
    finally:
        core.close()
    out.print(f"wrote {path}: {n['images']} images, {n['annotations']} annotations")


@app.command()
@_guard
def propagate(
    tau: Annotated[float | None, typer.Option(help="assign where p >= tau (default 0.7)")] = None,
    enqueue: Annotated[bool, typer.Option(help="queue a train job afterwards")] = False,
    store: StoreOpt = None,
    as_json: JsonOpt = False,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 600.0,
) -> None:
    """Fit the GPCs on the manual labels and propagate to every other proposal; prints the report."""
    from services.labeler.propagation import format_report

    with _target(store, connect, no_multicast, prefix, timeout) as t:
        rep = t.propagate(tau, enqueue=enqueue)
    if as_json:
        json.dump(rep, sys.stdout, default=str)
        sys.stdout.write("\n")
        return
    out.print(format_report(rep))
    out.print(
        f"assigned {rep['n_assigned']} of {rep['n_proposals']} at tau {rep['tau']}; GP {rep['gp_model_id']}; "
        f"fit {rep['time_fit_s']} s, predict {rep['time_predict_s']} s"
        + (f"; queued job {rep['job_id']}" if rep.get("job_id") else "")
    )


@app.command()
@_guard
def jobs(
    state: Annotated[str | None, typer.Option(help="queued|claimed|done|failed")] = None,
    enqueue: Annotated[bool, typer.Option(help="queue a new job from the current labels first")] = False,
    eta: Annotated[float | None, typer.Option(help="weight of GP labels in the new job")] = None,
    store: StoreOpt = None,
    as_json: JsonOpt = False,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """List the train jobs (optionally queue one)."""
    with _target(store, connect, no_multicast, prefix, timeout) as t:
        if enqueue:
            t.enqueue(eta)
        rows = t.jobs(state)
    if as_json:
        json.dump(rows, sys.stdout, default=str)
        sys.stdout.write("\n")
        return
    tab = Table(title=f"{len(rows)} train jobs")
    tab.add_column("job_id", no_wrap=True)
    for col in ("state", "samples", "eta", "claimed_by", "attempts", "result_model", "error"):
        tab.add_column(col)
    for r in rows:
        tab.add_row(
            r["job_id"],
            r["state"],
            str(r["n_samples"]),
            str(r["eta"]),
            r["claimed_by"] or "",
            str(r["attempts"]),
            r["result_model"] or "",
            (r["error"] or "")[:40],
        )
    out.print(tab)


@app.command()
@_guard
def report(
    store: StoreOpt = None,
    as_json: JsonOpt = False,
    connect: ConnectOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Label counts per category and source, and the last propagation's report."""
    from services.labeler.propagation import format_report

    with _target(store, connect, no_multicast, prefix, timeout) as t:
        rep = t.report()
    if as_json:
        json.dump(rep, sys.stdout, default=str)
        sys.stdout.write("\n")
        return
    counts = rep["labels"]
    classes = list(counts["manual"])
    tab = Table(title=f"{rep['n_proposals']} proposals; features from {rep['feature_model'] or '(none)'}")
    tab.add_column("source")
    for c in classes:
        tab.add_column(c, justify="right")
    for src, row in counts.items():
        tab.add_row(src, *[str(row[c]) for c in classes])
    out.print(tab)
    if rep.get("last_propagation"):
        out.print(format_report(rep["last_propagation"]))


def main() -> None:
    app()
