"""Least privilege on the bus, checked against the deployed router configs.

A router runs on loopback with deploy/zenoh/tls/router-tls-acl.json5 (mutual TLS, the
default) or deploy/zenoh/acl/router-acl.json5 (user/password), certificates from
make-certs.sh, one real Zenoh session per role with its deployed client config. A
"monitor" session (read rights on every key, none to publish) listens; for every denied
publication the legitimate owner of the key publishes right after, so the test sees the
allowed message arrive and the denied one not (it fails if the ACL lets it through, and
fails if the allowed path is broken).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import stat
import subprocess
import threading
import time
from pathlib import Path

import pytest

import zenoh

from schemas import keys
from sapcope.launcher import free_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
ROLES = ("cl", "isn1", "isn2", "bridge", "sim", "monitor")
SITE = "sapcope/ward1"
# the key each role owns, for the "allowed publisher" half of every denial test; built
# with schemas.keys and the process/source names the processes use, so a change of the key
# layout that the ACL does not follow fails here
OWNER = {
    keys.detections("ward1", "isn1"): "isn1",
    keys.detections("ward1", "isn2"): "isn2",
    keys.health("ward1", "edge", "isn1"): "isn1",
    keys.health("ward1", "edge", "isn2"): "isn2",
    keys.tracks("ward1"): "cl",
    keys.command("ward1", "bed1"): "cl",
    keys.health("ward1", "central", "cl"): "cl",
    keys.robot_state("ward1", "bed1"): "bridge",
    keys.health("ward1", "bridge", "bed1"): "bridge",
    keys.truth("ward1"): "sim",
    keys.health("ward1", "sim", "world"): "sim",
}
assert all(k.startswith(SITE + "/") for k in OWNER)
DENIED = [
    ("isn1", f"{SITE}/isn/isn2/detections"),
    ("isn1", f"{SITE}/health/edge/isn2"),
    ("isn1", f"{SITE}/robot/bed1/cmd"),
    ("isn1", f"{SITE}/robot/bed1/state"),
    ("isn1", f"{SITE}/cl/tracks"),
    ("isn1", f"{SITE}/sim/truth"),
    ("isn2", f"{SITE}/isn/isn1/detections"),
    ("cl", f"{SITE}/robot/bed1/state"),
    ("cl", f"{SITE}/isn/isn1/detections"),
    ("cl", f"{SITE}/sim/truth"),
    ("bridge", f"{SITE}/robot/bed1/cmd"),
    ("bridge", f"{SITE}/cl/tracks"),
    ("sim", f"{SITE}/robot/bed1/state"),
    ("sim", f"{SITE}/robot/bed1/cmd"),
    ("monitor", f"{SITE}/robot/bed1/cmd"),
    ("monitor", f"{SITE}/robot/bed1/state"),
    ("monitor", f"{SITE}/isn/isn1/detections"),
]
# wildcard puts reach every subscriber whose key intersects: the ACL must not admit them
WILDCARD_DENIED = [
    ("isn1", f"{SITE}/isn/**"),
    ("isn1", f"{SITE}/robot/*/cmd"),
    ("isn1", f"{SITE}/isn/*/detections"),
]
ALIVE = {"cl": ("central", "cl"), "isn1": ("edge", "isn1"), "isn2": ("edge", "isn2"), "bridge": ("bridge", "bed1"),
         "sim": ("sim", "world")}


# --------------------------------------------------------------------------- setup

@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pki")
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(root / "site")], check=True, capture_output=True)
    # an identity from the site CA whose common name is no role, and a foreign CA's "cl"
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), "--issue", str(root / "site"), "intruder"],
                   check=True, capture_output=True)
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(root / "foreign")], check=True, capture_output=True)
    return root


def _rewrite(src: Path, dst: Path, replacements: dict[str, str]) -> Path:
    text = src.read_text()
    for old, new in replacements.items():
        assert old in text, f"{old!r} not in {src}"
        text = text.replace(old, new)
    dst.write_text(text)
    return dst


class Variant:
    """One deployed router config on a free loopback port, and its clients' configs."""

    def __init__(self, name: str, tmp: Path, pki: Path) -> None:
        self.name, self.tmp, self.pki = name, tmp, pki
        self.port = free_port()
        if name == "tls":
            self.router = _rewrite(DEPLOY / "tls" / "router-tls-acl.json5", tmp / "router.json5", {
                "/etc/sapcope/tls/ca.pem": str(pki / "site" / "router" / "ca.pem"),
                "/etc/sapcope/tls/router-key.pem": str(pki / "site" / "router" / "router-key.pem"),
                "/etc/sapcope/tls/router.pem": str(pki / "site" / "router" / "router.pem"),
                "tls/0.0.0.0:7447": f"tls/127.0.0.1:{self.port}",
            })
        else:
            creds = tmp / "credentials.txt"
            creds.write_text("".join(f"{r}:pw-{r}-{os.getpid()}\n" for r in ROLES))
            self.router = _rewrite(DEPLOY / "acl" / "router-acl.json5", tmp / "router.json5", {
                "/etc/sapcope/zenoh/credentials.txt": str(creds),
                "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{self.port}",
            })

    def client_config(self, role: str, *, cert_dir: Path | None = None, password: str | None = None,
                      fail_fast: bool = False) -> Path:
        """The deployed client config of `role`, pointed at this router (and at other
        certificates or another password when asked: the impostor cases)."""
        dst = self.tmp / f"client-{role}-{next(_ids)}.json5"
        if self.name == "tls":
            d = cert_dir or self.pki / "site" / role
            name = d.name
            path = _rewrite(DEPLOY / "tls" / f"client-tls-{role}.json5", dst, {
                "/etc/sapcope/tls/ca.pem": str(d / "ca.pem"),
                f"/etc/sapcope/tls/{role}-key.pem": str(d / f"{name}-key.pem"),
                f"/etc/sapcope/tls/{role}.pem": str(d / f"{name}.pem"),
                "tls/localhost:7447": f"tls/localhost:{self.port}",
            })
        else:
            path = _rewrite(DEPLOY / "acl" / f"client-{role}.json5", dst, {
                f"CHANGE-ME-{role}": password or f"pw-{role}-{os.getpid()}",
                "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{self.port}",
            })
        return _fail_fast(path) if fail_fast else path


_ids = itertools.count()


def _fail_fast(path: Path) -> Path:
    """Give up after 1 s and raise instead of retrying forever (to see a refusal)."""
    text = path.read_text()
    text = text.replace("timeout_ms: { client: 0, peer: 0 }", "timeout_ms: { client: 1000, peer: 1000 }")
    text = text.replace("exit_on_failure: { client: false, peer: false }", "exit_on_failure: { client: true, peer: true }")
    path.write_text(text)
    return path


class Listener:
    """The monitor's session: records every sample and liveliness change under sapcope/**."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.alive: list[tuple[str, bool]] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber("sapcope/**", self._on_sample),
            session.liveliness().declare_subscriber("sapcope/*/alive/**", self._on_alive, history=True),
        ]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.alive.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def payloads(self) -> set[bytes]:
        with self._lock:
            return {p for _, p in self.samples}

    def wait_for(self, payload: bytes, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if payload in self.payloads():
                return True
            time.sleep(0.02)
        return False


class Site:
    def __init__(self, variant: Variant) -> None:
        self.variant = variant
        self.router = zenoh.open(zenoh.Config.from_file(str(variant.router)))
        self.sessions = {r: zenoh.open(zenoh.Config.from_file(str(variant.client_config(r)))) for r in ROLES}
        # the listener has a session of its own (the monitor's identity): a session's own
        # puts and tokens reach its own subscribers locally, without the router
        self.listen_session = zenoh.open(zenoh.Config.from_file(str(variant.client_config("monitor"))))
        self.listener = Listener(self.listen_session)
        self._wait_connected()
        # long-lived declared publishers, as the processes use them (a zenoh 1.x publisher
        # drops what it believes nobody subscribes to: the ACL must let it learn of them)
        self._publishers: dict[tuple[int, str], tuple[zenoh.Session, zenoh.Publisher]] = {}
        for key, role in OWNER.items():
            self.publisher(self.sessions[role], key)
        for role, key in DENIED:
            self.publisher(self.sessions[role], key)
        time.sleep(0.5)

    def publisher(self, session: zenoh.Session, key: str) -> zenoh.Publisher:
        # the entry keeps its session: a test's own session, closed and freed, could otherwise
        # hand its id() to a later test's session, which would get the closed one's publisher
        entry = self._publishers.get((id(session), key))
        if entry is None or entry[0] is not session:
            entry = self._publishers[(id(session), key)] = (session, session.declare_publisher(key))
        return entry[1]

    def put(self, role: str, key: str, payload: bytes) -> None:
        self.publisher(self.sessions[role], key).put(payload)

    def _wait_connected(self) -> None:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if all(len(list(s.info.routers_zid())) == 1 for s in (*self.sessions.values(), self.listen_session)):
                time.sleep(0.3)  # declarations propagate
                return
            time.sleep(0.05)
        raise AssertionError(f"{self.variant.name}: not every role connected")

    def close(self) -> None:
        for s in (*self.sessions.values(), self.listen_session):
            s.close()
        self.router.close()


@pytest.fixture(scope="module", params=["tls", "usrpwd"])
def site(request, pki, tmp_path_factory):
    s = Site(Variant(request.param, tmp_path_factory.mktemp(request.param), pki))
    yield s
    s.close()


_marks = itertools.count()


def _mark(what: str) -> bytes:
    return f"{what}#{next(_marks)}".encode()


def _denied_then_allowed(site: Site, publisher: zenoh.Session, key: str, put_key: str | None = None) -> None:
    """`publisher` puts on put_key (default key), then the key's owner on key: the monitor
    must receive the owner's message and never the first."""
    bad, bad_declared, good = _mark(f"forged:{put_key or key}"), _mark(f"forged-pub:{put_key or key}"), _mark(f"owner:{key}")
    publisher.put(put_key or key, bad)  # a plain session put, and one from a declared publisher
    site.publisher(publisher, put_key or key).put(bad_declared)
    time.sleep(0.05)
    site.put(OWNER[key], key, good)
    assert site.listener.wait_for(good), f"{site.variant.name}: the owner's put on {key} did not arrive"
    time.sleep(0.2)  # room for the forged ones to (wrongly) arrive late
    delivered = {bad, bad_declared} & site.listener.payloads()
    assert not delivered, f"{site.variant.name}: {delivered} delivered"


# --------------------------------------------------------------------------- tests

@pytest.mark.parametrize("key", sorted(OWNER))
def test_each_role_publishes_its_own_keys(site, key):
    payload = _mark(f"own:{key}")
    site.put(OWNER[key], key, payload)
    assert site.listener.wait_for(payload), f"{site.variant.name}: {OWNER[key]}'s put on {key} did not arrive"


@pytest.mark.parametrize(("role", "key"), DENIED, ids=[f"{r}->{k.removeprefix(SITE + '/')}" for r, k in DENIED])
def test_role_can_not_publish_outside_its_keys(site, role, key):
    _denied_then_allowed(site, site.sessions[role], key)


@pytest.mark.parametrize(("role", "pattern"), WILDCARD_DENIED, ids=[p.removeprefix(SITE + "/") for _, p in WILDCARD_DENIED])
def test_wildcard_puts_are_denied(site, role, pattern):
    target = {"isn/**": f"{SITE}/isn/isn2/detections", "robot/*/cmd": f"{SITE}/robot/bed1/cmd",
              "isn/*/detections": f"{SITE}/isn/isn2/detections"}[pattern.removeprefix(SITE + "/")]
    _denied_then_allowed(site, site.sessions[role], target, put_key=pattern)


def test_role_can_not_delete_or_query(site):
    """No role may delete (a delete reaches subscribers as a sample), ask queries or answer them."""
    key = f"{SITE}/robot/bed1/state"
    before = len(site.listener.samples)
    site.sessions["bridge"].delete(key)  # even on its own key
    good = _mark("owner:state")
    site.put("bridge", key, good)
    assert site.listener.wait_for(good)
    time.sleep(0.2)
    kinds = [k for k, _ in site.listener.samples[before:] if k == key]
    assert len(kinds) == 1, f"{site.variant.name}: a delete on {key} got through"
    # a queryable in the router's own session (no ACL between it and the router): a role's
    # query must not reach it; a role's queryable must not be reached by the router's query
    asked: list[str] = []
    queryable = site.router.declare_queryable(f"{SITE}/**", lambda q: (asked.append(str(q.key_expr)),
                                                                       q.reply(q.key_expr, b"answer")))
    answered: list[str] = []
    role_queryable = site.sessions["isn1"].declare_queryable(
        f"{SITE}/isn/isn1/detections", lambda q: (answered.append(str(q.key_expr)), q.reply(q.key_expr, b"x")))
    time.sleep(0.3)
    try:
        replies = [r for r in site.sessions["cl"].get(f"{SITE}/robot/bed1/state", timeout=1.0) if r.ok]
        assert replies == [] and asked == [], f"{site.variant.name}: a query got through: {asked}"
        replies = [r for r in site.router.get(f"{SITE}/isn/isn1/detections", timeout=1.0)
                   if r.ok and r.ok.payload.to_bytes() == b"x"]
        assert replies == [] and answered == [], f"{site.variant.name}: isn1's queryable answered"
        # the router's own query reaches its own queryable: the probe itself works
        assert [r for r in site.router.get(f"{SITE}/robot/bed1/state", timeout=1.0) if r.ok]
    finally:
        queryable.undeclare()
        role_queryable.undeclare()


def test_liveliness_tokens_only_under_own_name(site):
    """The bridge tells the central layer by its liveliness token: isn1 must not be able to
    declare `alive/central/cl` (nor anybody a token outside their own name)."""
    expected = {keys.alive("ward1", *name) for name in ALIVE.values()}
    forged = {f"{SITE}/alive/central/cl-forged", f"{SITE}/alive/bridge/bed2"}
    tokens = [site.sessions[role].liveliness().declare_token(keys.alive("ward1", *name)) for role, name in ALIVE.items()]
    tokens += [site.sessions["isn1"].liveliness().declare_token(k) for k in sorted(forged)]
    tokens.append(site.sessions["monitor"].liveliness().declare_token(f"{SITE}/alive/monitor/x"))
    forged.add(f"{SITE}/alive/monitor/x")
    try:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not expected <= {k for k, up in site.listener.alive if up}:
            time.sleep(0.05)
        time.sleep(0.3)
        seen = {k for k, up in site.listener.alive if up}
        assert expected <= seen, f"{site.variant.name}: tokens missing: {expected - seen}"
        assert not (forged & seen), f"{site.variant.name}: forged tokens seen: {forged & seen}"
        # a watcher arriving later asks for the current tokens (a liveliness query): same answer
        replies = {str(r.ok.key_expr) for r in site.sessions["bridge"].liveliness().get(f"{SITE}/alive/**", timeout=2) if r.ok}
        assert expected <= replies and not (forged & replies), replies
    finally:
        for t in tokens:
            t.undeclare()


def test_roles_receive_what_they_consume(site):
    """The real consumers (not only the monitor) get their inputs: detections at the
    central layer, commands and tracks (its separation monitor) at the bridge, robot state at
    the central layer and the world, truth at the edge nodes (simulated sources)."""
    flows = [("isn1", f"{SITE}/isn/isn1/detections", "cl"), ("isn2", f"{SITE}/isn/isn2/detections", "cl"),
             ("cl", f"{SITE}/robot/bed1/cmd", "bridge"), ("cl", f"{SITE}/cl/tracks", "bridge"),
             ("bridge", f"{SITE}/robot/bed1/state", "cl"),
             ("bridge", f"{SITE}/robot/bed1/state", "sim"), ("sim", f"{SITE}/sim/truth", "isn1")]
    got: dict[tuple[str, str], list[bytes]] = {}
    subs = []
    for _, key, consumer in flows:
        if (consumer, key) not in got:
            got[(consumer, key)] = []
            subs.append(site.sessions[consumer].declare_subscriber(
                key, lambda s, c=consumer, k=key: got[(c, k)].append(s.payload.to_bytes())))
    time.sleep(0.3)
    try:
        for producer, key, _ in flows:
            site.put(producer, key, f"{producer}:{key}".encode())
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not all(got.values()):
            time.sleep(0.05)
        assert all(got.values()), {k: v for k, v in got.items() if not v}
        # and they do not read what is none of their business
        for role, key in (("isn1", f"{SITE}/robot/bed1/cmd"), ("bridge", f"{SITE}/isn/isn1/detections"),
                          ("sim", f"{SITE}/robot/bed1/cmd")):
            seen: list[bytes] = []
            subs.append(site.sessions[role].declare_subscriber(key, lambda s, seen=seen: seen.append(b"x")))
            time.sleep(0.2)
            site.put(OWNER[key], key, b"private")
            assert site.listener.wait_for(b"private")
            time.sleep(0.2)
            assert seen == [], f"{site.variant.name}: {role} read {key}"
            site.listener.samples.clear()
    finally:
        for s in subs:
            s.undeclare()


def _anonymous_config(variant: Variant, *, fail_fast: bool) -> Path:
    """The plain deployed client (no certificate, no credentials) aimed at the router.
    Without fail_fast it is made a peer: a zenoh 1.x client that can not connect does not
    open at all, a peer opens alone and keeps retrying the router in the background."""
    proto = "tls" if variant.name == "tls" else "tcp"
    path = _rewrite(DEPLOY / "client.json5", variant.tmp / f"anon-{next(_ids)}.json5",
                    {"tcp/127.0.0.1:7447": f"{proto}/localhost:{variant.port}"} if proto == "tls" else
                    {"tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{variant.port}"})
    if proto == "tls":  # a TLS client that trusts the site CA but shows no certificate of its own
        text = path.read_text().replace(
            "transport: { shared_memory: { enabled: false } },",
            'transport: { shared_memory: { enabled: false }, link: { tls: { root_ca_certificate: "'
            + str(variant.pki / "site" / "ca" / "ca.pem") + '" } } },')
        path.write_text(text)
    if not fail_fast:
        path.write_text(path.read_text().replace('mode: "client"', 'mode: "peer"'))
    return _fail_fast(path) if fail_fast else path


def test_unauthenticated_client_is_refused(site):
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_file(str(_anonymous_config(site.variant, fail_fast=True))))
    if site.variant.name == "usrpwd":
        with pytest.raises(zenoh.ZError):  # a known user with a wrong password
            zenoh.open(zenoh.Config.from_file(str(site.variant.client_config("cl", password="guess", fail_fast=True))))
    else:
        with pytest.raises(zenoh.ZError):  # a certificate named "cl" from another CA
            zenoh.open(zenoh.Config.from_file(str(
                site.variant.client_config("cl", cert_dir=site.variant.pki / "foreign" / "cl", fail_fast=True))))
        with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
            cfg = DEPLOY / "client.json5"
            zenoh.open(zenoh.Config.from_file(str(_fail_fast(_rewrite(
                cfg, site.variant.tmp / f"plain-{next(_ids)}.json5", {"tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{site.variant.port}"})))))


def test_unauthenticated_client_publishes_nothing(site):
    """A session that keeps trying without credentials: every put it makes, on every key,
    is lost; the owners' puts arrive."""
    with zenoh.open(zenoh.Config.from_file(str(_anonymous_config(site.variant, fail_fast=False)))) as anon:
        time.sleep(1.0)
        assert list(anon.info.routers_zid()) == []
        for key in (f"{SITE}/robot/bed1/cmd", f"{SITE}/robot/bed1/state", f"{SITE}/isn/isn1/detections"):
            _denied_then_allowed(site, anon, key)


def test_site_certificate_with_unknown_name_publishes_nothing(site):
    """A certificate the site CA signed for a name that is no role connects but, with
    default_permission deny, may publish nothing (nor declare a token)."""
    if site.variant.name != "tls":
        pytest.skip("certificate identities only")
    intruder_dir = site.variant.pki / "site" / "intruder"
    with zenoh.open(zenoh.Config.from_file(str(site.variant.client_config("isn1", cert_dir=intruder_dir)))) as s:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not list(s.info.routers_zid()):
            time.sleep(0.05)
        assert list(s.info.routers_zid()), "the intruder certificate did not even connect"
        seen_before = len(site.listener.alive)
        token = s.liveliness().declare_token(f"{SITE}/alive/central/cl")
        for key in (f"{SITE}/robot/bed1/cmd", f"{SITE}/robot/bed1/state", f"{SITE}/isn/isn1/detections", f"{SITE}/sim/truth"):
            _denied_then_allowed(site, s, key)
        assert site.listener.alive[seen_before:] == [], "the intruder declared a liveliness token"
        token.undeclare()


# --------------------------------------------------------------------------- files

def test_tls_and_usrpwd_routers_share_rules_and_policies():
    def acl(path: Path) -> dict:
        return json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    tls, usr = acl(DEPLOY / "tls" / "router-tls-acl.json5"), acl(DEPLOY / "acl" / "router-acl.json5")
    assert tls["default_permission"] == usr["default_permission"] == "deny"
    assert tls["enabled"] and usr["enabled"]
    assert tls["rules"] == usr["rules"]
    assert tls["policies"] == usr["policies"]
    assert [(s["id"], s["cert_common_names"]) for s in tls["subjects"]] == [(s["id"], s["usernames"]) for s in usr["subjects"]]
    assert sorted(n for s in tls["subjects"] for n in s["cert_common_names"]) == sorted(ROLES)


def test_every_deployed_config_turns_shared_memory_off():
    for path in sorted(DEPLOY.rglob("*.json5")):
        assert zenoh.Config.from_file(str(path)).get_json("transport/shared_memory/enabled") == "false", path


def test_make_certs_writes_one_directory_per_host(pki):
    site = pki / "site"
    hosts = sorted(p.name for p in site.iterdir() if p.is_dir() and p.name not in ("ca", "intruder"))
    assert hosts == sorted(("router", *ROLES))
    ca_key = (site / "ca" / "ca-key.pem").read_text()
    for host in hosts:
        d = site / host
        assert sorted(p.name for p in d.iterdir()) == sorted(["ca.pem", f"{host}.pem", f"{host}-key.pem", "install.sh"])
        keys = [p for p in d.iterdir() if "PRIVATE KEY" in p.read_text()]
        assert keys == [d / f"{host}-key.pem"], keys
        assert (d / f"{host}-key.pem").read_text() != ca_key
        assert stat.S_IMODE((d / f"{host}-key.pem").stat().st_mode) == 0o600
        subject = subprocess.run(["openssl", "x509", "-in", str(d / f"{host}.pem"), "-noout", "-subject"],
                                 check=True, capture_output=True, text=True).stdout
        assert subject.strip().replace(" ", "").endswith(f"CN={host}"), subject
        subprocess.run(["openssl", "verify", "-CAfile", str(d / "ca.pem"), str(d / f"{host}.pem")],
                       check=True, capture_output=True)
        pub = [subprocess.run(["openssl", *cmd], check=True, capture_output=True, text=True).stdout
               for cmd in (("x509", "-in", str(d / f"{host}.pem"), "-pubkey", "-noout"),
                           ("pkey", "-in", str(d / f"{host}-key.pem"), "-pubout"))]
        assert pub[0] == pub[1], f"{host}: the key does not belong to the certificate"
    assert stat.S_IMODE((site / "ca" / "ca-key.pem").stat().st_mode) == 0o600
    # the CA refuses to be issued twice over the same directory
    again = subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(site)], capture_output=True, text=True)
    assert again.returncode != 0 and "refusing" in again.stderr


def test_make_certs_issue_adds_a_host_with_the_existing_ca(pki, tmp_path):
    script = str(DEPLOY / "tls" / "make-certs.sh")
    site = pki / "site"
    # issued by the fixture with --issue: same CA, its own directory, nothing else touched
    d = site / "intruder"
    assert sorted(p.name for p in d.iterdir()) == ["ca.pem", "install.sh", "intruder-key.pem", "intruder.pem"]
    subprocess.run(["openssl", "verify", "-CAfile", str(site / "ca" / "ca.pem"), str(d / "intruder.pem")],
                   check=True, capture_output=True)
    twice = subprocess.run(["sh", script, "--issue", str(site), "intruder"], capture_output=True, text=True)
    assert twice.returncode != 0 and "exists" in twice.stderr
    no_ca = subprocess.run(["sh", script, "--issue", str(tmp_path / "empty"), "isn3"], capture_output=True, text=True)
    assert no_ca.returncode != 0 and "no CA" in no_ca.stderr
    bad = subprocess.run(["sh", script, "--issue", str(site), "../x"], capture_output=True, text=True)
    assert bad.returncode != 0 and "bad role" in bad.stderr


def test_install_script_installs_only_its_host(pki, tmp_path):
    dest = tmp_path / "etc-sapcope-tls"
    env = {**os.environ, "SAPCOPE_TLS_DIR": str(dest), "SAPCOPE_TLS_OWNER": str(os.getuid()),
           "SAPCOPE_GROUP": str(os.getgid())}
    subprocess.run(["sh", str(pki / "site" / "isn1" / "install.sh")], check=True, capture_output=True, env=env)
    assert sorted(p.name for p in dest.iterdir()) == ["ca.pem", "isn1-key.pem", "isn1.pem"]
    assert stat.S_IMODE(dest.stat().st_mode) == 0o750
    assert stat.S_IMODE((dest / "isn1-key.pem").stat().st_mode) == 0o640
    assert stat.S_IMODE((dest / "isn1.pem").stat().st_mode) == 0o644
    # the paths the deployed client config of that role reads
    conf = zenoh.Config.from_file(str(DEPLOY / "tls" / "client-tls-isn1.json5"))
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert {Path(tls[k]).name for k in ("root_ca_certificate", "connect_private_key", "connect_certificate")} == \
        {p.name for p in dest.iterdir()}
