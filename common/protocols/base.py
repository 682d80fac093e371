"""What every protocol shares: the client's call and the server's decode -> handle -> reply wrapper."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TypeVar
from urllib.parse import unquote

from pydantic import ValidationError

from common.bus import Bus, BusError, Request
from common.codec import Codec, CodecError
from common.messages import Message, Reply

log = logging.getLogger("weaksight.protocols")
Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)
ServeFn = Callable[[str, Callable[[Request], Message]], object]


class ProtocolError(BusError):
    """The request got no usable reply: nobody answered, the transport failed, or the reply did not decode."""


class Refused(ProtocolError):
    """The server answered ``ok=False``; the text is its ``detail`` (it names the bad field and value)."""

    def __init__(self, detail: str, reply: Message | None = None):
        super().__init__(detail)
        self.detail, self.reply = detail, reply


def call(bus: Bus, key: str, msg: Message, reply_type: type[R], timeout: float | None = None) -> R:
    """One request, its first reply, decoded; raises `Refused` on ``ok=False``, `ProtocolError` otherwise."""
    try:
        reply = bus.request_one(key, msg, reply_type, timeout)
    except CodecError as e:
        raise ProtocolError(f"{key}: the reply does not decode: {e}") from None
    except BusError as e:  # no reply, or the server failed: one error type for every protocol client
        raise ProtocolError(str(e)) from None
    if isinstance(reply, Reply) and not reply.ok:
        raise Refused(reply.detail, reply)
    return reply


def decode_request(codec: Codec, req: Request, request_type: type[Q]) -> Q:
    """The request body as `request_type`; a request without a body is read from the selector parameters
    (``key?trainer=t1;lease_s=30``, URL-quoted), so a plain query from any Zenoh tool works too."""
    if req.payload:
        return codec.decode(req.payload, request_type)
    params = {k: unquote(v) for k, v in req.params.items()}
    try:
        return request_type.model_validate(params)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise CodecError(
            f"{request_type.kind}.{loc}: {err['msg']} (value {repr(err.get('input'))[:80]})"
        ) from None


def refuse_with(reply_type: type[R]) -> Callable[[str], R]:
    """The error reply of a `Reply` subclass: every field but ok/detail has a default."""
    return lambda detail: reply_type(ok=False, detail=detail)


def handler(
    codec: Codec,
    request_type: type[Q],
    fn: Callable[[Q], R],
    refuse: Callable[[str], R],
    errors: tuple[type[BaseException], ...] = (ValueError,),
    on_refused: Callable[[str], None] | None = None,
) -> Callable[[Request], R]:
    """A `Bus.serve` handler: decode + validate -> ``fn`` -> reply. A request that does not decode, or that
    ``fn`` rejects with one of ``errors``, is answered ``refuse(detail)``; anything else is a server bug and
    reaches the client as a transport error (the bus logs it and keeps serving)."""

    def handle(req: Request) -> R:
        try:
            msg = decode_request(codec, req, request_type)
            return fn(msg)
        except (CodecError, *errors) as e:
            detail = str(e)
            log.info("%s: refused: %s", req.key, detail)
            if on_refused is not None:
                on_refused(detail)
            return refuse(detail)

    return handle
