"""`iarl expert serve`: one actor's simulated expert as a Zenoh queryable (`iarl/<run>/expert/<actor>`).

The actor asks with its drone's privileged state every step; the answer is (g, a_ref, p). An actor flying K
drones (`iarl actor --envs K`) asks for all K in one batch query (`expert_batch_query`): the expert keeps one
simulated pilot per drone and G's predictions for the K states are one XGBoost call. Zenoh's callback
only queues the query; this process's worker thread answers, so a slow step never blocks Zenoh.

Under load its own actor comes first. In a cluster with access control (`iarl up`, iarl.wire.acl) only the
actor's own login may query `expert/<actor>`: a flood from any other identity is refused by the router and
never reaches this process. Inside the process, a query that waited past `--max-query-age` (the actor's
deadline) is finalized unanswered, since its caller has given up, and a query naming another actor is
refused before any work: a backlog can delay an answer by one step's work, not by the backlog's length.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time

from services.common import (
    add_pair_key_flag,
    add_standard_args,
    check_name,
    open_zenoh,
    pair_key_from_flag,
    run_service,
    setup_logging,
    start_metrics,
)

log = logging.getLogger("expert")


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl expert serve", description=__doc__)
    p.add_argument("--actor", required=True, help="the actor this expert supervises")
    p.add_argument("--gate", help="G's XGBoost JSON model (default: the cached default, fitted on first use)")
    p.add_argument(
        "--expert-mode",
        choices=("gated", "rule", "always", "never"),
        default="gated",
        help="gated: g ~ Bernoulli(G(s)) (IARL); rule: the simulated pilot itself; always: pi_ref flies (SL data); "
        "never: a_ref only, g = 0 (DAgger labels)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the Bernoulli draws")
    p.add_argument(
        "--max-query-age",
        type=float,
        default=1.0,
        help="seconds after which a queued query is dropped unanswered: its actor's deadline (default: 1)",
    )
    add_pair_key_flag(p, "expert")
    add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"expert[{args.actor}]")
    return run_service("expert", lambda stop: _serve(args, stop))


def _serve(args: argparse.Namespace, stop: threading.Event) -> int:
    import numpy as np

    from iarl import metrics
    from iarl.expert.expert import Expert, act_batch
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.sim.drone import DroneState
    from iarl.sim.env import Privileged
    from iarl.wire import codec, keys
    from iarl.wire.pair_key import verify
    from iarl.wire.session import BoundedQueue, direct

    check_name(args.actor, "actor")
    check_name(args.run, "run")
    pair_key = pair_key_from_flag(args)
    if pair_key is None:
        log.info("no --pair-key: answering any session of %s's login", args.actor)
    gate = None
    if args.expert_mode == "gated":
        gate = GateModel(args.gate) if args.gate else GateModel(ensure_default_gate(log=log.info))
    expert = Expert(gate=gate, mode=args.expert_mode, seed=args.seed)
    # an actor flying K drones (`iarl actor --envs K`) asks for all of them at once: one simulated pilot per
    # drone slot, made on the slot's first query (slot 0 is the single-drone actor's own expert)
    drones: dict[int, Expert] = {0: expert}

    def drone_expert(slot: int) -> Expert:
        if slot not in drones:
            drones[slot] = Expert(
                gate=gate, mode=args.expert_mode, seed=[args.seed, slot], scenes=expert.scenes
            )
        return drones[slot]

    start_metrics(args.metrics_port, args.metrics_host)
    queries = metrics.counter("iarl_expert_queries_total", "expert queries answered", ["actor"]).labels(
        args.actor
    )
    interventions = metrics.counter(
        "iarl_expert_interventions_total", "answers with g = 1", ["actor"]
    ).labels(args.actor)
    latency = metrics.histogram("iarl_expert_latency_seconds", "time to answer one query", ["actor"]).labels(
        args.actor
    )
    dropped = metrics.counter(
        "iarl_expert_queries_dropped_total", "queries dropped: queue full", ["actor"]
    ).labels(args.actor)
    rejects = metrics.Rejections("expert_query", log)

    def decode_query(payload: bytes) -> tuple[codec.ExpertBatchQuery, bool]:
        """A batch query as it is, a single drone's as a batch of one in slot 0; and whether it was single."""
        try:
            return codec.decode_expert_batch_query(payload, known_actors={args.actor}), False
        except codec.WireError as e:
            if e.reason != "bad_schema":
                raise
        q = codec.decode_expert_query(payload, known_actors={args.actor})
        batch = codec.ExpertBatchQuery(
            q.actor, q.query_id, np.zeros(1, np.int32), np.array([q.scenario]), np.array([q.step]),
            q.pos[None], q.vel[None], q.att[None],
        )  # fmt: skip
        return batch, True

    def encode_reply(req: codec.ExpertBatchQuery, single: bool, decisions: list) -> bytes:
        if single:
            d = decisions[0]
            return codec.encode_expert_reply(
                codec.ExpertReply(req.query_id, d.g, np.asarray(d.a_ref, np.float32), float(d.p))
            )
        return codec.encode_expert_batch_reply(
            codec.ExpertBatchReply(
                req.query_id,
                req.slot,
                np.array([d.g for d in decisions], np.uint8),
                np.stack([np.asarray(d.a_ref, np.float32) for d in decisions]),
                np.array([d.p for d in decisions], np.float32),
            )
        )

    session = open_zenoh(args)
    stale = metrics.counter(
        "iarl_expert_queries_expired_total",
        "queries dropped unanswered: older than --max-query-age",
        ["actor"],
    ).labels(args.actor)
    q = BoundedQueue(64, "drop_newest", on_drop=dropped.inc)

    def on_query(query) -> None:
        """Check the actor's tag (one HMAC), then stamp and queue: never blocks zenoh's thread. A query without
        its actor's tag never takes a place in the queue; the stamp lets the worker skip the queries whose
        caller has already given up."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if pair_key is not None:
            attachment = query.attachment.to_bytes() if query.attachment is not None else None
            if not verify(pair_key, payload, attachment):
                rejects.reject("bad_pair_tag", "a query without its actor's --pair-key tag")
                query.drop()
                return
        q.offer((time.monotonic(), query, payload))

    queryable = session.declare_queryable(keys.expert(args.run, args.actor), direct(on_query))
    token = session.liveliness().declare_token(keys.alive(args.run, "expert", args.actor))
    log.info("serving %s (%s)", keys.expert(args.run, args.actor), args.expert_mode)
    try:
        while not stop.is_set():
            try:
                arrived, query, payload = q.get(timeout=0.2)
            except queue.Empty:
                continue
            if time.monotonic() - arrived > args.max_query_age:
                stale.inc()
                query.drop()
                continue
            t0 = time.perf_counter()
            try:
                req, single = decode_query(payload)
            except codec.WireError as e:
                rejects.reject(e.reason, e.detail)
                query.drop()
                continue
            if int(np.max(req.scenario)) >= len(expert.scenes):
                rejects.reject("bad_value", f"scenario {int(np.max(req.scenario))} does not exist")
                query.drop()
                continue
            slots = [int(s) for s in req.slot]
            privs = []
            for i, slot in enumerate(slots):
                e = drone_expert(slot)
                roll, pitch, yaw = (float(v) for v in req.att[i])
                state = DroneState(
                    *(float(v) for v in req.pos[i]), *(float(v) for v in req.vel[i]), roll, pitch, yaw
                )
                scenario, step = int(req.scenario[i]), int(req.step[i])
                if step == 0 or scenario != e.scenario:
                    e.reset(scenario)  # a new episode: the simulated pilot starts fresh
                privs.append(Privileged(scenario=scenario, step=step, state=state))
            decisions = act_batch([drones[s] for s in slots], privs)
            query.reply(query.key_expr, encode_reply(req, single, decisions))
            query.drop()
            queries.inc(len(slots))
            interventions.inc(sum(d.g for d in decisions))
            latency.observe(time.perf_counter() - t0)
    finally:
        token.undeclare()
        queryable.undeclare()
        session.close()
    log.info("stopped")
    return 0
