"""Wedge recovery: a bed stuck with a corner at a wall backs out and reaches the goal (real OSQP)."""

from __future__ import annotations

import numpy as np

from central_layer.planning.planner import Planner
from central_layer.planning.recovery import WedgeRecovery, wedged
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RecoveryConfig, RobotConfig
from schemas.config.world import HallwayConfig
from sim.bed_plant import BedPlant
from sim.hallway import hallway_geometry

ROUTE = np.array([[1.5, 0.0], [14.25, 0.0], [14.25, 8.5]])
# Where the delayed live loop left the bed (issue #6): front-right corner at the end wall of the L,
# rear-right corner near the side wall, heading 20 deg into the end wall.
WEDGE = np.array([14.55, -0.77, np.radians(20.0)])


def _drive(recovery: bool, t_max: float = 60.0):
    robot = RobotConfig()
    mpc = MPCConfig(recovery=RecoveryConfig(enabled=recovery))
    p = Planner(robot, mpc, PSFieldConfig(), BaselinesConfig(), HallwayConfig())
    p.set_route(ROUTE)
    p.s = float(p.route.s[np.argmin(np.linalg.norm(p.route.xy - WEDGE[:2], axis=1))])
    plant = BedPlant(robot, seed=1, pose=WEDGE)
    u = np.array([0.0, 0.0, 0.2, -0.2])
    plant.u = u.copy()
    geom = hallway_geometry()
    statuses, inside = [], True
    for k in range(int(t_max / mpc.t_s)):
        res = p.step(k * mpc.t_s, plant.pose.copy(), u, np.zeros((0, 5)))
        statuses.append(res.status)
        if res.done:
            return True, statuses, inside, plant.pose
        u = res.u0
        for _ in range(5):
            plant.step(u, 0.02)
        inside = inside and geom.footprint_inside(plant.pose, robot.length_m, robot.width_m)
    return False, statuses, inside, plant.pose


def test_wedged_bed_backs_out_and_reaches_the_goal():
    stuck, _, _, pose = _drive(recovery=False, t_max=30.0)
    assert not stuck and np.hypot(*(pose[:2] - WEDGE[:2])) < 0.5     # without recovery: still there
    done, statuses, inside, pose = _drive(recovery=True)
    assert done and inside
    assert np.hypot(*(pose[:2] - ROUTE[-1])) <= MPCConfig().goal_tolerance_m
    assert any(s.startswith("recovery:") for s in statuses)
    assert all(s.split(":")[-1] == "solved" for s in statuses[:-1]) and statuses[-1] == "done"


def test_wedge_geometry_heading_into_a_near_wall_only():
    geom = hallway_geometry()
    assert wedged(geom, WEDGE, 2.6, 1.0, 0.15)
    assert wedged(geom, np.array([3.82, -0.85, np.radians(-17.0)]), 2.6, 1.0, 0.15)   # side wall, heading into it
    assert not wedged(geom, np.array([4.3, -1.2, 0.0]), 2.6, 1.0, 0.15)               # beside the wall, parallel
    assert not wedged(geom, np.array([6.0, 0.0, 0.0]), 2.6, 1.0, 0.15)                # mid corridor


def test_detector_needs_a_stall_and_a_wedge_then_resumes():
    cfg = RecoveryConfig(stuck_time_s=2.0, backoff_m=0.8, timeout_s=10.0)
    r = WedgeRecovery(cfg)
    assert not r.update(0.0, 5.0, True)
    assert r.stalled_for(1.0) < 2.0 and not r.update(1.0, 5.05, True)
    assert r.stalled_for(2.1) >= 2.0 and not r.update(2.1, 5.05, False)      # stalled but not wedged (e.g. yielding)
    assert r.update(2.2, 5.05, True)                               # stalled and wedged: back out
    ref, v, steer = r.horizon(_route(), 5.05, 20, 0.1)
    assert (v < 0).all() and np.allclose(steer, 0.0)
    assert np.isclose(ref[-1, 0], _route().at(5.05 - 0.5)[0][0])   # pulled back at speed 0.25 m/s over 2 s
    assert r.update(3.0, 4.6, False)
    assert not r.update(4.0, 5.05 - 0.8 + 0.1, False)             # back by backoff_m: resume
    assert r.speed_cap(5.0) == cfg.speed and r.speed_cap(5.5) is None   # creep past the wedge, then cruise
    # stuck again at the same place: the last recovery did not get past it, back off twice as far
    assert not r.update(5.0, 5.1, True) and r.update(8.1, 5.1, True)
    assert np.isclose(r.state.s_target, 5.1 - 2 * 0.8)


def _route():
    p = Planner(RobotConfig(), MPCConfig(), PSFieldConfig(), BaselinesConfig(), HallwayConfig())
    p.set_route(ROUTE)
    return p.route
