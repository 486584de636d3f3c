"""`sapcope router`: a Zenoh router in a Python process.

A Python session opened in router mode is a router, so the demo and the tests
need no separate binary. Endpoints come from ``--listen`` or, with
``--site``, from the site's ``[zenoh] connect`` list (where its clients go).
Under systemd the unit passes no arguments: ``$SAPCOPE_ROUTER_CONFIG`` and
``$SAPCOPE_ROUTER_LISTEN`` (endpoints separated by commas) are the defaults of
``--config`` and ``--listen``.
"""

from __future__ import annotations

import argparse
import logging
import os

from pydantic import ValidationError

from schemas.bus import run_router
from schemas.config import load_site
from schemas.config.zenoh import ZenohConfig
from schemas.errors import ConfigError
from schemas.shell.signals import stop_event

log = logging.getLogger(__name__)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", help="site TOML; the router listens on its [zenoh] connect endpoints")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default $SAPCOPE_ROUTER_LISTEN)")
    parser.add_argument("--config", help="zenoh JSON5 router config (TLS, access control) applied first (default $SAPCOPE_ROUTER_CONFIG)")
    parser.add_argument("--shared-memory", action="store_true",
                        help="enable zenoh shared memory (off by default: ~20 MB kept per publishing session)")
    args = parser.parse_args(argv)
    listen = list(args.listen) or [e.strip() for e in os.environ.get("SAPCOPE_ROUTER_LISTEN", "").split(",") if e.strip()]
    args.config = args.config or os.environ.get("SAPCOPE_ROUTER_CONFIG") or None
    if not listen and args.site:
        listen = list(load_site(args.site).zenoh.connect)
    if not listen:
        parser.error("give --listen ENDPOINT or --site FILE (or set SAPCOPE_ROUTER_LISTEN)")
    try:
        cfg = ZenohConfig(mode="router", listen=tuple(listen), connect=(), config_file=args.config,
                          shared_memory=args.shared_memory)
    except ValidationError as exc:  # a malformed endpoint
        raise ConfigError(f"router: {exc.errors(include_url=False)[0]['msg']}") from None
    stop = stop_event()
    log.info("starting zenoh router on %s", ", ".join(listen))
    run_router(cfg, stop)
    log.info("router stopped")
    return 0
