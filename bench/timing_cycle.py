"""`sapcope bench timing` rows for the whole cycle: component "whole_cycle", cases 2p, 4p, 6p.

The paper's per-cycle compute time: perception of one node frame, then the central
layer's fusion and tracking, then one planner step, the same code the processes run:

    cycle = EdgePipeline.process (isn1: two cameras + LiDAR, pose MLE, yaw filter)
          + Tracker.ingest + Tracker.step + Tracker.tracks_at (association, multi-view MLE, EKF/IMM)
          + Planner.step (route, CVTR prediction, proposed MPC)

People: `n` walkers in corridor A, in isn1's view, walking at and past the bed, which
starts at the hallway's start and follows the deployed route (`deploy/site.toml`,
`central.route`, `central.planner_method`); the bed is moved by the plan's first
input (kinematic model, no lag) so the planner meets the people as it would. The
simulated detector and the LiDAR simulation are run before the clock starts (they
stand in for the camera and the keypoint network, which the paper's figure also
excludes: its detector runs on the node's accelerator). Frames at 10 Hz; the first
`WARM` cycles (track confirmation, OSQP set-up) are not timed.

Rows: {"component": "whole_cycle", "case": "<n>p", "ms_p50", "ms_p99", "reference":
"perception|fusion_tracking|planner p50", "reference_ms_p50": None, "perception_ms_p50",
"fusion_tracking_ms_p50", "planner_ms_p50", "humans_p50"} (the parts' medians do not add up to
the whole's median exactly).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from central_layer.frames import NodeFrame
from central_layer.planning.planner import Planner
from central_layer.tracker import Tracker, fusion_params
from edge_node.pipeline import EdgePipeline
from schemas import kinematics
from schemas.config import load_site
from schemas.geometry import hallway_rects
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar
from sim.walkers import Walkers

SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"
CASES = (2, 4, 6)
WARM = 10
DT = 0.1


def measure(n_people: int, cycles: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Times (ms) of `cycles` whole cycles with `n_people` walkers: keys whole, perception,
    fusion_tracking, planner, and humans (the confirmed people handed to the planner)."""
    site = load_site(SITE)
    node = site.node("isn1")
    rects = hallway_rects(site.hallway)
    rng = np.random.default_rng(seed)
    w = Walkers(n_people, seed=seed)
    w.s = rng.uniform(3.0, 10.0, n_people)  # corridor A, ahead of the bed, in isn1's view
    w.step(DT)
    dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
    lidar = SimLidar(node.lidar, rects, rng) if node.lidar is not None else None
    pipe = EdgePipeline(node, site.perception, rects)
    tracker = Tracker(site.tracker, fusion_params(site.tracker, site.perception.mle))
    planner = Planner(site.robot, site.mpc, site.ps_field, site.baselines, site.hallway,
                      method=site.central.planner_method)
    route = np.asarray(site.central.route, dtype=float)
    planner.set_route(route)
    pose = np.array([route[0, 0], route[0, 1], float(np.arctan2(*(route[1] - route[0])[::-1]))])
    u = np.zeros(4)
    out = {k: [] for k in ("whole", "perception", "fusion_tracking", "planner", "humans")}
    for k in range(WARM + cycles):
        t = k * DT
        st = w.step(DT)
        frame = SimFrame(w.joints(st), np.arange(n_people, dtype=np.int64), w.body.stature,
                         robot_pose=pose.copy(), robot_size=np.array([site.robot.length_m, site.robot.width_m]))
        d2 = [d.detect(frame, t) for d in dets]
        scan = lidar.scan(frame, t) if lidar is not None else None
        t0 = time.perf_counter()
        ef = pipe.process(d2, scan)
        t1 = time.perf_counter()
        tracker.ingest(NodeFrame.from_fields(ef, t, t))
        tracker.step(t)
        ts = tracker.tracks_at(t)
        humans = ts.state[ts.confirmed & (ts.track_class == 0)]
        t2 = time.perf_counter()
        res = planner.step(t, pose, u, humans)
        t3 = time.perf_counter()
        u = res.u0
        pose = kinematics.step(pose, u, site.robot.l_f, site.robot.l_r, DT)
        if res.done:  # start the route again so every cycle plans
            planner.set_route(route)
            pose = np.array([route[0, 0], route[0, 1], float(np.arctan2(*(route[1] - route[0])[::-1]))])
            u = np.zeros(4)
        if k >= WARM:
            out["whole"].append(1e3 * (t3 - t0))
            out["perception"].append(1e3 * (t1 - t0))
            out["fusion_tracking"].append(1e3 * (t2 - t1))
            out["planner"].append(1e3 * (t3 - t2))
            out["humans"].append(float(humans.shape[0]))
    return {k: np.array(v) for k, v in out.items()}


def rows(quick: bool = False) -> list[dict]:
    cycles = 20 if quick else 150
    out = []
    for n in CASES:
        m = measure(n, cycles)
        out.append({"component": "whole_cycle", "case": f"{n}p", "ms_p50": float(np.percentile(m["whole"], 50)),
                    "ms_p99": float(np.percentile(m["whole"], 99)),
                    "reference": "perception|fusion_tracking|planner p50", "reference_ms_p50": None,
                    "perception_ms_p50": float(np.percentile(m["perception"], 50)),
                    "fusion_tracking_ms_p50": float(np.percentile(m["fusion_tracking"], 50)),
                    "planner_ms_p50": float(np.percentile(m["planner"], 50)),
                    "humans_p50": float(np.percentile(m["humans"], 50))})
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(rows(quick=False), indent=2))
