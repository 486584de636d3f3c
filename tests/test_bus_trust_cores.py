"""Trust at the door, without processes: command signatures, the gate's
ordering, the limits on a jumping command stream, and the plausibility
screens of detections and robot states (issue 13, items 5 and 6)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from app_layer import command_gate as cg
from app_layer.watchdog import BridgeController
from central_layer import plausibility as pl
from central_layer.perception_node import PerceptionLoop
from schemas import signing
from schemas.config import load_site
from schemas.config.bridge import BridgeConfig
from schemas.geometry import HallwayGeometry
from tests.conftest import REPO
from tests.test_cl_node import _detections

SITE = load_site(REPO / "deploy" / "site.toml")
HALLWAY = HallwayGeometry.from_config(SITE.hallway)
T0 = 1_700_000_000.0


# -- signatures -------------------------------------------------------------------


def test_keygen_writes_a_private_key_only_its_owner_reads(tmp_path):
    private, public = signing.generate_keypair(tmp_path / "k")
    assert stat.S_IMODE(os.stat(private).st_mode) == 0o600
    assert b"PRIVATE" in private.read_bytes() and b"PUBLIC" in public.read_bytes()
    signer, verifier = signing.Signer.from_file(private), signing.Verifier.from_file(public)
    sig = signer.sign("sapcope/s/robot/bed1/cmd", b"payload")
    assert verifier.check("sapcope/s/robot/bed1/cmd", b"payload", sig) is None


def test_signature_binds_key_payload_and_signer(tmp_path):
    signer = signing.Signer.from_file(signing.generate_keypair(tmp_path / "a")[0])
    other = signing.Signer.from_file(signing.generate_keypair(tmp_path / "b")[0])
    verifier = signer.verifier()
    key, payload = "sapcope/s/robot/bed1/cmd", b"\x01\x02command"
    sig = signer.sign(key, payload)
    assert verifier.check(key, payload, sig) is None
    assert verifier.check(key, payload + b"x", sig) == signing.BAD_SIGNATURE  # payload changed
    assert verifier.check("sapcope/s/robot/bed2/cmd", payload, sig) == signing.BAD_SIGNATURE  # moved to bed2
    assert verifier.check(key, payload, other.sign(key, payload)) == signing.BAD_SIGNATURE  # someone else's key
    assert verifier.check(key, payload, None) == signing.UNSIGNED
    assert verifier.check(key, payload, b"") == signing.UNSIGNED
    assert verifier.check(key, payload, b"short") == signing.BAD_SIGNATURE


def test_key_file_errors_are_one_line_and_name_the_file(tmp_path):
    with pytest.raises(signing.KeyFileError, match="does not exist.*keygen"):
        signing.Verifier.from_file(tmp_path / "missing.pem")
    bad = tmp_path / "bad.pem"
    bad.write_text("not a key")
    with pytest.raises(signing.KeyFileError, match="bad.pem"):
        signing.Signer.from_file(bad)
    private, public = signing.generate_keypair(tmp_path)
    with pytest.raises(signing.KeyFileError, match="command_verify.pem: not an unencrypted PEM private key"):
        signing.Signer.from_file(public)  # a public key where the private one belongs


def test_site_resolves_key_paths_relative_to_the_site_file(tmp_path):
    text = (REPO / "deploy" / "site.toml").read_text()
    site_file = tmp_path / "site.toml"
    site_file.write_text(text)
    site = load_site(site_file, ["bridge.command_public_key=keys/v.pem", "central.command_key=keys/s.pem"])
    assert site.bridge.command_public_key == tmp_path / "keys" / "v.pem"
    assert site.central.command_key == tmp_path / "keys" / "s.pem"


# -- the command stream ---------------------------------------------------------------


def test_a_command_stream_that_jumps_in_speed_is_limited_not_followed():
    """0 -> 0.7 m/s in one command: the bed follows at the rate limit (1 m/s^2),
    never faster, and never beyond the absolute limit, whatever is commanded."""
    cfg = BridgeConfig()
    ctrl = BridgeController.from_config(cfg)
    dt, t = 0.02, 0.0
    ctrl.step(t)
    speeds = []
    for k in range(100):
        t += dt
        target = np.array([0.7, 0.7, 0.0, 0.0]) if k < 50 else np.array([50.0, -50.0, 3.0, -3.0])
        ctrl.command(target, t + 0.5, t)
        speeds.append(ctrl.step(t).copy())
    u = np.array(speeds)
    du = np.abs(np.diff(np.vstack([np.zeros(4), u]), axis=0)) / dt
    assert np.all(du[:, :2] <= cfg.rate_limit[0] + 1e-9) and np.all(du[:, 2:] <= cfg.rate_limit[2] + 1e-9)
    assert np.all(np.abs(u) <= np.asarray(cfg.abs_limit) + 1e-12)
    assert u[4, 0] == pytest.approx(5 * dt * cfg.rate_limit[0])  # 0.1 m/s after 0.1 s, not 0.7


def test_a_replayed_or_forged_command_moves_the_bed_no_longer_than_a_real_one():
    """One command (however long its valid_until) holds the bed at most the
    watchdog timeout; a replay of it is rejected; so the bed stops as after a
    real command that was not followed by another."""
    cfg = BridgeConfig()
    gate, ctrl = cg.CommandGate.from_config(cfg), BridgeController.from_config(cfg)
    now = T0
    d = gate.check(source="cl", robot_id="bed1", seq=7, plan_t=now, valid_until_t=now + 1e6, now=now)
    assert d.accepted
    ctrl.step(now)
    ctrl.command(np.array([0.7, 0.7, 0, 0]), now + 1e6, now)
    for k in range(1, 200):
        t = now + 0.02 * k
        assert not gate.check(source="cl", robot_id="bed1", seq=7, plan_t=now, valid_until_t=now + 1e6, now=t).accepted
        ctrl.step(t)
        if t - now > cfg.watchdog_timeout_s + 0.7 / cfg.stop_decel_mps2 + 0.05:
            assert not np.any(ctrl.u[:2]), t - now


# -- plausibility: detections ------------------------------------------------------------


def _screen() -> pl.DetectionScreen:
    return pl.DetectionScreen([n.id for n in SITE.nodes], HALLWAY, SITE.plausibility, SITE.tracker)


def _verdict(screen, node="isn1", dt=0.0, xy=(3.0, 0.0), now=T0, robot=np.zeros((0, 3)), points=()):
    pose = np.array([[*p, 0.0] for p in np.atleast_2d(xy)]) if xy is not None else np.zeros((0, 3))
    return screen.check(node, now + dt, now + 0.05, pose=pose, robot_pose=robot, points=points)


def _check(screen, **kw):
    return _verdict(screen, **kw).reason


@pytest.mark.parametrize(
    "kw, reason",
    [
        (dict(node="ghost"), pl.UNKNOWN_NODE),
        (dict(dt=600.0), pl.FUTURE_STAMP),
        (dict(dt=5.0), pl.FUTURE_STAMP),
        (dict(dt=2.0), pl.FUTURE_STAMP),
        (dict(dt=-T0), pl.TOO_OLD),  # epoch zero
        (dict(dt=-3.0), pl.TOO_OLD),
        (dict(xy=(1e9, 0.0)), pl.OUTSIDE_MAP),
        (dict(xy=(5.0, 10.0)), pl.OUTSIDE_MAP),  # 8 m behind the wall of corridor A: no camera looks there
        (dict(robot=np.array([[1e9, 0.0, 0.0]])), pl.OUTSIDE_MAP),
        (dict(points=(np.array([[3.0, 0.0, 1.0], [3.0, 1e9, 1.0]]),)), pl.OUTSIDE_MAP),
    ],
)
def test_detection_screen_rejects(kw, reason):
    assert _check(_screen(), **kw) == reason


def test_detection_screen_rejects_a_covariance_no_sensor_can_have():
    s = _screen()
    pose = np.array([[3.0, 0.0, 0.0]])
    for bad in (-np.ones((1, 3, 3)), np.array([[[1.0, 2.0, 0], [0, 1.0, 0], [0, 0, 1.0]]])):
        v = s.check("isn1", T0, T0 + 0.05, pose=pose, robot_pose=np.zeros((0, 3)), covariances=(bad,))
        assert v.reason == pl.BAD_COVARIANCE
    ok = s.check("isn1", T0, T0 + 0.05, pose=pose, robot_pose=np.zeros((0, 3)),
                 covariances=(np.diag([0.01, 0.01, 0.1])[None], np.zeros((1, 3, 3))))
    assert ok.reason is None


def test_detection_screen_believes_ordinary_frames_late_ones_and_offsets_it_corrects():
    s = _screen()
    assert _check(s) is None
    assert _check(s, dt=0.1, xy=(3.1, 0.0)) is None
    assert _check(s, dt=SITE.tracker.clock_max_offset_s, xy=(3.2, 0.0)) is None  # a node clock ahead, correctable
    assert _check(s, dt=-0.8, xy=(2.5, 0.0)) is None  # late but within the history
    assert _check(s, xy=None) is None  # nobody in view


def test_detection_screen_drops_a_person_faster_than_anybody_walks():
    s = _screen()
    assert _check(s, xy=(3.0, 0.0)) is None
    v = _verdict(s, dt=0.1, xy=[(4.0, 0.0), (3.1, 0.0)])  # 1 m in 0.1 s; 1 m/s
    assert v.reason is None and v.keep.tolist() == [False, True] and v.dropped == {pl.TOO_FAST: 1}
    v = _verdict(s, dt=0.2, xy=[(3.3, 0.0), (7.0, 0.0)])  # 1 m/s: a walk; 3.9 m away: somebody new
    assert v.keep.all() and not v.dropped


def test_detection_screen_drops_a_person_behind_a_wall_and_keeps_the_rest():
    v = _verdict(_screen(), xy=[(3.0, 0.0), (5.0, 3.0)])  # the second 1.25 m behind the wall of corridor A
    assert v.reason is None and v.keep.tolist() == [True, False] and v.dropped == {pl.OUTSIDE_MAP: 1}


def test_select_people_keeps_the_views_of_the_kept_persons():
    from bench.samples import node_detections
    from central_layer.frames import NodeFrame

    frame = NodeFrame.from_message(node_detections(3, views_per_person=2), 0.0)
    sub = frame.select_people(np.array([True, False, True]))
    assert sub.n_persons == 2 and sub.view_person.tolist() == [0, 0, 1, 1]
    assert np.array_equal(sub.view_mean[2:], frame.view_mean[4:]) and np.array_equal(sub.joints[1], frame.joints[2])


def test_payload_must_name_the_node_or_robot_of_its_key():
    from schemas import keys

    det = _detections("isn2", T0, [3.0, 0.0])
    assert keys.detections_match(keys.detections("ward1", "isn2"), det) is None
    assert keys.detections_match(keys.detections("ward1", "isn1"), det) == keys.KEY_MISMATCH


def test_perception_loop_counts_rejections_by_reason_and_ignores_ghost_nodes():
    loop = PerceptionLoop(SITE)
    assert loop.on_detections(_detections("isn1", T0, [3.0, 0.0]), T0 + 0.05)
    assert not loop.on_detections(_detections("ghost", T0, [3.0, 0.0]), T0 + 0.05)
    assert not loop.on_detections(_detections("isn1", T0 + 600.0, [3.0, 0.0]), T0 + 0.06)
    assert not loop.on_detections(_detections("isn1", 0.0, [3.0, 0.0]), T0 + 0.07)
    assert not loop.on_detections(_detections("isn2", T0, [1e9, 1e9]), T0 + 0.08)
    loop.on_alive("edge/ghost", True)
    assert dict(loop.rejected) == {
        "detections/unknown_node": 1, "detections/future_stamp": 1, "detections/too_old": 1,
        "detections/outside_map": 1, "alive/unknown_node": 1,
    }
    assert "ghost" not in loop.nodes and "ghost" not in loop.coverage(T0 + 0.1)
    assert loop.counters["detections"] == 1


# -- plausibility: robot states ------------------------------------------------------------


def _robot_screen() -> pl.RobotStateScreen:
    return pl.RobotStateScreen(HALLWAY, SITE.plausibility, SITE.tracker, SITE.robot.v_max)


def test_robot_state_screen_follows_a_driving_bed_and_rejects_a_jump_to_the_goal():
    s = _robot_screen()
    x = 1.5
    for k in range(40):  # 0.7 m/s at 20 Hz
        t = T0 + 0.05 * k
        assert s.check(np.array([x + 0.035 * k, 0.0, 0.0]), t, t + 0.01) is None
    t = T0 + 0.05 * 40
    assert s.check(np.array([14.25, 8.5, 1.57]), t, t + 0.01) == pl.ROBOT_JUMP  # "at the goal"
    # a forged stamp far ahead buys no distance: the receiver's clock bounds the time
    assert s.check(np.array([x + 0.035 * 39 + 0.6, 0.0, 0.0]), t + 0.6, t + 0.02) == pl.ROBOT_JUMP
    assert s.check(np.array([x + 0.035 * 40, 0.0, 0.0]), t, t + 0.02) is None  # the real one goes on
    # a state replayed from 1 s ago, when the bed was 0.7 m back: a jump
    assert s.check(np.array([x + 0.035 * 20, 0.0, 0.0]), t - 1.0, t + 0.03) == pl.ROBOT_JUMP
    assert s.check(np.array([1e9, 0.0, 0.0]), t + 0.1, t + 0.1) == pl.OUTSIDE_MAP
    assert s.check(np.array([x, 0.0, 0.0]), t + 600.0, t + 0.1) == pl.FUTURE_STAMP


def test_robot_state_screen_anchored_at_the_start_rejects_a_first_state_at_the_goal():
    s = _robot_screen()
    s.anchor(np.array([1.5, 0.0, 0.0]), T0)
    assert s.check(np.array([14.25, 8.5, 1.57]), T0 + 0.5, T0 + 0.5) == pl.ROBOT_JUMP
    assert s.check(np.array([1.5, 0.0, 0.0]), T0 + 0.5, T0 + 0.5) is None


def test_robot_state_screen_resyncs_after_silence():
    s = _robot_screen()
    assert s.check(np.array([2.0, 0.0, 0.0]), T0, T0) is None
    assert s.check(np.array([8.0, 0.0, 0.0]), T0 + 0.1, T0 + 0.1) == pl.ROBOT_JUMP
    later = T0 + SITE.plausibility.robot_resync_s + 0.5
    assert s.check(np.array([8.0, 0.0, 0.0]), later, later) is None  # the bridge restarted elsewhere


# -- a missing key is a one-line start-up error ---------------------------------------------


@pytest.mark.parametrize("process, key", [("bridge", "bridge.command_public_key"), ("central", "central.command_key")])
def test_a_missing_key_file_is_a_one_line_error_with_exit_code_2(tmp_path, process, key):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "sapcope.cli", process, "--site", str(REPO / "deploy" / "site.toml"),
         "--set", f'{key}="{tmp_path / "nope.pem"}"'],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    out = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2, out
    assert any(key in line and "nope.pem does not exist" in line for line in out), out
    assert not any("Traceback" in line for line in out), out


# -- signatures over a real router ---------------------------------------------------------------


@pytest.mark.integration
def test_signed_commands_over_a_real_router(router, tmp_path):
    """The central layer's signed commands arrive; an unsigned one, one signed by
    another key and a real signature copied onto a changed payload do not."""
    import time

    import zenoh

    from schemas import keys
    from schemas.bus import Bus, zenoh_config
    from schemas.codec import encode
    from schemas.config.zenoh import ZenohConfig
    from schemas.messages import Header, PlanCommand

    signer = signing.Signer.from_file(signing.generate_keypair(tmp_path / "cl")[0])
    stranger = signing.Signer.from_file(signing.generate_keypair(tmp_path / "x")[0])
    cfg = ZenohConfig(connect=(router,))
    key = keys.command("itest", "bed1")
    cmd = PlanCommand(header=Header(capture_ns=1), robot_id="bed1", u0=np.zeros(4), u_seq=np.zeros((5, 4)),
                      x_pred=np.zeros((6, 3)), plan_ns=1, valid_until_ns=2)
    with Bus(cfg, site="itest", process="bridge", source="bed1") as rx, \
            Bus(cfg, site="itest", process="central", source="cl") as tx, zenoh.open(zenoh_config(cfg)) as rogue:
        sub = rx.subscriber(key, PlanCommand, verifier=signer.verifier())
        pub = tx.publisher(key, PlanCommand, signer=signer)
        raw = rogue.declare_publisher(key)
        time.sleep(1.0)
        for _ in range(3):
            pub.put(cmd)
        payload = encode(cmd, source="cl", seq=99, send_ns=5)
        raw.put(payload)
        raw.put(payload, attachment=stranger.sign(key, payload))
        raw.put(payload, attachment=signer.sign(key, encode(cmd, source="cl", seq=98, send_ns=5)))
        deadline = time.monotonic() + 10
        got = []
        while time.monotonic() < deadline and (len(got) < 3 or sum(sub.rejected.values()) < 3):
            got += sub.drain()
            time.sleep(0.05)
    assert [m.header.seq for m in got] == [1, 2, 3]
    assert dict(sub.rejected) == {signing.UNSIGNED: 1, signing.BAD_SIGNATURE: 2}
