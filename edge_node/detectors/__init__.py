"""Keypoint detector backends behind one protocol (`base.KeypointDetector`)."""

from __future__ import annotations

from edge_node.detectors.base import PERSON, ROBOT, Detections2D, KeypointDetector
from schemas.config.perception import DetectorConfig, SimNoiseConfig
from schemas.config.sensors import CameraConfig

__all__ = ["PERSON", "ROBOT", "Detections2D", "KeypointDetector", "make_detector"]


def make_detector(cfg: DetectorConfig, camera: CameraConfig, noise: SimNoiseConfig, seed: int = 0) -> KeypointDetector:
    """The configured backend for one camera ('sim', 'torchscript' or 'onnx')."""
    if cfg.backend == "sim":
        from edge_node.detectors.sim import SimDetector

        return SimDetector(camera, noise, seed)
    from edge_node.detectors.yolo_pose import load_pose_detector

    return load_pose_detector(cfg, camera.id)
