"""`sapcope demo` as a user runs it: separate processes over Zenoh.

The main job must complete the 6-person scenario with 0 collisions, and so
must the same job with 100 +- 30 ms injected on every edge-node link (userspace
delay proxy). Under delay the bed can reach the end wall of the L late and
wedge a corner there; the planner's wedge recovery
(central_layer/planning/recovery.py) backs it out.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.integration


def _demo(out: Path, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run(
        [sys.executable, "-m", "sapcope.cli", "demo", "--scenario", "6p", "--out", str(out), "--timeout", "150", *extra],
        capture_output=True, text=True, cwd=REPO, timeout=400,
    )
    print(proc.stdout[-2500:])
    metrics = json.loads((out / "metrics.json").read_text())
    return proc, metrics


def test_demo_completes_the_6_person_scenario(tmp_path: Path) -> None:
    proc, metrics = _demo(tmp_path / "run")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert metrics["completed"] is True
    assert metrics["collisions"] == 0
    assert metrics["processes_left_behind"] == []
    assert metrics["failure"] is None
    assert all(not counts for counts in metrics["rejected"].values()), metrics["rejected"]
    assert metrics["latency_samples"] > 200 and metrics["latency_ms_p50"] is not None
    assert (tmp_path / "run" / "trajectory.png").stat().st_size > 10_000


def test_demo_with_delayed_edge_links_completes_safely(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc, metrics = _demo(out, "--delay-ms", "100", "--jitter-ms", "30")
    print("completed:", metrics["completed"], "latency p50/p99 ms:", metrics["latency_ms_p50"], metrics["latency_ms_p99"])
    assert metrics["completed"] is True
    assert metrics["collisions"] == 0
    assert metrics["processes_left_behind"] == []
    assert metrics["failure"] is None, metrics["failure"]  # no process died, no demo timeout
    assert metrics["delay_ms"] == 100 and metrics["jitter_ms"] == 30
    assert metrics["latency_ms_p50"] >= 100  # the delay really was on the path
    assert {p.name for p in (out / "logs").iterdir()} >= {"proxy-isn1.log", "proxy-isn2.log", "edge-isn1.log"}
    assert proc.returncode == 0
