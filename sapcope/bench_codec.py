"""`sapcope bench codec --json PATH`: the cost of the wire contract.

Rows ``{"case", "bytes", "us_p50", "us_p99"}``:

- ``codec_1p``, ``codec_10p``, ``codec_30p``: encode + decode + validate of a
  NodeDetections with 1, 10 and 30 people (two views each), back to back
  after a warm-up (the codec's own cost, caches warm);
- ``bus_latency_10p``: one-way loopback latency of the typed bus (encode,
  put, router, decode + validate, delivery) for the 10-person message;
- ``raw_latency_10p``: raw Zenoh put/subscribe of the same bytes, same QoS,
  same router, interleaved with the bus samples in the same run.

Latency samples are sent ``--period-ms`` apart, like real 10-30 Hz traffic, so
each message meets cold caches; the codec then costs about three times its
back-to-back figure, and that is what the bus row carries.

The router is a separate OS process (`sapcope router`), both sessions are its
clients over tcp/127.0.0.1. A PNG of the latency distributions goes beside
the JSON.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import numpy as np

from bench.common import Progress, percentiles, print_rows, write_json
from bench.samples import node_detections
from schemas.bus import _PUBLISHER_QOS, Bus
from schemas.codec import decode, encode
from schemas.config.zenoh import ZenohConfig
from schemas.messages import NodeDetections


def codec_rows(repeats: int) -> list[dict]:
    rows = []
    for persons in (1, 10, 30):
        message = node_detections(persons, seed=persons)
        payload = encode(message)
        for i in range(repeats // 10):  # warm up (caches, clock) before measuring
            decode(encode(message, seq=i), NodeDetections)
        samples = np.empty(repeats)
        for i in range(repeats):
            t0 = time.perf_counter()
            decode(encode(message, seq=i), NodeDetections)
            samples[i] = time.perf_counter() - t0
        p50, p99 = percentiles(samples * 1e6, 50, 99)
        rows.append({"case": f"codec_{persons}p", "bytes": len(payload), "us_p50": p50, "us_p99": p99})
    return rows


def latency_rows(samples: int, period_s: float, log_dir: Path) -> tuple[list[dict], dict[str, np.ndarray]]:
    from sapcope.launcher import Launcher, ProcessSpec, cli, free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh_cfg = ZenohConfig(connect=(endpoint,))
    message = node_detections(10, seed=10)
    payload = encode(message)
    received = {"bus": threading.Event(), "raw": threading.Event()}
    stamp = {"bus": 0.0, "raw": 0.0}
    latency: dict[str, list[float]] = {"bus": [], "raw": []}

    def arrived(kind: str) -> None:
        latency[kind].append(time.perf_counter() - stamp[kind])
        received[kind].set()

    with Launcher(log_dir) as launcher:
        launcher.start(ProcessSpec("router", cli("router", "--listen", endpoint), ready_port=port))
        launcher.wait_ready()
        with Bus(zenoh_cfg, site="bench", process="bench", source="pub") as pub_bus, \
                Bus(zenoh_cfg, site="bench", process="bench", source="sub") as sub_bus:
            publisher = pub_bus.publisher("bench/typed", NodeDetections)
            sub_bus.subscriber("bench/typed", NodeDetections, callback=lambda m: arrived("bus"))
            raw_pub = pub_bus.session.declare_publisher("bench/raw", **_PUBLISHER_QOS["perception"])
            sub_bus.session.declare_subscriber("bench/raw", lambda s: (s.payload.to_bytes(), arrived("raw")))
            time.sleep(0.5)  # routes established
            sends = {"bus": lambda: publisher.put(message), "raw": lambda: raw_pub.put(payload)}
            with Progress(samples, "codec: bus vs raw latency") as bar:
                for i in range(samples + 20):  # the first 20 warm up
                    for kind in ("bus", "raw") if i % 2 else ("raw", "bus"):
                        received[kind].clear()
                        stamp[kind] = time.perf_counter()
                        sends[kind]()
                        if not received[kind].wait(1.0):
                            raise RuntimeError(f"{kind} sample {i} not delivered within 1 s")
                        time.sleep(period_s)
                    if i == 19:
                        latency = {"bus": [], "raw": []}
                    elif i > 19:
                        bar.update()
    arrays = {k: np.asarray(v) * 1e6 for k, v in latency.items()}
    rows = []
    for kind in ("bus", "raw"):
        p50, p99 = percentiles(arrays[kind], 50, 99)
        rows.append({"case": f"{kind}_latency_10p", "bytes": len(payload), "us_p50": p50, "us_p99": p99})
    return rows, arrays


def _plot(arrays: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.violinplot([arrays["raw"], arrays["bus"]], showmedians=True)
    ax.set_xticks([1, 2], ["raw zenoh", "typed bus"])
    ax.set_ylabel("one-way latency [us]")
    ax.set_yscale("log")
    ax.set_title("NodeDetections, 10 people, loopback via router")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope bench codec", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", metavar="PATH", help="write the rows here (and the PNG beside it)")
    parser.add_argument("--repeats", type=int, default=3000, help="codec repetitions per case")
    parser.add_argument("--samples", type=int, default=500, help="latency samples per kind")
    parser.add_argument("--period-ms", type=float, default=2.0, help="pause between latency samples")
    args = parser.parse_args(argv)
    if args.repeats < 10 or args.samples < 10:
        parser.error("--repeats and --samples must be at least 10")
    out = Path(args.json) if args.json else None
    log_dir = (out.parent if out else Path("runs")) / "codec_logs"
    rows = codec_rows(args.repeats)
    lat_rows, arrays = latency_rows(args.samples, args.period_ms / 1e3, log_dir)
    rows += lat_rows
    write_json("codec", rows, out)
    if out is not None:
        _plot(arrays, out.with_suffix(".png"))
    print_rows(rows)
    bus, raw = rows[-2]["us_p50"], rows[-1]["us_p50"]
    print(f"bus/raw p50 latency ratio: {bus / raw:.2f}")
    return 0
