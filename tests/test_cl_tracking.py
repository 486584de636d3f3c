"""Delay-aware tracker: identities through a crossing, out-of-order = in-order, clock offsets, baseline."""

import numpy as np
import pytest

from bench.delay import fir_reference_rows
from sim.cl_loop import run_cl, run_cl_with
from sim.node_detections import delay_frames, synthetic_frames
from sim.truth_world import simulate_world
from central_layer.baseline import BaselineFuser
from central_layer.clock import ClockOffsets
from central_layer.frames import NodeFrame
from central_layer.tracker import Tracker
from schemas.config.tracking import TrackerConfig


def _frame(node, t, xy, yaw, sigma=0.05, arrival=None, score=1.0):
    xy = np.atleast_2d(xy)
    P = xy.shape[0]
    pose = np.column_stack([xy, np.broadcast_to(yaw, (P,))])
    cov = np.broadcast_to(np.diag([sigma**2, sigma**2, 0.15**2]), (P, 3, 3)).copy()
    return NodeFrame(node, float(t), float(t if arrival is None else arrival), pose, cov, np.full(P, score))


def _run(frames, t_end, cfg, step=0.05):
    cl = Tracker(cfg)
    order = sorted(frames, key=lambda f: f.arrival)
    i, t = 0, 0.0
    while t <= t_end + 1e-9:
        while i < len(order) and order[i].arrival <= t:
            cl.ingest(order[i])
            i += 1
        cl.step(t)
        t += step
    return cl


def test_identities_survive_a_crossing():
    # A walks +x at y = -0.2, B walks -x at y = +0.2: they pass 0.4 m apart at x = 5 (t = 4 s)
    rng = np.random.default_rng(0)
    frames = []
    for k in range(81):
        t = 0.1 * k
        a = np.array([1.0 + 1.0 * t, -0.2])
        b = np.array([9.0 - 1.0 * t, 0.2])
        xy = np.stack([a, b]) + rng.normal(0, 0.04, (2, 2))
        yaw = np.array([0.0, np.pi]) + rng.normal(0, 0.1, 2)
        f = _frame("isn1", t, xy, 0.0)
        f.pose[:, 2] = yaw
        frames.append(f)
    cl = Tracker(TrackerConfig(estimate_clock_offsets=False))

    def ids_at(t_end):
        for f in frames:
            if f.stamp <= t_end + 1e-9 and f.stamp > ids_at.t_done:
                cl.ingest(f)
        ids_at.t_done = t_end
        cl.step(t_end)
        out = cl.tracks_at(t_end, confirmed_only=True)
        a = np.array([1.0 + t_end, -0.2])
        b = np.array([9.0 - t_end, 0.2])
        ia = out.track_id[np.argmin(np.linalg.norm(out.state[:, :2] - a, axis=1))]
        ib = out.track_id[np.argmin(np.linalg.norm(out.state[:, :2] - b, axis=1))]
        return ia, ib, out

    ids_at.t_done = -1.0
    a0, b0, _ = ids_at(2.0)
    assert a0 != b0
    a1, b1, out = ids_at(8.0)
    assert (a1, b1) == (a0, b0), "identities swapped or lost in the crossing"
    assert out.k == 2


def test_short_occlusion_keeps_identity():
    frames = [_frame("isn1", 0.1 * k, [1.0 + 1.2 * 0.1 * k, 0.0], 0.0) for k in range(60) if not 25 <= k < 33]
    cl = _run(frames, 6.0, TrackerConfig(estimate_clock_offsets=False))
    assert cl.counters["births"] == 1
    out = cl.tracks_at(5.9, confirmed_only=True)
    assert out.k == 1 and np.linalg.norm(out.state[0, :2] - [1.0 + 1.2 * 5.9, 0.0]) < 0.2


def test_robot_is_its_own_class():
    frames = []
    for k in range(30):
        t = 0.1 * k
        f = _frame("isn1", t, [2.0 + 0.5 * t, 0.0], 0.0)
        frames.append(
            NodeFrame(
                "isn1", t, t, f.pose, f.pose_cov, f.score,
                robot_pose=np.array([[2.2 + 0.5 * t, 0.1, 0.0]]),
                robot_pose_cov=np.diag([0.05**2, 0.05**2, 0.05**2])[None],
            )
        )
    cl = _run(frames, 3.0, TrackerConfig(estimate_clock_offsets=False))
    out = cl.tracks_at(2.9, confirmed_only=True)
    assert sorted(out.track_class.tolist()) == [0, 1]  # person and robot 0.2 m apart stay separate


def test_out_of_order_equals_in_order():
    world = simulate_world(4, 8.0, seed=3)
    frames = synthetic_frames(world, seed=4)
    cfg = TrackerConfig(estimate_clock_offsets=False)
    in_order = _run(delay_frames(frames, 0.1, 0.0, seed=1), 8.5, cfg)
    shuffled = _run(delay_frames(frames, 0.1, 0.05, seed=1), 8.5, cfg)  # 100 +- 50 ms: reordered
    assert shuffled.counters["refilters"] > 0
    a, b = in_order.tracks_at(8.0), shuffled.tracks_at(8.0)
    assert np.array_equal(a.track_id, b.track_id)
    assert np.allclose(a.state, b.state, atol=1e-9) and np.allclose(a.cov, b.cov, atol=1e-9)


def test_late_detection_is_used_not_dropped():
    # a person seen by isn1 only; isn2's frames arrive 300 ms late and still update the track
    frames = []
    for k in range(40):
        t = 0.1 * k
        frames.append(_frame("isn1", t, [1.0 + t, 0.0], 0.0))
        frames.append(_frame("isn2", t + 0.05, [1.0 + t + 0.05, 0.0], 0.0, arrival=t + 0.35))
    cl = _run(frames, 4.5, TrackerConfig(estimate_clock_offsets=False))
    assert cl.counters["too_late"] == 0 and cl.counters["frames"] == 80
    assert cl.counters["refilters"] > 10


def _clock_run(offset_s, estimate=True, seed=0, duration=30.0):
    world = simulate_world(6, duration, seed)
    frames = synthetic_frames(world, seed=seed + 1, clock_offsets_s={"isn1": offset_s})
    frames = delay_frames(frames, 0.05, 0.01, seed=seed + 2)
    cl = Tracker(TrackerConfig(estimate_clock_offsets=estimate))
    score = run_cl_with(cl, frames, world, warmup_s=10.0)
    return score.row()["de_m"], cl.clock


def test_80ms_clock_offset_is_estimated_and_compensated():
    """Bound asserted: track position error within 10 % of the no-offset run; offset within 25 ms."""
    de0, _ = _clock_run(0.0)
    de, clock = _clock_run(0.08)
    de_off, _ = _clock_run(0.08, estimate=False)
    assert clock.offset("isn1") == pytest.approx(0.08, abs=0.025)
    assert abs(clock.offset("isn2")) < 0.025
    assert de <= 1.10 * de0
    assert de_off > de  # without the estimate the same offset costs accuracy


@pytest.mark.parametrize("offset_s", [0.08, -0.08])
def test_clock_estimator_recovers_offset_from_pairs_and_arrivals(offset_s):
    # pure estimator: relative evidence r = -u (o_1 - o_2) + noise, arrivals = capture + 40 ms latency
    rng = np.random.default_rng(1)
    c = ClockOffsets({}, estimate=True, update_period_s=1.0)
    truth = {"isn1": offset_s, "isn2": 0.0}
    S = np.eye(2) * 0.1**2
    for k in range(400):
        t = 0.05 * k
        for n in truth:
            c.observe_arrival(n, t + truth[n], t + 0.04 + abs(rng.normal(0, 0.005)))
        u = 1.2 * np.array([np.cos(0.3 * k), np.sin(0.3 * k)])
        resid = {n: truth[n] - c.offset(n) for n in truth}
        r = -u * (resid["isn1"] - resid["isn2"]) + rng.normal(0, 0.1, 2)
        c.observe_pair("isn1", "isn2", u, r, S)
        c.maybe_update(t)
    assert c.offset("isn1") == pytest.approx(offset_s, abs=0.01)
    assert c.offset("isn2") == pytest.approx(0.0, abs=0.01)


def test_configured_offset_is_applied():
    c = ClockOffsets({"isn1": 0.08}, estimate=False)
    assert c.correct("isn1", 10.0) == pytest.approx(9.92)
    assert c.correct("isn2", 10.0) == pytest.approx(10.0)


def test_baseline_is_raw_latest_detections():
    b = BaselineFuser(TrackerConfig())
    b.ingest(_frame("isn1", 1.0, [[1.0, 0.0], [3.0, 0.5]], 0.0, arrival=1.2))
    b.ingest(_frame("isn1", 0.9, [[0.0, 0.0]], 0.0, arrival=1.3))  # received later: it wins (no stamps)
    b.ingest(_frame("isn2", 1.0, [[5.0, 0.0]], 0.0, arrival=1.25))
    out = b.tracks_at(2.0)
    assert out.k == 2
    assert np.allclose(np.sort(out.state[:, 0]), [0.0, 5.0])  # positions as detected: no extrapolation
    assert np.all(out.state[:, 3:] == 0.0)


def test_delay_aware_beats_baseline_under_delay():
    world = simulate_world(4, 12.0, 5)
    frames = delay_frames(synthetic_frames(world, seed=6), 0.2, 0.04, seed=7)
    cfg = TrackerConfig()
    da = run_cl(frames, world, "delay_aware", cfg).row()
    bl = run_cl(frames, world, "baseline", cfg).row()
    assert da["de_m"] < bl["de_m"] and da["ae_deg"] < bl["ae_deg"]


def test_fir_reference_extrapolates_and_grows_with_delay():
    """The reference predictor beats holding the latest detections, and a longer horizon costs it accuracy."""
    world = simulate_world(4, 12.0, 5)
    frames = synthetic_frames(world, seed=6)
    fir = {r["delay_ms"]: r["de_m"] for r in fir_reference_rows(frames, world, [0.0, 200.0], delay_seed=7)}
    held = run_cl(delay_frames(frames, 0.2, 0.04, seed=7), world, "baseline", TrackerConfig()).row()["de_m"]
    assert fir[0.0] < fir[200.0] < held


def _stopping_walk(t, v0=1.2, a=1.5, t_dec=4.0):
    """Along-x position of a walker at v0 who decelerates at a from t_dec to a standstill."""
    u = min(max(t - t_dec, 0.0), v0 / a)
    return v0 * min(t, t_dec) + v0 * u - 0.5 * a * u * u


def _stop_run(seed, delay_s=0.2, sigma=0.05):
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(100):
        t = 0.1 * k
        xy = [_stopping_walk(t) + rng.normal(0, sigma), rng.normal(0, sigma)]
        frames.append(_frame("isn1", t, xy, rng.normal(0, 0.1), sigma=sigma, arrival=t + 0.03 + delay_s))
    cl = Tracker(TrackerConfig(estimate_clock_offsets=False))
    order = sorted(frames, key=lambda f: f.arrival)
    x_stop, t_stop = _stopping_walk(100.0), 4.0 + 1.2 / 1.5
    i, t, over, after = 0, 0.0, [], []
    while t <= 9.5:
        while i < len(order) and order[i].arrival <= t:
            cl.ingest(order[i])
            i += 1
        cl.step(t)
        out = cl.tracks_at(t, confirmed_only=True)
        if out.k and t >= t_stop:
            over.append(out.state[0, 0] - x_stop)
            if t <= t_stop + 1.5:
                after.append(abs(out.state[0, 0] - x_stop))
        t += 0.05
    return max(over), float(np.mean(after))


def test_stopping_person_is_not_extrapolated_through():
    """A walker (1.2 m/s) stops at 1.5 m/s^2; data reach the CL 230 ms after capture.

    Bounds asserted, over 6 noise seeds: the published track overshoots the stop point by
    <= 0.29 m on average (constant speed over the 230 ms horizon alone would put it up to
    ~0.28 m past it, plus the filter's lag in seeing the deceleration), and within the 1.5 s
    after the stop it lies on average within 0.065 m of the standing person. Measured: 0.24 m
    and 0.047 m with the stopping model in the IMM; 0.31 m and 0.088 m with only the two CVTR
    models (both bounds then fail).
    """
    r = np.array([_stop_run(seed) for seed in range(6)])
    assert r[:, 0].mean() <= 0.29
    assert r[:, 1].mean() <= 0.065


def _use_imm_spec(monkeypatch):
    """Make the tracker run the IMM's numpy specification (tests/reference/tracking_kernel_spec.py)
    instead of the compiled kernels."""
    from central_layer import ekf, imm
    from tests.reference import tracking_kernel_spec as spec

    calls = []

    def predict_combined(xs, Ps, mu, dt, models):
        calls.append("predict")
        noises = [ekf.ProcessNoise(*row) for row in models.noise]
        x1, P1, c = spec.predict_batch(xs, Ps, mu, dt, noises, models.rates)
        return (x1, P1, c, *spec.combine_batch(x1, P1, c))

    def update_detections(xs, Ps, c, pos, pos_cov, yaw, yaw_var, rows, use_yaw, no_yaw_var):
        calls.append("update")
        rows, use_yaw = np.asarray(rows), np.asarray(use_yaw, bool)
        K, M = c.shape
        z = np.repeat(np.column_stack([pos[rows], yaw[rows]])[:, None, :], M, axis=1)
        z[~use_yaw, :, 2] = xs[~use_yaw, :, 2]
        R = np.zeros((K, 3, 3))
        R[:, :2, :2] = pos_cov[rows]
        R[:, 2, 2] = np.where(use_yaw, yaw_var[rows], no_yaw_var)
        x1, P1, mu = spec.update_batch(xs, Ps, c, z, R)
        return (x1, P1, mu, *spec.combine_batch(x1, P1, mu), None)

    monkeypatch.setattr(imm, "predict_combined", predict_combined)
    monkeypatch.setattr(imm, "update_detections", update_detections)
    monkeypatch.setattr(imm, "combine_batch", spec.combine_batch)
    return calls


def _people_and_robot_frames():
    """Delayed, reordered frames of 4 walkers seen by the nodes, plus the robot (2-model IMM) on isn1."""
    world = simulate_world(4, 6.0, seed=11)
    frames = delay_frames(synthetic_frames(world, seed=12), 0.1, 0.05, seed=13)
    out = []
    for f in frames:
        if f.node_id == "isn1":
            t = f.stamp
            f = NodeFrame(
                f.node_id, f.stamp, f.arrival, f.pose, f.pose_cov, f.score,
                robot_pose=np.array([[6.0 + 0.4 * t, -1.0 + 0.2 * np.sin(t), 0.3 + 0.1 * t]]),
                robot_pose_cov=np.diag([0.04**2, 0.04**2, 0.05**2])[None],
            )
        out.append(f)
    return out


def test_compiled_tracker_equals_the_imm_spec(monkeypatch):
    """The tracker on the compiled IMM kernels gives the numpy specification's tracks to 1e-9
    (people with the stopping model, the robot's 2-model IMM, out-of-order re-filtering, publish extrapolation)."""
    frames = _people_and_robot_frames()
    cfg = TrackerConfig(estimate_clock_offsets=False)
    fast = _run(frames, 6.5, cfg)
    with monkeypatch.context() as m:
        calls = _use_imm_spec(m)
        ref = _run(frames, 6.5, cfg)
        assert "predict" in calls and "update" in calls  # the specification really ran
        ref_out = [ref.tracks_at(t) for t in (6.0, 6.2, 5.9)]
    assert fast.counters == ref.counters and fast.counters["refilters"] > 0
    for t, b in zip((6.0, 6.2, 5.9), ref_out):
        a = fast.tracks_at(t)
        assert a.k >= 5 and sorted(set(a.track_class.tolist())) == [0, 1]
        assert np.array_equal(a.track_id, b.track_id)
        d = a.state - b.state
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d).max() <= 1e-9 and np.abs(a.cov - b.cov).max() <= 1e-9
