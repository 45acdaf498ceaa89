"""The table of wire schemas (docs/architecture.md, "Wire"): each schema's name and version, its byte limit,
the msgpack container limits its decoder applies, and the fields it has.

`iarl.wire.fields` packs and unpacks by these tables; the `msg_*` modules of `iarl.wire` encode and check each
schema's fields. A new schema is added here first: a schema without a `FIELDS` entry is refused at import.
"""

from __future__ import annotations

from dataclasses import dataclass

from iarl.trajectory import STEP_ARRAYS

MiB = 1024 * 1024

SCHEMA_VERSIONS: dict[str, int] = {
    "traj": 1,
    "weights": 1,
    "expert_query": 1,
    "expert_reply": 1,
    # the K drones of one actor (`iarl actor --envs K`) in one round trip (iarl.wire.msg_expert_batch)
    "expert_batch_query": 1,
    "expert_batch_reply": 1,
    "eval": 1,
    "ack": 1,
    "grant_request": 1,
    "grant": 1,
    "episode": 1,  # how a training episode ended (iarl.wire.msg_episode)
    "telemetry": 1,  # encoded and checked in iarl.wire.msg_telemetry, published by iarl.wire.telemetry
}

# Whole-message byte limits. A chunk is ~0.3 MB (25 depth frames + 24 frames of window context); weights of the
# paper's nets are ~2 MB. The limits leave an order of magnitude of room and still bound what a peer can make us
# allocate.
MAX_BYTES: dict[str, int] = {
    "traj": 4 * MiB,
    "weights": 64 * MiB,
    "expert_query": 4096,
    "expert_reply": 4096,
    "expert_batch_query": 16 * 1024,  # 64 drones of 9 float64 and 2 int32: ~5 KB
    "expert_batch_reply": 8 * 1024,
    "eval": 1 * MiB,
    "ack": 256 * 1024,
    "grant_request": 1024,
    "grant": 1024,
    "episode": 1024,  # ten numbers and a name
    "telemetry": 16 * 1024,  # one 45 x 30 uint8 depth image and a few numbers: ~1.8 KB
}

# Per-schema msgpack container limits: (max_str_len, max_array_len, max_map_len).
CONTAINER_LIMITS: dict[str, tuple[int, int, int]] = {
    "traj": (256, 16, 64),
    "weights": (256, 16, 4096),
    "expert_query": (256, 16, 32),
    "expert_reply": (256, 16, 32),
    "expert_batch_query": (256, 16, 32),
    "expert_batch_reply": (256, 16, 32),
    "eval": (256, 100_000, 64),
    "ack": (256, 20_000, 16),
    "grant_request": (256, 4, 16),
    "grant": (256, 4, 16),
    "episode": (256, 4, 16),
    "telemetry": (256, 8, 32),
}

# What each field of a schema holds, so that `iarl.wire.fields.unpack` walks a field's raw msgpack by it and
# refuses a value of the wrong build, or a container with more elements than the field can ever need, before
# anything of it is built. A bound per field, not only msgpack's per-container limits: a 16-item limit still
# lets a tree of 16-item lists nest 3 M small ints into 3.9 MB, and building that tree to refuse it cost 0.4-0.7 s
# where an accepted chunk costs 0.35 ms.
SCALAR = "scalar"  # a number, a string (at most the schema's max_str_len), a short binary, nil or a bool
ARRAY = "array"  # an array object {"dtype", "shape", "data"} (iarl.wire.fields.decode_array)


@dataclass(frozen=True)
class ListOf:
    """A list of at most `max_len` items of kind `item`; a longer one is refused with `reason`."""

    item: FieldKind
    max_len: int
    reason: str = "oversized"


@dataclass(frozen=True)
class MapOf:
    """A map of at most `max_len` string keys to values of kind `value`."""

    value: FieldKind
    max_len: int


FieldKind = str | ListOf | MapOf

# Limits of the few fields that are neither scalars nor array objects; each decoder checks the same numbers
# (tests/test_poison.py holds them equal).
MAX_TENSORS = 4096  # weights: tensors of one model
MAX_SERIES = 64  # eval: per-scene series
MAX_SERIES_LEN = 100_000  # eval: values of one series, iarl.wire.msg_eval.MAX_SCENES
MAX_ACK_ITEMS = 10_000  # ack: seqs or [lo, hi] ranges, iarl.wire.msg_control.MAX_ACK_RANGES

# The fields of each schema besides "schema" and "v" (themselves scalars). Any other field is `unknown_field`:
# unread data would otherwise cost memory and CPU without ever being counted.
_S, _A = SCALAR, ARRAY
FIELDS: dict[str, dict[str, FieldKind]] = {
    "traj": {
        **dict.fromkeys(("actor", "episode", "seq", "version", "scenario", "t0"), _S),
        **dict.fromkeys(STEP_ARRAYS, _A),  # the chunk's per-step arrays (iarl.trajectory)
        **dict.fromkeys(("next_depth", "next_features", "state", "context_depth", "context_features"), _A),
    },
    # run and sig: the learner's Ed25519 signature over (run, version, hash), see `weights_signed_bytes`
    "weights": {"version": _S, "hash": _S, "tensors": MapOf(_A, MAX_TENSORS), "run": _S, "sig": _S},
    "expert_query": {
        **dict.fromkeys(("actor", "query_id", "scenario", "step"), _S),
        "pos": _A,
        "vel": _A,
        "att": _A,
    },
    "expert_reply": {"query_id": _S, "g": _S, "p": _S, "a_ref": _A},
    "expert_batch_query": {
        **dict.fromkeys(("actor", "query_id"), _S),
        **dict.fromkeys(("slot", "scenario", "step", "pos", "vel", "att"), _A),
    },
    "expert_batch_reply": {"query_id": _S, **dict.fromkeys(("slot", "g", "p", "a_ref"), _A)},
    "eval": {
        **dict.fromkeys(
            ("version", "n_scenes", "r_nt", "r_iat", "ir", "collision_rate_nt", "success_rate_nt"), _S
        ),
        "per_scene": MapOf(ListOf(_S, MAX_SERIES_LEN), MAX_SERIES),
    },
    # an item is a seq (a scalar) or an inclusive [lo, hi] range
    "ack": {"actor": _S, "seqs": ListOf(ListOf(_S, 2, "bad_value"), MAX_ACK_ITEMS, "bad_value")},
    "grant_request": dict.fromkeys(("actor", "epoch", "flown"), _S),
    "grant": dict.fromkeys(("epoch", "version", "limit", "state"), _S),
    "episode": dict.fromkeys(
        (
            "actor",
            "episode",
            "version",
            "scenario",
            "steps",
            "interventions",
            "collision",
            "success",
            "kept",
            "reward",
        ),
        _S,
    ),
    "telemetry": {
        **dict.fromkeys(("actor", "backend", "episode", "step", "scenario", "version", "t"), _S),
        **dict.fromkeys(("g", "p", "reward", "interventions"), _S),
        **dict.fromkeys(("pos", "vel", "att", "depth", "action", "a_ref"), _A),
    },
}
if set(SCHEMA_VERSIONS) - set(
    FIELDS
):  # a new schema must say which fields it has, or every message is refused
    raise RuntimeError(f"schemas.FIELDS lacks the schemas {sorted(set(SCHEMA_VERSIONS) - set(FIELDS))}")


def _valid_kind(kind: object) -> bool:
    if isinstance(kind, ListOf):
        return _valid_kind(kind.item)
    if isinstance(kind, MapOf):
        return _valid_kind(kind.value)
    return kind in (SCALAR, ARRAY)


# a kind the walk of iarl.wire.fields does not know would refuse every message of its schema, as garbage
_bad_kinds = sorted(f"{s}.{f}" for s, fs in FIELDS.items() for f, k in fs.items() if not _valid_kind(k))
if _bad_kinds:
    raise RuntimeError(f"schemas.FIELDS has fields of no known kind: {_bad_kinds}")
