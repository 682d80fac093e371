"""What a node reads, writes, serves and asks on the bus, declared at the top of its class.

dora-rs keeps a whole system's wiring in one dataflow file; here each node declares its own ports and
`weaksight graph LAUNCH_FILE` joins the declarations of the services a launch file starts into the graph::

    class SegmenterNode(Service):
        name = "segmenter"
        ports = (
            Input("frame", Frame, Delivery.LATEST, camera=cfg("camera")),
            Output("proposals", ProposalSet, Delivery.RELIABLE, camera=cfg("camera")),
        )

A port names a `common.keys.Keys` method (its key template comes from there, so keys.py stays the one place
that spells keys) and says where each of the method's parameters comes from: ``cfg("field.sub")`` a config
field, ``INSTANCE`` the node's instance name, ``NAME`` the service name, a string a literal chunk, a tuple of
strings several literal chunks (one key each: the verbs of an API), and nothing (the default) a chunk chosen
at run time (a job id, the camera of the frame at hand), written ``*``.

Deliveries: ``latest``, ``reliable`` and (subscribers only) ``newest`` for streams (`common.bus.Delivery`;
``cfg("field")`` when the config chooses), ``request`` for a query and its reply, ``token`` for a liveliness token. tests/common/test_dataflow.py runs every node on a recording in-memory bus
and checks that the keys it really uses are the ones it declares.
"""

from __future__ import annotations

import inspect
import itertools
from dataclasses import dataclass, field
from typing import Any, Literal

from common.keys import Keys

REQUEST = "request"
TOKEN = "token"


@dataclass(frozen=True)
class Param:
    """Where a key chunk comes from: a config field, the instance or service name, or run time."""

    source: Literal["config", "instance", "name", "runtime"]
    field: str = ""

    def __str__(self) -> str:
        return {"config": f"{{config.{self.field}}}", "instance": "{instance}", "name": "{name}"}.get(
            self.source, "*"
        )


def cfg(path: str) -> Param:
    """A key chunk taken from the node's config (dotted path, e.g. ``cfg("camera")``)."""
    return Param("config", path)


INSTANCE = Param("instance")
NAME = Param("name")
ANY = Param("runtime")

ParamValue = Param | str | tuple[str, ...]


@dataclass(frozen=True)
class Port:
    """One stream, query or token of a node. `message` is the body (None: parameters only); `reply` the
    answer's type for requests (bytes: raw chunks)."""

    direction: Literal["in", "out"]
    key: str  # a Keys method name
    message: type | None
    delivery: str | Param  # cfg("field"): the config chooses latest or reliable
    params: dict[str, ParamValue] = field(default_factory=dict)
    reply: type | tuple[type, ...] | None = None
    doc: str = ""

    def __post_init__(self) -> None:
        method = getattr(Keys, self.key, None)
        if not callable(method):
            raise ValueError(f"port key: {self.key!r} is not a method of common.keys.Keys")
        names = key_params(self.key)
        unknown = set(self.params) - set(names)
        if unknown:
            raise ValueError(
                f"port {self.key}: {sorted(unknown)} are not parameters of Keys.{self.key}{names}"
            )

    @property
    def kind(self) -> str:
        """subscribe | publish | serve | query | token"""
        if self.delivery == TOKEN:
            return "token"
        if self.delivery == REQUEST:
            return "serve" if self.direction == "in" else "query"
        return "subscribe" if self.direction == "in" else "publish"

    @property
    def message_name(self) -> str:
        if self.delivery == REQUEST:
            body = f"{_names(self.message)} " if self.message else ""
            return f"{body}-> {_names(self.reply) or '-'}"
        return self.message.__name__ if self.message else "-"

    def delivery_for(self, config: Any = None) -> str:
        if isinstance(self.delivery, Param):
            return str(_dotted(config, self.delivery.field)) if config is not None else str(self.delivery)
        return self.delivery

    def template(self) -> str:
        """The key with placeholders, e.g. ``{prefix}/cam/{config.camera}/frame``."""
        names = key_params(self.key)
        marks = {n: f"P{i}P" for i, n in enumerate(names)}  # chunks keys.py accepts, swapped for braces below
        out = getattr(Keys("PREFIX"), self.key)(**marks).replace("PREFIX", "{prefix}", 1)
        for n, m in marks.items():
            v = self.params.get(n, ANY)
            out = out.replace(m, "{" + ",".join(v) + "}" if isinstance(v, tuple) else str(v))
        return out

    def resolve(self, keys: Keys, config: Any = None, instance: str = "*", name: str = "*") -> list[str]:
        """The key expressions this port uses for a given config and instance ('*' where chosen at run time)."""
        choices: list[list[str]] = []
        for n in key_params(self.key):
            v = self.params.get(n, ANY)
            if isinstance(v, tuple):
                choices.append(list(v))
            elif isinstance(v, str):
                choices.append([v])
            elif v.source == "config":
                choices.append([str(_dotted(config, v.field)) if config is not None else "*"])
            elif v.source == "instance":
                choices.append([instance])
            elif v.source == "name":
                choices.append([name])
            else:
                choices.append(["*"])
        method = getattr(keys, self.key)
        return [method(*combo) for combo in itertools.product(*choices)]

    def display_key(self, keys: Keys, config: Any = None, instance: str = "*", name: str = "*") -> str:
        """One line for all of `resolve`'s keys: the chunks that differ in braces (``api/{a,b}``)."""
        resolved = self.resolve(keys, config, instance, name)
        if len(resolved) == 1:
            return resolved[0]
        parts = [k.split("/") for k in resolved]
        return "/".join(
            col[0] if len(set(col)) == 1 else "{" + ",".join(dict.fromkeys(col)) + "}"
            for col in zip(*parts, strict=True)
        )


def key_params(method: str) -> tuple[str, ...]:
    """The parameter names of a Keys method (its key chunks)."""
    sig = inspect.signature(getattr(Keys, method))
    return tuple(p for p in sig.parameters if p != "self")


def _dotted(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def Input(key: str, message: type, delivery: Any, doc: str = "", **params: ParamValue) -> Port:  # noqa: N802
    """A subscription (delivery latest or reliable)."""
    return Port("in", key, message, _delivery(delivery), params, None, doc)


def Output(key: str, message: type, delivery: Any, doc: str = "", **params: ParamValue) -> Port:  # noqa: N802
    """A publisher (delivery latest or reliable)."""
    return Port("out", key, message, _delivery(delivery), params, None, doc)


def Serves(  # noqa: N802
    key: str, message: type | None, reply: type | tuple[type, ...], doc: str = "", **params: ParamValue
) -> Port:
    """A queryable this node answers: request body `message` (None: parameters only) -> `reply`."""
    return Port("in", key, message, REQUEST, params, reply, doc)


def Queries(  # noqa: N802
    key: str, message: type | None, reply: type | tuple[type, ...], doc: str = "", **params: ParamValue
) -> Port:
    """A queryable of another node this node asks."""
    return Port("out", key, message, REQUEST, params, reply, doc)


def Token(key: str, doc: str = "", **params: ParamValue) -> Port:  # noqa: N802
    """A liveliness token this node declares."""
    return Port("out", key, None, TOKEN, params, None, doc)


def _delivery(d: Any) -> str | Param:
    if isinstance(d, Param):
        return d
    if str(d) not in ("latest", "reliable", "newest"):
        raise ValueError(f"delivery: {d!r} is not latest, reliable or newest (queries: Serves/Queries)")
    return str(d)


def keys_intersect(a: str, b: str) -> bool:
    """Whether two key expressions (chunks or '*', no '**') can name the same key."""
    pa, pb = a.split("/"), b.split("/")
    return len(pa) == len(pb) and all(x == y or "*" in (x, y) for x, y in zip(pa, pb, strict=True))


def _names(types: Any) -> str:
    """Message class names; a port taking one of several types (a tuple) lists them with '|'."""
    return "|".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)) if t is not None)
