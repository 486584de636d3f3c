"""`sapcope record` / `sapcope replay` with real processes on a real router:
a SIGKILLed recorder leaves a readable file holding every message up to its
last chunk; a recording replays with its spacing and rebased stamps, or byte
for byte; the queue in front of the writer is bounded and counts drops."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from recorder.mcap_io import BusWriter, iter_records
from recorder.record import SampleQueue
from schemas import keys
from schemas.bus import Bus
from schemas.codec import decode, encode
from schemas.config import load_site
from schemas.messages import Header, PlanCommand, RobotState, Tracks

from conftest import REPO

SITE = REPO / "deploy" / "site.toml"


def _tracks(t_ns: int, k: int = 3) -> Tracks:
    return Tracks(header=Header(capture_ns=t_ns - 50_000_000), stamp_ns=t_ns, track_id=np.arange(k, dtype=np.int64),
                  track_class=np.zeros(k, np.uint8), state=np.tile([1.0, 2.0, 0.3, 1.0, 0.0], (k, 1)),
                  cov=np.tile(np.eye(5), (k, 1, 1)), confirmed=np.ones(k, bool),
                  last_update_ns=np.full(k, t_ns - 10_000_000, np.int64))


def _start(args: list[str], log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sapcope.cli", *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)


def _wait_alive(watcher, name: str, proc: subprocess.Popen, log_path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while name not in watcher.alive():
        assert proc.poll() is None, log_path.read_text()
        assert time.monotonic() < deadline, f"{name} not alive after {timeout} s"
        time.sleep(0.05)


def test_sample_queue_is_bounded_and_counts_drops():
    q = SampleQueue(max_messages=3, max_bytes=10)
    assert q.put("k", b"1234", 1) and q.put("k", b"1234", 2)
    assert not q.put("k", b"1234", 3)  # 12 bytes > 10
    assert q.put("k", b"12", 4)
    assert not q.put("k", b"", 5)  # 4 messages > 3
    assert q.dropped == 2 and q.received == 5
    assert [t for _, _, t in q.get_all(0)] == [1, 2, 4]
    with pytest.raises(ValueError):
        SampleQueue(0, 10)


@pytest.mark.integration
def test_sigkilled_recorder_leaves_every_message_up_to_its_last_chunk(router, tmp_path):
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    setting = f'zenoh.connect=["{router}"]'
    out = tmp_path / "killed.mcap"
    log_path = tmp_path / "record.log"
    flush_s = 0.2
    proc = _start(["record", "--site", str(SITE), "--set", setting, "--out", str(out), "--no-viz",
                   "--flush-s", str(flush_s)], open(log_path, "wb"))
    site = load_site(SITE, [setting])
    key = keys.tracks(site.site)
    sent: list[tuple[float, bytes]] = []
    try:
        with Bus(site.zenoh, site=site.site, process="test", source="pub") as bus:
            _wait_alive(bus.watch_alive(), "recorder/rec", proc, log_path)
            time.sleep(0.5)  # the recorder's subscription reaches the router
            pub = bus.raw_publisher(key, "perception")
            killed_at = None
            for seq in range(1, 301):  # 100 Hz for 3 s; SIGKILL at 2 s, mid-stream
                now = time.time_ns()
                payload = encode(_tracks(now), source="pub", seq=seq, send_ns=now)
                pub.put(payload)
                sent.append((time.monotonic(), payload))
                if seq == 200:
                    os.kill(proc.pid, signal.SIGKILL)
                    proc.wait(10)
                    killed_at = time.monotonic()
                time.sleep(0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    # No summary: the file is what a killed writer leaves ...
    with open(out, "rb") as f:
        with pytest.raises(Exception):
            make_reader(f).get_summary().chunk_indexes  # noqa: B018 (no summary -> None -> AttributeError)
    # ... and mcap's own reader reads it linearly up to the last complete chunk.
    got: list[bytes] = []
    with open(out, "rb") as f:
        records = NonSeekingReader(f).iter_messages(log_time_order=False)  # file order: nothing buffered
        while True:
            try:
                schema, channel, message = next(records)
            except StopIteration:
                break
            except McapError:  # the torn tail
                break
            if channel.topic == key:  # (the recorder also records its own Health)
                assert schema.name == "sapcope.Tracks"
                got.append(message.data)
    seqs = [decode(p, Tracks).header.seq for p in got]
    assert seqs == list(range(1, len(seqs) + 1)), "not a gap-free prefix of what was published"
    assert got == [p for _, p in sent[: len(got)]], "recorded bytes differ from the bytes that travelled"
    settled = sum(1 for t, _ in sent if t <= killed_at - (flush_s + 0.5))
    assert len(got) >= settled, f"only {len(got)} messages survived, {settled} were older than a flush period"
    assert len(got) <= 200
    lost_s = (killed_at - sent[len(got) - 1][0]) if got else float("inf")
    print(f"SIGKILL after message 200: {len(got)} survived; the newest survivor was sent {lost_s:.2f} s before the kill")
    stats: dict = {}
    assert [r.payload for r, _ in iter_records(out, [key], stats=stats)] == got and stats["truncated"]


@pytest.mark.integration
def test_replay_keeps_spacing_and_rebases_stamps_or_sends_the_recorded_bytes(router, tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    key = keys.tracks("ward1")
    l0 = 1_600_000_000 * 10**9  # recorded in 2020
    payloads = []
    writer = BusWriter(path, site_toml=SITE.read_text(), site_name="ward1")
    for i in range(30):
        t = l0 + i * 20_000_000
        payload = encode(_tracks(t), source="cl", seq=i + 1, send_ns=t)
        payloads.append(payload)
        assert writer.add_wire(key, payload, t + 1_000_000) == "sapcope.Tracks"
    cmd_key = keys.command("ward1", "bed1")
    cmd = PlanCommand(robot_id="bed1", u0=np.zeros(4), u_seq=np.zeros((3, 4)), x_pred=np.zeros((4, 3)),
                      plan_ns=l0, valid_until_ns=l0 + 10**9)
    writer.add_wire(cmd_key, encode(cmd, source="cl", seq=1, send_ns=l0), l0 + 5_000_000)
    writer.close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schema = next(s for s in summary.schemas.values() if s.name == "sapcope.Tracks")
        doc = json.loads(schema.data)
        assert schema.name == "sapcope.Tracks" and schema.encoding == "jsonschema"
        assert doc["x-wire-version"] == Tracks.VERSION
        assert doc["properties"]["state"]["x-array"] == {"dtype": "<f8", "shape": ["K", 5]}
        assert sorted(c.topic for c in summary.channels.values()) == sorted([key, cmd_key])
        assert summary.statistics.message_count == 31

    setting = f'zenoh.connect=["{router}"]'
    site = load_site(SITE, [setting])
    with Bus(site.zenoh, site=site.site, process="test", source="sub") as bus:
        received: list[tuple[int, bytes]] = []
        lock = threading.Lock()

        def on_sample(sample) -> None:
            with lock:
                received.append((time.time_ns(), sample.payload.to_bytes()))

        sub = bus.session.declare_subscriber(key, on_sample)
        commands: list[bytes] = []
        cmd_sub = bus.session.declare_subscriber(cmd_key, lambda sample: commands.append(sample.payload.to_bytes()))
        time.sleep(0.3)
        # the second run takes the site stored in the recording (and only the router from --set)
        for extra, check in ((["--site", str(SITE), "--speed", "1"], "rebased"),
                             (["--speed", "0", "--keep-stamps"], "bytes")):
            received.clear()
            log_path = tmp_path / f"replay_{check}.log"
            proc = _start(["replay", str(path), "--set", setting, *extra], open(log_path, "wb"))
            assert proc.wait(60) == 0, log_path.read_text()
            time.sleep(0.3)
            with lock:
                got = list(received)
            assert len(got) == 30, (check, len(got), log_path.read_text())
            if check == "bytes":
                assert [p for _, p in got] == payloads
                continue
            msgs = [decode(p, Tracks) for _, p in got]
            stamps = np.array([m.stamp_ns for m in msgs])
            assert np.all(np.diff(stamps) == 20_000_000), "recorded spacing not kept in the stamps"
            arrival = np.array([t for t, _ in got])
            # recorded: received 1 ms after stamp_ns, captured 50 ms before it; the ages survive the rebase
            age_ms = (arrival - stamps) / 1e6
            assert np.all(age_ms > -5) and np.all(age_ms < 200), age_ms
            for m in msgs:
                assert m.stamp_ns - m.header.capture_ns == 50_000_000
                assert np.all(m.stamp_ns - m.last_update_ns == 10_000_000)
            gaps_ms = np.diff(arrival) / 1e6
            assert abs(float(np.median(gaps_ms)) - 20.0) < 5.0, gaps_ms
        assert commands == [], "a recorded PlanCommand was replayed without --include-commands"
        sub.undeclare()
        cmd_sub.undeclare()


def test_rebase_moves_every_stamp_but_keeps_absent_ones_at_zero():
    from recorder.replay import rebase_stamps

    state = RobotState(header=Header(capture_ns=5_000), robot_id="bed1", stamp_ns=7_000, pose=np.zeros(3),
                       velocity=np.zeros(3), wheel_speed=np.zeros(2), steering=np.zeros(2), commanded=np.zeros(4),
                       last_cmd_seq=3, last_cmd_capture_ns=0)
    moved = decode(rebase_stamps(encode(state, source="b", seq=9, send_ns=8_000), 1_000_000), RobotState)
    assert (moved.header.capture_ns, moved.header.send_ns, moved.stamp_ns) == (1_005_000, 1_008_000, 1_007_000)
    assert moved.last_cmd_capture_ns == 0 and moved.last_cmd_seq == 3 and moved.header.seq == 9
    tracks = _tracks(10_000_000_000)
    tracks = tracks.model_copy(update={"last_update_ns": np.array([0, 9_990_000_000, 5], np.int64)})
    back = decode(rebase_stamps(encode(tracks), -1_000), Tracks)
    assert back.last_update_ns.tolist() == [0, 9_989_999_000, 0]  # absent stays 0; clipped at 0, never negative
    assert np.array_equal(back.state, tracks.state)
