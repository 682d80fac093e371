"""A recognizer's control (operators, `weaksight recognizer ...` -> recognizer): ``keys.recognizer_control(i)``.

Actions in the selector: ``?action=status``, ``?action=rollback[;version=V[;fetch_key=K]]`` (no version: the
one before), ``?action=deploy;version=V[;fetch_key=K]``. The reply is, on the wire, the schema-2 `Ack` this
queryable has always answered (older tools keep working; a new reply kind would need a new major version,
docs/PROTOCOL.md), with ``detail`` saying what was done and ``data`` the recognizer's `RecognizerState`
*before* the action (a rollback or deploy is staged, or fetched in the background, and switches between two
batches). `ControlClient` asks every recognizer a key matches and reads each reply into a `ControlReply`;
`server` turns the recognizer's state and action functions into the queryable's handler.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from common.bus import Bus, BusError, Request
from common.messages import Ack
from common.protocols.base import log

ACTIONS = ("status", "rollback", "deploy")


class RecognizerState(BaseModel):
    """Which model a recognizer runs (``Ack.data`` of every control reply)."""

    model_config = ConfigDict(extra="allow", protected_namespaces=())  # fields added later pass through

    instance: str
    model_version: str
    model_is_default: bool = Field(description="the untrained default net, not a trained version")
    previous: str | None = Field(None, description="the version a rollback returns to")
    arch: str = ""
    classes: list[str] = Field(default_factory=list)


@dataclass(frozen=True)
class ControlReply:
    """One recognizer's answer: ``ok`` False with a ``detail`` naming the bad parameter."""

    ok: bool
    detail: str
    state: RecognizerState | None  # None only from a recognizer whose reply carried no state


def _reply(ack: Ack) -> ControlReply:
    return ControlReply(ack.ok, ack.detail, RecognizerState.model_validate(ack.data) if ack.data else None)


class ControlClient:
    """Asks the recognizers that ``instance`` matches (``*``: all); every method returns one reply each and
    raises `BusError` when none answered."""

    def __init__(self, bus: Bus, timeout: float = 5.0):
        self.bus, self.timeout = bus, timeout

    def ask(self, instance: str, action: str, **params: str) -> list[ControlReply]:
        sel = f"{self.bus.keys.recognizer_control(instance)}?action={action}"
        sel += "".join(f";{k}={v}" for k, v in params.items() if v)
        acks = self.bus.request(sel, None, Ack, self.timeout)
        if not acks:
            raise BusError(f"{sel}: no recognizer answered")
        return [_reply(a) for a in acks]

    def status(self, instance: str = "*") -> list[ControlReply]:
        return self.ask(instance, "status")

    def rollback(self, instance: str = "*", version: str = "", fetch_key: str = "") -> list[ControlReply]:
        return self.ask(instance, "rollback", version=version, fetch_key=fetch_key)

    def deploy(self, instance: str, version: str, fetch_key: str = "") -> list[ControlReply]:
        return self.ask(instance, "deploy", version=version, fetch_key=fetch_key)


Action = Callable[[Mapping[str, str]], str]  # selector parameters -> what was done; ValueError refuses


def server(
    state: Callable[[], RecognizerState], rollback: Action, deploy: Action
) -> Callable[[Request], Ack]:
    """The Bus.serve handler: ``status`` answers the state; ``rollback`` and ``deploy`` call their function
    and answer its text as ``detail``; a `ValueError` or an unknown action is a refusal (``ok=False``)."""
    actions: dict[str, Action] = {"rollback": rollback, "deploy": deploy}

    def handle(req: Request) -> Ack:
        st = state()  # before the action: what ran when the request came
        data = st.model_dump()
        action = req.params.get("action", "status")
        if action == "status":
            return Ack(ok=True, detail=f"running {st.model_version}", data=data)
        try:
            if action not in actions:
                raise ValueError(
                    f"action: unknown {action!r}; expected {', '.join(ACTIONS[:-1])} or {ACTIONS[-1]}"
                )
            return Ack(ok=True, detail=actions[action](req.params), data=data)
        except ValueError as e:
            log.info("%s: refused: %s", req.key, e)
            return Ack(ok=False, detail=str(e), data=data)

    return handle
