"""The simulated actor's expert client over Zenoh: one query a step for every drone of the actor that flies it.

A single drone (and any step where only slot 0 flies) asks with the `expert_query` schema, which every expert
service answers, the pilot console included; K drones ask with `expert_batch_query` (iarl.wire.msg_expert_batch),
so the round trip through the router, the service's wake-up and G's prediction are paid once a step, not K
times. If the expert does not answer by the deadline the drones hold (the simulation does not advance) and,
past `wait_s`, the actor stops with an error: it never flies unsupervised in the modes that need an expert.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence

import numpy as np

from iarl.expert.expert import Decision
from iarl.sim.env import Privileged
from iarl.wire.pair_key import tag

log = logging.getLogger("actor")


class ExpertAbsent(RuntimeError):
    """The expert has not answered for the actor's whole wait: the actor stops rather than fly unsupervised."""


class RemoteExpert:
    """`decide(slots, privs)`: the expert service's decisions for the drones in `slots`, in order."""

    def __init__(
        self,
        session,
        run: str,
        actor: str,
        timeout_s: float,
        wait_s: float,
        stop: threading.Event,
        m,
        pair_key: bytes | None = None,
    ) -> None:
        """`pair_key`: the key this actor shares with its expert service (iarl.wire.pair_key); every query is
        tagged with it."""
        from iarl.wire import keys

        self.pair_key = pair_key
        self.session, self.actor, self.key = session, actor, keys.expert(run, actor)
        self.timeout_s, self.wait_s, self.stop, self.m = timeout_s, wait_s, stop, m
        self.query_id = 0

    def __call__(self, priv: Privileged) -> Decision:
        """The `ExpertFn` of `iarl.rollout` for a single drone."""
        return self.decide([0], [priv])[0]

    def decide(self, slots: Sequence[int], privs: Sequence[Privileged]) -> list[Decision]:
        from iarl.wire import codec
        from iarl.wire.session import query

        started = time.monotonic()
        while not self.stop.is_set():
            self.query_id += 1
            payload = self._encode(slots, privs)
            attachment = tag(self.pair_key, payload) if self.pair_key is not None else None
            t0 = time.perf_counter()
            data = query(
                self.session, self.key, timeout_s=self.timeout_s, payload=payload, attachment=attachment
            )
            if data is not None:
                try:
                    decisions = self._decode(data, slots)
                    self.m["expert_latency"].observe(time.perf_counter() - t0)
                    return decisions
                except codec.WireError as e:
                    self.m["expert_rejects"].reject(e.reason, e.detail)
            self.m["expert_timeouts"].inc()
            waited = time.monotonic() - started
            if waited > self.wait_s:
                raise ExpertAbsent(
                    f"the expert on {self.key} has not answered for {waited:.0f}s: start `iarl expert serve --actor {self.actor}`; not flying unsupervised"
                )
            log.warning("expert not answering on %s: holding (%.0fs of %.0fs)", self.key, waited, self.wait_s)
        raise InterruptedError

    def _single(self, slots: Sequence[int]) -> bool:
        return len(slots) == 1 and slots[0] == 0

    def _encode(self, slots: Sequence[int], privs: Sequence[Privileged]) -> bytes:
        from iarl.wire import codec

        states = [p.state for p in privs]
        pos = np.array([[s.x, s.y, s.z] for s in states])
        vel = np.array([[s.vx, s.vy, s.vz] for s in states])
        att = np.array([[s.roll, s.pitch, s.yaw] for s in states])
        if self._single(slots):
            p = privs[0]
            return codec.encode_expert_query(
                codec.ExpertQuery(self.actor, self.query_id, p.scenario, p.step, pos[0], vel[0], att[0])
            )
        return codec.encode_expert_batch_query(
            codec.ExpertBatchQuery(
                self.actor,
                self.query_id,
                np.asarray(slots, np.int32),
                np.array([p.scenario for p in privs], np.int32),
                np.array([p.step for p in privs], np.int32),
                pos,
                vel,
                att,
            )
        )

    def _decode(self, data: bytes, slots: Sequence[int]) -> list[Decision]:
        from iarl.wire import codec

        if self._single(slots):
            rep = codec.decode_expert_reply(data, query_id=self.query_id)
            return [Decision(rep.g, rep.a_ref, rep.p)]
        rep = codec.decode_expert_batch_reply(data, query_id=self.query_id, slot=np.asarray(slots, np.int32))
        return [Decision(int(g), a, float(p)) for g, a, p in zip(rep.g, rep.a_ref, rep.p, strict=True)]
