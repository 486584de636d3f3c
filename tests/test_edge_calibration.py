"""Calibration from synthetic images of a known camera: ChArUco intrinsics, floor-marker extrinsics, the CLI."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from edge_node.calibration.extrinsics import FloorMarker, angles_from_R_wc, solve_extrinsics
from edge_node.calibration.intrinsics import BoardSpec, calibrate, write_opencv_yaml
from edge_node.calibration.site_text import merge_camera
from schemas.config import load_site
from schemas.config.calibration_file import read_calibration
from sim.calibration_views import board_views, floor_markers_image
from tests.conftest import REPO

SITE = REPO / "deploy" / "site.toml"
SPEC = BoardSpec((9, 6), 0.06, 0.045, "DICT_5X5_100")
MARKERS = [FloorMarker(i, x, y, 0.0, 0.3) for i, (x, y) in
           enumerate([(4.0, -0.8), (4.0, 0.8), (2.5, -0.9), (2.5, 0.9), (5.5, 0.0), (1.5, 0.0)])]


@pytest.fixture(scope="module")
def camera():
    return load_site(SITE).node("isn1").camera("isn1/left")


@pytest.fixture(scope="module")
def views(camera):
    return board_views(camera, SPEC, 12, np.random.default_rng(3))


@pytest.fixture(scope="module")
def intrinsics(views):
    return calibrate(views, SPEC)


def test_charuco_intrinsics_recover_the_true_camera(camera, intrinsics):
    K = intrinsics.K
    assert abs(K[0, 0] - camera.fx) / camera.fx < 0.005
    assert abs(K[1, 1] - camera.fy) / camera.fy < 0.005
    assert abs(K[0, 2] - camera.cx) < 2.0 and abs(K[1, 2] - camera.cy) < 2.0
    assert intrinsics.rms_px < 1.0
    used = [e for e, u in zip(intrinsics.image_rms_px, intrinsics.used) if u]
    assert len(intrinsics.image_rms_px) == 12 and len(used) >= 10 and all(e < 1.5 for e in used)
    # the distortion it found undistorts like the true one (to a few pixels at the very corners)
    w, h = camera.resolution
    px = np.array([[20.0, 20.0], [w - 20.0, h - 20.0], [w / 2, 30.0], [30.0, h / 2]]).reshape(-1, 1, 2)
    true = cv2.undistortPoints(px, camera.K(), camera.dist(), P=camera.K())
    got = cv2.undistortPoints(px, K, intrinsics.dist, P=camera.K())
    assert np.max(np.abs(true - got)) < 3.0  # 20 px from the image corners, where distortion is largest


def test_too_few_board_views_is_a_clear_error(views):
    blank = [np.full_like(views[0], 128)] * 4
    with pytest.raises(ValueError, match="need 3 or more"):
        calibrate(blank + views[:2], SPEC)


def test_floor_markers_give_the_mounting_pose(camera, intrinsics):
    img = floor_markers_image(camera, MARKERS, "DICT_4X4_50", np.random.default_rng(4))
    res = solve_extrinsics(img, MARKERS, "DICT_4X4_50", intrinsics.K, intrinsics.dist)
    assert len(res.marker_ids) >= 4
    assert np.linalg.norm(res.position - np.asarray(camera.position)) < 0.02
    assert abs((res.yaw_deg - camera.yaw_deg + 180) % 360 - 180) < 0.5
    assert abs(res.pitch_deg - camera.pitch_deg) < 0.5 and abs(res.roll_deg - camera.roll_deg) < 0.5
    assert res.floor_rms_m < 0.03
    with pytest.raises(ValueError, match="surveyed"):
        solve_extrinsics(img, [FloorMarker(40, 0.0, 0.0)], "DICT_4X4_50", intrinsics.K, intrinsics.dist)


def test_angles_round_trip_the_site_convention(camera):
    for yaw, pitch, roll in [(180.0, 42.0, 0.0), (-30.0, 10.0, 5.0), (95.0, 70.0, -12.0)]:
        cam = camera.model_copy(update={"yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll})
        got = angles_from_R_wc(cam.R_wc())
        assert np.allclose([(got[0] - yaw + 180) % 360 - 180, got[1] - pitch, got[2] - roll], 0, atol=1e-9)


def test_yaml_files_round_trip_and_import_into_a_site(tmp_path, intrinsics):
    cv_yaml = tmp_path / "left.yaml"
    write_opencv_yaml(str(cv_yaml), intrinsics)
    got = read_calibration(cv_yaml)
    assert got["fx"] == pytest.approx(intrinsics.K[0, 0]) and got["k1"] == pytest.approx(intrinsics.dist[0])
    assert got["resolution"] == [1280, 720]
    ros = tmp_path / "ost.yaml"
    ros.write_text("image_width: 1280\nimage_height: 720\ncamera_name: left\n"
                   "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [540.5, 0, 640.5, 0, 541.5, 360.5, 0, 0, 1]\n"
                   "distortion_model: plumb_bob\n"
                   "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.08, 0.02, 0.001, -0.001, 0.0]\n")
    r = subprocess.run([sys.executable, "-m", "sapcope.cli", "calibrate", "import", str(ros), "--camera", "isn1/left"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert 'id = "isn1/left"' in r.stdout and "fx = 540.5" in r.stdout and "p1 = 0.001" in r.stdout
    text = SITE.read_text()
    block = 'id = "isn1/left"\nresolution = [1280, 720]\nfx = 537.0\nfy = 537.0\ncx = 642.3\ncy = 361.1\n' \
            'k1 = -0.085\nk2 = 0.021\np1 = 0.0004\np2 = -0.0003\nk3 = -0.002\n'
    assert block in text
    site_path = tmp_path / "site.toml"
    site_path.write_text(text.replace(block, 'id = "isn1/left"\ncalibration = "ost.yaml"\n'))
    cam = load_site(site_path).node("isn1").camera("isn1/left")
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.k1, cam.p1) == (540.5, 541.5, 640.5, 360.5, -0.08, 0.001)
    assert str(cam.calibration) == str(tmp_path / "ost.yaml")  # relative to the site file
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError, match=r"cameras\[0\]\.fx = 530.0 disagrees"):
        load_site(site_path, ["nodes.isn1.cameras.left.fx=530.0"])
    ros.write_text(ros.read_text().replace("plumb_bob", "equidistant"))
    with pytest.raises(ConfigError, match="equidistant.*not supported"):
        load_site(site_path)


def test_merge_keeps_comments_and_other_cameras():
    text = SITE.read_text()
    out = merge_camera(text, "isn1/right", {"fx": 600.25, "position": [1.0, 2.0, 3.0], "source": "cam.avi"})
    site = load_site_text(out)
    cam = site.node("isn1").camera("isn1/right")
    assert cam.fx == 600.25 and cam.position == (1.0, 2.0, 3.0) and cam.source.endswith("cam.avi")
    assert site.node("isn1").camera("isn1/left").fx == 537.0
    assert [ln for ln in text.splitlines() if ln.startswith("#")] == [ln for ln in out.splitlines() if ln.startswith("#")]
    with pytest.raises(ValueError, match="no camera block"):
        merge_camera(text, "isn9/left", {"fx": 1.0})


def load_site_text(text):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "site.toml"
        p.write_text(text)
        return load_site(p)


def test_calibrate_cli_writes_the_site_and_an_overlay(tmp_path, camera, views):
    for i, v in enumerate(views):
        cv2.imwrite(str(tmp_path / f"board_{i:02d}.png"), v)
    site = tmp_path / "site.toml"
    site.write_text(SITE.read_text())
    cli = [sys.executable, "-m", "sapcope.cli", "calibrate"]
    r = subprocess.run(cli + ["intrinsics", "--images", str(tmp_path / "board_*.png"), "--camera", "isn1/left",
                              "--board", "9x6", "--square-m", "0.06", "--marker-m", "0.045", "--site", str(site),
                              "--write", "--yaml", str(tmp_path / "left.yaml")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "RMS reprojection error" in r.stderr and "board_00.png" in r.stderr and "[[nodes.cameras]]" in r.stdout
    fx = load_site(site).node("isn1").camera("isn1/left").fx
    assert fx != 537.0 and abs(fx - 537.0) / 537.0 < 0.005
    floor = tmp_path / "floor.png"
    cv2.imwrite(str(floor), floor_markers_image(camera, MARKERS, "DICT_4X4_50", np.random.default_rng(5)))
    markers = tmp_path / "markers.toml"
    markers.write_text('dictionary = "DICT_4X4_50"\n' + "".join(
        f"[[markers]]\nid = {m.id}\nx = {m.x}\ny = {m.y}\nsize_m = {m.size_m}\n" for m in MARKERS))
    r = subprocess.run(cli + ["extrinsics", "--image", str(floor), "--markers", str(markers), "--camera", "isn1/left",
                              "--site", str(site), "--overlay", str(tmp_path / "check.png"), "--write"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "floor residual RMS" in r.stderr
    cam = load_site(site).node("isn1").camera("isn1/left")
    assert np.linalg.norm(np.asarray(cam.position) - np.asarray(camera.position)) < 0.02
    over = cv2.imread(str(tmp_path / "check.png"))
    assert over is not None and over.shape == (720, 1280, 3)
    assert (over[..., 1].astype(int) - over[..., 0]).max() > 50  # the green free-space tint is drawn
