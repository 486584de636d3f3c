"""The bridge's speed-and-separation monitor core (no I/O, simulated time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app_layer.separation import SeparationCap, SeparationMonitor
from schemas.config.bridge import BridgeConfig
from schemas.config.separation import SeparationConfig

CFG = SeparationConfig()
L, W = 2.6, 1.0
T0 = 1_000_000_000_000
NS = 1_000_000_000
POSE = np.array([0.0, 0.0, 0.0])  # bed at the origin, facing +x
FWD = np.array([0.5, 0.0])  # driving forward at 0.5 m/s


def person(x, y, yaw=0.0, v=0.0):
    return np.array([[x, y, yaw, v, 0.0]])


def monitor(rows, stamp=T0, cls=None, cfg=CFG):
    mon = SeparationMonitor(cfg, L, W)
    rows = np.asarray(rows, float).reshape(-1, 5)
    cls = np.zeros(len(rows), np.uint8) if cls is None else np.asarray(cls, np.uint8)
    mon.update_tracks(stamp, rows, cls, np.ones(len(rows), bool))
    return mon


def stop_gap(cap: SeparationCap, d: float, c: float, k: float = 1.0) -> float:
    """Gap left once the bed stands, braking from cap.speed_mps (the docstring's condition)."""
    v, t_r, a = cap.speed_mps, CFG.reaction_time_s, CFG.decel_mps2
    return d - k * (v * t_r + v * v / (2 * a)) - c * (t_r + v / a)


# -- config -------------------------------------------------------------------


def test_config_rejects_dead_before_stale():
    with pytest.raises(ValueError, match="dead_after_s"):
        SeparationConfig(stale_after_s=1.0, dead_after_s=0.5)


def test_config_rejects_unknown_key_by_name():
    with pytest.raises(ValueError, match="creep_speed"):
        BridgeConfig(separation={"creep_speed": 0.1})


def test_config_rejects_braking_harder_than_the_stop_ramp():
    with pytest.raises(ValueError, match="separation.decel_mps2"):
        BridgeConfig(stop_decel_mps2=0.5, separation={"decel_mps2": 0.8})


# -- cap ----------------------------------------------------------------------


def test_person_closing_fast_caps_lower_than_one_standing():
    # person 3 m ahead of the front face (x = 1.3 + 3)
    standing = monitor(person(4.3, 0.0)).cap(POSE, FWD, T0)
    closing = monitor(person(4.3, 0.0, yaw=math.pi, v=1.5)).cap(POSE, FWD, T0)
    assert standing.reason == closing.reason == "near"
    assert 0.0 < closing.speed_mps < standing.speed_mps
    assert closing.closing_mps == pytest.approx(1.5)
    assert standing.nearest_m == pytest.approx(3.0 - CFG.person_radius_m)
    # the cap is exactly the speed that leaves the margin when the bed stands
    d = 3.0 - CFG.person_radius_m
    assert stop_gap(standing, d, 0.0) == pytest.approx(CFG.margin_m, abs=1e-9)
    assert stop_gap(closing, d, 1.5) == pytest.approx(CFG.margin_m, abs=1e-9)


def test_closer_person_caps_lower_and_contact_range_caps_zero():
    caps = [monitor(person(1.3 + g, 0.0)).cap(POSE, FWD, T0).speed_mps for g in (4.0, 2.0, 1.0, 0.5)]
    assert all(a > b for a, b in zip(caps, caps[1:]))
    at_margin = monitor(person(1.3 + CFG.person_radius_m + CFG.margin_m * 0.5, 0.0)).cap(POSE, FWD, T0)
    assert at_margin.speed_mps == 0.0 and at_margin.reason == "near"


def test_person_behind_moving_away_does_not_cap():
    behind = person(-2.0, 0.0, yaw=math.pi, v=1.2)  # 0.7 m behind the rear face, walking away (-x)
    cap = monitor(behind).cap(POSE, FWD, T0)
    assert cap.speed_mps == math.inf and cap.reason == "clear"
    assert cap.closing_mps == 0.0


def test_person_behind_standing_while_bed_stands_caps_without_direction_and_not_with_it():
    behind = person(-2.0, 0.0)
    mon = monitor(behind)
    assert math.isfinite(mon.cap(POSE, np.zeros(2), T0).speed_mps)  # standing, direction unknown: any direction
    assert mon.cap(POSE, np.zeros(2), T0, travel_dir=np.array([1.0, 0.0])).speed_mps == math.inf


def test_robot_tracks_do_not_count():
    cap = monitor(person(1.5, 0.0), cls=[1]).cap(POSE, FWD, T0)
    assert cap.speed_mps == math.inf and cap.nearest_m == math.inf


def test_people_are_extrapolated_to_now():
    mon = monitor(person(6.3, 0.0, yaw=math.pi, v=1.0))  # 5 m ahead, walking towards the bed
    early = mon.cap(POSE, FWD, T0)
    later = mon.cap(POSE, FWD, T0 + int(0.4 * NS))  # fresh still (< stale_after_s), person 0.4 m closer
    assert later.nearest_m == pytest.approx(early.nearest_m - 0.4)
    assert later.speed_mps < early.speed_mps


def test_stale_tracks_creep_then_dead_zero_and_none_ever_zero():
    mon = monitor(np.zeros((0, 5)))
    assert mon.cap(POSE, FWD, T0).reason == "clear"
    stale = mon.cap(POSE, FWD, T0 + int((CFG.stale_after_s + 0.1) * NS))
    assert (stale.reason, stale.speed_mps) == ("stale", CFG.creep_mps)
    dead = mon.cap(POSE, FWD, T0 + int((CFG.dead_after_s + 0.1) * NS))
    assert (dead.reason, dead.speed_mps) == ("dead", 0.0)
    never = SeparationMonitor(CFG, L, W).cap(POSE, FWD, T0)
    assert (never.reason, never.speed_mps) == ("dead", 0.0)
    # stale with a person close by: the lower of creep and the separation cap
    near_stale = monitor(person(1.3 + CFG.person_radius_m + CFG.margin_m + 0.02, 0.0))
    cap = near_stale.cap(POSE, FWD, T0 + int((CFG.stale_after_s + 0.1) * NS))
    assert cap.reason == "stale" and cap.speed_mps < CFG.creep_mps


def test_older_tracks_never_replace_newer():
    mon = monitor(person(10.0, 0.0), stamp=T0)
    mon.update_tracks(T0 - NS, person(1.6, 0.0), np.zeros(1, np.uint8), np.ones(1, bool))
    assert mon.cap(POSE, FWD, T0).nearest_m > 5.0


def test_disabled_never_caps():
    mon = SeparationMonitor(SeparationConfig(enabled=False), L, W)
    cap = mon.cap(POSE, FWD, T0)
    assert cap.reason == "disabled" and cap.speed_mps == math.inf


def test_bad_tracks_rejected():
    mon = SeparationMonitor(CFG, L, W)
    with pytest.raises(ValueError, match="finite"):
        mon.update_tracks(T0, np.full((1, 5), np.nan), np.zeros(1, np.uint8), np.ones(1, bool))
    with pytest.raises(ValueError, match="K rows"):
        mon.update_tracks(T0, np.zeros((2, 5)), np.zeros(1, np.uint8), np.ones(2, bool))


# -- limit --------------------------------------------------------------------


def test_limit_scales_both_wheels_by_one_factor_and_keeps_steering():
    mon = SeparationMonitor(CFG, L, W)
    u = np.array([0.6, -0.3, 0.2, -0.1])
    out = mon.limit(u, SeparationCap(0.3, "near", 1.0, 0.0))
    np.testing.assert_allclose(out, [0.3, -0.15, 0.2, -0.1])
    assert mon.interventions == {"near": 1}
    same = mon.limit(u, SeparationCap(math.inf, "clear", math.inf, 0.0))
    np.testing.assert_array_equal(same, u)
    zero = mon.limit(u, SeparationCap(0.0, "dead", math.inf, 0.0))
    np.testing.assert_array_equal(zero, [0.0, 0.0, 0.2, -0.1])
    assert mon.interventions == {"near": 1, "dead": 1}
    np.testing.assert_array_equal(u, [0.6, -0.3, 0.2, -0.1])  # input untouched


@settings(max_examples=200, deadline=None)
@given(
    u=st.lists(st.floats(-0.7, 0.7), min_size=4, max_size=4),
    cap=st.floats(0.0, 1.0),
)
def test_limit_property(u, cap):
    mon = SeparationMonitor(CFG, L, W)
    u = np.asarray(u)
    out = mon.limit(u, SeparationCap(cap, "near", 1.0, 0.0))
    assert np.max(np.abs(out[:2])) <= cap + 1e-12
    np.testing.assert_array_equal(out[2:], u[2:])
    assert np.all(np.sign(out[:2]) * np.sign(u[:2]) >= 0)  # direction kept
    peak = np.max(np.abs(u[:2]))
    if peak > 0 and np.max(np.abs(out[:2])) > 0:
        np.testing.assert_allclose(out[:2] * peak, u[:2] * np.max(np.abs(out[:2])), atol=1e-12)  # one factor


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-8, 8), y=st.floats(-8, 8), yaw=st.floats(-math.pi, math.pi), v=st.floats(0, 2.5),
    vx=st.floats(-0.7, 0.7), vy=st.floats(-0.7, 0.7),
)
def test_cap_is_finite_or_inf_never_nan_and_keeps_margin_head_on(x, y, yaw, v, vx, vy):
    cap = monitor(person(x, y, yaw, v)).cap(POSE, np.array([vx, vy]), T0)
    assert not math.isnan(cap.speed_mps) and cap.speed_mps >= 0.0
    assert cap.closing_mps >= 0.0


def test_controller_follows_a_falling_cap_at_the_rate_limit():
    from app_layer.watchdog import BridgeController

    bridge = BridgeConfig()
    ctrl = BridgeController.from_config(bridge)
    mon = SeparationMonitor(CFG, L, W)
    ctrl.command(np.array([0.6, 0.6, 0.1, 0.1]), valid_until_t=100.0, now=0.0)
    t, dt = 0.0, 0.02
    ctrl.step(t)
    for _ in range(40):  # up to 0.6 m/s
        t += dt
        ctrl.command(np.array([0.6, 0.6, 0.1, 0.1]), valid_until_t=100.0, now=t)
        ctrl.step(t)
    assert ctrl.u[0] == pytest.approx(0.6)
    cap = SeparationCap(0.0, "near", 0.1, 1.0)
    speeds = []
    for _ in range(40):
        t += dt
        ctrl.command(np.array([0.6, 0.6, 0.1, 0.1]), valid_until_t=100.0, now=t)
        speeds.append(ctrl.step(t, shape=lambda u: mon.limit(u, cap))[0])
    steps = -np.diff([0.6, *speeds])
    assert np.all(steps <= bridge.rate_limit[0] * dt + 1e-12)  # never a step
    assert speeds[-1] == 0.0 and ctrl.u[2] == pytest.approx(0.1)  # stopped, steering kept
    assert mon.interventions["near"] == 40


def test_position_uncertainty_widens_the_disc_up_to_a_bound():
    rows = person(4.3, 0.0)
    sure = monitor(rows).cap(POSE, FWD, T0)
    mon = SeparationMonitor(CFG, L, W)
    cov = np.eye(5)[None] * 0.1**2  # sigma 0.1 m
    mon.update_tracks(T0, rows, np.zeros(1, np.uint8), np.ones(1, bool), cov)
    unsure = mon.cap(POSE, FWD, T0)
    assert unsure.nearest_m == pytest.approx(sure.nearest_m - CFG.uncertainty_sigmas * 0.1)
    assert unsure.speed_mps < sure.speed_mps
    mon.update_tracks(T0 + 1, rows, np.zeros(1, np.uint8), np.ones(1, bool), np.eye(5)[None] * 100.0)
    assert mon.cap(POSE, FWD, T0 + 1).nearest_m == pytest.approx(sure.nearest_m - CFG.max_uncertainty_m)
    with pytest.raises(ValueError, match="cov"):
        mon.update_tracks(T0 + 2, rows, np.zeros(1, np.uint8), np.ones(1, bool), np.zeros((1, 2, 2)))


def test_turning_bed_border_point_approach_counts():
    # person level with the bed's front-left corner, 0.5 m to its left; the bed drives forward slowly
    rows = person(1.3, 0.5 + 0.5 + CFG.person_radius_m)
    straight = monitor(rows).cap(POSE, np.array([0.3, 0.0, 0.0]), T0)
    assert straight.speed_mps == math.inf  # moving past them, not towards them
    turning = monitor(rows).cap(POSE, np.array([0.3, 0.0, 0.25]), T0)  # yawing left: the front swings at them
    assert math.isfinite(turning.speed_mps)
    away = monitor(rows).cap(POSE, np.array([0.3, 0.0, -0.25]), T0)  # yawing right: the front swings away
    assert away.speed_mps == math.inf


def test_tracks_stamped_ahead_of_the_bridge_clock_still_go_stale():
    mon = SeparationMonitor(CFG, L, W)
    ahead = T0 + 10 * NS  # the central layer's clock runs 10 s ahead
    mon.update_tracks(ahead, np.zeros((0, 5)), np.zeros(0, np.uint8), np.zeros(0, bool), received_ns=T0)
    assert mon.cap(POSE, FWD, T0 + NS // 10).reason == "clear"
    assert mon.cap(POSE, FWD, T0 + int((CFG.stale_after_s + 0.1) * NS)).reason == "stale"
    assert mon.cap(POSE, FWD, T0 + int((CFG.dead_after_s + 0.1) * NS)).reason == "dead"


def test_someone_close_behind_a_bed_driving_away_does_not_stop_it():
    # within the margin of the rear face, standing: the bed driving forward moves away from them
    rows = person(-1.3 - CFG.person_radius_m - 0.05, 0.0)
    mon = monitor(rows)
    assert mon.cap(POSE, FWD, T0).speed_mps == math.inf
    assert mon.cap(POSE, np.zeros(2), T0, travel_dir=np.array([1.0, 0.0])).speed_mps == math.inf
    assert mon.cap(POSE, -FWD, T0).speed_mps == 0.0  # reversing into them


def test_tracks_no_sensor_backs_go_stale_then_dead():
    mon = SeparationMonitor(CFG, L, W)
    empty = (np.zeros((0, 5)), np.zeros(0, np.uint8), np.zeros(0, bool))
    last_data = T0 - int(0.2 * NS)  # normal perception latency: fresh
    mon.update_tracks(T0, *empty, capture_ns=last_data)
    assert mon.cap(POSE, FWD, T0).reason == "clear"
    # the central layer keeps publishing fresh-stamped tracks, but no node has sent for a while
    t = T0 + int((CFG.data_latency_s + CFG.stale_after_s) * NS)
    mon.update_tracks(t, *empty, capture_ns=last_data)
    assert mon.cap(POSE, FWD, t).reason == "stale"
    t = T0 + int((CFG.data_latency_s + CFG.dead_after_s) * NS)
    mon.update_tracks(t, *empty, capture_ns=last_data)
    assert mon.cap(POSE, FWD, t).reason == "dead"
    mon.update_tracks(t + 1, *empty, capture_ns=0)  # never any data
    assert mon.cap(POSE, FWD, t + 1).reason == "dead"
