"""Body yaw from the torso, with its variance.

The forward direction is perpendicular to the left-right lines of the body,
f = Rot(-90 deg) sum_k (x_Lk - x_Rk)_xy over the pairs that do not swing in
the walking plane (shoulders, hips, ears, eyes, elbows, knees; measured on
the perception bench: more pairs average the keypoint noise, wrists and
ankles swing too much), plus the head's forward offset
h = (nose - mean(shoulders))_xy, which helps when the torso is seen edge-on:

    yaw = atan2(F_y, F_x),  F = f + w_head h,   w_head = 1

The variance propagates the joints' covariance (P, 51, 51) through the
linear map x -> F = L x (`yaw_map`): var = g^T Cov_F g, Cov_F = L Cov L^T,
g = (-F_y, F_x) / |F|^2 (a caller whose solver projected the covariance
itself passes Cov_F); without a covariance it is (0.15 rad)^2. A torso without both pairs falls back to
what is available; a person with nothing usable gets yaw 0, variance pi^2.
"""

from __future__ import annotations

import numpy as np

from edge_node.pose.mle import project_covariance
from schemas.skeleton import (
    L_EAR, L_ELBOW, L_EYE, L_HIP, L_KNEE, L_SHOULDER, NOSE, NUM_JOINTS, R_EAR, R_ELBOW, R_EYE, R_HIP, R_KNEE,
    R_SHOULDER,
)

W_HEAD = 1.0
PAIRS = ((L_SHOULDER, R_SHOULDER), (L_HIP, R_HIP), (L_EAR, R_EAR), (L_EYE, R_EYE), (L_ELBOW, R_ELBOW),
         (L_KNEE, R_KNEE))
NX = 3 * NUM_JOINTS  # the flattened joints x (51,)
# |F|^2 below this (m^2, |F| under 1 mm) gives no direction: yaw 0, variance UNKNOWN_YAW_VAR
_MIN_F_NORM2 = 1e-6
_F_NORM2_GUARD = 1e-12  # keeps g = (-F_y, F_x) / |F|^2 finite where F is not usable (m^2)
# yaw variance without a joint covariance (rad^2): (0.15 rad)^2, a single frame's torso yaw
_DEFAULT_YAW_VAR = 0.15**2
# the propagated variance is clipped to [_MIN_YAW_VAR, UNKNOWN_YAW_VAR] (rad^2): the linearisation
# says nothing past a uniform yaw, and a zero variance would be overconfident
_MIN_YAW_VAR = 1e-6
UNKNOWN_YAW_VAR = np.pi**2


def _term_maps() -> np.ndarray:
    """Linear maps (len(PAIRS) + 1, 2, 51) of the terms of F: each pair's Rot(-90) (x_L - x_R)_xy,
    then the head term W_HEAD (nose - (l_sh + r_sh) / 2)_xy."""
    M = np.zeros((len(PAIRS) + 1, 2, NUM_JOINTS, 3))
    rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # Rot(-90): (a, b) -> (b, -a)
    for k, (a, b) in enumerate(PAIRS):
        M[k, :, a, :2] += rot
        M[k, :, b, :2] -= rot
    h = len(PAIRS)
    M[h, :, NOSE, :2] += W_HEAD * np.eye(2)
    for s in (L_SHOULDER, R_SHOULDER):
        M[h, :, s, :2] -= 0.5 * W_HEAD * np.eye(2)
    return M.reshape(len(PAIRS) + 1, 2 * NX)


_TERM_MAPS = _term_maps()
_PA = np.array([a for a, _ in PAIRS])
_PB = np.array([b for _, b in PAIRS])


def yaw_map(valid: np.ndarray) -> np.ndarray:
    """Linear map (P, 2, 51) from the flattened joints to F for each person's valid joints:
    the sum of the term maps whose joints are all valid."""
    p = valid.shape[0]
    use = np.empty((p, len(PAIRS) + 1))
    use[:, :-1] = valid[:, _PA] & valid[:, _PB]
    use[:, -1] = valid[:, L_SHOULDER] & valid[:, R_SHOULDER] & valid[:, NOSE]
    return (use @ _TERM_MAPS).reshape(p, 2, NX)


# F's map with every joint valid (2, 51): constant, for callers whose skeletons are complete
ALL_VALID_MAP = yaw_map(np.ones((1, NUM_JOINTS), bool))[0]
ALL_VALID_MAP.flags.writeable = False


def torso_yaw(joints: np.ndarray, valid: np.ndarray, covariance: np.ndarray | None = None, *,
              torso_cov: np.ndarray | None = None):
    """joints (P, 17, 3), valid (P, 17), covariance (P, 51, 51) or None -> (yaw (P,), yaw_var (P,)).

    torso_cov (P, 2, 2): instead of covariance, the covariance of F already projected,
    Cov_F = L Cov L^T with L = yaw_map(valid) (e.g. `refine_poses(cov_map=L)`)."""
    joints = np.asarray(joints, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or valid.shape != joints.shape[:2]:
        raise ValueError(f"joints must be (P, 17, 3) and valid (P, 17), got {joints.shape} and {valid.shape}")
    p = joints.shape[0]
    if covariance is not None and torso_cov is not None:
        raise ValueError("pass covariance or torso_cov, not both")
    if torso_cov is not None and np.shape(torso_cov) != (p, 2, 2):
        raise ValueError(f"torso_cov must be ({p}, 2, 2), got {np.shape(torso_cov)}")
    L = yaw_map(valid)
    if covariance is not None:  # Cov_F = L Cov L^T (P, 2, 2)
        torso_cov = project_covariance(L, np.asarray(covariance, dtype=float))
    return yaw_of_map(L, joints, torso_cov)


def yaw_of_map(L: np.ndarray, joints: np.ndarray, torso_cov: np.ndarray | None = None):
    """`torso_yaw` with the map L (P, 2, 51) of F = L x given (`yaw_map` of the valid joints, e.g.
    ALL_VALID_MAP repeated), joints (P, 17, 3) float, torso_cov Cov_F (P, 2, 2) or None (unchecked)."""
    p = joints.shape[0]
    F = np.einsum("pij,pj->pi", L, joints.reshape(p, NX))
    n2 = np.sum(F * F, axis=1)
    usable = n2 > _MIN_F_NORM2
    yaw = np.where(usable, np.arctan2(F[:, 1], F[:, 0]), 0.0)
    if torso_cov is not None:
        # var = g^T Cov_F g,  g = (-F_y, F_x) / |F|^2
        g = np.stack([-F[:, 1], F[:, 0]], -1) / np.maximum(n2, _F_NORM2_GUARD)[:, None]
        var = np.einsum("pi,pij,pj->p", g, np.asarray(torso_cov, dtype=float), g)
    else:
        var = np.full(p, _DEFAULT_YAW_VAR)
    var = np.where(usable, np.clip(var, _MIN_YAW_VAR, UNKNOWN_YAW_VAR), UNKNOWN_YAW_VAR)
    return np.angle(np.exp(1j * yaw)), var
