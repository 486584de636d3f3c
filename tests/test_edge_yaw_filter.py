"""The node's temporal yaw fusion (`edge_node.pose.yaw_filter.YawFilter`): front/back flips,
young tracklets born on a flipped view, coasting through missed frames, people passing."""

import numpy as np

from edge_node.pose.yaw_filter import YawFilter
from schemas.geometry import wrap_angle

DT = 0.1
VAR = np.radians(15.0) ** 2


def _wrapped(a):
    return np.abs(wrap_angle(np.asarray(a, float)))


def test_one_flipped_torso_yaw_does_not_turn_a_standing_person():
    f = YawFilter()
    rng = np.random.default_rng(0)
    for k in range(12):
        f.update(DT * k, np.zeros((1, 2)), np.array([rng.normal(0.0, 0.05)]), np.array([VAR]))
    y, _ = f.update(DT * 12, np.zeros((1, 2)), np.array([np.pi - 0.05]), np.array([VAR]))
    assert _wrapped(y[0]) < np.radians(10.0)  # applied as z + pi, not as a 180 deg innovation
    y, _ = f.update(DT * 13, np.zeros((1, 2)), np.array([0.02]), np.array([VAR]))
    assert _wrapped(y[0]) < np.radians(10.0)
    assert f.tracks[0].flips == 0  # a good view resets the count


def test_a_tracklet_born_on_a_flipped_view_turns_after_flip_confirm_views():
    f = YawFilter()
    f.update(0.0, np.zeros((1, 2)), np.array([np.pi]), np.array([VAR]))  # the first view was swapped
    ys = [f.update(DT * k, np.zeros((1, 2)), np.array([0.0]), np.array([VAR]))[0][0] for k in range(1, 5)]
    # young tracklet: flip_confirm - 1 = 2 contradicting views turn it; the first is still mirrored back
    assert _wrapped(ys[0] - np.pi) < np.radians(10.0)
    assert all(_wrapped(y) < np.radians(10.0) for y in ys[1:])
    assert len(f.tracks) == 1


def test_a_tracklet_coasts_through_missed_frames_and_ages_out():
    f = YawFilter()
    for k in range(10):
        f.update(DT * k, np.array([[1.0 * DT * k, 0.0]]), np.array([0.0]), np.array([VAR]))
    f.update(DT * 10, np.zeros((0, 2)), np.zeros(0), np.zeros(0))  # a missed frame
    assert len(f.tracks) == 1
    # next frame: a flipped view of the same person is corrected by the coasted tracklet
    y, _ = f.update(DT * 11, np.array([[1.1, 0.0]]), np.array([np.pi]), np.array([VAR]))
    assert _wrapped(y[0]) < np.radians(10.0) and len(f.tracks) == 1
    # not seen for longer than max_age_s: dropped; a new person there starts from its own yaw
    t = DT * 11 + f.max_age_s + DT
    y, _ = f.update(t, np.array([[1.1, 0.0]]), np.array([np.pi / 2]), np.array([VAR]))
    assert len(f.tracks) == 1 and abs(y[0] - np.pi / 2) < 1e-12


def test_two_people_side_by_side_keep_their_own_yaws():
    """Two people standing 6 cm apart facing opposite ways, positions noisier than their distance:
    the yaw term of the association cost keeps each on its tracklet."""
    f = YawFilter()
    rng = np.random.default_rng(1)
    for k in range(30):
        pos = np.array([[0.0, 0.03], [0.0, -0.03]]) + rng.normal(0.0, 0.05, (2, 2))
        y, _ = f.update(DT * k, pos, np.array([0.0, np.pi]), np.array([VAR, VAR]))
        assert _wrapped(y[0]) < np.radians(15.0), k
        assert _wrapped(y[1] - np.pi) < np.radians(15.0), k
    assert len(f.tracks) == 2
