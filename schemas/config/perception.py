"""Perception configuration of the edge nodes (and of the CL's pose solver).

Reference values of the simulated keypoint detector come from issue 3:
sigma = 1.5 px + 2 % of the person's box height, 8 % of joints dropped,
occlusion by other people and the image bounds, 2 % left/right swaps, 3 %
missed people, occasional false people.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from schemas.config.base import Section


class DetectorConfig(Section):
    """Which keypoint detector backend runs on the node.

    The real backends take a YOLO-pose export with the Ultralytics head layout
    (documented in `edge_node.detectors.yolo_pose`): input (1, 3, S, S) RGB in
    [0, 1], output (1, 4 + nc + 17*3, N). A stock COCO pose export has nc = 1
    (person); our bed-trained export has nc = 2 (person, robot). `robot_class`
    unset reads nc from the head's row count (56 -> 1, 57 -> 2).
    """

    backend: Literal["sim", "torchscript", "onnx"] = Field(
        "sim", description="'sim': simulated detector on world truth; 'torchscript' / 'onnx': YOLO-pose export "
        "run by torch / ONNX Runtime"
    )
    model_path: Path | None = Field(
        None, description="the export (.torchscript / .onnx); relative to the site file's folder"
    )
    device: str = Field("cpu", description="where the model runs: 'cpu', 'cuda' or 'cuda:N'")
    threads: int = Field(0, ge=0, le=256, description="CPU threads of the runtime (0: the runtime's default)")
    input_size: int = Field(640, ge=32, le=4096, description="letterbox square input size (px), multiple of 32")
    conf_threshold: float = Field(0.25, ge=0, le=1, description="minimum box confidence")
    iou_threshold: float = Field(0.5, gt=0, le=1, description="NMS IoU threshold")
    keypoint_threshold: float = Field(0.3, ge=0, le=1, description="keypoints below this score are invalid")
    robot_class: bool | None = Field(
        None, description="the model has a second class 'robot' after 'person' (unset: read from the head)"
    )

    @model_validator(mode="after")
    def _model_path_needed(self) -> "DetectorConfig":
        if self.backend != "sim" and self.model_path is None:
            raise ValueError(f"detector.backend = {self.backend!r} needs detector.model_path (the exported model file)")
        if self.input_size % 32:
            raise ValueError(f"detector.input_size={self.input_size} must be a multiple of 32")
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ValueError(f"detector.device = {self.device!r} must be 'cpu', 'cuda' or 'cuda:N'")
        return self


class CaptureConfig(Section):
    """How a real node reads its cameras (`edge_node.capture`)."""

    grab_thread: bool = Field(
        True, description="one grab thread per camera keeps only the newest frame (false: read in the node loop, "
        "which hands over old buffered frames; kept only to measure the difference)"
    )
    fail_after_s: float = Field(1.0, gt=0, description="a camera with no new frame for this long is 'failed'")
    retry_min_s: float = Field(0.25, gt=0, description="first reopen delay of a failed camera (s), doubled each try")
    retry_max_s: float = Field(2.0, gt=0, description="longest reopen delay (s)")
    open_timeout_s: float = Field(2.0, gt=0, description="stream open timeout given to OpenCV's FFmpeg backend (s)")
    read_timeout_s: float = Field(1.0, gt=0, description="stream read timeout given to OpenCV's FFmpeg backend (s)")
    loop_files: bool = Field(True, description="a video-file source is replayed at its frame rate, looped at the end")

    @model_validator(mode="after")
    def _retry_order(self) -> "CaptureConfig":
        if self.retry_min_s > self.retry_max_s:
            raise ValueError(f"capture.retry_min_s={self.retry_min_s} must not exceed retry_max_s={self.retry_max_s}")
        return self


class SimNoiseConfig(Section):
    """Noise model of the simulated keypoint detector (reference values of issue 3)."""

    px_sigma_base: float = Field(1.5, ge=0, description="per-joint pixel noise: constant part (px)")
    px_sigma_box_frac: float = Field(0.02, ge=0, le=0.5, description="per-joint pixel noise: fraction of box height")
    drop_rate: float = Field(0.08, ge=0, le=1, description="probability that a visible joint is not reported")
    occlusion: bool = Field(True, description="drop joints hidden by other people's bodies")
    lr_swap_rate: float = Field(0.02, ge=0, le=1, description="probability that a person view is left/right mirrored")
    miss_rate: float = Field(0.03, ge=0, le=1, description="probability that a visible person is not detected")
    false_person_rate: float = Field(
        0.02, ge=0, le=10, description="expected false people per camera frame (Poisson mean)"
    )
    min_visible_joints: int = Field(5, ge=1, le=17, description="people with fewer visible joints are not reported")
    min_box_height_px: float = Field(40.0, ge=0, description="people smaller than this in the image are not reported")
    box_pad_frac: float = Field(0.08, ge=0, le=1, description="box padding around the keypoints, fraction of height")
    robot_height_m: float = Field(0.7, gt=0, description="height of the bed's 3-D box for robot boxes (m)")
    robot_box_sigma_px: float = Field(3.0, ge=0, description="robot box corner noise (px)")
    px_tail_dof: float = Field(
        0.0, ge=0, le=1000, description="0: Gaussian pixel noise; > 0: Student-t with this many degrees of freedom "
        "and scale sigma (heavier tails; variance sigma^2 dof / (dof - 2))"
    )
    outlier_joint_rate: float = Field(
        0.0, ge=0, le=1, description="probability that a reported joint lands on a wrong spot (a gross outlier)"
    )
    outlier_box_frac: float = Field(
        0.25, ge=0, le=2, description="a gross outlier is displaced uniformly up to this fraction of the box height"
    )


class BackprojectConfig(Section):
    """Back-projection at prior heights (paper eqs. 1-6)."""

    px_sigma_base: float = Field(1.5, gt=0, description="assumed keypoint pixel sigma: constant part (px)")
    px_sigma_box_frac: float = Field(0.02, ge=0, le=0.5, description="assumed pixel sigma: fraction of box height")
    stature_prior_m: float = Field(1.70, ge=1.0, le=2.3, description="population mean stature (m)")
    stature_sd_m: float = Field(0.09, ge=0, le=0.5, description="population stature sd (m)")
    stature_est_sd_m: float = Field(
        0.04, gt=0, le=0.5, description="sd of the stature estimated per view from its feet and head (m)"
    )
    estimate_stature: bool = Field(True, description="estimate each person's stature from its view geometry")


class MLEConfig(Section):
    """Pose MLE (paper eq. 7)."""

    max_iter: int = Field(50, ge=1, le=1000, description="damped Newton iterations at most")
    tol: float = Field(1e-9, gt=0, description="relative cost decrease / step tolerance")
    bone_sigma_frac: float = Field(0.05, ge=0, le=1, description="bone length sd as a fraction of its length")
    bone_sigma_min_m: float = Field(0.015, gt=0, description="bone length sd floor (m)")
    unobserved_sigma_m: float = Field(
        0.5, gt=0, description="weak prior (m) around the start for joints that no view or LiDAR observed"
    )


class LidarPerceptionConfig(Section):
    """LiDAR ROI filter, clustering and joint constraints."""

    z_min_m: float = Field(0.15, description="ROI: lowest point height (removes the floor)")
    z_max_m: float = Field(2.3, description="ROI: highest point height")
    wall_margin_m: float = Field(0.08, ge=0, description="ROI: points closer than this to a wall are removed")
    cluster_base_m: float = Field(0.22, gt=0, description="single-linkage merge distance at short range (m)")
    cluster_spacing_factor: float = Field(
        2.5, gt=0, description="merge distance >= this x the scan's point spacing at the points' range"
    )
    min_points: int = Field(4, ge=1, description="smaller clusters are noise")
    max_person_extent_m: float = Field(1.2, gt=0, description="clusters wider than this are not people")
    assoc_min_inside: float = Field(0.4, ge=0, le=1, description="min fraction of cluster points inside the box")
    assoc_gate_m: float = Field(0.9, gt=0, description="max horizontal distance cluster vs camera estimate (m)")
    band_half_m: float = Field(0.12, gt=0, description="height band around a joint for its LiDAR constraint (m)")
    surface_offset_m: float = Field(0.10, ge=0, description="joint centre lies this far behind the seen surface (m)")
    sigma_range_m: float = Field(0.05, gt=0, description="constraint sd along the LiDAR ray (m)")
    sigma_lateral_m: float = Field(0.20, gt=0, description="constraint sd across the ray, horizontal (m)")
    sigma_vertical_m: float = Field(0.5, gt=0, description="constraint sd vertical (m)")

    @model_validator(mode="after")
    def _z_order(self) -> "LidarPerceptionConfig":
        if self.z_min_m >= self.z_max_m:
            raise ValueError(f"lidar.z_min_m={self.z_min_m} must be below lidar.z_max_m={self.z_max_m}")
        return self


class PerceptionConfig(Section):
    """Everything the edge node's perception pipeline is tuned by."""

    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    capture: CaptureConfig = Field(default_factory=CaptureConfig)
    sim_noise: SimNoiseConfig = Field(default_factory=SimNoiseConfig)
    backproject: BackprojectConfig = Field(default_factory=BackprojectConfig)
    mle: MLEConfig = Field(default_factory=MLEConfig)
    lidar: LidarPerceptionConfig = Field(default_factory=LidarPerceptionConfig)
    view_gate_m: float = Field(0.8, gt=0, description="same person in two cameras of a node if closer than this (m)")
    max_range_m: float = Field(14.0, gt=0, description="people farther than this from every camera are not reported")
    use_lidar: bool = Field(True, description="use the LiDAR constraints in the pose MLE")
