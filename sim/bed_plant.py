"""The bed's plant: the kinematic model (paper eqs. 8-11) driven through
first-order actuator lags, with actuator and odometry noise.

    u_act' = (u_cmd - u_act) / tau    (per actuator; speeds and steering have their own tau)
    x' = f(x, u_act)                  (``schemas.kinematics.derivatives``)
Commands are clipped to the robot's absolute bounds (the bridge enforces rate limits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import kinematics as kin
from schemas.config.planning import RobotConfig


@dataclass
class PlantState:
    """pose ``(3,)`` [X, Y, psi], velocity ``(3,)`` [vx, vy, psi_dot] (world), wheel_speed ``(2,)``
    [v_f, v_r], steering ``(2,)`` [d_f, d_r], t [s]."""

    t: float
    pose: np.ndarray
    velocity: np.ndarray
    wheel_speed: np.ndarray
    steering: np.ndarray


class BedPlant:
    """Simulated bed. ``step(u_cmd (4,), dt) -> PlantState``."""

    def __init__(self, robot: RobotConfig, seed: int = 0, pose=(0.0, 0.0, 0.0), *, tau_speed: float = 0.1,
                 tau_steer: float = 0.15, speed_noise: float = 0.005, steer_noise: float = 0.002,
                 pose_noise: float = 0.002, max_substep: float = 0.01):
        if tau_speed <= 0 or tau_steer <= 0 or max_substep <= 0:
            raise ValueError("BedPlant time constants and max_substep must be > 0")
        if min(speed_noise, steer_noise, pose_noise) < 0:
            raise ValueError("BedPlant noise levels must be >= 0")
        self.robot = robot
        self.rng = np.random.default_rng(seed)
        self.pose = np.array(pose, dtype=float).reshape(3)
        self.u = np.zeros(4)
        self.t = 0.0
        self.tau = np.array([tau_speed, tau_speed, tau_steer, tau_steer])
        self.noise = np.array([speed_noise, speed_noise, steer_noise, steer_noise])
        self.pose_noise = pose_noise
        self.max_substep = max_substep
        self.u_max = np.array([robot.v_max, robot.v_max, robot.steer_max, robot.steer_max])

    def step(self, u_cmd, dt: float) -> PlantState:
        """Advance by ``dt`` [s] under the command ``u_cmd (4,)`` (held over dt)."""
        u_cmd = np.asarray(u_cmd, dtype=float)
        if u_cmd.shape != (4,) or not np.isfinite(u_cmd).all():
            raise ValueError(f"u_cmd must be a finite (4,) [v_f, v_r, d_f, d_r], got {u_cmd!r}")
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"dt must be > 0, got {dt}")
        u_cmd = np.clip(u_cmd, -self.u_max, self.u_max)
        n = max(int(np.ceil(dt / self.max_substep)), 1)
        h = dt / n
        a = 1.0 - np.exp(-h / self.tau)
        for _ in range(n):
            self.u = self.u + a * (u_cmd - self.u)
            # midpoint (RK2) integration of the kinematics
            k1 = kin.derivatives(self.pose, self.u, self.robot.l_f, self.robot.l_r)
            k2 = kin.derivatives(self.pose + 0.5 * h * k1, self.u, self.robot.l_f, self.robot.l_r)
            self.pose = self.pose + h * k2
        if self.pose_noise > 0:
            self.pose[:2] += self.rng.normal(0.0, self.pose_noise * np.sqrt(dt), 2)
        self.pose[2] = float(np.pi - (np.pi - self.pose[2]) % (2 * np.pi))
        self.t += dt
        return self.state()

    def state(self) -> PlantState:
        """Current state with measurement noise on wheel speeds and steering."""
        meas = np.clip(self.u + self.rng.normal(0.0, 1.0, 4) * self.noise, -self.u_max, self.u_max)
        vel = kin.derivatives(self.pose, self.u, self.robot.l_f, self.robot.l_r)
        return PlantState(t=self.t, pose=self.pose.copy(), velocity=vel, wheel_speed=meas[:2].copy(),
                          steering=meas[2:].copy())
