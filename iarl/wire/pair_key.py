"""The key an actor shares with its own expert service, so the expert answers that actor and nobody else.

The router's access rules let only the actor's login query `expert/<actor>`; but every session of that login
can, and in compose every replica of a slot holds its password. A second session on the login flooding the
expert with valid queries starved the actor (176 of its 376 queries timed out: it held rather than fly
unsupervised). So the one process that starts the pair (`iarl up`, the image's `iarl-actor-pair`) gives both a
fresh random key (`--pair-key FILE`): the actor tags each query with HMAC-SHA256(key, payload) as the query's
attachment, and the expert's Zenoh callback checks the tag before the query takes a place in its queue. An
untagged or forged query costs the expert one HMAC (microseconds) and a counted rejection, never a turn of its
worker; the login's password alone no longer reaches the expert.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from pathlib import Path

KEY_BYTES = 32


class PairKeyError(ValueError):
    """A pair key file that is missing or malformed: one line for the user."""


def new_pair_key(path: Path | str) -> Path:
    """Write a fresh key (hex) to `path`, readable by its owner only; return the path."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    return path


def load_pair_key(path: Path | str) -> bytes:
    try:
        text = Path(path).read_text().strip()
    except OSError as e:
        raise PairKeyError(f"--pair-key {path}: {e.strerror or e}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise PairKeyError(
            f"--pair-key {path}: want {2 * KEY_BYTES} hex digits (`iarl up` writes one per actor)"
        )
    return key


def tag(key: bytes, payload: bytes) -> bytes:
    return hmac.new(key, payload, hashlib.sha256).digest()


def verify(key: bytes, payload: bytes, attachment: bytes | None) -> bool:
    return attachment is not None and hmac.compare_digest(tag(key, payload), attachment)
