"""systemd's service notification protocol, without a dependency: each
notification is one datagram of ``KEY=VALUE`` lines to the unix socket named
by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace), see
sd_notify(3). Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op.

    notifier = Notifier.from_env()
    notifier.ready("central layer up")        # Type=notify: the unit is started
    while running:
        notifier.tick()                       # WATCHDOG=1 at half of WatchdogSec=
    notifier.stopping()

The watchdog is pinged from each process's main loop, never from a helper
thread, so a hung loop is what systemd sees (and restarts).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY/WATCHDOG/STOPPING/STATUS to systemd (no-op without a socket).

    ``watchdog_s``: the watchdog period systemd asked for (``$WATCHDOG_USEC``,
    honoured only when ``$WATCHDOG_PID`` is unset or this process); :meth:`tick`
    pings at half of it.
    """

    def __init__(self, address: str | None, watchdog_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if address and address.startswith("@"):
            address = "\0" + address[1:]  # abstract namespace
        self.address = address or None
        self.watchdog_s = watchdog_s
        self._clock = clock
        self._next_ping = -float("inf")
        self._failed = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Notifier":
        environ = os.environ if environ is None else environ
        watchdog_s = None
        usec, pid = environ.get("WATCHDOG_USEC"), environ.get("WATCHDOG_PID")
        if usec and usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            watchdog_s = int(usec) / 1e6
        return cls(environ.get("NOTIFY_SOCKET"), watchdog_s)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields: object) -> bool:
        """One notification, e.g. ``send(READY=1, STATUS="up")``; True if sent."""
        if self.address is None:
            return False
        text = "\n".join(f"{k}={v}" for k, v in fields.items())
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.sendto(text.encode("utf-8"), self.address)
        except OSError as exc:
            if not self._failed:  # said once: a missing manager must not flood the log
                log.warning("sd_notify to %r failed: %s", self.address, exc)
                self._failed = True
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.send(READY=1, **({"STATUS": status} if status else {}))

    def status(self, status: str) -> bool:
        return self.send(STATUS=status)

    def stopping(self, status: str = "stopping") -> bool:
        return self.send(STOPPING=1, STATUS=status)

    def tick(self) -> bool:
        """WATCHDOG=1 if half the watchdog period has passed since the last ping."""
        if self.watchdog_s is None or self.address is None:
            return False
        now = self._clock()
        if now < self._next_ping:
            return False
        self._next_ping = now + self.watchdog_s / 2.0
        return self.send(WATCHDOG=1)


_PROCESS: Notifier | None = None


def notifier() -> Notifier:
    """This process's notifier (one per process: systemd supervises the main PID)."""
    global _PROCESS
    if _PROCESS is None:
        _PROCESS = Notifier.from_env()
    return _PROCESS
