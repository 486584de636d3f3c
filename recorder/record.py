"""`sapcope record --site FILE --out RUN.mcap [--keys ...] [--duration S]`:
write every message on the site's bus, byte for byte, into an MCAP file.

One Zenoh session (process "recorder"), raw subscribers on the site's keys
(default ``sapcope/<site>/**``; ``--keys`` takes key expressions or the
short names detections, tracks, cmd, state, truth, health). Zenoh's
callback thread only stamps the receive time and appends ``(key, payload,
t)`` (no wake-up: the writer polls every 50 ms) to a queue bounded in messages and bytes (``--queue-messages``,
``--queue-mb``): when it is full the new message is dropped and counted, so
memory is bounded at any rate. The main thread writes the queue into the
file (``recorder.mcap_io.BusWriter``: one channel per key, its schema, zstd
chunks flushed every ``--flush-s``) and, unless ``--no-viz``, the visual
channels for Foxglove (``recorder.visual``). It publishes its Health
(written, dropped, unreadable, queued) each second. Visual messages are
decoded only when one of their channels is due (``VisualChannels.wants``).

At most lost on SIGKILL: the open chunk (<= ``--flush-s`` seconds of
messages, <= ``--chunk-kb``) plus the queue (normally empty; bounded as
above). On SIGTERM/SIGINT or at ``--duration`` it drains the queue and
writes the summary and indexes.
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import threading
import time
from pathlib import Path

from recorder.visual import VisualChannels
from schemas import keys
from schemas.bus import Bus, HealthReporter
from schemas.codec import decode
from schemas.errors import DecodeError
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args

log = logging.getLogger("sapcope.record")
VISUAL_SCHEMAS = ("sapcope.Tracks", "sapcope.RobotState", "sapcope.PlanCommand", "sapcope.WorldTruth",
                  "sapcope.Health")


def key_expressions(site: str, names: list[str] | None) -> list[str]:
    """Key expressions of the short names (or expressions) in ``names``; default everything of the site."""
    short = {
        "detections": keys.all_detections(site),
        "tracks": keys.tracks(site),
        "cmd": f"{keys.ROOT}/{site}/robot/*/cmd",
        "state": f"{keys.ROOT}/{site}/robot/*/state",
        "truth": keys.truth(site),
        "health": keys.all_health(site),
    }
    if not names:
        return [f"{keys.ROOT}/{keys.check_name(site, 'site')}/**"]
    out = []
    for name in names:
        for part in str(name).split(","):
            if part:
                out.append(short.get(part, part))
    return out


class SampleQueue:
    """A FIFO of (key, payload, recv_ns) bounded in messages and bytes; a
    message that does not fit is dropped (counted), never an older one."""

    def __init__(self, max_messages: int, max_bytes: int) -> None:
        if max_messages < 1 or max_bytes < 1:
            raise ValueError(f"queue bounds must be >= 1, got {max_messages} messages, {max_bytes} bytes")
        self.max_messages, self.max_bytes = max_messages, max_bytes
        self._items: collections.deque = collections.deque()
        self._bytes = 0
        self._cond = threading.Condition()
        self.dropped = 0
        self.received = 0
        self.peak = 0

    def put(self, key: str, payload: bytes, recv_ns: int) -> bool:
        with self._cond:
            self.received += 1
            if len(self._items) >= self.max_messages or self._bytes + len(payload) > self.max_bytes:
                self.dropped += 1
                return False
            self._items.append((key, payload, recv_ns))
            self._bytes += len(payload)
            self.peak = max(self.peak, len(self._items))
            return True  # no notify: the writer polls (one wake-up per period, not per message)

    def get_all(self, wait_s: float) -> list[tuple[str, bytes, int]]:
        """Everything queued, after sleeping ``wait_s`` if nothing is."""
        if not self._items and wait_s > 0:
            time.sleep(wait_s)
        with self._cond:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            return items

    def __len__(self) -> int:
        return len(self._items)


class Recorder:
    """Bus -> MCAP (see module docstring); ``run`` blocks until ``stop`` or the duration."""

    def __init__(self, site, out: str | Path, *, key_exprs: list[str], viz: bool = True,
                 queue_messages: int = 20000, queue_bytes: int = 256 << 20, chunk_bytes: int = 1 << 20,
                 flush_period_s: float = 1.0, source: str = "rec", site_toml: str | None = None,
                 site_overrides: list[str] | tuple[str, ...] = ()) -> None:
        from recorder.mcap_io import BusWriter

        self.site = site
        self.key_exprs = key_exprs
        self.source = source
        self.queue = SampleQueue(queue_messages, queue_bytes)
        self.writer = BusWriter(out, chunk_bytes=chunk_bytes, flush_period_s=flush_period_s, site_toml=site_toml,
                                site_name=site.site, site_overrides=site_overrides)
        self.viz = None
        if viz:
            self.viz = VisualChannels(site)
        self._viz_channels: dict[str, int] = {}
        self.viz_errors = 0

    def _on_sample(self, sample) -> None:
        self.queue.put(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _write(self, key: str, payload: bytes, recv_ns: int) -> None:
        schema = self.writer.add_wire(key, payload, recv_ns)
        if self.viz is None or schema not in VISUAL_SCHEMAS or not self.viz.wants(schema, recv_ns):
            items = self.viz.tick(recv_ns) if self.viz is not None else []
            for topic, t_ns, fox in items:
                self.write_visual(topic, t_ns, fox)
            return
        from recorder.mcap_io import MESSAGE_BY_SCHEMA

        try:
            msg = decode(payload, MESSAGE_BY_SCHEMA[schema])
            items = self.viz.on_message(msg, recv_ns)
        except DecodeError:
            return  # recorded raw; not drawable
        except Exception:
            self.viz_errors += 1
            log.exception("visual channel conversion failed (%d so far)", self.viz_errors)
            return
        for topic, t_ns, fox in items:
            self.write_visual(topic, t_ns, fox)

    def write_visual(self, topic: str, t_ns: int, fox) -> None:
        cid = self._viz_channels.get(topic)
        if cid is None:
            schema = fox.get_schema()
            cid = self._viz_channels[topic] = self.writer.channel(
                topic, schema.name, encoding=schema.encoding, schema_encoding=schema.encoding,
                schema_data=bytes(schema.data))
        self.writer.add_encoded(cid, t_ns, fox.encode())

    def counters(self) -> dict[str, int]:
        return {"received": self.queue.received, "written": self.writer.written, "dropped": self.queue.dropped,
                "unreadable": self.writer.unreadable, "queued": len(self.queue), "queue_peak": self.queue.peak,
                "bytes": self.writer.bytes, "viz_errors": self.viz_errors}

    def run(self, *, stop: threading.Event, duration_s: float | None = None) -> int:
        t_end = None if duration_s is None else time.monotonic() + duration_s
        with Bus(self.site.zenoh, site=self.site.site, process="recorder", source=self.source, stop=stop) as bus:
            subs = [bus.session.declare_subscriber(k, self._on_sample) for k in self.key_exprs]
            health = HealthReporter(bus, period_s=1.0)
            log.info("recording %s into %s", ", ".join(self.key_exprs), self.writer.path)
            try:
                while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                    for item in self.queue.get_all(0.05):
                        self._write(*item)
                    self.writer.maybe_flush()
                    health.tick(status="degraded" if self.queue.dropped else "ok", counters=self.counters())
            finally:
                for sub in subs:
                    sub.undeclare()
                for item in self.queue.get_all(0.0):  # what arrived before the undeclare
                    self._write(*item)
                self.writer.close()
        c = self.counters()
        log.info("recorded %d messages (%d bytes) into %s; dropped %d, unreadable %d",
                 c["written"], c["bytes"], self.writer.path, c["dropped"], c["unreadable"])
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sapcope record", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_site_arguments(p)
    p.add_argument("--out", required=True, metavar="RUN.mcap", help="the MCAP file to write")
    p.add_argument("--keys", nargs="+", default=None, metavar="KEY",
                   help="key expressions or short names (detections tracks cmd state truth health); default all")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--no-viz", action="store_true", help="raw bus channels only (no Foxglove visual channels)")
    p.add_argument("--flush-s", type=float, default=1.0, help="close and write the open chunk at least this often")
    p.add_argument("--chunk-kb", type=int, default=1024, help="close a chunk beyond this size [KiB]")
    p.add_argument("--queue-messages", type=int, default=20000, help="queue bound in messages (drops beyond)")
    p.add_argument("--queue-mb", type=float, default=256.0, help="queue bound in MiB (drops beyond)")
    p.add_argument("--name", default="rec", help="this recorder's source name (liveliness recorder/NAME)")
    p.add_argument("--nice", type=int, default=0,
                   help="CPU niceness to add to this process (default 0). Measured: nice 10 did not lower the "
                        "bridge latency on a loaded machine, and a starved subscriber of the reliable, blocking "
                        "command key can hold up the router's delivery of commands")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    site = site_from_args(args)
    if args.nice:
        # Before the Zenoh session opens: its threads inherit the niceness (Linux: per thread).
        os.nice(max(0, args.nice))
    if args.duration is not None and args.duration <= 0:
        raise SystemExit("sapcope record: --duration must be > 0")
    recorder = Recorder(
        site, args.out, key_exprs=key_expressions(site.site, args.keys), viz=not args.no_viz,
        queue_messages=args.queue_messages, queue_bytes=int(args.queue_mb * (1 << 20)),
        chunk_bytes=args.chunk_kb * 1024, flush_period_s=args.flush_s, source=keys.check_name(args.name, "--name"),
        site_toml=Path(args.site).read_text(encoding="utf-8"), site_overrides=args.overrides,
    )
    return recorder.run(stop=stop_event(), duration_s=args.duration)
