"""`python -m sapcope.bus_cost RUN.mcap [--pairs 2] [--seconds 20] [--json PATH]`:
what a recorder costs the bus itself, without the demo's CPU-heavy processes.

A fresh router; the recording replayed at speed 1 as background traffic
(every key, commands included: no bridge listens); a probe publishes a
PlanCommand (command QoS: reliable, express, blocking) every 20 ms on its own
key, and a subscriber in this process measures the
send -> receive latency of the probe. Phases alternate without and with a
`sapcope record` of ``sapcope/<site>/**`` running (``--pairs`` of each);
rows: {"phase", "recorder", "n", "p50_ms", "p99_ms"}.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np

from recorder.replay import replay
from sapcope.launcher import Launcher, ProcessSpec, cli, free_port
from schemas import keys
from schemas.bus import Bus
from schemas.config import load_site
from schemas.messages import PlanCommand


def _phase(site, endpoint: str, seconds: float, recording: str, with_recorder: bool, log_dir: Path) -> dict:
    lat: list[float] = []
    with Launcher(log_dir) as launcher:
        with Bus(site.zenoh, site=site.site, process="probe", source="bench") as bus:
            watcher = bus.watch_alive()
            if with_recorder:
                launcher.start(ProcessSpec("recorder", cli(
                    "record", "--site", str(site_path_of(site)), "--set", f'zenoh.connect=["{endpoint}"]',
                    "--out", str(log_dir / "cost.mcap"))))
                deadline = time.monotonic() + 60
                while "recorder/rec" not in watcher.alive():
                    launcher.check()
                    if time.monotonic() > deadline:
                        raise TimeoutError("recorder not alive")
                    time.sleep(0.1)
            key = keys.command(site.site, "probe")
            pub = bus.publisher(key, PlanCommand)
            bus.subscriber(key, PlanCommand, callback=lambda m: lat.append((time.time_ns() - m.header.send_ns) / 1e6))
            stop = threading.Event()
            background = threading.Thread(target=replay, args=(recording, site),
                                          kwargs=dict(stop=stop, loop=True, include_commands=True), daemon=True)
            background.start()
            time.sleep(1.0)
            lat.clear()
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                now = time.time_ns()
                pub.put(PlanCommand(robot_id="probe", u0=np.zeros(4), u_seq=np.zeros((20, 4)), x_pred=np.zeros((21, 3)),
                                    plan_ns=now, valid_until_ns=now + 10**9))
                time.sleep(0.02)
            stop.set()
            background.join(5)
    a = np.asarray(lat)
    return {"recorder": with_recorder, "n": int(a.size), "p50_ms": round(float(np.median(a)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3)}


_SITE_PATHS: dict[int, Path] = {}


def site_path_of(site) -> Path:
    return _SITE_PATHS[id(site)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sapcope.bus_cost", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording")
    p.add_argument("--site", default=str(Path(__file__).resolve().parents[1] / "deploy" / "site.toml"))
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--json", default=None)
    p.add_argument("--logs", default="/tmp/sapcope_bus_cost")
    a = p.parse_args(argv)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    site = load_site(a.site, [f'zenoh.connect=["{endpoint}"]'])
    _SITE_PATHS[id(site)] = Path(a.site).resolve()
    rows = []
    with Launcher(Path(a.logs) / "router") as launcher:
        launcher.start(ProcessSpec("router", cli("router", "--listen", endpoint), ready_port=port))
        launcher.wait_ready()
        for k in range(a.pairs):
            for with_rec in ((False, True) if k % 2 == 0 else (True, False)):
                row = {"phase": len(rows) + 1, **_phase(site, endpoint, a.seconds, a.recording, with_rec,
                                                         Path(a.logs) / f"phase{len(rows) + 1}")}
                rows.append(row)
                print(json.dumps(row), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"bench": "bus_cost", "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
