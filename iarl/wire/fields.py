"""Framing and field validators of the wire codec (docs/architecture.md, "Wire"): msgpack maps with a schema
name, a version and typed fields.

Every message is `{"schema": <name>, "v": <int>, ...fields}`; a numpy array is `{"dtype", "shape", "data"}`
with the raw little-endian bytes, and only the dtypes of `DTYPES` are accepted. Nothing is ever unpickled.

A decoder trusts nothing: before unpacking it bounds the payload size of its schema, msgpack itself is told the
largest string, binary, array and map it may build (so a 10-byte message cannot ask for a 4 GiB allocation), the
top-level map is read one field at a time and each field's raw msgpack is walked by what the schema says it holds
(`FIELDS`: a scalar, an array object, a list or map of a bounded size), so an unknown field, a container where a
number belongs, or a list longer or deeper than the field can hold is refused before any of it is built and the
read stops there: a rejection costs what an acceptance does. Every field is then checked for type, range, dtype,
shape and finiteness; a chunk's values must lie where the environment and the policy can put them
(`iarl.trajectory.ChunkLimits`). Any failure raises `WireError`, whose `reason` is a short stable label for the
rejection metric (`iarl.metrics.Rejections`).

The per-schema tables (versions, byte and container limits, `FIELDS`) are `iarl.wire.schemas`; each schema's
encoder and decoder is in a `msg_*` module of `iarl.wire`, built from the helpers here: `pack`, `unpack`,
`get_field`, `get_int`, `get_float`, `get_name`, `get_array`, `number`, `check_actor`, `encode_array` and
`decode_array`; error messages describe received values with `describe` (a type and a length), never in full.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from typing import Any

import msgpack
import numpy as np

from iarl.wire.keys import NAME_RE
from iarl.wire.schemas import (
    ARRAY,
    CONTAINER_LIMITS,
    FIELDS,
    MAX_BYTES,
    SCALAR,
    SCHEMA_VERSIONS,
    FieldKind,
    ListOf,
    MapOf,
)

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
    "duplicate",  # a message received before (an episode end reported twice; chunks count theirs apart)
    "stale",  # older than the receiver accepts (weights version, policy lag, a reply to another query)
    "unsigned",  # weights without a signature where the receiver holds the learner's public key
    "bad_signature",  # weights whose signature does not verify with the learner's public key
    "wrong_run",  # weights signed for another run
    "version_jump",  # a weights version too far ahead of the one the receiver holds (iarl.wire.weights_client)
    "short_chunk",  # a chunk shorter than SEQ_LEN beyond what cuts and episode ends explain (learner Ingest)
)

_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))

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
MAX_INT = 2**63 - 1


class WireError(ValueError):
    """A rejected message. `reason` is one of `REASONS` (a metric label); `detail` says what exactly."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self) -> tuple:
        return (WireError, (self.reason, self.detail))


# --- low-level helpers -------------------------------------------------------------------------------------------


def pack(schema: str, fields: Mapping[str, Any]) -> bytes:
    """A `schema` message of `fields`; raises ValueError at the sender when it is over the schema's byte limit."""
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


_BIN_HEADER = {0xC4: 1, 0xC5: 2, 0xC6: 4}  # bin8/16/32: the size of the length that follows


def describe(x: Any) -> str:
    """A short description of a received value for an error message, never its whole text: the message is
    logged and kept, and turning a 4 MB value into a string to cut it to 80 characters costs what building it did.
    """
    if x is None or isinstance(x, (bool, int, float)):
        text = repr(x)
        return text if len(text) <= 32 else text[:29] + "..."
    if isinstance(x, str):
        return repr(x[:32]) + ("..." if len(x) > 32 else "")
    if isinstance(x, (bytes, bytearray, memoryview)):
        return f"{len(x)} bytes"
    if isinstance(x, (list, tuple)):
        return f"a list of {len(x)}"
    if isinstance(x, dict):
        return f"a map of {len(x)}"
    return f"a {type(x).__name__}"


def _header_name(b: int) -> str:  # what a container header announces, for messages
    return "a map" if _is_map(b) else "a list"


class _Reader:
    """Walks one message's raw msgpack by the kinds of `iarl.wire.schemas.FIELDS`: every container's header is
    read and its element count checked against the field's own bound before any of it is unpacked, and the walk
    descends only as deep as the kind does, so a field can never cost more than the most the schema allows it.
    """

    def __init__(self, unpacker: msgpack.Unpacker, buf: bytes | bytearray | memoryview, max_str: int) -> None:
        self.u = unpacker
        self.buf = buf
        self.max_str = max_str

    def peek(self) -> int:
        pos = self.u.tell()
        if pos >= len(self.buf):
            raise msgpack.OutOfData
        return self.buf[pos]

    def read(self, kind: FieldKind, name: str) -> Any:
        if kind == SCALAR:
            return self.scalar(name)
        if kind == ARRAY:
            return self.array_object(name)
        b = self.peek()
        if not _is_container(b):
            return self.u.unpack()  # a scalar where a list or map belongs: the decoder names what it wanted
        if isinstance(kind, ListOf):
            if _is_map(b):
                raise WireError("bad_value", f"{name} must be a list, got a map")
            n = self.u.read_array_header()
            if n > kind.max_len:
                raise WireError(kind.reason, f"{name}: a list of {n} items, at most {kind.max_len}")
            if kind.item == SCALAR:
                # the long lists (eval's series, ack's seqs): one call per item, no descent
                return [self.scalar(name) for _ in range(n)]
            return [self.read(kind.item, name) for _ in range(n)]
        if isinstance(kind, MapOf):
            if not _is_map(b):
                raise WireError("bad_value", f"{name} must be a map, got a list")
            n = self.u.read_map_header()  # read_map_header does not apply max_map_len itself
            if n > kind.max_len:
                raise WireError("oversized", f"{name}: a map of {n} entries, at most {kind.max_len}")
            out = {}
            for _ in range(n):
                key = self.key(name)
                out[key] = self.read(kind.value, f"{name}[{key[:64]!r}]")
            return out
        raise TypeError(f"unknown field kind {kind!r}")  # a mistake in iarl.wire.schemas, not in the message

    def scalar(self, name: str, reason: str = "bad_value") -> Any:
        b = self.peek()
        if _is_container(b):
            raise WireError(reason, f"{name} must be a number or a string, got {_header_name(b)}")
        size = _BIN_HEADER.get(b)
        if size is not None:
            # only an array object's data is a long binary (the schema's byte limit bounds that one)
            pos = self.u.tell() + 1
            n = int.from_bytes(self.buf[pos : pos + size], "big")
            if n > self.max_str:
                raise WireError(reason, f"{name} is a binary of {n} bytes, at most {self.max_str} here")
        return self.u.unpack()

    def key(self, name: str) -> str:
        if not _is_str(self.peek()):
            raise WireError("bad_value", f"{name}: a map key is not a string")
        return self.u.unpack()

    def array_object(self, name: str) -> Any:
        b = self.peek()
        if not _is_container(b):
            return self.u.unpack()  # decode_array refuses it as "not an array"
        if not _is_map(b):
            raise WireError("bad_value", f"{name} is not an array ({{dtype, shape, data}}), got a list")
        n = self.u.read_map_header()
        if n > len(_ARRAY_KEYS):
            raise WireError("unknown_field", f"{name}: array object of {n} entries, only dtype, shape, data")
        obj: dict[str, Any] = {}
        for _ in range(n):
            key = self.key(name)
            if key not in _ARRAY_KEYS:
                raise WireError("unknown_field", f"{name}: array object has unknown field {key[:32]!r}")
            b = self.peek()
            if key == "data":
                if _is_container(b):
                    raise WireError("bad_value", f"{name}: data is not binary, got {_header_name(b)}")
                obj[key] = self.u.unpack()  # bounded by max_bin_len, the schema's byte limit
            elif key == "dtype":
                obj[key] = self.scalar(f"{name}: dtype", "bad_dtype")
            elif not _is_container(b):  # a shape that is no list: decode_array refuses it
                obj[key] = self.scalar(f"{name}: shape", "bad_shape")
            elif _is_map(b):
                raise WireError("bad_shape", f"{name}: shape is a map, not a list of sizes")
            else:
                ndim = self.u.read_array_header()
                if ndim > _MAX_NDIM:
                    raise WireError("bad_shape", f"{name}: shape of {ndim} sizes, at most {_MAX_NDIM}")
                obj[key] = [self.scalar(f"{name}: a shape size", "bad_shape") for _ in range(ndim)]
        return obj


def unpack(data: Any, schema: str) -> dict:
    """The top-level map of a `schema` message, read within that schema's limits and fields (or WireError).

    The map is read one field at a time and each known field is walked by its kind (`FIELDS`, `_Reader`), so a
    rejection costs about what an acceptance does: the first field that is unknown, repeated, or of the wrong
    build ends the read at once, nothing after it is parsed. Its reason is its own once the message's schema
    name has been read; a field refused before that is `bad_schema`, as nothing says what the map is (every
    encoder here writes the schema and version first).
    """
    buf = _as_bytes(data)
    limit = MAX_BYTES[schema]
    if len(buf) > limit:
        raise WireError("oversized", f"{schema} message of {len(buf)} bytes is over the {limit}-byte limit")
    if len(buf) == 0:
        raise WireError("not_msgpack", "empty payload")
    max_str, max_array, max_map = CONTAINER_LIMITS[schema]
    fields = FIELDS[schema]
    version = SCHEMA_VERSIONS[schema]
    # msgpack's own limits stay as a second bound under the walk of _Reader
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
    reader = _Reader(unpacker, buf, max_str)
    msg: dict[str, Any] = {}
    schema_ok = False
    bad_version: WireError | None = None  # a wrong version read before the schema name: schema comes first

    def refuse(e: WireError) -> WireError:
        if schema_ok:
            return e
        return WireError("bad_schema", f"before its schema name, the message has {e.reason}: {e.detail}")

    try:
        unpacker.feed(buf)
        if not _is_map(buf[0]):
            if _is_container(buf[0]):
                # a list is no message whatever it holds: refused unwalked, as it may be a tree
                raise WireError("bad_schema", "message is a msgpack list, not a map")
            # a scalar (skipped in O(1), never built) or garbage: tell the two apart
            unpacker.skip()
            if unpacker.tell() != len(buf):
                raise WireError("not_msgpack", "trailing data after the msgpack object")
            raise WireError("bad_schema", "message is not a msgpack map")
        n = unpacker.read_map_header()
        if n > max_map:  # read_map_header does not apply max_map_len itself
            raise WireError("oversized", f"{schema}: {n} fields, at most {max_map}")
        for _ in range(n):
            if not _is_str(reader.peek()):
                raise WireError("not_msgpack", "a message field name is not a string")
            name = unpacker.unpack()
            if name in msg:
                raise refuse(WireError("bad_value", f"field {name[:64]!r} appears twice"))
            kind = SCALAR if name in ("schema", "v") else fields.get(name)
            if kind is None:  # refused for its name: its value is never parsed, let alone built
                raise refuse(
                    WireError("unknown_field", f"{schema} message has an unknown field {name[:64]!r}")
                )
            try:
                msg[name] = value = reader.read(kind, name)
            except WireError as e:
                raise refuse(e) from None
            if name == "schema":
                if value != schema:
                    raise WireError("bad_schema", f"expected schema {schema!r}, got {describe(value)}")
                schema_ok = True
                if bad_version is not None:
                    raise bad_version
            elif name == "v" and (not isinstance(value, int) or isinstance(value, bool) or value != version):
                bad_version = WireError("bad_version", f"{schema} version {describe(value)} is not {version}")
                if schema_ok:
                    raise bad_version
        if unpacker.tell() != len(buf):
            raise WireError("not_msgpack", "trailing data after the msgpack map")
    except WireError:
        raise
    except Exception as e:
        raise _msgpack_error(e, schema) from None
    if not schema_ok:
        raise WireError("bad_schema", f"expected schema {schema!r}, got none")
    if "v" not in msg:
        raise WireError("bad_version", f"{schema} message has no version, want {version}")
    return msg


def get_field(msg: dict, name: str) -> Any:
    if name not in msg:
        raise WireError("missing_field", f"{msg.get('schema')} message has no {name!r}")
    return msg[name]


def get_int(msg: dict, name: str, lo: int = 0, hi: int = MAX_INT) -> int:
    x = get_field(msg, name)
    if not isinstance(x, int) or isinstance(x, bool):
        raise WireError("bad_value", f"{name} must be an integer, got {type(x).__name__}")
    if not lo <= x <= hi:
        raise WireError("bad_value", f"{name}={x} outside {lo}..{hi}")
    return x


def number(x: Any, name: str, lo: float | None = None, hi: float | None = None) -> float:
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        raise WireError("bad_value", f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise WireError("non_finite", f"{name} is {x}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise WireError("bad_value", f"{name}={x} outside [{lo}, {hi}]")
    return x


def get_float(msg: dict, name: str, lo: float | None = None, hi: float | None = None) -> float:
    return number(get_field(msg, name), name, lo, hi)


def get_name(msg: dict, name: str) -> str:
    x = get_field(msg, name)
    if not isinstance(x, str) or NAME_RE.fullmatch(x) is None:
        raise WireError("bad_value", f"{name} {describe(x)} is not a valid name ([A-Za-z0-9_-]{{1,64}})")
    return x


def check_actor(actor: str, known_actors: Collection[str] | None) -> None:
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
        extra = sorted(describe(k) for k in list(obj.keys() - _ARRAY_KEYS)[:3])
        raise WireError("unknown_field", f"{name}: array object has unknown field(s) {extra[:3]}")
    dt, shp, raw = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dt, str) or dt not in DTYPES:
        raise WireError("bad_dtype", f"{name}: dtype {describe(dt)} is not one of {', '.join(DTYPES)}")
    allowed = (dtype,) if isinstance(dtype, str) else dtype
    if allowed is not None and dt not in allowed:
        raise WireError("bad_dtype", f"{name}: dtype {dt}, want {' or '.join(allowed)}")
    if (
        not isinstance(shp, list)
        or len(shp) > _MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 2**31 for d in shp)
    ):
        raise WireError(
            "bad_shape", f"{name}: shape {describe(shp)} is not a list of at most {_MAX_NDIM} sizes"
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


def get_array(msg: dict, name: str, **kw: Any) -> np.ndarray:
    return decode_array(get_field(msg, name), name, **kw)
