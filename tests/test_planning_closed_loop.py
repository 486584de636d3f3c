"""Planner, baselines and simulated world in closed loop; replay files; the bench CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.planner import PlanningSetup, main, run_episode
from central_layer.planning.mpc import MPCSolution
from central_layer.planning.planner import Planner, PlannerInputError
from schemas import kinematics as kin
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import rect_point_distance
from sim.bed_plant import BedPlant
from sim.hallway import hallway_geometry
from sim.ped_replay import PedestrianReplay, ReplayFileError, read_pedestrian_csv
from sim.pedestrians import PedestrianSim
from sim.scenarios import scenario


def _planner(method="proposed"):
    return Planner(RobotConfig(), MPCConfig(), PSFieldConfig(), BaselinesConfig(), HallwayConfig(), method=method)


def test_closed_loop_inputs_respect_bounds_rates_and_no_slip():
    setup = PlanningSetup.default()
    geom = hallway_geometry(setup.hallway)
    sc = scenario("2p", 3)
    ep = run_episode(setup, "proposed", sc.pedestrians(geom), sc.robot_start, sc.robot_waypoints, seed=3,
                     time_limit=14.0, n_humans=len(sc.starts))
    robot = setup.robot
    u = ep.u[::5]                                        # one sample per planner step (plant dt 0.02 s)
    assert np.abs(u[:, :2]).max() <= robot.v_max + 1e-9
    assert np.abs(u[:, 2:]).max() <= robot.steer_max + 1e-9
    du = np.abs(np.diff(np.vstack([np.zeros(4), u]), axis=0))
    assert (du <= np.array(robot.rate_bounds_per_step(setup.mpc.t_s)) + 1e-6).all()
    assert np.abs(kin.no_slip_residual(u)).max() <= setup.mpc.no_slip_bound + 1e-9
    assert all(s == "solved" for s in ep.status)
    assert ep.robot[-1, 0] > sc.robot_start[0] + 2.0      # it made progress with people around
    assert not ep.wall_contact


def test_planner_reaches_goal_without_people_and_reports_done():
    setup = PlanningSetup.default()
    geom = hallway_geometry(setup.hallway)
    nobody = PedestrianSim(np.zeros((0, 2)), [], np.zeros(0), np.zeros(0), geom)
    wps = np.array([[1.5, 0.0], [7.0, 0.0]])
    ep = run_episode(setup, "proposed", nobody, np.array([1.5, 0.0, 0.0]), wps, seed=0, time_limit=40.0)
    assert ep.reached
    assert np.linalg.norm(ep.robot[-1, :2] - wps[-1]) <= setup.mpc.goal_tolerance_m


def test_fallback_shifted_plan_then_controlled_stop(monkeypatch):
    p = _planner()
    p.set_route(np.array([[1.5, 0.0], [14.25, 0.0], [14.25, 8.5]]))
    pose, u = np.array([3.0, 0.0, 0.0]), np.array([0.5, 0.5, 0.0, 0.0])
    first = p.step(0.0, pose, u, np.zeros((0, 5)))
    assert first.status == "solved"

    def failing(*args, **kwargs):
        n_c, n_p = p.mpc_cfg.n_c, p.mpc_cfg.n_p
        return MPCSolution(np.zeros((n_c, 4)), np.zeros((n_p + 1, 3)), "primal infeasible", False, 10)

    monkeypatch.setattr(p.mpc, "solve", failing)
    u = first.u0
    statuses, speeds = [], []
    for k in range(p.mpc_cfg.fallback_steps + 8):
        r = p.step(0.1 * (k + 1), pose, u, np.zeros((0, 5)))
        statuses.append(r.status.split(":")[0])
        du = np.abs(r.u0 - u)
        assert (du <= np.array(p.robot.rate_bounds_per_step(0.1)) + 1e-9).all()
        u = r.u0
        speeds.append(np.abs(u[:2]).max())
    assert statuses[: p.mpc_cfg.fallback_steps] == ["fallback_shifted"] * p.mpc_cfg.fallback_steps
    assert statuses[-1] == "fallback_stop"
    assert speeds[-1] == 0.0


def test_planner_rejects_bad_inputs():
    p = _planner()
    p.set_route(np.array([[0.0, 0.0], [5.0, 0.0]]))
    with pytest.raises(PlannerInputError):
        p.step(0.0, np.array([0.0, np.nan, 0.0]), np.zeros(4), np.zeros((0, 5)))
    with pytest.raises(PlannerInputError):
        p.step(0.0, np.zeros(3), np.zeros(3), np.zeros((0, 5)))
    with pytest.raises(ValueError):
        _planner("teleport")


def test_sfm_baseline_drives_route_and_is_pushed_away_by_people():
    setup = PlanningSetup.default()
    geom = hallway_geometry(setup.hallway)
    nobody = PedestrianSim(np.zeros((0, 2)), [], np.zeros(0), np.zeros(0), geom)
    wps = np.array([[1.5, 0.0], [9.0, 0.0]])
    ep = run_episode(setup, "sfm", nobody, np.array([1.5, 0.0, 0.0]), wps, seed=0, time_limit=30.0)
    assert ep.reached and not ep.wall_contact
    p = _planner("sfm")
    pose = np.array([4.0, 0.0, 0.0])
    v_now = np.array([0.5, 0.0])
    free = p.sfm.desired_velocity(pose, v_now, np.array([8.0, 0.0]), 0.5, np.zeros((0, 5)))
    person_left = np.array([[6.0, 0.6, np.pi, 1.0, 0.0]])
    pushed = p.sfm.desired_velocity(pose, v_now, np.array([8.0, 0.0]), 0.5, person_left)
    assert pushed[1] < free[1] - 0.01          # deflected to the right, away from the person
    assert pushed[0] < free[0]                 # and slowed


def test_bed_plant_lag_bounds_and_noise_seeded():
    robot = RobotConfig()
    a = BedPlant(robot, seed=1, pose=(0, 0, 0))
    b = BedPlant(robot, seed=1, pose=(0, 0, 0))
    for _ in range(5):
        sa = a.step(np.array([2.0, 2.0, 0.0, 0.0]), 0.02)
        sb = b.step(np.array([2.0, 2.0, 0.0, 0.0]), 0.02)
    np.testing.assert_array_equal(sa.pose, sb.pose)
    assert 0.0 < a.u[0] < robot.v_max                  # lagging towards the clipped command
    for _ in range(200):
        s = a.step(np.array([2.0, 2.0, 0.0, 0.0]), 0.02)
    assert s.wheel_speed.max() <= robot.v_max + 1e-12
    assert s.pose[0] == pytest.approx(0.7 * a.t, rel=0.1)
    with pytest.raises(ValueError):
        a.step(np.array([np.nan, 0, 0, 0]), 0.02)


def test_pedestrians_reach_goals_and_avoid_the_robot():
    geom = hallway_geometry()
    ps = PedestrianSim([[10.0, 0.0]], [np.array([[1.0, 0.0]])], np.array([1.2]), np.array([0.0]), geom, seed=0)
    robot = np.array([5.0, 0.0, 0.0])
    gaps = []
    for _ in range(600):
        ps.step(0.02, robot, (2.6, 1.0))
        ids, st = ps.observe()
        if len(ids):
            gaps.append(float(rect_point_distance(robot, 2.6, 1.0, st[:, :2])[0]))
    assert ps.finished[0]                              # walked around the bed to its goal
    assert min(gaps) > 0.25                            # never touched the (standing) bed


def test_replay_csv_reading_and_errors(tmp_path):
    good = tmp_path / "walk.csv"
    good.write_text("t,id,x,y\n0,1,5,0\n2,1,3,0\n1,2,8,1\n3,2,8,-1\n")
    rep = PedestrianReplay.load(good)
    rep.step(1.0)
    ids, st = rep.observe()
    assert list(ids) == [1, 2]
    np.testing.assert_allclose(st[0, :2], [4.0, 0.0])
    assert st[0, 3] == pytest.approx(1.0)
    assert st[0, 2] == pytest.approx(np.pi)
    cases = {
        "t,id,x\n0,1,2\n": "header",
        "t,id,x,y\n0,1,2\n": "4 columns",
        "t,id,x,y\n0,1,a,2\n0.1,1,2,2\n": "non-numeric",
        "t,id,x,y\n0,1,nan,2\n0.1,1,2,2\n": "non-finite",
        "t,id,x,y\n0,1.5,1,2\n0.1,1.5,2,2\n": "integer",
        "t,id,x,y\n": "no data",
        "": "empty",
    }
    for i, (text, reason) in enumerate(cases.items()):
        f = tmp_path / f"bad{i}.csv"
        f.write_text(text)
        with pytest.raises(ReplayFileError, match=reason):
            read_pedestrian_csv(f)
    with pytest.raises(ReplayFileError, match="no such file"):
        read_pedestrian_csv(tmp_path / "missing.csv")


def test_bench_planner_cli_writes_json_npz_and_plots(tmp_path):
    csv = tmp_path / "crowd.csv"
    csv.write_text("t,id,x,y\n0,7,9,0.8\n8,7,1,0.8\n")
    out = tmp_path / "runs"
    js = tmp_path / "planner.json"
    rc = main(["--pedestrians", str(csv), "--start", "1.5,0,0", "--goal", "6,0", "--runs", "1", "--methods",
               "proposed,sfm", "--json", str(js), "--out", str(out), "--time-limit", "25"])
    assert rc == 0
    doc = json.loads(js.read_text())
    assert doc["bench"] == "planner"
    keys = {"scenario", "method", "runs", "successes", "collisions", "clearance_mean_m", "clearance_std_m",
            "distance_mean_m", "distance_std_m", "time_mean_s", "time_std_s", "intimate_time_s", "solve_ms_p50",
            "solve_ms_p99", "solve_ms_max", "reached", "contacts", "moving_contacts", "avoidable_contacts",
            "stopped_time_s", "safety_slowed", "safety_brake", "monitor_interventions", "input", "protocol"}
    assert [r["method"] for r in doc["rows"]] == ["proposed", "sfm"]
    assert all(set(r) == keys and r["scenario"] == "crowd" for r in doc["rows"])
    assert all(r["input"] == "truth" and r["protocol"] == "ours" for r in doc["rows"])
    z = np.load(out / "crowd_proposed_0.npz")
    assert z["robot"].shape[1] == 3 and z["u"].shape[1] == 4 and z["humans"].shape[1:] == (1, 3)
    assert float(z["robot_length"]) == 2.6 and float(z["human_radius"]) == 0.25
    assert (tmp_path / "planner_trajectories_crowd.png").stat().st_size > 0
    assert (tmp_path / "planner_compute.png").stat().st_size > 0
    assert main(["--methods", "nope", "--json", str(js)]) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n")
    assert main(["--pedestrians", str(bad), "--json", str(js)]) == 2


def test_sfm_bed_slows_while_its_steering_lags_the_turn():
    p = _planner("sfm")
    pose = np.array([12.5, -0.5, 0.0])
    straight = np.array([0.55, 0.55, 0.0, 0.0])
    ahead = p.sfm.command(pose, straight, np.array([15.0, -0.5]), 0.55, np.zeros((0, 5)))
    turn = p.sfm.command(pose, straight, np.array([14.0, 1.5]), 0.55, np.zeros((0, 5)))  # 53 deg to the left
    assert ahead[0] == pytest.approx(0.55, abs=0.02)
    assert turn[0] < ahead[0] - 0.05            # slows (rate bound: by <= 0.1 m/s per step) for the turn
    assert turn[2] > 0 > turn[3]                # and steers into it
