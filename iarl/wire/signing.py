"""Ed25519 signatures of the learner's weights (the `cryptography` package).

The learner holds the private key (PEM, PKCS#8, 0600); every follower (actor, MAVSDK actor, evaluator) holds the
public key and loads only weights whose signature over (run, version, content hash) verifies
(`iarl.wire.codec.weights_signed_bytes`). Zenoh's access control decides who may *publish* on the weights key;
the signature decides what a follower *loads*, so weights forged by anyone who gets past the router (a stolen
login, a misconfigured ACL, a compromised router) are still refused.
"""

from __future__ import annotations

import os
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey


class KeyFileError(ValueError):
    """A key file is missing or not an Ed25519 key; `str(e)` is one line saying which and what to do."""


def generate_keypair(private_path: str | os.PathLike, public_path: str | os.PathLike) -> None:
    """Write a new key pair: the private key with mode 0600 (created so, never world-readable in between)."""
    key = Ed25519PrivateKey.generate()
    priv = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    pub = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    write_private(private_path, priv)
    Path(public_path).write_bytes(pub)


def write_private(path: str | os.PathLike, data: bytes) -> None:
    """Create `path` with mode 0600 and write `data` (O_EXCL on a temp name, then an atomic rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read(path: str | os.PathLike, what: str, flag: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise KeyFileError(
            f"cannot read the {what} {path} ({e.strerror}): pass {flag} with the right file"
        ) from None


class Signer:
    """The learner's side: `sign(data) -> 64-byte signature`."""

    def __init__(self, private_path: str | os.PathLike) -> None:
        data = _read(private_path, "learner signing key", "--signing-key")
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as e:
            raise KeyFileError(f"{private_path} is not an unencrypted PEM private key ({e})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(f"{private_path} is not an Ed25519 key: make one with `iarl keygen`")
        self._key = key

    def sign(self, data: bytes) -> bytes:
        return self._key.sign(data)


class Verifier:
    """A follower's side: `valid(signature, data) -> bool`."""

    def __init__(self, public_path: str | os.PathLike) -> None:
        data = _read(public_path, "learner public key", "--learner-key")
        try:
            key = serialization.load_pem_public_key(data)
        except (ValueError, TypeError) as e:
            raise KeyFileError(f"{public_path} is not a PEM public key ({e})") from None
        if not isinstance(key, Ed25519PublicKey):
            raise KeyFileError(f"{public_path} is not an Ed25519 public key (the learner's learner.pub)")
        self._key = key

    def valid(self, signature: bytes, data: bytes) -> bool:
        try:
            self._key.verify(signature, data)
        except InvalidSignature:
            return False
        return True
