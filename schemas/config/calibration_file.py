"""Camera calibration files a site may name, and the site's relative paths.

A camera table may say ``calibration = "cams/isn1_left.yaml"`` instead of (or
beside) typing its intrinsics. Two formats are read:

- OpenCV `FileStorage` YAML (``%YAML:1.0`` first, or ``!!opencv-matrix`` values), as written by
  OpenCV's calibration samples and by ``sapcope calibrate intrinsics --yaml``:
  ``camera_matrix`` (3x3 ``!!opencv-matrix``), ``distortion_coefficients``
  (1x5, 1x4, 1x8 ... in OpenCV order k1 k2 p1 p2 [k3 ...]), ``image_width``,
  ``image_height`` (``K``/``D``/``cameraMatrix``/``distCoeffs`` are accepted too);
- ROS ``camera_info`` YAML (camera_calibration's ``ost.yaml``):
  ``image_width``, ``image_height``, ``camera_matrix: {rows, cols, data}``,
  ``distortion_model: plumb_bob | rational_polynomial``,
  ``distortion_coefficients: {rows, cols, data}``.

The file gives ``resolution, fx, fy, cx, cy, k1, k2, p1, p2, k3``. The site
model is the 5-coefficient Brown-Conrady one: higher coefficients must be 0,
and fisheye/equidistant models are refused. A key given both in the table and
in the file must agree (to 1e-9), otherwise the load fails naming both.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import ConfigError

INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def is_file_source(source: str) -> bool:
    """A camera source that names a file (not a device index or a URL)."""
    return not (source.isdigit() or "://" in source or source.startswith("/dev/"))


def resolve_site_paths(data: dict[str, Any], base: Path) -> None:
    """Relative paths of a raw site dict -> absolute, against `base` (the site file's folder)."""

    def fix(table: Any, key: str, test=lambda s: True) -> None:
        if isinstance(table, dict) and isinstance(table.get(key), str) and test(table[key]):
            p = Path(table[key]).expanduser()
            if not p.is_absolute():
                table[key] = str((base / p).resolve())

    fix(data.get("zenoh"), "config_file")
    fix(data.get("central"), "command_key")
    fix(data.get("bridge"), "command_public_key")
    fix((data.get("perception") or {}).get("detector") if isinstance(data.get("perception"), dict) else None,
        "model_path")
    for node in data.get("nodes", []) if isinstance(data.get("nodes"), list) else []:
        if not isinstance(node, dict):
            continue
        for cam in node.get("cameras", []) if isinstance(node.get("cameras"), list) else []:
            fix(cam, "source", is_file_source)
            fix(cam, "calibration")
        fix(node.get("lidar"), "replay")


def _matrix(value: Any, name: str, path: Path) -> np.ndarray:
    """A ROS {rows, cols, data} map or a plain list -> float array."""
    if isinstance(value, dict) and "data" in value:
        a = np.asarray(value["data"], dtype=float)
        if "rows" in value and "cols" in value:
            a = a.reshape(int(value["rows"]), int(value["cols"]))
        return a
    if isinstance(value, (list, tuple)):
        return np.asarray(value, dtype=float)
    raise ConfigError(f"calibration file {path}: {name} is not a matrix")


def _read_opencv(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ConfigError(f"calibration file {path}: OpenCV cannot read it")
    try:
        def node(*names):
            for n in names:
                nd = fs.getNode(n)
                if not nd.empty():
                    return nd
            return None

        k_node = node("camera_matrix", "cameraMatrix", "K")
        d_node = node("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        if k_node is None or d_node is None:
            raise ConfigError(f"calibration file {path}: needs camera_matrix and distortion_coefficients")
        K = np.asarray(k_node.mat(), dtype=float)
        D = np.asarray(d_node.mat(), dtype=float).ravel()
        w, h = node("image_width"), node("image_height")
        size = (int(w.real()), int(h.real())) if w is not None and h is not None else None
    finally:
        fs.release()
    return K, D, size


def _read_ros(path: Path, text: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"calibration file {path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict) or "camera_matrix" not in doc:
        raise ConfigError(f"calibration file {path}: not a ROS camera_info YAML (no camera_matrix)")
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in ("plumb_bob", "rational_polynomial"):
        raise ConfigError(f"calibration file {path}: distortion_model {model!r} is not supported "
                          "(the site uses OpenCV's k1 k2 p1 p2 k3: plumb_bob)")
    K = _matrix(doc["camera_matrix"], "camera_matrix", path).reshape(3, 3)
    D = _matrix(doc.get("distortion_coefficients", [0.0] * 5), "distortion_coefficients", path).ravel()
    size = (int(doc["image_width"]), int(doc["image_height"])) if "image_width" in doc and "image_height" in doc \
        else None
    return K, D, size


def read_config_text(path: Path, what: str) -> str:
    """The UTF-8 text of a config file; ConfigError naming ``what`` and the path if it is missing or unreadable."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc}") from None


def read_calibration(path: str | Path) -> dict[str, Any]:
    """An OpenCV or ROS calibration YAML -> camera-table values (see module docstring)."""
    path = Path(path)
    text = read_config_text(path, "calibration file")
    opencv = text.lstrip().startswith("%YAML:") or "!!opencv-matrix" in text
    K, D, size = _read_opencv(path) if opencv else _read_ros(path, text)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not np.all(np.isfinite(D)):
        raise ConfigError(f"calibration file {path}: camera_matrix must be a finite 3x3, got shape {K.shape}")
    if D.size < 4 or np.any(D[5:] != 0):
        raise ConfigError(f"calibration file {path}: need 4 or 5 distortion coefficients k1 k2 p1 p2 [k3] "
                          f"(higher-order terms must be 0), got {D.size}: {D.tolist()}")
    d = np.zeros(5)
    d[: min(5, D.size)] = D[:5]
    out: dict[str, Any] = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                           "k1": d[0], "k2": d[1], "p1": d[2], "p2": d[3], "k3": d[4]}
    out = {k: float(v) for k, v in out.items()}
    if size is not None:
        out["resolution"] = [size[0], size[1]]
    return out


def import_calibration_files(data: dict[str, Any], origin: str) -> None:
    """Fill each camera table that names a ``calibration`` file with the file's values."""
    nodes = data.get("nodes")
    for ni, node in enumerate(nodes if isinstance(nodes, list) else []):
        cams = node.get("cameras") if isinstance(node, dict) else None
        for ci, cam in enumerate(cams if isinstance(cams, list) else []):
            if not isinstance(cam, dict) or not isinstance(cam.get("calibration"), str):
                continue
            where = f"nodes[{ni}].cameras[{ci}].calibration"
            try:
                values = read_calibration(cam["calibration"])
            except ConfigError as exc:
                raise ConfigError(f"{origin}: {where}: {exc}") from None
            for key, value in values.items():
                if key not in cam:
                    cam[key] = value
                    continue
                given = cam[key]
                same = (list(given) == list(value)) if key == "resolution" else \
                    isinstance(given, (int, float)) and math.isclose(float(given), value, rel_tol=1e-9, abs_tol=1e-9)
                if not same:
                    raise ConfigError(f"{origin}: nodes[{ni}].cameras[{ci}].{key} = {given!r} disagrees with "
                                      f"{value!r} from its calibration file {cam['calibration']}; remove one")
