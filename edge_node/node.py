"""`sapcope edge --site FILE --node ID`: one infrastructure sensor node on the bus.

The loop takes the next `FrameSet` from its frame source
(`edge_node.sources.FrameSource`) on a common time grid, runs the pipeline and
publishes NodeDetections at `camera_rate_hz`, stamped with the capture time of
the oldest camera frame used. Real mode (`perception.detector.backend =
"torchscript"` / `"onnx"`, `edge_node.sources.CameraLidarSource`): one grab
thread per camera `source` keeps its newest frame (`edge_node.capture`:
device, rtsp/http stream or a video file played at its rate), the LiDAR is
live Velodyne UDP (`lidar.live`) or a looped `.npz` replay, scans older than
`lidar.max_age_s` are not used; the YOLO-pose detector. Sim mode (`"sim"`):
the source is plugged in from outside (`sapcope edge` passes
`sim.edge_source.sim_source`): it renders the node's cameras and LiDAR from the
bus's WorldTruth, stamped with the truth's time. This module never imports the
simulator.
Health `detail` has one entry per camera ("ok", "starting", "failed: ...")
and "lidar"; counters add `<camera>.grabbed/dropped/stale/reopens` and
`lidar.packets/scans/stale`.

Robustness: a camera whose detector or source fails is reported in Health
(`detail[<camera id>] = "failed: ..."`) and skipped for that frame; stalled
input (no new truth / frames) is reported, nothing is republished; the loop
never dies on a bad frame (counted as `frame_errors`). SIGTERM / SIGINT stop
it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from edge_node.pipeline import EdgeFrame, EdgePipeline
from edge_node.sources import FrameSource, SourceFactory, real_source
from edge_node.warmup import warm_edge
from schemas import keys
from schemas.bus import Bus, HealthReporter
from schemas.errors import ConfigError
from schemas.geometry import HallwayGeometry
from schemas.messages import Header, NodeDetections
from schemas.shell.sd_notify import notifier
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args
from schemas.shell.startup import freeze_startup_objects

log = logging.getLogger(__name__)


def to_message(frame: EdgeFrame, capture_ns: int):
    """EdgeFrame -> schemas.messages.NodeDetections (header capture stamp = oldest camera frame)."""
    p = frame.n_persons
    pose = np.column_stack([frame.position, frame.yaw]) if p else np.zeros((0, 3))
    pose_cov = np.zeros((p, 3, 3))
    pose_cov[:, :2, :2] = frame.position_cov
    pose_cov[:, 2, 2] = frame.yaw_var
    r = frame.robot_position.shape[0]
    rpose = np.column_stack([frame.robot_position, frame.robot_yaw]) if r else np.zeros((0, 3))
    rcov = np.zeros((r, 3, 3))
    rcov[:, :2, :2] = frame.robot_position_cov
    rcov[:, 2, 2] = frame.robot_yaw_var
    kp = np.concatenate([frame.view_keypoints_px, frame.view_keypoint_score[..., None]], axis=-1)
    return NodeDetections(
        header=Header(capture_ns=int(capture_ns)),
        node_id=frame.node_id, cameras=list(frame.cameras),
        camera_capture_ns=frame.camera_capture_ns.astype("<i8"),
        view_index=np.column_stack([frame.view_person, frame.view_camera]).astype("<i4").reshape(-1, 2),
        view_keypoints=kp.astype("<f4"), view_bbox_px=frame.view_bbox_px.astype("<f4"),
        view_mean=frame.view_mean, view_cov=frame.view_cov, view_valid=frame.view_valid,
        lidar_mean=frame.lidar_mean, lidar_cov=frame.lidar_cov, lidar_valid=frame.lidar_valid,
        joints=frame.joints, joints_valid=frame.joints_valid, stature_m=frame.stature_m, score=frame.score,
        pose=pose, pose_cov=pose_cov, robot_pose=rpose, robot_pose_cov=rcov,
        timings_ms={k: float(v) for k, v in frame.timings_ms.items()}, health=dict(frame.health),
    )


def main(argv: list[str] | None = None, *, sim_source: SourceFactory | None = None) -> int:
    """Run the node (see module docstring). `sim_source` builds the simulated frame source
    of a site whose detector backend is "sim" (`sapcope edge` plugs in `sim.edge_source`)."""
    ap = argparse.ArgumentParser(prog="sapcope edge", description=__doc__.split("\n\n")[0])
    add_site_arguments(ap)
    ap.add_argument("--node", required=True, help="node id from the site's [[nodes]] (e.g. isn1)")
    ap.add_argument("--seed", type=int, default=None, help="simulated sensor noise seed (default: from the node id)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run)")
    args = ap.parse_args(argv)
    site = site_from_args(args)
    node = site.node(args.node)
    stop = stop_event()
    seed = args.seed if args.seed is not None else sum(map(ord, node.id))
    # real inputs first: a missing model or a busy LiDAR port fails at once (ConfigError, exit 2), before
    # the kernels are compiled and the bus is joined
    source = _source_factory(site, sim_source)(site, node, seed)
    try:
        rects = HallwayGeometry.from_config(site.hallway).rects
        robot_size = (site.robot.length_m, site.robot.width_m)
        pipe = EdgePipeline(node, site.perception, rects, robot_size)
        warm_edge(node, site.perception, rects, robot_size)  # every kernel loaded before we are alive
        freeze_startup_objects()
        t_end = None if args.duration is None else time.monotonic() + args.duration
        counters = _run(site, node, stop, pipe, source, t_end)
    finally:
        source.close()
    log.info("edge %s stopped: %s", node.id, counters)
    return 0


def _source_factory(site, sim_source: SourceFactory | None) -> SourceFactory:
    """The real cameras + LiDAR, or the plugged-in simulated source when the site's backend is "sim"."""
    if site.perception.detector.backend != "sim":
        return real_source
    if sim_source is None:
        raise ConfigError("perception.detector.backend = 'sim' needs the simulated frame source: run the node "
                          "with `sapcope edge` (which plugs in sim.edge_source), or set a real backend")
    return sim_source


def _health_status(status: dict[str, str], n_cams: int) -> str:
    """'ok', 'degraded' (some cameras not ok) or 'failed' (all of them)."""
    bad = [v for k, v in status.items() if k != "lidar" and v not in ("ok", "starting")]
    return "ok" if not bad else ("failed" if len(bad) == n_cams else "degraded")


def _run(site, node, stop, pipe, source: FrameSource, t_end) -> dict[str, int]:
    """The node loop on the bus (see module docstring); returns the counters."""
    sd = notifier()
    period = 1.0 / node.camera_rate_hz
    counters = {"frames": 0, "published": 0, "stalled": 0, "frame_errors": 0}
    last_kinds: dict[str, str] = {}
    with Bus(site.zenoh, site=site.site, process="edge", source=node.id, stop=stop) as bus:
        pub = bus.publisher(keys.detections(site.site, node.id), NodeDetections)
        health = HealthReporter(bus, period_s=1.0)
        source.start(bus)
        log.info("edge %s up (%s mode, %.1f Hz, cameras %s)", node.id,
                 "sim" if site.perception.detector.backend == "sim" else "real",
                 node.camera_rate_hz, [c.id for c in node.cameras])
        sd.ready(f"edge {node.id} up")
        # Frames are triggered on a common time grid (multiples of the period
        # since the epoch), as PTP-synchronised camera triggers are on real
        # nodes: every node captures at the same instants, so the central layer
        # receives one consistent set per period instead of phases that drift
        # apart (which would age the oldest input of every plan by up to a period).
        stop.wait(period - time.time() % period)
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            _frame(pipe, source, pub, counters)
            kinds = {k: v.split(":")[0] for k, v in source.status.items()}
            health.tick(status=_health_status(source.status, len(node.cameras)),
                        counters={**counters, **source.counters}, detail=dict(source.status),
                        force=kinds != last_kinds)  # a camera's kind of state changes: at once
            last_kinds = kinds
            sd.tick()  # systemd's watchdog: this loop is alive
            stop.wait(period - time.time() % period)  # the next grid instant; a missed one is skipped
        health.tick(status="ok", counters={**counters, **source.counters}, detail=dict(source.status), force=True)
    return {**counters, **source.counters}


def _frame(pipe, source: FrameSource, pub, counters: dict[str, int]) -> None:
    """One grid instant: the source's next frame set through the pipeline onto the bus; never raises."""
    try:
        got = source.next()
        if got is None:
            counters["stalled"] += 1
            return
        frame = pipe.process(got.detections, got.scan)
        frame.health.update(source.status)
        counters["frames"] += 1
        pub.put(to_message(frame, got.capture_ns))
        counters["published"] += 1
    except Exception as exc:  # noqa: BLE001 - the node must keep running; counted and logged
        counters["frame_errors"] += 1
        log.warning("frame failed: %s: %s", type(exc).__name__, exc)


if __name__ == "__main__":
    raise SystemExit(main())
