"""The site arguments every process takes: ``--site FILE`` and repeatable
``--set section.key=value`` overrides (TOML values), e.g.

    sapcope edge --site deploy/site.toml --node isn1 --set 'zenoh.connect=["tcp/127.0.0.1:7448"]'

and the same settings from the environment, so a systemd unit or a container
needs no quoting that has to survive its command-line expansion (systemd
splits an unquoted ``$VAR`` at whitespace and removes the quotes):

- ``SAPCOPE_SITE=FILE``: the site file when ``--site`` is not given;
- ``SAPCOPE_OVERRIDES=FILE``: a TOML file of overrides, tables as in the
  site file (``[zenoh]`` ``connect = ["tls/router:7447"]``); a value it sets
  replaces the site's value (a table's other keys stay);
- ``SAPCOPE_SET_<SECTION>__<KEY>=VALUE``: one override, ``__`` between the
  levels of the dotted key (lower-cased), the value in TOML syntax or a bare
  word, e.g. ``SAPCOPE_SET_ZENOH__CONNECT=["tls/router.ward1.example:7447"]``,
  ``SAPCOPE_SET_BRIDGE__SERIAL_PORT=/dev/ttyUSB0``.

Precedence, lowest first: the site file, ``SAPCOPE_OVERRIDES``, the
``SAPCOPE_SET_*`` variables (in name order), ``--set``.
"""

from __future__ import annotations

import argparse
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from schemas.config import SiteConfig, load_site
from schemas.config.site import parse_override
from schemas.errors import ConfigError

SET_PREFIX = "SAPCOPE_SET_"


def add_site_arguments(parser: argparse.ArgumentParser, environ: Mapping[str, str] | None = None) -> None:
    site = (os.environ if environ is None else environ).get("SAPCOPE_SITE") or None
    parser.add_argument("--site", required=site is None, default=site, metavar="FILE",
                        help="site TOML file (see deploy/site.toml); default $SAPCOPE_SITE")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override a config value for this process, e.g. --set central.mode=baseline "
                        "(after $SAPCOPE_OVERRIDES and $SAPCOPE_SET_<SECTION>__<KEY>)")


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """{'zenoh': {'connect': [...]}} -> [('zenoh.connect', [...])] (tables recurse, lists are values)."""
    pairs: list[tuple[str, Any]] = []
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        pairs.extend(_flatten(value, dotted + ".") if isinstance(value, dict) else [(dotted, value)])
    return pairs


def env_overrides(environ: Mapping[str, str] | None = None) -> list[tuple[str, Any]]:
    """The overrides the environment asks for, lowest precedence first, as (dotted key, value)."""
    environ = os.environ if environ is None else environ
    pairs: list[tuple[str, Any]] = []
    path = environ.get("SAPCOPE_OVERRIDES")
    if path:
        try:
            pairs.extend(_flatten(tomllib.loads(Path(path).read_text(encoding="utf-8"))))
        except FileNotFoundError:
            raise ConfigError(f"SAPCOPE_OVERRIDES: {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"SAPCOPE_OVERRIDES: cannot read {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"SAPCOPE_OVERRIDES: {path} is not valid TOML: {exc}") from None
    for name in sorted(n for n in environ if n.startswith(SET_PREFIX)):
        levels = name[len(SET_PREFIX):].lower().split("__")
        if len(levels) < 2 or not all(levels):
            raise ConfigError(f"{name}: expected {SET_PREFIX}<SECTION>__<KEY> (e.g. {SET_PREFIX}ZENOH__CONNECT)")
        pairs.append(parse_override(f"{'.'.join(levels)}={environ[name]}"))
    return pairs


def site_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> SiteConfig:
    """The validated site (ConfigError naming the key on bad input)."""
    return load_site(args.site, [*env_overrides(environ), *args.overrides])
