"""The whole distributed system on one machine, as separate OS processes.

:class:`LocalSystem` is what `sapcope demo` runs and what the fault and
latency tests drive: a Zenoh router, the bed bridge, one edge node per ISN of
the site (optionally each behind a userspace TCP delay proxy), the central
layer and the simulated world, all over loopback, plus an observer session
that records the world's truth, every process's health and the bed's state.
Unless the site names its own command keys (or ``sign_commands=False``), a
fresh Ed25519 key pair is made in ``run_dir/keys``: the central layer signs
its commands with the private key, the bridge obeys only those.

    with LocalSystem(site_path, scenario="6p", run_dir=out) as system:
        system.start()                # everything alive (liveliness), world running
        while not system.world_done():
            system.poll()             # record what arrived; raises if a process died
        system.kill("central")        # fault injection
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import keys
from schemas.bus import Bus
from schemas.config import SiteConfig, load_site
from schemas.messages import Health, RobotState, Tracks, WorldTruth
from sapcope.launcher import Launcher, ProcessFailed, ProcessSpec, cli, free_port

log = logging.getLogger(__name__)


@dataclass
class Recording:
    """What the observer saw: truth, health, bed states, tracks."""

    t: list[float] = field(default_factory=list)
    robot: list[np.ndarray] = field(default_factory=list)
    people: list[dict[int, np.ndarray]] = field(default_factory=list)  # id -> [x, y, yaw]
    robot_size: np.ndarray | None = None
    health: dict[str, Health] = field(default_factory=dict)  # "<process>/<source>" -> latest
    states: list[tuple[float, RobotState]] = field(default_factory=list)  # (arrival monotonic s, state)
    tracks: list[tuple[float, Tracks]] = field(default_factory=list)
    done: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add_truth(self, truth: WorldTruth) -> None:
        self.t.append(truth.stamp_ns * 1e-9)
        self.robot.append(np.array(truth.robot_pose))
        self.people.append({int(i): np.array([p[0], p[1], y]) for i, p, y in
                            zip(truth.person_id, truth.position, truth.yaw)})
        self.robot_size = np.array(truth.robot_size)
        self.done = self.done or truth.done

    def arrays(self, start_s: float = -np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """t (T,) from ``start_s`` (or the first sample), robot (T, 3), humans
        (T, H, 3) with NaN where a person is absent; samples before ``start_s``
        (the frozen scene before the world starts moving) are left out."""
        keep = [k for k, t in enumerate(self.t) if t >= start_s]
        ids = sorted({i for k in keep for i in self.people[k]})
        humans = np.full((len(keep), len(ids), 3), np.nan)
        for row, k in enumerate(keep):
            for j, i in enumerate(ids):
                if i in self.people[k]:
                    humans[row, j] = self.people[k][i]
        t = np.asarray(self.t)[keep]
        origin = start_s if np.isfinite(start_s) else (t[0] if len(t) else 0.0)
        return t - origin, np.asarray(self.robot).reshape(-1, 3)[keep], humans

    def world_start_s(self) -> float:
        """When the world started moving (its Health's started_ns), or -inf."""
        world = next((h for name, h in self.health.items() if name.startswith("sim/")), None)
        try:
            return int(world.detail["started_ns"]) * 1e-9 if world else -np.inf
        except (KeyError, ValueError):
            return -np.inf


class LocalSystem:
    """Router, bridge, edge nodes, central layer and world on loopback."""

    def __init__(self, site_path: str | Path, *, scenario: str | None = None, run_dir: str | Path,
                 delay_ms: float = 0.0, jitter_ms: float = 0.0, overrides: tuple[str, ...] | list[str] = (),
                 extra_args: dict[str, list[str]] | None = None, record: str | Path | None = None,
                 sign_commands: bool = True) -> None:
        self.site_path = Path(site_path).resolve()
        self.site: SiteConfig = load_site(self.site_path, list(overrides))
        self.scenario = scenario or self.site.sim.scenario
        self.run_dir = Path(run_dir)
        self.delay_ms, self.jitter_ms = delay_ms, jitter_ms
        self.overrides = list(overrides)
        self.extra_args = dict(extra_args or {})
        self.record_path = Path(record) if record is not None else None  # bus.mcap of `sapcope record`
        if sign_commands and self.site.central.command_key is None and self.site.bridge.command_public_key is None:
            from schemas.signing import generate_keypair

            private, public = generate_keypair(self.run_dir / "keys")
            self.extra_args["central"] = ["--set", f'central.command_key="{private.resolve()}"',
                                          *self.extra_args.get("central", [])]
            self.extra_args["bridge"] = ["--set", f'bridge.command_public_key="{public.resolve()}"',
                                         *self.extra_args.get("bridge", [])]
        self.router_port = free_port()
        self.router_endpoint = f"tcp/127.0.0.1:{self.router_port}"
        self.launcher = Launcher(self.run_dir / "logs")
        self.rec = Recording()
        self.bus: Bus | None = None
        self._truth = self._state = self._tracks = None
        self.specs = self._specs()

    # -- process table -----------------------------------------------------------
    def _common(self, endpoint: str) -> list[str]:
        args = ["--site", str(self.site_path), "--set", f'zenoh.connect=["{endpoint}"]']
        for override in self.overrides:
            args += ["--set", override]
        return args

    def _specs(self) -> dict[str, ProcessSpec]:
        specs = {"router": ProcessSpec("router", cli("router", "--listen", self.router_endpoint),
                                       ready_port=self.router_port)}
        for node in self.site.nodes:
            endpoint = self.router_endpoint
            if self.delay_ms > 0 or self.jitter_ms > 0:
                port = free_port()
                specs[f"proxy-{node.id}"] = ProcessSpec(
                    f"proxy-{node.id}",
                    cli("proxy", "--listen", f"127.0.0.1:{port}", "--upstream", f"127.0.0.1:{self.router_port}",
                        "--delay-ms", str(self.delay_ms), "--jitter-ms", str(self.jitter_ms)),
                    ready_port=port,
                )
                endpoint = f"tcp/127.0.0.1:{port}"
            name = f"edge-{node.id}"
            specs[name] = ProcessSpec(name, cli("edge", *self._common(endpoint), "--node", node.id,
                                                *self.extra_args.get(name, [])))
        robot = self.site.bridge.robot_id
        specs["bridge"] = ProcessSpec("bridge", cli("bridge", *self._common(self.router_endpoint), "--robot", robot,
                                                    *self.extra_args.get("bridge", [])))
        specs["central"] = ProcessSpec("central", cli("central", *self._common(self.router_endpoint),
                                                      *self.extra_args.get("central", [])))
        if self.record_path is not None:
            specs["recorder"] = ProcessSpec("recorder", cli("record", *self._common(self.router_endpoint),
                                                            "--out", str(self.record_path),
                                                            *self.extra_args.get("recorder", [])))
        specs["sim"] = ProcessSpec("sim", cli("sim", *self._common(self.router_endpoint), "--scenario", self.scenario,
                                              *self.extra_args.get("sim", [])))
        return specs

    def alive_name(self, process: str) -> str:
        """The liveliness name ("<process>/<source>") of a launched process."""
        if process.startswith("edge-"):
            return f"edge/{process[5:]}"
        return {"central": "central/cl", "recorder": "recorder/rec", "bridge": f"bridge/{self.site.bridge.robot_id}", "sim": "sim/world"}[process]

    # -- lifecycle ---------------------------------------------------------------------
    def __enter__(self) -> "LocalSystem":
        self.launcher.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> dict[str, int | None]:
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        return self.launcher.shutdown()

    def start(self, *, alive_timeout: float = 90.0) -> None:
        """Start everything; return when all processes are alive and the world runs."""
        for name, spec in self.specs.items():
            if name == "router" or name.startswith("proxy-"):
                self.launcher.start(spec)
        self.launcher.wait_ready()
        zenoh_cfg = self.site.zenoh.model_copy(update={"connect": (self.router_endpoint,), "mode": "client"})
        self.bus = Bus(zenoh_cfg, site=self.site.site, process="observer", source="demo").open()
        self.watcher = self.bus.watch_alive()
        self._truth = self.bus.subscriber(keys.truth(self.site.site), WorldTruth, capacity=1024)
        self.bus.subscriber(keys.all_health(self.site.site), Health, callback=self._on_health)
        self.bus.subscriber(keys.robot_state(self.site.site, self.site.bridge.robot_id), RobotState,
                            callback=lambda s: self._append(self.rec.states, s))
        self.bus.subscriber(keys.tracks(self.site.site), Tracks, callback=lambda t: self._append(self.rec.tracks, t))
        for name, spec in self.specs.items():
            if name not in self.launcher.procs and name != "sim":
                self.launcher.start(spec)
        self.wait_alive([n for n in self.specs if n not in ("router", "sim") and not n.startswith("proxy-")],
                        alive_timeout)
        self.launcher.start(self.specs["sim"])
        self.wait_alive(["sim"], alive_timeout)

    def _append(self, target: list, message: object) -> None:
        with self.rec.lock:
            target.append((time.monotonic(), message))

    def _on_health(self, health: Health) -> None:
        with self.rec.lock:
            self.rec.health[f"{health.process}/{health.header.source}"] = health

    def wait_alive(self, processes: list[str], timeout: float) -> None:
        names = {self.alive_name(p) for p in processes}
        deadline = time.monotonic() + timeout
        while not names <= self.watcher.alive():
            self.launcher.check()
            if time.monotonic() > deadline:
                raise ProcessFailed(f"not alive after {timeout:.0f} s: {', '.join(sorted(names - self.watcher.alive()))}"
                                    f" (logs in {self.launcher.log_dir})")
            time.sleep(0.1)

    def poll(self) -> None:
        """Record the truth that arrived; raise ProcessFailed if a process died."""
        self.launcher.check()
        for message in self._truth.drain():
            self.rec.add_truth(message)

    def world_done(self) -> bool:
        return self.rec.done

    def world_time(self) -> float:
        return self.rec.t[-1] - self.rec.t[0] if self.rec.t else 0.0

    def run_for(self, seconds: float, *, until_done: bool = True) -> None:
        """Poll for ``seconds`` of wall time (or until the world is done)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not (until_done and self.world_done()):
            self.poll()
            time.sleep(0.05)

    def kill(self, process: str) -> None:
        """SIGKILL a process (no cleanup: its liveliness token goes with its link)."""
        self.launcher.kill(process)

    def restart(self, process: str) -> None:
        self.launcher.start(self.specs[process])

    def health(self, process: str) -> Health | None:
        with self.rec.lock:
            return self.rec.health.get(self.alive_name(process))
