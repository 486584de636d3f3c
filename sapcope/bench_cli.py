"""`sapcope bench NAME --json PATH ...`: the benchmarks.

Each writes ``{"bench": NAME, "rows": [...]}`` to ``--json`` and prints the
rows; plots (PNG) go beside the JSON where a benchmark makes them.
"""

from __future__ import annotations

import sys

BENCHES: dict[str, tuple[str, str]] = {
    "codec": ("sapcope.bench_codec", "encode+decode+validate cost and bus vs raw Zenoh latency (issue: foundation)"),
    "perception": ("bench.perception", "pose accuracy table on the simulated hallway (paper's pose table)"),
    "timing": ("bench.timing", "compute time of pose MLE, edge frame, fusion+tracking, MPC step"),
    "delay": ("bench.delay", "tracking quality under network delay, baseline vs delay-aware"),
    "calibration": ("bench.calibration", "synthetic ChArUco + floor-marker calibration of every camera vs the truth"),
    "capture": ("bench.capture", "age of the frame used: 25 fps loopback stream read at 10 Hz, grab thread vs none"),
    "detector": ("bench.detector", "YOLO-pose head on CPU: TorchScript vs ONNX Runtime, same tiny model"),
    "planner": ("bench.planner", "the paper's planning table: SFM, MPC+PF and the proposed MPC"),
    "crowd": ("bench.crowd", "the planner among people who do not yield: recorded crowd windows, blind sim replays"),
    "pareto": ("bench.pareto", "clearance vs travel time of the proposed MPC and MPC+PF over their field weight"),
    "zenoh_memory": ("sapcope.bench_zenoh_memory", "router and central-layer RSS over 50 reconnecting publishers"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: sapcope bench NAME [options]   (sapcope bench NAME --help for its options)\n")
        for name, (_, text) in BENCHES.items():
            print(f"  {name:<11} {text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in BENCHES:
        print(f"sapcope bench: unknown benchmark {name!r} (one of: {', '.join(BENCHES)})", file=sys.stderr)
        return 2
    from sapcope.cli import import_command

    module = import_command(BENCHES[name][0], f"sapcope bench {name}")
    if module is None:
        return 2
    return int(module.main(rest) or 0)
