"""central_layer.track_score: tracks against the truth at one instant (the delay bench's and track-error's score)."""

import numpy as np
import pytest

from central_layer.track_score import MATCH_RADIUS_M, Score
from central_layer.tracker import TrackSet


def _est(rows):
    state = np.array(rows, float).reshape(-1, 5)
    K = len(state)
    return TrackSet(0.0, np.arange(K, dtype=np.int64), np.zeros(K, np.uint8), state, np.zeros((K, 5, 5)),
                    np.ones(K, bool), np.zeros(K))


def test_hungarian_matches_within_the_radius_and_wraps_the_yaw():
    s = Score()
    est = _est([[1.0, 0.1, np.radians(179.0), 0, 0], [5.0, 0.0, 0.0, 0, 0], [9.0, 0.0, 0.0, 0, 0]])
    truth = np.array([[1.0, 0.0], [5.3, 0.0], [9.0 + MATCH_RADIUS_M + 0.01, 0.0], [20.0, 0.0]])
    s.add(est, truth, np.radians([-179.0, 10.0, 0.0, 0.0]))
    assert (s.tp, s.fp, s.fn) == (2, 1, 2)
    row = s.row()
    assert row["de_m"] == pytest.approx(0.2)  # (0.1 + 0.3) / 2
    assert row["ae_deg"] == pytest.approx(6.0)  # (2 across +-180 + 10) / 2
    assert row["f1"] == pytest.approx(4 / 7, abs=1e-4) and row["recall"] == 0.5


def test_empty_instants_count_misses_and_false_tracks():
    s = Score()
    s.add(_est([]), np.array([[0.0, 0.0]]), np.zeros(1))
    s.add(_est([[3.0, 0.0, 0.0, 0, 0]]), np.zeros((0, 2)), np.zeros(0))
    assert (s.tp, s.fp, s.fn) == (0, 1, 1)
    assert s.row() == {"f1": 0.0, "recall": 0.0, "de_m": 0.0, "ae_deg": 0.0}
