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
        robot_velocity ``(2,)`` world CG velocity (for the elliptical robot potential; 0 if None)."""
        p = self.p
        act = self.active
        idx = np.flatnonzero(act)
        if len(idx):
            pos, vel = self.pos[idx], self.vel[idx]
            tgt = self._targets()[idx]
            e = tgt - pos
            e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9)
            f = (self.speed0[idx, None] * e - vel) / p.tau
            if len(idx) > 1:
                r = pos[:, None, :] - pos[None, :, :]                       # (n,n,2) alpha - beta
                y = (vel * p.step_time)[None, :, :]
                fab = elliptic_repulsion(r, np.broadcast_to(y, r.shape), p.v0, p.sigma)
                w = view_weight(np.broadcast_to(e[:, None, :], r.shape), -r, p.half_fov, p.out_of_view)
                mask = 1.0 - np.eye(len(idx))
                f += np.sum((w * mask)[..., None] * fab, 1)
            dist, _ = self.hallway.wall_distance(pos)
            f += wall_repulsion(np.maximum(dist - p.radius, 0.0), self.hallway.normals, p.u0_wall, p.r_wall)
            if robot_pose is not None:
                closest, sd = rect_point_closest(np.asarray(robot_pose, float), robot_size[0], robot_size[1], pos)
                r = pos - closest
                nr = np.linalg.norm(r, axis=1, keepdims=True)
                # inside the rectangle: push away from the centre instead
                r = np.where(sd[:, None] <= 0, pos - np.asarray(robot_pose, float)[:2], r)
                nr = np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-6)
                gap = np.maximum(sd - p.radius, 0.02)[:, None]
                r_eff = r / nr * gap
                rv = np.zeros(2) if robot_velocity is None else np.asarray(robot_velocity, float)
                fr = elliptic_repulsion(r_eff, np.broadcast_to(rv * p.step_time, r_eff.shape), p.v0_robot, p.sigma_robot)
                w = view_weight(e, -r, p.half_fov, p.out_of_view)
                # People walk around a bed that blocks their way: a tangential share of the push,
                # turned towards their goal (or, head-on, towards the side of the bed they are on).
                rd = r / nr
                n = np.stack([-rd[:, 1], rd[:, 0]], 1)
                # Pass on the side of the bed's long axis the person is on (head-on: on the person's
                # right), unless there is no room between that side and the wall.
                rp = np.asarray(robot_pose, float)
                lat = np.array([-np.sin(rp[2]), np.cos(rp[2])])
                by = (pos - rp[:2]) @ lat
                right = np.sign(e[:, 1] * lat[0] - e[:, 0] * lat[1] + 1e-9)   # side of the person's right hand
                pref = np.where(np.abs(by) > 0.15, np.sign(by), right)
                reach = 0.5 * robot_size[1] + p.radius + 0.2
                def pass_point(sg):
                    return rp[:2] + (sg * reach)[:, None] * lat[None, :]
                room_pref = self.hallway.inside(pass_point(pref), p.radius)
                room_other = self.hallway.inside(pass_point(-pref), p.radius)
                pref = np.where(~room_pref & room_other, -pref, pref)
                # Tangential direction: beside the bed's long side (|b_x| < length / 2), along it towards
                # the goal when that is clear (|n . e| > 0.2; else a person beside a standing bed whose goal
                # lies behind it stands still); otherwise towards the chosen pass point.
                ne = np.sum(n * e, 1)
                bx = (pos - rp[:2]) @ np.array([np.cos(rp[2]), np.sin(rp[2])])
                along = (np.abs(bx) < 0.5 * robot_size[0]) & (np.abs(ne) > 0.2)
                side = np.where(along, np.sign(ne), np.sign(np.sum(n * (pass_point(pref) - pos), 1) + 1e-9))
                block = np.maximum(-np.sum(rd * e, 1), 0.0)
                ft = p.sidestep * np.linalg.norm(fr, axis=1) * block * side
                f += w[:, None] * (fr + ft[:, None] * n)
            if p.fluctuation > 0:
                f += self.rng.normal(0.0, p.fluctuation, f.shape)
            vel = vel + dt * f
            vmax = p.speed_factor * self.speed0[idx, None]
            sp = np.linalg.norm(vel, axis=1, keepdims=True)
            vel = np.where(sp > vmax, vel * vmax / np.maximum(sp, 1e-9), vel)
            pos = pos + dt * vel
            self.pos[idx], self.vel[idx] = pos, vel
            sp = np.linalg.norm(vel, axis=1)
            want = np.arctan2(vel[:, 1], vel[:, 0])
            a = min(1.0, dt / p.heading_tau)
            dh = np.where(sp > 0.1, a * wrap_angle(want - self.heading[idx]), 0.0)
            self.heading[idx] = wrap_angle(self.heading[idx] + dh)
            self.omega[idx] = dh / dt
            # waypoint progress
            for j in idx:
                route = self.routes[j]
                d = np.linalg.norm(route[min(self.wp[j], len(route) - 1)] - self.pos[j])
                last = self.wp[j] >= len(route) - 1
                slow = np.linalg.norm(self.vel[j]) < 0.2
                if last and (d < p.goal_tol or (d < 2.0 * p.goal_tol and slow)):
                    self.finished[j] = True
                    self.vel[j] = 0.0
                elif not last and d < p.waypoint_tol:
                    self.wp[j] += 1
        self.vel[~act] = 0.0
        self.t += dt

    def observe(self):
        """Present people: (ids ``(H,)``, states ``(H, 5)`` [x, y, yaw, v, omega])."""
        act = self.active
        sp = np.linalg.norm(self.vel[act], axis=1)
        st = np.column_stack([self.pos[act], self.heading[act], sp, self.omega[act]])
        return self.ids[act].copy(), st
