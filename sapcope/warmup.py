"""`python -m sapcope.warmup`: compile (or load from numba's on-disk cache) every compiled kernel.

numba compiles a kernel the first time it is called with new argument types
(about a minute for all of them on 2 cores) and caches the machine code in
the package's ``__pycache__`` (or ``NUMBA_CACHE_DIR``). Each package warms its
own kernels on synthetic inputs of its own, and its process shell calls that
warm-up before it declares itself alive: `edge_node.warmup.warm_edge`
(synthetic people projected into a node's cameras and LiDAR, through the whole
edge pipeline) and `central_layer.warmup.warm_central` (fusion + tracking of
synthetic 4-node frames, planner steps). This command runs both, so
``make demo`` / ``make test`` and the Docker build fill the cache once (a few
seconds when it is warm). Neither warm-up loads the simulator or the benchmarks.
"""

from __future__ import annotations

import sys
import time

from central_layer.warmup import warm_central
from edge_node.warmup import warm_edge


def main() -> int:
    t0 = time.monotonic()
    print("warmup: loading the compiled kernels (the first run on a checkout compiles them, about a minute)",
          file=sys.stderr, flush=True)
    warm_edge()
    warm_central()
    print(f"warmup: done in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
