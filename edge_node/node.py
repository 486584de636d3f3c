"""`sapcope edge --site FILE --node ID`: one infrastructure sensor node on the bus.

Sim mode (`perception.detector.backend = "sim"`): subscribes WorldTruth,
renders the node's cameras (simulated detector) and LiDAR from it, runs the
pipeline and publishes NodeDetections at `camera_rate_hz`, stamped with the
capture time of the truth it rendered. Real mode (`"torchscript"` / `"onnx"`):
one grab thread per camera `source` keeps its newest frame (`edge_node.capture`:
device, rtsp/http stream or a video file played at its rate), the LiDAR is
live Velodyne UDP (`lidar.live`) or a looped `.npz` replay, scans older than
`lidar.max_age_s` are not used; the YOLO-pose detector, same pipeline.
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

log = logging.getLogger(__name__)


def to_message(frame: EdgeFrame, capture_ns: int):
    """EdgeFrame -> schemas.messages.NodeDetections (header capture stamp = oldest camera frame)."""
    from schemas.messages import Header, NodeDetections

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


class _SimSensors:
    def __init__(self, site, node, seed: int) -> None:
        from sim.camera import VirtualCamera
        from sim.detector_noise import SimKeypointDetector
        from sim.lidar import SimLidar, hallway_rects

        rng = np.random.default_rng(seed)
        self.dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
        self.lidar = SimLidar(node.lidar, hallway_rects(site.hallway), rng) if node.lidar else None

    def frame(self, truth):
        from sim.detector_noise import SimFrame

        pose = np.asarray(truth.robot_pose)
        size = np.asarray(truth.robot_size)
        return SimFrame(np.asarray(truth.joints), np.asarray(truth.person_id), np.asarray(truth.stature_m),
                        pose if size.any() else None, size if size.any() else None)


def _stamp_s(ns: int) -> float:
    return ns * 1e-9


def main(argv: list[str] | None = None) -> int:
    from schemas.shell.signals import stop_event
    from sapcope.warmup import freeze_startup_objects, warm_edge
    from schemas.shell.site_args import add_site_arguments, site_from_args
    from sim.lidar import hallway_rects

    ap = argparse.ArgumentParser(prog="sapcope edge", description=__doc__.split("\n\n")[0])
    add_site_arguments(ap)
    ap.add_argument("--node", required=True, help="node id from the site's [[nodes]] (e.g. isn1)")
    ap.add_argument("--seed", type=int, default=None, help="simulated sensor noise seed (default: from the node id)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run)")
    args = ap.parse_args(argv)
    site = site_from_args(args)
    node = site.node(args.node)
    stop = stop_event()
    sim_mode = site.perception.detector.backend == "sim"
    seed = args.seed if args.seed is not None else sum(map(ord, node.id))
    period = 1.0 / node.camera_rate_hz
    counters = {"frames": 0, "published": 0, "stalled": 0, "frame_errors": 0}
    cam_status = {c.id: "starting" for c in node.cameras}
    # real inputs first: a missing model or a busy LiDAR port fails at once (ConfigError, exit 2), before
    # the kernels are compiled and the bus is joined
    real = None if sim_mode else _real_input(site, node, cam_status, counters)
    try:
        pipe = EdgePipeline(node, site.perception, hallway_rects(site.hallway),
                            (site.robot.length_m, site.robot.width_m))
        warm_edge()  # every compiled kernel loaded (or compiled) before the first frame, and before we are alive
        freeze_startup_objects()
        t_end = None if args.duration is None else time.monotonic() + args.duration
        _run(site, node, stop, pipe, real, sim_mode, seed, period, counters, cam_status, t_end)
    finally:
        if real is not None:
            real.close()
    log.info("edge %s stopped: %s", node.id, counters)
    return 0


def _run(site, node, stop, pipe, real, sim_mode, seed, period, counters, cam_status, t_end) -> None:
    """The node loop on the bus (see module docstring)."""
    from schemas import keys
    from schemas.bus import Bus, HealthReporter
    from schemas.messages import NodeDetections, WorldTruth

    from schemas.shell.sd_notify import notifier

    sd = notifier()
    last_kinds: dict[str, str] = {}
    with Bus(site.zenoh, site=site.site, process="edge", source=node.id, stop=stop) as bus:
        pub = bus.publisher(keys.detections(site.site, node.id), NodeDetections)
        health = HealthReporter(bus, period_s=1.0)
        if sim_mode:
            sensors = _SimSensors(site, node, seed)
            truth_sub = bus.subscriber(keys.truth(site.site), WorldTruth)
            get = _sim_input(sensors, truth_sub, cam_status)
        else:
            get = real
        log.info("edge %s up (%s mode, %.1f Hz, cameras %s)", node.id, "sim" if sim_mode else "real",
                 node.camera_rate_hz, [c.id for c in node.cameras])
        sd.ready(f"edge {node.id} up")
        # Frames are triggered on a common time grid (multiples of the period
        # since the epoch), as PTP-synchronised camera triggers are on real
        # nodes: every node captures at the same instants, so the central layer
        # receives one consistent set per period instead of phases that drift
        # apart (which would age the oldest input of every plan by up to a period).
        stop.wait(period - time.time() % period)
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                got = get()
                if got is None:
                    counters["stalled"] += 1
                else:
                    dets, scan, capture_ns = got
                    frame = pipe.process(dets, scan)
                    frame.health.update(cam_status)
                    counters["frames"] += 1
                    pub.put(to_message(frame, capture_ns))
                    counters["published"] += 1
            except Exception as exc:  # noqa: BLE001 - the node must keep running; counted and logged
                counters["frame_errors"] += 1
                log.warning("frame failed: %s: %s", type(exc).__name__, exc)
            bad = [v for k, v in cam_status.items() if k != "lidar" and v not in ("ok", "starting")]
            kinds = {k: v.split(":")[0] for k, v in cam_status.items()}
            n_cams = len(node.cameras)
            health.tick(status="ok" if not bad else ("failed" if len(bad) == n_cams else "degraded"),
                        counters=counters, detail=dict(cam_status), force=kinds != last_kinds)  # changes at once
            last_kinds = kinds
            sd.tick()  # systemd's watchdog: this loop is alive
            stop.wait(period - time.time() % period)  # the next grid instant; a missed one is skipped
        health.tick(status="ok", counters=counters, detail=dict(cam_status), force=True)


def _sim_input(sensors: _SimSensors, truth_sub, cam_status: dict):
    state = {"last_ns": -1}

    def get():
        truth = truth_sub.latest()
        if truth is None or truth.stamp_ns == state["last_ns"]:
            for k in cam_status:
                if cam_status[k] == "ok":
                    cam_status[k] = "stalled"
            return None
        state["last_ns"] = truth.stamp_ns
        frame = sensors.frame(truth)
        t = _stamp_s(truth.stamp_ns)
        dets = []
        for det in sensors.dets:
            try:
                dets.append(det.detect(frame, t))
                cam_status[det.camera.id] = "ok"
            except Exception as exc:  # noqa: BLE001 - one camera failing must not stop the node
                dets.append(None)
                cam_status[det.camera.id] = f"failed: {type(exc).__name__}"
        scan = sensors.lidar.scan(frame, t) if sensors.lidar is not None else None
        return dets, scan, truth.stamp_ns

    return get


class _RealInput:
    """Cameras (one grab thread each, `edge_node.capture`) + LiDAR (live Velodyne or replay) -> one frame set.

    Each call takes every camera's newest frame (a camera without a new one is
    skipped for this frame: 'stale' counted; without any for `fail_after_s`
    it is 'failed' and reopened with backoff by its thread, the others go on),
    detects, and pairs the newest LiDAR scan if it is within `lidar.max_age_s`
    of the newest camera stamp (else none, Health `lidar: stale ...`).
    """

    def __init__(self, site, node, cam_status: dict, counters: dict) -> None:
        from edge_node.capture import CameraCapture
        from edge_node.detectors import make_detector
        from edge_node.sources import LidarReplaySource

        from schemas.errors import ConfigError

        self.cam_status, self.counters = cam_status, counters
        self.cams, self.detectors = [], []
        for c in node.cameras:
            if c.source is None:
                raise ConfigError(f"camera {c.id}: real mode needs nodes.cameras.source (device index, URL or file)")
        try:  # a missing or unloadable model is a one-line error naming the key, not a traceback
            self.detectors = [make_detector(site.perception.detector, c, site.perception.sim_noise)
                              for c in node.cameras]
        except (OSError, ValueError, RuntimeError, ImportError) as exc:
            raise ConfigError(f"perception.detector ({site.perception.detector.backend}, model_path = "
                              f"{site.perception.detector.model_path}): {exc}") from None
        self.lidar_cfg = node.lidar
        self.lidar = None
        try:
            if node.lidar is not None and node.lidar.live is not None:
                from edge_node.lidar.live import VelodyneLiveSource

                self.lidar = VelodyneLiveSource(node.lidar)
            elif node.lidar is not None and node.lidar.replay is not None:
                self.lidar = LidarReplaySource(node.lidar.replay, node.lidar, start=time.time(), loop=True)
        except (OSError, ValueError, ImportError) as exc:
            key = "live" if node.lidar.live is not None else "replay"
            raise ConfigError(f"nodes {node.id}: lidar.{key} = {getattr(node.lidar, key)}: {exc}") from None
        for c in node.cameras:  # last: nothing to stop if the above failed
            self.cams.append(CameraCapture(c.source, c.id, site.perception.capture))
        if self.lidar is not None:
            cam_status["lidar"] = "starting"

    def __call__(self):
        from edge_node.lidar.live import fresh

        dets, stamps = [], []
        for cam, det in zip(self.cams, self.detectors):
            frame = cam.take()
            for k, v in cam.counters.items():
                self.counters[f"{cam.camera_id}.{k}"] = v
            if frame is None:
                dets.append(None)
                self.cam_status[cam.camera_id] = cam.health()
                continue
            try:
                dets.append(det.detect(frame.image, frame.stamp))
                stamps.append(frame.stamp)
                self.cam_status[cam.camera_id] = "ok"
            except Exception as exc:  # noqa: BLE001 - one camera failing must not stop the node
                dets.append(None)
                self.cam_status[cam.camera_id] = f"failed: {type(exc).__name__}: {exc}"[:200]
        if not stamps:
            return None
        scan = None
        if self.lidar is not None:
            scan, why = fresh(self.lidar.latest(max(stamps)), max(stamps), self.lidar_cfg.max_age_s)
            self.cam_status["lidar"] = why
            self.counters["lidar.stale"] = self.counters.get("lidar.stale", 0) + (scan is None)
            for k, v in getattr(self.lidar, "counters", {}).items():
                self.counters[f"lidar.{k}"] = v
        return dets, scan, int(min(stamps) * 1e9)

    def close(self) -> None:
        for cam in self.cams:
            cam.close()
        if hasattr(self.lidar, "close"):
            self.lidar.close()


def _real_input(site, node, cam_status: dict, counters: dict | None = None) -> _RealInput:
    return _RealInput(site, node, cam_status, {} if counters is None else counters)


if __name__ == "__main__":
    raise SystemExit(main())
