"""One node frame end to end on simulated sensors, and the node's wire conversion."""

import numpy as np

from central_layer.frames import NodeFrame
from edge_node.node import to_message
from edge_node.pipeline import EdgePipeline
from schemas.codec import decode, encode
from schemas.config import load_site
from schemas.geometry import hallway_rects
from schemas.messages import NodeDetections
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar
from sim.walkers import Walkers

SITE = "deploy/site.toml"


def _setup(seed=0):
    site = load_site(SITE)
    node = site.node("isn1")
    rng = np.random.default_rng(seed)
    rects = hallway_rects(site.hallway)
    dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
    lidar = SimLidar(node.lidar, rects, rng)
    w = Walkers(5, seed=seed)
    w.s = np.array([1.5, 3.5, 5.0, 8.0, 10.0])
    return site, node, rects, dets, lidar, w


def test_pipeline_estimates_people_near_the_truth_and_outputs_are_finite():
    site, node, rects, dets, lidar, w = _setup()
    pipe = EdgePipeline(node, site.perception, rects)
    errs = []
    for k in range(4):
        st = w.step(0.1)
        frame = SimFrame(w.joints(st), np.arange(5), w.body.stature)
        out = pipe.process([d.detect(frame, 0.1 * k) for d in dets], lidar.scan(frame, 0.1 * k))
        for name, val in out.wire_fields().items():
            if isinstance(val, np.ndarray) and val.dtype.kind == "f":
                assert np.all(np.isfinite(val)), name
        assert out.view_keypoints_px.dtype == np.float32 and out.view_person.dtype == np.int32
        assert set(out.timings_ms) >= {"undistort", "backproject", "mle", "lidar"}
        assert out.camera_capture_ns.shape == (2,)
        for p in range(out.n_persons):
            d = np.linalg.norm(st.position - out.position[p], axis=1)
            errs.append(d.min())
    errs = np.array(errs)
    assert len(errs) >= 12
    assert np.median(errs) < 0.15


def test_pipeline_survives_a_missing_camera_and_no_people():
    site, node, rects, dets, lidar, w = _setup(1)
    pipe = EdgePipeline(node, site.perception, rects)
    st = w.step(0.1)
    frame = SimFrame(w.joints(st), np.arange(5), w.body.stature)
    out = pipe.process([None, dets[1].detect(frame, 2.5)], None)
    assert out.camera_capture_ns[0] == 0 and out.camera_capture_ns[1] == 2_500_000_000
    empty = SimFrame(np.zeros((0, 17, 3)), np.zeros(0, np.int64), np.zeros(0))
    out = pipe.process([d.detect(empty, 0.1) for d in dets], lidar.scan(empty, 0.1))
    assert out.n_persons == 0 and out.view_mean.shape == (0, 17, 3)


def test_the_central_view_of_an_edge_frame_is_the_same_built_directly_or_over_the_wire():
    """`EdgeFrame` (the node's result) and `central_layer.frames.NodeFrame` (the CL's view of a
    received frame) are two stages of one frame: NodeFrame.from_fields(edge frame) equals
    NodeFrame.from_message(decoded NodeDetections of it), field by field."""
    site, node, rects, dets, lidar, w = _setup(2)
    pipe = EdgePipeline(node, site.perception, rects)
    pos, tan = w.path.at(np.array([4.0]))
    robot = np.array([pos[0, 0], pos[0, 1], np.arctan2(tan[0, 1], tan[0, 0])])
    st = w.step(0.1)
    frame = SimFrame(w.joints(st), np.arange(5), w.body.stature, robot_pose=robot, robot_size=np.array([2.6, 1.0]))
    out = pipe.process([d.detect(frame, 1.5) for d in dets], lidar.scan(frame, 1.5))
    assert out.n_persons >= 3 and out.robot_position.shape[0] >= 1
    capture_ns = int(out.camera_capture_ns.min())
    msg = decode(encode(to_message(out, capture_ns)), NodeDetections)
    direct = NodeFrame.from_fields(out, stamp=capture_ns * 1e-9, arrival=2.0)
    wired = NodeFrame.from_message(msg, arrival=2.0)
    for name in direct.__dataclass_fields__:
        a, b = getattr(direct, name), getattr(wired, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        else:
            assert a == b, name
    assert set(out.wire_fields()) & {"person_truth_id", "ground_plane_xy", "yaw_frame", "yaw_var_frame"} == set()
