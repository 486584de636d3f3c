"""Compile (or load from numba's on-disk cache) every compiled kernel before
a process needs it: `python -m sapcope.warmup` for all of them, and
:func:`warm_edge` / :func:`warm_central` at the start of those processes.

numba compiles a kernel the first time it is called with new argument types
(about a minute for all of them on 2 cores) and caches the machine code in
the package's ``__pycache__`` (or ``NUMBA_CACHE_DIR``). A kernel compiled in
the middle of a live run stalls its process for seconds, so the warm-ups run
real work: simulated edge frames through the whole edge pipeline, and
fusion + tracking steps of synthetic 4-node frames, which call every kernel
with the argument types of a live run. ``make demo`` and ``make test`` run
``python -m sapcope.warmup`` first (a few seconds when the cache is warm);
Docker images run it at build time.
"""

from __future__ import annotations

import gc
import sys
import time


def warm_edge() -> None:
    """Three simulated frames (10 people, two cameras, LiDAR) through the edge pipeline."""
    from bench.timing_edge import simulated_frames

    simulated_frames(3)


def warm_central() -> None:
    """Fusion (multi-view MLE) and tracking of synthetic 4-node x 10-person frames, and MPC steps."""
    from bench.timing_fusion import measure
    from bench.timing_mpc import measure as measure_mpc

    measure(2)
    measure_mpc(6, 3)


def freeze_startup_objects() -> None:
    """Move everything alive after the warm-up (modules, numba dispatchers and
    their LLVM state) out of the garbage collector's reach: the collector no
    longer walks them in the live loop, and the process exits in a fraction of
    a second instead of spending seconds collecting them at shutdown (the
    central layer: 1.6 s -> 0.4 s from SIGTERM to exit, measured under load).
    For the long-running processes only, once, after their warm-up."""
    gc.collect()
    gc.freeze()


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
