"""`sapcope status --site FILE [--once] [--interval S]`: the operator's first
look at a running site, in the terminal.

Every second (``--interval``) it redraws, from one Zenoh session (process
"status", no liveliness token of its own):

- processes: every liveliness token under ``sapcope/<site>/alive/**`` and
  every process that sent Health, with alive/GONE, its status, the age of its
  last Health, its counters and its rejected messages by reason;
- nodes: the central layer's coverage of each node (ok / silent / gone) and
  its capture -> arrival latency p50; the bridge's capture -> command latency;
- keys: the message rate (Hz) and mean size of every key on the bus, over
  the last ``--window`` seconds.

``--once`` prints one snapshot after ``--wait`` seconds and exits (scripts, CI).
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time

from schemas import keys
from schemas.bus import Bus
from schemas.messages import Health
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args


class RateMeter:
    """Per-key arrival times and sizes over a sliding window (thread safe)."""

    def __init__(self, window_s: float, start_ns: int | None = None) -> None:
        self.window_ns = int(window_s * 1e9)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self._seen: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self._lock = threading.Lock()

    def add(self, key: str, size: int, t_ns: int) -> None:
        with self._lock:
            self._seen[key].append((t_ns, size))

    def rates(self, now_ns: int) -> dict[str, tuple[float, float]]:
        """key -> (rate Hz, mean size bytes) over the window ending at ``now_ns``."""
        out = {}
        span_s = max(1e-3, min(self.window_ns, now_ns - self.start_ns) / 1e9)  # a young meter: its age
        with self._lock:
            for key, q in self._seen.items():
                while q and q[0][0] < now_ns - self.window_ns:
                    q.popleft()
                if q:
                    out[key] = (len(q) / span_s, sum(s for _, s in q) / len(q))
        return out


def render(site: str, alive: set[str], health: dict[str, tuple[int, Health]], rates: dict[str, tuple[float, float]],
           now_ns: int) -> list[str]:
    """The status screen as lines (pure: everything it shows is an argument)."""
    lines = [f"sapcope status: site {site}   {time.strftime('%H:%M:%S', time.gmtime(now_ns / 1e9))} UTC", ""]
    lines.append(f"{'process':<22} {'alive':<6} {'status':<9} {'health age':>10}  counters / rejected")
    for name in sorted(alive | set(health)):
        rx, h = health.get(name, (None, None))
        age = f"{(now_ns - rx) / 1e9:8.1f} s" if rx is not None else "        -"
        counters = " ".join(f"{k}={v}" for k, v in sorted(h.counters.items())) if h else ""
        rejected = " ".join(f"{k}={v}" for k, v in sorted(h.rejected.items())) if h and h.rejected else "none"
        lines.append(f"{name:<22} {'yes' if name in alive else 'GONE':<6} {h.status if h else '-':<9} {age:>10}  "
                     f"{counters[:90]}")
        lines.append(f"{'':<51}rejected: {rejected}")
    central = next((h for n, (_, h) in health.items() if n.startswith("central/")), None)
    bridge = next((h for n, (_, h) in health.items() if n.startswith("bridge/")), None)
    lines += ["", f"{'node':<12} {'coverage':<9} {'latency p50 (capture -> CL)':>28}"]
    if central is not None:
        for key, state in sorted(central.detail.items()):
            if key.startswith("node/"):
                node = key[5:]
                lat = central.detail.get(f"latency_ms_p50/{node}", "-")
                lines.append(f"{node:<12} {state:<9} {lat:>25} ms")
    else:
        lines.append("(no Health from the central layer yet)")
    if bridge is not None:
        lines.append(f"bridge: capture -> command latency p50 {bridge.detail.get('latency_ms_p50', '-')} ms, "
                     f"p99 {bridge.detail.get('latency_ms_p99', '-')} ms")
    lines += ["", f"{'key':<48} {'rate Hz':>8} {'mean size':>10}"]
    for key, (rate, size) in sorted(rates.items()):
        lines.append(f"{key:<48} {rate:8.1f} {size / 1024:8.1f} KB")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sapcope status", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_site_arguments(p)
    p.add_argument("--interval", type=float, default=1.0, help="redraw period [s]")
    p.add_argument("--window", type=float, default=5.0, help="rate window [s]")
    p.add_argument("--once", action="store_true", help="print one snapshot after --wait seconds and exit")
    p.add_argument("--wait", type=float, default=3.0, help="with --once: listen this long first [s]")
    args = p.parse_args(argv)
    if args.interval <= 0 or args.window <= 0 or args.wait < 0:
        p.error("--interval and --window must be > 0, --wait >= 0")
    site = site_from_args(args)
    stop = stop_event()
    meter = RateMeter(args.window)
    health: dict[str, tuple[int, Health]] = {}
    lock = threading.Lock()

    def on_health(h: Health) -> None:
        with lock:
            health[f"{h.process}/{h.header.source}"] = (time.time_ns(), h)

    with Bus(site.zenoh, site=site.site, process="status", source="tty", alive_token=False, stop=stop) as bus:
        watcher = bus.watch_alive()
        bus.subscriber(keys.all_health(site.site), Health, callback=on_health)
        bus.session.declare_subscriber(f"{keys.ROOT}/{site.site}/**", lambda s: meter.add(
            str(s.key_expr), len(s.payload), time.time_ns()))
        if args.once:
            stop.wait(args.wait)
        while True:
            now = time.time_ns()
            with lock:
                snapshot = dict(health)
            screen = render(site.site, watcher.alive(), snapshot, meter.rates(now), now)
            if args.once:
                print("\n".join(screen), flush=True)
                return 0
            sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(screen) + "\n")
            sys.stdout.flush()
            if stop.wait(args.interval):
                return 0
