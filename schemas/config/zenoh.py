"""Zenoh session settings of one process (the `[zenoh]` section)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator

from schemas.config.base import Section

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/[^\s]+$")


class ZenohConfig(Section):
    """How a process joins the Zenoh network.

    The demo and the tests run one router on loopback and every process as a
    client of it; deployments typically run a router per site and clients (or
    peers) on the nodes. Multicast scouting is off unless asked for, so a
    process only ever talks to the endpoints named here.
    """

    mode: Literal["client", "peer", "router"] = Field(
        "client", description="Zenoh session mode of the process."
    )
    connect: tuple[str, ...] = Field(
        ("tcp/127.0.0.1:7447",), description="Endpoints to connect to, e.g. tcp/10.0.0.2:7447."
    )
    listen: tuple[str, ...] = Field(
        (), description="Endpoints to listen on (routers, and peers that accept connections)."
    )
    multicast_scouting: bool = Field(False, description="Enable UDP multicast scouting.")
    shared_memory: bool = Field(
        False,
        description="Zenoh shared-memory transport between processes of one host. Off: with "
        "zenoh 1.10's default (on) every session that publishes messages of 3 kB or more from "
        "the same host leaves its 16 MiB pool mapped in the router and each subscriber, never "
        "released (~20 MB per reconnecting publisher).",
    )
    config_file: Path | None = Field(
        None,
        description="Optional zenoh JSON5 file (TLS, access control, ...) loaded first; "
        "mode/connect/listen/scouting/shared_memory above are applied on top.",
    )

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in value:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(
                    f"{endpoint!r} is not a zenoh endpoint (expected e.g. 'tcp/127.0.0.1:7447')"
                )
        return value
