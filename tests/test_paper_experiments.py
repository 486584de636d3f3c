"""Issue 17: the paper's experiments as the paper ran them (yaw, mismatched detector,
people who do not walk, recorded walkers for the delay table, the whole-cycle time)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.recorded_world import CORRIDOR_WIDTH_M, WALL_MARGIN_M, recorded_world
from bench.detector_mismatch import DetectorNoiseError, mismatched_noise, parse_levels
from edge_node.pose.yaw_filter import YawFilter
from schemas.config.perception import SimNoiseConfig
from schemas.config.sensors import CameraConfig
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.non_walkers import ROLES, record_non_walkers
from sim.skeleton import pose_joints, sample_bodies
from sim.walkers import MAX_WALK_YAW_RATE, record_walk

REPO = Path(__file__).resolve().parents[1]
CAM = CameraConfig(id="isn1/right", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0, cy=360.0, k1=-0.08,
                   k2=0.02, position=(0.0, 0.0, 3.0), yaw_deg=0.0, pitch_deg=35.0)


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, float)))


# ---------------------------------------------------------------- yaw filter
def _stand(f: YawFilter, yaws, pos=(3.0, 0.0), t0=0.0):
    out = []
    for k, z in enumerate(yaws):
        if z is None:  # missed in this frame
            f.update(t0 + 0.1 * k, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
            out.append(None)
            continue
        y, _ = f.update(t0 + 0.1 * k, np.array([pos]), np.array([z]), np.array([0.2**2]))
        out.append(float(y[0]))
    return out


def test_one_front_back_flipped_torso_does_not_turn_a_standing_person():
    f = YawFilter()
    true = 0.6
    zs = [true] * 15 + [true + np.pi] + [true] * 5
    out = _stand(f, zs)
    assert abs(_wrap(out[15] - true)) < np.radians(5)  # the flipped frame is applied as z + pi
    assert max(abs(_wrap(y - true)) for y in out[10:]) < np.radians(5)


def test_a_tracklet_born_on_a_flipped_view_turns_round_within_three_frames():
    f = YawFilter()
    true = -1.0
    out = _stand(f, [true + np.pi] + [true] * 10)
    assert abs(_wrap(out[0] - true)) > np.radians(170)  # nothing to compare the first view with
    assert all(abs(_wrap(y - true)) < np.radians(10) for y in out[3:])


def test_a_missed_frame_keeps_the_tracklet():
    f = YawFilter()
    true = 2.0
    out = _stand(f, [true] * 10 + [None] + [true + np.pi] + [true] * 3)
    # the tracklet survived the gap, so the flipped view after it is recognised as flipped
    assert abs(_wrap(out[11] - true)) < np.radians(5)


def test_two_people_passing_close_keep_their_yaws():
    f = YawFilter()
    errs = []
    for k in range(40):
        t = 0.1 * k
        a = np.array([1.0 + 1.2 * t, 0.05])
        b = np.array([5.8 - 1.2 * t, -0.05])
        y, _ = f.update(t, np.stack([a, b]), np.array([0.0, np.pi]), np.array([0.2**2, 0.2**2]))
        errs += [abs(_wrap(y[0])), abs(_wrap(y[1] - np.pi))]
    assert max(errs) < np.radians(10)


# ---------------------------------------------------------------- simulated people
def test_walkers_neither_jump_nor_spin():
    rec = record_walk(8, 30.0, 0.1, seed=1)
    speed = np.linalg.norm(np.diff(rec.position, axis=0), axis=-1) / 0.1
    assert speed.max() < 3.5  # before: jumps of up to 1.3 m in one step (13 m/s) at the L's inner corner
    rate = np.abs(_wrap(np.diff(rec.yaw, axis=0))) / 0.1
    assert rate.max() <= MAX_WALK_YAW_RATE + 1e-6


def test_people_who_do_not_walk_do_what_their_role_says():
    rec = record_non_walkers(8, 20.0, 0.1, seed=5)
    assert rec.joints.shape == (200, 8, 17, 3) and np.isfinite(rec.joints).all()
    moved = np.linalg.norm(rec.position[-1] - rec.position[0], axis=1)
    path = np.linalg.norm(np.diff(rec.position, axis=0), axis=-1).sum(axis=0)
    turned = np.abs(_wrap(np.diff(rec.yaw, axis=0))).sum(axis=0)
    shoulders_z = rec.joints[:, :, 5:7, 2].mean(axis=2)
    for i, role in enumerate(ROLES):
        if role == "talk":
            assert path[i] == 0 and turned[i] < 6.0
        if role == "turn":
            assert path[i] == 0 and turned[i] > 6.0
        if role == "bend":
            assert path[i] == 0 and shoulders_z[:, i].max() - shoulders_z[:, i].min() > 0.1
        if role == "side":  # moves across where the torso faces
            assert path[i] > 1.0 and moved[i] < 2.1
            step = np.diff(rec.position[:, i], axis=0)
            go = np.linalg.norm(step, axis=1) > 1e-6
            facing = np.stack([np.cos(rec.yaw[1:, i]), np.sin(rec.yaw[1:, i])], -1)
            along = np.abs(np.sum(step * facing, axis=1))[go] / np.linalg.norm(step[go], axis=1)
            assert along.max() < 0.2
    again = record_non_walkers(8, 20.0, 0.1, seed=5)
    np.testing.assert_array_equal(rec.joints, again.joints)


def test_bend_pitches_the_upper_body_forward_about_the_hips():
    body = sample_bodies(1, np.random.default_rng(0))
    up = pose_joints(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.zeros(1), body)
    bent = pose_joints(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.zeros(1), body, bend=np.array([0.8]))
    np.testing.assert_allclose(bent[0, 11:], up[0, 11:])  # legs and hips stay
    assert bent[0, 0, 0] > up[0, 0, 0] + 0.3 and bent[0, 0, 2] < up[0, 0, 2] - 0.2  # nose forward, down
    hips = 0.5 * (up[0, 11] + up[0, 12])
    np.testing.assert_allclose(np.linalg.norm(bent[0, :11] - hips, axis=1), np.linalg.norm(up[0, :11] - hips, axis=1),
                               atol=1e-9)  # a rotation about the hip centre


# ---------------------------------------------------------------- mismatched detector
def _pixel_errors(noise: SimNoiseConfig, seed: int = 0) -> np.ndarray:
    cam = VirtualCamera(CAM)
    body = sample_bodies(1, np.random.default_rng(1))
    joints = pose_joints(np.array([[4.0, 0.0]]), np.array([np.pi]), np.zeros(1), np.zeros(1), body)
    px, _ = cam.project(joints[0])
    det = SimKeypointDetector(cam, noise, np.random.default_rng(seed))
    errs = []
    for _ in range(300):
        d = det.detect(SimFrame(joints, np.array([0]), body.stature), 0.0)
        m = d.keypoint_valid[0]
        errs.append(np.linalg.norm(d.keypoints_px[0][m] - px[m], axis=1))
    return np.concatenate(errs)


def test_default_noise_is_unchanged_and_mismatch_levels_are_worse():
    ref = SimNoiseConfig(lr_swap_rate=0.0, miss_rate=0.0, false_person_rate=0.0)
    same = ref.model_copy(update={"px_tail_dof": 0.0, "outlier_joint_rate": 0.0})
    np.testing.assert_array_equal(_pixel_errors(ref), _pixel_errors(same))  # no extra random draws when off
    e1 = _pixel_errors(ref)
    e2 = _pixel_errors(mismatched_noise(ref, "2"))
    eh = _pixel_errors(mismatched_noise(ref, "heavy"))
    assert 1.7 < np.median(e2) / np.median(e1) < 2.3
    assert np.percentile(eh, 99.5) > 3 * np.percentile(e1, 99.5)  # heavy tails and gross outliers


def test_detector_noise_levels_are_checked():
    assert parse_levels("1, 2,Heavy") == ["1", "2", "heavy"]
    with pytest.raises(DetectorNoiseError, match="'loud'"):
        parse_levels("1,loud")
    with pytest.raises(DetectorNoiseError, match="must be in"):
        parse_levels("-2")
    ref = SimNoiseConfig()
    assert mismatched_noise(ref, "2").lr_swap_rate == pytest.approx(2 * ref.lr_swap_rate)
    assert mismatched_noise(ref, "1") == ref


# ---------------------------------------------------------------- recorded walkers
def test_recorded_windows_stay_inside_the_covered_corridor():
    world, windows = recorded_world(n_windows=2, window_s=20.0)
    assert len(windows) == 2 and windows[0].t0 + 20.0 <= windows[1].t0
    pos = world.position
    here = np.isfinite(pos[..., 0])
    assert here.any(axis=0).all()  # every person appears
    xy = pos[here]
    assert xy[:, 0].min() >= 0.0 and xy[:, 0].max() <= 16.0
    assert np.abs(xy[:, 1]).max() <= CORRIDOR_WIDTH_M / 2 - WALL_MARGIN_M + 1e-3
    assert np.isfinite(world.yaw[here]).all() and np.isfinite(world.velocity[here]).all()
    speed = np.linalg.norm(world.velocity[here], axis=1)
    assert 0.9 < np.median(speed) < 1.8  # real walking speeds
    assert not here[0].any() and not here[-1].any()  # empty hallway between and around the windows


def test_bench_delay_on_recorded_walkers(tmp_path):
    out = tmp_path / "delay_eth.json"
    r = subprocess.run([sys.executable, "-m", "sapcope.cli", "bench", "delay", "--quick", "--delays", "0,100",
                        "--pedestrians", str(REPO / "sim" / "data" / "crowds" / "eth.csv"), "--windows", "1",
                        "--json", str(out)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert {(row["delay_ms"], row["mode"]) for row in rows} == {(d, m) for d in (0.0, 100.0)
                                                                 for m in ("baseline", "delay_aware")}
    assert all(row["walkers"] == "recorded:eth.csv" and row["recall"] > 0.5 for row in rows)
    bad = subprocess.run([sys.executable, "-m", "sapcope.cli", "bench", "delay", "--quick", "--pedestrians",
                          str(tmp_path / "missing.csv")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "missing.csv" in bad.stderr


def test_bundled_crowd_data_is_the_shared_file_with_its_provenance():
    here = REPO / "sim" / "data" / "crowds"
    assert (here / "README.md").read_text().count("sha256") == 1
    assert (here / "eth.csv").read_text().splitlines()[0] == "t,id,x,y"


# ---------------------------------------------------------------- benches
def test_bench_perception_not_walking_and_mismatched_detector(tmp_path):
    out = tmp_path / "perc"
    r = subprocess.run([sys.executable, "-m", "sapcope.cli", "bench", "perception", "--quick", "--json",
                        str(out / "perception.json"), "--out", str(out), "--scenario", "walkers,not_walking",
                        "--detector-noise", "1,heavy"], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    rows = json.loads((out / "perception.json").read_text())["rows"]
    tags = {(row["scenario"], row["detector_noise"]) for row in rows}
    assert tags == {(s, n) for s in ("walkers", "not_walking") for n in ("1", "heavy")}
    for row in rows:
        if row["method"] != "ground_plane":
            assert row["yaw_rmse_deg"] >= row["yaw_mae_deg"] > 0
    for d in (out, out / "not_walking"):
        assert (d / "perception_yaw_error_map.png").stat().st_size > 10_000
        assert (d / "perception_error_map.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "sapcope.cli", "bench", "perception", "--quick", "--json",
                          str(out / "x.json"), "--detector-noise", "loud"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and "'loud'" in bad.stderr


def test_whole_cycle_timing_rows():
    from bench.timing_cycle import rows

    out = rows(quick=True)
    assert [r["case"] for r in out] == ["2p", "4p", "6p"]
    for r in out:
        assert r["component"] == "whole_cycle"
        assert 0 < r["perception_ms_p50"] < r["ms_p99"] and 0 < r["planner_ms_p50"] < r["ms_p99"]
        assert r["ms_p50"] >= r["perception_ms_p50"]
        assert r["humans_p50"] >= 1  # the planner is handed the tracked people


def test_pareto_scales_only_the_methods_field_weight(tmp_path):
    from bench.pareto import main, weighted
    from bench.planner import PlanningSetup

    setup = PlanningSetup.from_site()
    s, w = weighted(setup, "proposed", 2.0)
    assert w == s.mpc.ps_weight == 2.0 * setup.mpc.ps_weight and s.baselines == setup.baselines
    s, w = weighted(setup, "mpc_pf", 0.5)
    assert w == s.baselines.pf.weight == 0.5 * setup.baselines.pf.weight and s.mpc == setup.mpc
    assert main(["--factors", "1,-2", "--json", str(tmp_path / "x.json")]) == 2
    out = tmp_path / "pareto.json"
    assert main(["--humans", "2", "--runs", "1", "--factors", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["method"], r["factor"]) for r in rows] == [("proposed", 1.0), ("mpc_pf", 1.0)]
    assert all(r["successes"] == 1 and r["collisions"] == 0 for r in rows)
    assert out.with_suffix(".png").stat().st_size > 10_000


# ---------------------------------------------------------------- planner fed by perception
def test_bench_planner_perceived_input_and_paper_protocol(tmp_path):
    from bench.planner import main

    js = tmp_path / "paper.json"
    assert main(["--humans", "2", "--runs", "1", "--methods", "proposed", "--input", "truth,perceived",
                 "--protocol", "paper", "--json", str(js)]) == 0
    rows = json.loads(js.read_text())["rows"]
    assert [(r["scenario"], r["input"], r["protocol"]) for r in rows] == [("2p", "truth", "paper"),
                                                                           ("2p", "perceived", "paper")]
    for r in rows:
        assert r["successes"] == 1 and r["collisions"] == 0
        assert 12.0 < r["distance_mean_m"] < 13.5  # the paper's 2p route ends at goal 1 (12.75 m away)
        assert r["time_mean_s"] < 30.0  # at the paper's pace (0.7 m/s), not ours (0.55)
    assert rows[0]["clearance_mean_m"] != rows[1]["clearance_mean_m"]  # the tracks, not the truth, fed one of them
    assert (tmp_path / "paper_trajectories_2p.png").stat().st_size > 0
    assert (tmp_path / "paper_trajectories_2p_perceived.png").stat().st_size > 0
    assert main(["--input", "radar", "--json", str(js)]) == 2
    csv = tmp_path / "c.csv"
    csv.write_text("t,id,x,y\n0,7,9,0.8\n8,7,1,0.8\n")
    assert main(["--input", "perceived", "--pedestrians", str(csv), "--json", str(js)]) == 2
    for flag, value in (("--delay-ms", "-50"), ("--jitter-ms", "nan"), ("--delay-ms", "inf")):
        assert main(["--input", "perceived_edge", flag, value, "--json", str(js)]) == 2, (flag, value)
