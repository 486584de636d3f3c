"""Real camera capture and LiDAR inputs: MJPG files, a loopback HTTP MJPEG camera, live VLP-16 packets."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from edge_node.capture import CameraCapture
from edge_node.lidar.live import VelodyneLiveSource, fresh
from edge_node.sources import LidarReplaySource
from sapcope.launcher import free_port
from schemas.config import load_site
from schemas.config.perception import CaptureConfig
from sim.mjpeg_server import frame_sent_at, make_server
from sim.velodyne_packets import VelodyneEmitter
from tests.conftest import REPO

SITE = REPO / "deploy" / "site.toml"
VLP16 = ["nodes.isn1.lidar.vfov_deg=[-15.0, 15.0]", "nodes.isn1.lidar.pitch_deg=20.0"]


def write_video(path, n=50, fps=25.0, size=(640, 480)):
    """A recorded camera: MJPG in .avi, MPEG-4 part 2 in .mp4 (frame number drawn in)."""
    fourcc = "mp4v" if str(path).endswith(".mp4") else "MJPG"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert out.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0], 3), 40, np.uint8)
        cv2.putText(img, str(i), (50, 200), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
        out.write(img)
    out.release()
    return path


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _serve(fps=25.0):
    srv = make_server(0, fps)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    return srv, f"http://127.0.0.1:{srv.server_address[1]}/stream.mjpg"


@pytest.mark.parametrize("name", ["cam.avi", "cam.mp4"])
def test_a_video_file_plays_like_a_camera_at_its_rate_and_loops(tmp_path, name):
    path = write_video(tmp_path / name, n=20, fps=25.0)
    with CameraCapture(str(path), "isn1/left", CaptureConfig()) as cam:
        frames, t_end = [], time.time() + 2.0
        while time.time() < t_end:
            time.sleep(0.1)
            f = cam.take()
            if f is not None:
                frames.append(f)
        assert cam.health() == "ok"
        grabbed = cam.counters["grabbed"]
    assert 25 <= grabbed <= 60, grabbed  # 25 fps for 2 s (fewer when the machine is loaded), past the 20 frames
    stamps = np.array([f.stamp for f in frames])
    assert np.all(np.diff(stamps) > 0) and all(f.stamp_source == "host" for f in frames)
    assert cam.counters["dropped"] >= grabbed - len(frames) - 1  # 25 fps taken at 10 Hz: the rest dropped


def test_frame_age_with_and_without_the_grab_thread():
    """25 fps stream read at 10 Hz: with the grab thread the frame used is at most one frame period plus
    the processing a frame needs (decode, take) old (p99, from its stamp); read in the loop it grows with
    the backlog while its stamp says "now" (the true age comes from the send time drawn in each frame)."""
    srv, url = _serve(25.0)
    try:
        result = {}
        for thread in (True, False):
            ages, true_ages, stamp_err, proc = [], [], [], []
            with CameraCapture(url, "isn1/left", CaptureConfig(grab_thread=thread)) as cam:
                t_end = time.time() + 4.0
                while time.time() < t_end:
                    time.sleep(0.1 - time.time() % 0.1)
                    t0 = time.time()
                    f = cam.take()
                    if f is None:
                        continue
                    proc.append(time.time() - t0)
                    sent = frame_sent_at(f.image, t0)
                    ages.append(t0 - f.stamp)
                    true_ages.append(t0 - sent)
                    stamp_err.append(f.stamp - sent)
                decode = np.percentile(cam.decode_s, 99)
            age, true_age = np.percentile(ages[5:], 99), np.percentile(true_ages[5:], 99)
            bound = 1 / 25 + decode + np.percentile(proc, 99)
            result[thread] = (age, bound, true_age, np.percentile(np.abs(stamp_err), 99))
            print(f"grab_thread={thread}: age from the stamp p99 {age * 1e3:.1f} ms (bound {bound * 1e3:.1f} ms), "
                  f"true age p50 {np.median(true_ages[5:]) * 1e3:.1f} ms p99 {true_age * 1e3:.1f} ms, "
                  f"|stamp - send| p99 {result[thread][3] * 1e3:.1f} ms")
        age, bound, true_age, err = result[True]
        assert age <= bound, result
        assert true_age < 0.2 and err < 0.1, result  # the stamp is near the send time, the frame is fresh
        assert result[False][2] > 0.3 and result[False][3] > 0.3, result  # old frames stamped "now"
    finally:
        srv.shutdown()
        srv.server_close()


def test_a_killed_stream_is_failed_within_2_s_and_ok_after_it_returns(tmp_path):
    port = free_port()
    cmd = [sys.executable, "-m", "sim.mjpeg_server", "--port", str(port), "--fps", "25"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    other = write_video(tmp_path / "other.avi")
    cfg = CaptureConfig()
    try:
        proc.stdout.readline()
        with CameraCapture(f"http://127.0.0.1:{port}/stream.mjpg", "isn1/left", cfg) as cam, \
                CameraCapture(str(other), "isn1/right", cfg) as cam2:
            deadline = time.time() + 10
            while cam.health() != "ok" and time.time() < deadline:
                cam.take(), time.sleep(0.1)
            assert cam.health() == "ok" and cam2.health() == "ok"
            proc.kill()
            proc.wait()
            t_kill = time.time()
            while not cam.health().startswith("failed") and time.time() < t_kill + 5:
                cam.take(), cam2.take(), time.sleep(0.05)
            t_failed = time.time() - t_kill
            print(f"failed after {t_failed:.2f} s: {cam.health()}")
            assert t_failed < 2.0
            assert cam2.health() == "ok"  # the other camera keeps working
            proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
            proc.stdout.readline()
            t_back = time.time()
            while cam.health() != "ok" and time.time() < t_back + 10:
                cam.take(), time.sleep(0.05)
            print(f"ok again {time.time() - t_back:.2f} s after the stream returned")
            assert cam.health() == "ok" and cam.counters["reopens"] >= 1
    finally:
        proc.kill()
        proc.wait()


def test_an_unopenable_source_is_failed_not_a_crash():
    cfg = CaptureConfig(open_timeout_s=0.5, retry_min_s=0.1, retry_max_s=0.2, fail_after_s=0.3)
    with CameraCapture("/nonexistent/cam.avi", "isn1/left", cfg) as cam:
        time.sleep(0.6)
        assert cam.take() is None
        assert cam.health().startswith("failed: cannot open")
        assert cam.counters["reopens"] >= 1


def test_live_velodyne_packets_on_loopback_decode_to_the_simulated_scan():
    from scipy.spatial import cKDTree

    site = load_site(SITE, VLP16)
    node = site.node("isn1")
    port = free_udp_port()
    src = VelodyneLiveSource(node.lidar.model_copy(update={"live": f"udp/127.0.0.1:{port}"}))
    em = VelodyneEmitter(node.lidar, site.hallway, ("127.0.0.1", port)).start()
    try:
        time.sleep(1.2)
        scan = src.latest()
        assert scan is not None and src.counters["scans"] >= 5 and src.counters["bad_packets"] == 0
        used, why = fresh(scan, time.time(), node.lidar.max_age_s)
        assert used is scan and why == "ok"
        truth = em.sim.scan(em.frame, 0.0).points  # world frame, same mount
        d, _ = cKDTree(truth).query(scan.points)
        assert scan.points.shape[0] > 0.8 * truth.shape[0]
        assert np.percentile(d, 50) < 0.05, np.percentile(d, [50, 90])
    finally:
        em.stop()
    time.sleep(node.lidar.max_age_s + 0.3)
    used, why = fresh(src.latest(), time.time(), node.lidar.max_age_s)
    src.close()
    assert used is None and why.startswith("stale")


def test_a_replay_is_retimed_looped_and_its_last_scan_goes_stale(tmp_path):
    site = load_site(SITE)
    cfg = site.node("isn1").lidar
    t = np.arange(5) * 0.1 + 1000.0
    counts = np.full(5, 3)
    np.savez(tmp_path / "scans.npz", t=t, counts=counts, points=np.ones((15, 3)))
    once = LidarReplaySource(tmp_path / "scans.npz", cfg, start=50.0)
    assert once.latest(49.0) is None
    assert once.latest(50.25).stamp == pytest.approx(50.2)
    last = once.latest(52.0)
    assert last.stamp == pytest.approx(50.4)
    assert fresh(last, 52.0, cfg.max_age_s)[0] is None  # the old behaviour returned it forever
    loop = LidarReplaySource(tmp_path / "scans.npz", cfg, start=50.0, loop=True)
    s = loop.latest(50.0 + 0.5 * 3 + 0.12)  # period = span 0.4 + 0.1
    assert s.stamp == pytest.approx(50.0 + 1.5 + 0.1)
    assert fresh(s, 51.62, cfg.max_age_s)[0] is s
