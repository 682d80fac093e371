"""The weaksight recording format: MCAP files holding the exact bus payloads, and how to read them back.

A recording (written by `weaksight record`, read by `weaksight replay` / `view` / `export` and the labelling
page) is an MCAP file (https://mcap.dev) with profile ``weaksight``:

* one **channel per key** (topic = the Zenoh key, e.g. ``weaksight/cam/c0/frame``), message encoding
  ``msgpack``, channel metadata ``zenoh_encoding`` (``application/msgpack;weaksight/Frame/1``), ``kind`` and
  ``schema_version``;
* one **schema per message kind**: name ``weaksight.<Kind>``, encoding ``jsonschema``, data = the JSON Schema
  that ``weaksight schema <Kind>`` prints;
* every **message** is the exact payload that crossed the bus; ``log_time`` = when the recorder received it,
  ``publish_time`` = the sender's clock from the bus attachment, ``sequence`` = the publisher's bus sequence
  number (mod 2^32);
* **metadata** records: ``weaksight`` (versions, host, key expressions, start time), ``service/<name>/<inst>``
  (config and host of every service seen through its status queryable) and, when the recorder closed the file
  cleanly, ``weaksight.summary`` (messages, bytes, drops and upstream losses per channel, as JSON).

Chunks are small and flushed at least every second, so a recorder killed with SIGKILL leaves a file that
`iter_messages` reads up to its last complete chunk (the mcap library's streaming reader, which needs no
summary section).

This module has no Zenoh dependency: services (the labelling page) may read recordings through it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from common.codec import ENCODING_PREFIX, encoding_for
from common.keys import Keys
from common.messages import MESSAGE_TYPES, Message

log = logging.getLogger("weaksight.recording")
PROFILE = "weaksight"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
SCHEMA_PREFIX = "weaksight."
META_RUN = "weaksight"
META_SUMMARY = "weaksight.summary"
META_SERVICE = "service/"


class RecordingError(ValueError):
    """A file that is not a readable weaksight recording; the text says which file and why."""


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of a message type, as `weaksight schema` prints it (with its Zenoh encoding)."""
    s = cls.model_json_schema()
    s["x-zenoh-encoding"] = encoding_for(cls)
    return s


def parse_encoding(encoding: str) -> tuple[str, int] | None:
    """'application/msgpack;weaksight/Frame/1' -> ('Frame', 1); None for anything else."""
    if not encoding.startswith(ENCODING_PREFIX + "/"):
        return None
    parts = encoding[len(ENCODING_PREFIX) + 1 :].split("/")
    try:
        return parts[0], int(parts[1])
    except (IndexError, ValueError):
        return None


def peek_fields(payload: bytes, names: Iterable[str]) -> dict[str, Any]:
    """Top-level fields of a msgpack message without unpacking the rest (arrays are skipped, not copied)."""
    wanted = set(names)
    out: dict[str, Any] = {}
    u = msgpack.Unpacker(raw=False, max_bin_len=len(payload))
    u.feed(payload)
    try:
        n = u.read_map_header()
        for _ in range(n):
            k = u.unpack()
            if k in wanted:
                out[k] = u.unpack()
                if len(out) == len(wanted):
                    break
            else:
                u.skip()
    except Exception:  # not a map, truncated: whatever was found so far
        pass
    return out


def kind_of(payload: bytes) -> str | None:
    k = peek_fields(payload, ("kind",)).get("kind")
    return k if isinstance(k, str) else None


@dataclass
class RecordedMessage:
    topic: str
    data: bytes
    log_time: int  # ns since the unix epoch
    publish_time: int
    sequence: int
    encoding: str  # the Zenoh encoding of the sample
    kind: str | None  # weaksight message kind, None for other payloads
    channel_metadata: dict[str, str] = field(default_factory=dict)

    def decode(self, codec: Any = None) -> Message:
        from common.codec import DEFAULT_CODEC

        cls = MESSAGE_TYPES.get(self.kind or "")
        if cls is None:
            raise RecordingError(f"{self.topic}: not a weaksight message (encoding {self.encoding!r})")
        return (codec or DEFAULT_CODEC).decode(self.data, cls)


@dataclass
class RecordingInfo:
    path: Path
    complete: bool  # has a summary section (closed cleanly); False after a crash
    metadata: dict[str, dict[str, str]]
    channels: dict[str, dict[str, str]]  # topic -> channel metadata (+ message_encoding)
    message_counts: dict[str, int]
    start_ns: int = 0
    end_ns: int = 0

    @property
    def summary(self) -> dict[str, Any]:
        raw = self.metadata.get(META_SUMMARY, {}).get("channels")
        return json.loads(raw) if raw else {}


def _open(path: Path):
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such recording")
    f = p.open("rb")
    head = f.read(8)
    f.seek(0)
    if head != b"\x89MCAP0\r\n":
        f.close()
        raise RecordingError(f"{p}: not an MCAP file (bad magic {head!r})")
    return f


def _encoding_of(channel: Any) -> str:
    return channel.metadata.get("zenoh_encoding") or channel.message_encoding


def iter_messages(
    path: str | Path,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[RecordedMessage]:
    """Messages of a recording in file order (log-time order as written), complete file or truncated.

    `topics`: key expressions (``*``, ``**`` allowed) a topic must match. A file cut short by a crash is read
    up to its last complete record: the streaming reader needs no summary section.
    """
    from mcap.records import Channel, Chunk, Schema
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    from common.bus import key_matches

    pats = list(topics) if topics is not None else None
    if start_ns is not None:  # a time window: seek through the chunk index when the file has one
        seeked = _iter_seeking(Path(path), pats, start_ns, end_ns)
        if seeked is not None:
            yield from seeked
            return
    channels: dict[int, Channel] = {}
    take: dict[int, bool] = {}
    with _open(Path(path)) as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - the tail of a crashed recording, or damage
                # a crash cuts the file inside a record; anything else (a bad CRC) is worth a word
                if type(e).__name__ not in ("EndOfFile", "EOFError", "error"):  # struct.error: cut in a field
                    log.warning("%s: read up to a damaged record (%s: %s)", path, type(e).__name__, e)
                return
            if isinstance(rec, Channel):
                channels[rec.id] = rec
                take[rec.id] = pats is None or any(key_matches(p, rec.topic) for p in pats)
            elif isinstance(rec, McapMessage):
                if not take.get(rec.channel_id):
                    continue
                if start_ns is not None and rec.log_time < start_ns:
                    continue
                if end_ns is not None and rec.log_time > end_ns:
                    continue
                yield _recorded(channels[rec.channel_id], rec)
            elif isinstance(rec, Schema | Chunk):
                continue


def _recorded(ch: Any, rec: Any) -> RecordedMessage:
    enc = _encoding_of(ch)
    parsed = parse_encoding(enc)
    return RecordedMessage(
        ch.topic,
        rec.data,
        rec.log_time,
        rec.publish_time,
        rec.sequence,
        enc,
        parsed[0] if parsed else None,
        dict(ch.metadata),
    )


def _iter_seeking(
    path: Path, pats: list[str] | None, start_ns: int, end_ns: int | None
) -> Iterator[RecordedMessage] | None:
    from mcap.reader import make_reader

    from common.bus import key_matches

    f = _open(path)
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
    except Exception:  # noqa: BLE001 - no footer: the caller streams instead
        summary = None
    if summary is None or not summary.chunk_indexes:
        f.close()
        return None

    def gen() -> Iterator[RecordedMessage]:
        try:
            for _, ch, rec in reader.iter_messages(
                starting_at=start_ns, ending_at=end_ns, log_time_order=False
            ):
                if pats is None or any(key_matches(p, ch.topic) for p in pats):
                    yield _recorded(ch, rec)
        finally:
            f.close()

    return gen()


def read_info(path: str | Path) -> RecordingInfo:
    """Channels, metadata and counts. Uses the summary section when the file has one, else scans it."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Metadata
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    p = Path(path)
    with _open(p) as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, Exception):  # noqa: B014 - a truncated file has no footer
            summary = None
        if summary is not None and summary.statistics is not None:
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            chans = {
                c.topic: {**c.metadata, "message_encoding": c.message_encoding}
                for c in summary.channels.values()
            }
            counts: dict[str, int] = {}
            for cid, n in summary.statistics.channel_message_counts.items():
                t = summary.channels[cid].topic
                counts[t] = counts.get(t, 0) + n
            st = summary.statistics
            return RecordingInfo(p, True, meta, chans, counts, st.message_start_time, st.message_end_time)
        f.seek(0)
        meta, chans, counts = {}, {}, {}
        ids: dict[int, str] = {}
        t0, t1 = 0, 0
        records = StreamReader(f, skip_magic=False).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception:  # noqa: BLE001 - truncated tail
                break
            if isinstance(rec, Channel):
                ids[rec.id] = rec.topic
                chans[rec.topic] = {**rec.metadata, "message_encoding": rec.message_encoding}
            elif isinstance(rec, Metadata):
                meta[rec.name] = dict(rec.metadata)
            elif isinstance(rec, McapMessage):
                t = ids.get(rec.channel_id, "?")
                counts[t] = counts.get(t, 0) + 1
                t0 = rec.log_time if not t0 else min(t0, rec.log_time)
                t1 = max(t1, rec.log_time)
        return RecordingInfo(p, False, meta, chans, counts, t0, t1)


class FrameLookup:
    """Full frames of one or more recordings by (camera id, frame seq): the labelling page's frame source.

    The index is built on first use by peeking at each frame's ``camera_id``/``seq``/``video`` fields (the
    arrays are skipped), then a frame is decoded on demand.
    """

    def __init__(self, paths: Iterable[str | Path], prefix: str = "weaksight"):
        self.paths = [Path(p) for p in paths]
        for p in self.paths:
            _open(p).close()  # fail early on a wrong path
        self.pattern = Keys(prefix).frame("*")
        self._index: dict[tuple[str, int], list[tuple[Path, int, str]]] | None = None

    def _build(self) -> dict[tuple[str, int], list[tuple[Path, int, str]]]:
        idx: dict[tuple[str, int], list[tuple[Path, int, str]]] = {}
        for p in self.paths:
            for m in iter_messages(p, [self.pattern]):
                f = peek_fields(m.data, ("camera_id", "seq", "video"))
                if isinstance(f.get("camera_id"), str) and isinstance(f.get("seq"), int):
                    idx.setdefault((f["camera_id"], f["seq"]), []).append(
                        (p, m.log_time, str(f.get("video", "")))
                    )
        return idx

    def __len__(self) -> int:
        if self._index is None:
            self._index = self._build()
        return len(self._index)

    def get(self, camera_id: str, seq: int, video: str | None = None) -> Message | None:
        """The Frame, or None when no recording holds it."""
        if self._index is None:
            self._index = self._build()
        hits = self._index.get((camera_id, seq), [])
        if video:
            hits = [h for h in hits if h[2] == video] or hits
        for path, log_time, _ in hits:
            for m in iter_messages(path, [self.pattern], start_ns=log_time, end_ns=log_time):
                msg = m.decode()
                if getattr(msg, "camera_id", None) == camera_id and getattr(msg, "seq", None) == seq:
                    return msg
        return None
