"""Synthetic pose-MLE instances (people seen by ceiling cameras through back-projection) shared by
tests/test_edge_mle.py and tests/test_kernel_specs.py."""

import numpy as np

from edge_node.backproject import backproject_gaussians, project
from edge_node.pose import mle
from edge_node.pose.anthropometry import bone_lengths_from_stature, bone_sigma, joint_height_prior, stride_templates
from schemas.config.sensors import CameraConfig


def camera(rng, yaw_deg):
    return CameraConfig(id="n/c", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0, cy=360.0,
                        position=(0.0, 0.0, 3.0), yaw_deg=yaw_deg, pitch_deg=float(rng.uniform(30, 50)))


def instance(rng, n_views=1, drop=0.1, lidar=False):
    """One person: truth joints, its views' Gaussians and the refine_poses arguments."""
    stature = rng.uniform(1.55, 1.95)
    shape = stride_templates()[rng.integers(3)]
    yaw = rng.uniform(-np.pi, np.pi)
    pos = np.array([rng.uniform(2.0, 6.5), rng.uniform(-1.5, 1.5)])
    c, s = np.cos(yaw), np.sin(yaw)
    body = stature * shape
    truth = np.stack([c * body[:, 0] - s * body[:, 1] + pos[0], s * body[:, 0] + c * body[:, 1] + pos[1], body[:, 2]], -1)
    truth += rng.normal(0, 0.01, truth.shape)
    zm, zs = joint_height_prior(np.array([stature]), 0.04)
    means, covs, valids = [], [], []
    for v in range(n_views):
        cam = camera(rng, np.degrees(np.arctan2(pos[1], pos[0])) + rng.uniform(-15, 15) + 40 * v)
        px, _ = project(truth, cam.H())
        sig = 1.5 + 0.02 * 250
        px = px + rng.normal(0, sig, px.shape)
        m, cv, ok = backproject_gaussians(px, zm[0] + rng.normal(0, zs[0]), np.full(17, sig), zs[0], cam.H())
        ok &= rng.random(17) >= drop
        means.append(m)
        covs.append(cv)
        valids.append(ok)
    vm, vc, vv = np.array(means), np.array(covs), np.array(valids)
    vp = np.zeros(n_views, np.int64)
    lm = lc = lv = None
    if lidar:
        lv = np.zeros((1, 17), bool)
        lv[0, [5, 6, 11, 12]] = True
        lm = (truth + rng.normal(0, 0.04, truth.shape))[None]
        lc = np.broadcast_to(np.diag([0.05**2, 0.2**2, 0.5**2]), (1, 17, 3, 3)).copy()
    bl = bone_lengths_from_stature(np.array([stature]))
    bs = bone_sigma(bl, 0.05, 0.015)
    init = mle.initial_pose(vm, vc, vv, vp, 1, lm, lc, lv, stature=np.array([stature]))
    args = dict(view_mean=vm, view_cov=vc, view_valid=vv, view_person=vp, n_persons=1, lidar_mean=lm,
                lidar_cov=lc, lidar_valid=lv, bone_lengths=bl, bone_sigma=bs, init=init)
    return truth, args


def projection_cases(rng):
    """refine_poses arguments of 1-3 people, some stopped early from a compressed start (their exact
    Hessian at the result is not positive definite: the covariance takes the guarded one)."""
    cases = []
    for k in range(10):
        insts = [instance(rng, n_views=1 + (k + i) % 2, drop=0.1 + 0.25 * ((k + i) % 3), lidar=(k + i) % 2 == 0)[1]
                 for i in range(1 + k % 3)]
        cat = {a: np.concatenate([s[a] for s in insts]) for a in ("view_mean", "view_cov", "view_valid",
                                                                  "bone_lengths", "bone_sigma", "init")}
        p = len(insts)
        kw = dict(max_iter=50)
        if k % 2:  # compressed start, one step
            c = cat["init"].mean(axis=1, keepdims=True)
            cat["init"] = c + 0.3 * (cat["init"] - c) + rng.normal(0, 0.05, cat["init"].shape)
            kw = dict(max_iter=1)
        vp = np.concatenate([np.full(s["view_mean"].shape[0], i) for i, s in enumerate(insts)])
        args = dict(view_mean=cat["view_mean"], view_cov=cat["view_cov"], view_valid=cat["view_valid"],
                    view_person=vp, n_persons=p, lidar_mean=None, lidar_cov=None, lidar_valid=None,
                    bone_lengths=cat["bone_lengths"], bone_sigma=cat["bone_sigma"], init=cat["init"], **kw)
        G = rng.normal(size=(p, 1 + k % 4, 51))
        cases.append((args, G))
    return cases
