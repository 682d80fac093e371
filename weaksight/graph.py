"""`weaksight graph LAUNCH_FILE ...`: the dataflow of a deployment, from the ports each node declares.

Every ``[[service]]`` of the launch file(s) is resolved to the config it would run with (its config file,
its ``args`` and the ``[bus]`` prefix, through the service's own ``run --print-config``), its node class's
ports (common/dataflow.py) are resolved to key expressions with that config, and an edge is drawn wherever
an output's keys meet an input's: publish -> subscribe, and query -> queryable. Several launch files (the
hosts of deploy/multi-host/) make one graph, each service named ``<file stem>/<name>``.

    weaksight graph deploy/local.toml                 # text: one line per edge, then the open ends
    weaksight graph deploy/multi-host/*.toml --mermaid # a Mermaid flowchart (docs/ARCHITECTURE.md has one)
    weaksight graph deploy/local.toml --dot | dot -Tsvg > graph.svg
"""

from __future__ import annotations

import importlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from common.dataflow import Port, keys_intersect
from common.keys import Keys

# service -> its node class ("module:Class")
NODES = {
    "bridge": "services.bridge.node:BridgeNode",
    "segmenter": "services.segmenter.node:SegmenterNode",
    "recognizer": "services.recognizer.node:RecognizerNode",
    "labeler": "services.labeler.node:LabelerNode",
    "trainer": "services.trainer.node:TrainerNode",
}
CLIS = {s: f"services.{s}.cli" for s in NODES}


class GraphError(ValueError):
    pass


def node_class(service: str) -> Any:
    if service not in NODES:
        raise GraphError(f"service: {service!r} is not one of {', '.join(NODES)}")
    module, attr = NODES[service].split(":")
    return getattr(importlib.import_module(module), attr)


@dataclass
class NodeSpec:
    """One running node: its name in the graph, its class and the config it runs with."""

    name: str
    service: str
    cls: Any
    config: Any

    @property
    def keys(self) -> Keys:
        return Keys(self.config.bus.prefix)

    @property
    def instance(self) -> str:
        return self.config.instance or "*"  # the launcher names it after the host: any instance

    def resolve(self, port: Port) -> list[str]:
        return port.resolve(self.keys, self.config, self.instance, self.service)

    def display(self, port: Port) -> str:
        return port.display_key(self.keys, self.config, self.instance, self.service)


@dataclass(frozen=True)
class Edge:
    src: str
    dst: str
    key: str  # the sender's key expression
    message: str
    delivery: str
    mismatch: str = ""  # the two sides disagree on the message type
    what: str = ""  # the sender's port: its Keys method and literal chunks, e.g. "job_queue claim/fail"


def effective_config(service: str, config: Path | None, args: list[str]) -> Any:
    """The config `weaksight <service> run --config FILE ARGS` would run with (its own --print-config)."""
    from typer.testing import CliRunner

    app = importlib.import_module(CLIS[service]).app
    cli_args = ["run", *(["--config", str(config)] if config else []), *args, "--print-config"]
    res = CliRunner().invoke(app, cli_args)
    if res.exit_code != 0:
        detail = (res.output or "").strip() or repr(res.exception)
        raise GraphError(f"{service} {' '.join(cli_args)}: {detail}")
    data = tomllib.loads(res.stdout)[service]
    return node_class(service).config_class.model_validate(data)


def nodes_of(paths: list[Path]) -> list[NodeSpec]:
    """The weaksight services the launch files start (entries with `command = [...]` are not nodes)."""
    from weaksight.launcher import LaunchError, load_launch_file

    out: list[NodeSpec] = []
    for path in paths:
        try:
            lf = load_launch_file(path)
        except LaunchError as e:
            raise GraphError(str(e)) from None
        base = Path(path).resolve().parent
        for s in lf.service:
            if not s.enabled or s.service is None:
                continue
            args = list(s.args)
            if lf.bus.prefix:
                args += ["--set", f"bus.prefix={lf.bus.prefix}"]
            if s.instance:
                args += ["--instance", s.instance]
            cfg_path = None if s.config is None else (s.config if s.config.is_absolute() else base / s.config)
            name = s.name if len(paths) == 1 else f"{Path(path).stem}/{s.name}"
            cls = node_class(s.service)
            out.append(NodeSpec(name, s.service, cls, effective_config(s.service, cfg_path, args)))
    return out


def _same_type(a: Port, b: Port) -> str:
    if a.delivery == "request" or a.message is b.message:
        return ""
    return f"{getattr(a.message, '__name__', a.message)} != {getattr(b.message, '__name__', b.message)}"


def _what(p: Port) -> str:
    literal = [
        v if isinstance(v, str) else "/".join(v) for v in p.params.values() if isinstance(v, str | tuple)
    ]
    return " ".join([p.key, *literal])


def edges(nodes: list[NodeSpec]) -> tuple[list[Edge], list[tuple[str, Port, str]]]:
    """The edges between the nodes' ports, and the open ends: (node, port, key) nothing here connects to."""
    found: list[Edge] = []
    linked: set[tuple[str, int]] = set()
    for a in nodes:
        for i, pa in enumerate(a.cls.ports):
            if pa.direction != "out":
                continue
            want = "subscribe" if pa.kind == "publish" else "serve"
            for b in nodes:
                if b is a:
                    continue
                for j, pb in enumerate(b.cls.ports):
                    if pb.kind != want:
                        continue
                    if not any(keys_intersect(x, y) for x in a.resolve(pa) for y in b.resolve(pb)):
                        continue
                    linked |= {(a.name, i), (b.name, j)}
                    delivery = pa.delivery_for(a.config)
                    if pa.kind == "publish" and pb.delivery_for(b.config) != delivery:
                        delivery = f"{delivery}->{pb.delivery_for(b.config)}"
                    found.append(
                        Edge(
                            a.name,
                            b.name,
                            a.display(pa),
                            pa.message_name,
                            delivery,
                            _same_type(pa, pb),
                            _what(pa),
                        )
                    )
    open_ends = [
        (n.name, p, n.display(p))
        for n in nodes
        for i, p in enumerate(n.cls.ports)
        if (n.name, i) not in linked
    ]
    return found, open_ends


# --- rendering ------------------------------------------------------------------------------------------


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]
    return ["  ".join([*(r[c].ljust(w) for c, w in enumerate(widths)), r[-1]]).rstrip() for r in rows]


def render_text(nodes: list[NodeSpec], title: str) -> str:
    es, open_ends = edges(nodes)
    rows = [("FROM", "TO", "DELIVERY", "MESSAGE", "KEY")]
    rows += [
        (e.src, e.dst, e.delivery, e.message + (f"  [MISMATCH {e.mismatch}]" if e.mismatch else ""), e.key)
        for e in es
    ]
    lines = [f"# {title}: {len(nodes)} services, {len(es)} edges", *_table(rows)]
    if open_ends:
        kinds = {"subscribe": "in", "publish": "out", "serve": "serves", "query": "asks"}
        lines += ["", "# open ends (other hosts, or tools: CLI, web page, `weaksight status`)"]
        lines += _table([(name, kinds[p.kind], p.message_name, key) for name, p, key in open_ends])
    return "\n".join(lines) + "\n"


def _node_id(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name)


def render_mermaid(nodes: list[NodeSpec]) -> str:
    es, _ = edges(nodes)
    lines = ["flowchart LR"]
    lines += [f"    {_node_id(n.name)}[{n.name}]" for n in nodes]
    for e in es:
        arrow = "-.->" if e.delivery == "request" else "-->"
        label = e.what if e.delivery == "request" else f"{e.message} ({e.delivery})"
        lines.append(f'    {_node_id(e.src)} {arrow}|"{label}"| {_node_id(e.dst)}')
    return "\n".join(lines) + "\n"


def render_dot(nodes: list[NodeSpec]) -> str:
    es, _ = edges(nodes)
    lines = ["digraph weaksight {", "  rankdir=LR;", "  node [shape=box];"]
    lines += [f'  "{n.name}";' for n in nodes]
    for e in es:
        style = ", style=dashed" if e.delivery == "request" else ""
        lines.append(f'  "{e.src}" -> "{e.dst}" [label="{e.message}\\n{e.delivery}\\n{e.key}"{style}];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def register(app: typer.Typer) -> None:
    @app.command("graph")
    def graph(
        files: Annotated[list[Path], typer.Argument(help="launch file(s), e.g. deploy/local.toml")],
        mermaid: Annotated[bool, typer.Option("--mermaid", help="a Mermaid flowchart")] = False,
        dot: Annotated[bool, typer.Option("--dot", help="Graphviz dot")] = False,
    ) -> None:
        """Print the dataflow of a launch file: which service feeds which, on which key, with what message."""
        try:
            nodes = nodes_of(files)
        except GraphError as e:
            typer.echo(f"graph: {e}", err=True)
            raise typer.Exit(2) from None
        if mermaid:
            typer.echo(render_mermaid(nodes), nl=False)
        elif dot:
            typer.echo(render_dot(nodes), nl=False)
        else:
            typer.echo(render_text(nodes, " + ".join(str(f) for f in files)), nl=False)
