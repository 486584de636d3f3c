"""Zenoh key expressions of the system, built in one place.

    sapcope/<site>/isn/<node>/detections     NodeDetections
    sapcope/<site>/cl/tracks                 Tracks
    sapcope/<site>/robot/<robot>/cmd         PlanCommand
    sapcope/<site>/robot/<robot>/state       RobotState
    sapcope/<site>/sim/truth                 WorldTruth
    sapcope/<site>/health/<process>/<source> Health
    sapcope/<site>/alive/<process>/<source>  liveliness token of each process
"""

from __future__ import annotations

import re

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
ROOT = "sapcope"


def check_name(name: str, what: str = "name") -> str:
    """A key chunk: letters, digits, '_', '-', '.'; no '/', wildcards or spaces."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_', '-' or '.' (no '/', '*', spaces)")
    return name


def detections(site: str, node: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/isn/{check_name(node, 'node')}/detections"


def all_detections(site: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/isn/*/detections"


KEY_MISMATCH = "key_mismatch"


def detections_match(key: str, message) -> str | None:
    """None if a NodeDetections' `node_id` is the node of the key it came on, else "key_mismatch"
    (with a per-node ACL, isn1 may publish only on isn/isn1/**: its payload must not claim isn2)."""
    parts = str(key).split("/")
    return None if len(parts) == 5 and parts[3] == message.node_id else KEY_MISMATCH


def robot_match(key: str, message) -> str | None:
    """None if a RobotState's / PlanCommand's `robot_id` is the robot of its key, else "key_mismatch"."""
    parts = str(key).split("/")
    return None if len(parts) == 5 and parts[3] == message.robot_id else KEY_MISMATCH


def tracks(site: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/cl/tracks"


def command(site: str, robot: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/robot/{check_name(robot, 'robot')}/cmd"


def robot_state(site: str, robot: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/robot/{check_name(robot, 'robot')}/state"


def truth(site: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/sim/truth"


def health(site: str, process: str, source: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/health/{check_name(process, 'process')}/{check_name(source, 'source')}"


def all_health(site: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/health/**"


def alive(site: str, process: str, source: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/alive/{check_name(process, 'process')}/{check_name(source, 'source')}"


def all_alive(site: str) -> str:
    return f"{ROOT}/{check_name(site, 'site')}/alive/**"


def alive_name(key: str) -> str:
    """'sapcope/<site>/alive/edge/isn1' -> 'edge/isn1'."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive":
        raise ValueError(f"{key!r} is not a liveliness key")
    return f"{parts[3]}/{parts[4]}"
