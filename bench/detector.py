"""`sapcope bench detector`: the YOLO-pose backends on CPU, TorchScript vs ONNX Runtime.

The same weights (`bench.tiny_pose`, the documented export layout, traced at
each input size S) run through `TorchScriptPoseDetector` and
`OnnxPoseDetector` on a 1280x720 image. Each (backend, S, threads) runs in a
fresh process of its own (so one runtime's thread pool cannot spin against
the other's), in `--rounds` alternating rounds (A B A B: load drifts hit both);
a row gives the median over rounds of each round's p50 and p90, of the model
call and of the whole `detect` (letterbox + model + decode), in ms, and the
largest head difference between the runtimes. The model is tiny (~70 MFLOP at
S = 320): the ratio says how the runtimes compare on a conv head like
YOLO's, not what a trained YOLO11n-pose costs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def _worker(backend: str, path: str, size: int, threads: int, n: int) -> dict:
    """Time one backend in this process -> {"infer": [ms], "detect": [ms], "head": list}."""
    from edge_node.detectors.yolo_pose import OnnxPoseDetector, TorchScriptPoseDetector, preprocess

    cls = TorchScriptPoseDetector if backend == "torchscript" else OnnxPoseDetector
    det = cls(path, input_size=size, threads=threads)
    img = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    x, _, _ = preprocess(img, size)
    head = det.infer(x)
    for _ in range(5):
        det.detect(img, 0.0)
    inf, dt = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        det.infer(x)
        t1 = time.perf_counter()
        det.detect(img, 0.0)
        inf.append((t1 - t0) * 1e3)
        dt.append((time.perf_counter() - t1) * 1e3)
    return {"infer": inf, "detect": dt, "head": head[0, :, :64].tolist()}


def _run_worker(backend: str, path: Path, size: int, threads: int, n: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "bench.detector", "--worker", backend, str(path), str(size),
                          str(threads), str(n)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(paths: dict[str, Path], size: int, threads: int, n: int, rounds: int, log=print) -> list[dict]:
    from bench.common import percentiles

    res = {k: [] for k in paths}
    for r in range(rounds):
        for k, path in paths.items():
            res[k].append(_run_worker(k, path, size, threads, n))
        log(f"  S={size} threads={threads}: round {r + 1}/{rounds}")
    diff = float(np.max(np.abs(np.asarray(res["torchscript"][0]["head"]) - np.asarray(res["onnx"][0]["head"]))))
    rows = []
    for k, runs in res.items():
        stat = {f"{what}_{q}_ms": float(np.median([percentiles(run[what], int(q[1:]))[0] for run in runs]))
                for what in ("infer", "detect") for q in ("p50", "p90")}
        rows.append({"backend": k, "input_size": size, "threads": threads, "n": n * rounds, **stat,
                     "max_head_diff": diff})
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    warnings.filterwarnings("ignore")
    if argv and argv[0] == "--worker":
        b, path, size, threads, n = argv[1:6]
        print(json.dumps(_worker(b, path, int(size), int(threads), int(n))))
        return 0
    from bench.common import print_rows, write_json
    from bench.tiny_pose import export, make_model

    ap = argparse.ArgumentParser(prog="sapcope bench detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[320, 640])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("-n", type=int, default=30, help="timed calls per backend, setting and round")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            ts, onnx = export(make_model(), Path(tmp) / str(size), size)
            for threads in args.threads:
                rows += measure({"torchscript": ts, "onnx": onnx}, size, threads, args.n, args.rounds,
                                log=lambda s: print(s, file=sys.stderr, flush=True))
    write_json("detector", rows, args.json)
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
