"""Simulated keypoint detector: true joints -> realistic noisy detections.

Reference noise model (issue 3; all values in `SimNoiseConfig`):

1. project the true joints through the camera's calibration (with distortion);
2. a joint is visible if it projects inside the image and no other person's
   body (capsules of `sim.skeleton.body_capsules`) is on the line of sight
   in front of it (self-occlusion is not modelled: detectors guess those);
3. a person is reported if >= `min_visible_joints` joints are visible, the box
   is >= `min_box_height_px` tall, and it is not missed (`miss_rate`, 3 %);
4. each visible joint is dropped with `drop_rate` (8 %);
5. pixel noise N(0, sigma^2) per coordinate, sigma = px_sigma_base (1.5 px)
   + px_sigma_box_frac (2 %) x box height;
   (mismatch studies: Student-t of `px_tail_dof` degrees of freedom instead of the
   Gaussian, and with `outlier_joint_rate` a joint displaced uniformly by up to
   `outlier_box_frac` x box height in x and y; both off by default, and then no
   extra random numbers are drawn);
6. with `lr_swap_rate` (2 %) the whole view is left/right mirrored (joints
   relabelled with FLIP);
7. Poisson(`false_person_rate`) false people per frame: a phantom body of
   random size standing somewhere on the floor in view;
8. the robot (bed) is a box length x width x `robot_height_m`; its projected
   corners (+ noise) give a class-1 box.

Box = keypoint extent padded by `box_pad_frac` of its height (more on top
for the head), clipped to the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_node.detectors.base import PERSON, ROBOT, Detections2D
from edge_node.pose.anthropometry import template_pose
from schemas.config.perception import SimNoiseConfig
from schemas.skeleton import FLIP
from sim.camera import VirtualCamera
from sim.skeleton import body_capsules, segment_distance


@dataclass(frozen=True)
class SimFrame:
    """What the simulated sensors see at one instant.

    joints (P, 17, 3), person_id (P,) int64, stature (P,), robot_pose (3,) [x, y, yaw]
    or None, robot_size (2,) [length, width] or None.
    """

    joints: np.ndarray
    person_id: np.ndarray
    stature: np.ndarray
    robot_pose: np.ndarray | None = None
    robot_size: np.ndarray | None = None


def robot_box_corners(pose: np.ndarray, size: np.ndarray, height: float) -> np.ndarray:
    """8 corners (8, 3) of the robot's box: centre (x, y), yaw, length x width x height."""
    lx, wy = size[0] / 2.0, size[1] / 2.0
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local = np.array([[sx * lx, sy * wy] for sx in (-1, 1) for sy in (-1, 1)])
    xy = local @ np.array([[c, s], [-s, c]]) + pose[:2]
    return np.vstack([np.column_stack([xy, np.zeros(4)]), np.column_stack([xy, np.full(4, height)])])


def occluded_joints(center: np.ndarray, joints: np.ndarray, stature: np.ndarray) -> np.ndarray:
    """(P, 17) bool: the line of sight centre -> joint passes through another person's capsule.

    For joint X of person i and capsule (a, b, r) of person j != i: occluded if
    dist([C, X], [a, b]) < r and the closest point lies in front of X
    (s |X - C| < |X - C| - r).

    The exact test runs only on the (joint, capsule) pairs whose line of sight passes through
    the capsule's bounding sphere (centre c = (a + b) / 2, radius rho = |b - a| / 2 + r): with
    w = c - C, e = (X - C) / |X - C|, proj = w.e, |w|^2 - proj^2 < rho^2 and
    -rho < proj < |X - C| + rho (a conservative cull: the result is the same).
    """
    p = joints.shape[0]
    if p < 2:
        return np.zeros(joints.shape[:2], dtype=bool)
    a, b, r = body_capsules(joints, stature)  # (P, K, 3), (P, K)
    k = a.shape[1]
    x = joints.reshape(-1, 3)  # (P * 17, 3)
    v = x - center
    length = np.linalg.norm(v, axis=1)
    e = v / np.maximum(length, 1e-12)[:, None]
    a, b, r = a.reshape(-1, 3), b.reshape(-1, 3), r.reshape(-1)  # (P * K, ...)
    w = 0.5 * (a + b) - center
    rho = 0.5 * np.linalg.norm(b - a, axis=1) + r
    proj = e @ w.T  # (P * 17, P * K)
    near = (np.sum(w * w, 1)[None, :] - proj * proj < rho**2) & (proj > -rho) & (proj < length[:, None] + rho)
    near &= np.repeat(np.arange(p), 17)[:, None] != np.repeat(np.arange(p), k)[None, :]  # other people only
    ji, ci = np.nonzero(near)
    out = np.zeros(p * 17, dtype=bool)
    if ji.size:
        dist, s, _ = segment_distance(center[None], x[ji], a[ci], b[ci])
        li = length[ji]
        hit = (dist < r[ci]) & (s * li < li - r[ci])
        out[ji[hit]] = True
    return out.reshape(p, 17)


class SimKeypointDetector:
    """The simulated detector of one camera (see module docstring)."""

    def __init__(self, camera: VirtualCamera, noise: SimNoiseConfig, rng: np.random.Generator) -> None:
        self.camera = camera
        self.noise = noise
        self.rng = rng

    def _person_boxes(self, px: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (P, 4) from projected joints (P, 17, 2) valid (P, 17); and unclipped heights (P,)."""
        big = 1e9
        x = np.where(valid, px[..., 0], np.nan)
        y = np.where(valid, px[..., 1], np.nan)
        any_valid = valid.any(axis=1)
        with np.errstate(all="ignore"):
            x0, x1 = np.nanmin(np.where(any_valid[:, None], x, 0), 1), np.nanmax(np.where(any_valid[:, None], x, 0), 1)
            y0, y1 = np.nanmin(np.where(any_valid[:, None], y, 0), 1), np.nanmax(np.where(any_valid[:, None], y, 0), 1)
        h = np.maximum(y1 - y0, 1.0)
        pad = self.noise.box_pad_frac * h
        box = np.stack([x0 - pad, y0 - 1.6 * pad, x1 + pad, y1 + 0.6 * pad], -1)
        box = np.clip(box, 0, [self.camera.width - 1, self.camera.height - 1] * 2)
        h_full = (y1 + 0.6 * pad) - (y0 - 1.6 * pad)
        return np.nan_to_num(box, nan=0.0, posinf=big, neginf=-big), h_full

    def _render_people(self, joints: np.ndarray, stature: np.ndarray, occlusion: bool):
        cam = self.camera
        px, front = cam.project(joints)
        vis = cam.in_image(px, front)
        if occlusion and self.noise.occlusion and joints.shape[0] > 1:
            vis &= ~occluded_joints(cam.center, joints, stature)
        box, h = self._person_boxes(px, front)
        return px, vis, box, h

    def detect(self, frame: SimFrame, stamp: float) -> Detections2D:
        n = self.noise
        rng = self.rng
        cam = self.camera
        joints = np.asarray(frame.joints, dtype=float)
        p = joints.shape[0]
        kp_list, valid_list, box_list, cls_list, tid_list = [], [], [], [], []
        if p:
            px, vis, box, h = self._render_people(joints, np.asarray(frame.stature, dtype=float), True)
            keep = (vis.sum(1) >= n.min_visible_joints) & (h >= n.min_box_height_px)
            keep &= rng.random(p) >= n.miss_rate
            for i in np.flatnonzero(keep):
                v = vis[i] & (rng.random(17) >= n.drop_rate)
                sigma = n.px_sigma_base + n.px_sigma_box_frac * h[i]
                if n.px_tail_dof > 0:  # Student-t: N(0, 1) / sqrt(chi2(dof) / dof), scale sigma
                    k = px[i] + sigma * rng.standard_t(n.px_tail_dof, (17, 2))
                else:
                    k = px[i] + rng.normal(0.0, sigma, (17, 2))
                if n.outlier_joint_rate > 0:  # gross outliers: a joint put on the wrong spot
                    out = rng.random(17) < n.outlier_joint_rate
                    k = k + out[:, None] * rng.uniform(-1.0, 1.0, (17, 2)) * n.outlier_box_frac * h[i]
                if rng.random() < n.lr_swap_rate:
                    k, v = k[list(FLIP)], v[list(FLIP)]
                kp_list.append(np.where(v[:, None], k, 0.0))
                valid_list.append(v)
                box_list.append(box[i])
                cls_list.append(PERSON)
                tid_list.append(int(frame.person_id[i]))
        for _ in range(rng.poisson(n.false_person_rate)):
            fake = self._phantom()
            if fake is not None:
                kp_list.append(fake[0])
                valid_list.append(fake[1])
                box_list.append(fake[2])
                cls_list.append(PERSON)
                tid_list.append(-1)
        if frame.robot_pose is not None and frame.robot_size is not None:
            corners = robot_box_corners(np.asarray(frame.robot_pose), np.asarray(frame.robot_size), n.robot_height_m)
            cpx, cfront = cam.project(corners)
            if cfront.all() and cam.in_image(cpx, cfront).sum() >= 2:
                cpx = cpx + rng.normal(0.0, n.robot_box_sigma_px, cpx.shape)
                b = np.array([cpx[:, 0].min(), cpx[:, 1].min(), cpx[:, 0].max(), cpx[:, 1].max()])
                b = np.clip(b, 0, [cam.width - 1, cam.height - 1] * 2)
                kp_list.append(np.zeros((17, 2)))
                valid_list.append(np.zeros(17, bool))
                box_list.append(b)
                cls_list.append(ROBOT)
                tid_list.append(-2)
        m = len(box_list)
        if m == 0:
            return Detections2D.empty(cam.id, stamp)
        valid = np.array(valid_list, dtype=bool)
        score_kp = np.where(valid, rng.uniform(0.6, 1.0, (m, 17)), 0.0)
        return Detections2D(
            camera_id=cam.id,
            stamp=stamp,
            keypoints_px=np.array(kp_list, dtype=float),
            keypoint_score=score_kp,
            keypoint_valid=valid,
            bbox_px=np.array(box_list, dtype=float),
            score=rng.uniform(0.6, 0.99, m),
            class_id=np.array(cls_list, dtype=np.int64),
            truth_id=np.array(tid_list, dtype=np.int64),
        )

    def _phantom(self):
        """A false person: a body of random size (0.8-2.2 m) on the floor at a random spot in view."""
        cam = self.camera
        rng = self.rng
        u, v = rng.uniform(0.1, 0.9) * cam.width, rng.uniform(0.4, 0.95) * cam.height
        ray = cam.cfg.R_wc() @ np.linalg.solve(cam.K, np.array([u, v, 1.0]))
        if ray[2] >= -1e-3:
            return None
        lam = -cam.center[2] / ray[2]
        ground = cam.center + lam * ray
        body = template_pose(np.array([rng.uniform(0.8, 2.2)]), ground[None, :2], np.array([rng.uniform(-np.pi, np.pi)]))
        px, front = cam.project(body[0])
        vis = cam.in_image(px, front) & (rng.random(17) >= 0.3)
        if vis.sum() < self.noise.min_visible_joints:
            return None
        box, _ = self._person_boxes(px[None], front[None])
        return np.where(vis[:, None], px + rng.normal(0, 3.0, px.shape), 0.0), vis, box[0]
