"""The `expert_batch_query` and `expert_batch_reply` schemas (docs/architecture.md, "Wire"): an actor that flies
K drones (`iarl actor --envs K`) asks its expert service about the step of every drone that flies it in one
round trip, and the reply holds one decision (g, a_ref, p) per drone, in the query's order.

A drone is named by its `slot` (0..K-1 inside its actor): the expert keeps one simulated pilot per slot, so each
drone has its own pilot state, hold and draws, as K experts would.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np

from iarl.wire.fields import WireError, check_actor, encode_array, get_array, get_int, get_name, pack, unpack
from iarl.wire.keys import MAX_DRONES, NAME_RE


@dataclass
class ExpertBatchQuery:
    actor: str
    query_id: int
    slot: np.ndarray  # int32 (K,), distinct, in [0, MAX_DRONES)
    scenario: np.ndarray  # int32 (K,)
    step: np.ndarray  # int32 (K,), the step of each drone's episode
    pos: np.ndarray  # float64 (K, 3), world metres
    vel: np.ndarray  # float64 (K, 3), world m/s
    att: np.ndarray  # float64 (K, 3): roll, pitch, yaw (rad)

    def __len__(self) -> int:
        return len(self.slot)


@dataclass
class ExpertBatchReply:
    query_id: int
    slot: np.ndarray  # int32 (K,), as in the query
    g: np.ndarray  # uint8 (K,): 1 where the (simulated) safety pilot takes control
    a_ref: np.ndarray  # float32 (K, 2) in [-1, 1]
    p: np.ndarray  # float32 (K,): the gate's probability of intervention, in [0, 1]


def _check_slots(slot: np.ndarray, name: str = "slot") -> None:
    if not 1 <= len(slot) <= MAX_DRONES:
        raise WireError("bad_shape", f"{name}: {len(slot)} drones, want 1..{MAX_DRONES}")
    if slot.min() < 0 or slot.max() >= MAX_DRONES or len(np.unique(slot)) != len(slot):
        raise WireError("bad_value", f"{name}: slots must be distinct, in [0, {MAX_DRONES})")


def encode_expert_batch_query(q: ExpertBatchQuery) -> bytes:
    if NAME_RE.fullmatch(q.actor) is None:
        raise ValueError(f"actor name {q.actor!r} is not valid")
    k = len(q.slot)
    fields: dict[str, Any] = {"actor": q.actor, "query_id": int(q.query_id)}
    for name in ("slot", "scenario", "step"):
        a = np.asarray(getattr(q, name), np.int32)
        if a.shape != (k,):
            raise ValueError(f"{name} must hold {k} ints, got shape {a.shape}")
        fields[name] = encode_array(a, "int32")
    for name in ("pos", "vel", "att"):
        a = np.asarray(getattr(q, name), np.float64)
        if a.shape != (k, 3) or not np.isfinite(a).all():
            raise ValueError(f"{name} must be {k} x 3 finite numbers, got shape {a.shape}")
        fields[name] = encode_array(a, "float64")
    return pack("expert_batch_query", fields)


def decode_expert_batch_query(data: Any, known_actors: Collection[str] | None = None) -> ExpertBatchQuery:
    msg = unpack(data, "expert_batch_query")
    actor = get_name(msg, "actor")
    check_actor(actor, known_actors)
    slot = get_array(msg, "slot", dtype="int32", shape=(None,))
    _check_slots(slot)
    k = len(slot)
    ints = {n: get_array(msg, n, dtype="int32", shape=(k,)) for n in ("scenario", "step")}
    if ints["scenario"].min() < 0 or ints["step"].min() < 0:
        raise WireError("bad_value", "scenario and step must not be negative")
    return ExpertBatchQuery(
        actor=actor,
        query_id=get_int(msg, "query_id"),
        slot=slot,
        **ints,
        **{n: get_array(msg, n, dtype="float64", shape=(k, 3), finite=True) for n in ("pos", "vel", "att")},
    )


def encode_expert_batch_reply(r: ExpertBatchReply) -> bytes:
    k = len(r.slot)
    a = np.asarray(r.a_ref, np.float32)
    g = np.asarray(r.g, np.uint8)
    p = np.asarray(r.p, np.float32)
    if a.shape != (k, 2) or not np.isfinite(a).all() or np.abs(a).max() > 1.0:
        raise ValueError(f"a_ref must be {k} x 2 finite numbers in [-1, 1]")
    if g.shape != (k,) or g.max() > 1 or p.shape != (k,) or not ((p >= 0.0) & (p <= 1.0)).all():
        raise ValueError("g must be K values 0 or 1 and p K values in [0, 1]")
    return pack(
        "expert_batch_reply",
        {
            "query_id": int(r.query_id),
            "slot": encode_array(np.asarray(r.slot, np.int32), "int32"),
            "g": encode_array(g, "uint8"),
            "a_ref": encode_array(a, "float32"),
            "p": encode_array(p, "float32"),
        },
    )


def decode_expert_batch_reply(
    data: Any, query_id: int | None = None, slot: np.ndarray | None = None
) -> ExpertBatchReply:
    """`query_id`, `slot`: what the caller asked; a reply to another query is `stale`, one for other drones
    `bad_value`."""
    msg = unpack(data, "expert_batch_reply")
    qid = get_int(msg, "query_id")
    if query_id is not None and qid != query_id:
        raise WireError("stale", f"reply to query {qid}, expected {query_id}")
    got = get_array(msg, "slot", dtype="int32", shape=(None,))
    _check_slots(got)
    if slot is not None and not np.array_equal(got, np.asarray(slot, np.int32)):
        raise WireError("bad_value", "the reply's drones are not the query's")
    k = len(got)
    g = get_array(msg, "g", dtype="uint8", shape=(k,))
    if g.max() > 1:
        raise WireError("bad_value", "g must be 0 or 1")
    a_ref = get_array(msg, "a_ref", dtype="float32", shape=(k, 2), finite=True)
    if np.abs(a_ref).max() > 1.0 + 1e-6:
        raise WireError("bad_value", "a_ref outside [-1, 1]")
    p = get_array(msg, "p", dtype="float32", shape=(k,), finite=True)
    if not ((p >= 0.0) & (p <= 1.0)).all():
        raise WireError("bad_value", "p outside [0, 1]")
    return ExpertBatchReply(query_id=qid, slot=got, g=g, a_ref=a_ref, p=p)
