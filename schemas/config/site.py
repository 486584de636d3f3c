"""The site configuration: one TOML file, validated at start.

Every section is a frozen pydantic model that rejects unknown keys; a bad
file fails with a :class:`ConfigError` whose lines name each offending key
(``robot.l_f: Input should be greater than 0``, ``unknown key 'foo' in [mpc]``).
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from schemas import keys
from schemas.config.base import Section
from schemas.config.calibration_file import import_calibration_files, read_config_text, resolve_site_paths
from schemas.config.bridge import BridgeConfig
from schemas.config.perception import PerceptionConfig
from schemas.config.plausibility import PlausibilityConfig
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.sensors import NodeConfig
from schemas.config.sim import SimConfig
from schemas.config.tracking import CentralConfig, TrackerConfig
from schemas.config.world import HallwayConfig
from schemas.config.zenoh import ZenohConfig
from schemas.errors import ConfigError


class SiteConfig(Section):
    """A whole deployment: the hallway, its sensor nodes, the bed, the
    planner, the tracker, the bridge and how processes reach each other."""

    site: str = Field(description="Site name, the second chunk of every key expression.")
    zenoh: ZenohConfig = ZenohConfig()
    hallway: HallwayConfig = HallwayConfig()
    nodes: tuple[NodeConfig, ...] = Field(min_length=1, description="The infrastructure sensor nodes.")
    robot: RobotConfig = RobotConfig()
    mpc: MPCConfig = MPCConfig()
    ps_field: PSFieldConfig = PSFieldConfig()
    baselines: BaselinesConfig = BaselinesConfig()
    safety: SafetyConfig = SafetyConfig()
    perception: PerceptionConfig = PerceptionConfig()
    tracker: TrackerConfig = TrackerConfig()
    central: CentralConfig = CentralConfig()
    bridge: BridgeConfig = BridgeConfig()
    sim: SimConfig = SimConfig()
    plausibility: PlausibilityConfig = PlausibilityConfig()

    @model_validator(mode="after")
    def _names(self) -> "SiteConfig":
        keys.check_name(self.site, "site")
        node_ids = [node.id for node in self.nodes]
        duplicates = {n for n in node_ids if node_ids.count(n) > 1}
        if duplicates:
            raise ValueError(f"node ids must be unique, repeated: {sorted(duplicates)}")
        for node in self.nodes:
            keys.check_name(node.id, "node id")
        return self

    def node(self, node_id: str) -> NodeConfig:
        for node in self.nodes:
            if node.id == node_id:
                return node
        raise ConfigError(f"no node {node_id!r} in site {self.site!r} (nodes: {', '.join(n.id for n in self.nodes)})")


def _format(path: Path | str, exc: ValidationError) -> str:
    lines = []
    for error in exc.errors(include_url=False):
        loc = [str(p) for p in error["loc"]]
        if error["type"] == "extra_forbidden":
            where = ".".join(loc[:-1])
            lines.append(f"unknown key {loc[-1]!r} in [{where or 'top level'}]")
        else:
            lines.append(f"{'.'.join(loc) or 'top level'}: {error['msg']}")
    return f"{path}: invalid site config:\n  " + "\n  ".join(lines)


def _list_item(items: list, part: str, dotted: str, where: str) -> dict[str, Any]:
    """The table of an array of tables named by index ('0') or id ('isn1'; for
    cameras also the part after the node, 'left' for 'isn1/left')."""
    if part.isdigit():
        if int(part) >= len(items):
            raise ConfigError(f"override {dotted!r}: {where} has {len(items)} item(s), no index {part}")
        item = items[int(part)]
    else:
        ids = [i.get("id") if isinstance(i, dict) else None for i in items]
        hits = [i for i, v in zip(items, ids) if isinstance(v, str) and (v == part or v.split("/")[-1] == part)]
        if len(hits) != 1:
            raise ConfigError(f"override {dotted!r}: no single item {part!r} in {where} "
                              f"(ids: {', '.join(map(str, ids))}; or use an index 0..{len(items) - 1})")
        item = hits[0]
    if not isinstance(item, dict):
        raise ConfigError(f"override {dotted!r}: {where}[{part}] is not a table")
    return item


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """data[a][b]... = value; a part after an array of tables picks an item by
    index or id (``nodes.isn1.cameras.left.fx`` or ``nodes.0.cameras.1.fx``)."""
    parts = dotted.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            node = _list_item(node, part, dotted, ".".join(parts[:i]))
            continue
        child = node.setdefault(part, {})
        if isinstance(child, list):
            if not child or not all(isinstance(c, dict) for c in child):
                raise ConfigError(f"override {dotted!r}: {part!r} is not a table or an array of tables")
        elif not isinstance(child, dict):
            raise ConfigError(f"override {dotted!r}: {part!r} is not a table")
        node = child
    if isinstance(node, list):
        raise ConfigError(f"override {dotted!r}: {parts[-2]!r} is an array of tables; name an item "
                          f"(index or id) before the key")
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """'mpc.horizon=20' -> ('mpc.horizon', 20); values use TOML syntax, bare words are strings."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    dotted, raw = (s.strip() for s in text.split("=", 1))
    if not dotted:
        raise ConfigError(f"override {text!r} names no key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return dotted, value


def site_from_dict(data: dict[str, Any], *, origin: str = "<dict>") -> SiteConfig:
    try:
        return SiteConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(origin, exc)) from None


def load_site(path: str | Path, overrides: Sequence[str | tuple[str, Any]] = ()) -> SiteConfig:
    """Load and validate a site TOML file, then apply ``section.key=value`` overrides.

    Relative file paths in the config (``zenoh.config_file``,
    ``perception.detector.model_path``, a camera's ``source`` file and
    ``calibration``, a LiDAR's ``replay``, ``central.command_key``,
    ``bridge.command_public_key``), also those given by an override,
    are taken relative to the TOML file's folder; a camera's ``calibration``
    file (OpenCV or ROS YAML) supplies its intrinsics (`calibration_file`).
    """
    path = Path(path)
    text = read_config_text(path, "site config")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    for override in overrides:  # 'section.key=value' text, or an already parsed (dotted, value) pair
        _set_dotted(data, *(override if isinstance(override, tuple) else parse_override(override)))
    resolve_site_paths(data, path.parent)
    import_calibration_files(data, str(path))
    return site_from_dict(data, origin=str(path))
