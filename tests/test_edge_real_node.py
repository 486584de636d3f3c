"""A real-mode `sapcope edge` node: recorded video files, live loopback VLP-16 packets, a TorchScript model
made here; and a node whose HTTP camera stream is killed and comes back."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from edge_node.camera import CameraGeometry
from edge_node.detectors.yolo_pose import letterbox
from sapcope.launcher import free_port
from schemas import keys
from schemas.bus import Bus
from schemas.config import load_site
from schemas.config.zenoh import ZenohConfig
from schemas.messages import Health, NodeDetections
from sim.detector_noise import SimFrame
from sim.skeleton import bodies_from_stature, pose_joints
from sim.velodyne_packets import VelodyneEmitter
from tests.conftest import REPO
from tests.test_edge_capture import free_udp_port, write_video

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::DeprecationWarning")]
SITE = REPO / "deploy" / "site.toml"
SIZE = 320
# How long the real-mode node is watched publishing: 20 s at 10 Hz is 200 frame instants, 6 loops of
# the 3 s video files and ~200 LiDAR rotations, so a stall, a repeated frame or a source that stops
# shows; every count below is per second of this window (the 60 s run this replaces asserted the
# same per-second rates, 40 s later).
RUN_S = 20.0


class _FixedHead(torch.nn.Module):
    """Ignores the image, emits one person (57-row head: person + robot classes)."""

    def __init__(self, head: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("head", head)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head + 0.0 * x.mean()


PERSON_XY = (4.5, 0.3)
# a VLP-16 facing the person from 2 m (forward -x, pitched 35 deg down: beams -50..-20 deg)
LIVE_VLP16 = ["nodes.isn1.lidar.vfov_deg=[-15.0, 15.0]", "nodes.isn1.lidar.pitch_deg=35.0",
              "nodes.isn1.lidar.yaw_deg=180.0"]


def person_joints() -> np.ndarray:
    """A person (1.72 m) standing at PERSON_XY, (17, 3)."""
    return pose_joints(np.array([PERSON_XY]), np.array([0.0]), np.array([0.0]), np.array([0.0]),
                       bodies_from_stature(np.array([1.72])))[0]


def person_model(path, cam) -> None:
    """A TorchScript model whose head holds the standing person as `cam` sees it."""
    joints = person_joints()
    px, ok = CameraGeometry(cam).project(joints)
    assert ok.all()
    _, r, pad = letterbox(np.zeros((cam.resolution[1], cam.resolution[0], 3), np.uint8), SIZE)
    lb = px * r + np.asarray(pad)
    x0, y0 = lb.min(0) - 4
    x1, y1 = lb.max(0) + 4
    head = np.zeros((4 + 2 + 51, 50), np.float32)
    head[0:4, 0] = [(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]
    head[4, 0] = 0.9
    head[6:, 0] = np.column_stack([lb, np.full(17, 0.9)]).reshape(-1)
    torch.jit.script(_FixedHead(torch.from_numpy(head[None]))).save(str(path))


def _site(tmp_path, router, extra):
    site_path = tmp_path / "site.toml"
    site_path.write_text(SITE.read_text())
    cam = load_site(site_path).node("isn1").camera("isn1/left")
    person_model(tmp_path / "pose.torchscript", cam)
    return site_path, [f"zenoh.connect=[\"{router}\"]", 'perception.detector.backend="torchscript"',
                       'perception.detector.model_path="pose.torchscript"', f"perception.detector.input_size={SIZE}",
                       "perception.detector.threads=1", *extra]


def _edge(site_path, sets, duration):
    cmd = [sys.executable, "-m", "sapcope.cli", "edge", "--site", str(site_path), "--node", "isn1",
           "--duration", str(duration)]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_real_node_on_video_files_and_a_live_lidar_publishes_at_its_rate_for_20_s(tmp_path, router):
    for side in ("left", "right"):
        write_video(tmp_path / f"{side}.avi", n=75, fps=25.0, size=(1280, 720))
    port = free_udp_port()
    site_path, sets = _site(tmp_path, router, [
        'nodes.isn1.cameras.left.source="left.avi"', 'nodes.isn1.cameras.right.source="right.avi"',
        f'nodes.isn1.lidar.live="udp/127.0.0.1:{port}"', *LIVE_VLP16])
    site = load_site(site_path, sets)
    check = subprocess.run([sys.executable, "-m", "sapcope.cli", "config", "check", str(site_path),
                            *sum([["--set", s] for s in sets], [])], capture_output=True, text=True, cwd=REPO)
    assert check.returncode == 0, check.stderr
    frame = SimFrame(person_joints()[None], np.array([0]), np.array([1.72]))
    emitter = VelodyneEmitter(site.node("isn1").lidar, site.hallway, ("127.0.0.1", port), frame=frame).start()
    msgs, healths = [], []
    with Bus(ZenohConfig(connect=(router,)), site=site.site, process="central", source="cl") as bus:
        sub = bus.subscriber(keys.detections(site.site, "isn1"), NodeDetections, capacity=2000)
        hsub = bus.subscriber(keys.health(site.site, "edge", "isn1"), Health, capacity=500)
        proc = _edge(site_path, sets, RUN_S + 35.0)
        try:
            t_first = None
            deadline = time.monotonic() + 60  # start-up: kernels load, cameras open
            while time.monotonic() < deadline:
                m = sub.recv(timeout=0.5)
                if m is not None:
                    t_first = time.monotonic()
                    msgs.append((t_first, m))
                    break
            assert t_first is not None, "no NodeDetections within 60 s of start"
            while time.monotonic() < t_first + RUN_S:
                m = sub.recv(timeout=0.2)
                if m is not None:
                    msgs.append((time.monotonic(), m))
                h = hsub.recv(timeout=0)
                while h is not None:
                    healths.append(h)
                    h = hsub.recv(timeout=0)
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=20)
            emitter.stop()
    assert proc.returncode == 0, err[-2000:]
    cap = np.array([m.header.capture_ns for _, m in msgs]) * 1e-9
    arrive = np.array([t for t, _ in msgs])
    rate = (len(msgs) - 1) / (arrive[-1] - arrive[0])
    gaps = np.diff(cap)
    print(f"{len(msgs)} NodeDetections in {RUN_S:.0f} s: {rate:.2f} Hz, capture-stamp gaps p50 {np.median(gaps):.3f} s "
          f"max {gaps.max():.3f} s; people per message {np.mean([m.pose.shape[0] for _, m in msgs]):.2f}; "
          f"lidar-constrained joints per message {np.mean([m.lidar_valid.sum() for _, m in msgs]):.1f}")
    # configured 10 Hz; the node skips a grid instant only when it did not get the CPU in time. Measured
    # on the shared 2-core machine: 10.0 Hz with the load average at 3, 9.1-9.9 Hz at 4-8, 4.4-7.0 Hz at
    # 10-20 (the node then got ~0.2 of a core of the ~0.3 it needs at 10 Hz: two 720p MJPG decodes at
    # 25 fps + the frame), hence the margin
    assert 4.0 <= rate <= 10.5 and len(msgs) >= 4.0 * RUN_S
    assert gaps.max() < 1.5 and np.all(gaps > 0)  # never stalled, never the same frame twice
    last = healths[-1]
    assert last.counters["frame_errors"] == 0 and last.status == "ok", last
    assert all(last.detail[c] == "ok" for c in ("isn1/left", "isn1/right")), last.detail
    assert sum(h.detail.get("lidar") == "ok" for h in healths) >= 0.8 * len(healths), [h.detail for h in healths]
    # > 5 scans/s of a 10 Hz VLP-16; > 1.7 dropped frames/s of 25 fps used at 10 Hz (15/s when on time)
    assert last.counters["lidar.scans"] > 5.0 * RUN_S and last.counters["isn1/left.dropped"] > RUN_S * 100 / 60
    # the left camera's person, located from the video frames' detections (the one model also puts a
    # person into the right camera's image, which that camera places elsewhere)
    near = [m.pose.shape[0] and np.min(np.linalg.norm(m.pose[:, :2] - PERSON_XY, axis=1)) < 0.3 for _, m in msgs]
    assert np.mean(near) > 0.95
    # and the live LiDAR's points on that person constrain its joints
    assert np.mean([m.lidar_valid.any() for _, m in msgs]) > 0.8


def test_a_killed_camera_stream_is_failed_in_health_within_2_s_and_ok_after_it_returns(tmp_path, router):
    ports = [free_port(), free_port()]
    serve = [sys.executable, "-m", "sim.mjpeg_server", "--fps", "25", "--size", "1280", "720", "--port"]
    servers = [subprocess.Popen(serve + [str(p)], cwd=REPO, stdout=subprocess.PIPE, text=True) for p in ports]
    for s in servers:
        s.stdout.readline()
    site_path, sets = _site(tmp_path, router, [
        f'nodes.isn1.cameras.left.source="http://127.0.0.1:{ports[0]}/stream.mjpg"',
        f'nodes.isn1.cameras.right.source="http://127.0.0.1:{ports[1]}/stream.mjpg"'])
    site = load_site(site_path, sets)

    def wait_for(hsub, pred, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            h = hsub.recv(timeout=0.05)
            if h is not None and pred(h):
                return h, time.monotonic()
        return None, time.monotonic()

    with Bus(ZenohConfig(connect=(router,)), site=site.site, process="central", source="cl") as bus:
        hsub = bus.subscriber(keys.health(site.site, "edge", "isn1"), Health, capacity=500)
        dsub = bus.subscriber(keys.detections(site.site, "isn1"), NodeDetections, capacity=500)
        proc = _edge(site_path, sets, 120.0)
        try:
            both_ok = lambda h: h.detail.get("isn1/left") == "ok" and h.detail.get("isn1/right") == "ok"  # noqa: E731
            h, _ = wait_for(hsub, both_ok, 60)
            assert h is not None, "cameras never both ok"
            servers[0].kill()
            servers[0].wait()
            t_kill = time.monotonic()
            h, t = wait_for(hsub, lambda h: h.detail.get("isn1/left", "").startswith("failed"), 5)
            assert h is not None, "the killed stream was never reported failed"
            print(f"killed stream reported failed after {t - t_kill:.2f} s: {h.detail['isn1/left']} "
                  f"(status {h.status}, right {h.detail['isn1/right']})")
            assert t - t_kill < 2.0
            assert h.status == "degraded" and h.detail["isn1/right"] == "ok"
            while dsub.recv(timeout=0) is not None:
                pass
            n = sum(dsub.recv(timeout=0.5) is not None for _ in range(10))
            assert n >= 8  # the other camera keeps the node publishing
            servers[0] = subprocess.Popen(serve + [str(ports[0])], cwd=REPO, stdout=subprocess.PIPE, text=True)
            servers[0].stdout.readline()
            t_back = time.monotonic()
            h, t = wait_for(hsub, both_ok, 10)
            assert h is not None, "the camera did not come back"
            print(f"ok again {t - t_back:.2f} s after the stream returned (reopens {h.counters['isn1/left.reopens']})")
            assert h.status == "ok" and h.counters["isn1/left.reopens"] >= 1
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=20)
            for s in servers:
                s.kill()
                s.wait()
    assert proc.returncode == 0, err[-2000:]
