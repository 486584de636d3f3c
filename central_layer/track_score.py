"""Detection quality of published person tracks against the true people at one instant.

Used wherever a truth exists: the simulated benches (`sapcope bench delay`) and the
recorder's `track-error` on a recording's `WorldTruth`; a pure core (no I/O, no clock).

At each scoring instant the estimates E (K, 2) and the truth T (P, 2) are matched by the
Hungarian method on their distances, pairs farther than `radius` unmatched:

    TP = matches, FP = K - TP, FN = P - TP
    f1 = 2 TP / (2 TP + FP + FN),  recall = TP / (TP + FN)
    de_m = mean |E_r - T_c| over matches,  ae_deg = mean |wrap(yaw_r - yaw_c)| over matches
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from schemas.geometry import wrap_angle

# Largest distance (m) at which an estimate counts as the person: about a body's
# width, so a track on the neighbour of a passing pair is not a hit.
MATCH_RADIUS_M = 0.5
# Cost (m) of a pair beyond the radius in the assignment: larger than any distance in the hallway.
_NO_MATCH_COST_M = 1e6


@dataclass
class Score:
    """Running counts over scoring instants; `add` one instant, `row` the figures."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    dist_sum: float = 0.0
    yaw_sum: float = 0.0
    n_match: int = 0

    def add(self, est, truth_pos: np.ndarray, truth_yaw: np.ndarray, radius: float = MATCH_RADIUS_M) -> None:
        """One instant: `est.state` (K, >=3) [x, y, yaw, ...] against truth_pos (P, 2), truth_yaw (P,)."""
        E = est.state[:, :2]
        if E.shape[0] and truth_pos.shape[0]:
            D = np.linalg.norm(E[:, None] - truth_pos[None], axis=-1)
            r, c = linear_sum_assignment(np.where(D <= radius, D, _NO_MATCH_COST_M))
            ok = D[r, c] <= radius
            r, c = r[ok], c[ok]
        else:
            r = c = np.zeros(0, int)
        self.tp += r.size
        self.fp += E.shape[0] - r.size
        self.fn += truth_pos.shape[0] - r.size
        if r.size:
            self.dist_sum += float(np.linalg.norm(E[r] - truth_pos[c], axis=1).sum())
            self.yaw_sum += float(np.abs(wrap_angle(est.state[r, 2] - truth_yaw[c])).sum())
            self.n_match += r.size

    def row(self) -> dict:
        """{"f1", "recall", "de_m", "ae_deg"} rounded to 4 (ae_deg: 3) decimals."""
        f1 = 2 * self.tp / max(1, 2 * self.tp + self.fp + self.fn)
        return {
            "f1": round(f1, 4),
            "recall": round(self.tp / max(1, self.tp + self.fn), 4),
            "de_m": round(self.dist_sum / max(1, self.n_match), 4),
            "ae_deg": round(float(np.degrees(self.yaw_sum / max(1, self.n_match))), 3),
        }
