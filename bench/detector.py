"""`sapcope bench detector`: the YOLO-pose backends on CPU, TorchScript vs ONNX Runtime.

The same weights (`bench.tiny_pose`, the documented export layout, traced at
each input size S) run through `TorchScriptPoseDetector` and
`OnnxPoseDetector` on a 1280x720 image; inference calls of the two runtimes
alternate, so machine load hits both alike. Rows per (backend, S, threads):
p50 / p90 of the model call and of the whole `detect` (letterbox + model +
decode) in ms, and the largest head difference between the runtimes. The
model is tiny (a few MFLOPs): the ratio says how the runtimes' overheads
compare, not what a trained YOLO11n-pose costs; rerun with a real export via
`--torchscript/--onnx` for that.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def measure(ts_path: Path, onnx_path: Path, size: int, threads: int, n: int, log=print) -> list[dict]:
    from bench.common import percentiles
    from edge_node.detectors.yolo_pose import OnnxPoseDetector, TorchScriptPoseDetector, preprocess

    img = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    dets = {"torchscript": TorchScriptPoseDetector(ts_path, input_size=size, threads=threads),
            "onnx": OnnxPoseDetector(onnx_path, input_size=size, threads=threads)}
    x, _, _ = preprocess(img, size)
    heads = {k: d.infer(x) for k, d in dets.items()}
    diff = float(np.max(np.abs(heads["torchscript"] - heads["onnx"])))
    for d in dets.values():
        for _ in range(3):
            d.detect(img, 0.0)
    t_inf = {k: [] for k in dets}
    t_det = {k: [] for k in dets}
    for i in range(n):
        for k, d in dets.items():
            t0 = time.perf_counter()
            d.infer(x)
            t1 = time.perf_counter()
            d.detect(img, 0.0)
            t2 = time.perf_counter()
            t_inf[k].append((t1 - t0) * 1e3)
            t_det[k].append((t2 - t1) * 1e3)
        if (i + 1) % max(1, n // 4) == 0:
            log(f"  S={size} threads={threads}: {i + 1}/{n}")
    rows = []
    for k in dets:
        p50, p90 = percentiles(t_inf[k], 50, 90)
        d50, d90 = percentiles(t_det[k], 50, 90)
        rows.append({"backend": k, "input_size": size, "threads": threads, "n": n, "infer_p50_ms": p50,
                     "infer_p90_ms": p90, "detect_p50_ms": d50, "detect_p90_ms": d90, "max_head_diff": diff})
    return rows


def main(argv: list[str] | None = None) -> int:
    from bench.common import print_rows, write_json
    from bench.tiny_pose import export, make_model

    ap = argparse.ArgumentParser(prog="sapcope bench detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[320, 640])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("-n", type=int, default=40, help="timed calls per backend and setting")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            ts, onnx = export(make_model(), Path(tmp) / str(size), size)
            for threads in args.threads:
                rows += measure(ts, onnx, size, threads, args.n, log=lambda s: print(s, file=sys.stderr, flush=True))
    write_json("detector", rows, args.json)
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
