"""Anthropometric COCO-17 bodies and a walking-gait animation.

`sample_bodies(n, rng)` draws adult bodies: sex 50/50, stature ~ N(1.76, 0.07)
(men) / N(1.63, 0.065) (women) clipped to [1.45, 2.05] m, and per-person
segment factors ~ N(1, 0.035) on the population ratios of
`edge_node.pose.anthropometry` (so no simulated person has exactly the
estimator's proportions).

`pose_joints(position, heading, speed, phase, body)` returns the joints
(P, 17, 3) of people walking: sagittal hip flexion theta_h = s (0.05 + 0.36 sin phi),
knee flexion theta_k = s (0.10 + 0.95 max(0, cos(phi + 0.5))^3) (peak in early
swing), the right leg half a cycle behind (phi + pi), arms swinging against
the legs, pelvis rotation +-4 deg with thorax counter-rotation, a slight
forward lean; s = clip(speed / 1.3, 0, 1.4). The pelvis height follows the
stance leg so that the lower ankle stays at ankle height. `position` is the
pelvis (hip midpoint) on the floor plane, `heading` the walking direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_node.pose.anthropometry import TEMPLATE

REF_SPEED = 1.3  # m/s, speed of the nominal gait amplitudes
STRIDE_AT_REF = 0.80  # stride length (two steps) / stature at REF_SPEED


@dataclass(frozen=True)
class Body:
    """Per-person body shape; every field has shape (P,)."""

    stature: np.ndarray
    shoulder_width: np.ndarray
    hip_width: np.ndarray
    torso: np.ndarray  # vertical hip -> shoulder height
    upper_arm: np.ndarray
    forearm: np.ndarray
    thigh: np.ndarray
    shank: np.ndarray
    ankle_height: np.ndarray
    head: np.ndarray  # scale of the head offsets

    @property
    def n(self) -> int:
        return int(self.stature.shape[0])

    def stride_length(self, speed: np.ndarray) -> np.ndarray:
        """Stride length (m) at a walking speed: grows with sqrt(speed)."""
        v = np.clip(np.asarray(speed, dtype=float), 0.05, 3.0)
        return STRIDE_AT_REF * self.stature * np.sqrt(v / REF_SPEED)

    def select(self, idx: np.ndarray) -> "Body":
        return Body(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})


def bodies_from_stature(stature: np.ndarray, factors: np.ndarray | None = None) -> Body:
    """Bodies with population proportions (factors (P, 9) multiply the segments, default 1)."""
    h = np.asarray(stature, dtype=float).reshape(-1)
    f = np.ones((h.shape[0], 9)) if factors is None else np.asarray(factors, dtype=float)
    t = TEMPLATE
    return Body(
        stature=h,
        shoulder_width=(t[5, 1] - t[6, 1]) * h * f[:, 0],
        hip_width=(t[11, 1] - t[12, 1]) * h * f[:, 1],
        torso=(t[5, 2] - t[11, 2]) * h * f[:, 2],
        upper_arm=(t[5, 2] - t[7, 2]) * h * f[:, 3],
        forearm=(t[7, 2] - t[9, 2]) * h * f[:, 4],
        thigh=(t[11, 2] - t[13, 2]) * h * f[:, 5],
        shank=(t[13, 2] - t[15, 2]) * h * f[:, 6],
        ankle_height=t[15, 2] * h * f[:, 7],
        head=h * f[:, 8],
    )


def sample_bodies(n: int, rng: np.random.Generator) -> Body:
    """Draw n adult bodies (see module docstring)."""
    if n < 0:
        raise ValueError(f"number of bodies must be >= 0, got {n}")
    male = rng.random(n) < 0.5
    stature = np.where(male, rng.normal(1.76, 0.07, n), rng.normal(1.63, 0.065, n))
    stature = np.clip(stature, 1.45, 2.05)
    factors = np.clip(rng.normal(1.0, 0.035, (n, 9)), 0.9, 1.1)
    return bodies_from_stature(stature, factors)


def _rot_z(vec: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors about z by ang (broadcast over the leading axes)."""
    c, s = np.cos(ang), np.sin(ang)
    out = vec.copy()
    out[..., 0] = c * vec[..., 0] - s * vec[..., 1]
    out[..., 1] = s * vec[..., 0] + c * vec[..., 1]
    return out


def pose_joints(
    position: np.ndarray, heading: np.ndarray, speed: np.ndarray, phase: np.ndarray, body: Body,
    bend: np.ndarray | None = None,
) -> np.ndarray:
    """Joints (P, 17, 3) of walking people.

    position (P, 2) pelvis on the floor [m], heading (P,) [rad], speed (P,) [m/s],
    phase (P,) gait phase of the left leg [rad], body with P people; bend (P,) [rad] or None:
    the upper body (head, shoulders, arms) pitched forward about the hip centre by this
    angle (bending over a bed or a trolley), x' = x cos b + z sin b, z' = z cos b - x sin b
    in the body frame (x forward, z up, the hip centre at the origin).
    """
    position = np.asarray(position, dtype=float).reshape(-1, 2)
    p = position.shape[0]
    heading = np.broadcast_to(np.asarray(heading, dtype=float), (p,))
    speed = np.broadcast_to(np.asarray(speed, dtype=float), (p,))
    phase = np.broadcast_to(np.asarray(phase, dtype=float), (p,))
    if body.n != p:
        raise ValueError(f"body has {body.n} people but position has {p}")
    s = np.clip(speed / REF_SPEED, 0.0, 1.4)
    b = body
    j = np.zeros((p, 17, 3))

    # legs in the body frame (x forward, y left, z up), pelvis at z = 0 for now
    def leg(phi: np.ndarray, side: float, hip_idx: int, knee_idx: int, ankle_idx: int) -> np.ndarray:
        th = s * (0.05 + 0.36 * np.sin(phi))
        tk = s * (0.10 + 0.95 * np.maximum(0.0, np.cos(phi + 0.5)) ** 3)
        hip = np.stack([np.zeros(p), side * b.hip_width / 2, np.zeros(p)], -1)
        knee = hip + b.thigh[:, None] * np.stack([np.sin(th), np.zeros(p), -np.cos(th)], -1)
        ankle = knee + b.shank[:, None] * np.stack([np.sin(th - tk), np.zeros(p), -np.cos(th - tk)], -1)
        j[:, hip_idx], j[:, knee_idx], j[:, ankle_idx] = hip, knee, ankle
        return ankle[:, 2]

    zl = leg(phase, 1.0, 11, 13, 15)
    zr = leg(phase + np.pi, -1.0, 12, 14, 16)
    pelvis_z = b.ankle_height - np.minimum(zl, zr)  # stance foot at ankle height
    pelvis_rot = 0.07 * s * np.sin(phase)
    j[:, 11:17] = _rot_z(j[:, 11:17], pelvis_rot[:, None])

    # upper body: thorax counter-rotates, leans forward with speed
    lean = 0.05 * s
    thorax_rot = -0.6 * pelvis_rot
    up = b.torso
    sh_c = np.stack([up * np.sin(lean), np.zeros(p), up * np.cos(lean)], -1)  # shoulder centre
    for side, si, ei, wi, phi in ((1.0, 5, 7, 9, phase), (-1.0, 6, 8, 10, phase + np.pi)):
        sh = sh_c + np.stack([np.zeros(p), side * b.shoulder_width / 2, np.zeros(p)], -1)
        alpha = -s * 0.30 * np.sin(phi) + 0.02
        elb_f = 0.20 + s * 0.15 * (1.0 + np.sin(-phi)) / 2
        lat = side * 0.006 * b.stature
        el = sh + np.stack([b.upper_arm * np.sin(alpha), np.full(p, 0.0) + lat, -b.upper_arm * np.cos(alpha)], -1)
        wr = el + np.stack([b.forearm * np.sin(alpha + elb_f), np.zeros(p), -b.forearm * np.cos(alpha + elb_f)], -1)
        j[:, si], j[:, ei], j[:, wi] = sh, el, wr
    head_off = TEMPLATE[0:5] - np.array([0.0, 0.0, TEMPLATE[5, 2]])  # relative to the shoulder centre (units of H)
    j[:, 0:5] = sh_c[:, None, :] + b.head[:, None, None] * head_off[None] + np.array([0.0, 0.0, 0.0])
    j[:, 0:5, 0] += (b.head * 0.02 * s)[:, None]  # head slightly ahead when walking fast
    j[:, 5:11] = _rot_z(j[:, 5:11], thorax_rot[:, None])
    if bend is not None:
        b_ = np.broadcast_to(np.asarray(bend, dtype=float), (p,))[:, None]
        x_, z_ = j[:, 0:11, 0].copy(), j[:, 0:11, 2].copy()
        j[:, 0:11, 0] = x_ * np.cos(b_) + z_ * np.sin(b_)
        j[:, 0:11, 2] = z_ * np.cos(b_) - x_ * np.sin(b_)

    # pelvis height, lateral sway, then the world transform
    j[..., 2] += (pelvis_z + 0.0)[:, None]
    j[:, :, 1] += (0.012 * s * np.sin(phase))[:, None]
    world = _rot_z(j, heading[:, None])
    world[..., 0] += position[:, None, 0]
    world[..., 1] += position[:, None, 1]
    return world


def advance_phase(phase: np.ndarray, speed: np.ndarray, body: Body, dt: float) -> np.ndarray:
    """Gait phase after dt: dphi/dt = 2 pi v / stride_length(v), wrapped to [0, 2 pi)."""
    return np.mod(phase + 2.0 * np.pi * speed * dt / body.stride_length(speed), 2.0 * np.pi)


# Capsules of one body: (joint a, joint b, radius / stature) with pseudo-joints
# -1 = shoulder centre, -2 = hip centre, -3 = head centre (ears/eyes mean).
_CAPSULES = (
    (-1, -2, 0.075),  # torso
    (5, 6, 0.035),  # shoulder girdle
    (11, 12, 0.05),  # pelvis
    (5, 7, 0.028), (7, 9, 0.024), (6, 8, 0.028), (8, 10, 0.024),  # arms
    (11, 13, 0.042), (13, 15, 0.032), (12, 14, 0.042), (14, 16, 0.032),  # legs
    (-1, -3, 0.03),  # neck
    (-3, -3, 0.058),  # head
)


def body_capsules(joints: np.ndarray, stature: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsule model of bodies for occlusion and LiDAR ray casting.

    joints (P, 17, 3), stature (P,) -> a (P, K, 3), b (P, K, 3), radius (P, K).
    """
    sc = 0.5 * (joints[:, 5] + joints[:, 6])
    hc = 0.5 * (joints[:, 11] + joints[:, 12])
    head = joints[:, 1:5].mean(axis=1)
    ext = np.concatenate([joints, head[:, None], hc[:, None], sc[:, None]], axis=1)  # -1 -> sc, -2 -> hc, -3 -> head
    ia = np.array([c[0] for c in _CAPSULES]) % ext.shape[1]
    ib = np.array([c[1] for c in _CAPSULES]) % ext.shape[1]
    rad = np.array([c[2] for c in _CAPSULES])[None, :] * np.asarray(stature, dtype=float)[:, None]
    return ext[:, ia], ext[:, ib], rad


def segment_distance(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach of segments [p1, q1] and [p2, q2] (broadcast over (..., 3)).

    Ericson, Real-Time Collision Detection, 5.1.9: S1(s) = p1 + s d1, S2(u) = p2 + u d2,
    s, u in [0, 1] minimising |S1(s) - S2(u)|. Returns (distance, s, u), shape (...).
    Degenerate second segments (spheres) are handled.
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    a_s = np.where(a > 1e-12, a, 1.0)
    e_s = np.where(e > 1e-12, e, 1.0)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.where(denom > 1e-12, denom, 1.0), 0.0, 1.0), 0.0)
    u = (b * s + f) / e_s
    lo, hi = u < 0.0, u > 1.0
    s = np.where(lo, np.clip(-c / a_s, 0.0, 1.0), np.where(hi, np.clip((b - c) / a_s, 0.0, 1.0), s))
    u = np.clip(u, 0.0, 1.0)
    sphere = e <= 1e-12
    s = np.where(sphere, np.clip(-c / a_s, 0.0, 1.0), s)
    u = np.where(sphere, 0.0, u)
    diff = (p1 + s[..., None] * d1) - (p2 + u[..., None] * d2)
    return np.linalg.norm(diff, axis=-1), s, u
