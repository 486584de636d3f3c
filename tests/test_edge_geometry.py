"""Camera model, undistortion, back-projection (paper eqs. 1-6; the Jacobian and round trip of its
numpy specification, which the compiled kernel equals: tests/test_kernel_specs.py)."""

import numpy as np
import pytest
from pydantic import ValidationError

from edge_node.backproject import backproject_gaussians, project
from edge_node.camera import CameraGeometry
from schemas.config.sensors import CameraConfig, NodeConfig
from tests.reference.backproject_spec import backproject


def _cam(**kw):
    base = dict(id="isn1/left", resolution=(1280, 720), fx=537.0, fy=536.0, cx=641.0, cy=359.0, k1=-0.085,
                k2=0.021, p1=0.0004, p2=-0.0003, k3=-0.002, position=(3.0, 0.5, 3.0), yaw_deg=20.0, pitch_deg=40.0,
                roll_deg=1.5)
    base.update(kw)
    return CameraConfig(**base)


def test_optical_axis_points_along_yaw_and_pitch():
    cfg = _cam(roll_deg=0.0, k1=0, k2=0, p1=0, p2=0, k3=0)
    yaw, pitch = np.radians(20.0), np.radians(40.0)
    d = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    px, w = project(cfg.center() + 4.0 * d, cfg.H())
    assert w > 0
    np.testing.assert_allclose(px, [cfg.cx, cfg.cy], atol=1e-6)
    # world up appears up in the image (smaller v)
    up, _ = project(cfg.center() + 4.0 * d + np.array([0, 0, 0.3]), cfg.H())
    assert up[1] < cfg.cy


def test_projection_backprojection_round_trip_with_distortion():
    rng = np.random.default_rng(1)
    cam = CameraGeometry(_cam())
    yaw = np.radians(20.0)
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    side = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    pts = (cam.center[None] + fwd[None] * rng.uniform(1.5, 7.0, (200, 1)) + side[None] * rng.uniform(-2, 2, (200, 1)))
    pts[:, 2] = rng.uniform(0.0, 1.9, 200)
    px, ok = cam.project(pts)
    inside = cam.in_image(px, ok)
    assert inside.sum() > 100
    und = cam.undistort(px[inside])
    back, J, good = backproject(und, pts[inside, 2], cam.H)
    assert good.all()
    np.testing.assert_allclose(back, pts[inside], atol=2e-5)


def test_backprojection_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    H = CameraGeometry(_cam()).H
    px = np.column_stack([rng.uniform(100, 1180, 50), rng.uniform(200, 700, 50)])
    z = rng.uniform(0.0, 1.8, 50)
    _, J, ok = backproject(px, z, H)
    assert ok.all()
    eps = 1e-4
    for k in range(3):
        dp = np.zeros((50, 2))
        dz = np.zeros(50)
        if k < 2:
            dp[:, k] = eps
        else:
            dz[:] = eps
        plus, _, _ = backproject(px + dp, z + dz, H)
        minus, _, _ = backproject(px - dp, z - dz, H)
        fd = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(J[:, :, k], fd, rtol=1e-5, atol=1e-8)


def test_covariance_is_J_diag_JT_and_elongated_along_the_ray():
    cam = CameraGeometry(_cam())
    px = np.array([[640.0, 500.0]])
    mean, cov, ok = backproject_gaussians(px, np.array([0.9]), np.array([3.0]), np.array([0.05]), cam.H)
    _, J, _ = backproject(px, np.array([0.9]), cam.H)
    np.testing.assert_allclose(cov[0], J[0] @ np.diag([9.0, 9.0, 0.0025]) @ J[0].T)
    w, v = np.linalg.eigh(cov[0])
    ray = mean[0] - cam.center
    ray /= np.linalg.norm(ray)
    assert abs(v[:, 2] @ ray) > 0.99  # the long axis is the viewing ray
    assert np.sqrt(w[2] / w[1]) > 3


def test_point_behind_camera_is_not_ok():
    cam = CameraGeometry(_cam(pitch_deg=5.0))
    # a pixel whose ray goes up (top of a nearly level camera) can never reach the floor
    _, _, ok = backproject(np.array([[640.0, 5.0]]), np.array([0.0]), cam.H)
    assert not ok[0]


def test_config_errors_name_the_problem():
    with pytest.raises(ValidationError, match="principal point"):
        _cam(cx=5000.0)
    with pytest.raises(ValidationError, match="extra"):
        CameraConfig(**{**_cam().model_dump(), "focal": 3})
    with pytest.raises(ValidationError, match="must start with 'isn2/'"):
        NodeConfig(id="isn2", cameras=[_cam()])
