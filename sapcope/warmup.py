"""`python -m sapcope.warmup`: compile (or load from numba's on-disk cache)
every compiled kernel before any process needs it.

numba compiles a kernel the first time its module is imported on a new
checkout (about a minute on 2 cores) and caches the machine code in the
package's ``__pycache__`` (or ``NUMBA_CACHE_DIR``). ``make demo`` and
``make test`` run this first, so the edge nodes and the central layer of the
demo do not all compile at once while their peers wait; with a warm cache it
takes a second or two. Docker images run it at build time.
"""

from __future__ import annotations

import sys
import time


def main() -> int:
    t0 = time.monotonic()
    print("warmup: loading the compiled kernels (the first run on a checkout compiles them, about a minute)",
          file=sys.stderr, flush=True)
    from edge_node.pose.mle import warmup as warmup_pose

    warmup_pose()
    print(f"warmup: done in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
