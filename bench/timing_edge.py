"""Edge-node timings for `sapcope bench timing` (rows(quick) -> list of dict).

- `pose_mle` `1p`: `refine_poses` for one person (setup + damped Newton), problems taken
  from simulated frames of isn1 (ten people walking in corridor A, the reference
  detector noise, LiDAR constraints on); reference: scipy.optimize.least_squares
  (method 'lm', analytic Jacobian, default tolerances) on the same eq.-7 problem from
  the same start, in the same run.
- `pose_mle` `10p`: one call for the ten people of a frame (batched); reference: ten
  least_squares calls.
- `edge_frame` `10p`: `EdgePipeline.process` of isn1 (two cameras + LiDAR scan, ten
  people; detections and scan precomputed, so the detector is excluded).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from edge_node.pipeline import EdgePipeline
from edge_node.pose import mle
from schemas.config import load_site
from schemas.geometry import hallway_rects
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar
from sim.walkers import Walkers

SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"


def simulated_frames(n_frames: int, seed: int = 0):
    """(pipeline, [(detections, scan)], captured refine_poses kwargs per frame)."""
    site = load_site(SITE)
    node = site.node("isn1")
    rects = hallway_rects(site.hallway)
    rng = np.random.default_rng(seed)
    w = Walkers(10, seed=seed)
    w.s = rng.uniform(0.6, 11.0, 10)  # everyone in corridor A, in isn1's view
    w.step(0.1)
    dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
    lidar = SimLidar(node.lidar, rects, rng)
    pipe = EdgePipeline(node, site.perception, rects)
    inputs, problems = [], []
    orig = mle.refine_poses

    def spy(*args, **kw):
        names = ("view_mean", "view_cov", "view_valid", "view_person", "n_persons", "lidar_mean", "lidar_cov",
                 "lidar_valid", "bone_lengths", "bone_sigma", "init")
        problems.append(dict(zip(names, args), **kw))
        return orig(*args, **kw)

    import edge_node.pipeline as pl

    pl.refine_poses = spy
    try:
        for k in range(n_frames):
            st = w.step(0.1)
            j = w.joints(st)
            frame = SimFrame(j, np.arange(10), w.body.stature)
            d2 = [d.detect(frame, 0.1 * k) for d in dets]
            scan = lidar.scan(frame, 0.1 * k)
            inputs.append((d2, scan))
            pipe.process(d2, scan)
    finally:
        pl.refine_poses = orig
    return pipe, inputs, problems


def _single(prob: dict, p: int) -> dict:
    s = prob["view_person"] == p
    out = dict(view_mean=prob["view_mean"][s], view_cov=prob["view_cov"][s], view_valid=prob["view_valid"][s],
               view_person=np.zeros(int(s.sum()), np.int64), n_persons=1, bone_lengths=prob["bone_lengths"][p : p + 1],
               bone_sigma=prob["bone_sigma"][p : p + 1], init=prob["init"][p : p + 1])
    for k in ("lidar_mean", "lidar_cov", "lidar_valid"):
        out[k] = None if prob[k] is None else prob[k][p : p + 1]
    for k in ("max_iter", "tol", "unobserved_sigma"):
        if k in prob:
            out[k] = prob[k]
    return out


def _time(fn, repeat: int) -> np.ndarray:
    out = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def _scipy_solve(args: dict) -> None:
    from scipy.optimize import least_squares

    fun, jac, x0, _ = mle.least_squares_residuals(args)
    least_squares(fun, x0, jac=jac, method="lm")


def rows(quick: bool = False) -> list[dict]:
    n_frames = 3 if quick else 12
    pipe, inputs, problems = simulated_frames(n_frames)
    singles = [_single(pr, p) for pr in problems for p in range(int(pr["n_persons"]))]
    if quick:
        singles = singles[:10]
    rep = 1 if quick else 3
    t1, r1 = [], []
    for args in singles:
        t1.extend(_time(lambda: mle.refine_poses(**args), rep))
        r1.extend(_time(lambda: _scipy_solve(args), 1))
    t10, r10 = [], []
    for pr in problems:
        if int(pr["n_persons"]) < 8:
            continue
        t10.extend(_time(lambda: mle.refine_poses(**pr), rep))
        parts = [_single(pr, p) for p in range(int(pr["n_persons"]))]
        r10.extend(_time(lambda: [_scipy_solve(a) for a in parts], 1))
    tf = []
    for d2, scan in inputs:
        pipe.reset()
        tf.extend(_time(lambda: pipe.process(d2, scan), rep))
    out = []
    for case, t, r, ref in (("1p", t1, r1, "scipy least_squares lm, analytic jac, same start"),
                            ("10p", t10, r10, "10 x scipy least_squares lm, analytic jac, same start")):
        if not t:
            continue
        out.append({"component": "pose_mle", "case": case, "ms_p50": float(np.percentile(t, 50)),
                    "ms_p99": float(np.percentile(t, 99)), "reference": ref,
                    "reference_ms_p50": float(np.percentile(r, 50))})
    out.append({"component": "edge_frame", "case": "10p", "ms_p50": float(np.percentile(tf, 50)),
                "ms_p99": float(np.percentile(tf, 99)), "reference": "", "reference_ms_p50": None})
    return out


if __name__ == "__main__":
    import json

    for r in rows(quick=False):
        print(json.dumps(r))
