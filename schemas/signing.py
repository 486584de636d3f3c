"""Who published a message: Ed25519 signatures carried in the Zenoh attachment.

A payload field such as ``header.source`` says who a message claims to be
from; any session that can publish on a key can write it. Zenoh 1.x does not
authenticate the publisher either: ``Sample.source_info`` is absent unless the
publisher sets it, and when it does it sets whatever it likes
(``Publisher.put(..., source_info=SourceInfo(any_id, any_sn))``), and
liveliness samples carry no session id. So the origin of a command is proved
by a signature made with a key only the central layer holds:

    signed bytes  m = DOMAIN || key_expr || 0x00 || payload
    attachment    s = Ed25519_sign(private_key, m)          (64 bytes)
    accepted  iff Ed25519_verify(public_key, s, m)

The key expression is signed with the payload, so a command captured on one
robot's key can not be moved to another's. Replays of a signed command are
the command gate's business (sequence number, plan stamp, age, expiry).

Keys are PEM files (PKCS#8 private key, SubjectPublicKeyInfo public key):

    python -m schemas.signing keygen DIR     # DIR/command_signing.pem (0600) + DIR/command_verify.pem

The private key goes to the central layer's host only (``central.command_key``),
the public key to each bridge (``bridge.command_public_key``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

DOMAIN = b"sapcope-signed-v1\x00"
SIGNATURE_BYTES = 64
PRIVATE_NAME = "command_signing.pem"
PUBLIC_NAME = "command_verify.pem"

# Reject reasons (subscriber counters).
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
REASONS = (UNSIGNED, BAD_SIGNATURE)


class KeyFileError(ValueError):
    """A key file is missing, unreadable or not the expected kind of key."""


def _signed_bytes(key_expr: str, payload: bytes) -> bytes:
    return DOMAIN + key_expr.encode("utf-8") + b"\x00" + payload


class Signer:
    """Signs payloads published on a key (the central layer's side)."""

    def __init__(self, private_key: Ed25519PrivateKey) -> None:
        self._key = private_key

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "Signer":
        data = _read(path, "private")
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as exc:
            raise KeyFileError(f"{path}: not an unencrypted PEM private key ({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(f"{path}: is a {type(key).__name__}, an Ed25519 private key is needed")
        return cls(key)

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        return self._key.sign(_signed_bytes(key_expr, payload))

    def verifier(self) -> "Verifier":
        return Verifier(self._key.public_key())


class Verifier:
    """Checks signatures against one public key (the bridge's side)."""

    def __init__(self, public_key: Ed25519PublicKey) -> None:
        self._key = public_key

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "Verifier":
        data = _read(path, "public")
        try:
            key = serialization.load_pem_public_key(data)
        except (ValueError, TypeError) as exc:
            raise KeyFileError(f"{path}: not a PEM public key ({exc})") from None
        if not isinstance(key, Ed25519PublicKey):
            raise KeyFileError(f"{path}: is a {type(key).__name__}, an Ed25519 public key is needed")
        return cls(key)

    def check(self, key_expr: str, payload: bytes, signature: bytes | None) -> str | None:
        """None if ``signature`` is the key holder's over (key_expr, payload), else the reject reason."""
        if not signature:
            return UNSIGNED
        if len(signature) != SIGNATURE_BYTES:
            return BAD_SIGNATURE
        try:
            self._key.verify(bytes(signature), _signed_bytes(key_expr, payload))
        except InvalidSignature:
            return BAD_SIGNATURE
        return None


def _read(path: str | os.PathLike, kind: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise KeyFileError(
            f"{kind} key file {path} does not exist (make one with `python -m schemas.signing keygen DIR`)"
        ) from None
    except OSError as exc:
        raise KeyFileError(f"cannot read {kind} key file {path}: {exc}") from None


def generate_keypair(directory: str | os.PathLike) -> tuple[Path, Path]:
    """Write a new key pair into ``directory``; returns (private, public) paths. The private key is 0600."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    key = Ed25519PrivateKey.generate()
    private, public = out / PRIVATE_NAME, out / PUBLIC_NAME
    fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))
    public.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                     serialization.PublicFormat.SubjectPublicKeyInfo))
    return private, public


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m schemas.signing", description="Command signing keys.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    kg = sub.add_parser("keygen", help=f"write DIR/{PRIVATE_NAME} (central layer only) and DIR/{PUBLIC_NAME} (bridges)")
    kg.add_argument("dir", type=Path)
    a = ap.parse_args(argv)
    private, public = generate_keypair(a.dir)
    print(f"private key (central.command_key, central layer host only): {private}")
    print(f"public key (bridge.command_public_key, every bridge): {public}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
