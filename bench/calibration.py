"""`sapcope bench calibration`: calibrate every camera of a site from synthetic images, against the truth.

For each camera of `--site` (the truth): `--views` ChArUco views (9x6 squares
of 6 cm, DICT_5X5_100) rendered through its K, distortion and random board
poses with grey-level noise (`sim.calibration_views`) -> `sapcope calibrate
intrinsics`' fit; then one image of `--markers` ArUco floor markers (30 cm,
DICT_4X4_50) spread over the part of the hallway it sees -> the extrinsic fit
with the *calibrated* intrinsics. Rows per camera: errors of fx, fy (%),
cx, cy (px), position (m), yaw, pitch, roll (deg), the reprojection RMS and
the floor residual. `--out-site FILE` writes the site with every camera's
calibrated values merged in (`edge_node.calibration.site_text`), the input
to `sapcope bench perception --site FILE --truth-site SITE`; an overlay JPEG
per camera goes beside the JSON.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from edge_node.calibration.extrinsics import FloorMarker, overlay, solve_extrinsics
from edge_node.calibration.intrinsics import BoardSpec, calibrate
from edge_node.calibration.site_text import merge_camera
from edge_node.camera import CameraGeometry
from schemas.config import load_site
from schemas.geometry import hallway_rects
from sim.calibration_views import board_views, floor_markers_image

DEFAULT_SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"
BOARD = BoardSpec((9, 6), 0.06, 0.045, "DICT_5X5_100")
MARKER_DICT = "DICT_4X4_50"


def place_markers(cam, rects: np.ndarray, n: int, size_m: float = 0.3, max_range_m: float = 7.0) -> list[FloorMarker]:
    """n markers on the floor the camera sees (inside the hallway, within range), spread by farthest-point."""
    geo = CameraGeometry(cam)
    xs = np.arange(rects[:, 0].min() + 0.4, rects[:, 1].max() - 0.4, 0.5)
    ys = np.arange(rects[:, 2].min() + 0.4, rects[:, 3].max() - 0.4, 0.5)
    g = np.array([[x, y] for x in xs for y in ys
                  if any(r[0] + 0.3 <= x <= r[1] - 0.3 and r[2] + 0.3 <= y <= r[3] - 0.3 for r in rects)])
    corners = np.array([FloorMarker(0, x, y, 0.0, size_m).corners() for x, y in g])  # (G, 4, 3)
    px, ok = geo.project(corners)
    inside = geo.in_image(px, ok, margin=20).all(axis=1)
    near = np.linalg.norm(g - np.asarray(cam.position[:2]), axis=1) < max_range_m
    cand = g[inside & near]
    if len(cand) < 2:
        raise ValueError(f"camera {cam.id}: fewer than 2 floor positions in view for markers")
    chosen = [int(np.argmin(np.linalg.norm(cand - cand.mean(0), axis=1)))]
    while len(chosen) < min(n, len(cand)):
        d = np.min(np.linalg.norm(cand[:, None] - cand[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return [FloorMarker(i, float(cand[k, 0]), float(cand[k, 1]), 0.0, size_m) for i, k in enumerate(chosen)]


def calibrate_camera(cam, rects: np.ndarray, views: int, markers: int, rng: np.random.Generator):
    """-> (row dict, calibrated values dict, overlay image)."""
    res = calibrate(board_views(cam, BOARD, views, rng), BOARD)
    marks = place_markers(cam, rects, markers)
    img = floor_markers_image(cam, marks, MARKER_DICT, rng)
    ext = solve_extrinsics(img, marks, MARKER_DICT, res.K, res.dist)
    yaw_err = (ext.yaw_deg - cam.yaw_deg + 180.0) % 360.0 - 180.0
    row = {
        "camera": cam.id, "views": views, "markers": len(ext.marker_ids),
        "fx_err_pct": 100 * (res.K[0, 0] - cam.fx) / cam.fx, "fy_err_pct": 100 * (res.K[1, 1] - cam.fy) / cam.fy,
        "cx_err_px": res.K[0, 2] - cam.cx, "cy_err_px": res.K[1, 2] - cam.cy, "intrinsic_rms_px": res.rms_px,
        "position_err_m": float(np.linalg.norm(ext.position - np.asarray(cam.position))),
        "yaw_err_deg": yaw_err, "pitch_err_deg": ext.pitch_deg - cam.pitch_deg, "roll_err_deg": ext.roll_deg - cam.roll_deg,
        "extrinsic_reproj_px": ext.reproj_px, "floor_rms_m": ext.floor_rms_m,
    }
    values = {"fx": float(res.K[0, 0]), "fy": float(res.K[1, 1]), "cx": float(res.K[0, 2]), "cy": float(res.K[1, 2]),
              "k1": float(res.dist[0]), "k2": float(res.dist[1]), "p1": float(res.dist[2]), "p2": float(res.dist[3]),
              "k3": float(res.dist[4]), "position": [float(v) for v in ext.position],
              "yaw_deg": float(ext.yaw_deg), "pitch_deg": float(ext.pitch_deg), "roll_deg": float(ext.roll_deg)}
    over = overlay(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), res.K, res.dist, ext.R, ext.t, rects, marks,
                   f"{cam.id}: floor RMS {ext.floor_rms_m * 100:.1f} cm")
    return row, values, over


def run(site_path: Path, views: int, markers: int, seed: int, out_site: Path | None, plot_dir: Path | None,
        log=print) -> list[dict]:
    site = load_site(site_path)
    rects = hallway_rects(site.hallway)
    rng = np.random.default_rng(seed)
    text = Path(site_path).read_text(encoding="utf-8")
    rows = []
    for node in site.nodes:
        for cam in node.cameras:
            log(f"calibrating {cam.id} ({views} board views, {markers} floor markers) ...")
            row, values, over = calibrate_camera(cam, rects, views, markers, rng)
            rows.append(row)
            log("  " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
            text = merge_camera(text, cam.id, values)
            if plot_dir is not None:
                cv2.imwrite(str(plot_dir / f"calibration_overlay_{cam.id.replace('/', '_')}.jpg"), over,
                            [cv2.IMWRITE_JPEG_QUALITY, 85])
    if out_site is not None:
        out_site.parent.mkdir(parents=True, exist_ok=True)
        # relative paths in the site (zenoh.config_file, model_path ...) now resolve against out_site's folder
        out_site.write_text(text, encoding="utf-8")
        load_site(out_site)
        log(f"calibrated site written to {out_site}")
    return rows


def main(argv: list[str] | None = None) -> int:
    from bench.common import print_rows, write_json

    ap = argparse.ArgumentParser(prog="sapcope bench calibration", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--site", type=Path, default=DEFAULT_SITE, help="the true cameras (default deploy/site.toml)")
    ap.add_argument("--views", type=int, default=15, help="ChArUco views per camera")
    ap.add_argument("--markers", type=int, default=6, help="floor markers per camera")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-site", type=Path, default=None, help="write the calibrated site file here")
    args = ap.parse_args(argv)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    rows = run(args.site, args.views, args.markers, args.seed, args.out_site, args.json.parent,
               log=lambda s: print(s, file=sys.stderr, flush=True))
    write_json("calibration", rows, args.json)
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
