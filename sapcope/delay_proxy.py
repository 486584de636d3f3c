"""Userspace TCP delay proxy: latency, jitter and "loss" between a process and the router.

netem is not available on these machines, so links are degraded in user
space: a process connects to the proxy instead of the router
(`tcp/127.0.0.1:<proxy port>`), the proxy connects upstream and forwards bytes
in both directions, each direction with its own :class:`LinkModel`.

Delivery model (per connection and direction). TCP is an ordered byte
stream, so the proxy never reorders: each chunk read at time ``a_k`` is
written at

    d_k = max(a_k + delay + j_k + s_k, d_{k-1})

with ``j_k ~ U(-jitter, +jitter)`` (clipped so that ``delay + j_k >= 0``) and
``s_k = rto`` with probability ``loss`` (else 0).

"Loss" is modelled as a retransmission stall, never as dropped bytes:
dropping bytes from the middle of a TCP stream would corrupt the Zenoh
framing and kill the session, whereas on a real lossy link TCP retransmits
and the application only sees a late segment (one retransmission timeout,
here ``rto``, default 200 ms) and the head-of-line blocking behind it, which
is exactly what ``max(..., d_{k-1})`` reproduces.

Used as a library::

    with DelayProxy(("127.0.0.1", 7447), down=LinkModel(0.1, 0.03), up=LinkModel(0.1, 0.03)) as proxy:
        port = proxy.port   # connect a client to tcp/127.0.0.1:<port>

or as ``sapcope proxy --listen 127.0.0.1:P --upstream 127.0.0.1:Q --delay-ms 100 --jitter-ms 30``
(`main(argv)`). "up" is client -> upstream, "down" is upstream -> client.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import random
import threading
from dataclasses import dataclass, field

from schemas.shell.signals import stop_event

log = logging.getLogger("sapcope.delay_proxy")

CHUNK_BYTES = 64 * 1024
QUEUE_CHUNKS = 4096  # bounded: a stalled reader back-pressures the sender


@dataclass(frozen=True)
class LinkModel:
    """One direction of a link: fixed delay, uniform jitter, loss as RTO stalls (seconds)."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    rto_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "rto_s"):
            value = getattr(self, name)
            if not (value >= 0 and value < 3600):
                raise ValueError(f"{name} must be in [0, 3600) s, got {value}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be a probability in [0, 1), got {self.loss}")


@dataclass
class DeliverySchedule:
    """Pure core of the model: arrival time -> delivery time, ordering preserved."""

    model: LinkModel
    rng: random.Random = field(default_factory=random.Random)
    last: float = float("-inf")
    stalls: int = 0

    def delivery_time(self, arrival: float) -> float:
        # d_k = max(a_k + delay + j_k + s_k, d_{k-1})
        jitter = self.rng.uniform(-self.model.jitter_s, self.model.jitter_s) if self.model.jitter_s else 0.0
        extra = max(self.model.delay_s + jitter, 0.0)
        if self.model.loss and self.rng.random() < self.model.loss:
            extra += self.model.rto_s
            self.stalls += 1
        self.last = max(arrival + extra, self.last)
        return self.last


@dataclass
class DirectionStats:
    chunks: int = 0
    bytes: int = 0
    stalls: int = 0


class DelayProxy:
    """A TCP proxy with per-direction delay, run on its own asyncio loop in a thread."""

    def __init__(
        self,
        upstream: tuple[str, int],
        *,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        up: LinkModel = LinkModel(),
        down: LinkModel = LinkModel(),
        seed: int = 0,
    ) -> None:
        self.upstream = upstream
        self.listen = listen
        self.up = up
        self.down = down
        self._rng = random.Random(seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.port: int | None = None
        self.connections = 0
        self.stats = {"up": DirectionStats(), "down": DirectionStats()}

    # -- lifecycle ----------------------------------------------------------------
    def start(self) -> int:
        """Start listening; returns the bound port."""
        if self._thread is not None:
            raise RuntimeError("proxy already started")
        self._thread = threading.Thread(target=self._run, name="delay-proxy", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise OSError(f"delay proxy cannot listen on {self.listen}: {self._error}") from self._error
        if self.port is None:
            raise OSError("delay proxy did not start within 10 s")
        return self.port

    def stop(self) -> None:
        """Close the listener and every connection; idempotent."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        if loop.is_running():
            loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self._shutdown()))
        thread.join(10)
        self._loop = None
        self._thread = None

    def __enter__(self) -> "DelayProxy":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
            loop.run_forever()
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.listen[0], self.listen[1])
        self.port = self._server.sockets[0].getsockname()[1]
        self._ready.set()

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        asyncio.get_running_loop().stop()

    # -- forwarding -------------------------------------------------------------------
    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        self.connections += 1
        u_writer = None
        try:
            try:
                u_reader, u_writer = await asyncio.open_connection(*self.upstream)
            except OSError as exc:
                log.warning("upstream %s:%s unreachable: %s", *self.upstream, exc)
                return
            for w in (c_writer, u_writer):
                sock = w.get_extra_info("socket")
                if sock is not None:
                    import socket

                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            seed_up, seed_down = self._rng.random(), self._rng.random()
            await asyncio.gather(
                self._pump(c_reader, u_writer, self.up, random.Random(seed_up), self.stats["up"]),
                self._pump(u_reader, c_writer, self.down, random.Random(seed_down), self.stats["down"]),
            )
        except asyncio.CancelledError:
            pass
        finally:
            for w in (c_writer, u_writer):
                if w is not None:
                    w.close()
            self._tasks.discard(task)

    async def _pump(self, reader, writer, model: LinkModel, rng, stats: DirectionStats) -> None:
        loop = asyncio.get_running_loop()
        schedule = DeliverySchedule(model, rng)
        queue: asyncio.Queue = asyncio.Queue(QUEUE_CHUNKS)

        async def deliver() -> None:
            while True:
                item = await queue.get()
                if item is None:
                    break
                when, data = item
                wait = when - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()
                stats.chunks += 1
                stats.bytes += len(data)
            if writer.can_write_eof():
                writer.write_eof()

        sender = asyncio.ensure_future(deliver())
        try:
            while True:
                data = await reader.read(CHUNK_BYTES)
                if not data:
                    break
                await queue.put((schedule.delivery_time(loop.time()), data))
                stats.stalls = schedule.stalls
            await queue.put(None)
            await sender
        except (ConnectionError, OSError):
            pass
        finally:
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
            # a closed direction closes the connection (both ways)
            writer.close()


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT (e.g. 127.0.0.1:7447)")
    return host, int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sapcope proxy",
        description="Userspace TCP delay proxy: forwards LISTEN to UPSTREAM adding latency, "
        "jitter and retransmission stalls (loss) per direction. Point a process's zenoh "
        "connect endpoint at the proxy instead of the router.",
    )
    p.add_argument("--listen", type=_host_port, default=("127.0.0.1", 0), help="HOST:PORT to listen on (port 0: any)")
    p.add_argument("--upstream", type=_host_port, required=True, help="HOST:PORT to forward to (the router)")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added in each direction")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform jitter +- this, each direction")
    p.add_argument("--loss", type=float, default=0.0, help="fraction of chunks stalled by one RTO")
    p.add_argument("--rto-ms", type=float, default=200.0, help="stall of a 'lost' chunk")
    p.add_argument("--up-delay-ms", type=float, default=None, help="override --delay-ms client->upstream")
    p.add_argument("--down-delay-ms", type=float, default=None, help="override --delay-ms upstream->client")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def model(delay_override):
        delay = args.delay_ms if delay_override is None else delay_override
        return LinkModel(delay / 1e3, args.jitter_ms / 1e3, args.loss, args.rto_ms / 1e3)

    try:
        up, down = model(args.up_delay_ms), model(args.down_delay_ms)
    except ValueError as exc:
        print(f"sapcope proxy: {exc}")
        return 2
    proxy = DelayProxy(args.upstream, listen=args.listen, up=up, down=down, seed=args.seed)
    stop = stop_event()
    try:
        port = proxy.start()
    except OSError as exc:
        print(f"sapcope proxy: {exc}")
        return 1
    print(
        f"proxy listening on {args.listen[0]}:{port} -> {args.upstream[0]}:{args.upstream[1]} "
        f"(up {up.delay_s * 1e3:.0f}+-{up.jitter_s * 1e3:.0f} ms, down {down.delay_s * 1e3:.0f}+-"
        f"{down.jitter_s * 1e3:.0f} ms, loss {args.loss:.3f})",
        flush=True,
    )
    while not stop.wait(0.5):
        pass
    proxy.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
