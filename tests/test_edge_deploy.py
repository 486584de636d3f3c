"""Deploying a real node: --set into list items, paths against the site file, detector backends, config check."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch  # the torch extra, which `make test` installs

from bench.tiny_pose import export, make_model
from edge_node.detectors import make_detector
from edge_node.detectors.yolo_pose import OnnxPoseDetector, TorchScriptPoseDetector, head_classes
from schemas.config import load_site
from schemas.config.perception import DetectorConfig
from schemas.errors import ConfigError
from tests.conftest import REPO

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")
SITE = REPO / "deploy" / "site.toml"


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return export(make_model(n_classes=1), tmp_path_factory.mktemp("models"), 320)


def test_set_reaches_list_items_by_id_or_index():
    site = load_site(SITE, ["nodes.isn1.cameras.left.fx=612.5", "nodes.1.cameras.1.k1=0.01",
                            "nodes.isn2.lidar.max_age_s=0.5", "nodes.isn1.cameras.isn1/right.cy=300.0"])
    assert site.node("isn1").camera("isn1/left").fx == 612.5
    assert site.node("isn2").camera("isn2/right").k1 == 0.01
    assert site.node("isn2").lidar.max_age_s == 0.5
    assert site.node("isn1").camera("isn1/right").cy == 300.0
    for bad, message in [("nodes.isn7.camera_rate_hz=5", r"no single item 'isn7' in nodes \(ids: isn1, isn2"),
                         ("nodes.3.camera_rate_hz=5", "nodes has 2 item"),
                         ("nodes.isn1.cameras.fx=5", "'cameras' is an array of tables; name an item"),
                         ("nodes.isn1.cameras.left.fxx=5", r"unknown key 'fxx' in \[nodes.0.cameras.0\]"),
                         ("nodes.isn1.cameras.left.fx=-5", r"nodes.0.cameras.0.fx: Input should be greater than 0"),
                         ("mpc.n_p.x=1", "'n_p' is not a table")]:
        with pytest.raises(ConfigError, match=message):
            load_site(SITE, [bad])


def test_relative_paths_resolve_against_the_site_file(tmp_path):
    (tmp_path / "cfg").mkdir()
    site_path = tmp_path / "cfg" / "site.toml"
    site_path.write_text(SITE.read_text())
    site = load_site(site_path, ['perception.detector.backend="onnx"', 'perception.detector.model_path="m/pose.onnx"',
                                 'nodes.isn1.cameras.left.source="videos/left.avi"',
                                 'nodes.isn1.cameras.right.source="rtsp://10.0.0.5/stream"',
                                 'nodes.isn2.cameras.left.source="0"', 'nodes.isn1.lidar.replay="scans.npz"'])
    assert site.perception.detector.model_path == tmp_path / "cfg" / "m" / "pose.onnx"
    assert site.node("isn1").camera("isn1/left").source == str(tmp_path / "cfg" / "videos" / "left.avi")
    assert site.node("isn1").camera("isn1/right").source == "rtsp://10.0.0.5/stream"
    assert site.node("isn2").camera("isn2/left").source == "0"
    assert site.node("isn1").lidar.replay == str(tmp_path / "cfg" / "scans.npz")


def test_onnx_and_torchscript_backends_agree_and_read_the_class_count(models):
    ts, onnx = models
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    a = TorchScriptPoseDetector(ts, input_size=320, conf_threshold=0.3)
    b = OnnxPoseDetector(onnx, input_size=320, conf_threshold=0.3)
    da, db = a.detect(img, 1.0), b.detect(img, 1.0)
    assert a.n_classes == b.n_classes == 1  # a stock (person-only) export needs no flag
    assert da.n == db.n and da.n > 0
    np.testing.assert_allclose(da.bbox_px, db.bbox_px, atol=1e-2)
    np.testing.assert_allclose(da.keypoints_px, db.keypoints_px, atol=1e-2)
    with pytest.raises(ValueError, match="robot_class = true but the model's head has 56 rows"):
        OnnxPoseDetector(onnx, input_size=320, robot_class=True).detect(img, 0.0)
    with pytest.raises(ValueError, match="expected 56"):
        head_classes(60, None)


def test_detector_config_device_and_factory(models):
    ts, onnx = models
    with pytest.raises(ValueError, match="device"):
        DetectorConfig(backend="onnx", model_path=onnx, device="gpu0")
    with pytest.raises(ValueError, match="needs detector.model_path"):
        DetectorConfig(backend="onnx")
    site = load_site(SITE)
    cam = site.node("isn1").camera("isn1/left")
    det = make_detector(DetectorConfig(backend="onnx", model_path=onnx, input_size=320, threads=1), cam)
    assert isinstance(det, OnnxPoseDetector) and det.camera_id == "isn1/left"
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA"):
            TorchScriptPoseDetector(ts, device="cuda")


def _check(site_path, *sets):
    args = [sys.executable, "-m", "sapcope.cli", "config", "check", str(site_path)]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, cwd=REPO)


def test_config_check_fails_naming_a_missing_model_file_and_its_key(tmp_path, models):
    site_path = tmp_path / "site.toml"
    site_path.write_text(SITE.read_text())
    r = _check(site_path, 'perception.detector.backend="torchscript"', 'perception.detector.model_path="nope.pt"')
    assert r.returncode == 2
    assert f"perception.detector.model_path = {tmp_path / 'nope.pt'}: does not exist" in r.stderr
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    r = _check(site_path, 'perception.detector.backend="onnx"', 'perception.detector.model_path="bad.onnx"')
    assert r.returncode == 2 and "bad.onnx: does not load" in r.stderr
    ts, onnx = models
    r = _check(site_path, 'perception.detector.backend="onnx"', f'perception.detector.model_path="{onnx}"',
               "perception.detector.input_size=320", "perception.detector.robot_class=false",
               'nodes.isn1.cameras.left.source="left.avi"',
               'nodes.isn1.lidar.replay="scans.npz"')
    assert r.returncode == 2
    assert f"nodes[0].cameras[0].source = {tmp_path / 'left.avi'}: does not exist" in r.stderr
    assert "nodes[0].lidar.replay" in r.stderr and "does not exist" in r.stderr
    assert "model_path" not in r.stderr and f"perception.detector.model_path = {onnx}: ok" in r.stdout


def test_config_check_follows_the_zenoh_config_to_its_tls_files(tmp_path):
    conf = tmp_path / "client.json5"
    (tmp_path / "ca.pem").write_text("x")
    conf.write_text('{ mode: "client", transport: { link: { tls: { root_ca_certificate: "%s", '
                    'connect_certificate: "%s" } } } }' % (tmp_path / "ca.pem", tmp_path / "me.pem"))
    site_path = tmp_path / "site.toml"
    site_path.write_text(SITE.read_text())
    r = _check(site_path, 'zenoh.config_file="client.json5"')
    assert r.returncode == 2
    assert f"transport.link.tls.connect_certificate = {tmp_path / 'me.pem'}: does not exist" in r.stderr
    assert "root_ca_certificate" not in r.stderr
    (tmp_path / "me.pem").write_text("x")
    r = _check(site_path, 'zenoh.config_file="client.json5"')
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("ok")


def test_a_real_node_with_a_missing_model_exits_2_naming_the_key(tmp_path):
    site_path = tmp_path / "site.toml"
    site_path.write_text(SITE.read_text())
    args = [sys.executable, "-m", "sapcope.cli", "edge", "--site", str(site_path), "--node", "isn1", "--duration", "5"]
    for s in ('perception.detector.backend="onnx"', 'perception.detector.model_path="models/pose.onnx"',
              'nodes.isn1.cameras.left.source="left.avi"', 'nodes.isn1.cameras.right.source="right.avi"',
              'zenoh.connect=["tcp/127.0.0.1:9"]'):
        args += ["--set", s]
    r = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert f"perception.detector (onnx, model_path = {tmp_path / 'models' / 'pose.onnx'})" in r.stderr
    assert "does not exist" in r.stderr
