"""Coverage as part of safety: the coverage map of the site's cameras, the path check, the creep cap."""

from __future__ import annotations

import numpy as np
import pytest

from central_layer.coverage import CoverageGuard, CoverageMap, _line_of_sight, path_states
from schemas.config import load_site
from schemas.config.coverage import CoverageConfig
from tests.conftest import REPO

SITE = load_site(REPO / "deploy" / "site.toml")
CFG = SITE.central.coverage
MAP = CoverageMap.from_site(SITE)
BOTH = {"isn1", "isn2"}


def guard() -> CoverageGuard:
    return CoverageGuard(MAP, CFG, SITE.robot.length_m, SITE.robot.width_m)


def test_the_site_is_covered_by_both_nodes_and_each_has_its_own_area():
    free_cells = MAP.free.sum()
    assert free_cells > 1000 and not np.any(MAP.free & ~MAP.seen.any(0)), "a free cell no camera sees"
    pts = np.array([[3.0, 0.0], [14.25, 6.0], [14.0, 0.0], [8.0, 5.0]])  # isn1 only, isn2 only, both, a wall
    np.testing.assert_array_equal(MAP.covered(pts, BOTH), [True, True, True, True])
    np.testing.assert_array_equal(MAP.covered(pts, {"isn2"}), [False, True, True, True])
    np.testing.assert_array_equal(MAP.covered(pts, {"isn1"}), [True, False, True, True])
    np.testing.assert_array_equal(MAP.covered(pts, set()), [False, False, False, True])
    assert MAP.only_seen_by("isn1").sum() > 500 and MAP.only_seen_by("isn2").sum() > 500


def test_walls_hide_the_other_corridor():
    # isn1's forward camera at (5.8, 0) has (14.25, 6) inside its image, but the corner's wall is in between
    cam = SITE.node("isn1").cameras[1]
    from edge_node.camera import CameraGeometry

    px, valid = CameraGeometry(cam).project(np.array([[14.25, 6.0, 0.9], [14.25, 6.0, 1.5]]))
    assert CameraGeometry(cam).in_image(px, valid).all()
    rects = np.array([[s.x_min, s.x_max, s.y_min, s.y_max] for s in SITE.hallway.segments])
    los = _line_of_sight(np.array(cam.position[:2]), np.array([[14.25, 8.0]]), np.array([[6.0, 0.0]]), rects, 0.1)
    assert los.tolist() == [[False, True]]


def test_path_states_follow_the_plan_and_extend_it_straight():
    pose = np.array([1.0, 0.0, 0.0])
    plan = np.array([[1.0 + 0.05 * k, 0.0, 0.0] for k in range(1, 11)])  # 0.5 m ahead
    st = path_states(pose, plan, 1.2, 0.2)
    np.testing.assert_allclose(st[:, 0], 1.0 + np.linspace(0, 1.2, 7))
    np.testing.assert_allclose(st[:, 1:], 0.0)
    # a plan that does not move: extended along the heading
    st = path_states(np.array([0.0, 0.0, np.pi / 2]), np.zeros((0, 3)), 0.4, 0.2)
    np.testing.assert_allclose(st[:, :2], [[0, 0], [0, 0.2], [0, 0.4]], atol=1e-12)


def test_path_check_looks_as_far_as_the_bed_needs_to_slow_to_creep():
    g = guard()
    straight = lambda x: (np.array([x, 0.0, 0.0]), np.zeros((0, 3)))  # noqa: E731
    pose, plan = straight(3.0)
    assert g.check(pose, plan, 0.7, BOTH).covered
    assert not g.check(pose, plan, 0.0, {"isn2"}).covered  # standing in the lost node's area
    # driving up corridor B (isn2's own area) with only isn1 alive: where the standing bed's margin reaches it
    up = lambda y: (np.array([14.25, y, np.pi / 2]), np.zeros((0, 3)))  # noqa: E731
    first = next(y for y in np.arange(-1.0, 6.0, 0.05) if not g.check(*up(y), 0.0, {"isn1"}).covered)
    assert first > -0.5
    before = first - 0.3
    assert g.check(*up(before), 0.0, {"isn1"}).covered
    verdict = g.check(*up(before), 0.7, {"isn1"})
    assert not verdict.covered and verdict.uncovered_points > 0
    v, c = 0.7, CFG.creep_mps
    slow_down = v * CFG.reaction_time_s + (v * v - c * c) / (2 * CFG.decel_mps2)
    assert verdict.lookahead_m == pytest.approx(slow_down + CFG.cell_m)


def test_cap_falls_at_the_rate_limit_to_creep_and_keeps_steering():
    g = guard()
    u0 = np.array([0.6, 0.3, 0.1, -0.05])
    out = g.cap(u0, np.array([0.6, 0.6, 0.0, 0.0]), 0.1, 1.0)  # one plan period at 1 m/s^2: 0.5
    np.testing.assert_allclose(out, [0.5, 0.25, 0.1, -0.05])
    out = g.cap(u0, np.array([0.2, 0.2, 0.0, 0.0]), 0.1, 1.0)
    np.testing.assert_allclose(out, [CFG.creep_mps, CFG.creep_mps / 2, 0.1, -0.05])
    slow = np.array([0.1, 0.1, 0.0, 0.0])
    np.testing.assert_array_equal(g.cap(slow, slow, 0.1, 1.0), slow)


def test_config_names_a_bad_key():
    with pytest.raises(ValueError, match="creep_speed"):
        load_site(REPO / "deploy" / "site.toml", ["central.coverage.creep_speed=0.1"])
    with pytest.raises(ValueError, match="view_heights_m"):
        CoverageConfig(view_heights_m=(5.0,))


def test_live_nodes_need_recent_data_and_their_liveliness_token():
    from central_layer.perception_node import PerceptionLoop

    loop = PerceptionLoop(SITE)
    timeout = SITE.central.node_timeout_s
    loop.nodes["isn1"].last_arrival = 10.0  # as on_detections records a frame's arrival
    loop.nodes["isn2"].last_arrival = 10.0
    assert loop.live_nodes(10.1) == BOTH  # no token ever seen (a replay): the data alone counts
    assert loop.live_nodes(10.0 + timeout + 0.01) == set()
    loop.on_alive("edge/isn1", True)
    loop.on_alive("edge/isn2", True)
    assert loop.live_nodes(10.1) == BOTH
    loop.on_alive("edge/isn1", False)  # killed: its token goes with its link
    assert loop.live_nodes(10.1) == {"isn2"}
    assert loop.live_nodes(10.0 + timeout + 0.01) == set()  # silent past the node timeout


def test_config_coverage_command_reports_and_draws(tmp_path, capsys):
    from sapcope import config_cmd

    png = tmp_path / "coverage.png"
    assert config_cmd.main(["coverage", str(REPO / "deploy" / "site.toml"), "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "node isn1: sees" in out and "node isn2: sees" in out and "seen by no node: 0.0 m^2" in out
    assert png.stat().st_size > 10_000


def test_demo_kill_flag_is_checked_before_anything_starts(tmp_path, capsys):
    from sapcope import demo

    for bad, message in (("edge-isn1", "PROCESS@SECONDS"), ("nosuch@3", "unknown process nosuch"),
                         ("router@1", "unknown process router")):
        with pytest.raises(SystemExit) as exc:
            demo.main(["--kill", bad, "--out", str(tmp_path / "run")])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err
