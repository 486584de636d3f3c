"""The typed bus over real Zenoh: separate OS processes through a router on
loopback, and a subscriber under a flood of bad payloads."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from bench.samples import node_detections
from schemas import keys
from schemas.bus import Bus, zenoh_config
from schemas.codec import encode, encode_map, peek_header
from schemas.config.zenoh import ZenohConfig
from schemas.messages import NodeDetections
from tests.conftest import REPO

pytestmark = pytest.mark.integration


def test_three_processes_typed_pubsub_stamps_and_liveliness(router: str) -> None:
    count = 20
    sub = subprocess.Popen([sys.executable, "tests/bus_peer.py", "sub", router, str(count)],
                           stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        lines = []
        while not lines or lines[-1]["event"] != "ready":
            lines.append(json.loads(sub.stdout.readline()))
        pub = subprocess.Popen([sys.executable, "tests/bus_peer.py", "pub", router, str(count)], cwd=REPO)
        lines += [json.loads(line) for line in sub.stdout]
        assert pub.wait(30) == 0
        assert sub.wait(30) == 0
    finally:
        sub.kill()
    messages = [e for e in lines if e["event"] == "msg"]
    assert len(messages) == count
    assert [m["seq"] for m in messages] == list(range(1, count + 1))
    for m in messages:
        assert m["source"] == "isn1" and m["persons"] == 3
        assert 0 < m["capture_ns"] <= m["send_ns"] <= m["recv_ns"]
        assert m["recv_ns"] - m["send_ns"] < 1e9
    alive = [(e["name"], e["alive"]) for e in lines if e["event"] == "alive"]
    assert ("edge/isn1", True) in alive
    assert alive.index(("edge/isn1", False)) > alive.index(("edge/isn1", True)), alive


def _garbage(rng: random.Random, valid: bytes) -> tuple[str, bytes]:
    kind = rng.choice(["random", "truncated", "version", "nan", "schema", "oversized"])
    if kind == "random":
        return "malformed", bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
    if kind == "truncated":
        return "truncated", valid[: rng.randint(1, len(valid) - 1)]
    data = peek_header(valid)
    if kind == "version":
        data["header"]["version"] = "9.0"
        return "wrong_version", encode_map(data)
    if kind == "schema":
        data["header"]["schema"] = "sapcope.Other"
        return "wrong_schema", encode_map(data)
    if kind == "nan":
        data["pose"] = np.full((2, 3), np.nan)
        return "invalid", encode_map(data)
    return "oversized", b"\x80" * 70_000


def test_subscriber_survives_10000_bad_payloads_and_delivers_the_next_valid(router: str) -> None:
    cfg = ZenohConfig(connect=(router,))
    key = keys.detections("fuzz", "isn1")
    valid = encode(node_detections(2))
    rng = random.Random(7)
    expected: dict[str, int] = {}
    with Bus(cfg, site="fuzz", process="central", source="cl") as bus, \
            zenoh.open(zenoh_config(cfg)) as attacker:
        sub = bus.subscriber(key, NodeDetections, max_bytes=65_536)
        flood = attacker.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                           reliability=zenoh.Reliability.RELIABLE)
        time.sleep(0.5)
        for _ in range(10_000):
            reason, payload = _garbage(rng, valid)
            expected[reason] = expected.get(reason, 0) + 1
            flood.put(payload)
        flood.put(valid)
        message = sub.recv(timeout=20)
        assert message is not None and message.n_persons == 2
        deadline = time.monotonic() + 10
        while sum(sub.rejected.values()) < 10_000 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert sum(sub.rejected.values()) == 10_000
    truncated = expected.pop("truncated")
    for reason, n in expected.items():
        if reason == "malformed":
            continue
        assert sub.rejected[reason] == n, (reason, dict(sub.rejected))
    # a truncated message is malformed msgpack or an array cut short
    assert sub.rejected["malformed"] + sub.rejected["bad_shape"] == expected["malformed"] + truncated
    assert sub.received == 1


def test_a_bus_that_crossed_a_fork_refuses_to_publish(router: str, monkeypatch) -> None:
    with Bus(ZenohConfig(connect=(router,)), site="fork", process="t", source="x") as bus:
        pub = bus.publisher("fork/k", NodeDetections)
        import os

        real = os.getpid()
        monkeypatch.setattr(os, "getpid", lambda: real + 1)
        with pytest.raises(RuntimeError, match="fork"):
            pub.put(node_detections(1))
