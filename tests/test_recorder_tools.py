"""The recorder's tools: the Foxglove layout file, the visual channels
written by the recorder and drawn back by `sapcope render`, `sapcope status`
against a real router, and the MCAP reader's view of a finished recording."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from recorder.record import Recorder, key_expressions
from schemas import keys
from schemas.bus import Bus
from schemas.codec import encode
from schemas.config import load_site
from schemas.messages import Header, Health, RobotState, Tracks, WorldTruth

from conftest import REPO

SITE = REPO / "deploy" / "site.toml"


def test_the_shipped_foxglove_layout_is_the_generated_one():
    from recorder.layout import layout_json

    shipped = json.loads((REPO / "deploy" / "foxglove" / "sapcope-layout.json").read_text())
    assert shipped == json.loads(layout_json())
    topics = shipped["content"]["items"][0]["content"]["config"]["topics"]
    from recorder.visual import TOPICS

    assert set(topics) == set(TOPICS) - {"/tf"}


def _payloads(t0: int, n: int) -> list[tuple[str, bytes, int]]:
    out = []
    for i in range(n):
        t = t0 + i * 50_000_000
        x = 2.0 + 0.05 * i
        tracks = Tracks(stamp_ns=t, track_id=np.array([4, 9]), track_class=np.array([0, 0], np.uint8),
                        state=np.array([[x, 0.3, 0.0, 1.0, 0.0], [10.0, -0.5, 3.1, 0.5, 0.0]]),
                        cov=np.tile(np.eye(5), (2, 1, 1)), confirmed=np.array([True, True]),
                        last_update_ns=np.array([t, t]))
        state = RobotState(robot_id="bed1", stamp_ns=t, pose=np.array([1.0 + 0.02 * i, 0.0, 0.0]),
                           velocity=np.zeros(3), wheel_speed=np.zeros(2), steering=np.zeros(2), commanded=np.zeros(4),
                           mode="running")
        truth = WorldTruth(stamp_ns=t, person_id=np.array([1]), joints=np.zeros((1, 17, 3)),
                           position=np.array([[x, 0.3]]), yaw=np.zeros(1), velocity=np.zeros((1, 2)),
                           stature_m=np.ones(1), robot_pose=np.zeros(3), robot_size=np.array([2.6, 1.0]))
        health = Health(process="central", detail={"node/isn1": "ok", "node/isn2": "gone"})
        for key, msg in ((keys.tracks("ward1"), tracks), (keys.robot_state("ward1", "bed1"), state),
                         (keys.truth("ward1"), truth), (keys.health("ward1", "central", "cl"), health)):
            out.append((key, encode(msg, source="x", seq=i + 1, send_ns=t), t + 1_000_000))
    return out


def test_recorded_visual_channels_render_the_tracks_bed_field_and_coverage(tmp_path):
    from mcap.reader import make_reader

    from recorder.render import read_visual, render, scene_at

    site = load_site(SITE)
    out = tmp_path / "viz.mcap"
    rec = Recorder(site, out, key_exprs=key_expressions("ward1", None), site_toml=SITE.read_text())
    t0 = 1_700_000_000 * 10**9
    for item in _payloads(t0, 60):
        rec._write(*item)
    rec.writer.close()
    assert rec.viz_errors == 0
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert by_topic["/viz/tracks"] == "foxglove.SceneUpdate" and by_topic["/tf"] == "foxglove.FrameTransforms"
    assert by_topic["/viz/ps_field"] == "foxglove.Grid" and by_topic[keys.tracks("ward1")] == "sapcope.Tracks"
    messages, first, last = read_visual(out)
    entities, grid, bed_trail, trails = scene_at(messages, last)
    assert {"track/4", "track/9"} == {i for (topic, i) in entities if topic == "/viz/tracks"}
    cyl = entities[("/viz/tracks", "track/4")].cylinders[0]
    assert cyl.pose.position.x == pytest.approx(2.0 + 0.05 * 59)
    assert len(bed_trail) > 10 and len(trails["track/4"]) > 10
    field = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
    assert 0.5 < field.max() <= 1.0  # the people's field, peaking at them
    site_text = [t.text for t in entities[("/viz/site", "site/node/isn2")].texts]
    assert site_text == ["isn2: gone"]  # coverage from the central layer's Health
    png = tmp_path / "viz.png"
    render(out, png)
    assert png.stat().st_size > 20_000


@pytest.mark.integration
def test_status_once_shows_processes_rates_rejects_and_coverage(router, tmp_path):
    setting = f'zenoh.connect=["{router}"]'
    site = load_site(SITE, [setting])
    proc = subprocess.Popen([sys.executable, "-m", "sapcope.cli", "status", "--site", str(SITE), "--set", setting,
                             "--once", "--wait", "3"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    with Bus(site.zenoh, site=site.site, process="edge", source="isn7") as bus:
        health = bus.publisher(keys.health(site.site, "central", "cl"), Health)
        tracks = bus.publisher(keys.tracks(site.site), Tracks)
        base = _payloads(time.time_ns(), 1)[0]
        from schemas.codec import decode

        msg = decode(base[1], Tracks)
        deadline = time.monotonic() + 60  # until status has printed (its start-up is slow on a loaded machine)
        while proc.poll() is None and time.monotonic() < deadline:
            health.put(Health(process="central", rejected={"malformed": 3},
                              detail={"node/isn7": "silent", "latency_ms_p50/isn7": "42.0"}))
            for _ in range(10):
                tracks.put(msg.model_copy(update={"header": Header()}))
                time.sleep(0.05)
    text = proc.communicate(timeout=20)[0].decode()
    assert proc.returncode == 0, text
    lines = text.splitlines()
    assert any(line.startswith("edge/isn7") and " yes " in line for line in lines), text
    assert any("malformed=3" in line for line in lines), text
    assert any(line.startswith("isn7") and "silent" in line and "42.0" in line for line in lines), text
    rate = next(float(line.split()[1]) for line in lines if line.startswith(keys.tracks(site.site)))
    assert 10.0 < rate < 30.0, text  # ~19 Hz published
