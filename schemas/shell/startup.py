"""The end of a long-running process's start-up: objects alive now are kept out of the collector."""

from __future__ import annotations

import gc


def freeze_startup_objects() -> None:
    """Move everything alive after the warm-up (modules, numba dispatchers and
    their LLVM state) out of the garbage collector's reach: the collector no
    longer walks them in the live loop, and the process exits in a fraction of
    a second instead of spending seconds collecting them at shutdown (the
    central layer: 1.6 s -> 0.4 s from SIGTERM to exit, measured under load).
    For the long-running processes only, once, after their warm-up."""
    gc.collect()
    gc.freeze()
