"""No single message of any content stops the tracker or the planner for more
than one cycle (issue 13, item 6): a property test over generated
NodeDetections (tests/message_strategies.py; any node id, any capture stamp
from epoch zero to far in the future, positions anywhere or on the map with
arbitrary covariances) and generated RobotStates, injected into the central
layer's perception loop and planner while two people walk past.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from central_layer.node import _planner
from central_layer.perception_node import PerceptionLoop
from schemas.config import load_site
from schemas.messages import Header, NodeDetections, RobotState
from tests.conftest import REPO
from tests.message_strategies import INT64, messages
from tests.test_cl_node import _detections

SITE = load_site(REPO / "deploy" / "site.toml")
NS = 1_000_000_000
T0 = 1_700_000_000.0
DT = 0.1
WARM, AFTER = 15, 6  # cycles before and after the injected message


def _people(t: float) -> np.ndarray:
    """Two people walking along corridor A at 1 m/s, (2, 2)."""
    return np.array([[3.0 + 1.0 * (t - T0), 0.8], [9.0 - 1.0 * (t - T0), -0.8]])


def _feed(loop: PerceptionLoop, k: int) -> float:
    t = T0 + DT * k
    for node in ("isn1", "isn2"):
        loop.on_detections(_detections(node, t, _people(t)), t + 0.04)
    return t + 0.05


STAMP_OFFSETS = st.one_of(
    st.sampled_from([-T0, -600.0, -5.0, -1.2, -0.9, -0.3, 0.0, 0.05, 0.4, 0.69, 0.71, 2.0, 5.0, 600.0, 1e9]),
    st.floats(-3.0, 3.0),
)


@st.composite
def injected_detections(draw) -> NodeDetections:
    msg = draw(messages(NodeDetections))
    node = draw(st.sampled_from(["isn1", "isn2", msg.node_id]))
    t_inject = T0 + DT * WARM
    stamp = draw(st.one_of(STAMP_OFFSETS.map(lambda o: max(0, int((t_inject + o) * NS))), INT64))
    update = {"node_id": node, "header": Header(source=node, capture_ns=stamp)}
    if draw(st.booleans()) and msg.pose.shape[0]:
        # believable positions (on the map, near the walking people), everything else as generated
        P = msg.pose.shape[0]
        xy = draw(st.lists(st.tuples(st.floats(0.5, 15.5), st.floats(-1.6, 1.6)), min_size=P, max_size=P))
        pose = np.array(msg.pose)
        pose[:, :2] = np.array(xy)
        joints = np.array(msg.joints)
        joints[..., :2] = pose[:, None, :2]
        views = np.array(msg.view_mean)
        if views.shape[0]:
            vp = np.clip(msg.view_index[:, 0], 0, P - 1)
            views[..., :2] = pose[vp][:, None, :2]
        lidar = np.array(msg.lidar_mean)
        lidar[..., :2] = pose[:, None, :2]
        update.update(pose=pose, joints=joints, view_mean=views, lidar_mean=lidar,
                      robot_pose=np.zeros_like(msg.robot_pose) + [5.0, 0.0, 0.0])
    return msg.model_copy(update=update)


def _tracked(loop: PerceptionLoop, t: float) -> np.ndarray:
    humans = loop.humans(loop.cl.tracks_at(t))
    assert np.all(np.isfinite(humans))
    return humans


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(msg=injected_detections())
def test_one_message_stops_the_tracker_for_at_most_one_cycle(msg: NodeDetections) -> None:
    loop = PerceptionLoop(SITE)
    for k in range(WARM):
        loop.tick(_feed(loop, k))
    assert len(_tracked(loop, T0 + DT * WARM)) == 2
    # the injected message arrives with the frames of cycle WARM
    loop.on_detections(msg, T0 + DT * WARM + 0.04)
    failed = []
    for k in range(WARM, WARM + AFTER):
        now = _feed(loop, k)
        try:
            loop.tick(now)
            humans = _tracked(loop, now)
        except Exception as exc:  # noqa: BLE001 - counted, like the CL loop does
            failed.append((k, repr(exc)))
    assert all(k == WARM for k, _ in failed), failed  # at most the injection cycle
    # both real people are still tracked where they are
    truth = _people(now - 0.05)
    d = np.linalg.norm(humans[:, None, :2] - truth[None], axis=-1)
    assert humans.shape[0] >= 2 and np.all(d.min(0) < 0.5), (humans, truth)


@st.composite
def injected_states(draw) -> RobotState:
    msg = draw(messages(RobotState))
    stamp = draw(st.one_of(STAMP_OFFSETS.map(lambda o: max(0, int((T0 + 2.0 + o) * NS))), INT64))
    return msg.model_copy(update={"robot_id": "bed1", "stamp_ns": stamp})


def _state(t: float, x: float) -> RobotState:
    return RobotState(header=Header(capture_ns=int(t * NS)), robot_id="bed1", stamp_ns=int(t * NS),
                      pose=np.array([x, 0.0, 0.0]), velocity=np.array([0.5, 0.0, 0.0]), wheel_speed=np.full(2, 0.5),
                      steering=np.zeros(2), commanded=np.array([0.5, 0.5, 0.0, 0.0]), mode="running")


PLANNER = _planner(SITE)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(forged=injected_states())
def test_one_robot_state_stops_the_planner_for_at_most_one_cycle(forged: RobotState) -> None:
    """The CL believes a RobotState only through its screen; the planner is
    stepped on the believed state. After one injected state of any content the
    next plans are made from the real bed's pose."""
    from central_layer.delay_compensation import robot_pose_at

    loop = PerceptionLoop(SITE)
    believed = None
    plans = []
    for k in range(8):
        t = T0 + 1.6 + 0.1 * k
        for msg in ([forged] if k == 4 else []) + [_state(t, 1.5 + 0.05 * k)]:
            if loop.on_robot_state(msg, t + 0.01):
                believed = msg
        pose = robot_pose_at(believed, int((t + 0.02) * NS), SITE.robot)
        plans.append(pose)
        if k >= 5:  # after the injection: the real bed's pose, and a plan from it
            assert abs(pose[0] - (1.5 + 0.05 * k)) < 0.1 and abs(pose[1]) < 0.1, (pose, forged.pose)
    res = PLANNER.step(T0 + 2.5, plans[-1], np.array([0.5, 0.5, 0.0, 0.0]), np.zeros((0, 5)))
    assert np.all(np.isfinite(res.u0))
