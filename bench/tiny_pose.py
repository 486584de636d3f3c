"""A tiny YOLO-pose-shaped network with the documented export layout, for tests and the detector bench.

    input (1, 3, S, S) -> 3 stride-2 conv + ReLU (16, 32, 64 ch) -> 1x1 conv to 4 + nc + 51 channels
    -> (1, 4 + nc + 51, (S / 8)^2): boxes/keypoints scaled to letterbox pixels, scores sigmoid-ed

It is not a trained detector (a real YOLO11n-pose is ~100x the compute); it
has the real head's shape so both runtimes, the export paths and the decoder
are exercised on the same weights. `export(model, dir, S)` writes
`tiny_pose.torchscript` (torch.jit.trace) and `tiny_pose.onnx` (torch.onnx.export).
"""

from __future__ import annotations

import warnings
from pathlib import Path


def make_model(n_classes: int = 2, seed: int = 0):
    import torch

    torch.manual_seed(seed)

    class TinyPose(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = torch.nn.Sequential(
                torch.nn.Conv2d(3, 16, 3, 2, 1), torch.nn.ReLU(),
                torch.nn.Conv2d(16, 32, 3, 2, 1), torch.nn.ReLU(),
                torch.nn.Conv2d(32, 64, 3, 2, 1), torch.nn.ReLU(),
                torch.nn.Conv2d(64, 4 + n_classes + 51, 1),
            )
            self.nc = n_classes

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = self.body(x).flatten(2)  # (1, C, N)
            s = float(x.shape[-1])
            box = torch.sigmoid(y[:, :4]) * s
            cls = torch.sigmoid(y[:, 4:4 + self.nc])
            kp = y[:, 4 + self.nc:].reshape(y.shape[0], 17, 3, -1)
            kp = torch.cat([torch.sigmoid(kp[:, :, :2]) * s, torch.sigmoid(kp[:, :, 2:])], dim=2)
            return torch.cat([box, cls, kp.reshape(y.shape[0], 51, -1)], dim=1)

    return TinyPose().eval()


def export(model, folder: str | Path, size: int) -> tuple[Path, Path]:
    """-> (TorchScript path, ONNX path) of the model traced at input size S."""
    import torch

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, 3, size, size)
    ts, onnx = folder / "tiny_pose.torchscript", folder / "tiny_pose.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        # the input size becomes a constant of the trace: an export is for one S, as Ultralytics' are
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.jit.trace(model, x).save(str(ts))
        torch.onnx.export(model, (x,), str(onnx), input_names=["images"], output_names=["output0"],
                          opset_version=17, dynamo=False)
    return ts, onnx
