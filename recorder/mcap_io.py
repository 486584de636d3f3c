"""The bus in an MCAP file: writing raw wire payloads, reading them back.

Layout of a recording (profile ``sapcope``):

- one channel per key expression (topic = the Zenoh key), message encoding
  ``msgpack``; its schema is the pydantic model of the message
  (``sapcope.Tracks``, ...), encoding ``jsonschema``, data = the model's JSON
  schema with ``x-wire-version`` (the wire version, "major.minor") and, per
  array field, ``x-array: {dtype, shape}`` (arrays travel in the codec's
  array block, see ``schemas.codec``). A payload whose header cannot be read
  is still recorded, on a channel of that key with no schema (schema id 0).
- each message record holds the payload byte for byte as it travelled;
  ``log_time`` = receive time (recorder's wall clock, ns), ``publish_time`` =
  the header's ``send_ns``, ``sequence`` = the header's ``seq`` (mod 2**32);
  the capture stamp is in the payload's header.
- visual channels (Foxglove schemas, protobuf) under ``/viz/...`` and
  ``/tf`` beside them (``recorder.visual``).
- metadata record ``sapcope.site``: the site TOML text and site name, so a
  recording draws its own hallway and camera frustums.

Durability: messages collect in the current chunk (zstd) until it exceeds
``chunk_bytes`` or ``flush_period_s`` passed, then the chunk and its message
index are written and the file object is flushed to the OS. A SIGKILLed
writer therefore loses at most the unflushed chunk (<= ``flush_period_s`` of
messages, <= ``chunk_bytes``) and what waited in its queue; the file then has
no summary/footer, and :func:`iter_records` reads it linearly up to the last
complete record.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from schemas.codec import peek_header
from schemas.config import load_site
from schemas.errors import DecodeError
from schemas.messages import MESSAGE_TYPES, Message

log = logging.getLogger(__name__)
PROFILE = "sapcope"
WIRE_ENCODING = "msgpack"
SITE_METADATA = "sapcope.site"
MESSAGE_BY_SCHEMA: dict[str, type[Message]] = {m.SCHEMA: m for m in MESSAGE_TYPES}


def schema_document(message_type: type[Message]) -> bytes:
    """The MCAP schema data of a message type: its JSON schema, the wire
    version and the dtype/shape of each array field."""
    doc = message_type.model_json_schema()
    doc["x-wire-version"] = message_type.VERSION
    doc["x-wire-encoding"] = "msgpack map; numpy arrays in one ext-2 array block (schemas.codec)"
    for name, spec in message_type._SPECS:
        doc["properties"].setdefault(name, {})["x-array"] = {
            "dtype": spec.dtype.str, "shape": [d if isinstance(d, int) else str(d) for d in spec.shape]}
    return json.dumps(doc, sort_keys=True).encode()


@dataclass(frozen=True)
class WireRecord:
    """One recorded message: its key, schema name ('' when unknown), receive
    time (ns), header send stamp (ns) and the payload as it travelled."""

    key: str
    schema: str
    log_time: int
    publish_time: int
    payload: bytes


class BusWriter:
    """Writes wire payloads (and visual channels) into one MCAP file; not thread safe."""

    def __init__(self, path: str | Path, *, chunk_bytes: int = 1 << 20, flush_period_s: float = 1.0,
                 site_toml: str | None = None, site_name: str = "", site_overrides: Iterable[str] = (),
                 clock=time.monotonic) -> None:
        if chunk_bytes < 1024 or flush_period_s <= 0:
            raise ValueError(f"chunk_bytes must be >= 1024 and flush_period_s > 0, got {chunk_bytes}, {flush_period_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="sapcope-recorder")
        if site_toml is not None:
            self._writer.add_metadata(SITE_METADATA, {"site": site_name, "toml": site_toml,
                                                         "overrides": json.dumps(list(site_overrides))})
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._clock = clock
        self._period = flush_period_s
        self._last_flush = clock()
        self._pending = False
        self.written = 0
        self.unreadable = 0
        self.bytes = 0

    # -- schemas / channels ----------------------------------------------------------------
    def _schema_id(self, name: str, encoding: str, data_fn) -> int:
        key = (name, encoding)
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._schemas[key] = self._writer.register_schema(name, encoding, data_fn())
        return sid

    def channel(self, topic: str, schema: str, *, encoding: str = WIRE_ENCODING, schema_encoding: str = "jsonschema",
                schema_data=None, metadata: dict[str, str] | None = None) -> int:
        """The channel id of (topic, schema), registering both on first use."""
        key = (topic, schema)
        cid = self._channels.get(key)
        if cid is None:
            if not schema:
                sid = 0
            elif schema_data is not None:
                sid = self._schema_id(schema, schema_encoding, lambda: schema_data)
            else:
                sid = self._schema_id(schema, schema_encoding, lambda: schema_document(MESSAGE_BY_SCHEMA[schema]))
            cid = self._channels[key] = self._writer.register_channel(topic, encoding, sid, metadata or {})
        return cid

    # -- messages ----------------------------------------------------------------------------
    def add_wire(self, key: str, payload: bytes, recv_ns: int) -> str:
        """Record one payload as received; returns its schema name ('' if unreadable)."""
        schema, send_ns, seq = "", recv_ns, 0
        try:
            head = peek_header(payload).get("header")
            if isinstance(head, dict) and head.get("schema") in MESSAGE_BY_SCHEMA:
                schema = head["schema"]
                send_ns = int(head.get("send_ns") or recv_ns)
                seq = int(head.get("seq") or 0)
        except (DecodeError, TypeError, ValueError):
            pass
        if not schema:
            self.unreadable += 1
        meta = {"wire_version": MESSAGE_BY_SCHEMA[schema].VERSION, "qos": MESSAGE_BY_SCHEMA[schema].QOS} if schema else {}
        cid = self.channel(key, schema, metadata=meta)
        self._add(cid, recv_ns, payload, max(0, send_ns), seq)
        return schema

    def add_encoded(self, channel_id: int, log_time: int, data: bytes) -> None:
        """Record an already encoded message (a visual channel) on ``channel_id``."""
        self._add(channel_id, log_time, data, log_time, 0)

    def _add(self, cid: int, log_time: int, data: bytes, publish_time: int, seq: int) -> None:
        self._writer.add_message(cid, log_time=int(log_time), data=data, publish_time=int(publish_time),
                                 sequence=int(seq) & 0xFFFFFFFF)
        self.written += 1
        self.bytes += len(data)
        self._pending = True
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush if messages wait and ``flush_period_s`` passed since the last flush
        (called on every message and by the recorder's loop when the bus is quiet)."""
        if self._pending and self._clock() - self._last_flush >= self._period:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS."""
        self._writer.flush()
        self._last_flush = self._clock()
        self._pending = False

    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file."""
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()


def read_site_metadata(path: str | Path) -> dict[str, str] | None:
    """The ``sapcope.site`` metadata of a recording (site, toml, overrides), or None."""
    for reader_type in (make_reader, NonSeekingReader):  # the second for a file without summary
        with open(path, "rb") as f:
            try:
                for record in reader_type(f).iter_metadata():
                    if record.name == SITE_METADATA:
                        return dict(record.metadata)
            except McapError:
                continue
            except Exception:  # a torn file can fail in the seeking reader in other ways
                continue
    return None


def load_recorded_site(path: str | Path, extra_overrides: Iterable[str] = ()):
    """The SiteConfig a recording was made with (from its metadata, then
    ``extra_overrides``), or None."""
    import tempfile


    meta = read_site_metadata(path)
    if not meta or not meta.get("toml"):
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(meta["toml"])
    try:
        return load_site(f.name, [*json.loads(meta.get("overrides") or "[]"), *extra_overrides])
    finally:
        Path(f.name).unlink(missing_ok=True)


def _matches(topic: str, patterns: tuple[str, ...] | None) -> bool:
    if not patterns:
        return True
    import zenoh

    return any(zenoh.KeyExpr(p).intersects(zenoh.KeyExpr(topic)) for p in patterns)


def iter_records(path: str | Path, keys: Iterable[str] | None = None, *, wire_only: bool = True,
                 stats: dict[str, Any] | None = None) -> Iterator[tuple[WireRecord, str]]:
    """Every recorded message in log-time order as ``(record, message encoding)``,
    optionally only the topics matching Zenoh key expressions ``keys``, and
    only the bus channels (``wire_only``; visual channels otherwise too).

    A file without summary (its writer was killed) is read linearly up to the
    last complete record; ``stats["truncated"]`` says so.
    """
    patterns = tuple(keys) if keys else None
    stats = stats if stats is not None else {}
    stats["truncated"] = False
    cache: dict[int, bool] = {}

    def wanted(channel) -> bool:
        ok = cache.get(channel.id)
        if ok is None:
            ok = cache[channel.id] = ((not wire_only or channel.message_encoding == WIRE_ENCODING)
                                      and _matches(channel.topic, patterns))
        return ok

    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None:
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                if wanted(channel):
                    yield (WireRecord(channel.topic, schema.name if schema else "", message.log_time,
                                      message.publish_time, message.data), channel.message_encoding)
            return
    stats["truncated"] = True
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if wanted(channel):
                    yield (WireRecord(channel.topic, schema.name if schema else "", message.log_time,
                                      message.publish_time, message.data), channel.message_encoding)
        except McapError as exc:  # the torn tail of a killed writer
            stats["tail_error"] = f"{type(exc).__name__}: {exc}"
