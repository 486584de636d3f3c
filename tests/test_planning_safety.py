"""Passive safety (issue 12): the braking-safe filter, contact metrics, replays of people who do
not yield, the crowd bench."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from bench import crowd
from bench.planner import MethodSpec, PlanningSetup, run_episode
from central_layer.planning.metrics import clearance_series, contact_events, run_metrics
from central_layer.planning.planner import Planner
from central_layer.planning.safety import BrakingSafetyFilter
from schemas import kinematics as kin
from schemas.config import load_site
from schemas.config.planning import RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.errors import ConfigError
from sim.crowds import (
    ETH_CSV,
    ETH_FREE_SPACE,
    ETH_GOAL,
    ETH_START,
    FreeSpaceError,
    crowd_windows,
    free_space_override,
    parse_free_space,
)
from sim.hallway import hallway_geometry
from sim.ped_replay import PedestrianReplay, read_pedestrian_csv, tracks_window
from sim.scenarios import scenario
from sim.world_node import WorldModel
from tests.reference import safety_kernel_spec as safety_spec
from tests.safety_cases import safety_instance

ROBOT = RobotConfig()


def _filter(**kw) -> BrakingSafetyFilter:
    return BrakingSafetyFilter(ROBOT, 0.1, SafetyConfig(**kw))


def test_braking_manoeuvre_follows_the_kinematic_model_and_stops_at_the_rate_limit():
    f = _filter()
    pose = np.array([1.0, 2.0, 0.3])
    u = np.array([0.5, 0.45, 0.2, -0.1])
    poses, v = safety_spec.braking_poses(f, pose, u, u[None])
    n_hold = int(round(f.t_hold / f.cfg.check_dt_s))
    ref = kin.rollout(pose, np.repeat(u[None], n_hold, 0), ROBOT.l_f, ROBOT.l_r, f.cfg.check_dt_s)
    np.testing.assert_allclose(poses[0, : n_hold + 1], ref, atol=1e-6)        # held for T_s + reaction
    dv = np.diff(v[0])
    assert (dv <= 1e-12).all() and dv.min() >= -f.decel * f.cfg.check_dt_s - 1e-9   # then braking at a
    assert v[0, -1] == 0.0
    # 0.5 m/s: 0.2 s held, 0.5 s braking at 1 m/s^2
    dec = f.check(pose, u, u, np.zeros((0, 5)))
    assert dec.reason == "clear" and dec.stop_s == pytest.approx(0.7, abs=f.cfg.check_dt_s + 1e-9)


def test_filter_slows_then_brakes_for_a_person_walking_at_the_bed_and_keeps_the_rate_bounds():
    f = _filter()
    pose = np.zeros(3)
    u_prev = np.array([0.5, 0.5, 0.0, 0.0])
    u = np.array([0.55, 0.55, 0.0, 0.0])
    du = np.array(ROBOT.rate_bounds_per_step(0.1))
    reasons = {}
    for x in (8.0, 3.0, 2.0):
        dec = f.check(pose, u_prev, u, np.array([[x, 0.0, np.pi, 1.4, 0.0]]))
        reasons[x] = dec.reason
        assert (np.abs(dec.u - u_prev) <= du + 1e-12).all()
        assert np.max(np.abs(dec.u[:2])) <= np.max(np.abs(u[:2])) + 1e-12
    assert reasons == {8.0: "clear", 3.0: "slowed", 2.0: "brake"}
    np.testing.assert_allclose(f.check(pose, u_prev, u, np.array([[2.0, 0.0, np.pi, 1.4, 0.0]])).u,
                               [0.4, 0.4, 0.0, 0.0])                               # braking at the rate limit
    assert f.interventions["slowed"] >= 1 and f.interventions["brake"] >= 2
    # the track's position uncertainty makes the disc larger: a person clear at sigma 0 is not at 0.5 m
    h = np.array([[4.0, 0.0, np.pi, 1.4, 0.0]])
    assert f.check(pose, u_prev, u, h, np.array([0.0])).reason == "clear"
    assert f.check(pose, u_prev, u, h, np.array([0.5])).reason != "clear"
    assert _filter(enabled=False).check(pose, u_prev, u, h).reason == "disabled"


def test_standing_bed_may_leave_a_person_next_to_it_but_not_drive_at_them():
    f = _filter()
    pose = np.zeros(3)
    person = np.array([[1.65, 0.0, 0.0, 0.0, 0.0]])           # 0.1 m in front of the footprint
    ahead = f.check(pose, np.zeros(4), np.array([0.1, 0.1, 0.0, 0.0]), person)
    np.testing.assert_allclose(ahead.u[:2], 0.0)
    back = f.check(pose, np.zeros(4), np.array([-0.1, -0.1, 0.0, 0.0]), person)
    assert back.reason == "clear"


def test_contact_metrics_moving_avoidable_and_one_per_approach():
    t = np.arange(0, 20.0, 0.1)
    robot = np.zeros((len(t), 3))
    robot[:, 0] = np.minimum(0.5 * t, 5.0)                  # drives to x = 5 (t = 10 s), then stands
    humans = np.full((len(t), 3, 3), np.nan)
    # 0: stands at x = 6 from t = 0; the moving bed reaches it at t ~ 8.9 s: moving and avoidable
    humans[:, 0] = [6.0, 0.0, 0.0]
    # 1: appears inside the moving bed's footprint at t = 5 s: moving, not avoidable (0 s in view)
    humans[50:60, 1] = [2.5 + 0.5, 0.3, 0.0]
    # 2: walks into the standing bed at t ~ 15 s, leaves, walks in again: two contacts, bed standing
    x2 = 5.0 + 1.3 + 0.25 + np.abs(np.sin(np.pi * (t - 12.0) / 4.0)) * 1.0
    humans[120:180, 2, 0] = x2[120:180] - 0.3
    humans[120:180, 2, 1] = 0.0
    clear = clearance_series(robot, humans, 2.6, 1.0, 0.25)
    ev = contact_events(t, robot, clear)
    by = {}
    for e in ev:
        by.setdefault(e.human, []).append(e)
    assert len(by[0]) == 1 and by[0][0].moving and by[0][0].avoidable
    assert len(by[1]) == 1 and by[1][0].moving and not by[1][0].avoidable
    assert len(by[2]) == 2 and not any(e.moving for e in by[2])
    m = run_metrics(t, robot, humans, 2.6, 1.0, 0.25, reached=True)
    assert (m.contacts, m.moving_contacts, m.avoidable_contacts) == (4, 2, 1)
    assert m.reached and not m.success
    assert m.stopped_time_s == pytest.approx(9.9, abs=0.15)        # t = 10 .. 19.9 s


def test_replay_keeps_single_samples_gaps_and_duplicates_with_warnings(tmp_path):
    f = tmp_path / "odd.csv"
    f.write_text("t,id,x,y\n0,1,5,0\n1,1,4,0\n2,1,3,0\n8,1,1,0\n9,1,0,0\n"     # gap 2 -> 8
                 "3,2,7,1\n"                                                    # single sample
                 "0,3,2,2\n0,3,2,4\n1,3,2,3\n")                                # duplicate time: mean
    counts = {}
    tracks = read_pedestrian_csv(f, counts)
    assert counts == {"single_sample": 1, "gaps": 1, "duplicate_time": 1}
    np.testing.assert_allclose(tracks[3][0], [0.0, 2.0, 3.0])
    rep = PedestrianReplay(tracks, warnings=counts)
    seen = {}
    while rep.t < 9.0:
        rep.step(0.1, np.array([5.0, 1.0, 0.0]), (2.6, 1.0))
        for i, s in zip(*rep.observe()):
            seen.setdefault(int(i), []).append((round(rep.t, 2), s[0]))
    assert all(not (2.0 + 1e-6 < t < 8.0 - 1e-6) for t, _ in seen[1])          # absent in the gap
    assert {t for t, _ in seen[2]} and all(2.5 - 1e-6 <= t <= 3.5 + 1e-6 for t, _ in seen[2])
    assert rep.warnings["single_sample"] == 1 and rep.warnings["gaps"] == 1
    assert rep.warnings["appeared_near_robot"] >= 1                             # id 2 at (7, 1) next to the bed
    w = tracks_window(tracks, 1.0, 3.0)
    assert sorted(w) == [1, 2, 3] and w[1][0, 0] == 0.0


def test_free_space_and_windows():
    hw = parse_free_space("-8,-3.5,15,13.5")
    assert hw.segments[0].x_min == -8 and hw.segments[0].y_max == 13.5
    assert len(parse_free_space("0,0,10,2;8,0,10,9").segments) == 2
    site = load_site("deploy/site.toml", [free_space_override("0,0,10,2;10,2,8,9")])
    assert site.hallway.segments[1].x_min == 8.0
    for bad in ("0,0,10", "0,0,0,2", "a,b,c,d", "0,0,1,1;5,5,6,6", ""):
        with pytest.raises(FreeSpaceError, match="free-space"):
            parse_free_space(bad)
    tracks = {i: np.array([[float(i), 0.0, 0.0], [float(i) + 30.0, 1.0, 0.0]]) for i in range(40)}
    wins = crowd_windows(tracks, 5, 20.0, dt_rec=0.5, min_people=3.0)
    starts = [s for s, _ in wins]
    assert starts == sorted(starts) and all(b - a >= 20.0 * 2 / 3 - 1e-9 for a, b in zip(starts, starts[1:]))
    assert all(m >= 3.0 for _, m in wins)


def test_safety_config_names_bad_keys():
    with pytest.raises(ConfigError, match="unknown key 'margin' in \\[safety\\]"):
        load_site("deploy/site.toml", ["safety.margin=0.2"])
    with pytest.raises(ConfigError, match="safety.mode"):
        load_site("deploy/site.toml", ["safety.mode=sometimes"])


@pytest.mark.parametrize("method,avoidable", [("proposed", False), ("proposed:nofilter", True),
                                              ("proposed:nofilter:monitor", False)])
def test_closed_loop_among_people_who_do_not_yield(method, avoidable):
    """ETH window t = 575..620 s (6.4 people in view): the unfiltered MPC drives into people it saw coming;
    the filter alone, and the bridge's monitor alone, keep it from that."""
    setup = PlanningSetup.from_site("deploy/site.toml", [free_space_override(ETH_FREE_SPACE)])
    tracks = tracks_window(read_pedestrian_csv(ETH_CSV), 575.0, 620.0)
    spec = MethodSpec.parse(method, setup)
    rep = PedestrianReplay(tracks, t0=0.0)
    ep = run_episode(setup, spec, rep, ETH_START, np.vstack([ETH_START[:2], ETH_GOAL]), seed=0, time_limit=45.0,
                     human_ids=list(rep.ids))
    r = setup.robot
    m = run_metrics(ep.t, ep.robot, ep.humans, r.length_m, r.width_m, r.human_radius_m, reached=ep.reached)
    assert ep.reached
    if avoidable:
        assert m.avoidable_contacts >= 1            # the unfiltered MPC drives into someone it saw coming
    else:
        assert m.avoidable_contacts == 0
    if spec.filter:
        assert ep.safety["slowed"] + ep.safety["brake"] > 0
    if spec.monitor:
        assert sum(ep.monitor.values()) > 0


def test_planner_constraint_mode_grows_the_mpc_clearance():
    p = Planner(ROBOT, PlanningSetup.default().mpc, PlanningSetup.default().ps, PlanningSetup.default().baselines,
                PlanningSetup.default().hallway, safety=SafetyConfig(mode="constraint"))
    assert p.safety is None
    p.set_route(np.array([[1.5, 0.0], [14.0, 0.0]]))
    p.step(0.0, np.array([1.5, 0.0, 0.0]), np.array([0.5, 0.5, 0.0, 0.0]), np.zeros((0, 5)))
    assert p.mpc.extra_clearance_m == pytest.approx(0.5 * 0.2 + 0.25 / 2.0)


def test_bench_crowd_cli_rows_summary_and_worst_window_plot(tmp_path):
    out = tmp_path / "crowd.json"
    assert crowd.main(["--windows", "1", "--window-s", "20", "--methods", "proposed", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    win = [r for r in rows if r["kind"] == "window"]
    summ = [r for r in rows if r["kind"] == "summary"]
    assert len(win) == 1 and len(summ) == 1 and win[0]["people_mean"] >= 5
    for k in ("contacts", "moving_contacts", "avoidable_contacts", "reached", "success", "stopped_time_s"):
        assert k in win[0]
    assert (tmp_path / "crowd_worst_proposed.png").stat().st_size > 10_000


def test_world_model_replays_recorded_people(tmp_path):
    f = tmp_path / "two.csv"
    f.write_text("t,id,x,y\n0,4,5,0\n2,4,3,0\n1,9,8,1\n")
    rep = PedestrianReplay.load(f)
    wm = WorldModel(scenario("6p", 0), hallway_geometry(), 0, rep)
    assert wm.n_people == 2
    wm.step(1.0, np.array([1.5, 0.0, 0.0]), (2.6, 1.0), np.zeros(2))
    tr = wm.truth()
    assert sorted(tr.person_id.tolist()) == [4, 9]
    assert tr.joints.shape == (2, 17, 3) and np.isfinite(tr.joints).all()
    np.testing.assert_allclose(tr.position[list(tr.person_id).index(4)], [4.0, 0.0])


def test_central_layer_gives_the_planner_each_persons_position_std():
    from central_layer.node import person_position_std  # the process shell: loaded by this test only

    cov = np.zeros((3, 5, 5))
    cov[:, 0, 0] = [0.04, 0.01, 0.09]
    cov[:, 1, 1] = [0.01, 0.16, 0.0]
    ts = SimpleNamespace(confirmed=np.array([True, True, False]), track_class=np.array([0, 0, 0], np.uint8), cov=cov)
    np.testing.assert_allclose(person_position_std(ts), [0.2, 0.4])
    ts.confirmed[:] = False
    assert person_position_std(ts).shape == (0,)


def test_random_checks_reach_every_outcome():
    """The random instances of the check's spec pair (tests/test_kernel_specs.py) reach all three
    outcomes: unchanged, slowed and braking."""
    f = _filter()
    rng = np.random.default_rng(7)
    reasons = {}
    for _ in range(300):
        pose, u_prev, u, h, std = safety_instance(rng)
        dec = f.check(pose, u_prev, u, h, std)
        reasons[dec.reason] = reasons.get(dec.reason, 0) + 1
    assert min(reasons.get(r, 0) for r in ("clear", "slowed", "brake")) >= 10, reasons
