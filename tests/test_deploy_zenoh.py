"""Zenoh deployment configs: every file loads as zenoh reads it, multicast scouting off.
What the access-control routers admit is tested on loopback in tests/test_deploy_acl.py,
memory over reconnecting publishers in tests/test_deploy_zenoh_memory.py."""

from __future__ import annotations

from pathlib import Path

import pytest

import zenoh  # noqa: E402

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


@pytest.mark.parametrize("path", sorted(DEPLOY.rglob("*.json5")), ids=lambda p: str(p.relative_to(DEPLOY)))
def test_config_loads(path):
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") in ('"router"', '"client"')
    assert conf.get_json("scouting/multicast/enabled") == "false"

