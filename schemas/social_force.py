"""Social force laws (Helbing & Molnar 1995): the neutral core of the simulated people
(`sim.pedestrians`, a model of people) and of the SFM baseline planner
(`central_layer.planning.sfm`, a planner that treats the bed as an agent). Neither imports the other.

Pedestrian alpha is pushed by beta through the elliptical potential
    V(b) = V0 exp(-b / sigma),  2b = sqrt((|r| + |r - y|)^2 - |y|^2),  y = v_beta dt e_beta,
where r = r_alpha - r_beta; the force is f = -grad_r V = (V0 / sigma) exp(-b/sigma) grad_r b with
    grad_r b = (|r| + |r - y|) (r/|r| + (r - y)/|r - y|) / (4 b),
weighted by 1 inside the field of view (angle to the walking direction <= phi) and c outside.
Walls push with U(d) = U0 exp(-d / R): f = (U0 / R) exp(-d/R) n.
"""

from __future__ import annotations

import numpy as np

# Floors that keep the force laws finite (values from the model's first version, kept for its figures):
_B2_FLOOR = 1e-12   # [m^2] of (2b)^2 = (|r| + |r - y|)^2 - |y|^2, which rounding can bring to <= 0 when r ~ y
_LEN_FLOOR = 1e-9   # [m] of a length we divide by (b, |r|, |r - y|: coincident points), and below which a
                    # walking direction counts as none (everyone in view)
_COS_FLOOR = 1e-12  # [m^2] of |direction| |to_other| in the field-of-view cosine


def elliptic_repulsion(r: np.ndarray, y: np.ndarray, v0: float, sigma: float) -> np.ndarray:
    """Helbing-Molnar force -grad V(b(r)) for separations ``r (..., 2)`` and steps ``y (..., 2)`` -> ``(..., 2)``."""
    nr = np.linalg.norm(r, axis=-1)
    ry = r - y
    nry = np.linalg.norm(ry, axis=-1)
    ny = np.linalg.norm(y, axis=-1)
    s = nr + nry
    b = 0.5 * np.sqrt(np.maximum(s * s - ny * ny, _B2_FLOOR))
    grad_b = (s / (4.0 * np.maximum(b, _LEN_FLOOR)))[..., None] * (
        r / np.maximum(nr, _LEN_FLOOR)[..., None] + ry / np.maximum(nry, _LEN_FLOOR)[..., None]
    )
    return (v0 / sigma) * np.exp(-b / sigma)[..., None] * grad_b


def view_weight(direction: np.ndarray, to_other: np.ndarray, half_fov: float, c: float) -> np.ndarray:
    """1 when ``to_other`` lies within ``half_fov`` of ``direction`` (both ``(..., 2)``), else c."""
    nd = np.linalg.norm(direction, axis=-1)
    no = np.linalg.norm(to_other, axis=-1)
    cosang = np.sum(direction * to_other, -1) / np.maximum(nd * no, _COS_FLOOR)
    return np.where((nd < _LEN_FLOOR) | (cosang >= np.cos(half_fov)), 1.0, c)


def wall_repulsion(dist: np.ndarray, normals: np.ndarray, u0: float, r: float) -> np.ndarray:
    """Sum over walls of (U0/R) exp(-d/R) n: dist ``(N, W)``, normals ``(W, 2)`` -> ``(N, 2)``."""
    mag = (u0 / r) * np.exp(-dist / r)
    return mag @ normals
