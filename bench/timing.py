"""`sapcope bench timing --json PATH [--quick] [--only COMPONENT ...]`.

Rows ``{"component", "case", "ms_p50", "ms_p99", "reference",
"reference_ms_p50"}`` gathered from the ``bench.timing_<component>`` modules,
each exposing ``rows(quick=False) -> list[dict]``: the pose MLE and one edge
frame (edge node), fusion + tracking (central layer), one MPC step (planner) and the
whole cycle (one node frame's perception + fusion + tracking + one planner step,
at 2, 4 and 6 people: the paper's per-cycle figure), each against a reference
measured in the same run where one exists.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from bench.common import print_rows, write_json

SOURCES: dict[str, str] = {
    "edge": "bench.timing_edge",
    "fusion": "bench.timing_fusion",
    "mpc": "bench.timing_mpc",
    "cycle": "bench.timing_cycle",
}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope bench timing", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", metavar="PATH", help="write the rows here")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    parser.add_argument("--only", action="append", choices=sorted(SOURCES), help="only these sources")
    args = parser.parse_args(argv)
    rows: list[dict] = []
    for name in args.only or list(SOURCES):
        module = importlib.import_module(SOURCES[name])  # one source's modules only: --only keeps the others unloaded
        print(f"timing: measuring {name} ...", file=sys.stderr, flush=True)
        rows.extend(module.rows(quick=args.quick))
    write_json("timing", rows, args.json)
    print_rows(rows)
    return 0
