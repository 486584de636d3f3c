"""Sensor configuration of the infrastructure sensor nodes (ISNs).

A node has ceiling cameras (pinhole + Brown-Conrady distortion, extrinsics
given as mounting position and yaw/pitch/roll) and optionally one sparse
LiDAR. World frame: z up, x along the hallway; metres; angles in the config
are degrees (fields end in `_deg`), every method returns radians/SI arrays.

Camera frame (OpenCV): x right, y down, z forward (optical axis).
Camera-to-world rotation:

    R_wc = Rz(yaw) @ B @ Rx(-pitch) @ Rz(roll)

where B maps the OpenCV axes of a camera looking horizontally along world +x
(z_cam -> +x_w, x_cam -> -y_w, y_cam -> -z_w), pitch > 0 tilts the optical axis
down, yaw is measured counter-clockwise from world +x. World-to-camera:
R = R_wc^T, t = -R C (C the mounting position), K the intrinsic matrix and the
projection matrix H = K [R | t] (paper eq. 1).

LiDAR frame: x forward, y left, z up; R_wl = Rz(yaw) @ Ry(pitch) @ Rx(roll),
pitch > 0 tilts the forward axis down.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from schemas.config.base import Section

_B = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CameraConfig(Section):
    """One calibrated ceiling camera."""

    id: str = Field(description="camera id '<node>/<cam>', e.g. 'isn1/left'")
    resolution: tuple[int, int] = Field(description="image size [width, height] in pixels")
    fx: float = Field(gt=0, description="focal length x (px)")
    fy: float = Field(gt=0, description="focal length y (px)")
    cx: float = Field(description="principal point x (px)")
    cy: float = Field(description="principal point y (px)")
    k1: float = Field(0.0, description="radial distortion k1 (OpenCV model)")
    k2: float = Field(0.0, description="radial distortion k2")
    p1: float = Field(0.0, description="tangential distortion p1")
    p2: float = Field(0.0, description="tangential distortion p2")
    k3: float = Field(0.0, description="radial distortion k3")
    position: tuple[float, float, float] = Field(description="mounting position [x, y, z] in the world frame (m)")
    yaw_deg: float = Field(0.0, ge=-360, le=360, description="viewing direction, counter-clockwise from world +x (deg)")
    pitch_deg: float = Field(30.0, ge=0, le=90, description="tilt of the optical axis below the horizontal (deg)")
    roll_deg: float = Field(0.0, ge=-45, le=45, description="roll about the optical axis (deg)")
    source: str | None = Field(
        None, description="real camera: OpenCV device index ('0'), stream URL (rtsp://, http://) or video file "
        "(a relative file is taken from the site file's folder)"
    )
    calibration: Path | None = Field(
        None, description="OpenCV or ROS camera_info YAML supplying resolution, fx, fy, cx, cy, k1..k3 "
        "(read at load; see schemas.config.calibration_file)"
    )

    @field_validator("resolution")
    @classmethod
    def _positive_resolution(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] <= 0 or v[1] <= 0:
            raise ValueError(f"resolution must be positive [width, height], got {list(v)}")
        return v

    @model_validator(mode="after")
    def _principal_point_inside(self) -> "CameraConfig":
        w, h = self.resolution
        if not (0 <= self.cx <= w and 0 <= self.cy <= h):
            raise ValueError(f"principal point (cx={self.cx}, cy={self.cy}) lies outside the {w}x{h} image")
        if self.position[2] <= 0:
            raise ValueError(f"camera {self.id!r}: mounting height position[2]={self.position[2]} must be > 0")
        return self

    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist(self) -> np.ndarray:
        """OpenCV distortion coefficients (5,) [k1, k2, p1, p2, k3]."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    def R_wc(self) -> np.ndarray:
        """Camera-to-world rotation (3, 3): columns are the camera axes in the world."""
        return (
            _rz(math.radians(self.yaw_deg))
            @ _B
            @ _rx(-math.radians(self.pitch_deg))
            @ _rz(math.radians(self.roll_deg))
        )

    def R(self) -> np.ndarray:
        """World-to-camera rotation (3, 3)."""
        return self.R_wc().T

    def center(self) -> np.ndarray:
        """Camera centre C in the world (3,)."""
        return np.asarray(self.position, dtype=float)

    def t(self) -> np.ndarray:
        """World-to-camera translation t = -R C (3,)."""
        return -self.R() @ self.center()

    def H(self) -> np.ndarray:
        """Projection matrix H = K [R | t] (3, 4) (paper eq. 1) for undistorted pixels."""
        return self.K() @ np.hstack([self.R(), self.t()[:, None]])

    def hfov_deg(self) -> float:
        """Horizontal field of view of the pinhole model (deg)."""
        return math.degrees(2.0 * math.atan2(self.resolution[0] / 2.0, self.fx))


class LidarConfig(Section):
    """A sparse LiDAR: its mount pose and scan pattern."""

    position: tuple[float, float, float] = Field(description="mounting position [x, y, z] in the world (m)")
    yaw_deg: float = Field(0.0, ge=-360, le=360, description="forward axis, counter-clockwise from world +x (deg)")
    pitch_deg: float = Field(0.0, ge=-90, le=90, description="tilt of the forward axis below the horizontal (deg)")
    roll_deg: float = Field(0.0, ge=-180, le=180, description="roll about the forward axis (deg)")
    pattern: Literal["spinning", "non_repetitive"] = Field(
        "spinning", description="'spinning': beams x azimuth grid; 'non_repetitive': rosette of sparse points"
    )
    beams: int = Field(16, ge=1, le=256, description="spinning: number of beams")
    vfov_deg: tuple[float, float] = Field(
        (-15.0, 15.0), description="spinning: [lowest, highest] beam elevation in the sensor frame (deg)"
    )
    h_res_deg: float = Field(0.4, gt=0, le=10, description="spinning: horizontal angular resolution (deg)")
    nr_points: int = Field(4000, ge=10, description="non_repetitive: points per scan")
    nr_fov_deg: float = Field(70.0, gt=0, lt=180, description="non_repetitive: full cone angle of the rosette (deg)")
    range_noise_m: float = Field(0.02, ge=0, description="1-sigma range noise (m)")
    max_range_m: float = Field(30.0, gt=0, description="maximum range (m)")
    rate_hz: float = Field(10.0, gt=0, le=100, description="scan rate (Hz)")
    replay: str | None = Field(None, description="real node: recorded scans (.npz t, counts, points) to replay")
    live: str | None = Field(
        None, description="real node: live Velodyne UDP packets, 'udp/HOST:PORT' to bind (e.g. 'udp/0.0.0.0:2368')"
    )
    model: str = Field("VLP16", description="live: Velodyne model of velodyne-decoder (VLP16, VLP32C, HDL32E, ...)")
    max_age_s: float = Field(
        0.3, gt=0, description="a scan older than this (capture stamp to the camera frame's) is not used"
    )

    @model_validator(mode="after")
    def _check_fov(self) -> "LidarConfig":
        lo, hi = self.vfov_deg
        if not (-90 <= lo <= hi <= 90):
            raise ValueError(f"vfov_deg must be [low, high] with -90 <= low <= high <= 90, got {list(self.vfov_deg)}")
        if self.replay is not None and self.live is not None:
            raise ValueError("lidar.replay and lidar.live are exclusive: name one input")
        if self.live is not None:
            proto, _, hostport = self.live.partition("/")
            host, _, port = hostport.rpartition(":")
            if proto != "udp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"lidar.live = {self.live!r} must look like 'udp/0.0.0.0:2368'")
        return self

    def live_address(self) -> tuple[str, int]:
        """(host, port) of `live` ('udp/HOST:PORT')."""
        host, _, port = self.live.partition("/")[2].rpartition(":")
        return host, int(port)

    def R_wl(self) -> np.ndarray:
        """Sensor-to-world rotation (3, 3)."""
        return (
            _rz(math.radians(self.yaw_deg)) @ _ry(math.radians(self.pitch_deg)) @ _rx(math.radians(self.roll_deg))
        )

    def origin(self) -> np.ndarray:
        """Sensor origin in the world (3,)."""
        return np.asarray(self.position, dtype=float)


class NodeConfig(Section):
    """One infrastructure sensor node (ISN)."""

    id: str = Field(description="node id, e.g. 'isn1'")
    cameras: list[CameraConfig] = Field(min_length=1, description="the node's cameras; ids '<node>/<cam>'")
    lidar: LidarConfig | None = Field(None, description="the node's sparse LiDAR (optional)")
    camera_rate_hz: float = Field(10.0, gt=0, le=120, description="camera frame rate = publish rate (Hz)")
    clock_offset_ms: float = Field(0.0, description="known offset of this node's clock vs the site clock (ms)")

    @model_validator(mode="after")
    def _camera_ids(self) -> "NodeConfig":
        ids = [c.id for c in self.cameras]
        if len(set(ids)) != len(ids):
            raise ValueError(f"node {self.id!r}: duplicate camera ids {ids}")
        bad = [i for i in ids if not i.startswith(self.id + "/")]
        if bad:
            raise ValueError(f"node {self.id!r}: camera ids must start with '{self.id}/', got {bad}")
        return self

    def camera(self, camera_id: str) -> CameraConfig:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise KeyError(f"node {self.id!r} has no camera {camera_id!r}; it has {[c.id for c in self.cameras]}")
