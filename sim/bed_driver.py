"""The simulated actuator driver of the bridge: the bed plant (`sim.bed_plant.BedPlant`).

The bridge process owns the plant: the world process learns the bed's pose
from the bridge's RobotState, exactly as it would from a real bed, so the
same bridge code runs in simulation and on hardware. Plugged into
`app_layer.node` by the `sapcope bridge` command when the site says
`bridge.driver = "sim"` (`sim_driver`); the bridge itself never imports the
simulator. The plant starts where the site's scenario puts the robot.
"""

from __future__ import annotations

import numpy as np

from app_layer.drivers.base import Feedback
from sim.bed_plant import BedPlant
from sim.scenarios import scenario


class SimPlantDriver:
    """`Driver` over a BedPlant: `apply(u, dt)` integrates the plant for `dt`."""

    def __init__(self, plant) -> None:
        self._plant = plant
        self._estop = False
        self._state = plant.state()

    @classmethod
    def from_config(cls, robot, seed: int = 0, start_pose=(0.0, 0.0, 0.0)) -> "SimPlantDriver":
        if robot is None:
            raise ValueError("the sim driver needs the site's robot section (RobotConfig)")
        return cls(BedPlant(robot, seed=seed, pose=np.asarray(start_pose, dtype=float)))

    @property
    def plant(self):
        return self._plant

    def apply(self, u: np.ndarray, dt: float) -> Feedback:
        u = np.zeros(4) if self._estop else np.asarray(u, dtype=float)
        if dt > 0:
            self._state = self._plant.step(u, dt)
        return self.feedback()

    def feedback(self) -> Feedback:
        st = self._state  # sim.bed_plant.PlantState
        return Feedback(
            pose=np.asarray(st.pose, dtype=float).copy(),
            velocity=np.asarray(st.velocity, dtype=float).copy(),
            wheel_speed=np.asarray(st.wheel_speed, dtype=float).copy(),
            steering=np.asarray(st.steering, dtype=float).copy(),
            estop=self._estop,
            faults=[],
        )

    def estop(self) -> None:
        self._estop = True

    def reset_estop(self) -> None:
        self._estop = False

    def close(self) -> None:
        pass


def start_pose(site) -> np.ndarray:
    """The simulated bed starts where the site's scenario puts the robot: (3,) [X, Y, psi]."""
    sc = scenario(site.sim.scenario, seed=site.sim.seed)
    return np.asarray(sc.robot_start, dtype=float)


def sim_driver(site, bridge) -> SimPlantDriver:
    """The driver factory the `sapcope bridge` command plugs into `app_layer.node.main`."""
    return SimPlantDriver.from_config(site.robot, seed=bridge.plant_seed, start_pose=start_pose(site))
