"""Settings from the environment (schemas/shell/site_args.py) and the systemd
notification protocol (schemas/shell/sd_notify.py), against a real unix datagram
socket as systemd listens on it."""

from __future__ import annotations

import argparse
import os
import socket
import uuid

import pytest

from schemas.errors import ConfigError
from schemas.shell.sd_notify import Notifier
from schemas.shell.site_args import add_site_arguments, env_overrides, site_from_args
from tests.test_deploy_files import DEPLOY

SITE = str(DEPLOY / "site.toml")


def _args(argv: list[str], environ: dict[str, str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_site_arguments(parser, environ)
    return parser.parse_args(argv)


def test_settings_from_the_environment_in_their_order(tmp_path):
    overrides = tmp_path / "overrides.toml"
    overrides.write_text('[zenoh]\nconnect = ["tcp/10.0.0.9:7447"]\n[bridge]\nrobot_id = "bed7"\n'
                         '[mpc]\nn_p = 25\n')
    environ = {
        "SAPCOPE_SITE": SITE,
        "SAPCOPE_OVERRIDES": str(overrides),
        "SAPCOPE_SET_ZENOH__CONNECT": '["tls/router.ward1.example:7447"]',  # verbatim: no quotes to survive
        "SAPCOPE_SET_BRIDGE__SERIAL_PORT": "/dev/ttyACM3",
        "SAPCOPE_SET_BRIDGE__DRIVER": "serial",
    }
    site = site_from_args(_args(["--set", "mpc.n_p=30"], environ), environ)
    assert site.zenoh.connect == ("tls/router.ward1.example:7447",)  # SAPCOPE_SET_ over the overrides file
    assert site.bridge.robot_id == "bed7"  # the file
    assert (site.bridge.driver, site.bridge.serial_port) == ("serial", "/dev/ttyACM3")
    assert site.mpc.n_p == 30  # --set over both


def test_bad_environment_settings_name_themselves(tmp_path):
    args = _args(["--site", SITE], {})
    with pytest.raises(ConfigError, match="SAPCOPE_SET_ZENOH_CONNECT: expected SAPCOPE_SET_<SECTION>__<KEY>"):
        env_overrides({"SAPCOPE_SET_ZENOH_CONNECT": "x"})
    with pytest.raises(ConfigError, match="unknown key 'conect' in \\[zenoh\\]"):
        site_from_args(args, {"SAPCOPE_SET_ZENOH__CONECT": '["tcp/1.2.3.4:7447"]'})
    with pytest.raises(ConfigError, match=f"SAPCOPE_OVERRIDES: {tmp_path / 'none.toml'} does not exist"):
        site_from_args(args, {"SAPCOPE_OVERRIDES": str(tmp_path / "none.toml")})
    (tmp_path / "bad.toml").write_text("[zenoh\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        site_from_args(args, {"SAPCOPE_OVERRIDES": str(tmp_path / "bad.toml")})


@pytest.fixture
def notify_socket():
    address = f"@sapcope-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + address[1:])
    sock.settimeout(1.0)
    yield address, sock
    sock.close()


def _recv(sock: socket.socket) -> dict[str, str]:
    return dict(line.split("=", 1) for line in sock.recv(4096).decode().splitlines())


def test_notifier_speaks_the_datagram_protocol(notify_socket):
    address, sock = notify_socket
    now = [0.0]
    n = Notifier(address, watchdog_s=2.0, clock=lambda: now[0])
    assert n.ready("edge isn1 up")
    assert _recv(sock) == {"READY": "1", "STATUS": "edge isn1 up"}
    assert n.tick() and _recv(sock) == {"WATCHDOG": "1"}
    now[0] = 0.9
    assert not n.tick()  # at half the watchdog period, not more often
    now[0] = 1.0
    assert n.tick() and _recv(sock) == {"WATCHDOG": "1"}
    assert n.stopping() and _recv(sock) == {"STOPPING": "1", "STATUS": "stopping"}


def test_notifier_reads_systemds_variables(notify_socket):
    address, _ = notify_socket
    on = Notifier.from_env({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())})
    assert on.enabled and on.watchdog_s == 10.0
    other = Notifier.from_env({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None  # the watchdog is another process's
    off = Notifier.from_env({})
    assert not off.enabled and not off.ready() and not off.tick()
    gone = Notifier("/nonexistent/notify.sock")
    assert not gone.ready()  # said once in the log, never raised


def test_config_check_applies_the_environment_the_units_run_with():
    """`sapcope config check` on a host checks what its unit will run: the env file's overrides too."""
    import subprocess
    import sys

    from tests.test_deploy_files import ROOT

    def check(extra: dict[str, str]) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SAPCOPE_")} | extra
        return subprocess.run([sys.executable, "-m", "sapcope.cli", "config", "check", SITE, "--no-files"],
                              capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)

    bad = check({"SAPCOPE_SET_MPC__N_P": "abc"})
    assert bad.returncode == 2 and "mpc.n_p" in bad.stderr, bad.stderr
    good = check({"SAPCOPE_SET_BRIDGE__ROBOT_ID": "bed7"})
    assert good.returncode == 0 and "bed7" in good.stdout, good.stdout + good.stderr
