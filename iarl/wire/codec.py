"""Messages on the wire: msgpack maps with a schema name, a version and typed fields (docs/architecture.md,
"Wire").

This module is the codec's one public face: every name below is re-exported from the module that has it, so
callers import `iarl.wire.codec` (or `from iarl.wire import codec`) and never need to know the split.

- `iarl.wire.schemas`: the table of schemas: `SCHEMA_VERSIONS`, the byte limits `MAX_BYTES`, msgpack container
  limits and each schema's `FIELDS`.
- `iarl.wire.fields`: framing and validators: `WireError` and its `REASONS`, the allowed `DTYPES`, packing,
  bounded field-by-field unpacking, the field checks, `encode_array` / `decode_array`.
- `iarl.wire.msg_chunk`: `traj`, a trajectory chunk (`encode_chunk`, `decode_chunk`).
- `iarl.wire.msg_weights`: `weights`, with the content hash and the signed bytes (`Weights`, `weights_hash`,
  `weights_signed_bytes`, `encode_weights`, `decode_weights`).
- `iarl.wire.msg_expert`: `expert_query` / `expert_reply` (`ExpertQuery`, `ExpertReply`).
- `iarl.wire.msg_expert_batch`: `expert_batch_query` / `expert_batch_reply`, the K drones of one actor in one
  round trip (`ExpertBatchQuery`, `ExpertBatchReply`).
- `iarl.wire.msg_eval`: `eval`, one evaluation's results (`EvalResult`).
- `iarl.wire.msg_episode`: `episode`, how one training episode ended, kept or dropped (`EpisodeEnd`).
- `iarl.wire.msg_control`: `ack` (`Ack`, `seq_ranges`) and flow control's `grant_request` / `grant`.
- `iarl.wire.msg_telemetry`: `telemetry`, what one drone is doing (`Telemetry`); published by
  `iarl.wire.telemetry`.
"""

from __future__ import annotations

from iarl.wire import fields as _fields
from iarl.wire import schemas as _schemas
from iarl.wire.fields import DTYPES, REASONS, WireError, decode_array, encode_array
from iarl.wire.keys import NAME_RE
from iarl.wire.msg_chunk import decode_chunk, encode_chunk
from iarl.wire.msg_control import (
    GRANT_STATES,
    MAX_ACK_RANGES,
    MAX_ACK_SEQS,
    Ack,
    Grant,
    GrantRequest,
    decode_ack,
    decode_grant,
    decode_grant_request,
    encode_ack,
    encode_grant,
    encode_grant_request,
    seq_ranges,
)
from iarl.wire.msg_episode import EpisodeEnd, decode_episode, encode_episode
from iarl.wire.msg_eval import MAX_SCENES, EvalResult, decode_eval, encode_eval
from iarl.wire.msg_expert import (
    ExpertQuery,
    ExpertReply,
    decode_expert_query,
    decode_expert_reply,
    encode_expert_query,
    encode_expert_reply,
)
from iarl.wire.msg_expert_batch import (
    ExpertBatchQuery,
    ExpertBatchReply,
    decode_expert_batch_query,
    decode_expert_batch_reply,
    encode_expert_batch_query,
    encode_expert_batch_reply,
)
from iarl.wire.msg_telemetry import TELEMETRY_BACKENDS, Telemetry, decode_telemetry, encode_telemetry
from iarl.wire.msg_weights import (
    SIG_BYTES,
    TENSOR_NAME_CHARS,
    WEIGHTS_SIG_CONTEXT,
    Weights,
    decode_weights,
    encode_weights,
    weights_hash,
    weights_signed_bytes,
)
from iarl.wire.schemas import FIELDS, MAX_BYTES, SCHEMA_VERSIONS, MiB

# The helpers' names from before the split, for code that builds or reads raw messages (`codec._pack`).
_pack = _fields.pack
_unpack = _fields.unpack
_get = _fields.get_field
_int = _fields.get_int
_number = _fields.number
_float = _fields.get_float
_name = _fields.get_name
_check_actor = _fields.check_actor
_array = _fields.get_array
_MAX_INT = _fields.MAX_INT
_CONTAINER_LIMITS = _schemas.CONTAINER_LIMITS

__all__ = [
    "DTYPES",
    "FIELDS",
    "GRANT_STATES",
    "MAX_ACK_RANGES",
    "MAX_ACK_SEQS",
    "MAX_BYTES",
    "MAX_SCENES",
    "NAME_RE",
    "REASONS",
    "SCHEMA_VERSIONS",
    "SIG_BYTES",
    "TELEMETRY_BACKENDS",
    "TENSOR_NAME_CHARS",
    "WEIGHTS_SIG_CONTEXT",
    "Ack",
    "EpisodeEnd",
    "EvalResult",
    "ExpertBatchQuery",
    "ExpertBatchReply",
    "ExpertQuery",
    "ExpertReply",
    "Grant",
    "GrantRequest",
    "MiB",
    "Telemetry",
    "Weights",
    "WireError",
    "decode_ack",
    "decode_array",
    "decode_chunk",
    "decode_episode",
    "decode_eval",
    "decode_expert_batch_query",
    "decode_expert_batch_reply",
    "decode_expert_query",
    "decode_expert_reply",
    "decode_grant",
    "decode_grant_request",
    "decode_telemetry",
    "decode_weights",
    "encode_ack",
    "encode_array",
    "encode_chunk",
    "encode_episode",
    "encode_eval",
    "encode_expert_batch_query",
    "encode_expert_batch_reply",
    "encode_expert_query",
    "encode_expert_reply",
    "encode_grant",
    "encode_grant_request",
    "encode_telemetry",
    "encode_weights",
    "seq_ranges",
    "weights_hash",
    "weights_signed_bytes",
]
