"""A real-mode process's start loads no simulator and no benchmark code (issue 14).

For each process entry as the systemd units in deploy/systemd/ run it
(`sapcope edge --node isn1`, `sapcope central`, `sapcope bridge`) and for the
process-shell modules behind them (`python -m edge_node.node`, ...), a fresh
interpreter runs the real-mode start: site, sensors (a TorchScript detector,
two stream cameras), driver (a serial port on a pseudo-terminal), the kernel
warm-up, and the bus, which waits for a router that is not there (a free
loopback port). Once it says it waits, SIGTERM ends the wait; at exit the
interpreter lists `sys.modules`, which must hold no `sim` and no `bench`
module, and must hold the modules that prove the start ran (warm-up, bus).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sapcope.launcher import free_port

from conftest import REPO

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.script

SITE = REPO / "deploy" / "site.toml"
WAITING = "no zenoh router at"  # schemas.bus: the start is done, the bus waits for the router
START_TIMEOUT_S = 240.0  # start-up under load: torch, the cached kernels, the warm-up
# run the entry's main(argv) as its console script does (`sapcope` = sapcope.cli:main), list the modules at exit
PRELUDE = ("import atexit, importlib, sys\n"
           "atexit.register(lambda: print('MODULES', *sorted(sys.modules), file=sys.__stdout__, flush=True))\n"
           "sys.exit(importlib.import_module({module!r}).main({args!r}))\n")

_HEAD_ROWS, _HEAD_ANCHORS = 4 + 1 + 17 * 3, 8  # a one-class YOLO-pose head, a few anchors


def _pose_model(path: Path) -> None:
    """A TorchScript 'detector' that finds nobody (all scores 0): enough for the node to load it."""
    import torch

    class _Empty(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("head", torch.zeros(1, _HEAD_ROWS, _HEAD_ANCHORS))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head + 0.0 * x.mean()

    torch.jit.script(_Empty()).save(str(path))


@pytest.fixture(scope="module")
def real_site(tmp_path_factory):
    """--site/--set arguments of a real-mode site whose router is absent, and the serial pty."""
    tmp = tmp_path_factory.mktemp("real")
    model = tmp / "pose.torchscript"
    _pose_model(model)
    master, slave = os.openpty()
    dead = [free_port(), free_port()]  # nothing listens: the cameras' streams fail and are retried
    sets = [f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]',
            'perception.detector.backend="torchscript"', f'perception.detector.model_path="{model}"',
            "perception.detector.input_size=320", "perception.detector.threads=1",
            f'nodes.isn1.cameras.left.source="rtsp://127.0.0.1:{dead[0]}/left"',
            f'nodes.isn1.cameras.right.source="rtsp://127.0.0.1:{dead[1]}/right"',
            'bridge.driver="serial"', f'bridge.serial_port="{os.ttyname(slave)}"']
    args = ["--site", str(SITE), *sum((["--set", s] for s in sets), [])]
    yield args
    os.close(master)
    os.close(slave)


# (name, process kind, module whose main(argv) runs, its arguments before the site's)
ENTRIES = [
    ("sapcope edge", "edge", "sapcope.cli", ["edge", "--node", "isn1"]),
    ("sapcope central", "central", "sapcope.cli", ["central"]),
    ("sapcope bridge", "bridge", "sapcope.cli", ["bridge"]),
    ("edge_node.node", "edge", "edge_node.node", ["--node", "isn1"]),
    ("central_layer.node", "central", "central_layer.node", []),
    ("app_layer.node", "bridge", "app_layer.node", []),
]
# what proves the start got as far as the bus (and, where there is one, through the warm-up)
STARTED = {"edge": ("edge_node.warmup", "edge_node.sources", "schemas.bus"),
           "central": ("central_layer.warmup", "schemas.bus"),
           "bridge": ("app_layer.drivers.serial_driver", "schemas.bus")}


def loaded_modules(module: str, args: list[str]) -> tuple[set[str], str]:
    """Start `python -m module args` until its bus waits for the router, SIGTERM it: (sys.modules at exit, stderr)."""
    code = PRELUDE.format(module=module, args=args)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    waiting = threading.Event()

    def read_err() -> None:
        for line in proc.stderr:
            err.append(line)
            if WAITING in line:
                waiting.set()

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not waiting.wait(0.2) and proc.poll() is None and time.monotonic() < deadline:
            pass
        assert waiting.is_set(), f"{module} {args[:3]} never reached the bus:\n{''.join(err)[-3000:]}"
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(5)
    lines = [ln for ln in out.splitlines() if ln.startswith("MODULES ")]
    assert lines, f"{module}: no module list at exit:\n{''.join(err)[-3000:]}"
    return set(lines[-1].split()[1:]), "".join(err)


@pytest.mark.parametrize("name,kind,module,args", ENTRIES, ids=[e[0] for e in ENTRIES])
def test_a_real_mode_process_start_loads_no_simulator_and_no_benchmark(real_site, name, kind, module, args):
    modules, err = loaded_modules(module, [*args, *real_site])
    forbidden = sorted(m for m in modules if m.split(".")[0] in ("sim", "bench"))
    assert not forbidden, f"{name} loaded {forbidden}"
    assert set(STARTED[kind]) <= modules, (name, sorted(set(STARTED[kind]) - modules), err[-2000:])
