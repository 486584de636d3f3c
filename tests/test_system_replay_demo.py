"""`sapcope demo --pedestrians`: replayed people who do not yield, through the whole distributed
system (edge nodes see them, the central layer tracks them and its braking-safe filter checks every
command). People may walk into the standing bed; the bed must never drive into someone it saw."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.integration


def test_demo_on_a_blind_replay_has_no_avoidable_contact(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "sapcope.cli", "demo", "--pedestrians", "sim/data/crowds/blind_6p_s0.csv",
         "--out", str(out), "--timeout", "150"],
        capture_output=True, text=True, cwd=REPO, timeout=400,
    )
    print(proc.stdout[-2500:])
    m = json.loads((out / "metrics.json").read_text())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert m["completed"] is True and m["reached"] is True and m["success"] is True
    assert m["moving_contacts"] == 0 and m["avoidable_contacts"] == 0
    assert m["contacts"] >= m["moving_contacts"] and m["stopped_time_s"] >= 0
    assert m["processes_left_behind"] == [] and m["failure"] is None
