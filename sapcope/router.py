"""`sapcope router`: a Zenoh router in a Python process.

A Python session opened in router mode is a router, so the demo and the tests
need no separate binary. Endpoints come from ``--listen`` or, with
``--site``, from the site's ``[zenoh] connect`` list (where its clients go).
"""

from __future__ import annotations

import argparse
import logging

from schemas.bus import run_router
from schemas.config import load_site
from schemas.config.zenoh import ZenohConfig
from sapcope.signals import stop_event

log = logging.getLogger(__name__)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", help="site TOML; the router listens on its [zenoh] connect endpoints")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--config", help="zenoh JSON5 router config (TLS, access control) applied first")
    parser.add_argument("--shared-memory", action="store_true",
                        help="enable zenoh shared memory (off by default: ~20 MB kept per publishing session)")
    args = parser.parse_args(argv)
    listen = list(args.listen)
    if not listen and args.site:
        listen = list(load_site(args.site).zenoh.connect)
    if not listen:
        parser.error("give --listen ENDPOINT or --site FILE")
    cfg = ZenohConfig(mode="router", listen=tuple(listen), connect=(), config_file=args.config,
                      shared_memory=args.shared_memory)
    stop = stop_event()
    log.info("starting zenoh router on %s", ", ".join(listen))
    run_router(cfg, stop)
    log.info("router stopped")
    return 0
