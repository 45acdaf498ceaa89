"""The companion computer's depth image on Zenoh: what a camera process publishes for the MAVSDK actor.

Key: `iarl/<run>/depth/<actor>`. Payload: a msgpack map

    {"schema": "depth", "v": 1, "stamp": <float, seconds since the Unix epoch at capture>,
     "frame": <int, the camera's frame counter>,
     "depth": {"dtype": "float32", "shape": [30, 45], "data": <raw little-endian bytes>}}

with the depth in metres, row-major (H, W) = (30, 45), the 87 degree horizontal field of view of the
simulation's camera, looking along the body's forward axis. Holes (no return) must be filled by the camera
process (e.g. with the far clip, 10 m): non-finite or negative values are rejected. `stamp` is read against
this machine's clock, so the camera runs on the same computer as the actor (or a PTP/NTP-synchronised one).
The array goes through `iarl.wire.codec.encode_array` / `decode_array`, like every other array on the wire.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from iarl.config import DEPTH_H, DEPTH_W
from iarl.wire import keys
from iarl.wire.codec import WireError, decode_array, encode_array

SCHEMA, VERSION = "depth", 1
MAX_BYTES = 64 * 1024  # one 30 x 45 float32 image is 5.4 kB


@dataclass(frozen=True)
class DepthFrame:
    stamp: float  # capture time, Unix seconds
    frame: int
    depth: np.ndarray  # float32 (DEPTH_H, DEPTH_W), metres


def depth_key(run: str, actor: str) -> str:
    return f"{keys.run_prefix(run)}/depth/{keys.check_name(actor, 'actor name')}"


def encode_depth(stamp: float, frame: int, depth_m: Any) -> bytes:
    a = np.asarray(depth_m, dtype=np.float32)
    if a.shape != (DEPTH_H, DEPTH_W) or not np.isfinite(a).all() or (a < 0).any():
        raise ValueError(f"depth must be finite, non-negative metres of shape {(DEPTH_H, DEPTH_W)}")
    return msgpack.packb(
        {
            "schema": SCHEMA,
            "v": VERSION,
            "stamp": float(stamp),
            "frame": int(frame),
            "depth": encode_array(a, "float32"),
        },
        use_bin_type=True,
    )


def decode_depth(data: Any) -> DepthFrame:
    """Validate and decode a depth message; WireError (with a metric reason) on anything wrong."""
    buf = data.to_bytes() if type(data).__name__ == "ZBytes" else data
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise WireError("not_msgpack", f"payload is a {type(buf).__name__}, not bytes")
    if len(buf) > MAX_BYTES:
        raise WireError("oversized", f"depth message of {len(buf)} bytes is over {MAX_BYTES}")
    try:
        msg = msgpack.unpackb(
            buf,
            raw=False,
            max_bin_len=MAX_BYTES,
            max_str_len=64,
            max_array_len=8,
            max_map_len=16,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises ValueErrors and others on hostile input
        raise WireError("not_msgpack", f"{type(e).__name__}: {e}") from None
    if not isinstance(msg, dict) or msg.get("schema") != SCHEMA:
        raise WireError("bad_schema", "not a depth message")
    if msg.get("v") != VERSION:
        raise WireError("bad_version", f"depth version {str(msg.get('v'))[:16]} is not {VERSION}")
    for name in ("stamp", "frame", "depth"):
        if name not in msg:
            raise WireError("missing_field", f"depth message has no {name!r}")
    stamp, frame = msg["stamp"], msg["frame"]
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise WireError("bad_value", "stamp must be a finite number")
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise WireError("bad_value", "frame must be a non-negative integer")
    depth = decode_array(msg["depth"], "depth", dtype="float32", shape=(DEPTH_H, DEPTH_W), finite=True)
    if (depth < 0).any():
        raise WireError("bad_value", "depth has negative values")
    return DepthFrame(float(stamp), frame, depth)
