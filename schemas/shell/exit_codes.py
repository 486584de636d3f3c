"""Exit codes of the `sapcope` processes, distinct per kind of unrecoverable
error, so a supervisor can tell them apart (the units do not restart on the
ones a restart can not fix: ``RestartPreventExitStatus=2 3 5``).

| code | meaning | raised as |
| --- | --- | --- |
| 0 | finished, or stopped by SIGTERM/SIGINT | |
| 1 | unexpected error (a bug: the traceback is printed) | any other exception |
| 2 | invalid configuration or command line, a file the config names is missing or unreadable (model, replay, calibration) | ConfigError, argparse |
| 3 | the Zenoh session can not be opened (zenoh config, TLS material) | BusError |
| 4 | a device is unreachable (actuator board, camera) | DriverError, DeviceError |
| 5 | an optional package a command needs is not installed (the viz extra) | MissingResource |

Every code but 1 comes with one line on stderr, ``sapcope <command>: <what>``.
"""

from __future__ import annotations

from schemas.errors import BusError, BusStopped, ConfigError

EXIT_OK = 0
EXIT_UNEXPECTED = 1
EXIT_CONFIG = 2
EXIT_BUS = 3
EXIT_DEVICE = 4
EXIT_MISSING = 5


class DeviceError(OSError):
    """A sensor or actuator the config names can not be opened (the bridge's `DriverError` is one)."""


class MissingResource(FileNotFoundError):
    """An optional package a command needs is not installed."""


def exit_code(exc: BaseException) -> int | None:
    """The exit code of an unrecoverable error, or None for an unexpected one."""
    if isinstance(exc, BusStopped):
        return EXIT_OK
    if isinstance(exc, ConfigError):
        return EXIT_CONFIG
    if isinstance(exc, BusError):
        return EXIT_BUS
    if isinstance(exc, DeviceError):  # app_layer's DriverError is one
        return EXIT_DEVICE
    if isinstance(exc, MissingResource):
        return EXIT_MISSING
    return None
