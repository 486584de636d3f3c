"""`sapcope`: one command for every process, the demo, the benchmarks and the
config checker.

Each subcommand forwards its arguments to the ``main(argv)`` of the module
that implements it, so `sapcope <command> --help` is that module's own help.
Only the module of the command that runs is imported (a real-mode process
loads nothing of the simulator or the benchmarks); `sapcope edge` and `sapcope
bridge` plug the simulated frame source / driver into their process shells
(`sapcope.edge`, `sapcope.bridge`) when the site asks for them.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from types import ModuleType

# name -> (module with main(argv) -> int, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "sapcope.demo",
        "Run the whole distributed system on one machine on a simulated hallway "
        "(embedded router, world, two edge nodes, central layer, bed bridge).",
    ),
    "edge": ("sapcope.edge", "Run an infrastructure sensor node (ISN): cameras + LiDAR -> NodeDetections."),
    "central": ("central_layer.node", "Run the central layer: fusion, tracking, delay compensation, MPC planner."),
    "bridge": ("sapcope.bridge", "Run the bed actuator bridge: command gate, limits, watchdog, driver, RobotState."),
    "sim": ("sim.world_node", "Run the simulated world: pedestrians, the bed's plant, WorldTruth."),
    "router": ("sapcope.router", "Run a Zenoh router from Python (the demo's embedded router)."),
    "proxy": ("sapcope.delay_proxy", "Run a userspace TCP delay proxy (latency, jitter, stalls) in front of a router."),
    "calibrate": ("edge_node.calibration.cli",
                  "Calibrate a ceiling camera: intrinsics (ChArUco), import OpenCV/ROS YAML, extrinsics (floor markers)."),
    "config": ("sapcope.config_cmd", "Validate a site config and print a summary (`sapcope config check FILE`)."),
    "bench": ("sapcope.bench_cli", "Run a benchmark: codec, perception, timing, delay, planner."),
    "record": ("recorder.record", "Record the bus into an MCAP file (every message as it travelled, plus Foxglove channels)."),
    "replay": ("recorder.replay", "Publish an MCAP recording on the bus again (recorded spacing, stamps rebased)."),
    "view": ("recorder.view", "Serve the live bus to Foxglove over a WebSocket (tracks, bed, plan, field, coverage)."),
    "status": ("recorder.status", "Live terminal view of every process and node: liveliness, rates, latency, rejects."),
    "render": ("recorder.render", "Draw an MCAP recording's visual channels into a PNG."),
    "track-error": ("sapcope.track_error", "Track error of a recording against the sim's truth; re-run central on it."),
}


_VIZ_MODULES = {"mcap", "foxglove"}  # the `viz` extra of record/replay/view/render


def import_command(module_name: str, label: str) -> ModuleType | None:
    """The module implementing a command, or None (said on stderr) when this
    build does not have it; errors inside the module propagate."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"{label}: not available in this build ({module_name} is missing)", file=sys.stderr)
            return None
        raise


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sapcope",
        description="SAP-CoPE: social-aware planning for a medical bed with cooperative pose estimation "
        "from ceiling sensor nodes, over Zenoh.",
        epilog="Start here: `sapcope demo` runs everything on one machine; `sapcope config check "
        "deploy/site.toml` validates a site; `sapcope COMMAND --help` explains each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--log-level",
        default=os.environ.get("SAPCOPE_LOG", "INFO"),
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging threshold (default INFO, or $SAPCOPE_LOG)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    # Split at the command: options before it are ours, the rest is the command's.
    split = next((i for i, a in enumerate(argv) if a in COMMANDS), None)
    ours, rest = (argv, []) if split is None else (argv[:split], argv[split + 1 :])
    args = parser.parse_args(ours + ([argv[split]] if split is not None else []))
    if args.command is None:
        parser.print_help()
        return 2
    logging.basicConfig(
        level=args.log_level,
        format=f"%(asctime)s %(levelname)s [{args.command}] %(name)s: %(message)s",
        stream=sys.stderr,
    )
    module = import_command(COMMANDS[args.command][0], f"sapcope {args.command}")
    if module is None:
        return 2
    from schemas.shell.exit_codes import EXIT_MISSING, exit_code

    try:
        return int(module.main(rest) or 0)
    except ModuleNotFoundError as exc:
        if exc.name not in _VIZ_MODULES:
            raise
        print(f"sapcope {args.command}: needs the viz extra ({exc.name} is missing): pip install 'sap-cope[viz]'",
              file=sys.stderr)
        return EXIT_MISSING
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # the unrecoverable ones get one line and their own code (schemas/shell/exit_codes.py)
        code = exit_code(exc)
        if code is None:
            raise
        print(f"sapcope {args.command}: {exc}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
