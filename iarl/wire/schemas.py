"""The table of wire schemas (docs/architecture.md, "Wire"): each schema's name and version, its byte limit,
the msgpack container limits its decoder applies, and the fields it has.

`iarl.wire.fields` packs and unpacks by these tables; the `msg_*` modules of `iarl.wire` encode and check each
schema's fields. A new schema is added here first: a schema without a `FIELDS` entry is refused at import.
"""

from __future__ import annotations

from iarl.trajectory import STEP_ARRAYS

MiB = 1024 * 1024

SCHEMA_VERSIONS: dict[str, int] = {
    "traj": 1,
    "weights": 1,
    "expert_query": 1,
    "expert_reply": 1,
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
    "eval": (256, 100_000, 64),
    "ack": (256, 20_000, 16),
    "grant_request": (256, 4, 16),
    "grant": (256, 4, 16),
    "episode": (256, 4, 16),
    "telemetry": (256, 8, 32),
}

# The fields of each schema besides "schema" and "v": name -> "scalar" (a number or a string: a map or an array
# there is refused before it is unpacked) or "container" (an array object, a map or a list). Any other field is
# `unknown_field`: unread data would otherwise cost memory and CPU without ever being counted.
_S, _C = "scalar", "container"
FIELDS: dict[str, dict[str, str]] = {
    "traj": {
        **dict.fromkeys(("actor", "episode", "seq", "version", "scenario", "t0"), _S),
        **dict.fromkeys(STEP_ARRAYS, _C),  # the chunk's per-step arrays (iarl.trajectory)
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
        **dict.fromkeys(("pos", "vel", "att", "depth", "action", "a_ref"), _C),
    },
}
if set(SCHEMA_VERSIONS) - set(
    FIELDS
):  # a new schema must say which fields it has, or every message is refused
    raise RuntimeError(f"schemas.FIELDS lacks the schemas {sorted(set(SCHEMA_VERSIONS) - set(FIELDS))}")
