"""The small control schemas (docs/architecture.md, "Wire"): `ack` (the learner acknowledges an actor's
chunks by sequence number) and `grant_request` / `grant` (flow control, `iarl.flow`).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable
from dataclasses import dataclass
from typing import Any

from iarl.wire.fields import MAX_INT, WireError, check_actor, get_field, get_int, get_name, pack, unpack
from iarl.wire.keys import NAME_RE

MAX_ACK_RANGES = 10_000
MAX_ACK_SEQS = 1_000_000  # an ack may cover at most this many sequence numbers, so expanding it stays cheap


# --- ack ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ack:
    actor: str
    ranges: tuple[tuple[int, int], ...]  # sorted, disjoint, inclusive (lo, hi)

    def __contains__(self, seq: object) -> bool:
        return any(lo <= seq <= hi for lo, hi in self.ranges)  # type: ignore[operator]

    def __len__(self) -> int:
        return sum(hi - lo + 1 for lo, hi in self.ranges)

    def seqs(self) -> list[int]:
        """Every acknowledged sequence number (bounded by MAX_ACK_SEQS at decode)."""
        return [s for lo, hi in self.ranges for s in range(lo, hi + 1)]


def seq_ranges(seqs: Iterable[int]) -> list[tuple[int, int]]:
    """Sorted, merged inclusive ranges of a set of sequence numbers."""
    out: list[list[int]] = []
    for s in sorted(set(int(x) for x in seqs)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return [(lo, hi) for lo, hi in out]


def encode_ack(actor: str, seqs: Iterable[int]) -> bytes:
    """An `ack` v1 message; `seqs` go as a list whose items are a single seq or an inclusive [lo, hi] range."""
    if NAME_RE.fullmatch(actor) is None:
        raise ValueError(f"actor name {actor!r} is not valid")
    ranges = seq_ranges(seqs)
    if any(lo < 0 or hi > MAX_INT for lo, hi in ranges):
        raise ValueError("sequence numbers must lie in 0..2**63-1")
    if len(ranges) > MAX_ACK_RANGES or sum(hi - lo + 1 for lo, hi in ranges) > MAX_ACK_SEQS:
        raise ValueError(
            f"an ack holds at most {MAX_ACK_RANGES} ranges and {MAX_ACK_SEQS} seqs: send several"
        )
    return pack("ack", {"actor": actor, "seqs": [lo if lo == hi else [lo, hi] for lo, hi in ranges]})


def decode_ack(data: Any, known_actors: Collection[str] | None = None) -> Ack:
    msg = unpack(data, "ack")
    actor = get_name(msg, "actor")
    check_actor(actor, known_actors)
    items = get_field(msg, "seqs")
    if not isinstance(items, list) or len(items) > MAX_ACK_RANGES:
        raise WireError("bad_value", f"seqs must be a list of at most {MAX_ACK_RANGES} items")
    ranges = []
    for item in items:
        lo, hi = (item[0], item[1]) if isinstance(item, list) and len(item) == 2 else (item, item)
        if not all(_is_seq(x) for x in (lo, hi)) or lo > hi:
            raise WireError("bad_value", f"ack item {str(item)[:40]} is not a seq or an [lo, hi] range")
        ranges.append((lo, hi))
    merged = _merge(ranges)
    if sum(hi - lo + 1 for lo, hi in merged) > MAX_ACK_SEQS:
        raise WireError("oversized", f"ack covers more than {MAX_ACK_SEQS} sequence numbers")
    return Ack(actor=actor, ranges=tuple(merged))


def _is_seq(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= MAX_INT


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(ranges):
        if out and lo <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


# --- grant_request / grant (flow control, iarl.flow) ---------------------------------------------------------

GRANT_STATES = ("open", "wait")


@dataclass(frozen=True)
class GrantRequest:
    actor: str
    epoch: int  # the collection epoch the actor's count refers to (0 before its first grant)
    flown: int  # frames flown under this epoch's grants so far


@dataclass(frozen=True)
class Grant:
    epoch: int  # collection epoch: one per iteration of the learner
    version: int  # the weights version the granted frames must be flown with
    limit: int  # frames the actor may have flown in this epoch in all (a cumulative credit)
    state: str  # open: fly up to `limit`; wait: the learner wants no frames now, ask again shortly


def encode_grant_request(r: GrantRequest) -> bytes:
    if NAME_RE.fullmatch(r.actor) is None:
        raise ValueError(f"actor name {r.actor!r} is not valid")
    return pack("grant_request", {"actor": r.actor, "epoch": int(r.epoch), "flown": int(r.flown)})


def decode_grant_request(data: Any) -> GrantRequest:
    msg = unpack(data, "grant_request")
    return GrantRequest(
        actor=get_name(msg, "actor"), epoch=get_int(msg, "epoch"), flown=get_int(msg, "flown", 0, 2**40)
    )


def encode_grant(g: Grant) -> bytes:
    if g.state not in GRANT_STATES:
        raise ValueError(f"grant state {g.state!r} is not one of {GRANT_STATES}")
    return pack(
        "grant", {"epoch": int(g.epoch), "version": int(g.version), "limit": int(g.limit), "state": g.state}
    )


def decode_grant(data: Any) -> Grant:
    msg = unpack(data, "grant")
    state = get_field(msg, "state")
    if state not in GRANT_STATES:
        raise WireError("bad_value", f"grant state {str(state)[:20]!r} is not one of {GRANT_STATES}")
    return Grant(
        epoch=get_int(msg, "epoch"),
        version=get_int(msg, "version"),
        limit=get_int(msg, "limit", 0, 2**40),
        state=state,
    )
