"""Messages on the wire: msgpack maps with a schema name, a version and typed fields (docs/architecture.md, "Wire").

Every message is `{"schema": <name>, "v": <int>, ...fields}`; a numpy array is `{"dtype", "shape", "data"}`
with the raw little-endian bytes, and only the dtypes of `DTYPES` are accepted. Nothing is ever unpickled.

A decoder trusts nothing: before unpacking it bounds the payload size of its schema, msgpack itself is told the
largest string, binary, array and map it may build (so a 10-byte message cannot ask for a 4 GiB allocation), the
top-level map is read one field at a time so an unknown field, or a container where a number belongs, is refused
before its value is built (`FIELDS`), and every field is checked for type, range, dtype, shape and finiteness; a
chunk's values must lie where the environment and the policy can put them (`iarl.trajectory.ChunkLimits`). Any
failure raises `WireError`, whose `reason` is a short stable label for the rejection metric
(`iarl.metrics.Rejections`).
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN
from iarl.trajectory import STEP_ARRAYS, Chunk, ChunkError, ChunkLimits
from iarl.wire.keys import NAME_RE
from iarl.wire.keys import check_name as keys_check_name

MiB = 1024 * 1024

# Stable labels of `WireError.reason`: the values of the `reason` label of the rejection counters.
REASONS = (
    "not_msgpack",  # not bytes, not valid msgpack, or trailing garbage
    "oversized",  # over the schema's byte limit or one of msgpack's container limits
    "bad_schema",  # not a map, or a map of another schema
    "bad_version",  # a schema version this code does not read
    "missing_field",
    "bad_dtype",  # an array dtype outside the allow-list or not the one the field needs
    "bad_shape",  # an array (or a list) of the wrong shape; weights whose names/shapes differ from the model's
    "non_finite",  # NaN or infinity where a number must be finite
    "bad_value",  # a field of the wrong type or out of range
    "out_of_range",  # a chunk value outside what the environment and policy can produce (ChunkLimits)
    "unknown_field",  # a field (top level, or inside an array object) that the schema does not have
    "unknown_actor",
    "wrong_actor",  # a request naming another actor than the key it came on (a grant request, iarl.flow)
    "bad_hash",  # weights whose content hash does not match their tensors
    "stale",  # older than the receiver accepts (weights version, policy lag, a reply to another query)
    "unsigned",  # weights without a signature where the receiver holds the learner's public key
    "bad_signature",  # weights whose signature does not verify with the learner's public key
    "wrong_run",  # weights signed for another run
    "version_jump",  # a weights version too far ahead of the one the receiver holds (iarl.wire.weights_client)
)

SCHEMA_VERSIONS: dict[str, int] = {
    "traj": 1,
    "weights": 1,
    "expert_query": 1,
    "expert_reply": 1,
    "eval": 1,
    "ack": 1,
    "grant_request": 1,
    "grant": 1,
    "telemetry": 1,  # encoded and checked in iarl.wire.telemetry
}

# Whole-message byte limits. A chunk is ~0.3 MB (25 depth frames + 24 frames of window context); weights of the
# paper's nets are ~2 MB. The limits leave an order of magnitude of room and still bound what a peer can make us
# allocate.
MAX_BYTES: dict[str, int] = {
    "traj": 4 * MiB,
    "weights": 64 * MiB,
    "expert_query": 4096,
    "expert_reply": 4096,
    "eval": 1 * MiB,
    "ack": 256 * 1024,
    "grant_request": 1024,
    "grant": 1024,
    "telemetry": 16 * 1024,  # one 45 x 30 uint8 depth image and a few numbers: ~1.8 KB
}

# Per-schema msgpack container limits: (max_str_len, max_array_len, max_map_len).
_CONTAINER_LIMITS: dict[str, tuple[int, int, int]] = {
    "traj": (256, 16, 64),
    "weights": (256, 16, 4096),
    "expert_query": (256, 16, 32),
    "expert_reply": (256, 16, 32),
    "eval": (256, 100_000, 64),
    "ack": (256, 20_000, 16),
    "grant_request": (256, 4, 16),
    "grant": (256, 4, 16),
    "telemetry": (256, 8, 32),
}

# The fields of each schema besides "schema" and "v": name -> "scalar" (a number or a string: a map or an array
# there is refused before it is unpacked) or "container" (an array object, a map or a list). Any other field is
# `unknown_field`: unread data would otherwise cost memory and CPU without ever being counted.
_S, _C = "scalar", "container"
FIELDS: dict[str, dict[str, str]] = {
    "traj": {
        **dict.fromkeys(("actor", "episode", "seq", "version", "scenario", "t0"), _S),
        **dict.fromkeys(
            ("depth", "features", "action", "a_ref", "g", "reward", "terminated", "truncated", "logp"), _C
        ),
        **dict.fromkeys(("next_depth", "next_features", "state", "context_depth", "context_features"), _C),
    },
    # run and sig: the learner's Ed25519 signature over (run, version, hash), see `weights_signed_bytes`
    "weights": {"version": _S, "hash": _S, "tensors": _C, "run": _S, "sig": _S},
    "expert_query": {
        **dict.fromkeys(("actor", "query_id", "scenario", "step"), _S),
        "pos": _C,
        "vel": _C,
        "att": _C,
    },
    "expert_reply": {"query_id": _S, "g": _S, "p": _S, "a_ref": _C},
    "eval": {
        **dict.fromkeys(
            ("version", "n_scenes", "r_nt", "r_iat", "ir", "collision_rate_nt", "success_rate_nt"), _S
        ),
        "per_scene": _C,
    },
    "ack": {"actor": _S, "seqs": _C},
    "grant_request": dict.fromkeys(("actor", "epoch", "flown"), _S),
    "grant": dict.fromkeys(("epoch", "version", "limit", "state"), _S),
    "telemetry": {
        **dict.fromkeys(("actor", "backend", "episode", "step", "scenario", "version", "t"), _S),
        **dict.fromkeys(("g", "p", "reward", "interventions"), _S),
        **dict.fromkeys(("pos", "vel", "att", "depth", "action", "a_ref"), _C),
    },
}
_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
if set(SCHEMA_VERSIONS) - set(
    FIELDS
):  # a new schema must say which fields it has, or every message is refused
    raise RuntimeError(f"codec.FIELDS lacks the schemas {sorted(set(SCHEMA_VERSIONS) - set(FIELDS))}")

# The dtypes an array may have, by wire name -> little-endian numpy dtype.
DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
    "float64": np.dtype("<f8"),
    "uint8": np.dtype("u1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
}
_MAX_NDIM = 8
_MAX_INT = 2**63 - 1
MAX_ACK_RANGES = 10_000
MAX_ACK_SEQS = 1_000_000  # an ack may cover at most this many sequence numbers, so expanding it stays cheap
MAX_SCENES = 100_000
TENSOR_NAME_CHARS = "A-Za-z0-9_.-/"
_TENSOR_NAME_RE = re.compile(r"[A-Za-z0-9_./-]{1,200}")
_HEX_RE = re.compile(r"[0-9a-f]{64}")


class WireError(ValueError):
    """A rejected message. `reason` is one of `REASONS` (a metric label); `detail` says what exactly."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self) -> tuple:
        return (WireError, (self.reason, self.detail))


# --- low-level helpers -------------------------------------------------------------------------------------------


def _pack(schema: str, fields: Mapping[str, Any]) -> bytes:
    msg = {"schema": schema, "v": SCHEMA_VERSIONS[schema]}
    msg.update(fields)
    out = msgpack.packb(msg, use_bin_type=True)
    if len(out) > MAX_BYTES[schema]:
        # Fail at the sender: every receiver would reject it anyway.
        raise ValueError(f"{schema} message of {len(out)} bytes is over the {MAX_BYTES[schema]}-byte limit")
    return out


def _as_bytes(data: Any) -> bytes | bytearray | memoryview:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    if type(data).__name__ == "ZBytes":  # a zenoh payload; checked by name so the codec does not import zenoh
        return data.to_bytes()
    raise WireError("not_msgpack", f"payload is a {type(data).__name__}, not bytes")


def _msgpack_error(e: Exception, schema: str) -> WireError:
    if isinstance(e, msgpack.OutOfData):
        return WireError("not_msgpack", "truncated msgpack")
    text = str(e)
    # msgpack's FormatError, StackError, ExtraData and limit errors are ValueErrors
    if isinstance(e, ValueError):
        if "exceeds max_ext_len" in text:
            return WireError("not_msgpack", "msgpack extension types (timestamps included) are not accepted")
        if "exceeds max_" in text:
            return WireError("oversized", f"{schema}: {text}")
        return WireError("not_msgpack", f"{type(e).__name__}: {text or 'invalid msgpack'}")
    return WireError("not_msgpack", f"{type(e).__name__}: {text}")  # anything else msgpack may raise


def _is_map(b: int) -> bool:
    return 0x80 <= b <= 0x8F or b in (0xDE, 0xDF)


def _is_container(b: int) -> bool:  # a msgpack map or array header
    return 0x80 <= b <= 0x9F or b in (0xDC, 0xDD, 0xDE, 0xDF)


def _is_str(b: int) -> bool:
    return 0xA0 <= b <= 0xBF or b in (0xD9, 0xDA, 0xDB)


def _unpack(data: Any, schema: str) -> dict:
    buf = _as_bytes(data)
    limit = MAX_BYTES[schema]
    if len(buf) > limit:
        raise WireError("oversized", f"{schema} message of {len(buf)} bytes is over the {limit}-byte limit")
    if len(buf) == 0:
        raise WireError("not_msgpack", "empty payload")
    max_str, max_array, max_map = _CONTAINER_LIMITS[schema]
    fields = FIELDS[schema]
    unpacker = msgpack.Unpacker(
        raw=False,
        strict_map_key=True,
        use_list=True,
        max_buffer_size=len(buf),
        max_bin_len=limit,
        max_str_len=max_str,
        max_array_len=max_array,
        max_map_len=max_map,
        max_ext_len=0,  # no extension types (timestamps included) are part of any schema
    )
    msg: dict[str, Any] = {}
    unknown: list[str] = []
    misplaced: list[str] = []
    try:
        unpacker.feed(buf)
        if not _is_map(buf[0]):
            # not a message; walk it without building objects only to tell garbage from another type
            unpacker.skip()
            if unpacker.tell() != len(buf):
                raise WireError("not_msgpack", "trailing data after the msgpack object")
            raise WireError("bad_schema", "message is not a msgpack map")
        n = unpacker.read_map_header()
        if n > max_map:  # read_map_header does not apply max_map_len itself
            raise WireError("oversized", f"{schema}: {n} fields, at most {max_map}")
        for _ in range(n):
            if not _is_str(buf[unpacker.tell()]):
                raise WireError("not_msgpack", "a message field name is not a string")
            name = unpacker.unpack()
            kind = "scalar" if name in ("schema", "v") else fields.get(name)
            if name in msg:
                misplaced.append(f"{name[:64]!r} appears twice")
                unpacker.skip()
            elif kind is None:
                unknown.append(name)
                unpacker.skip()  # parsed in C, never built: an unknown field costs no allocation
            elif kind == "scalar" and _is_container(buf[unpacker.tell()]):
                misplaced.append(f"{name} must be a number or a string, got a container")
                unpacker.skip()
            else:
                msg[name] = unpacker.unpack()
        if unpacker.tell() != len(buf):
            raise WireError("not_msgpack", "trailing data after the msgpack map")
    except WireError:
        raise
    except Exception as e:
        raise _msgpack_error(e, schema) from None
    got = msg.get("schema")
    if got != schema:
        raise WireError("bad_schema", f"expected schema {schema!r}, got {str(got)[:64]!r}")
    v = msg.get("v")
    if not isinstance(v, int) or isinstance(v, bool) or v != SCHEMA_VERSIONS[schema]:
        raise WireError("bad_version", f"{schema} version {str(v)[:32]!r} is not {SCHEMA_VERSIONS[schema]}")
    if unknown:
        names = ", ".join(repr(x[:64]) for x in unknown[:3])
        raise WireError("unknown_field", f"{schema} message has {len(unknown)} unknown field(s): {names}")
    if misplaced:
        raise WireError("bad_value", misplaced[0])
    return msg


def _get(msg: dict, name: str) -> Any:
    if name not in msg:
        raise WireError("missing_field", f"{msg.get('schema')} message has no {name!r}")
    return msg[name]


def _int(msg: dict, name: str, lo: int = 0, hi: int = _MAX_INT) -> int:
    x = _get(msg, name)
    if not isinstance(x, int) or isinstance(x, bool):
        raise WireError("bad_value", f"{name} must be an integer, got {type(x).__name__}")
    if not lo <= x <= hi:
        raise WireError("bad_value", f"{name}={x} outside {lo}..{hi}")
    return x


def _number(x: Any, name: str, lo: float | None = None, hi: float | None = None) -> float:
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        raise WireError("bad_value", f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise WireError("non_finite", f"{name} is {x}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise WireError("bad_value", f"{name}={x} outside [{lo}, {hi}]")
    return x


def _float(msg: dict, name: str, lo: float | None = None, hi: float | None = None) -> float:
    return _number(_get(msg, name), name, lo, hi)


def _name(msg: dict, name: str) -> str:
    x = _get(msg, name)
    if not isinstance(x, str) or NAME_RE.fullmatch(x) is None:
        raise WireError("bad_value", f"{name} {str(x)[:80]!r} is not a valid name ([A-Za-z0-9_-]{{1,64}})")
    return x


def _check_actor(actor: str, known_actors: Collection[str] | None) -> None:
    if known_actors is not None and actor not in known_actors:
        raise WireError("unknown_actor", f"actor {actor!r} is not one of this run's actors")


def encode_array(arr: Any, dtype: str | None = None) -> dict:
    """The wire form of an array: {dtype, shape, data} with little-endian C-order bytes."""
    a = np.asarray(arr) if dtype is None else np.asarray(arr, dtype=DTYPES[dtype].newbyteorder("="))
    name = next(
        (n for n, d in DTYPES.items() if d.kind == a.dtype.kind and d.itemsize == a.dtype.itemsize), None
    )
    if name is None:
        raise ValueError(f"dtype {a.dtype} cannot go on the wire: use one of {', '.join(DTYPES)}")
    wire = DTYPES[name]
    if a.dtype != wire:  # only a byte-order change (big-endian host or explicit '>' dtype)
        a = a.astype(wire)
    return {"dtype": name, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def decode_array(
    obj: Any,
    name: str,
    dtype: str | Collection[str] | None = None,
    shape: tuple[int | None, ...] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Check and build one array. `shape` may hold None for "any size"; the result is a writable native copy."""
    if not isinstance(obj, dict) or not obj.keys() >= _ARRAY_KEYS:
        raise WireError("bad_value", f"{name} is not an array ({{dtype, shape, data}})")
    if len(obj) != len(_ARRAY_KEYS):
        extra = sorted(str(k)[:32] for k in obj.keys() - _ARRAY_KEYS)
        raise WireError("unknown_field", f"{name}: array object has unknown field(s) {extra[:3]}")
    dt, shp, raw = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dt, str) or dt not in DTYPES:
        raise WireError("bad_dtype", f"{name}: dtype {str(dt)[:32]!r} is not one of {', '.join(DTYPES)}")
    allowed = (dtype,) if isinstance(dtype, str) else dtype
    if allowed is not None and dt not in allowed:
        raise WireError("bad_dtype", f"{name}: dtype {dt}, want {' or '.join(allowed)}")
    if (
        not isinstance(shp, list)
        or len(shp) > _MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 2**31 for d in shp)
    ):
        raise WireError(
            "bad_shape", f"{name}: shape {str(shp)[:80]} is not a list of at most {_MAX_NDIM} sizes"
        )
    if not isinstance(raw, bytes):
        raise WireError("bad_value", f"{name}: data is not binary")
    wire = DTYPES[dt]
    if math.prod(shp) * wire.itemsize != len(raw):
        raise WireError(
            "bad_shape", f"{name}: {len(raw)} bytes do not hold a {dt} array of shape {tuple(shp)}"
        )
    if shape is not None and (
        len(shape) != len(shp) or any(w is not None and w != d for w, d in zip(shape, shp, strict=True))
    ):
        want = tuple("*" if w is None else w for w in shape)
        raise WireError("bad_shape", f"{name}: shape {tuple(shp)}, want {want}")
    # astype copies: the array owns aligned, writable memory in native byte order (torch.from_numpy wants that)
    arr = np.frombuffer(raw, dtype=wire).astype(wire.newbyteorder("="), copy=True).reshape(shp)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise WireError("non_finite", f"{name} has NaN or infinite values")
    return arr


def _array(msg: dict, name: str, **kw: Any) -> np.ndarray:
    return decode_array(_get(msg, name), name, **kw)


# --- traj: a trajectory chunk ------------------------------------------------------------------------------------

_CHUNK_INTS = ("episode", "seq", "version", "scenario", "t0")
# arrays of a chunk outside STEP_ARRAYS; all float32 (the encoder casts them)
_CHUNK_EXTRA = ("next_depth", "next_features", "state", "context_depth", "context_features")


def encode_chunk(chunk: Chunk, limits: ChunkLimits | None = None) -> bytes:
    """A chunk as a `traj` v1 message. Runs `Chunk.check(limits=limits)` first: a bad chunk fails here, at its
    source (ChunkError, a ValueError)."""
    chunk.check(limits=limits)
    fields: dict[str, Any] = {"actor": chunk.actor}
    if NAME_RE.fullmatch(chunk.actor) is None:
        raise ValueError(f"actor name {chunk.actor!r} is not valid ([A-Za-z0-9_-]{{1,64}})")
    for name in _CHUNK_INTS:
        fields[name] = int(getattr(chunk, name))
    for name, (dtype, _) in STEP_ARRAYS.items():
        fields[name] = encode_array(getattr(chunk, name), dtype)
    for name in _CHUNK_EXTRA:
        fields[name] = encode_array(getattr(chunk, name), "float32")
    return _pack("traj", fields)


def decode_chunk(
    data: Any,
    hidden: int | None = None,
    known_actors: Collection[str] | None = None,
    *,
    min_version: int | None = None,
    expect_actor: str | None = None,
    limits: ChunkLimits | None = None,
) -> Chunk:
    """Decode and validate a `traj` message: codec checks, then `Chunk.check(hidden, limits)`.

    `known_actors`: reject other actors (`unknown_actor`). `expect_actor`: the actor named by the key it came on;
    a chunk claiming another actor is rejected (`bad_value`). `min_version`: chunks produced by older weights are
    `stale` (the learner passes `current - max_policy_lag`). `limits`: the physical bounds of rewards, log-probs,
    actions, observations and LSTM states (default `ChunkLimits.from_config()` of the default SimConfig); a value
    outside them is `out_of_range`.
    """
    msg = _unpack(data, "traj")
    actor = _name(msg, "actor")
    _check_actor(actor, known_actors)
    if expect_actor is not None and actor != expect_actor:
        raise WireError("bad_value", f"chunk of actor {actor!r} arrived on the key of actor {expect_actor!r}")
    ints = {name: _int(msg, name) for name in _CHUNK_INTS}
    if min_version is not None and ints["version"] < min_version:
        raise WireError("stale", f"chunk of weights version {ints['version']} is older than {min_version}")
    # Finiteness of the step arrays, next observation and state is left to Chunk.check (mapped to non_finite)
    # below, so the big arrays are scanned once.
    reward = _array(msg, "reward", dtype="float32")
    t = reward.shape[0] if reward.ndim == 1 else -1
    if not 1 <= t <= SEQ_LEN:
        raise WireError("bad_shape", f"reward: shape {reward.shape}, want (T,) with T in 1..{SEQ_LEN}")
    arrays: dict[str, np.ndarray] = {"reward": reward}
    for name, (dtype, shape) in STEP_ARRAYS.items():
        if name != "reward":
            want = tuple(t if d == "T" else d for d in shape)
            arrays[name] = _array(msg, name, dtype=dtype, shape=want)
    arrays["next_depth"] = _array(msg, "next_depth", dtype="float32", shape=(DEPTH_H, DEPTH_W))
    arrays["next_features"] = _array(msg, "next_features", dtype="float32", shape=(N_FEATURES,))
    state = _array(msg, "state", dtype="float32", shape=(None, None))
    # chunk mode: (4, hidden); window mode carries no state, (0, anything)
    if state.shape[0] not in (0, 4) or (
        state.shape[0] == 4 and hidden is not None and state.shape[1] != hidden
    ):
        want = "(0, *) or (4, " + ("*" if hidden is None else str(hidden)) + ")"
        raise WireError("bad_shape", f"state: shape {state.shape}, want {want}")
    arrays["state"] = state
    ctx = _array(msg, "context_depth", dtype="float32", shape=(None, DEPTH_H, DEPTH_W), finite=True)
    if ctx.shape[0] > SEQ_LEN - 1:
        raise WireError("bad_shape", f"context_depth: {ctx.shape[0]} frames, at most {SEQ_LEN - 1}")
    arrays["context_depth"] = ctx
    arrays["context_features"] = _array(
        msg, "context_features", dtype="float32", shape=(ctx.shape[0], N_FEATURES), finite=True
    )
    chunk = Chunk(actor=actor, **ints, **arrays)
    try:
        chunk.check(hidden, limits)
    except ChunkError as e:  # the contract of iarl.trajectory: its reason is one of REASONS
        raise WireError(e.reason, e.detail) from None
    except ValueError as e:
        raise WireError("bad_value", str(e)) from None
    return chunk


# --- weights -----------------------------------------------------------------------------------------------------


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
    refuse them anyway, so this fails at the sender, as `_pack` does for size).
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
    return _pack("weights", fields)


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
    msg = _unpack(data, "weights")
    version = _int(msg, "version")
    if min_version is not None and version < min_version:
        raise WireError("stale", f"weights version {version} is older than {min_version}")
    digest = _get(msg, "hash")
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
    raw = _get(msg, "tensors")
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


# --- expert_query / expert_reply --------------------------------------------------------------------------------


@dataclass
class ExpertQuery:
    actor: str
    query_id: int
    scenario: int
    step: int
    pos: np.ndarray  # float64[3], world metres
    vel: np.ndarray  # float64[3], world m/s
    att: np.ndarray  # float64[3]: roll, pitch, yaw (rad)


@dataclass
class ExpertReply:
    query_id: int
    g: int  # 1: the (simulated) safety pilot takes control
    a_ref: np.ndarray  # float32[2] in [-1, 1]
    p: float  # the gate's probability of intervention, in [0, 1]


def encode_expert_query(q: ExpertQuery) -> bytes:
    if NAME_RE.fullmatch(q.actor) is None:
        raise ValueError(f"actor name {q.actor!r} is not valid")
    fields: dict[str, Any] = {
        "actor": q.actor,
        "query_id": int(q.query_id),
        "scenario": int(q.scenario),
        "step": int(q.step),
    }
    for name in ("pos", "vel", "att"):
        a = np.asarray(getattr(q, name), dtype=np.float64)
        if a.shape != (3,) or not np.isfinite(a).all():
            raise ValueError(f"{name} must be 3 finite numbers, got {a!r}")
        fields[name] = encode_array(a, "float64")
    return _pack("expert_query", fields)


def decode_expert_query(data: Any, known_actors: Collection[str] | None = None) -> ExpertQuery:
    msg = _unpack(data, "expert_query")
    actor = _name(msg, "actor")
    _check_actor(actor, known_actors)
    return ExpertQuery(
        actor=actor,
        query_id=_int(msg, "query_id"),
        scenario=_int(msg, "scenario"),
        step=_int(msg, "step"),
        **{n: _array(msg, n, dtype="float64", shape=(3,), finite=True) for n in ("pos", "vel", "att")},
    )


def encode_expert_reply(r: ExpertReply) -> bytes:
    a = np.asarray(r.a_ref, dtype=np.float32)
    if a.shape != (2,) or not np.isfinite(a).all() or np.abs(a).max() > 1.0:
        raise ValueError(f"a_ref must be 2 finite numbers in [-1, 1], got {a!r}")
    if int(r.g) not in (0, 1) or not 0.0 <= float(r.p) <= 1.0:
        raise ValueError(f"g must be 0 or 1 and p in [0, 1], got g={r.g}, p={r.p}")
    return _pack(
        "expert_reply",
        {"query_id": int(r.query_id), "g": int(r.g), "a_ref": encode_array(a, "float32"), "p": float(r.p)},
    )


def decode_expert_reply(data: Any, query_id: int | None = None) -> ExpertReply:
    """`query_id`: the id the caller asked with; a reply to another query is `stale`."""
    msg = _unpack(data, "expert_reply")
    qid = _int(msg, "query_id")
    if query_id is not None and qid != query_id:
        raise WireError("stale", f"reply to query {qid}, expected {query_id}")
    a_ref = _array(msg, "a_ref", dtype="float32", shape=(2,), finite=True)
    if np.abs(a_ref).max() > 1.0 + 1e-6:
        raise WireError("bad_value", f"a_ref {a_ref.tolist()} outside [-1, 1]")
    return ExpertReply(query_id=qid, g=_int(msg, "g", 0, 1), a_ref=a_ref, p=_float(msg, "p", 0.0, 1.0))


# --- eval --------------------------------------------------------------------------------------------------------


@dataclass
class EvalResult:
    version: int  # weights version evaluated
    r_nt: float  # mean return, no-takeover (the policy alone)
    r_iat: float  # mean return, intervention-aided (the safety pilot may take over)
    ir: float  # intervention rate: fraction of steps under the expert, in [0, 1]
    collision_rate_nt: float
    success_rate_nt: float
    n_scenes: int
    # optional per-scene series, each with n_scenes numbers (e.g. "r_nt", "collided", "scene")
    per_scene: dict[str, list[float]] = field(default_factory=dict)


_EVAL_FLOATS = ("r_nt", "r_iat")
_EVAL_RATES = ("ir", "collision_rate_nt", "success_rate_nt")


def encode_eval(e: EvalResult) -> bytes:
    fields: dict[str, Any] = {"version": int(e.version), "n_scenes": int(e.n_scenes)}
    for name in _EVAL_FLOATS + _EVAL_RATES:
        fields[name] = float(getattr(e, name))
    per_scene = {}
    for key, values in e.per_scene.items():
        if NAME_RE.fullmatch(key) is None:
            raise ValueError(f"per-scene series name {key!r} is not valid")
        per_scene[key] = [float(x) for x in values]
        if len(per_scene[key]) != e.n_scenes:
            raise ValueError(
                f"per-scene series {key!r} has {len(per_scene[key])} values for {e.n_scenes} scenes"
            )
    fields["per_scene"] = per_scene
    return _pack("eval", fields)


def decode_eval(data: Any) -> EvalResult:
    msg = _unpack(data, "eval")
    n = _int(msg, "n_scenes", 1, MAX_SCENES)
    values = {name: _float(msg, name) for name in _EVAL_FLOATS}
    values.update({name: _float(msg, name, 0.0, 1.0) for name in _EVAL_RATES})
    raw = msg.get("per_scene", {})
    if not isinstance(raw, dict):
        raise WireError("bad_value", "per_scene must be a map of name -> list of numbers")
    per_scene = {}
    for key, series in raw.items():
        if not isinstance(key, str) or NAME_RE.fullmatch(key) is None:
            raise WireError("bad_value", f"per-scene series name {key[:80]!r} is not valid")
        if not isinstance(series, list) or len(series) != n:
            got = len(series) if isinstance(series, list) else type(series).__name__
            raise WireError("bad_shape", f"per-scene series {key!r}: {got} values for {n} scenes")
        per_scene[key] = [_number(x, f"per_scene[{key}]") for x in series]
    return EvalResult(version=_int(msg, "version"), n_scenes=n, per_scene=per_scene, **values)


# --- ack ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ack:
    actor: str
    ranges: tuple[tuple[int, int], ...]  # sorted, disjoint, inclusive (lo, hi)

    def __contains__(self, seq: object) -> bool:
        return any(lo <= seq <= hi for lo, hi in self.ranges)  # type: ignore[operator]

    def __len__(self) -> int:
        return sum(hi - lo + 1 for lo, hi in self.ranges)

    def seqs(self) -> list[int]:
        """Every acknowledged sequence number (bounded by MAX_ACK_SEQS at decode)."""
        return [s for lo, hi in self.ranges for s in range(lo, hi + 1)]


def seq_ranges(seqs: Iterable[int]) -> list[tuple[int, int]]:
    """Sorted, merged inclusive ranges of a set of sequence numbers."""
    out: list[list[int]] = []
    for s in sorted(set(int(x) for x in seqs)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return [(lo, hi) for lo, hi in out]


def encode_ack(actor: str, seqs: Iterable[int]) -> bytes:
    """An `ack` v1 message; `seqs` go as a list whose items are a single seq or an inclusive [lo, hi] range."""
    if NAME_RE.fullmatch(actor) is None:
        raise ValueError(f"actor name {actor!r} is not valid")
    ranges = seq_ranges(seqs)
    if any(lo < 0 or hi > _MAX_INT for lo, hi in ranges):
        raise ValueError("sequence numbers must lie in 0..2**63-1")
    if len(ranges) > MAX_ACK_RANGES or sum(hi - lo + 1 for lo, hi in ranges) > MAX_ACK_SEQS:
        raise ValueError(
            f"an ack holds at most {MAX_ACK_RANGES} ranges and {MAX_ACK_SEQS} seqs: send several"
        )
    return _pack("ack", {"actor": actor, "seqs": [lo if lo == hi else [lo, hi] for lo, hi in ranges]})


def decode_ack(data: Any, known_actors: Collection[str] | None = None) -> Ack:
    msg = _unpack(data, "ack")
    actor = _name(msg, "actor")
    _check_actor(actor, known_actors)
    items = _get(msg, "seqs")
    if not isinstance(items, list) or len(items) > MAX_ACK_RANGES:
        raise WireError("bad_value", f"seqs must be a list of at most {MAX_ACK_RANGES} items")
    ranges = []
    for item in items:
        lo, hi = (item[0], item[1]) if isinstance(item, list) and len(item) == 2 else (item, item)
        if not all(_is_seq(x) for x in (lo, hi)) or lo > hi:
            raise WireError("bad_value", f"ack item {str(item)[:40]} is not a seq or an [lo, hi] range")
        ranges.append((lo, hi))
    merged = _merge(ranges)
    if sum(hi - lo + 1 for lo, hi in merged) > MAX_ACK_SEQS:
        raise WireError("oversized", f"ack covers more than {MAX_ACK_SEQS} sequence numbers")
    return Ack(actor=actor, ranges=tuple(merged))


def _is_seq(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= _MAX_INT


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(ranges):
        if out and lo <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


# --- grant_request / grant (flow control, iarl.flow) ---------------------------------------------------------

GRANT_STATES = ("open", "wait")


@dataclass(frozen=True)
class GrantRequest:
    actor: str
    epoch: int  # the collection epoch the actor's count refers to (0 before its first grant)
    flown: int  # frames flown under this epoch's grants so far


@dataclass(frozen=True)
class Grant:
    epoch: int  # collection epoch: one per iteration of the learner
    version: int  # the weights version the granted frames must be flown with
    limit: int  # frames the actor may have flown in this epoch in all (a cumulative credit)
    state: str  # open: fly up to `limit`; wait: the learner wants no frames now, ask again shortly


def encode_grant_request(r: GrantRequest) -> bytes:
    if NAME_RE.fullmatch(r.actor) is None:
        raise ValueError(f"actor name {r.actor!r} is not valid")
    return _pack("grant_request", {"actor": r.actor, "epoch": int(r.epoch), "flown": int(r.flown)})


def decode_grant_request(data: Any) -> GrantRequest:
    msg = _unpack(data, "grant_request")
    return GrantRequest(
        actor=_name(msg, "actor"), epoch=_int(msg, "epoch"), flown=_int(msg, "flown", 0, 2**40)
    )


def encode_grant(g: Grant) -> bytes:
    if g.state not in GRANT_STATES:
        raise ValueError(f"grant state {g.state!r} is not one of {GRANT_STATES}")
    return _pack(
        "grant", {"epoch": int(g.epoch), "version": int(g.version), "limit": int(g.limit), "state": g.state}
    )


def decode_grant(data: Any) -> Grant:
    msg = _unpack(data, "grant")
    state = _get(msg, "state")
    if state not in GRANT_STATES:
        raise WireError("bad_value", f"grant state {str(state)[:20]!r} is not one of {GRANT_STATES}")
    return Grant(
        epoch=_int(msg, "epoch"),
        version=_int(msg, "version"),
        limit=_int(msg, "limit", 0, 2**40),
        state=state,
    )


# --- telemetry: what one actor's drone is doing (iarl.wire.telemetry, the pilot console) ---------------------

TELEMETRY_BACKENDS = ("sim", "mavsdk")
_TEL_BOUNDS = {"pos": 1e4, "vel": 1e3, "att": 100.0}  # m, m/s, rad (yaw is not wrapped): generous physics
_TEL_MAX_STEP = 10**7
_TEL_MAX_REWARD = 1e7


@dataclass
class Telemetry:
    actor: str
    backend: str  # "sim" or "mavsdk"
    episode: int
    step: int  # 0-based step of the episode: the `step` of that step's expert query
    scenario: int  # scene index of the simulation; -1 for a real drone (no known map)
    version: int  # weights version flying
    t: float  # the actor's wall clock when it flew the step (unix seconds)
    pos: np.ndarray  # float32[3] world metres
    vel: np.ndarray  # float32[3] world m/s
    att: np.ndarray  # float32[3] roll, pitch, yaw (rad)
    depth: np.ndarray  # uint8[DEPTH_H, DEPTH_W]: the policy's depth image, 0..255 for 0..1 of depth_max
    action: np.ndarray  # float32[2] in [-1, 1]: the policy's action (clipped as the drone would fly it)
    a_ref: np.ndarray  # float32[2] in [-1, 1]: the expert's action (the person's sticks while a person flies)
    g: int  # 1: the expert flew this step
    p: float  # the expert's probability of intervention
    reward: float  # the episode's reward r so far
    interventions: int  # steps of this episode the expert flew so far


def _tel_vec(a: Any, name: str, bound: float, n: int = 3) -> dict:
    v = np.asarray(a, dtype=np.float32).reshape(-1)
    if v.shape != (n,) or not np.isfinite(v).all() or np.abs(v).max(initial=0.0) > bound:
        raise ValueError(f"{name} must be {n} finite numbers within +-{bound:g}, got {v!r}")
    return encode_array(v, "float32")


def encode_telemetry(m: Telemetry) -> bytes:
    """A `telemetry` v1 message; raises ValueError for a value every receiver would refuse."""
    if NAME_RE.fullmatch(m.actor) is None:
        raise ValueError(f"actor name {m.actor!r} is not valid")
    if m.backend not in TELEMETRY_BACKENDS:
        raise ValueError(f"backend {m.backend!r} is not one of {TELEMETRY_BACKENDS}")
    depth = np.asarray(m.depth)
    if depth.shape != (DEPTH_H, DEPTH_W) or depth.dtype != np.uint8:
        raise ValueError(f"depth must be uint8 {DEPTH_H}x{DEPTH_W}, got {depth.dtype} {depth.shape}")
    if int(m.g) not in (0, 1) or not 0.0 <= float(m.p) <= 1.0:
        raise ValueError(f"g must be 0 or 1 and p in [0, 1], got g={m.g}, p={m.p}")
    fields: dict[str, Any] = {"actor": m.actor, "backend": m.backend, "t": float(m.t)}
    for name in ("episode", "step", "scenario", "version", "g", "interventions"):
        fields[name] = int(getattr(m, name))
    fields |= {name: _tel_vec(getattr(m, name), name, bound) for name, bound in _TEL_BOUNDS.items()}
    fields |= {name: _tel_vec(getattr(m, name), name, 1.0, 2) for name in ("action", "a_ref")}
    fields |= {"depth": encode_array(depth, "uint8"), "p": float(m.p), "reward": float(m.reward)}
    return _pack("telemetry", fields)


def _tel_array(msg: dict, name: str, bound: float, n: int = 3) -> np.ndarray:
    a = _array(msg, name, dtype="float32", shape=(n,), finite=True)
    if np.abs(a).max(initial=0.0) > bound:
        raise WireError("bad_value", f"{name} {a.tolist()} outside +-{bound:g}")
    return a


def decode_telemetry(data: Any, expect_actor: str | None = None) -> Telemetry:
    """Decode and check a `telemetry` message. `expect_actor`: the actor the key names; another is `bad_value`."""
    msg = _unpack(data, "telemetry")
    actor = _name(msg, "actor")
    if expect_actor is not None and actor != expect_actor:
        raise WireError("bad_value", f"telemetry of actor {actor!r} arrived on the key of {expect_actor!r}")
    backend = _get(msg, "backend")
    if backend not in TELEMETRY_BACKENDS:
        raise WireError("bad_value", f"backend {str(backend)[:20]!r} is not one of {TELEMETRY_BACKENDS}")
    return Telemetry(
        actor=actor,
        backend=backend,
        episode=_int(msg, "episode"),
        step=_int(msg, "step", 0, _TEL_MAX_STEP),
        scenario=_int(msg, "scenario", -1, MAX_SCENES),
        version=_int(msg, "version"),
        t=_float(msg, "t", 0.0, 1e11),
        **{name: _tel_array(msg, name, bound) for name, bound in _TEL_BOUNDS.items()},
        depth=_array(msg, "depth", dtype="uint8", shape=(DEPTH_H, DEPTH_W)),
        action=_tel_array(msg, "action", 1.0 + 1e-6, 2),
        a_ref=_tel_array(msg, "a_ref", 1.0 + 1e-6, 2),
        g=_int(msg, "g", 0, 1),
        p=_float(msg, "p", 0.0, 1.0),
        reward=_float(msg, "reward", -_TEL_MAX_REWARD, _TEL_MAX_REWARD),
        interventions=_int(msg, "interventions", 0, _TEL_MAX_STEP),
    )
