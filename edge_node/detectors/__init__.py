"""Keypoint detector backends behind one protocol (`base.KeypointDetector`).

The real backends (TorchScript, ONNX YOLO-pose) are built here; the simulated
one (`perception.detector.backend = "sim"`) belongs to the simulator
(`sim.detector_noise.SimKeypointDetector`, driven by `sim.edge_source`).
"""

from __future__ import annotations

from edge_node.detectors.base import PERSON, ROBOT, Detections2D, KeypointDetector
from edge_node.detectors.yolo_pose import load_pose_detector
from schemas.config.perception import DetectorConfig
from schemas.config.sensors import CameraConfig

__all__ = ["PERSON", "ROBOT", "Detections2D", "KeypointDetector", "make_detector"]


def make_detector(cfg: DetectorConfig, camera: CameraConfig) -> KeypointDetector:
    """The configured real backend for one camera ('torchscript' or 'onnx')."""
    if cfg.backend == "sim":
        raise ValueError("detector.backend = 'sim' is the simulator's detector: run the node through `sapcope edge`, "
                         "which plugs in the simulated frame source (sim.edge_source)")
    return load_pose_detector(cfg, camera.id)
