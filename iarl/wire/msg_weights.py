"""The `weights` schema: the learner's policy tensors, their content hash and its signature
(docs/architecture.md, "Wire").

Tensors go as float32 and are hashed with `weights_hash`; a signed message also carries the run and the
learner's Ed25519 signature over `weights_signed_bytes(run, version, hash)` (`iarl.wire.signing`).
"""

from __future__ import annotations

import hashlib
import re
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from iarl.wire.fields import WireError, decode_array, encode_array, get_field, get_int, pack, unpack
from iarl.wire.keys import NAME_RE
from iarl.wire.keys import check_name as keys_check_name

TENSOR_NAME_CHARS = "A-Za-z0-9_.-/"
_TENSOR_NAME_RE = re.compile(r"[A-Za-z0-9_./-]{1,200}")
_HEX_RE = re.compile(r"[0-9a-f]{64}")


@dataclass
class Weights:
    version: int
    hash: str
    tensors: dict[str, np.ndarray]
    run: str | None = None  # the run the signature binds (None: unsigned)
    sig: bytes | None = None


WEIGHTS_SIG_CONTEXT = b"iarl-weights-sig-v1\0"
SIG_BYTES = 64  # Ed25519


def weights_signed_bytes(run: str, version: int, digest: str) -> bytes:
    """What the learner signs: a context string, the run name, the version and the content hash, each of fixed
    or prefixed length so that no two different triples give the same bytes. The hash covers every tensor
    (`weights_hash`), so the signature binds the whole message without hashing megabytes twice."""
    r = run.encode()
    return (
        WEIGHTS_SIG_CONTEXT
        + struct.pack("<Q", len(r))
        + r
        + struct.pack("<Q", version)
        + bytes.fromhex(digest)
    )


def _le_f32(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float32), dtype="<f4")


def weights_hash(tensors: Mapping[str, np.ndarray]) -> str:
    """sha256 hex over the tensors in name order: each name, dtype, shape and little-endian C-order bytes.

    Every part is length-prefixed so no two different tensor sets hash the same bytes.
    """
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.asarray(tensors[name])
        a = np.ascontiguousarray(
            a, dtype=a.dtype.newbyteorder("<")
        )  # no copy when already little-endian C-order
        for part in (name.encode(), a.dtype.str.encode(), ",".join(map(str, a.shape)).encode()):
            h.update(struct.pack("<Q", len(part)))
            h.update(part)
        h.update(struct.pack("<Q", a.nbytes))
        h.update(a.reshape(-1).view(np.uint8))
    return h.hexdigest()


def encode_weights(
    version: int,
    tensors: Mapping[str, Any],
    *,
    run: str | None = None,
    sign: Callable[[bytes], bytes] | None = None,
) -> bytes:
    """A `weights` v1 message; tensors are sent as float32 and hashed with `weights_hash`.

    `sign` (with `run`): a function returning the signature of `weights_signed_bytes(run, version, hash)`, e.g.
    `iarl.wire.signing.Signer.sign`; the message then carries `run` and `sig`.

    Raises ValueError for a non-finite tensor: non-finite weights must never be broadcast (every receiver would
    refuse them anyway, so this fails at the sender, as `pack` does for size).
    """
    arrays = {}
    for name, t in tensors.items():
        if not isinstance(name, str) or _TENSOR_NAME_RE.fullmatch(name) is None:
            raise ValueError(f"tensor name {name!r} is not valid ([{TENSOR_NAME_CHARS}]{{1,200}})")
        arrays[name] = _le_f32(t)
        if not np.isfinite(arrays[name]).all():
            raise ValueError(f"tensor {name} has NaN or infinite values: refusing to send non-finite weights")
    digest = weights_hash(arrays)
    fields: dict[str, Any] = {
        "version": int(version),
        "hash": digest,
        "tensors": {name: encode_array(a, "float32") for name, a in arrays.items()},
    }
    if sign is not None:
        if run is None:
            raise ValueError("signed weights need the run name they are signed for")
        fields["run"] = keys_check_name(run)
        fields["sig"] = bytes(sign(weights_signed_bytes(run, int(version), digest)))
    return pack("weights", fields)


def decode_weights(
    data: Any,
    expected_shapes: Mapping[str, tuple[int, ...]] | None = None,
    *,
    min_version: int | None = None,
    verify: Callable[[Weights], None] | None = None,
) -> Weights:
    """Decode a `weights` message, verify its hash and, if given, that names and shapes are the model's.

    `min_version`: a version below it is `stale` (an actor passes its current version + 1 to skip repeats).
    `verify`: called with the header (version, hash, run, sig; no tensors yet) before any tensor is decoded, so a
    forged message costs a signature check, not megabytes of work; it raises WireError to refuse it.
    """
    msg = unpack(data, "weights")
    version = get_int(msg, "version")
    if min_version is not None and version < min_version:
        raise WireError("stale", f"weights version {version} is older than {min_version}")
    digest = get_field(msg, "hash")
    if not isinstance(digest, str) or len(digest) != 64 or _HEX_RE.fullmatch(digest) is None:
        raise WireError("bad_value", "hash is not a sha256 hex string")
    run = msg.get("run")
    sig = msg.get("sig")
    if ("run" in msg) != ("sig" in msg):
        raise WireError("bad_value", "a signed weights message carries both run and sig")
    if run is not None and (not isinstance(run, str) or NAME_RE.fullmatch(run) is None):
        raise WireError("bad_value", "run is not a valid name")
    if sig is not None and (not isinstance(sig, bytes) or len(sig) != SIG_BYTES):
        raise WireError("bad_signature", f"sig must be {SIG_BYTES} bytes")
    if verify is not None:
        verify(Weights(version=version, hash=digest, tensors={}, run=run, sig=sig))
    raw = get_field(msg, "tensors")
    if not isinstance(raw, dict) or not raw:
        raise WireError("bad_value", "tensors must be a non-empty map")
    tensors = {}
    for name, obj in raw.items():
        if not isinstance(name, str) or _TENSOR_NAME_RE.fullmatch(name) is None:
            raise WireError("bad_value", f"tensor name {name[:80]!r} is not valid")
        tensors[name] = decode_array(obj, f"tensor {name}", dtype="float32", finite=True)
    if expected_shapes is not None:
        missing = sorted(set(expected_shapes) - set(tensors))
        extra = sorted(set(tensors) - set(expected_shapes))
        if missing or extra:
            raise WireError(
                "bad_shape", f"tensor names differ from the model's: missing {missing[:5]}, extra {extra[:5]}"
            )
        for name, want in expected_shapes.items():
            if tensors[name].shape != tuple(want):
                raise WireError(
                    "bad_shape", f"tensor {name}: shape {tensors[name].shape}, want {tuple(want)}"
                )
    actual = weights_hash(tensors)
    if actual != digest:
        raise WireError(
            "bad_hash", f"content hash {actual[:12]}... does not match the declared {digest[:12]}..."
        )
    return Weights(version=version, hash=digest, tensors=tensors, run=run, sig=sig)
