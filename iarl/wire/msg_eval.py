"""The `eval` schema: one evaluation of a weights version, the paper's two tests (no-takeover and
intervention-aided) with optional per-scene series (docs/architecture.md, "Wire").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from iarl.wire.fields import WireError, get_float, get_int, number, pack, unpack
from iarl.wire.keys import NAME_RE

MAX_SCENES = 100_000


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
    return pack("eval", fields)


def decode_eval(data: Any) -> EvalResult:
    msg = unpack(data, "eval")
    n = get_int(msg, "n_scenes", 1, MAX_SCENES)
    values = {name: get_float(msg, name) for name in _EVAL_FLOATS}
    values.update({name: get_float(msg, name, 0.0, 1.0) for name in _EVAL_RATES})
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
        per_scene[key] = [number(x, f"per_scene[{key}]") for x in series]
    return EvalResult(version=get_int(msg, "version"), n_scenes=n, per_scene=per_scene, **values)
