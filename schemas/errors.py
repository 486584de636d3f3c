"""Typed errors of the wire contract and the site configuration.

Each subclasses a builtin so callers may catch the builtin; each message names
exactly what was wrong.
"""

from __future__ import annotations


class DecodeError(ValueError):
    """A payload is not a valid message. `reason` is a short stable category
    (used as a counter key), the message says exactly what was wrong."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class EncodeError(ValueError):
    """A message cannot be encoded (non-finite array, wrong dtype, too large)."""


class ConfigError(ValueError):
    """The site configuration is invalid; the message names the key(s)."""


class BusError(ConnectionError):
    """The Zenoh session can not be opened for a reason waiting will not fix
    (a config file zenoh rejects, unreadable TLS material)."""


class BusStopped(ConnectionError):
    """The process was asked to stop while it waited for its router."""
