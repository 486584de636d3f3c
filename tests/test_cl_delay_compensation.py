"""Delay compensation (`central_layer.delay_compensation`): the robot's own state rolled forward
through the kinematic model, and the capture-ordered history that re-filtering rests on."""

import numpy as np
import pytest

from central_layer.delay_compensation import (
    ROBOT_ROLL_MAX_S,
    ROLL_STEP_S,
    CaptureHistory,
    corrected_stamp,
    robot_pose_at,
    roll_forward,
)
from central_layer.clock import ClockOffsets
from central_layer.frames import NodeFrame
from schemas import kinematics
from schemas.codec import decode, encode
from schemas.config.planning import RobotConfig
from schemas.messages import Header, RobotState

NS = 1_000_000_000
ROBOT = RobotConfig()


def _state(t_s: float, pose, u) -> RobotState:
    """A RobotState through the wire codec (its arrays arrive read-only, as in the process)."""
    msg = RobotState(header=Header(capture_ns=int(t_s * NS)), robot_id="bed1", stamp_ns=int(t_s * NS),
                     pose=np.asarray(pose, float), velocity=np.zeros(3), wheel_speed=np.asarray(u[:2], float),
                     steering=np.asarray(u[2:], float), commanded=np.asarray(u, float), mode="running")
    return decode(encode(msg), RobotState)


def _truth(pose0, u, t: float, dt: float = 1e-4) -> np.ndarray:
    """The bed's pose after t s under the constant input u, from the kinematic model in steps of dt."""
    n = int(round(t / dt))
    return kinematics.rollout(np.asarray(pose0, float), np.tile(np.asarray(u, float), (n, 1)), ROBOT.l_f, ROBOT.l_r,
                              t / n)[-1]


def test_straight_drive_is_rolled_forward_by_speed_times_age():
    # u = [v_f, v_r, 0, 0]: the bed drives along its heading at v = (v_f + v_r) / 2, heading fixed
    st = _state(10.0, [1.0, 2.0, 0.3], [0.8, 0.8, 0.0, 0.0])
    pose = robot_pose_at(st, int(10.25 * NS), ROBOT)
    np.testing.assert_allclose(pose, [1.0 + 0.8 * 0.25 * np.cos(0.3), 2.0 + 0.8 * 0.25 * np.sin(0.3), 0.3],
                               atol=1e-12)


@pytest.mark.parametrize("age_s", [0.013, 0.1, 0.37])
def test_roll_forward_is_the_kinematic_model_over_the_age(age_s):
    # four-wheel steering, front left, rear right: a turn with a slip angle (l_f = l_r, |d_f| != |d_r|)
    u = np.array([0.9, 0.7, 0.25, -0.1])
    pose0 = np.array([3.0, -1.0, 1.2])
    st = _state(5.0, pose0, u)
    pose = robot_pose_at(st, int(round((5.0 + age_s) * NS)), ROBOT)
    # the same n = ceil(age / ROLL_STEP_S) equal steps of `kinematics.step`, exactly
    n = int(np.ceil(age_s / ROLL_STEP_S))
    np.testing.assert_allclose(pose, kinematics.rollout(pose0, np.tile(u, (n, 1)), ROBOT.l_f, ROBOT.l_r, age_s / n)[-1],
                               rtol=0, atol=1e-9)
    # and the model's continuous motion to well within a millimetre (the mid-heading step is second order)
    truth = _truth(pose0, u, age_s)
    assert np.linalg.norm(pose[:2] - truth[:2]) < 1e-4 and abs(pose[2] - truth[2]) < 1e-5
    # the correction is real: the pose as reported is off by about speed * age
    assert np.linalg.norm(pose0[:2] - truth[:2]) > 0.5 * 0.8 * age_s


def test_pose_history_rolled_forward_matches_the_bed_at_the_later_stamp():
    """A bed driven by a known command sequence reports its pose at 10 Hz; each report, rolled
    forward to a plan 30-90 ms later, lands on the bed's true pose at that stamp."""
    dt = 1e-3
    cmds = [np.array([0.6, 0.6, 0.0, 0.0]), np.array([0.8, 0.6, 0.3, -0.3]), np.array([0.5, 0.5, -0.2, -0.2])]
    u_seq = np.repeat(np.array(cmds), 1000, axis=0)  # each held for 1 s
    path = kinematics.rollout(np.array([0.0, 0.0, 0.0]), u_seq, ROBOT.l_f, ROBOT.l_r, dt)  # (3001, 3)
    rng = np.random.default_rng(3)
    for k in range(3, 30):  # reports at 0.3 .. 2.9 s, none the last 0.1 s before a command change
        if k % 10 == 9:
            continue
        i_rep = 100 * k
        age_ms = int(rng.integers(30, 91))
        st = _state(i_rep * dt, path[i_rep], u_seq[i_rep])
        pose = robot_pose_at(st, st.stamp_ns + age_ms * 1_000_000, ROBOT)
        truth = path[i_rep + age_ms]
        assert np.linalg.norm(pose[:2] - truth[:2]) < 1e-4, (k, pose, truth)
        assert abs(pose[2] - truth[2]) < 1e-5


def test_age_is_clipped_and_the_message_is_not_written():
    u = np.array([1.0, 1.0, 0.0, 0.0])
    st = _state(2.0, [0.0, 0.0, 0.0], u)
    # a state from the future (clock skew): not rolled back
    np.testing.assert_array_equal(robot_pose_at(st, int(1.5 * NS), ROBOT), [0.0, 0.0, 0.0])
    # a stale state: rolled forward by ROBOT_ROLL_MAX_S only
    far = robot_pose_at(st, int(7.0 * NS), ROBOT)
    np.testing.assert_allclose(far, [ROBOT_ROLL_MAX_S, 0.0, 0.0], atol=1e-12)
    assert far.flags.writeable and not np.shares_memory(far, st.pose)
    np.testing.assert_array_equal(st.pose, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(roll_forward(st.pose, u, 0.0, ROBOT.l_f, ROBOT.l_r), st.pose)


def _frame(node: str, t: float) -> NodeFrame:
    return NodeFrame(node, t, t, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0))


class _Snap:
    def __init__(self, n: int) -> None:
        self.n = n

    def copy(self) -> "_Snap":
        return _Snap(self.n)


def test_capture_history_rewinds_to_the_group_a_late_frame_joins():
    h = CaptureHistory(fusion_window_s=0.02, history_s=1.0, max_latency_s=0.5)
    for k in range(5):  # one node at 10 Hz, processed in order: one group each, state n = k before group k
        t = round(0.1 * k, 1)
        e = h.insert(t, _frame("a", t))
        restored, groups = h.rewind(e.t)
        assert restored is None and [[g.t for g in grp] for grp in groups] == [[e.t]]
        h.begin(groups[0], _Snap(k))
    assert h.insert(0.2, _frame("a", 0.2)) is None  # the same frame again: a duplicate
    # node b's frame at 0.205 s arrives late: it joins group 2, so groups 2-4 are re-filtered from snapshot 2
    late = h.insert(0.205, _frame("b", 0.205))
    restored, groups = h.rewind(late.t)
    assert restored.n == 2
    assert [[(g.frame.node_id, g.t) for g in grp] for grp in groups] == [[("a", 0.2), ("b", 0.205)], [("a", 0.3)],
                                                                        [("a", 0.4)]]
    # clock evidence counts once per group: the new group (a 0.2, b 0.205) is fresh, group (a 0.3) was seen
    keys, fresh = h.begin(groups[0], restored)
    assert fresh and keys == (groups[0][0].key, groups[0][1].key)
    assert not h.begin(groups[1], restored)[1]
    # too late: beyond max_latency_s, or older than pruned data
    assert h.late(0.3, 0.81) and not h.late(0.35, 0.81)
    h.prune(0.25)  # groups ending before 0.25 s are forgotten, with their frames
    assert [e.t for e in h.entries] == [0.3, 0.4]
    # re-filtering can no longer reach before the last pruned group's end plus the window: 0.205 + 0.02 s
    assert h.pruned_until == pytest.approx(0.225)
    assert h.late(0.22, 0.5) and not h.late(0.23, 0.5)


def test_corrected_stamp_applies_the_clock_offset():
    clock = ClockOffsets({"isn1": 0.08}, estimate=False)
    assert corrected_stamp(clock, "isn1", 10.0) == pytest.approx(9.92)
    assert corrected_stamp(clock, "isn2", 10.0) == 10.0
    assert corrected_stamp(None, "isn1", 10.0) == 10.0  # the baseline mode: stamps as they are
