"""Start order and small data losses (issue 13, Deliver 3 and 8), with real
processes and a real router on loopback:

- a client opened before its router waits (bounded backoff), gives up only
  when told to stop, and names a config zenoh rejects in one line;
- every process of the demo started 10 s before the router connects within
  2 s of the router's start, rejoins a restarted router, and the demo then
  completes (no moving contact); the router exits within its grace period;
- `sapcope demo` stopped by SIGTERM still writes metrics.json (interrupted);
- `sapcope sim --record` leaves a readable recording when SIGKILLed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sapcope.launcher import free_port
from schemas.bus import RETRY_MAX_S, WAIT_LOG_EVERY_S, Bus, open_session
from schemas.config.zenoh import ZenohConfig
from schemas.errors import BusError, BusStopped

ROOT = Path(__file__).resolve().parents[1]
SITE = ROOT / "deploy" / "site.toml"
PY = sys.executable


def test_open_session_waits_until_stopped():
    cfg = ZenohConfig(connect=(f"tcp/127.0.0.1:{free_port()}",))
    stop = threading.Event()
    threading.Timer(1.5, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(BusStopped, match="stopped while waiting"):
        open_session(cfg, stop=stop, what="test")
    waited = time.monotonic() - t0
    assert 1.5 <= waited <= 1.5 + RETRY_MAX_S + 0.5, waited


def test_a_config_zenoh_rejects_is_one_line_not_a_wait(tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(BusError, match=f"zenoh config file {missing}: No such file"):
        Bus(ZenohConfig(config_file=missing), site="s", process="p", source="x").open()
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(BusError, match="cannot open the zenoh session") as info:
        Bus(ZenohConfig(config_file=broken), site="s", process="p", source="x").open()
    assert "\n" not in str(info.value)


def test_process_exit_codes_are_distinct_and_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([PY, "-m", "sapcope.cli", *args], capture_output=True, text=True, env=env,
                              timeout=120, cwd=ROOT)

    bad_key = run("bridge", "--site", str(SITE), "--set", "bridge.nope=1")
    bad_zenoh = run("bridge", "--site", str(SITE), "--set", f"zenoh.config_file={tmp_path / 'missing.json5'}")
    no_board = run("bridge", "--site", str(SITE), "--set", "bridge.driver=serial",
                   "--set", f"bridge.serial_port={tmp_path / 'ttyNONE'}")
    real = ["--set", "perception.detector.backend=torchscript", "--set",
            f"perception.detector.model_path={tmp_path / 'missing.pt'}"]
    no_source = run("edge", "--site", str(SITE), "--node", "isn1", *real)
    with_sources = tmp_path / "site.toml"  # every camera gets a (missing) video file as its source
    with_sources.write_text(SITE.read_text().replace("[[nodes.cameras]]\n",
                                                     f'[[nodes.cameras]]\nsource = "{tmp_path / "none.mp4"}"\n'))
    no_model = run("edge", "--site", str(with_sources), "--node", "isn1", *real)
    codes = {"config": bad_key.returncode, "bus": bad_zenoh.returncode, "device": no_board.returncode,
             "camera without source": no_source.returncode, "missing model": no_model.returncode}
    print(codes)
    # a missing model names perception.detector: a config error (edge_node/node.py, issue 16)
    assert codes == {"config": 2, "bus": 3, "device": 4, "camera without source": 2, "missing model": 2}
    assert "needs nodes.cameras.source" in no_source.stderr and "missing.pt does not exist" in no_model.stderr
    for out in (bad_zenoh, no_board, no_source, no_model):
        assert "Traceback" not in out.stderr
        assert out.stderr.strip().count("\n") == 0, out.stderr


def test_processes_started_before_their_router_connect_and_the_demo_completes(tmp_path):
    from sapcope.demo import _metrics
    from sapcope.system import LocalSystem

    early = 10.0
    with LocalSystem(SITE, run_dir=tmp_path) as system:
        launcher = system.launcher
        clients = [n for n in system.specs if n not in ("router", "sim")]
        t_start = time.monotonic()
        for name in clients:
            launcher.start(system.specs[name])
        # every client is in its wait loop (kernels loaded), and 10 s have passed
        deadline = t_start + 240.0
        while True:
            launcher.check()
            waiting = {n for n in clients if "no zenoh router at" in launcher.procs[n].log_text()}
            if waiting == set(clients) and time.monotonic() - t_start >= early:
                break
            assert time.monotonic() < deadline, f"not all waiting for the router: {set(clients) - waiting}"
            time.sleep(0.2)
        t_router = time.monotonic()
        launcher.start(system.specs["router"])
        launcher.wait_ready(["router"], timeout=30)
        t_listening = time.monotonic()

        seen: dict[str, float] = {}
        lost: dict[str, float] = {}

        def on_change(name: str, alive: bool) -> None:
            (seen if alive else lost).setdefault(name, time.monotonic())

        cfg = system.site.zenoh.model_copy(update={"connect": (system.router_endpoint,)})
        system.bus = Bus(cfg, site=system.site.site, process="observer", source="test").open()
        system.watcher = system.bus.watch_alive(on_change)
        names = {system.alive_name(n) for n in clients}
        while not names <= set(seen) and time.monotonic() - t_listening < 30:
            launcher.check()
            time.sleep(0.05)
        after_start = {n: round(seen[n] - t_router, 2) for n in sorted(seen) if n in names}
        after_listen = {n: round(seen[n] - t_listening, 2) for n in sorted(seen) if n in names}
        print(f"router started {t_router - t_start:.1f} s after the clients, listening after "
              f"{t_listening - t_router:.2f} s; clients alive (s after the router's start) {after_start}, "
              f"(s after it listened) {after_listen}")
        assert set(after_start) == names
        for name in clients:  # the wait is logged once per interval, not once per attempt
            lines = launcher.procs[name].log_text().count("no zenoh router at")
            assert 1 <= lines <= 2 + (t_listening - t_start) / WAIT_LOG_EVERY_S, (name, lines)
        # the observer's own session and token delivery are inside these figures
        assert max(after_listen.values()) <= 2.0, after_listen

        # a router restart: every client rejoins without a restart of its own
        launcher.kill("router")
        time.sleep(1.0)
        seen.clear()
        t_restart = time.monotonic()
        launcher.start(system.specs["router"])
        launcher.wait_ready(["router"], timeout=30)
        while not names <= set(seen) and time.monotonic() - t_restart < 30:
            launcher.check()
            time.sleep(0.05)
        rejoined = {n: round(seen[n] - t_restart, 2) for n in sorted(seen) if n in names}
        print(f"after a router restart, alive again (s after its start) {rejoined}")
        assert set(rejoined) == names, f"did not rejoin: {names - set(rejoined)}"

        # the demo runs to the goal on this bus
        from schemas import keys
        from schemas.messages import Health, RobotState, WorldTruth

        system._truth = system.bus.subscriber(keys.truth(system.site.site), WorldTruth, capacity=1024)
        system.bus.subscriber(keys.all_health(system.site.site), Health, callback=system._on_health)
        system.bus.subscriber(keys.robot_state(system.site.site, system.site.bridge.robot_id), RobotState,
                              callback=lambda s: system._append(system.rec.states, s))
        launcher.start(system.specs["sim"])
        system.wait_alive(["sim"], 60)
        t0 = time.monotonic()
        while not system.world_done() and system.world_time() < 150:
            system.poll()
            time.sleep(0.05)
        system.run_for(0.5, until_done=False)
        codes = system.close()
    metrics = _metrics(system.rec, system.site, codes, time.monotonic() - t0)
    print({k: metrics[k] for k in ("completed", "collisions", "moving_contacts", "time_s", "clearance_min_m")
           if k in metrics}, "exit codes", codes)
    assert metrics["completed"], metrics
    assert metrics["moving_contacts"] == 0  # the demo's own criterion (sapcope/demo.py)
    assert codes["router"] == 0, "the router did not exit within its grace period on SIGTERM"


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "sapcope.cli", *args], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_demo_stopped_by_sigterm_still_writes_its_metrics(tmp_path):
    out = tmp_path / "demo"
    proc = _cli("demo", "--out", str(out))
    lines = []
    for line in proc.stdout:  # wait until it runs its processes
        lines.append(line)
        if "starting" in line:
            break
    time.sleep(5.0)
    proc.send_signal(signal.SIGTERM)
    rest, _ = proc.communicate(timeout=60)
    print("".join(lines) + rest[-1500:])
    assert proc.returncode == 128 + signal.SIGTERM
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["failure"] == "interrupted"
    assert metrics["processes_left_behind"] == []


def test_sim_record_is_readable_after_sigkill(tmp_path, router):
    record = tmp_path / "run.npz"
    proc = _cli("sim", "--site", str(SITE), "--set", f'zenoh.connect=["{router}"]', "--no-wait",
                "--timeout", "60", "--record", str(record))
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if record.exists():
                with np.load(record) as first:
                    if first["t"].size and first["t"][-1] >= 2.0:
                        break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        proc.kill()
        proc.wait()
    with np.load(record) as data:
        t = data["t"]
        print(f"after SIGKILL: {t.size} samples up to t = {t[-1]:.2f} s, partial {bool(data['partial'])}")
        assert t.size > 0 and t[-1] >= 2.0
        assert bool(data["partial"]) and not bool(data["completed"])
        assert data["robot"].shape == (t.size, 3) and data["humans"].shape[0] == t.size
