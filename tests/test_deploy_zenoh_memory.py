"""Memory stays flat while publishers connect, publish and leave (issue 13, item 7).

A real router and a real central layer (separate OS processes) and 50 publishers, each a
new Zenoh session that sends NodeDetections of 10 people (~60 kB) the central layer
subscribes to, then closes. Cause of the growth this guards against: zenoh 1.10's
shared-memory transport optimization (on by default) gives every publishing session a
16 MiB pool that the router and each subscriber on the same host map and keep; SAP-CoPE
turns shared memory off. The control case runs the same with shared memory on and must
see the growth, so the measurement can fail.
"""

from __future__ import annotations

import pytest

from sapcope.bench_zenoh_memory import run

pytestmark = pytest.mark.integration
BOUND_MB = 20.0


def _report(label: str, rows: list[dict]) -> None:
    first, last = rows[0], rows[-1]
    print(f"{label}: router {first['router_rss_mb']:.1f} -> {last['router_rss_mb']:.1f} MB "
          f"({last['router_delta_mb']:+.1f}), central layer {first['central_rss_mb']:.1f} -> "
          f"{last['central_rss_mb']:.1f} MB ({last['central_delta_mb']:+.1f}) after {last['publishers']} publishers")


def test_rss_flat_over_50_reconnecting_publishers(tmp_path):
    rows = run(50, 10, 10, shared_memory=False, log_dir=tmp_path / "logs", progress=False)
    _report("shared memory off", rows)
    assert rows[-1]["delivered"] >= 0.9 * 50 * 10, "the publishers' messages did not flow"
    worst_router = max(r["router_delta_mb"] for r in rows)
    worst_central = max(r["central_delta_mb"] for r in rows)
    assert worst_router <= BOUND_MB, f"router grew {worst_router:.1f} MB"
    assert worst_central <= BOUND_MB, f"central layer grew {worst_central:.1f} MB"


def test_control_shared_memory_on_grows(tmp_path):
    """zenoh's default: a handful of publishers already cost more than the bound."""
    rows = run(3, 5, 10, shared_memory=True, log_dir=tmp_path / "logs", progress=False)
    _report("shared memory on (zenoh default)", rows)
    assert rows[-1]["router_delta_mb"] > BOUND_MB
    assert rows[-1]["central_delta_mb"] > BOUND_MB
