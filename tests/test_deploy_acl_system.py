"""The real processes run under the deployed access control: the router started with
deploy/zenoh/tls/router-tls-acl.json5 (mutual TLS, per-role ACL), every process with its
own deployed client config and certificate from make-certs.sh, the observer with the
read-only monitor's. Least privilege must not starve anybody: every process comes up
(liveliness tokens pass), publishes health, the central layer gets detections (tracks
appear) and the bed state, the bridge gets the commands (the bed moves)."""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from sapcope.launcher import ProcessSpec, cli, free_port
from sapcope.system import LocalSystem
from sapcope.tls_loopback import loopback_tls
from tests.conftest import REPO

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")]
SITE = REPO / "deploy" / "site.toml"
ROLE = {"central": "cl", "bridge": "bridge", "sim": "sim", "edge-isn1": "isn1", "edge-isn2": "isn2"}


def test_system_runs_under_the_deployed_tls_acl(tmp_path):
    port = free_port()
    client = loopback_tls(tmp_path / "tls", port)
    router_cfg = client["router"]
    endpoint = f"tls/localhost:{port}"
    # the observer (this test's session) reads with the monitor's identity; each process
    # then sets its own config file (a later --set wins)
    system = LocalSystem(SITE, scenario="2p", run_dir=tmp_path / "run",
                         overrides=[f"zenoh.config_file={client['monitor']}"],
                         extra_args={name: ["--set", f"zenoh.config_file={client[role]}"] for name, role in ROLE.items()})
    system.router_port, system.router_endpoint = port, endpoint
    system.specs = system._specs()
    system.specs["router"] = ProcessSpec("router", cli("router", "--config", router_cfg, "--listen", f"tls/127.0.0.1:{port}"),
                                         ready_port=port)
    with system:
        system.start(alive_timeout=120)
        deadline = time.monotonic() + 60
        moving = False
        while time.monotonic() < deadline:
            system.poll()
            with system.rec.lock:
                states = list(system.rec.states[-5:])
                tracks = len(system.rec.tracks)
                health = set(system.rec.health)
            moving = bool(states) and all(float(np.max(np.abs(s.commanded[:2]))) >= 0.2 for _, s in states)
            if moving and tracks and {system.alive_name(p) for p in ROLE} <= health:
                break
            time.sleep(0.1)
        print(f"under TLS+ACL: alive {sorted(system.watcher.alive())}, health from {sorted(health)}, "
              f"{tracks} tracks, bed moving: {moving}")
        assert {system.alive_name(p) for p in ROLE} <= system.watcher.alive()
        assert {system.alive_name(p) for p in ROLE} <= health, "a process's health did not pass the ACL"
        assert tracks, "no tracks: detections did not reach the central layer (or tracks the monitor)"
        assert moving, f"the bed did not move: commands did not reach the bridge (logs: {system.launcher.log_dir})"
