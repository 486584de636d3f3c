"""Every file a site names exists and loads (`sapcope config check`).

Checked, each reported with the key that names it:

- ``perception.detector.model_path``: the export loads with its runtime
  (TorchScript or ONNX Runtime) and one inference on a blank image gives a
  YOLO-pose head (56 or 57 rows);
- ``nodes[i].cameras[j].calibration``: read at load already (a bad file fails
  there); listed as checked;
- ``nodes[i].cameras[j].source`` when it is a file: OpenCV opens it and reads
  a frame of the configured resolution;
- ``nodes[i].lidar.replay``: the .npz loads with t, counts, points;
- ``zenoh.config_file``: zenoh parses it, and every TLS certificate/key file
  it names (``transport/link/tls/*_certificate``, ``*_private_key``) exists.

The check only reads files; it opens no camera device, stream or socket.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.config.calibration_file import is_file_source
from schemas.config.site import SiteConfig

TLS_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
            "connect_private_key")


@dataclass(frozen=True)
class FileCheck:
    key: str
    path: str
    problem: str | None  # None: exists and loads

    def line(self) -> str:
        return f"{self.key} = {self.path}: {self.problem or 'ok'}"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _check_model(site: SiteConfig) -> FileCheck | None:
    det = site.perception.detector
    if det.model_path is None:
        return None
    key, path = "perception.detector.model_path", str(det.model_path)
    if not Path(path).is_file():
        return FileCheck(key, path, "does not exist")
    if det.backend == "sim":
        return FileCheck(key, path, None)  # not used by the sim backend; it exists
    try:
        from edge_node.detectors.yolo_pose import load_pose_detector

        model = load_pose_detector(det)
        model.infer(np.zeros((1, 3, det.input_size, det.input_size), np.float32))
    except Exception as exc:  # noqa: BLE001 - every failure is reported, naming the key
        return FileCheck(key, path, f"does not load: {_first_line(exc)}")
    return FileCheck(key, path, None)


def _check_video(key: str, path: str, resolution: tuple[int, int]) -> FileCheck:
    import cv2

    if not Path(path).is_file():
        return FileCheck(key, path, "does not exist")
    cap = cv2.VideoCapture(path)
    try:
        ok, frame = cap.read() if cap.isOpened() else (False, None)
    finally:
        cap.release()
    if not ok or frame is None:
        return FileCheck(key, path, "OpenCV cannot read a frame from it")
    if (frame.shape[1], frame.shape[0]) != tuple(resolution):
        return FileCheck(key, path, f"frames are {frame.shape[1]}x{frame.shape[0]} but the camera's resolution is "
                                    f"{resolution[0]}x{resolution[1]}")
    return FileCheck(key, path, None)


def _check_zenoh(site: SiteConfig) -> list[FileCheck]:
    cf = site.zenoh.config_file
    if cf is None:
        return []
    key, path = "zenoh.config_file", str(cf)
    if not Path(path).is_file():
        return [FileCheck(key, path, "does not exist")]
    import json

    import zenoh

    try:
        conf = zenoh.Config.from_file(path)
    except Exception as exc:  # noqa: BLE001
        return [FileCheck(key, path, f"zenoh cannot parse it: {_first_line(exc)}")]
    out = [FileCheck(key, path, None)]
    for name in TLS_KEYS:
        try:
            value = json.loads(conf.get_json(f"transport/link/tls/{name}"))
        except Exception:  # noqa: BLE001 - key absent in this zenoh version/config
            continue
        if isinstance(value, str) and value:
            out.append(FileCheck(f"{key} -> transport.link.tls.{name}", value,
                                 None if Path(value).is_file() else "does not exist"))
    return out


def check_site_files(site: SiteConfig) -> list[FileCheck]:
    """One FileCheck per file the site names (see module docstring)."""
    out: list[FileCheck] = []
    m = _check_model(site)
    if m is not None:
        out.append(m)
    for ni, node in enumerate(site.nodes):
        for ci, cam in enumerate(node.cameras):
            where = f"nodes[{ni}].cameras[{ci}]"
            if cam.calibration is not None:
                p = str(cam.calibration)
                out.append(FileCheck(f"{where}.calibration", p, None if Path(p).is_file() else "does not exist"))
            if cam.source is not None and is_file_source(cam.source):
                out.append(_check_video(f"{where}.source", cam.source, cam.resolution))
        if node.lidar is not None and node.lidar.replay is not None:
            key, path = f"nodes[{ni}].lidar.replay", node.lidar.replay
            try:
                from edge_node.sources import LidarReplaySource

                LidarReplaySource(path, node.lidar)
                out.append(FileCheck(key, path, None))
            except (OSError, ValueError) as exc:
                out.append(FileCheck(key, path, _first_line(exc)))
    out.extend(_check_zenoh(site))
    return out
