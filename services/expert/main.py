"""`iarl expert serve`: one actor's simulated expert as a Zenoh queryable (`iarl/<run>/expert/<actor>`).

The actor asks with its drone's privileged state every step; the answer is (g, a_ref, p). Zenoh's callback
only queues the query; this process's worker thread answers, so a slow step never blocks Zenoh.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time

from services.common import (
    add_standard_args,
    check_name,
    open_zenoh,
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
    add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"expert[{args.actor}]")
    return run_service("expert", lambda stop: _serve(args, stop))


def _serve(args: argparse.Namespace, stop: threading.Event) -> int:
    import numpy as np

    from iarl import metrics
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.sim.drone import DroneState
    from iarl.sim.env import Privileged
    from iarl.wire import codec, keys
    from iarl.wire.session import BoundedQueue, queryable_to_queue

    check_name(args.actor, "actor")
    check_name(args.run, "run")
    gate = None
    if args.expert_mode == "gated":
        gate = GateModel(args.gate) if args.gate else GateModel(ensure_default_gate(log=log.info))
    expert = Expert(gate=gate, mode=args.expert_mode, seed=args.seed)
    start_metrics(args.metrics_port)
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

    session = open_zenoh(args)
    q = BoundedQueue(64, "drop_newest", on_drop=dropped.inc)
    queryable = queryable_to_queue(session, keys.expert(args.run, args.actor), q)
    token = session.liveliness().declare_token(keys.alive(args.run, "expert", args.actor))
    log.info("serving %s (%s)", keys.expert(args.run, args.actor), args.expert_mode)
    try:
        while not stop.is_set():
            try:
                query = q.get(timeout=0.2)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                req = codec.decode_expert_query(payload, known_actors={args.actor})
            except codec.WireError as e:
                rejects.reject(e.reason, e.detail)
                query.drop()
                continue
            if req.scenario >= len(expert.scenes):
                rejects.reject("bad_value", f"scenario {req.scenario} does not exist")
                query.drop()
                continue
            roll, pitch, yaw = (float(v) for v in req.att)
            state = DroneState(*(float(v) for v in req.pos), *(float(v) for v in req.vel), roll, pitch, yaw)
            if req.step == 0 or req.scenario != expert.scenario:
                expert.reset(req.scenario)  # a new episode: the simulated pilot starts fresh
            d = expert.act(Privileged(scenario=req.scenario, step=req.step, state=state))
            reply = codec.encode_expert_reply(
                codec.ExpertReply(req.query_id, d.g, np.asarray(d.a_ref, np.float32), float(d.p))
            )
            query.reply(query.key_expr, reply)
            query.drop()
            queries.inc()
            interventions.inc(d.g)
            latency.observe(time.perf_counter() - t0)
    finally:
        token.undeclare()
        queryable.undeclare()
        session.close()
    log.info("stopped")
    return 0
