"""The `expert_query` and `expert_reply` schemas (docs/architecture.md, "Wire"): an actor asks its expert
service about one step; the reply says whether the safety pilot takes over (g), with what probability (p), and
the expert's action (a_ref).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np

from iarl.wire.fields import (
    WireError,
    check_actor,
    encode_array,
    get_array,
    get_float,
    get_int,
    get_name,
    pack,
    unpack,
)
from iarl.wire.keys import NAME_RE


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
    return pack("expert_query", fields)


def decode_expert_query(data: Any, known_actors: Collection[str] | None = None) -> ExpertQuery:
    msg = unpack(data, "expert_query")
    actor = get_name(msg, "actor")
    check_actor(actor, known_actors)
    return ExpertQuery(
        actor=actor,
        query_id=get_int(msg, "query_id"),
        scenario=get_int(msg, "scenario"),
        step=get_int(msg, "step"),
        **{n: get_array(msg, n, dtype="float64", shape=(3,), finite=True) for n in ("pos", "vel", "att")},
    )


def encode_expert_reply(r: ExpertReply) -> bytes:
    a = np.asarray(r.a_ref, dtype=np.float32)
    if a.shape != (2,) or not np.isfinite(a).all() or np.abs(a).max() > 1.0:
        raise ValueError(f"a_ref must be 2 finite numbers in [-1, 1], got {a!r}")
    if int(r.g) not in (0, 1) or not 0.0 <= float(r.p) <= 1.0:
        raise ValueError(f"g must be 0 or 1 and p in [0, 1], got g={r.g}, p={r.p}")
    return pack(
        "expert_reply",
        {"query_id": int(r.query_id), "g": int(r.g), "a_ref": encode_array(a, "float32"), "p": float(r.p)},
    )


def decode_expert_reply(data: Any, query_id: int | None = None) -> ExpertReply:
    """`query_id`: the id the caller asked with; a reply to another query is `stale`."""
    msg = unpack(data, "expert_reply")
    qid = get_int(msg, "query_id")
    if query_id is not None and qid != query_id:
        raise WireError("stale", f"reply to query {qid}, expected {query_id}")
    a_ref = get_array(msg, "a_ref", dtype="float32", shape=(2,), finite=True)
    if np.abs(a_ref).max() > 1.0 + 1e-6:
        raise WireError("bad_value", f"a_ref {a_ref.tolist()} outside [-1, 1]")
    return ExpertReply(query_id=qid, g=get_int(msg, "g", 0, 1), a_ref=a_ref, p=get_float(msg, "p", 0.0, 1.0))
