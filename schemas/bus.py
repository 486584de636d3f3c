"""The typed Zenoh bus: one session per process, messages in and out through
the codec, stamped, with the QoS of their delivery class.

    with Bus(site.zenoh, site=site.site, process="edge", source="isn1") as bus:
        pub = bus.publisher(keys.detections(site.site, "isn1"), NodeDetections)
        pub.put(NodeDetections(header=Header(capture_ns=t_ns), ...))  # stamps source, seq, send_ns
        sub = bus.subscriber(keys.all_detections(site.site), NodeDetections)
        for msg in sub.drain(): ...          # only decoded, validated messages
        msg = sub.recv(timeout=0.1)          # or None
        bus.watch_alive().alive()            # {"edge/isn1", "central/cl", ...}

Delivery classes (``Message.QOS``):

- ``perception`` (detections, tracks, truth, health): congestion control DROP,
  priority DATA; the subscriber keeps a bounded queue of the newest messages.
- ``command`` (PlanCommand): RELIABLE, express, priority REAL_TIME, congestion
  control BLOCK; bounded queue.
- ``state`` (RobotState): express, priority INTERACTIVE_HIGH, DROP.

Receiving: each sample is decoded and validated in Zenoh's callback thread
and only valid messages enter the subscriber's bounded queue (oldest dropped
when full, counted in ``dropped``). So a flood of malformed payloads can never
evict a valid message, which a ring of raw samples would. A payload that fails
is counted by reason in ``rejected`` and logged (first of each reason at once,
then at most one summary per ``log_every_s``); the subscriber keeps running.

Origin: a publisher made with ``signer`` (``schemas.signing.Signer``) puts
an Ed25519 signature of (key, payload) in the sample's attachment; a
subscriber made with ``verifier`` drops every sample whose signature is
missing (``unsigned``) or wrong (``bad_signature``) before decoding it. A
subscriber made with ``key_check(key, message)`` drops a decoded message for
which it returns a reason (e.g. a payload claiming another node than its key).

Start order: a client opened before its router waits for it (bounded
backoff, one log line per interval, ``stop`` ends the wait: see
:func:`open_session`) and rejoins a restarted router within about a second.

Zenoh sessions must not cross a fork: open the Bus in the process that uses
it (start workers with ``spawn`` or as programs). A bus used in a forked
child raises instead of silently delivering nothing.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import zenoh

from schemas import keys
from schemas.codec import MAX_PAYLOAD_BYTES, decode, encode
from schemas.config.zenoh import ZenohConfig
from schemas.errors import BusError, BusStopped, DecodeError
from schemas.messages import Health, Message
from schemas.shell.sd_notify import notifier

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)

_PUBLISHER_QOS: dict[str, dict[str, Any]] = {
    "perception": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA),
    "command": dict(
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
        reliability=zenoh.Reliability.RELIABLE,
    ),
    "state": dict(
        congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True
    ),
}
_QUEUE_CAPACITY = {"perception": 64, "command": 16, "state": 8}


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """A zenoh.Config from the site's `[zenoh]` section (config file first,
    then mode, endpoints and scouting on top)."""
    conf = zenoh.Config.from_file(str(cfg.config_file)) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.mode != "router":
        # Fail an open at once when no router answers (zenoh 1.10 refuses to
        # open a client session without one whatever these say); open_session
        # below does the waiting, interruptibly.
        conf.insert_json5("connect/exit_on_failure", json.dumps({"client": False, "peer": False}))
        conf.insert_json5("connect/timeout_ms", json.dumps({"client": 0, "peer": 0}))
        # Once connected, a lost router is retried every 0.1 s growing to
        # RETRY_MAX_S (zenoh's default grows to 4 s): a restarted router is
        # rejoined within about a second.
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": int(RETRY_MAX_S * 1000), "period_increase_factor": 2}))
    return conf


# -- connect and wait ---------------------------------------------------------------
# A client can not open a session while no router answers (zenoh raises at
# once), so Bus.open retries with a bounded exponential backoff
#     delay_k = min(RETRY_INIT_S * 2**k, RETRY_MAX_S)
# logging the first failure at once and then one line per WAIT_LOG_EVERY_S,
# until the router answers or the bus's ``stop`` event is set. Any other
# failure (a config file zenoh rejects, unreadable TLS material) is
# unrecoverable: BusError with zenoh's first line.
RETRY_INIT_S = 0.1
RETRY_MAX_S = 1.0
WAIT_LOG_EVERY_S = 10.0


def _router_unreachable(exc: Exception) -> bool:
    return "Unable to connect" in str(exc)


def _first_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.split(" at /")[0].strip()  # zenoh appends the Rust source location


def open_session(cfg: ZenohConfig, *, stop: threading.Event | None = None, what: str = "bus",
                 clock: Callable[[], float] = time.monotonic) -> zenoh.Session:
    """A zenoh session of ``cfg``, waiting for the router (see above).

    Raises BusError if the session can not be opened for a reason other than
    an unreachable router, BusStopped if ``stop`` is set while waiting.
    """
    if cfg.config_file is not None:
        try:
            with open(cfg.config_file, "rb"):
                pass
        except OSError as exc:
            raise BusError(f"{what}: zenoh config file {cfg.config_file}: {exc.strerror}") from None
    t0 = clock()
    delay = RETRY_INIT_S
    next_log = t0
    attempts = 0
    where = ", ".join(cfg.connect) or "the configured endpoints"
    while True:
        attempts += 1
        try:
            conf = zenoh_config(cfg)
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            if not _router_unreachable(exc) or cfg.mode == "router":
                raise BusError(f"{what}: cannot open the zenoh session: {_first_line(exc)}") from None
            now = clock()
            if now >= next_log:
                log.warning("%s: no zenoh router at %s yet (%d attempts, %.0f s); retrying every <= %.1f s",
                            what, where, attempts, now - t0, RETRY_MAX_S)
                notifier().status(f"waiting for the zenoh router at {where}")
                next_log = now + WAIT_LOG_EVERY_S
            if attempts == 1:
                notifier().ready()  # started: waiting for the router is a normal state of the service
            notifier().tick()  # systemd's watchdog keeps being fed while we wait
            if stop is None:
                time.sleep(delay)
            elif stop.wait(delay):
                raise BusStopped(f"{what}: stopped while waiting for the zenoh router at {where}") from None
            delay = min(delay * 2.0, RETRY_MAX_S)
            continue
        if attempts > 1:
            log.info("%s: connected to the zenoh router at %s after %.1f s", what, where, clock() - t0)
        return session


class RateLimitedLog:
    """Logs the first event of each reason at once, then one summary per period."""

    def __init__(self, what: str, period_s: float) -> None:
        self._what = what
        self._period = period_s
        self._last = -float("inf")
        self._pending = 0
        self._seen: set[str] = set()

    def event(self, reason: str, detail: str, now: float) -> None:
        if reason not in self._seen:
            self._seen.add(reason)
            log.warning("%s: rejected a message (%s)", self._what, detail)
            return
        self._pending += 1
        if now - self._last >= self._period:
            log.warning("%s: rejected %d more messages; latest: %s", self._what, self._pending, detail)
            self._pending = 0
            self._last = now


class TypedPublisher(Generic[M]):
    """Publishes messages of one type on one key, stamping their headers."""

    def __init__(self, bus: "Bus", key: str, message_type: type[M], *, signer: Any = None) -> None:
        self.key = key
        self.message_type = message_type
        self._bus = bus
        self._publisher = bus.session.declare_publisher(key, **_PUBLISHER_QOS[message_type.QOS])
        self._signer = signer
        self._signed_key = str(self._publisher.key_expr)
        self._seq = 0
        self._lock = threading.Lock()
        self.sent = 0

    def put(self, message: M) -> int:
        """Encode and publish; returns the sequence number it was stamped with."""
        if not isinstance(message, self.message_type):
            raise TypeError(f"{self.key} carries {self.message_type.__name__}, not {type(message).__name__}")
        self._bus.check_pid()
        with self._lock:
            self._seq += 1
            seq = self._seq
        payload = encode(message, source=self._bus.source, seq=seq, send_ns=self._bus.clock())
        if self._signer is None:
            self._publisher.put(payload)
        else:
            self._publisher.put(payload, attachment=self._signer.sign(self._signed_key, payload))
        self.sent += 1
        return seq

    def undeclare(self) -> None:
        self._publisher.undeclare()


class TypedSubscriber(Generic[M]):
    """Receives messages of one type on a key expression (wildcards allowed).

    With ``callback`` every valid message is handed to it in Zenoh's thread
    (keep it short); otherwise messages wait in a bounded queue for
    :meth:`recv` / :meth:`drain`.
    """

    def __init__(
        self,
        bus: "Bus",
        key: str,
        message_type: type[M],
        *,
        capacity: int | None = None,
        callback: Callable[[M], None] | None = None,
        max_bytes: int = MAX_PAYLOAD_BYTES,
        log_every_s: float = 5.0,
        verifier: Any = None,
        key_check: Callable[[str, M], str | None] | None = None,
    ) -> None:
        self.key = key
        self.message_type = message_type
        self.capacity = capacity or _QUEUE_CAPACITY[message_type.QOS]
        if self.capacity < 1:
            raise ValueError(f"subscriber capacity must be >= 1, got {self.capacity}")
        self.max_bytes = max_bytes
        self.received = 0
        self.dropped = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self._callback = callback
        self._verifier = verifier
        self._key_check = key_check
        self._queue: collections.deque[M] = collections.deque()
        self._cond = threading.Condition()
        self._log = RateLimitedLog(f"{bus.process}/{bus.source} <- {key}", log_every_s)
        self._subscriber = bus.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            if self._verifier is not None:
                attachment = sample.attachment
                reason = self._verifier.check(
                    str(sample.key_expr), payload, None if attachment is None else attachment.to_bytes()
                )
                if reason is not None:
                    self._reject(reason, f"{reason} sample on {sample.key_expr} ({len(payload)} bytes)")
                    return
            message = decode(payload, self.message_type, max_bytes=self.max_bytes)
            if self._key_check is not None:
                reason = self._key_check(str(sample.key_expr), message)
                if reason is not None:
                    self._reject(reason, f"{reason}: {type(message).__name__} on {sample.key_expr}")
                    return
        except DecodeError as exc:
            self._reject(exc.reason, str(exc))
            return
        except Exception as exc:  # never let a payload kill the subscriber
            self._reject("internal", f"{type(exc).__name__}: {exc}")
            return
        self.received += 1
        if self._callback is not None:
            try:
                self._callback(message)
            except Exception:
                log.exception("%s: message callback failed", self.key)
            return
        with self._cond:
            if len(self._queue) >= self.capacity:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(message)
            self._cond.notify()

    def _reject(self, reason: str, detail: str) -> None:
        with self._cond:
            self.rejected[reason] += 1
        self._log.event(reason, detail, time.monotonic())

    def recv(self, timeout: float | None = None) -> M | None:
        """The oldest queued message, waiting up to ``timeout`` s (None: forever)."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return None
            return self._queue.popleft()

    def drain(self) -> list[M]:
        """Every queued message, oldest first (non-blocking)."""
        with self._cond:
            messages = list(self._queue)
            self._queue.clear()
        return messages

    def latest(self) -> M | None:
        """The newest queued message (the queue is emptied), or None."""
        messages = self.drain()
        return messages[-1] if messages else None

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class AliveWatcher:
    """Which processes of a site are alive, from their liveliness tokens.

    Names are ``"<process>/<source>"``; ``on_change(name, alive)`` is called
    in Zenoh's thread when a token appears or goes (a process that exits or
    loses its link is seen gone).
    """

    def __init__(self, bus: "Bus", on_change: Callable[[str, bool], None] | None = None) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._on_change = on_change
        self._subscriber = bus.session.liveliness().declare_subscriber(
            keys.all_alive(bus.site), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            name = keys.alive_name(str(sample.key_expr))
        except ValueError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(name)
        if self._on_change is not None:
            try:
                self._on_change(name, alive)
            except Exception:
                log.exception("liveliness callback failed")

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class Bus:
    """One process's Zenoh session and its typed endpoints (a context manager)."""

    def __init__(
        self,
        zenoh_cfg: ZenohConfig,
        *,
        site: str,
        process: str,
        source: str,
        clock: Callable[[], int] = time.time_ns,
        alive_token: bool = True,
        stop: threading.Event | None = None,
    ) -> None:
        self.site = keys.check_name(site, "site")
        self.process = keys.check_name(process, "process")
        self.source = keys.check_name(source, "source")
        self.clock = clock
        self._zenoh_cfg = zenoh_cfg
        self._alive_token = alive_token
        self.stop = stop  # set while waiting for the router: open() gives up (BusStopped)
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._pid = os.getpid()
        self.subscribers: list[TypedSubscriber[Any]] = []
        self.publishers: list[TypedPublisher[Any]] = []

    def open(self) -> "Bus":
        self._pid = os.getpid()
        self._session = open_session(self._zenoh_cfg, stop=self.stop, what=f"{self.process}/{self.source}")
        if self._alive_token:
            self._token = self._session.liveliness().declare_token(keys.alive(self.site, self.process, self.source))
        return self

    def __enter__(self) -> "Bus":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._session is None:
            return
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._session.close()
        self._session = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the bus is not open (use `with Bus(...) as bus:`)")
        self.check_pid()
        return self._session

    def check_pid(self) -> None:
        if os.getpid() != self._pid:
            raise RuntimeError(
                "this Zenoh session was opened in another process and crossed a fork; "
                "open the Bus in the process that uses it (use the spawn start method)"
            )

    def publisher(self, key: str, message_type: type[M], **options: Any) -> TypedPublisher[M]:
        publisher = TypedPublisher(self, key, message_type, **options)
        self.publishers.append(publisher)
        return publisher

    def subscriber(self, key: str, message_type: type[M], **options: Any) -> TypedSubscriber[M]:
        subscriber = TypedSubscriber(self, key, message_type, **options)
        self.subscribers.append(subscriber)
        return subscriber

    def raw_publisher(self, key: str, qos: str, *, block: bool = False) -> zenoh.Publisher:
        """A Zenoh publisher of already encoded payloads on ``key`` with the
        QoS of delivery class ``qos`` (tools that replay recorded bytes);
        ``block``: reliable with congestion control BLOCK (back-pressure)."""
        options = dict(_PUBLISHER_QOS[qos])
        if block:
            options.update(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        return self.session.declare_publisher(key, **options)

    def watch_alive(self, on_change: Callable[[str, bool], None] | None = None) -> AliveWatcher:
        return AliveWatcher(self, on_change)

    def rejected(self) -> dict[str, int]:
        """Rejected messages of all this bus's subscribers, by reason."""
        total: collections.Counter[str] = collections.Counter()
        for subscriber in self.subscribers:
            total.update(subscriber.rejected)
        return dict(total)


def run_router(zenoh_cfg: ZenohConfig, stop: threading.Event, *, site: str = "router") -> None:
    """Run a Zenoh router in this process until ``stop`` is set."""
    if zenoh_cfg.mode != "router":
        zenoh_cfg = zenoh_cfg.model_copy(update={"mode": "router"})
    sd = notifier()
    with open_session(zenoh_cfg, what="router"):
        where = ", ".join(zenoh_cfg.listen) or "the default endpoint"
        log.info("zenoh router listening on %s", where)
        sd.ready(f"listening on {where}")
        while not stop.wait(0.5 if sd.watchdog_s is None else min(0.5, sd.watchdog_s / 4)):
            sd.tick()


class HealthReporter:
    """Publishes a process's Health every ``period_s`` on its health key, with
    the rejection counts of all the bus's subscribers.

        health = HealthReporter(bus, period_s=1.0)
        ...  # in the process loop:
        health.tick(status="ok", counters={"frames": n}, detail={"isn1/left": "ok"})
    """

    def __init__(self, bus: Bus, period_s: float = 1.0) -> None:
        self._bus = bus
        self._period_ns = int(period_s * 1e9)
        self._next_ns = 0
        self._health = Health
        self._publisher = bus.publisher(keys.health(bus.site, bus.process, bus.source), Health)

    def tick(self, *, status: str = "ok", counters: dict[str, int] | None = None,
             detail: dict[str, str] | None = None, force: bool = False,
             rejected: dict[str, int] | None = None) -> bool:
        """Publish if the period has passed (or ``force``); True if it did. ``rejected``: the process's
        own rejection counts (e.g. plausibility), reported beside the subscribers' decode rejections."""
        now = self._bus.clock()
        if not force and now < self._next_ns:
            return False
        self._next_ns = now + self._period_ns
        self._publisher.put(self._health(
            process=self._bus.process, status=status, counters=dict(counters or {}),
            rejected={**self._bus.rejected(), **{k: int(v) for k, v in (rejected or {}).items()}},
            detail=dict(detail or {}),
        ))
        return True
