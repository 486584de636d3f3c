"""`sapcope view`: a real Foxglove WebSocket client connects to the live
server, subscribes to /viz/tracks, and gets SceneUpdates of the tracks we
publish on a real router within 1 s."""

from __future__ import annotations

import base64
import json
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from sapcope.launcher import free_port, port_open
from schemas import keys
from schemas.bus import Bus
from schemas.config import load_site
from schemas.messages import Tracks

from conftest import REPO

SITE = REPO / "deploy" / "site.toml"
pytestmark = pytest.mark.integration


def _scene_update_class(schema_b64: str):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))


def _tracks(ids: list[int], x0: float) -> Tracks:
    k = len(ids)
    return Tracks(stamp_ns=time.time_ns(), track_id=np.array(ids, np.int64), track_class=np.zeros(k, np.uint8),
                  state=np.array([[x0 + i, 0.5, 0.0, 1.0, 0.0] for i in range(k)]), cov=np.tile(np.eye(5), (k, 1, 1)),
                  confirmed=np.ones(k, bool), last_update_ns=np.full(k, time.time_ns(), np.int64))


def test_view_serves_scene_updates_of_tracks_to_a_websocket_client(router, tmp_path):
    from websockets.sync.client import connect

    port = free_port()
    setting = f'zenoh.connect=["{router}"]'
    proc = subprocess.Popen([sys.executable, "-m", "sapcope.cli", "view", "--site", str(SITE), "--set", setting,
                             "--port", str(port)], cwd=REPO, stdout=open(tmp_path / "view.log", "wb"),
                            stderr=subprocess.STDOUT)
    try:
        site = load_site(SITE, [setting])
        with Bus(site.zenoh, site=site.site, process="test", source="pub") as bus:
            watcher = bus.watch_alive()
            deadline = time.monotonic() + 60
            while not ("view/foxglove" in watcher.alive() and port_open(port)):
                assert proc.poll() is None, (tmp_path / "view.log").read_text()
                assert time.monotonic() < deadline, "sapcope view not up"
                time.sleep(0.1)
            pub = bus.publisher(keys.tracks(site.site), Tracks)
            with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
                channels = {}
                deadline = time.monotonic() + 10
                while "/viz/tracks" not in channels:
                    assert time.monotonic() < deadline, f"no /viz/tracks advertised, got {sorted(channels)}"
                    msg = json.loads(ws.recv(timeout=10))
                    if msg.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                chan = channels["/viz/tracks"]
                assert chan["schemaName"] == "foxglove.SceneUpdate" and chan["encoding"] == "protobuf"
                SceneUpdate = _scene_update_class(chan["schema"])
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": chan["id"]}]}))
                time.sleep(0.3)  # the subscription reaches the server
                sent = time.monotonic()
                pub.put(_tracks([11, 12], 2.0))
                got = None
                while got is None:
                    remaining = 1.0 - (time.monotonic() - sent)
                    assert remaining > 0, "no SceneUpdate of the tracks within 1 s"
                    frame = ws.recv(timeout=remaining)
                    if isinstance(frame, bytes) and frame[0] == 0x01:
                        sub_id, _stamp = struct.unpack_from("<IQ", frame, 1)
                        assert sub_id == 7
                        got = SceneUpdate.FromString(frame[13:])
                latency = time.monotonic() - sent
                ids = sorted(e.id for e in got.entities)
                assert ids == ["track/11", "track/12"], ids
                cylinder = next(e for e in got.entities if e.id == "track/12").cylinders[0]
                assert cylinder.pose.position.x == pytest.approx(3.0) and cylinder.pose.position.y == pytest.approx(0.5)
                assert latency < 1.0
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
