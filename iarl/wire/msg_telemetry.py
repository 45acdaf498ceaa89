"""The `telemetry` schema: what one actor's drone is doing at one step, for the pilot console; the actor's
publisher is `iarl.wire.telemetry` (docs/architecture.md, "Wire").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from iarl.config import DEPTH_H, DEPTH_W
from iarl.wire.fields import (
    WireError,
    encode_array,
    get_array,
    get_field,
    get_float,
    get_int,
    get_name,
    pack,
    unpack,
)
from iarl.wire.keys import NAME_RE
from iarl.wire.msg_eval import MAX_SCENES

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
    return pack("telemetry", fields)


def _tel_array(msg: dict, name: str, bound: float, n: int = 3) -> np.ndarray:
    a = get_array(msg, name, dtype="float32", shape=(n,), finite=True)
    if np.abs(a).max(initial=0.0) > bound:
        raise WireError("bad_value", f"{name} {a.tolist()} outside +-{bound:g}")
    return a


def decode_telemetry(data: Any, expect_actor: str | None = None) -> Telemetry:
    """Decode and check a `telemetry` message. `expect_actor`: the actor the key names; another is `bad_value`."""
    msg = unpack(data, "telemetry")
    actor = get_name(msg, "actor")
    if expect_actor is not None and actor != expect_actor:
        raise WireError("bad_value", f"telemetry of actor {actor!r} arrived on the key of {expect_actor!r}")
    backend = get_field(msg, "backend")
    if backend not in TELEMETRY_BACKENDS:
        raise WireError("bad_value", f"backend {str(backend)[:20]!r} is not one of {TELEMETRY_BACKENDS}")
    return Telemetry(
        actor=actor,
        backend=backend,
        episode=get_int(msg, "episode"),
        step=get_int(msg, "step", 0, _TEL_MAX_STEP),
        scenario=get_int(msg, "scenario", -1, MAX_SCENES),
        version=get_int(msg, "version"),
        t=get_float(msg, "t", 0.0, 1e11),
        **{name: _tel_array(msg, name, bound) for name, bound in _TEL_BOUNDS.items()},
        depth=get_array(msg, "depth", dtype="uint8", shape=(DEPTH_H, DEPTH_W)),
        action=_tel_array(msg, "action", 1.0 + 1e-6, 2),
        a_ref=_tel_array(msg, "a_ref", 1.0 + 1e-6, 2),
        g=get_int(msg, "g", 0, 1),
        p=get_float(msg, "p", 0.0, 1.0),
        reward=get_float(msg, "reward", -_TEL_MAX_REWARD, _TEL_MAX_REWARD),
        interventions=get_int(msg, "interventions", 0, _TEL_MAX_STEP),
    )
