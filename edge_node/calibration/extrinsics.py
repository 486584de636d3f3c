"""Extrinsic calibration (mounting pose) from ArUco markers on the floor at surveyed positions.

A marker lies flat, face up, centre (x, y, z) in the world, side `size_m`,
its image x axis along world yaw (counter-clockwise from +x). Its corners
(OpenCV order: top-left, top-right, bottom-right, bottom-left) are

    X_k = c + size (a_k e_x + b_k e_y),  e_x = (cos yaw, sin yaw, 0),  e_y = (sin yaw, -cos yaw, 0)
    (a, b) in {(-1/2, -1/2), (1/2, -1/2), (1/2, 1/2), (-1/2, 1/2)}

With the calibrated K and distortion, `cv2.solvePnP` (SQPnP, then
Levenberg-Marquardt refinement) gives x_c = R X + t for the detected corners;
the camera's pose is C = -R^T t and R_wc = R^T, converted to the site's
yaw / pitch / roll (schemas.config.sensors: R_wc = Rz(yaw) B Rx(-pitch) Rz(roll)):

    d = R_wc e_z (optical axis):  pitch = asin(-d_z),  yaw = atan2(d_y, d_x)
    Rz(roll) = (Rz(yaw) B Rx(-pitch))^T R_wc:  roll = atan2(M_10, M_00)

The floor residual back-projects each detected corner onto its marker's
plane z and reports the distance to the surveyed corner (m): the error a
person's foot position gets from the pose. `overlay` draws the hallway's free
space and the surveyed corners into the image for a technician to check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge_node.undistort import undistort_points
from schemas.config.sensors import _B, _rx, _rz

_AB = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


@dataclass(frozen=True)
class FloorMarker:
    id: int
    x: float
    y: float
    z: float = 0.0
    size_m: float = 0.3
    yaw_deg: float = 0.0

    def corners(self) -> np.ndarray:
        """World corners (4, 3) in OpenCV's order."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        ex, ey = np.array([c, s, 0.0]), np.array([s, -c, 0.0])
        return np.array([self.x, self.y, self.z]) + self.size_m * (_AB[:, :1] * ex + _AB[:, 1:] * ey)


def read_markers(path: str) -> tuple[str, list[FloorMarker]]:
    """A TOML file: dictionary = "DICT_4X4_50" and [[markers]] id, x, y, [z], size_m, [yaw_deg]."""
    import tomllib

    with open(path, "rb") as f:
        doc = tomllib.load(f)
    try:
        markers = [FloorMarker(**m) for m in doc["markers"]]
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: need [[markers]] tables with id, x, y, size_m (and z, yaw_deg): {exc}") from None
    return str(doc.get("dictionary", "DICT_4X4_50")), markers


def angles_from_R_wc(R_wc: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees with R_wc = Rz(yaw) B Rx(-pitch) Rz(roll)."""
    d = R_wc[:, 2]
    pitch = math.asin(float(np.clip(-d[2], -1.0, 1.0)))
    yaw = math.atan2(float(d[1]), float(d[0]))
    M = (_rz(yaw) @ _B @ _rx(-pitch)).T @ R_wc
    roll = math.atan2(float(M[1, 0]), float(M[0, 0]))
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


@dataclass
class ExtrinsicResult:
    position: np.ndarray  # (3,) camera centre in the world (m)
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    R: np.ndarray  # world -> camera (3, 3)
    t: np.ndarray  # (3,)
    marker_ids: list[int]
    floor_residual_m: np.ndarray  # (4 * markers,) per corner
    reproj_px: float  # RMS reprojection error

    @property
    def floor_rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.floor_residual_m ** 2)))


def detect_markers(image: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """ArUco markers in the image: id -> corners (4, 2) px (sub-pixel refined)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    corners, ids, _ = cv2.aruco.ArucoDetector(d, params).detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): np.asarray(c, float).reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def floor_points(px: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
                 z: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> world points (N, 3) on the planes z (N,) along their rays."""
    u = undistort_points(px, K, dist)
    rays_c = np.linalg.solve(K, np.column_stack([u, np.ones(len(u))]).T).T  # (N, 3) camera frame
    C = -R.T @ t
    d = rays_c @ R  # world directions (R^T r)
    s = (z - C[2]) / d[:, 2]
    return C + s[:, None] * d


def solve_extrinsics(image: np.ndarray, markers: list[FloorMarker], dictionary: str, K: np.ndarray,
                     dist: np.ndarray, min_markers: int = 2) -> ExtrinsicResult:
    found = detect_markers(image, dictionary)
    known = {m.id: m for m in markers}
    ids = [i for i in sorted(found) if i in known]
    if len(ids) < min_markers:
        raise ValueError(f"found markers {sorted(found)} in the image; {len(ids)} of them are surveyed "
                         f"(need {min_markers}; surveyed ids {sorted(known)})")
    obj = np.concatenate([known[i].corners() for i in ids])
    img = np.concatenate([found[i] for i in ids])
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise ValueError("solvePnP found no pose for the markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.ravel()
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    reproj = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    on_floor = floor_points(img, K, dist, R, t, obj[:, 2])
    res = np.linalg.norm(on_floor[:, :2] - obj[:, :2], axis=1)
    yaw, pitch, roll = angles_from_R_wc(R.T)
    return ExtrinsicResult(-R.T @ t, yaw, pitch, roll, R, t, ids, res, reproj)


def free_space_mask(K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int],
                    rects: np.ndarray, cell_px: int = 4) -> np.ndarray:
    """(H, W) bool: pixels whose ray meets the floor z = 0 inside a hallway rect [x0, x1, y0, y1]."""
    w, h = size
    u, v = np.meshgrid(np.arange(0, w, cell_px) + cell_px / 2, np.arange(0, h, cell_px) + cell_px / 2)
    px = np.column_stack([u.ravel(), v.ravel()])
    un = undistort_points(px, K, dist)
    rays = np.linalg.solve(K, np.column_stack([un, np.ones(len(un))]).T).T @ R  # world directions
    C = -R.T @ t
    down = rays[:, 2] < -1e-6
    s = np.where(down, -C[2] / np.where(down, rays[:, 2], -1.0), 0.0)
    xy = C[:2] + s[:, None] * rays[:, :2]
    inside = np.zeros(len(px), bool)
    for x0, x1, y0, y1 in np.asarray(rects, float).reshape(-1, 4):
        inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    small = (inside & down).reshape(u.shape).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


def overlay(image: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
            rects: np.ndarray, markers: list[FloorMarker], text: str = "") -> np.ndarray:
    """The image with the hallway's free space (rects (M, 4) [x0, x1, y0, y1] on z = 0, green tint and
    outline), the surveyed marker corners (red) and their outlines projected with the pose (BGR uint8)."""
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    rvec, _ = cv2.Rodrigues(R)
    h, w = out.shape[:2]
    mask = free_space_mask(K, dist, R, t, (w, h), rects)
    tint = out.copy()
    tint[mask] = (0, 200, 0)
    out = cv2.addWeighted(tint, 0.3, out, 0.7, 0)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (0, 255, 0), 2)
    for m in markers:
        px, _ = cv2.projectPoints(m.corners(), rvec, t, K, dist)
        px = px.reshape(-1, 2)
        cv2.polylines(out, [px.astype(np.int32)], True, (0, 0, 255), 1)
        for p in px:
            cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 4, (0, 0, 255), 1)
        cv2.putText(out, str(m.id), (int(px[0, 0]), int(px[0, 1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1)
    if text:
        cv2.putText(out, text, (10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out
