"""`sapcope config check FILE [--set section.key=value ...]`: validate a site
config, check that every file it names exists and loads (`sapcope.site_files`:
model, calibration files, video sources, LiDAR replays, Zenoh config and its
TLS files) and print a short summary. Exits 2 naming every bad key or file.

`sapcope config coverage FILE [--png PATH]`: which floor each edge node sees
(`[central.coverage]`, `central_layer.coverage`), per node and alone, the free
floor no node sees, and optionally a map of it."""

from __future__ import annotations

import argparse
import math

from schemas.config import SiteConfig, load_site
from schemas.errors import ConfigError
from schemas.shell.site_args import env_overrides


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


def coverage_report(site: SiteConfig, png: str | None = None) -> str:
    """Shares of the free floor each node sees (and alone); a PNG map if asked."""
    import numpy as np

    from central_layer.coverage import CoverageMap

    cmap = CoverageMap.from_site(site)
    free = cmap.free
    n_free = int(free.sum())
    area = cmap.cell**2
    heights = site.central.coverage.view_heights_m
    lines = [f"free floor {n_free * area:.1f} m^2 in {cmap.cell} m cells (seen: {heights} m "
             f"above the floor in an image, no wall between)"]
    for k, node in enumerate(cmap.node_ids):
        seen, alone = int((cmap.seen[k] & free).sum()), int(cmap.only_seen_by(node).sum())
        lines.append(f"  node {node}: sees {seen * area:.1f} m^2 ({100 * seen / n_free:.0f} %), "
                     f"alone {alone * area:.1f} m^2 ({100 * alone / n_free:.0f} %)")
    unseen = int((free & ~cmap.seen.any(0)).sum())
    lines.append(f"  seen by no node: {unseen * area:.1f} m^2 ({100 * unseen / n_free:.0f} %)")
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import ListedColormap

        count = cmap.seen.sum(0)
        code = np.where(~free, np.nan, np.where(count >= 2, len(cmap.node_ids) + 1.0, 0.0))
        for k in range(len(cmap.node_ids)):
            code = np.where(free & (count == 1) & cmap.seen[k], k + 1.0, code)
        ny, nx = free.shape
        extent = [cmap.origin[0], cmap.origin[0] + nx * cmap.cell, cmap.origin[1], cmap.origin[1] + ny * cmap.cell]
        colours = ["#d62728", *plt.get_cmap("tab10").colors[: len(cmap.node_ids)], "#7f7f7f"]
        fig, ax = plt.subplots(figsize=(7, 5))
        ax.imshow(code, origin="lower", extent=extent, cmap=ListedColormap(colours), vmin=-0.5,
                  vmax=len(colours) - 0.5, interpolation="nearest")
        for node in site.nodes:
            for cam in node.cameras:
                ax.plot(cam.position[0], cam.position[1], "k^", ms=6)
        labels = ["no node", *[f"{n} only" for n in cmap.node_ids], "2+ nodes"]
        ax.legend(handles=[plt.Rectangle((0, 0), 1, 1, color=c) for c in colours], labels=labels, loc="upper left")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"site {site.site}: floor seen by the edge nodes' cameras (^)")
        fig.tight_layout()
        fig.savefig(png, dpi=120)
        plt.close(fig)
        lines.append(f"  map: {png}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope config", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate a site TOML file and print a summary")
    check.add_argument("file")
    check.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a value, e.g. --set mpc.n_p=30 (TOML syntax)")
    check.add_argument("--no-files", action="store_true", help="validate the keys only; do not open the files it names")
    cov = sub.add_parser("coverage", help="which floor each edge node sees (coverage is part of safety)")
    cov.add_argument("file")
    cov.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value")
    cov.add_argument("--png", default=None, metavar="PATH", help="write a map of the coverage here")
    args = parser.parse_args(argv)
    # the same environment overrides the processes apply ($SAPCOPE_OVERRIDES, $SAPCOPE_SET_*), so
    # checking a host's env file checks what its unit will run; ConfigError -> exit 2 via the CLI
    site = load_site(args.file, [*env_overrides(), *args.set])
    if args.action == "coverage":
        print(coverage_report(site, args.png))
        return 0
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
