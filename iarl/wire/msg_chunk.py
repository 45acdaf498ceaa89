"""The `traj` schema: one trajectory chunk (`iarl.trajectory.Chunk`) on the wire (docs/architecture.md,
"Wire").

The encoder runs `Chunk.check` first, so a bad chunk fails at its source; the decoder checks every field, then
`Chunk.check(hidden, limits)` against the physical bounds of `iarl.trajectory.ChunkLimits`.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN
from iarl.trajectory import STEP_ARRAYS, Chunk, ChunkError, ChunkLimits
from iarl.wire.fields import WireError, check_actor, encode_array, get_array, get_int, get_name, pack, unpack
from iarl.wire.keys import NAME_RE

_CHUNK_INTS = ("episode", "seq", "version", "scenario", "t0")
# step arrays added to traj v1 after it shipped: a chunk spooled by an older actor (a drone's spool on disk)
# lacks them and gets the Chunk's default (`sampled`: every step the policy flew drew its own action)
OPTIONAL_STEP_ARRAYS = frozenset({"sampled"})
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
    return pack("traj", fields)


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
    msg = unpack(data, "traj")
    actor = get_name(msg, "actor")
    check_actor(actor, known_actors)
    if expect_actor is not None and actor != expect_actor:
        raise WireError("bad_value", f"chunk of actor {actor!r} arrived on the key of actor {expect_actor!r}")
    ints = {name: get_int(msg, name) for name in _CHUNK_INTS}
    if min_version is not None and ints["version"] < min_version:
        raise WireError("stale", f"chunk of weights version {ints['version']} is older than {min_version}")
    # Finiteness of the step arrays, next observation and state is left to Chunk.check (mapped to non_finite)
    # below, so the big arrays are scanned once.
    reward = get_array(msg, "reward", dtype="float32")
    t = reward.shape[0] if reward.ndim == 1 else -1
    if not 1 <= t <= SEQ_LEN:
        raise WireError("bad_shape", f"reward: shape {reward.shape}, want (T,) with T in 1..{SEQ_LEN}")
    arrays: dict[str, np.ndarray] = {"reward": reward}
    for name, (dtype, shape) in STEP_ARRAYS.items():
        if name == "reward" or (name in OPTIONAL_STEP_ARRAYS and name not in msg):
            continue
        want = tuple(t if d == "T" else d for d in shape)
        arrays[name] = get_array(msg, name, dtype=dtype, shape=want)
    arrays["next_depth"] = get_array(msg, "next_depth", dtype="float32", shape=(DEPTH_H, DEPTH_W))
    arrays["next_features"] = get_array(msg, "next_features", dtype="float32", shape=(N_FEATURES,))
    state = get_array(msg, "state", dtype="float32", shape=(None, None))
    # chunk mode: (4, hidden); window mode carries no state, (0, anything)
    if state.shape[0] not in (0, 4) or (
        state.shape[0] == 4 and hidden is not None and state.shape[1] != hidden
    ):
        want = "(0, *) or (4, " + ("*" if hidden is None else str(hidden)) + ")"
        raise WireError("bad_shape", f"state: shape {state.shape}, want {want}")
    arrays["state"] = state
    ctx = get_array(msg, "context_depth", dtype="float32", shape=(None, DEPTH_H, DEPTH_W), finite=True)
    if ctx.shape[0] > SEQ_LEN - 1:
        raise WireError("bad_shape", f"context_depth: {ctx.shape[0]} frames, at most {SEQ_LEN - 1}")
    arrays["context_depth"] = ctx
    arrays["context_features"] = get_array(
        msg, "context_features", dtype="float32", shape=(ctx.shape[0], N_FEATURES), finite=True
    )
    chunk = Chunk(actor=actor, **ints, **arrays)
    try:
        chunk.check(hidden, limits)
    except ChunkError as e:  # the contract of iarl.trajectory: its reason is one of REASONS
        raise WireError(e.reason, e.detail) from None
    except ValueError as e:
        # not one of check's own (numpy's, say): its text is no contract, so it is cut short
        raise WireError("bad_value", str(e)[:200]) from None
    return chunk
