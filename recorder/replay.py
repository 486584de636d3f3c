"""`sapcope replay RUN.mcap --site FILE [--speed X] [--keys ...] [--loop] [--keep-stamps]`:
publish a recording's messages on the bus again, with their recorded spacing.

Message i (receive time L_i in the recording, L_0 the first) is published at

    T_i = T_0 + (L_i - L_0) / speed          (speed > 0; T_0 = when replay starts)

and, unless ``--keep-stamps``, every stamp in it is rebased by the same
amount, so receivers see live-looking data whose ages are those recorded:
    s' = s + (T_i - L_i)                     for s in header.capture_ns, header.send_ns
                                             and every other *_ns field or int array (0 stays 0)

With ``--speed 0`` messages go out as fast as the transport takes them
(reliable, congestion control BLOCK: back-pressure from the router) and
T_i is the actual publish time. With ``--keep-stamps`` the payloads are
published byte for byte as recorded. Only the bus channels are replayed
(not the visual ones); ``--keys`` takes Zenoh key expressions (or the
recorder's short names) matched against the recorded keys.

Commands (``PlanCommand``) are not replayed unless ``--include-commands``:
rebased, a recorded plan looks fresh to a running bridge, which must never
move a bed from yesterday's data. (A site with router access control also
refuses a command put by any subject but the central layer's.)

Receivers with latest-wins queues (perception) may still drop messages
when they fall behind at ``--speed 0``; their Health counts it.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path

import numpy as np

from recorder.record import key_expressions
from schemas.bus import Bus
from schemas.codec import encode_map, peek_header
from schemas.shell.signals import stop_event
from schemas.shell.site_args import site_from_args

log = logging.getLogger("sapcope.replay")


def rebase_stamps(payload: bytes, offset_ns: int) -> bytes:
    """The payload with every nonzero stamp moved by ``offset_ns`` (see module docstring)."""
    data = peek_header(payload)
    head = dict(data.get("header") or {})
    for name in ("capture_ns", "send_ns"):
        if isinstance(head.get(name), int) and head[name] > 0:
            head[name] = max(0, head[name] + offset_ns)
    data["header"] = head
    for name, value in list(data.items()):
        if not name.endswith("_ns"):
            continue
        if type(value) is int and value > 0:
            data[name] = max(0, value + offset_ns)
        elif isinstance(value, np.ndarray) and value.dtype.kind in "iu":
            shifted = value.astype(np.int64)
            shifted[shifted > 0] += offset_ns
            data[name] = np.maximum(shifted, 0).astype(value.dtype)
    return encode_map(data)


def replay(path: str | Path, site, *, speed: float = 1.0, key_exprs: list[str] | None = None, loop: bool = False,
           keep_stamps: bool = False, stop: threading.Event | None = None, progress: bool = False,
           bus=None, include_commands: bool = False) -> dict[str, int]:
    """Publish the recording (see module docstring); returns counters. Opens
    its own Bus (process "replay") unless ``bus`` is given."""
    from recorder.mcap_io import MESSAGE_BY_SCHEMA, iter_records

    if speed < 0:
        raise ValueError(f"--speed must be >= 0, got {speed}")
    stop = stop or threading.Event()
    own = bus is None
    if own:
        bus = Bus(site.zenoh, site=site.site, process="replay", source="mcap", stop=stop).open()
    publishers: dict[str, object] = {}
    counts = {"published": 0, "skipped": 0, "commands_withheld": 0, "loops": 0, "late_ms_max": 0}
    try:
        while not stop.is_set():
            stats: dict = {}
            t0 = time.time_ns()
            l0 = None
            last_print = time.monotonic()
            for rec, _ in iter_records(path, key_exprs, stats=stats):
                if stop.is_set():
                    break
                message_type = MESSAGE_BY_SCHEMA.get(rec.schema)
                if message_type is None:
                    counts["skipped"] += 1  # unreadable when recorded: no QoS class, nothing a receiver takes
                    continue
                if message_type.QOS == "command" and not include_commands:
                    counts["commands_withheld"] += 1
                    continue
                l0 = rec.log_time if l0 is None else l0
                if speed > 0:
                    due = t0 + int((rec.log_time - l0) / speed)
                    wait = (due - time.time_ns()) / 1e9
                    if wait > 0 and stop.wait(wait):
                        break
                    counts["late_ms_max"] = max(counts["late_ms_max"], int((time.time_ns() - due) / 1e6))
                else:
                    due = time.time_ns()
                payload = rec.payload if keep_stamps else rebase_stamps(rec.payload, due - rec.log_time)
                pub = publishers.get(rec.key)
                if pub is None:
                    pub = publishers[rec.key] = bus.raw_publisher(rec.key, message_type.QOS, block=speed == 0)
                pub.put(payload)
                counts["published"] += 1
                if progress and time.monotonic() - last_print >= 2.0:
                    last_print = time.monotonic()
                    print(f"replay: {counts['published']} messages, recording t={(rec.log_time - l0) / 1e9:.1f} s",
                          flush=True)
            if stats.get("truncated"):
                log.warning("%s has no summary (its recorder was killed): replayed up to its last complete chunk", path)
            counts["loops"] += 1
            if not loop:
                break
    finally:
        for pub in publishers.values():
            pub.undeclare()
        if own:
            bus.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sapcope replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--site", default=None, metavar="FILE",
                   help="site TOML (default: the site stored in the recording)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value, e.g. --set 'zenoh.connect=[\"tcp/127.0.0.1:7447\"]'")
    p.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast; 0 = as fast as possible)")
    p.add_argument("--keys", nargs="+", default=None, metavar="KEY",
                   help="only these key expressions / short names (detections tracks cmd state truth health)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--keep-stamps", action="store_true", help="publish the recorded bytes unchanged (no rebasing)")
    p.add_argument("--include-commands", action="store_true",
                   help="also replay PlanCommands (never next to a live bridge that drives a real bed)")
    args = p.parse_args(argv)
    if args.speed < 0:
        p.error("--speed must be >= 0")
    if not Path(args.recording).is_file():
        p.error(f"{args.recording} does not exist")
    if args.site is not None:
        site = site_from_args(args)
    else:
        from recorder.mcap_io import load_recorded_site

        site = load_recorded_site(args.recording, args.overrides)
        if site is None:
            p.error(f"{args.recording} holds no site config: pass --site FILE")
    keys = key_expressions(site.site, args.keys) if args.keys else None
    counts = replay(args.recording, site, speed=args.speed, key_exprs=keys, loop=args.loop,
                    keep_stamps=args.keep_stamps, stop=stop_event(), progress=True,
                    include_commands=args.include_commands)
    print(f"replay: done, {counts}", flush=True)
    return 0
