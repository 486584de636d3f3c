"""`sapcope bench capture`: the age of the frame a node uses, with and without the grab thread.

A loopback HTTP MJPEG camera (`sim.mjpeg_server`, each frame carrying its
send time in the image) streams at `--fps` (25); a 10 Hz loop (`--rate`)
takes a frame with `edge_node.capture.CameraCapture` for `--seconds`, once
with the grab thread (the default) and once reading in the loop
(`grab_thread = false`, the old way). Per frame used: its age from its stamp
(processing start - stamp), its true age (processing start - send time), the
stamp error (stamp - send time), the time `take()` took and the grab thread's
stamp-to-decoded time. Rows: p50 / p99 of each and the bound
1 / fps + p99 decode + p99 take (one frame period plus the processing a frame
needs before it can be used), frames grabbed / dropped. A PNG of the ages over
time goes beside the JSON.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np


def run(fps: float, rate: float, seconds: float, log=print) -> tuple[list[dict], dict]:
    from bench.common import percentiles
    from edge_node.capture import CameraCapture
    from schemas.config.perception import CaptureConfig
    from sim.mjpeg_server import frame_sent_at, make_server

    srv = make_server(0, fps)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}/stream.mjpg"
    rows, series = [], {}
    try:
        for thread in (True, False):
            t_, age, err, take, sage = [], [], [], [], []
            with CameraCapture(url, "bench/cam", CaptureConfig(grab_thread=thread)) as cam:
                t_start = time.time()
                while time.time() < t_start + seconds:
                    time.sleep(1.0 / rate - time.time() % (1.0 / rate))
                    t0 = time.time()
                    f = cam.take()
                    t1 = time.time()
                    if f is None:
                        continue
                    sent = frame_sent_at(f.image, t0)
                    t_.append(t0 - t_start)
                    age.append((t0 - sent) * 1e3)
                    sage.append((t0 - f.stamp) * 1e3)
                    err.append((f.stamp - sent) * 1e3)
                    take.append((t1 - t0) * 1e3)
                counters = dict(cam.counters)
                dec = [d * 1e3 for d in cam.decode_s]
            skip = int(rate)  # the first second: connection set-up
            a, e, k, sa = age[skip:], err[skip:], take[skip:], sage[skip:]
            row = {"grab_thread": thread, "fps": fps, "rate_hz": rate, "frames_used": len(a),
                   "stamp_age_p50_ms": percentiles(sa, 50)[0], "stamp_age_p99_ms": percentiles(sa, 99)[0],
                   "age_p50_ms": percentiles(a, 50)[0], "age_p99_ms": percentiles(a, 99)[0],
                   "stamp_err_p50_ms": percentiles(e, 50)[0], "stamp_err_p99_ms": percentiles(np.abs(e), 99)[0],
                   "take_p99_ms": percentiles(k, 99)[0], "decode_p99_ms": percentiles(dec, 99)[0],
                   "bound_ms": 1e3 / fps + percentiles(dec, 99)[0] + percentiles(k, 99)[0], **counters}
            row["stamp_age_p99_within_bound"] = bool(row["stamp_age_p99_ms"] <= row["bound_ms"])
            row["age_p99_within_bound"] = bool(row["age_p99_ms"] <= row["bound_ms"])
            rows.append(row)
            series[thread] = (np.array(t_), np.array(age))
            log(f"grab_thread={thread}: age from the stamp p50 {row['stamp_age_p50_ms']:.1f} ms, p99 "
                f"{row['stamp_age_p99_ms']:.1f} ms; true age p50 {row['age_p50_ms']:.1f} ms, p99 "
                f"{row['age_p99_ms']:.1f} ms (bound {row['bound_ms']:.1f} ms); stamp error p99 "
                f"{row['stamp_err_p99_ms']:.1f} ms")
    finally:
        srv.shutdown()
        srv.server_close()
    return rows, series


def plot(series: dict, fps: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for thread, (t, a) in series.items():
        ax.plot(t, a, ".", ms=3, label="grab thread" if thread else "read in the loop")
    ax.axhline(1e3 / fps, color="k", lw=0.8, ls="--", label="one frame period")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("age of the frame used (ms)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from bench.common import print_rows, write_json

    ap = argparse.ArgumentParser(prog="sapcope bench capture", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--rate", type=float, default=10.0, help="node loop rate (Hz)")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args(argv)
    rows, series = run(args.fps, args.rate, args.seconds, log=lambda s: print(s, file=sys.stderr, flush=True))
    write_json("capture", rows, args.json)
    plot(series, args.fps, args.json.with_suffix(".png"))
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
