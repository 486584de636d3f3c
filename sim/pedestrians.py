"""Pedestrians of the simulated hallway: a model of people, a vectorised social force model
(Helbing & Molnar 1995; the force laws in ``schemas.social_force``) with waypoint goals.
(The SFM baseline planner, ``central_layer.planning.sfm``, is a planner built on the same force
laws; neither imports the other.)

Each person walks its waypoints at its desired speed, reacts to the others
(elliptical potential, field-of-view weighting), to the walls, and to the
robot's rectangle (the same elliptical potential from the rectangle's border,
a little stronger and wider than between people: people give a moving bed more room).
People walk around the bed when it blocks their way (a tangential share of its push) and
feel a small random fluctuation force (HM's xi). People enter at their start time and leave
when they reach their last waypoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import HallwayGeometry, rect_point_closest, wrap_angle
from schemas.social_force import elliptic_repulsion, view_weight, wall_repulsion

_NORM_FLOOR = 1e-9           # [m, m/s] floor of a distance or speed we divide by (at the waypoint, standing)
_ROBOT_NORM_FLOOR = 1e-6     # [m] floor of the distance to the bed we divide by (on its border)
_MIN_GAP_M = 0.02            # [m] floor of the body-to-bed gap: a touching or overlapping person feels a finite push
_SIGN_TIE = 1e-9             # breaks sign(0) towards +1 (exactly head-on, exactly on the tangent)
_SIDE_BAND_M = 0.15          # [m] off the bed's long axis by more than this: pass on that side (else on one's right)
_PASS_CLEARANCE_M = 0.2      # [m] the pass point beside the bed: half its width + body radius + this
_ALONG_MIN_COS = 0.2         # |n . e| above which walking along the bed's side leads towards the goal
_TURN_MIN_SPEED = 0.1        # [m/s] below this the facing direction is held (standing people do not spin)
_STANDING_SPEED = 0.2        # [m/s] below this a person counts as standing (for arriving, see goal_tol)
_STAND_GOAL_FACTOR = 2.0     # a standing person within this many goal_tol of the last waypoint has arrived


@dataclass(frozen=True)
class PedestrianParams:
    """Social force parameters of the simulated people (Helbing & Molnar 1995 where published)."""

    tau: float = 0.5             # relaxation time [s]
    v0: float = 2.1              # pedestrian potential [m^2/s^2]
    sigma: float = 0.3           # pedestrian potential range [m]
    step_time: float = 2.0       # elliptical potential step time [s]
    u0_wall: float = 10.0        # wall potential [m^2/s^2]
    r_wall: float = 0.2          # wall range [m]
    half_fov: float = np.radians(100.0)
    out_of_view: float = 0.5
    v0_robot: float = 4.0        # robot potential [m^2/s^2] (not published: a bed is avoided a bit earlier
    sigma_robot: float = 0.5     # robot potential range [m]   than a person, HM: 2.1 and 0.3)
    radius: float = 0.25         # body radius [m]
    speed_factor: float = 1.3    # max speed = factor * desired speed
    waypoint_tol: float = 0.8    # switch to the next waypoint within this distance [m]
    goal_tol: float = 0.5        # leave the scene within this distance of the last waypoint [m]
                                 # (or within twice that when standing: arrived, held off by a wall)
    heading_tau: float = 0.3     # smoothing of the facing direction [s]
    sidestep: float = 1.0        # tangential share of the robot force when it blocks the way (go around)
    fluctuation: float = 0.1     # std of the random fluctuation force [m/s^2] (HM's xi)


class PedestrianSim:
    """Vectorised pedestrians. ``step(dt, robot_pose, robot_size)``; ``observe()`` gives the present ones."""

    def __init__(self, starts, routes, speeds, start_times, hallway: HallwayGeometry,
                 params: PedestrianParams | None = None, seed: int = 0):
        self.p = params or PedestrianParams()
        starts = np.asarray(starts, dtype=float).reshape(-1, 2)
        P = len(starts)
        if len(routes) != P or np.shape(speeds) != (P,) or np.shape(start_times) != (P,):
            raise ValueError("starts, routes, speeds and start_times must describe the same number of people")
        self.routes = [np.asarray(r, dtype=float).reshape(-1, 2) for r in routes]
        if any(len(r) == 0 for r in self.routes):
            raise ValueError("every pedestrian needs at least one waypoint")
        self.hallway = hallway
        self.rng = np.random.default_rng(seed)
        self.ids = np.arange(P, dtype=np.int64)
        self.pos = starts.copy()
        self.speed0 = np.asarray(speeds, dtype=float)
        self.t_start = np.asarray(start_times, dtype=float)
        self.wp = np.zeros(P, dtype=int)
        first = np.stack([r[0] for r in self.routes]) if P else np.zeros((0, 2))
        d = first - self.pos
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        self.vel = np.zeros((P, 2))
        self.omega = np.zeros(P)
        self.finished = np.zeros(P, dtype=bool)
        self.t = 0.0

    @property
    def active(self) -> np.ndarray:
        return (self.t >= self.t_start) & ~self.finished

    def _targets(self) -> np.ndarray:
        return np.stack([r[min(i, len(r) - 1)] for r, i in zip(self.routes, self.wp)]) if len(self.wp) else np.zeros((0, 2))

    def step(self, dt: float, robot_pose=None, robot_size=(2.6, 1.0), robot_velocity=None) -> None:
        """Advance by ``dt`` [s]; robot_pose ``(3,)`` [X, Y, psi] or None, robot_size (length, width),
        robot_velocity ``(2,)`` world CG velocity (for the elliptical robot potential; 0 if None).

        Force on each present person: driving (v0 e - v) / tau, the other people's, the walls', the
        bed's (with the walk-around share), a random fluctuation; then v <- v + dt f (capped at
        speed_factor v0), x <- x + dt v, the facing direction smoothed towards v, waypoints advanced.
        """
        act = self.active
        idx = np.flatnonzero(act)
        if len(idx):
            pos, vel = self.pos[idx], self.vel[idx]
            e = self._targets()[idx] - pos
            e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), _NORM_FLOOR)
            f = (self.speed0[idx, None] * e - vel) / self.p.tau
            if len(idx) > 1:
                f += self._people_force(pos, vel, e)
            dist, _ = self.hallway.wall_distance(pos)
            f += wall_repulsion(np.maximum(dist - self.p.radius, 0.0), self.hallway.normals, self.p.u0_wall,
                                self.p.r_wall)
            if robot_pose is not None:
                f += self._robot_force(pos, e, np.asarray(robot_pose, float), robot_size, robot_velocity)
            if self.p.fluctuation > 0:
                f += self.rng.normal(0.0, self.p.fluctuation, f.shape)
            self._move(idx, pos, vel, f, dt)
            self._advance_waypoints(idx)
        self.vel[~act] = 0.0
        self.t += dt

    def _people_force(self, pos: np.ndarray, vel: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Sum over the others beta of w(e_alpha, r_beta - r_alpha) f_alpha_beta: ``(n, 2)``."""
        p = self.p
        r = pos[:, None, :] - pos[None, :, :]                       # (n,n,2) alpha - beta
        y = (vel * p.step_time)[None, :, :]
        fab = elliptic_repulsion(r, np.broadcast_to(y, r.shape), p.v0, p.sigma)
        w = view_weight(np.broadcast_to(e[:, None, :], r.shape), -r, p.half_fov, p.out_of_view)
        mask = 1.0 - np.eye(len(pos))
        return np.sum((w * mask)[..., None] * fab, 1)

    def _robot_force(self, pos: np.ndarray, e: np.ndarray, rp: np.ndarray, robot_size, robot_velocity) -> np.ndarray:
        """The bed's push on each person ``(n, 2)``: the elliptical potential from its rectangle's border
        plus a tangential share when it blocks the way (people walk around it); rp ``(3,)`` its pose."""
        p = self.p
        closest, sd = rect_point_closest(rp, robot_size[0], robot_size[1], pos)
        r = pos - closest
        # inside the rectangle: push away from the centre instead
        r = np.where(sd[:, None] <= 0, pos - rp[:2], r)
        nr = np.maximum(np.linalg.norm(r, axis=1, keepdims=True), _ROBOT_NORM_FLOOR)
        gap = np.maximum(sd - p.radius, _MIN_GAP_M)[:, None]
        r_eff = r / nr * gap
        rv = np.zeros(2) if robot_velocity is None else np.asarray(robot_velocity, float)
        fr = elliptic_repulsion(r_eff, np.broadcast_to(rv * p.step_time, r_eff.shape), p.v0_robot, p.sigma_robot)
        w = view_weight(e, -r, p.half_fov, p.out_of_view)
        # People walk around a bed that blocks their way: a tangential share of the push,
        # turned towards their goal (or, head-on, towards the side of the bed they are on).
        rd = r / nr
        n = np.stack([-rd[:, 1], rd[:, 0]], 1)
        side = self._pass_side(pos, e, n, rp, robot_size)
        block = np.maximum(-np.sum(rd * e, 1), 0.0)
        ft = p.sidestep * np.linalg.norm(fr, axis=1) * block * side
        return w[:, None] * (fr + ft[:, None] * n)

    def _pass_side(self, pos: np.ndarray, e: np.ndarray, n: np.ndarray, rp: np.ndarray, robot_size) -> np.ndarray:
        """+-1 per person: the sense of the tangent n ``(n, 2)`` in which they walk around the bed."""
        p = self.p
        # Pass on the side of the bed's long axis the person is on (head-on: on the person's
        # right), unless there is no room between that side and the wall.
        lat = np.array([-np.sin(rp[2]), np.cos(rp[2])])
        by = (pos - rp[:2]) @ lat
        right = np.sign(e[:, 1] * lat[0] - e[:, 0] * lat[1] + _SIGN_TIE)   # side of the person's right hand
        pref = np.where(np.abs(by) > _SIDE_BAND_M, np.sign(by), right)
        reach = 0.5 * robot_size[1] + p.radius + _PASS_CLEARANCE_M

        def pass_point(sg):
            return rp[:2] + (sg * reach)[:, None] * lat[None, :]
        room_pref = self.hallway.inside(pass_point(pref), p.radius)
        room_other = self.hallway.inside(pass_point(-pref), p.radius)
        pref = np.where(~room_pref & room_other, -pref, pref)
        # Tangential direction: beside the bed's long side (|b_x| < length / 2), along it towards
        # the goal when that is clear (|n . e| > _ALONG_MIN_COS; else a person beside a standing bed
        # whose goal lies behind it stands still); otherwise towards the chosen pass point.
        ne = np.sum(n * e, 1)
        bx = (pos - rp[:2]) @ np.array([np.cos(rp[2]), np.sin(rp[2])])
        along = (np.abs(bx) < 0.5 * robot_size[0]) & (np.abs(ne) > _ALONG_MIN_COS)
        return np.where(along, np.sign(ne), np.sign(np.sum(n * (pass_point(pref) - pos), 1) + _SIGN_TIE))

    def _move(self, idx: np.ndarray, pos: np.ndarray, vel: np.ndarray, f: np.ndarray, dt: float) -> None:
        """v <- v + dt f capped at speed_factor v0, x <- x + dt v; the facing direction follows v
        (first order, time constant heading_tau) while walking."""
        p = self.p
        vel = vel + dt * f
        vmax = p.speed_factor * self.speed0[idx, None]
        sp = np.linalg.norm(vel, axis=1, keepdims=True)
        vel = np.where(sp > vmax, vel * vmax / np.maximum(sp, _NORM_FLOOR), vel)
        pos = pos + dt * vel
        self.pos[idx], self.vel[idx] = pos, vel
        sp = np.linalg.norm(vel, axis=1)
        want = np.arctan2(vel[:, 1], vel[:, 0])
        a = min(1.0, dt / p.heading_tau)
        dh = np.where(sp > _TURN_MIN_SPEED, a * wrap_angle(want - self.heading[idx]), 0.0)
        self.heading[idx] = wrap_angle(self.heading[idx] + dh)
        self.omega[idx] = dh / dt

    def _advance_waypoints(self, idx: np.ndarray) -> None:
        """Next waypoint within waypoint_tol; leave at the last one (within goal_tol, or standing
        within _STAND_GOAL_FACTOR goal_tol: arrived, held off by a wall)."""
        p = self.p
        for j in idx:
            route = self.routes[j]
            d = np.linalg.norm(route[min(self.wp[j], len(route) - 1)] - self.pos[j])
            last = self.wp[j] >= len(route) - 1
            slow = np.linalg.norm(self.vel[j]) < _STANDING_SPEED
            if last and (d < p.goal_tol or (d < _STAND_GOAL_FACTOR * p.goal_tol and slow)):
                self.finished[j] = True
                self.vel[j] = 0.0
            elif not last and d < p.waypoint_tol:
                self.wp[j] += 1

    def observe(self):
        """Present people: (ids ``(H,)``, states ``(H, 5)`` [x, y, yaw, v, omega])."""
        act = self.active
        sp = np.linalg.norm(self.vel[act], axis=1)
        st = np.column_stack([self.pos[act], self.heading[act], sp, self.omega[act]])
        return self.ids[act].copy(), st
