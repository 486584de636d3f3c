"""Graceful stop on SIGTERM/SIGINT for the long-running processes."""

from __future__ import annotations

import signal
import threading

from schemas.shell.sd_notify import notifier


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT (call from the main thread)."""
    stop = threading.Event()

    def _handler(signum: int, frame: object) -> None:
        if not stop.is_set():
            notifier().stopping()  # systemd: the stop is under way (no-op outside systemd)
        stop.set()

    signal.signal(signal.SIGTERM, _handler)
    signal.signal(signal.SIGINT, _handler)
    return stop
