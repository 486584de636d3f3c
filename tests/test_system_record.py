"""Record a live run of the whole system, replay its NodeDetections into a
fresh `sapcope central` with the sim's truth, and compare the track errors
(real processes, real router). Also: the processes that run on the bed and
the central server never load the recorder's libraries."""

from __future__ import annotations

import subprocess
import sys

import pytest

from recorder.mcap_io import iter_records
from sapcope.track_error import rerun_central, score_recording
from sapcope.system import LocalSystem

from conftest import REPO

SITE = REPO / "deploy" / "site.toml"


def test_central_and_bridge_do_not_import_mcap_foxglove_or_torch():
    code = ("import sys, central_layer.node, app_layer.node, edge_node.node, sim.world_node; "
            "bad = [m for m in ('mcap', 'foxglove', 'torch', 'recorder') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.integration
def test_replayed_detections_give_a_fresh_central_the_live_track_error(tmp_path):
    live = tmp_path / "bus.mcap"
    with LocalSystem(SITE, scenario="6p", run_dir=tmp_path, record=live) as system:
        system.start()
        system.run_for(25.0)
        recorder_health = system.health("recorder")
    assert recorder_health is not None and recorder_health.counters["dropped"] == 0
    stats: dict = {}
    keys_seen = {r.key for r, _ in iter_records(live, stats=stats)}
    assert not stats["truncated"], "the recorder did not finish its file on SIGTERM"
    assert {"sapcope/ward1/isn/isn1/detections", "sapcope/ward1/cl/tracks", "sapcope/ward1/sim/truth"} <= keys_seen
    live_score = score_recording(live)
    counts = rerun_central(live, tmp_path / "rerun.mcap", log_dir=tmp_path / "rerun_logs")
    assert counts["published"] > 100 and counts["skipped"] == 0
    again = score_recording(tmp_path / "rerun.mcap")
    print("live", live_score, "replayed", again)
    assert live_score["scored_tracks_messages"] > 100 and again["scored_tracks_messages"] > 100
    assert live_score["de_m"] > 0
    assert abs(again["de_m"] - live_score["de_m"]) <= 0.10 * live_score["de_m"], (live_score, again)
    assert abs(again["f1"] - live_score["f1"]) <= 0.05, (live_score, again)
