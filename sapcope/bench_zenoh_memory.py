"""`sapcope bench zenoh_memory --json PATH`: memory of the router and the central layer
while publishers connect, publish and leave again.

The router (`sapcope router`) and the central layer (`sapcope central`, the paper's
site) are separate OS processes; this process plays ``--publishers`` edge nodes one
after another: each opens a new Zenoh session (a new client of the router, as an edge
node restarting or reconnecting would), publishes ``--messages`` NodeDetections of
``--persons`` people (about 60 kB with 10) on `sapcope/ward1/isn/isn1/detections`,
which the central layer subscribes to, and closes. The resident set size (VmRSS) of the
router and of the central layer is read from /proc after every publisher.

Rows ``{"publishers", "router_rss_mb", "central_rss_mb", "router_delta_mb",
"central_delta_mb", "delivered"}``: one before the first publisher (0) and one after each;
the deltas are against the row 0 figures; ``delivered`` counts the messages a subscriber in
this process (the observer) received so far, so a run whose messages went nowhere shows. A PNG of both curves goes beside the JSON.

With zenoh 1.10's default (``transport.shared_memory.enabled: true``, its transport
optimization putting every message of 3 kB or more into a 16 MiB shared-memory pool of
the publishing session), each new publishing session on the same host leaves ~20 MB
mapped in the router and in every subscriber, never released. SAP-CoPE turns shared
memory off (``[zenoh] shared_memory = false``, and in every deployed zenoh config);
``--shared-memory`` runs everything with it on to show the difference, ``--deployed-tls``
runs the router with deploy/zenoh/tls/router-tls-acl.json5 (mutual TLS, the per-role
ACL), the central layer with client-tls-cl.json5 and the publishers with
client-tls-isn1.json5, on fresh certificates from make-certs.sh.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bench.common import Progress, print_rows, write_json
from bench.samples import node_detections
from schemas import keys
from schemas.bus import Bus
from schemas.config.zenoh import ZenohConfig
from schemas.messages import NodeDetections

SITE_TOML = Path(__file__).resolve().parents[1] / "deploy" / "site.toml"


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` in MB (1e6 bytes), from /proc/<pid>/status."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _settled_rss(pid: int, settle_s: float) -> float:
    """RSS after ``settle_s`` of quiet (freed buffers are returned, timers run)."""
    time.sleep(settle_s)
    return rss_mb(pid)


def run(publishers: int, messages: int, persons: int, *, shared_memory: bool, log_dir: Path,
        rate_hz: float = 100.0, settle_s: float = 0.5, progress: bool = True,
        deployed_tls: bool = False) -> list[dict]:
    """Start a router and a central layer, play ``publishers`` reconnecting publishers,
    return the RSS rows (see the module docstring)."""
    from sapcope.launcher import Launcher, ProcessSpec, cli, free_port
    from sapcope.tls_loopback import loopback_tls

    port = free_port()
    listen = f"{'tls' if deployed_tls else 'tcp'}/127.0.0.1:{port}"
    endpoint = f"tls/localhost:{port}" if deployed_tls else listen
    if deployed_tls:
        log_dir.mkdir(parents=True, exist_ok=True)
        files = loopback_tls(Path(tempfile.mkdtemp(prefix="tls-", dir=log_dir)), port)  # a fresh CA per run
    else:
        files = {}
    shm = ["--set", f"zenoh.shared_memory={str(shared_memory).lower()}"]
    router_argv = cli("router", "--listen", listen, *(["--shared-memory"] if shared_memory else []),
                      *(["--config", files["router"]] if files else []))
    central_argv = cli("central", "--site", SITE_TOML, "--set", f'zenoh.connect=["{endpoint}"]', *shm,
                       *(["--set", f"zenoh.config_file={files['cl']}"] if files else []))
    zenoh_cfg = ZenohConfig(connect=(endpoint,), shared_memory=shared_memory,
                            config_file=files.get("isn1"))
    observer_cfg = zenoh_cfg.model_copy(update={"config_file": files.get("monitor")})
    message = node_detections(persons, seed=persons)
    rows: list[dict] = []
    with Launcher(log_dir) as launcher:
        launcher.start(ProcessSpec("router", router_argv, ready_port=port))
        launcher.wait_ready()
        launcher.start(ProcessSpec("central", central_argv))
        with Bus(observer_cfg, site="ward1", process="bench", source="memory", alive_token=False) as observer:
            watcher = observer.watch_alive()
            key = keys.detections("ward1", "isn1")
            delivered = [0]  # what the observer, a subscriber like the central layer, received
            counter = observer.session.declare_subscriber(key, lambda _: delivered.__setitem__(0, delivered[0] + 1))
            deadline = time.monotonic() + 120
            while "central/cl" not in watcher.alive():
                launcher.check()
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the central layer did not come up (log in {log_dir})")
                time.sleep(0.1)
            time.sleep(2.0)  # past its start-up allocations
            pids = launcher.pids()

            def row(n: int) -> dict:
                router, central = _settled_rss(pids["router"], settle_s), rss_mb(pids["central"])
                base = rows[0] if rows else {"router_rss_mb": router, "central_rss_mb": central}
                return {"publishers": n, "router_rss_mb": router, "central_rss_mb": central,
                        "router_delta_mb": router - base["router_rss_mb"],
                        "central_delta_mb": central - base["central_rss_mb"], "delivered": delivered[0]}

            rows.append(row(0))
            bar = Progress(publishers, f"zenoh_memory ({'shm on' if shared_memory else 'shm off'})") if progress else None
            for n in range(1, publishers + 1):
                with Bus(zenoh_cfg, site="ward1", process="edge", source="isn1") as bus:
                    pub = bus.publisher(key, NodeDetections)
                    for _ in range(messages):
                        pub.put(message)
                        time.sleep(1.0 / rate_hz)
                launcher.check()
                rows.append(row(n))
                if bar is not None:
                    bar.update(note=f"router {rows[-1]['router_delta_mb']:+.1f} MB, "
                                    f"central {rows[-1]['central_delta_mb']:+.1f} MB")
            if bar is not None:
                bar.__exit__(None, None, None)
            watcher.undeclare()
            counter.undeclare()
    return rows


def _plot(series: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for label, rows in series.items():
        n = [r["publishers"] for r in rows]
        ax.plot(n, [r["router_delta_mb"] for r in rows], label=f"router ({label})")
        ax.plot(n, [r["central_delta_mb"] for r in rows], "--", label=f"central layer ({label})")
    ax.axhline(20.0, color="k", lw=0.8, ls=":", label="20 MB bound")
    ax.set_xlabel("publishers that connected, published and left")
    ax.set_ylabel("RSS growth [MB]")
    ax.set_title("memory over reconnecting publishers (NodeDetections)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope bench zenoh_memory", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", metavar="PATH", help="write the rows here (and the PNG beside it)")
    parser.add_argument("--publishers", type=int, default=50, help="reconnecting publishers, one after another")
    parser.add_argument("--messages", type=int, default=20, help="messages each publisher sends")
    parser.add_argument("--persons", type=int, default=10, help="people per NodeDetections (10: ~60 kB)")
    parser.add_argument("--shared-memory", action="store_true",
                        help="run with zenoh's shared memory on (its default, to show the growth)")
    parser.add_argument("--deployed-tls", action="store_true",
                        help="through the deployed mutual-TLS router and its per-role ACL (fresh certificates)")
    parser.add_argument("--bound-mb", type=float, default=20.0, help="exit 1 if either process grew more")
    args = parser.parse_args(argv)
    if args.publishers < 1 or args.messages < 1 or args.persons < 1:
        parser.error("--publishers, --messages and --persons must be at least 1")
    out = Path(args.json) if args.json else None
    log_dir = (out.parent if out else Path("runs")) / "zenoh_memory_logs"
    rows = run(args.publishers, args.messages, args.persons, shared_memory=args.shared_memory, log_dir=log_dir,
               deployed_tls=args.deployed_tls)
    for r in rows:
        r["shared_memory"] = args.shared_memory
        r["router_config"] = "tls/router-tls-acl.json5" if args.deployed_tls else "plain"
    write_json("zenoh_memory", rows, out)
    if out is not None:
        label = ("shm on" if args.shared_memory else "shm off") + (", TLS+ACL" if args.deployed_tls else "")
        _plot({label: rows}, out.with_suffix(".png"))
    print_rows(rows)
    last = rows[-1]
    print(f"after {last['publishers']} publishers: router {last['router_delta_mb']:+.1f} MB, "
          f"central layer {last['central_delta_mb']:+.1f} MB (bound {args.bound_mb:g} MB)")
    grown = max(last["router_delta_mb"], last["central_delta_mb"])
    return 0 if grown <= args.bound_mb else 1
