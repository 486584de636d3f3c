"""Intrinsic calibration from ChArUco board views (OpenCV's aruco module).

Per image: `CharucoDetector.detectBoard` finds the ArUco markers and
interpolates the chessboard corners; `board.matchImagePoints` pairs them with
the board's 3-D corner positions. Over all images with >= `min_corners`
corners, `cv2.calibrateCamera` fits K and the 5-coefficient Brown-Conrady
distortion (k1 k2 p1 p2 k3, the site's model) by minimising the reprojection
error

    sum_i sum_j || u_ij - project(K, dist, R_i, t_i, X_j) ||^2

Per-image RMS reprojection errors (px) are reported so a technician can drop
blurred or mis-detected views (`max_image_rms_px` drops them and refits once).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (x, y), square and marker side (m), ArUco dictionary name."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def board(self):
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100, DICT_4X4_50)")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m, d)

    def image(self, px_per_square: int = 100, margin_px: int = 0) -> np.ndarray:
        """The board drawn by OpenCV, (squares_y * px, squares_x * px) uint8."""
        w, h = self.squares[0] * px_per_square, self.squares[1] * px_per_square
        return self.board().generateImage((w + 2 * margin_px, h + 2 * margin_px), marginSize=margin_px)


@dataclass
class IntrinsicResult:
    """K (3, 3), dist (5,), image size (W, H), RMS over all corners and per image (px)."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    rms_px: float
    image_rms_px: list[float | None]  # None: not used (too few corners or dropped)
    used: list[bool] = field(default_factory=list)


def detect_corners(image: np.ndarray, spec: BoardSpec, board=None) -> tuple[np.ndarray, np.ndarray]:
    """-> (object points (M, 3) board frame, image points (M, 2) px) of the interpolated ChArUco corners."""
    board = board or spec.board()
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    det = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None or len(ids) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    obj, img = board.matchImagePoints(corners, ids)
    return np.asarray(obj, float).reshape(-1, 3), np.asarray(img, float).reshape(-1, 2)


def calibrate(images: list[np.ndarray], spec: BoardSpec, min_corners: int = 8,
              max_image_rms_px: float | None = None) -> IntrinsicResult:
    """Calibrate from board views (see module docstring). ValueError if fewer than 3 views are usable."""
    if not images:
        raise ValueError("no images given")
    board = spec.board()
    h, w = images[0].shape[:2]
    views = []
    for img in images:
        if img.shape[:2] != (h, w):
            raise ValueError(f"all images must be {w}x{h}, got {img.shape[1]}x{img.shape[0]}")
        views.append(detect_corners(img, spec, board))
    use = [o.shape[0] >= min_corners for o, _ in views]
    for _ in range(2):
        idx = [i for i, u in enumerate(use) if u]
        if len(idx) < 3:
            raise ValueError(f"only {len(idx)} of {len(images)} images show >= {min_corners} board corners; "
                             "need 3 or more (more, tilted views give a better fit)")
        obj = [views[i][0].astype(np.float32) for i in idx]
        img = [views[i][1].astype(np.float32) for i in idx]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (w, h), None, None)
        per = [None] * len(images)
        for k, i in enumerate(idx):
            proj, _ = cv2.projectPoints(obj[k].astype(float), rvecs[k], tvecs[k], K, dist)
            per[i] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img[k]) ** 2, axis=1))))
        if max_image_rms_px is None or all(p is None or p <= max_image_rms_px for p in per):
            break
        use = [u and per[i] is not None and per[i] <= max_image_rms_px for i, u in enumerate(use)]
    d = np.zeros(5)
    flat = np.asarray(dist, float).ravel()
    d[: min(5, flat.size)] = flat[:5]
    return IntrinsicResult(np.asarray(K, float), d, (w, h), float(rms), per, use)


def read_video_frames(path: str, every: int = 10, limit: int = 60) -> list[np.ndarray]:
    """Every `every`-th frame of a video (at most `limit`)."""
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open video {path}")
    out, i = [], 0
    while len(out) < limit:
        ok, frame = cap.read()
        if not ok:
            break
        if i % every == 0:
            out.append(frame)
        i += 1
    cap.release()
    return out


def write_opencv_yaml(path: str, result: IntrinsicResult) -> None:
    """OpenCV FileStorage YAML: camera_matrix, distortion_coefficients, image_width/height, rms."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(result.size[0]))
    fs.write("image_height", int(result.size[1]))
    fs.write("camera_matrix", result.K)
    fs.write("distortion_coefficients", result.dist.reshape(1, 5))
    fs.write("rms_reprojection_error_px", float(result.rms_px))
    fs.release()
