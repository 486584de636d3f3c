"""YOLO-pose backends (Ultralytics pose-export layout): TorchScript and ONNX Runtime.

The export a node expects (what `yolo export model=yolo11n-pose.pt format=torchscript`
or `format=onnx` writes, and what the tests build from tiny models):

- one input, float32 (1, 3, S, S): RGB, values in [0, 1], S = `detector.input_size`
  (a multiple of 32; a fixed-size export must match it);
- first output (1, 4 + nc + 17 * 3, N), N anchors (8400 at S = 640): per anchor
  [cx, cy, w, h] in letterbox pixels, nc class scores (class 0 person; class 1
  robot for our bed-trained export), then 17 x (x, y, confidence) COCO-17
  keypoints in letterbox pixels, confidences already sigmoid-ed (as the
  Ultralytics export does). Extra outputs are ignored. nc is read from the row
  count (56 -> 1, 57 -> 2) unless `detector.robot_class` says it.

Decoding:

    image (H, W, 3) uint8 BGR
      -> letterbox to S x S (scale r = min(S / H, S / W), centred padding, value 114)
      -> RGB float32 / 255, (1, 3, S, S)
      -> model -> head (1, 4 + nc + 51, N)
      -> keep anchors with best class score >= conf_threshold
      -> non-maximum suppression per class (greedy, IoU > iou_threshold suppressed)
      -> unscale: p_orig = (p_letterbox - pad) / r, clipped to the image
Keypoints with confidence < keypoint_threshold are invalid. Robots get no keypoints.
torch and onnxruntime are imported lazily (only the backend in use).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edge_node.detectors.base import Detections2D


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """-> (padded (size, size, 3) uint8, scale r, (pad_x, pad_y))."""
    h, w = image.shape[:2]
    r = min(size / h, size / w)
    nw, nh = int(round(w * r)), int(round(h * r))
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
    px, py = (size - nw) / 2.0, (size - nh) / 2.0
    top, left = int(round(py - 0.1)), int(round(px - 0.1))
    out = np.full((size, size, 3), 114, dtype=np.uint8)
    out[top : top + nh, left : left + nw] = resized
    return out, r, (float(left), float(top))


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS on boxes (N, 4) [x0, y0, x1, y1]: indices kept, best score first."""
    order = np.argsort(-scores)
    keep = []
    area = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        xx0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        yy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        xx1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        yy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.maximum(xx1 - xx0, 0) * np.maximum(yy1 - yy0, 0)
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def decode_head(
    head: np.ndarray, n_classes: int, conf_threshold: float, iou_threshold: float, keypoint_threshold: float,
    scale: float, pad: tuple[float, float], image_size: tuple[int, int], camera_id: str = "", stamp: float = 0.0,
) -> Detections2D:
    """Decode a YOLO-pose head (1, 4 + nc + 51, N) or (4 + nc + 51, N) into Detections2D in
    original-image pixels (see module docstring). image_size = (width, height)."""
    a = np.asarray(head, dtype=np.float64)
    if a.ndim == 3:
        if a.shape[0] != 1:
            raise ValueError(f"YOLO head batch must be 1, got shape {a.shape}")
        a = a[0]
    c = 4 + n_classes + 17 * 3
    if a.ndim != 2 or a.shape[0] != c:
        raise ValueError(f"YOLO-pose head must have {c} = 4 + {n_classes} + 17*3 rows, got shape {a.shape}")
    a = a.T  # (N, C)
    cls_scores = a[:, 4 : 4 + n_classes]
    cls = np.argmax(cls_scores, axis=1)
    score = cls_scores[np.arange(a.shape[0]), cls]
    m = score >= conf_threshold
    a, cls, score = a[m], cls[m], score[m]
    xy, wh = a[:, 0:2], a[:, 2:4]
    boxes = np.concatenate([xy - wh / 2, xy + wh / 2], axis=1)
    keep = []
    for k in np.unique(cls):
        idx = np.flatnonzero(cls == k)
        keep.extend(idx[nms(boxes[idx], score[idx], iou_threshold)])
    keep = np.asarray(sorted(keep, key=lambda i: -score[i]), dtype=np.int64)
    a, cls, score, boxes = a[keep], cls[keep], score[keep], boxes[keep]
    kp = a[:, 4 + n_classes :].reshape(-1, 17, 3)
    w, h = image_size
    px, py = pad

    def unscale(p):
        out = p.copy()
        out[..., 0] = np.clip((p[..., 0] - px) / scale, 0, w - 1)
        out[..., 1] = np.clip((p[..., 1] - py) / scale, 0, h - 1)
        return out

    boxes = unscale(boxes.reshape(-1, 2, 2)).reshape(-1, 4)
    kxy = unscale(kp[..., :2])
    kconf = kp[..., 2]
    valid = (kconf >= keypoint_threshold) & (cls[:, None] == 0)
    return Detections2D(
        camera_id=camera_id, stamp=stamp, keypoints_px=np.where(valid[..., None], kxy, 0.0),
        keypoint_score=np.where(valid, kconf, 0.0), keypoint_valid=valid, bbox_px=boxes, score=score,
        class_id=cls.astype(np.int64),
    )


def head_classes(rows: int, robot_class: bool | None) -> int:
    """Number of classes nc of a head with `rows` = 4 + nc + 51 rows (checked against robot_class)."""
    nc = rows - 4 - 17 * 3
    if nc not in (1, 2):
        raise ValueError(f"YOLO-pose head has {rows} rows; expected 56 (person) or 57 (person, robot) "
                         f"= 4 box + nc classes + 17*3 keypoints")
    if robot_class is not None and nc != (2 if robot_class else 1):
        raise ValueError(f"detector.robot_class = {str(robot_class).lower()} but the model's head has {rows} rows "
                         f"= {nc} class(es); set robot_class = {str(nc == 2).lower()} or leave it unset")
    return nc


def preprocess(img: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """BGR (H, W, 3) uint8 -> (input (1, 3, S, S) float32 RGB in [0, 1], r, pad)."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected a (H, W, 3) uint8 BGR image, got {img.shape} {img.dtype}")
    boxed, r, pad = letterbox(img, size)
    x = np.ascontiguousarray(boxed[..., ::-1].transpose(2, 0, 1), dtype=np.float32)[None] / np.float32(255.0)
    return x, r, pad


class _YoloPose:
    """Shared decode of both runtimes; subclasses set `_run(x) -> head ndarray`."""

    def __init__(self, model_path: str | Path, *, input_size: int = 640, conf_threshold: float = 0.25,
                 iou_threshold: float = 0.5, keypoint_threshold: float = 0.3, robot_class: bool | None = None,
                 camera_id: str = "", device: str = "cpu", threads: int = 0) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"{self.KIND} model {path} does not exist (perception.detector.model_path)")
        self.path = path
        self.size = input_size
        self.conf = conf_threshold
        self.iou = iou_threshold
        self.kth = keypoint_threshold
        self.robot_class = robot_class
        self.n_classes = None if robot_class is None else (2 if robot_class else 1)
        self.camera_id = camera_id
        self.device = device
        self.threads = threads

    def infer(self, x: np.ndarray) -> np.ndarray:
        """Raw head (1, 4 + nc + 51, N) float for the input x (1, 3, S, S)."""
        head = self._run(x)
        if self.n_classes is None or head.shape[-2] != 4 + self.n_classes + 51:
            self.n_classes = head_classes(int(head.shape[-2]), self.robot_class)
        return head

    def detect(self, image_or_frame: np.ndarray, stamp: float) -> Detections2D:
        img = np.asarray(image_or_frame)
        x, r, pad = preprocess(img, self.size)
        head = self.infer(x)
        return decode_head(head, self.n_classes, self.conf, self.iou, self.kth, r, pad,
                           (img.shape[1], img.shape[0]), self.camera_id, stamp)


class TorchScriptPoseDetector(_YoloPose):
    """KeypointDetector running a TorchScript YOLO-pose export (torch.jit.load) on BGR images."""

    KIND = "TorchScript"

    def __init__(self, model_path: str | Path, **kw) -> None:
        super().__init__(model_path, **kw)
        try:
            import torch
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("the torchscript detector needs torch: pip install 'sap-cope[torch]'") from exc
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError(f"detector.device = {self.device!r} but torch sees no CUDA device")
        if self.threads:
            torch.set_num_threads(self.threads)
        self._torch = torch
        try:
            self.model = torch.jit.load(str(self.path), map_location=self.device).eval()
        except RuntimeError as exc:
            raise ValueError(f"{self.path} is not a loadable TorchScript model: {str(exc).splitlines()[0]}") from None

    def _run(self, x: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            out = self.model(torch.from_numpy(x).to(self.device))
        if isinstance(out, (list, tuple)):
            out = out[0]
        return out.detach().cpu().numpy()


class OnnxPoseDetector(_YoloPose):
    """KeypointDetector running an ONNX YOLO-pose export with ONNX Runtime on BGR images."""

    KIND = "ONNX"

    def __init__(self, model_path: str | Path, **kw) -> None:
        super().__init__(model_path, **kw)
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("the onnx detector needs onnxruntime: pip install 'sap-cope[onnx]'") from exc
        providers = ["CPUExecutionProvider"]
        if self.device.startswith("cuda"):
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise RuntimeError(f"detector.device = {self.device!r} but this onnxruntime has no CUDA provider "
                                   f"(it has {ort.get_available_providers()}); install onnxruntime-gpu")
            dev = int(self.device.partition(":")[2] or 0)
            providers = [("CUDAExecutionProvider", {"device_id": dev}), "CPUExecutionProvider"]
        opts = ort.SessionOptions()
        if self.threads:
            opts.intra_op_num_threads = self.threads
        # no busy-waiting pool threads: the node's grab threads and kernels share the CPU
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=providers)
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own untyped errors
            raise ValueError(f"{self.path} is not a loadable ONNX model: {str(exc).splitlines()[0]}") from None
        self.input_name = self.session.get_inputs()[0].name

    def _run(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.session.run(None, {self.input_name: x})[0])


def load_pose_detector(cfg, camera_id: str = ""):
    """The configured real backend (cfg: DetectorConfig with backend 'torchscript' or 'onnx')."""
    cls = {"torchscript": TorchScriptPoseDetector, "onnx": OnnxPoseDetector}[cfg.backend]
    return cls(cfg.model_path, input_size=cfg.input_size, conf_threshold=cfg.conf_threshold,
               iou_threshold=cfg.iou_threshold, keypoint_threshold=cfg.keypoint_threshold,
               robot_class=cfg.robot_class, camera_id=camera_id, device=cfg.device, threads=cfg.threads)
