"""`sapcope calibrate intrinsics|import|extrinsics`: calibrate a ceiling camera and write it into a site.

    sapcope calibrate intrinsics --images 'calib/left/*.png' --camera isn1/left \\
        --board 9x6 --square-m 0.06 --marker-m 0.045 --dict DICT_5X5_100 \\
        [--yaml left.yaml] [--site deploy/site.toml --write]
    sapcope calibrate import ost.yaml --camera isn1/left [--site deploy/site.toml --write]
    sapcope calibrate extrinsics --image floor.png --markers markers.toml --camera isn1/left \\
        --site deploy/site.toml --overlay check.png [--write]

intrinsics: ChArUco views (or `--video FILE`, every `--every`-th frame) -> K,
distortion, RMS and per-image reprojection error; prints the camera's
`[[nodes.cameras]]` keys, with `--site ... --write` merges them into that
file in place (comments kept). import: an OpenCV or ROS camera_info YAML ->
the same. extrinsics: floor ArUco markers at surveyed positions (TOML
``dictionary = "DICT_4X4_50"`` + ``[[markers]] id, x, y, size_m``) seen by
the camera whose intrinsics the site holds -> position, yaw, pitch, roll, the
floor residual (m) and an overlay PNG of the hallway's free space and the
surveyed markers projected with the new pose.
"""

from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path

import cv2
import numpy as np

from edge_node.calibration.extrinsics import overlay, read_markers, solve_extrinsics
from edge_node.calibration.intrinsics import BoardSpec, calibrate, read_video_frames, write_opencv_yaml
from edge_node.calibration.site_text import camera_block, merge_camera
from schemas.config import load_site
from schemas.config.calibration_file import read_calibration
from schemas.geometry import hallway_rects


def _write(args, values: dict) -> None:
    print(camera_block(args.camera, values))
    if args.write:
        if not args.site:
            raise SystemExit("--write needs --site FILE")
        path = Path(args.site)
        path.write_text(merge_camera(path.read_text(encoding="utf-8"), args.camera, values), encoding="utf-8")
        load_site(path)  # the merged file still validates (ConfigError -> exit 2)
        print(f"merged into {path}")


def _intrinsic_values(K: np.ndarray, dist: np.ndarray, size) -> dict:
    return {"resolution": [int(size[0]), int(size[1])], "fx": float(K[0, 0]), "fy": float(K[1, 1]),
            "cx": float(K[0, 2]), "cy": float(K[1, 2]), "k1": float(dist[0]), "k2": float(dist[1]),
            "p1": float(dist[2]), "p2": float(dist[3]), "k3": float(dist[4])}


def _intrinsics(args) -> int:
    sx, _, sy = args.board.partition("x")
    spec = BoardSpec((int(sx), int(sy)), args.square_m, args.marker_m, args.dict)
    if args.video:
        images = read_video_frames(args.video, args.every)
        names = [f"{args.video}#{i * args.every}" for i in range(len(images))]
    else:
        names = sorted(glob.glob(args.images))
        images = [cv2.imread(n) for n in names]
        bad = [n for n, im in zip(names, images) if im is None]
        if bad or not names:
            raise SystemExit(f"cannot read images: {bad or args.images}")
    res = calibrate(images, spec, max_image_rms_px=args.max_image_rms)
    for n, e, u in zip(names, res.image_rms_px, res.used):
        print(f"  {n}: " + (f"{e:.3f} px" if e is not None and u else "not used"), file=sys.stderr)
    print(f"RMS reprojection error {res.rms_px:.3f} px over {sum(res.used)} of {len(images)} images", file=sys.stderr)
    if args.yaml:
        write_opencv_yaml(args.yaml, res)
    _write(args, _intrinsic_values(res.K, res.dist, res.size))
    return 0


def _import(args) -> int:
    _write(args, read_calibration(args.file))
    return 0


def _extrinsics(args) -> int:
    site = load_site(args.site)
    node_id = args.camera.split("/")[0]
    cam = site.node(node_id).camera(args.camera)
    image = cv2.imread(args.image)
    if image is None:
        raise SystemExit(f"cannot read image {args.image}")
    dictionary, markers = read_markers(args.markers)
    res = solve_extrinsics(image, markers, dictionary, cam.K(), cam.dist())
    print(f"markers used {res.marker_ids}: reprojection {res.reproj_px:.2f} px, floor residual RMS "
          f"{res.floor_rms_m * 100:.1f} cm, max {res.floor_residual_m.max() * 100:.1f} cm", file=sys.stderr)
    if args.overlay:
        text = f"{args.camera}: floor RMS {res.floor_rms_m * 100:.1f} cm, {len(res.marker_ids)} markers"
        cv2.imwrite(args.overlay, overlay(image, cam.K(), cam.dist(), res.R, res.t, hallway_rects(site.hallway),
                                          markers, text))
        print(f"overlay written to {args.overlay}", file=sys.stderr)
    _write(args, {"position": [round(float(v), 4) for v in res.position], "yaw_deg": round(res.yaw_deg, 3),
                  "pitch_deg": round(res.pitch_deg, 3), "roll_deg": round(res.roll_deg, 3)})
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sapcope calibrate", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = ap.add_subparsers(dest="action", required=True)

    def common(p):
        p.add_argument("--camera", required=True, help="camera id, e.g. isn1/left")
        p.add_argument("--site", help="site TOML file (extrinsics: the intrinsics are read from it)")
        p.add_argument("--write", action="store_true", help="merge the values into --site in place")

    i = sub.add_parser("intrinsics", help="K and distortion from ChArUco board images")
    src = i.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="glob of board images")
    src.add_argument("--video", help="a video of the board")
    i.add_argument("--every", type=int, default=10, help="video: use every n-th frame")
    i.add_argument("--board", default="9x6", help="squares XxY (default 9x6)")
    i.add_argument("--square-m", type=float, default=0.06)
    i.add_argument("--marker-m", type=float, default=0.045)
    i.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary of the board")
    i.add_argument("--max-image-rms", type=float, default=None, help="drop views above this RMS (px), refit")
    i.add_argument("--yaml", help="also write an OpenCV YAML calibration file here")
    common(i)
    m = sub.add_parser("import", help="intrinsics from an OpenCV or ROS camera_info YAML")
    m.add_argument("file")
    common(m)
    e = sub.add_parser("extrinsics", help="mounting pose from floor markers at surveyed positions")
    e.add_argument("--image", required=True)
    e.add_argument("--markers", required=True, help="TOML: dictionary and [[markers]] id, x, y, size_m")
    e.add_argument("--overlay", help="write the check image (PNG) here")
    common(e)
    args = ap.parse_args(argv)
    if args.action == "extrinsics" and not args.site:
        ap.error("extrinsics needs --site (the camera's intrinsics)")
    return {"intrinsics": _intrinsics, "import": _import, "extrinsics": _extrinsics}[args.action](args)


if __name__ == "__main__":
    raise SystemExit(main())
