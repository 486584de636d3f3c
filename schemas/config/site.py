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
from schemas.config.bridge import BridgeConfig
from schemas.config.perception import PerceptionConfig
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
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
    perception: PerceptionConfig = PerceptionConfig()
    tracker: TrackerConfig = TrackerConfig()
    central: CentralConfig = CentralConfig()
    bridge: BridgeConfig = BridgeConfig()
    sim: SimConfig = SimConfig()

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


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {dotted!r}: {part!r} is not a table")
        node = child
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

    Relative file paths in the config (``zenoh.config_file``, model paths)
    are taken relative to the TOML file's folder.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"site config {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read site config {path}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    for override in overrides:  # 'section.key=value' text, or an already parsed (dotted, value) pair
        _set_dotted(data, *(override if isinstance(override, tuple) else parse_override(override)))
    config_file = data.get("zenoh", {}).get("config_file")
    if isinstance(config_file, str) and not Path(config_file).is_absolute():
        data["zenoh"]["config_file"] = str((path.parent / config_file).resolve())
    return site_from_dict(data, origin=str(path))
