"""Bridge cores: command gate, limits, watchdog and stop ramp (no I/O, simulated time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app_layer import command_gate as cg
from app_layer.limits import InputLimits, apply_limits
from app_layer.watchdog import BridgeController, Mode, stop_time
from schemas.config.bridge import BridgeConfig

CFG = BridgeConfig()
LIMITS = InputLimits.from_config(CFG)


def make_gate() -> cg.CommandGate:
    return cg.CommandGate.from_config(CFG)


def check(gate, now=100.0, **kw):
    args = dict(source=CFG.allowed_sources[0], robot_id="bed1", seq=1, plan_t=now - 0.05, valid_until_t=now + 0.5, now=now)
    args.update(kw)
    return gate.check(**args)


# -- config -------------------------------------------------------------------


def test_config_rejects_ramp_faster_than_rate_limit():
    with pytest.raises(ValueError, match="stop_decel_mps2"):
        BridgeConfig(stop_decel_mps2=2.0)


def test_config_rejects_unknown_key():
    with pytest.raises(ValueError, match="watchdog_timeout"):
        BridgeConfig(watchdog_timeout=0.3)


# -- command gate ---------------------------------------------------------------


def test_gate_accepts_fresh_command_from_allowed_source():
    d = check(make_gate())
    assert d.accepted and d.reason == cg.ACCEPTED


@pytest.mark.parametrize(
    "kw, reason",
    [
        (dict(source="intruder"), cg.UNAUTHORISED),
        (dict(robot_id="bed2"), cg.WRONG_ROBOT),
        (dict(plan_t=100.0 - 0.6), cg.STALE),
        (dict(plan_t=100.0 + 0.3, valid_until_t=101.0), cg.FUTURE),
        (dict(plan_t=99.7, valid_until_t=99.9), cg.EXPIRED),
    ],
)
def test_gate_rejects(kw, reason):
    d = check(make_gate(), **kw)
    assert not d.accepted and d.reason == reason


def test_gate_rejects_duplicate_and_replayed_commands():
    gate = make_gate()
    assert check(gate, seq=5, now=100.0).accepted
    assert check(gate, seq=5, now=100.01).reason == cg.DUPLICATE
    # a lower seq with a plan no newer than the last accepted one: a replay
    assert check(gate, seq=4, now=100.02, plan_t=100.0 - 0.05).reason == cg.REPLAYED
    # a higher seq does not make an old plan new
    assert check(gate, seq=9, now=100.02, plan_t=100.0 - 0.06).reason == cg.REPLAYED
    assert check(gate, seq=6, now=100.03).accepted


def test_gate_accepts_restarted_source_at_once():
    gate = make_gate()
    assert check(gate, seq=500, now=100.0).accepted
    d = check(gate, seq=1, now=100.1)  # the CL restarted (seq from 1): its plans are newer
    assert d.accepted and d.restarted


def test_forged_high_seq_does_not_lock_the_real_source_out():
    """One accepted command with a huge seq (a forgery that got through, or a
    bug) leaves the real central layer's next plans accepted, every one."""
    gate = make_gate()
    assert check(gate, seq=1, now=100.0).accepted
    assert check(gate, seq=2**62, now=100.05).accepted
    for k in range(20):
        now = 100.1 + 0.1 * k
        assert check(gate, seq=2 + k, now=now).accepted


def test_gate_rejects_replayed_older_plan():
    gate = cg.CommandGate("bed1", frozenset({"cl"}), max_age_s=10.0, max_skew_s=0.1)
    assert check(gate, seq=50, now=100.0, plan_t=99.9, valid_until_t=200.0).accepted
    replay = check(gate, seq=3, now=101.0, plan_t=99.5, valid_until_t=200.0)
    assert replay.reason == cg.REPLAYED


def test_gate_rejects_unauthorised_before_touching_sequence_state():
    gate = make_gate()
    assert check(gate, source="evil", seq=10**6).reason == cg.UNAUTHORISED
    assert check(gate, seq=1).accepted  # the forged high seq did not poison the state


# -- limits ---------------------------------------------------------------------


inputs = st.lists(st.floats(-5, 5, allow_nan=False), min_size=4, max_size=4).map(np.array)


@settings(max_examples=200, deadline=None)
@given(target=inputs, prev=inputs, dt=st.floats(0.0, 0.5))
def test_limits_bound_value_and_rate(target, prev, dt):
    prev = np.clip(prev, -LIMITS.abs_limit, LIMITS.abs_limit)
    u, limited = apply_limits(target, prev, dt, LIMITS)
    assert np.all(np.abs(u) <= LIMITS.abs_limit + 1e-12)
    assert np.all(np.abs(u - prev) <= LIMITS.rate_limit * dt + 1e-12)
    # components that were not limited reached the target exactly
    assert np.allclose(u[~limited], target[~limited])


def test_limits_reach_feasible_target_exactly():
    prev = np.zeros(4)
    target = np.array([0.05, -0.05, 0.01, -0.01])
    u, limited = apply_limits(target, prev, 0.1, LIMITS)
    assert np.allclose(u, target) and not limited.any()


def test_limits_reject_non_finite_and_bad_shape():
    with pytest.raises(ValueError, match="finite"):
        apply_limits(np.array([np.nan, 0, 0, 0]), np.zeros(4), 0.1, LIMITS)
    with pytest.raises(ValueError, match="shape"):
        apply_limits(np.zeros(3), np.zeros(4), 0.1, LIMITS)


# -- watchdog / modes -------------------------------------------------------------


def drive_to_speed(ctrl: BridgeController, speed: float, t0: float, dt: float) -> float:
    """Feed fresh commands until the wheels reach `speed`; return the time."""
    t = t0
    while ctrl.u[0] < speed - 1e-9:
        ctrl.command(np.array([speed, speed, 0.05, -0.05]), t + 0.5, t)
        ctrl.step(t)
        t += dt
    return t


def test_modes_idle_running_stopping_idle():
    ctrl = BridgeController.from_config(CFG)
    assert ctrl.mode is Mode.IDLE
    t = drive_to_speed(ctrl, 0.6, 0.0, 0.02)
    assert ctrl.mode is Mode.RUNNING
    while ctrl.mode is not Mode.IDLE:
        ctrl.step(t)
        t += 0.02
    assert ctrl.trip_reason == "watchdog_timeout"
    assert np.all(ctrl.u[:2] == 0)
    # a new valid command resumes without operator action
    ctrl.command(np.array([0.2, 0.2, 0, 0]), t + 0.5, t)
    ctrl.step(t + 0.02)
    assert ctrl.mode is Mode.RUNNING and ctrl.u[0] > 0


@pytest.mark.parametrize("dt", [0.02, 0.01, 0.005])
@pytest.mark.parametrize("speed", [0.7, 0.3])
def test_watchdog_ramp_reaches_zero_within_timeout_plus_ramp(dt, speed):
    ctrl = BridgeController.from_config(CFG)
    t = drive_to_speed(ctrl, speed, 0.0, dt)
    last_cmd_t = t - dt
    steering = None
    bound = CFG.watchdog_timeout_s + stop_time(ctrl.u, CFG.stop_decel_mps2)
    prev = ctrl.u.copy()
    while np.any(ctrl.u[:2] != 0):
        u = ctrl.step(t)
        # within the rate limits, and the steering is held while stopping
        assert np.all(np.abs(u - prev) <= LIMITS.rate_limit * dt + 1e-12)
        if ctrl.mode is not Mode.RUNNING:
            steering = u[2:].copy() if steering is None else steering
            assert np.allclose(u[2:], steering)
        prev = u
        t += dt
    stopped_after = (t - dt) - last_cmd_t
    assert stopped_after <= bound + 2 * dt
    # and it did not stop earlier than the watchdog allows
    assert stopped_after >= CFG.watchdog_timeout_s


def test_command_past_valid_until_trips_before_timeout():
    ctrl = BridgeController.from_config(CFG)
    ctrl.command(np.array([0.3, 0.3, 0, 0]), valid_until_t=0.1, now=0.0)
    ctrl.step(0.0)
    ctrl.step(0.05)
    assert ctrl.mode is Mode.RUNNING
    ctrl.step(0.11)
    assert ctrl.mode is not Mode.RUNNING and ctrl.trip_reason == "command_expired"


def test_estop_latches_and_ignores_commands_until_reset():
    ctrl = BridgeController.from_config(CFG)
    t = drive_to_speed(ctrl, 0.5, 0.0, 0.02)
    ctrl.estop()
    assert not ctrl.command(np.array([0.5, 0.5, 0, 0]), t + 1, t)
    for _ in range(100):
        t += 0.02
        ctrl.step(t)
    assert ctrl.mode is Mode.ESTOP and np.all(ctrl.u[:2] == 0)
    ctrl.reset_estop()
    assert ctrl.mode is Mode.IDLE
    assert ctrl.command(np.array([0.1, 0.1, 0, 0]), t + 1, t)


def test_stop_time_formula():
    assert math.isclose(stop_time(np.array([0.6, -0.7, 0.1, 0.1]), 1.0), 0.7)
    with pytest.raises(ValueError):
        stop_time(np.zeros(4), 0.0)


# -- sim plant driver ---------------------------------------------------------------


def test_sim_driver_follows_limited_commands_and_stops():
    from app_layer.drivers.base import Driver
    from sim.bed_driver import SimPlantDriver
    from schemas.config.planning import RobotConfig

    driver = SimPlantDriver.from_config(RobotConfig(), seed=1, start_pose=(1.5, 0.0, 0.0))
    assert isinstance(driver, Driver)
    ctrl = BridgeController.from_config(CFG)
    t, dt = 0.0, 0.02
    for _ in range(150):  # 3 s of fresh commands: accelerate to 0.5 m/s straight ahead
        ctrl.command(np.array([0.5, 0.5, 0.0, 0.0]), t + 0.5, t)
        fb = driver.apply(ctrl.step(t), dt)
        t += dt
    assert fb.pose[0] > 1.5 + 0.5 and abs(fb.pose[1]) < 0.05
    assert fb.wheel_speed == pytest.approx([0.5, 0.5], abs=0.05)
    for _ in range(100):  # commands stop: watchdog + ramp, the plant follows to standstill
        fb = driver.apply(ctrl.step(t), dt)
        t += dt
    assert ctrl.mode is Mode.IDLE and np.all(np.abs(fb.wheel_speed) < 0.03)


def test_world_goal_reached_rule():
    from sim.world_node import goal_reached

    goal = np.array([14.25, 8.5])
    assert goal_reached(np.array([14.25, 8.3, 1.57]), goal, 0.3)
    assert not goal_reached(np.array([14.25, 7.9, 1.57]), goal, 0.3)  # 0.6 m away: moving on
    assert not goal_reached(np.array([14.25, 8.1, 1.57]), goal, 0.3, stopped_s=0.5)
    assert goal_reached(np.array([14.25, 8.1, 1.57]), goal, 0.3, stopped_s=1.5)  # stopped just outside
