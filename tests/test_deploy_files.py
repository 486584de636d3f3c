"""Deployment files: systemd units, environment files, Dockerfile and docker-compose.

There is no systemd or docker engine to run them here, so they are checked as
far as this machine allows: `systemd-analyze verify` (when present) must print
nothing, the required keys are there, every command line names an existing
`sapcope` subcommand with flags that subcommand accepts, every `--set`
override applies cleanly to deploy/site.toml, and every file the images copy
exists.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

from tests import systemd_rules
from tests.systemd_rules import expand_exec, parse_environment_file

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
ENVS = sorted((DEPLOY / "env").glob("*.env"))


def subcommands() -> set[str]:
    from sapcope.cli import COMMANDS

    return set(COMMANDS)


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd unit -> {section: {key: [values]}} (keys may repeat; tests/systemd_rules.py)."""
    return systemd_rules.parse_unit(path.read_text())


def parse_env(path: Path) -> dict[str, str]:
    """EnvironmentFile -> dict, by systemd.exec(5)'s rules (tests/systemd_rules.py)."""
    env = parse_environment_file(path.read_text())
    for key in env:
        assert re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"{path.name}: bad variable name {key!r}"
    return env


@lru_cache(maxsize=None)
def cli_help(subcommand: str) -> str | None:
    """`sapcope <sub> --help` output, or None while that subcommand's module is not in the build."""
    out = subprocess.run([sys.executable, "-m", "sapcope.cli", subcommand, "--help"], capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    if out.returncode != 0 and "not available in this build" in out.stderr:
        return None
    assert out.returncode == 0, f"sapcope {subcommand} --help failed:\n{out.stdout}\n{out.stderr}"
    return out.stdout


def check_command_line(argv: list[str], where: str) -> None:
    """argv after `sapcope`: existing subcommand, accepted flags, overrides valid on the site file."""
    from schemas.config.site import load_site

    assert argv and argv[0] in subcommands(), f"{where}: unknown sapcope subcommand {argv[:1]}"
    help_text = cli_help(argv[0])
    for flag in (a.split("=", 1)[0] for a in argv[1:] if a.startswith("--")):
        if help_text is not None:
            assert flag in help_text, f"{where}: `sapcope {argv[0]}` has no option {flag}"
    overrides = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--set"]
    site = load_site(DEPLOY / "site.toml", overrides)  # raises naming the key if an override is wrong
    if "--node" in argv:
        site.node(argv[argv.index("--node") + 1])


# -- systemd ------------------------------------------------------------------------


def test_expected_units_exist():
    names = {u.name for u in UNITS}
    assert {"sapcope-edge@.service", "sapcope-central.service", "sapcope-bridge.service",
            "sapcope-router.service"} <= names


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_unit_required_keys(unit):
    u = parse_unit(unit)
    service = u["Service"]
    assert service["Restart"] == ["on-failure"]
    assert service["KillSignal"] == ["SIGTERM"]
    assert "Description" in u["Unit"] and "WantedBy" in u["Install"]
    env_file = service["EnvironmentFile"][0]
    if unit.name.endswith("@.service"):
        assert env_file == "/etc/sapcope/%i.env"
        assert "%i" in service["ExecStart"][0]
    else:
        assert env_file.startswith("/etc/sapcope/") and env_file.endswith(".env")
    assert float(service["TimeoutStopSec"][0]) >= 5  # room for the graceful stop


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_units_pass_systemd_analyze_verify(tmp_path):
    sapcope = Path(sys.executable).with_name("sapcope")
    exe = str(sapcope) if sapcope.exists() else "/bin/true"
    paths = []
    for unit in UNITS:
        name = unit.name.replace("@.service", "@isn1.service")
        target = tmp_path / name
        target.write_text(unit.read_text().replace("/opt/sapcope/venv/bin/sapcope", exe))
        paths.append(str(target))
    out = subprocess.run(["systemd-analyze", "verify", "--man=no", *paths], capture_output=True, text=True, timeout=60)
    messages = (out.stdout + out.stderr).strip()
    assert out.returncode == 0 and not messages, messages


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_unit_command_lines_are_valid_with_their_env_files(unit):
    u = parse_unit(unit)
    exec_start = u["Service"]["ExecStart"][0]
    env_name = Path(u["Service"]["EnvironmentFile"][0]).name
    instances = ["isn1", "isn2"] if "%i" in env_name else [None]
    for instance in instances:
        env_path = DEPLOY / "env" / (env_name.replace("%i", instance) if instance else env_name)
        assert env_path.exists(), f"{unit.name}: no example environment file {env_path.name}"
        env = parse_env(env_path)
        # systemd.service(5): "${VAR}" is one word; "$VAR" is split at whitespace, quotes
        # respected and then removed (tests/systemd_rules.py); sapcope reads SAPCOPE_* itself
        name = unit.name.replace("@.service", f"@{instance}.service") if instance else unit.name
        argv = expand_exec(exec_start, env, unit_name=name, instance=instance)
        assert argv[0].endswith("/sapcope")
        args = [a.replace("/etc/sapcope/site.toml", str(DEPLOY / "site.toml")) for a in argv[1:]]
        overrides = [f"{k[len('SAPCOPE_SET_'):].lower().replace('__', '.')}={v}" for k, v in sorted(env.items())
                     if k.startswith("SAPCOPE_SET_")]
        check_command_line([*args, *(w for o in overrides for w in ("--set", o))], f"{unit.name} with {env_path.name}")


def test_env_files_point_at_shipped_zenoh_configs():
    shipped = {p.name for p in (DEPLOY / "zenoh").rglob("*.json5")}
    for env_path in ENVS:
        for ref in re.findall(r"/etc/sapcope/zenoh/([\w.-]+\.json5)", env_path.read_text()):
            assert ref in shipped, f"{env_path.name} refers to {ref}, which deploy/zenoh does not ship"


# -- docker ---------------------------------------------------------------------------


def compose() -> dict:
    import yaml  # PyYAML, from the test extra

    return yaml.safe_load((ROOT / "docker" / "docker-compose.yml").read_text())


def test_compose_runs_the_whole_system():
    services = compose()["services"]
    commands = {name: s["command"][0] for name, s in services.items()}
    assert sorted(commands.values()) == sorted(["router", "sim", "edge", "edge", "central", "bridge"])
    nodes = {s["command"][s["command"].index("--node") + 1] for s in services.values() if "--node" in s["command"]}
    assert nodes == {"isn1", "isn2"}
    for name, s in services.items():
        assert s["image"] == "sapcope:latest" and s["build"]["dockerfile"] == "docker/Dockerfile"
        assert s["stop_signal"] == "SIGTERM"
        if name != "router":
            assert s["depends_on"]["router"]["condition"] == "service_healthy"
            assert 'zenoh.connect=["tcp/router:7447"]' in s["command"]


@pytest.mark.parametrize("service", ["router", "sim", "edge-isn1", "edge-isn2", "central", "bridge"])
def test_compose_command_lines_are_valid(service):
    argv = compose()["services"][service]["command"]
    check_command_line(argv, f"docker-compose service {service}")


def test_dockerfile_copies_existing_sources_and_skips_torch():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    for src in re.findall(r"^COPY (\S+) ", text, re.M):
        assert (ROOT / src).exists(), f"Dockerfile copies {src}, which does not exist"
    installs = re.findall(r'pip install "?([^"\n]+)"?', text)
    assert installs and all("torch" not in i for i in installs)
    import tomllib

    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    for pkg in {p.rstrip("*") for p in packages}:
        assert f"COPY {pkg} " in text, f"the image lacks the package {pkg}"
    build_context = ROOT / compose()["services"]["router"]["build"]["context"].replace("..", ".")
    assert build_context.resolve() == ROOT
