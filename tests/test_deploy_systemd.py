"""The systemd units, started the way systemd starts them.

No systemd manager runs here, so the tests do what it would do, after its
manual pages (tests/systemd_rules.py, itself checked against the examples of
those pages below): read the unit's ``Environment=`` and ``EnvironmentFile=``,
expand ``ExecStart=`` by systemd.service(5)'s rules, and execute the resulting
argv with that environment (plus ``$NOTIFY_SOCKET`` and ``$WATCHDOG_USEC``, as
systemd sets them for ``Type=notify`` with ``WatchdogSec=``). Each process
must report READY with its "up" status over the notify socket (the edge,
central and bridge only after their session reached the router) and then feed
the watchdog.

The host paths of the units are mapped into a temporary root: ``/etc/sapcope``
gets deploy/site.toml, the shipped zenoh configs and certificates from
make-certs.sh; the router's address becomes a loopback port; the bed's serial
port a simulated actuator board on a pty. With ``read_only`` the processes run
in a private mount namespace (``unshare -m``) where the source tree (with its
in-tree numba cache), the venv, $HOME, /etc/sapcope and every path of the
unit that ``ProtectSystem=strict`` leaves read-only are read-only bind mounts,
and then the whole root file system is remounted read-only: only what the unit
makes writable (``CacheDirectory=`` and friends, ``ReadWritePaths=``) stays
writable (stricter than systemd, which would add a private writable /tmp).
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from sapcope.launcher import free_port
from tests.systemd_rules import (
    expand_exec,
    parse_environment_file,
    parse_environment_setting,
    parse_unit,
    split_words,
)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNIT_DIR = DEPLOY / "systemd"
VENV_SAPCOPE = Path(sys.executable).with_name("sapcope")
START_TIMEOUT_S = 120.0  # kernels load from the cache; the machine is shared


# -- the rules themselves, against the manual pages' own examples ----------------------


def test_exec_expansion_follows_systemd_service_5_examples():
    # systemd.service(5), "Command lines":
    #   Environment="ONE=one" 'TWO=two two'
    #   ExecStart=echo $ONE $TWO ${TWO}
    # "This will execute /bin/echo with four arguments: "one", "two", "two", and "two two"."
    env = parse_environment_setting("\"ONE=one\" 'TWO=two two'")
    assert env == {"ONE": "one", "TWO": "two two"}
    assert expand_exec("echo $ONE $TWO ${TWO}", env, unit_name="x.service") == ["echo", "one", "two", "two", "two two"]
    # ... ONE='one', TWO='two two' too, THREE= (the values as systemd stores them):
    #   ExecStart=/bin/echo ${ONE} ${TWO} ${THREE}  ->  "'one'", "'two two' too", ""
    #   ExecStart=/bin/echo $ONE $TWO $THREE        ->  "one", "two two", "too"
    env = {"ONE": "'one'", "TWO": "'two two' too", "THREE": ""}
    assert expand_exec("/bin/echo ${ONE} ${TWO} ${THREE}", env, unit_name="x.service") == [
        "/bin/echo", "'one'", "'two two' too", ""]
    assert expand_exec("/bin/echo $ONE $TWO $THREE", env, unit_name="x.service") == [
        "/bin/echo", "one", "two two", "too"]
    # "$$" is a literal "$"; an unset $VAR gives no word, an unset ${VAR} an empty one
    assert expand_exec("/bin/echo $$HOME $NOPE ${NOPE} a${ONE}b", env, unit_name="x.service") == [
        "/bin/echo", "$HOME", "", "a'one'b"]
    # specifiers are resolved before the line is split
    assert expand_exec("/bin/sapcope edge --node %i 100%%", {}, unit_name="sapcope-edge@isn1.service",
                       instance="isn1") == ["/bin/sapcope", "edge", "--node", "isn1", "100%"]


def test_the_old_quoting_is_what_issue_13_saw():
    """The variable of the first deployment: its quotes vanish under systemd's rules."""
    env = parse_environment_file(
        "SAPCOPE_ARGS='--set zenoh.connect=[\"tcp/router.ward1.example:7447\"]'\n")
    argv = expand_exec("/s central $SAPCOPE_ARGS", env, unit_name="sapcope-central.service")
    assert argv == ["/s", "central", "--set", "zenoh.connect=[tcp/router.ward1.example:7447]"]


def test_environment_file_follows_systemd_exec_5():
    text = (
        "# comment\n"
        "; comment too\n"
        "no equals sign: ignored\n"
        "PLAIN=  interior   whitespace kept  \n"
        "LATE_QUOTES=a'b c'\"d\"\n"
        "SINGLE='verbatim \\n $x \"q\"'\n"
        "DOUBLE=\"esc \\\" \\\\ \\$ \\` \\n\"\n"
        "CONT=one\\\n"
        "two\n"
        "BACKSLASH=a\\\\b\\c\n"
        "MULTI='line1\n"
        "line2'\n"
        "JSON=[\"tls/router:7447\"]\n"
        "  INDENTED = spaced\n"
    )
    env = parse_environment_file(text)
    assert env == {
        "PLAIN": "interior   whitespace kept",
        "LATE_QUOTES": "a'b c'\"d\"",
        "SINGLE": 'verbatim \\n $x "q"',
        "DOUBLE": 'esc " \\ $ ` \\n',
        "CONT": "onetwo",
        "BACKSLASH": "a\\bc",
        "MULTI": "line1\nline2",
        "JSON": '["tls/router:7447"]',
        "INDENTED": "spaced",
    }


def test_word_splitting_removes_quotes_anywhere():
    assert split_words("a 'b c' d\"e f\"g") == ["a", "b c", "de fg"]
    assert split_words(r"x\ y 'q\'s'") == ["x y", "q's"]
    assert split_words("'\\n'", c_escapes=True) == ["\n"]


# -- the units -----------------------------------------------------------------------

UNITS = sorted(UNIT_DIR.glob("*.service"))


def unit_cases() -> list[tuple[str, str | None]]:
    cases = []
    for unit in UNITS:
        if unit.name.endswith("@.service"):
            cases += [(unit.name, "isn1"), (unit.name, "isn2")]
        else:
            cases.append((unit.name, None))
    return cases


def instance_name(unit: str, instance: str | None) -> str:
    return unit.replace("@.service", f"@{instance}.service") if instance else unit


def _writable_dirs(service: dict[str, list[str]]) -> list[str]:
    """Paths the unit makes writable under ProtectSystem=strict."""
    bases = {"CacheDirectory": "/var/cache", "StateDirectory": "/var/lib", "LogsDirectory": "/var/log",
             "RuntimeDirectory": "/run"}
    out = []
    for key, base in bases.items():
        for value in service.get(key, []):
            out += [f"{base}/{name}" for name in value.split()]
    for value in service.get("ReadWritePaths", []):
        out += [p.lstrip("-") for p in value.split()]
    return out


class Site:
    """A temporary root standing for the hosts' file systems, and a loopback port for the router."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.port = free_port()
        etc = root / "etc" / "sapcope"
        (etc / "zenoh").mkdir(parents=True)
        (etc / "tls").mkdir()
        shutil.copy(DEPLOY / "site.toml", etc / "site.toml")
        for conf in DEPLOY.joinpath("zenoh").rglob("*.json5"):
            text = conf.read_text().replace("/etc/sapcope/", f"{etc}/")
            (etc / "zenoh" / conf.name).write_text(text)
        certs = root / "certs"
        subprocess.run(["sh", str(DEPLOY / "zenoh" / "tls" / "make-certs.sh"), str(certs), "localhost"],
                       check=True, capture_output=True, timeout=120)
        for pem in certs.rglob("*.pem"):  # flat or one directory per host: by file name
            if not (etc / "tls" / pem.name).exists():
                shutil.copy(pem, etc / "tls" / pem.name)
        # the command-signing pair the central and bridge env files name (/etc/sapcope/keys/)
        subprocess.run([sys.executable, "-m", "schemas.signing", "keygen", str(etc / "keys")],
                       check=True, capture_output=True, timeout=60)
        self.board = None
        self.seeded: dict[Path, set[str]] = {}  # NUMBA_CACHE_DIR -> the kernels install put there

    def host_path(self, value: str) -> str:
        """A value of the unit's environment with the hosts' paths and addresses mapped here."""
        for prefix in ("/etc/sapcope/", "/var/cache/", "/var/lib/", "/var/log/", "/opt/sapcope/"):
            value = value.replace(prefix, f"{self.root}{prefix}")
        return (value.replace("router.ward1.example:7447", f"localhost:{self.port}")
                .replace("0.0.0.0:7447", f"127.0.0.1:{self.port}"))

    def serial_port(self) -> str:
        if self.board is None:
            from sim.board_sim import open_board
            from schemas.config.site import load_site
            from sim.bed_plant import BedPlant

            self.board = open_board(BedPlant(load_site(DEPLOY / "site.toml").robot, seed=0, pose=[1.5, 0.0, 0.0]))
        return self.board[1]

    def close(self) -> None:
        if self.board is not None:
            board, _, master, slave = self.board
            board.stop_event.set()
            board.join(2)
            for fd in (master, slave):
                try:
                    os.close(fd)
                except OSError:
                    pass


def seed_numba_cache(cache_dir: Path) -> set[str]:
    """Fill a NUMBA_CACHE_DIR with the kernels this checkout compiled in-tree
    (`sapcope.warmup`), where numba's user-provided locator looks for them
    (``<dir>/<parent>_<sha1(source dir)>/``): what the install step does by
    running the warm-up with NUMBA_CACHE_DIR set, without compiling again.
    Returns the cache files, relative to ``cache_dir``."""
    seeded = set()
    for pycache in ROOT.rglob("__pycache__"):
        files = [f for f in pycache.iterdir() if f.suffix in (".nbi", ".nbc")]
        if not files or ".venv" in pycache.parts:
            continue
        source_dir = str(pycache.parent.resolve())
        sub = cache_dir / f"{Path(source_dir).name}_{hashlib.sha1(source_dir.encode()).hexdigest()}"
        sub.mkdir(parents=True, exist_ok=True)
        for f in files:
            shutil.copy2(f, sub / f.name)
            seeded.add(f"{sub.name}/{f.name}")
    return seeded


class Notifications:
    """An abstract unix datagram socket standing for systemd's $NOTIFY_SOCKET."""

    def __init__(self) -> None:
        self.address = f"@sapcope-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.address[1:])
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def poll(self) -> None:
        try:
            while True:
                data = self.sock.recv(4096)
                fields = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
                self.messages.append((time.monotonic(), fields))
        except (TimeoutError, BlockingIOError, socket.timeout):
            pass

    def up_status(self) -> str | None:
        """The STATUS sent with READY=1 once the process is up (not while waiting for its router)."""
        for _, fields in self.messages:
            if fields.get("READY") == "1" and fields.get("STATUS") and not fields["STATUS"].startswith("waiting"):
                return fields["STATUS"]
        return None

    def watchdog_pings(self) -> int:
        return sum(fields.get("WATCHDOG") == "1" for _, fields in self.messages)

    def close(self) -> None:
        self.sock.close()


def systemd_command(site: Site, unit: str, instance: str | None, *, read_only: bool) -> tuple[list[str], dict[str, str], float]:
    """(argv, environment, watchdog s) of a unit as systemd would start it on the mapped host."""
    service = parse_unit((UNIT_DIR / unit).read_text())["Service"]
    name = instance_name(unit, instance)
    env: dict[str, str] = {}
    for setting in service.get("Environment", []):
        env.update(parse_environment_setting(setting))
    for setting in service.get("EnvironmentFile", []):
        path = setting.lstrip("-").replace("%i", instance or "")
        example = DEPLOY / "env" / Path(path).name
        assert example.exists(), f"{name}: EnvironmentFile={path} has no example deploy/env/{example.name}"
        env.update(parse_environment_file(example.read_text()))
    env = {k: site.host_path(v) for k, v in env.items()}  # (the mapping touches no quote or blank)
    (exec_start,) = service["ExecStart"]
    argv = expand_exec(exec_start, env, unit_name=name, instance=instance)
    assert argv[0] == "/opt/sapcope/venv/bin/sapcope", f"{name}: ExecStart runs {argv[0]}"
    argv[0] = str(VENV_SAPCOPE)
    if env.get("SAPCOPE_SET_BRIDGE__DRIVER") == "serial":
        env["SAPCOPE_SET_BRIDGE__SERIAL_PORT"] = site.serial_port()
    writable = [site.host_path(p) for p in _writable_dirs(service)]
    cache = env.get("NUMBA_CACHE_DIR")
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
        site.seeded[Path(cache)] = seed_numba_cache(Path(cache))
    for d in writable:
        Path(d).mkdir(parents=True, exist_ok=True)
    watchdog_s = float(service["WatchdogSec"][0]) if "WatchdogSec" in service else 0.0
    process_env = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "PYTHONPATH": str(ROOT),  # this checkout's code (the venv holds the dependencies)
        **env,
    }
    if watchdog_s:
        process_env["WATCHDOG_USEC"] = str(int(watchdog_s * 1e6))
    if read_only:
        protected = [str(ROOT), str(Path(sys.prefix)), process_env["HOME"], str(site.root / "etc" / "sapcope")]
        for value in env.values():  # the unit's own paths outside what it makes writable: ProtectSystem=strict
            if value.startswith(str(site.root)) and not any(value.startswith(w) for w in writable):
                top = Path(value)
                while not top.exists():
                    top = top.parent
                protected.append(str(top))
        q = shlex.quote
        mounts = [f"mount --bind {q(p)} {q(p)} && mount -o remount,bind,ro {q(p)}" for p in dict.fromkeys(protected)]
        # ProtectSystem=strict: then the whole root file system read-only, but for
        # what the unit makes writable (bound onto itself first, so it keeps rw)
        mounts += [f"mount --bind {q(w)} {q(w)}" for w in writable]
        mounts.append("mount -o remount,bind,ro /")
        argv = ["unshare", "-m", "--", "sh", "-c", f"set -e; {'; '.join(mounts)}; exec \"$@\"", "sh", *argv]
    return argv, process_env, watchdog_s


def start(site: Site, unit: str, instance: str | None, *, read_only: bool, logs: Path):
    argv, env, watchdog_s = systemd_command(site, unit, instance, read_only=read_only)
    notify = Notifications()
    env["NOTIFY_SOCKET"] = notify.address
    log = open(logs / f"{instance_name(unit, instance)}.log", "w")
    proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, cwd="/")
    return proc, notify, watchdog_s, log


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def run_every_unit(tmp_path: Path, *, read_only: bool) -> dict[str, str]:
    """Start the router unit, then every other unit against it; each must come up and feed its watchdog."""
    site = Site(tmp_path / "host")
    logs = tmp_path / "logs"
    logs.mkdir()
    started = []
    statuses: dict[str, str] = {}
    try:
        cases = sorted(unit_cases(), key=lambda c: c[0] != "sapcope-router.service")
        for unit, instance in cases:
            started.append((instance_name(unit, instance), *start(site, unit, instance, read_only=read_only, logs=logs)))
        deadline = time.monotonic() + START_TIMEOUT_S
        pending = {name for name, *_ in started}
        while pending and time.monotonic() < deadline:
            for name, proc, notify, watchdog_s, _ in started:
                notify.poll()
                if name in pending and notify.up_status() and (not watchdog_s or notify.watchdog_pings() >= 1):
                    statuses[name] = notify.up_status()
                    pending.discard(name)
                if proc.poll() is not None:
                    text = (logs / f"{name}.log").read_text()
                    pytest.fail(f"{name} exited with {proc.returncode} before it was up:\n{text[-3000:]}")
            time.sleep(0.2)
        assert not pending, "not up after %.0f s: %s\n%s" % (START_TIMEOUT_S, sorted(pending), "\n".join(
            f"--- {n}\n{(logs / f'{n}.log').read_text()[-2000:]}" for n in sorted(pending)))
        for name, proc, notify, watchdog_s, _ in started:  # the watchdog keeps being fed
            t0 = time.monotonic()
            pings = notify.watchdog_pings()
            while watchdog_s and notify.watchdog_pings() == pings and time.monotonic() - t0 < watchdog_s:
                notify.poll()
                time.sleep(0.1)
            assert not watchdog_s or notify.watchdog_pings() > pings, f"{name} stopped feeding its watchdog"
        for cache, seeded in site.seeded.items():  # the install's kernels were enough: nothing compiled at start
            now = {str(f.relative_to(cache)) for f in cache.rglob("*") if f.suffix in (".nbi", ".nbc")}
            assert now == seeded, f"kernels compiled at start into {cache}: {sorted(now - seeded)}"
    finally:
        codes = {}
        for name, proc, notify, _, log in reversed(started):
            codes[name] = stop(proc)
            notify.poll()
            notify.close()
            log.close()
        site.close()
    print({name: (statuses.get(name), codes[name]) for name, *_ in started})
    for name, code in codes.items():  # SIGTERM is a clean stop
        assert code == 0, f"{name} exited {code} on SIGTERM:\n{(logs / f'{name}.log').read_text()[-2000:]}"
    return statuses


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed (make-certs.sh)")
def test_every_unit_starts_as_systemd_expands_it(tmp_path):
    statuses = run_every_unit(tmp_path, read_only=False)
    assert set(statuses) == {instance_name(u, i) for u, i in unit_cases()}


@pytest.mark.skipif(shutil.which("openssl") is None or shutil.which("unshare") is None or os.geteuid() != 0,
                    reason="needs openssl, unshare and root (private mount namespace)")
def test_every_unit_starts_with_code_cache_and_home_read_only(tmp_path):
    statuses = run_every_unit(tmp_path, read_only=True)
    assert set(statuses) == {instance_name(u, i) for u, i in unit_cases()}


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("unit", [u.name for u in UNITS])
def test_unit_exposure_at_most_3(unit, tmp_path):
    target = tmp_path / unit
    target.write_text((UNIT_DIR / unit).read_text())
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(target)],
                         capture_output=True, text=True, timeout=60)
    line = next(l for l in out.stdout.splitlines() if "Overall exposure level" in l)
    exposure = float(line.split(":")[1].split()[0])
    print(f"{unit}: exposure {exposure}")
    assert exposure <= 3.0, out.stdout


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed (make-certs.sh)")
def test_a_unit_without_its_router_is_started_waiting_and_fed(tmp_path):
    """Type=notify while no router answers: READY with a "waiting" STATUS, the
    watchdog fed from the wait (systemd would otherwise kill it at WatchdogSec=),
    and SIGTERM ends the wait with exit 0."""
    site = Site(tmp_path / "host")
    logs = tmp_path / "logs"
    logs.mkdir()
    proc, notify, watchdog_s, log = start(site, "sapcope-bridge.service", None, read_only=False, logs=logs)
    try:
        deadline = time.monotonic() + 60 + watchdog_s
        while time.monotonic() < deadline and not (notify.watchdog_pings() >= 1 and any(
                f.get("READY") == "1" for _, f in notify.messages)):
            assert proc.poll() is None, (logs / "sapcope-bridge.service.log").read_text()
            notify.poll()
            time.sleep(0.2)
        statuses = [f["STATUS"] for _, f in notify.messages if "STATUS" in f]
        print(f"while waiting: {len(notify.messages)} notifications, statuses {statuses}")
        assert any(f.get("READY") == "1" for _, f in notify.messages)
        assert statuses and statuses[0].startswith("waiting for the zenoh router at tls/localhost:")
        assert notify.watchdog_pings() >= 1
        assert notify.up_status() is None  # never "up": there is no router
    finally:
        code = stop(proc)
        notify.close()
        log.close()
        site.close()
    assert code == 0, (logs / "sapcope-bridge.service.log").read_text()
