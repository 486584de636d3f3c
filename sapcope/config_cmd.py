"""`sapcope config check FILE [--set section.key=value ...]`: validate a site
config, check that every file it names exists and loads (`sapcope.site_files`:
model, calibration files, video sources, LiDAR replays, Zenoh config and its
TLS files) and print a short summary. Exits 2 naming every bad key or file."""

from __future__ import annotations

import argparse
import math

from schemas.config import SiteConfig, load_site
from schemas.errors import ConfigError


def summary(site: SiteConfig) -> str:
    lines = [f"site {site.site!r}: zenoh {site.zenoh.mode} -> {', '.join(site.zenoh.connect) or '-'}"]
    for node in site.nodes:
        cameras = ", ".join(camera.id for camera in node.cameras)
        lines.append(f"  node {node.id}: cameras [{cameras}], lidar {'yes' if node.lidar else 'no'}")
    r = site.robot
    lines.append(
        f"  robot: l_f={r.l_f} l_r={r.l_r} m, footprint {r.length_m} x {r.width_m} m, "
        f"|v|<={r.v_max} m/s, |d|<={math.degrees(r.steer_max):.0f} deg"
    )
    m = site.mpc
    lines.append(f"  mpc: T_s={m.t_s} s, N_p={m.n_p}, N_c={m.n_c}")
    lines.append(f"  central: mode {site.central.mode}; bridge: robot {site.bridge.robot_id}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope config", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate a site TOML file and print a summary")
    check.add_argument("file")
    check.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a value, e.g. --set mpc.n_p=30 (TOML syntax)")
    check.add_argument("--no-files", action="store_true", help="validate the keys only; do not open the files it names")
    args = parser.parse_args(argv)
    site = load_site(args.file, args.set)  # ConfigError -> exit 2 via the CLI
    print(summary(site))
    if not args.no_files:
        from sapcope.site_files import check_site_files

        checks = check_site_files(site)
        for c in checks:
            print(f"  file {c.line()}")
        bad = [c for c in checks if c.problem]
        if bad:
            raise ConfigError(f"{args.file}: {len(bad)} file(s) the site names are missing or do not load:\n  "
                              + "\n  ".join(c.line() for c in bad))
    print("ok")
    return 0
