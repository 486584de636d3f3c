"""`sapcope view --site FILE [--port 8765] [--host 127.0.0.1]`: the live bus in
Foxglove, no panel code: a foxglove-sdk WebSocket server serving the visual
channels of ``recorder.visual`` (tracks, bed, plan, truth, personal-space
field, node coverage and camera frustums as SceneUpdate / FrameTransforms /
Grid). Open Foxglove, "Open connection", ``ws://HOST:PORT``, and load
``deploy/foxglove/sapcope-layout.json``.

One Zenoh session (process "view", source "foxglove"), typed subscribers
whose callbacks only queue the decoded messages; the main loop converts them
(bounded rates, see ``recorder.visual``) and logs them on the server's
channels, all advertised at start.
"""

from __future__ import annotations

import argparse
import collections
import logging
import threading
import time

from recorder.visual import TOPICS, VisualChannels
from schemas import keys
from schemas.bus import Bus
from schemas.messages import Health, PlanCommand, RobotState, Tracks, WorldTruth
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args

log = logging.getLogger("sapcope.view")


def _channel_schemas() -> dict[str, object]:
    """The Foxglove message type of every visual topic."""
    from foxglove.messages import FrameTransforms, Grid, SceneUpdate


    kinds = {"/tf": FrameTransforms, "/viz/ps_field": Grid}
    return {topic: kinds.get(topic, SceneUpdate) for topic in TOPICS}


def serve(site, *, host: str = "127.0.0.1", port: int = 8765, stop: threading.Event,
          duration_s: float | None = None) -> int:
    import foxglove


    ctx = foxglove.Context()
    channels = {}
    for topic, kind in _channel_schemas().items():
        schema = kind.get_schema()
        channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=schema.encoding, context=ctx)
    server = foxglove.start_server(name=f"sapcope {site.site}", host=host, port=port, context=ctx)
    viz = VisualChannels(site)
    inbox: collections.deque = collections.deque(maxlen=1024)  # newest kept if the converter falls behind
    wake = threading.Event()

    def queue(msg) -> None:
        inbox.append((msg, time.time_ns()))
        wake.set()

    t_end = None if duration_s is None else time.monotonic() + duration_s
    root = f"{keys.ROOT}/{site.site}"
    try:
        with Bus(site.zenoh, site=site.site, process="view", source="foxglove", stop=stop) as bus:
            bus.subscriber(keys.tracks(site.site), Tracks, callback=queue)
            bus.subscriber(f"{root}/robot/*/state", RobotState, callback=queue)
            bus.subscriber(f"{root}/robot/*/cmd", PlanCommand, callback=queue)
            bus.subscriber(keys.truth(site.site), WorldTruth, callback=queue)
            bus.subscriber(keys.all_health(site.site), Health, callback=queue)
            print(f"view: serving Foxglove on ws://{host}:{server.port} (site {site.site})", flush=True)
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                wake.wait(0.1)
                wake.clear()
                items = []
                while inbox:
                    msg, t_ns = inbox.popleft()
                    items.extend(viz.on_message(msg, t_ns))
                items.extend(viz.tick(time.time_ns()))
                for topic, t_ns, fox in items:
                    channels[topic].log(fox.encode(), log_time=t_ns)
    finally:
        server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sapcope view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_site_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default loopback)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    args = p.parse_args(argv)
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be 0..65535, got {args.port}")
    return serve(site_from_args(args), host=args.host, port=args.port, stop=stop_event(), duration_s=args.duration)
