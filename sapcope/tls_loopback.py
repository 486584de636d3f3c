"""The deployed mutual-TLS zenoh configs, moved onto loopback (tests, benchmarks).

`deploy/zenoh/tls/make-certs.sh` issues a site CA and one directory per host; the
deployed configs read `/etc/sapcope/tls/<role>...` and use port 7447. ``loopback_tls``
issues fresh certificates into ``out_dir`` and writes copies of the router config and
of every client config that read them from there and use ``port``:

    files = loopback_tls(tmp / "tls", port)
    sapcope router --config files["router"] --listen tls/127.0.0.1:<port>
    sapcope central ... --set zenoh.config_file=files["cl"] --set 'zenoh.connect=["tls/localhost:<port>"]'
"""

from __future__ import annotations

import subprocess
from pathlib import Path

TLS_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "tls"


def _rewrite(src: Path, dst: Path, certs: Path, role: str, port: int) -> Path:
    text = src.read_text(encoding="utf-8")
    for old, new in (("/etc/sapcope/tls/", f"{certs / role}/"), ("tls/localhost:7447", f"tls/localhost:{port}"),
                     ("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")):
        text = text.replace(old, new)
    dst.write_text(text, encoding="utf-8")
    return dst


def loopback_tls(out_dir: Path, port: int) -> dict[str, Path]:
    """Certificates in ``out_dir/certs``; config paths by role ("router", "cl", "isn1", ...).

    The router listens on tls/127.0.0.1:<port>; clients connect to tls/localhost:<port>
    (the name the router's certificate carries)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    certs = out_dir / "certs"
    done = subprocess.run(["sh", str(TLS_DIR / "make-certs.sh"), str(certs)], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"make-certs.sh failed: {done.stderr.strip()}")
    files = {"router": _rewrite(TLS_DIR / "router-tls-acl.json5", out_dir / "router.json5", certs, "router", port)}
    for src in sorted(TLS_DIR.glob("client-tls-*.json5")):
        role = src.stem.removeprefix("client-tls-")
        files[role] = _rewrite(src, out_dir / f"client-{role}.json5", certs, role, port)
    return files
