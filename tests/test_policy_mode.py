"""How pi_theta is flown: SL and DAgger fit the mean by squared error, so their actors and tests fly it; RL
and IARL sample their learned Gaussian (iarl.algorithms, learns_sigma; docs/architecture.md, "Roles")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cluster_util import Proc, free_port, granting_learner_argv, wait_for, wait_port

from iarl import algorithms
from iarl.config import ACTION_DIM, AlgoConfig
from iarl.wire import codec, keys
from services.up import build_parser, service_commands


def test_the_table_says_who_flies_the_mean_and_auto_follows_it() -> None:
    modes = {name: algorithms.spec(name).policy_mode for name in algorithms.NAMES}
    assert modes == {
        "iarl": "sample",
        "iarl-noim": "sample",
        "iarl-replay": "sample",
        "ppo": "sample",
        "sl": "mean",
        "dagger": "mean",
    }
    assert algorithms.policy_mode("auto", "dagger") == "mean"
    assert algorithms.policy_mode("auto", "ppo") == "sample"
    assert algorithms.policy_mode("sample", "dagger") == "sample"  # an explicit choice wins
    assert algorithms.policy_mode("auto", None) == "sample"  # a checkpoint without its algorithm's name


@pytest.mark.parametrize("algo", ["dagger", "iarl"])
def test_iarl_up_tells_the_evaluator_the_algorithm(tmp_path, algo: str) -> None:
    args = build_parser().parse_args(["--preset", "smoke", "--algo", algo])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    ev = cmds["evaluator"]
    assert ev[ev.index("--algo") + 1] == algo
    assert "--eval-policy" not in ev  # auto: the evaluator reads the mode from the algorithm


def _max_logp(sigma2: float) -> float:
    """logp of the mean itself under the untrained head (sigma^2 = AlgoConfig.sigma2_init on each axis)."""
    return ACTION_DIM * (-0.5 * math.log(sigma2) - 0.5 * math.log(2.0 * math.pi))


def test_a_dagger_actor_flies_the_mean_and_a_ppo_actor_samples(tmp_path) -> None:
    """Live: router, a learner that grants frames and never updates, a DAgger actor with its expert and a PPO
    actor. Every on-policy step of the DAgger actor is its mean (logp at the Gaussian's peak); the PPO actor's
    steps are samples (logp spread below it)."""
    from iarl.wire.session import BoundedQueue, open_session, subscribe_to_queue

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"mode-{port}"
    common = ["--run", run, "--connect", endpoint]
    procs: dict[str, Proc] = {}
    session = None
    subs: list = []
    try:
        procs["router"] = Proc("router", ["router", "--listen", endpoint], tmp_path)
        wait_port(port, 20, procs["router"])
        procs["learner"] = Proc(
            "learner",
            granting_learner_argv(tmp_path / "run", common),
            tmp_path,
        )  # fmt: skip
        procs["expert0"] = Proc(
            "expert0", ["expert", "serve", "--actor", "actor0", "--expert-mode", "never", *common], tmp_path
        )
        for name, algo in (("actor0", "dagger"), ("actor1", "ppo")):
            procs[name] = Proc(name, ["actor", "--actor", name, "--algo", algo, *common], tmp_path)
        session = open_session("client", [endpoint])
        queue = BoundedQueue(4000, "drop_oldest")
        subs = [subscribe_to_queue(session, keys.traj(run, a), queue) for a in ("actor0", "actor1")]
        logp: dict[str, list[float]] = {"actor0": [], "actor1": []}

        def enough() -> bool:
            for msg in queue.drain():
                chunk = codec.decode_chunk(msg.payload)
                logp[chunk.actor] += [float(x) for x, g in zip(chunk.logp, chunk.g, strict=True) if g == 0]
            return min(len(v) for v in logp.values()) >= 50

        wait_for(enough, 180, "50 on-policy steps from each actor", list(procs.values()))
    finally:
        for sub in subs:
            sub.undeclare()
        if session is not None:
            session.close()
        for name in ("actor0", "actor1", "expert0", "learner", "router"):
            if name in procs:
                procs[name].stop()
    peak = _max_logp(AlgoConfig().sigma2_init)
    dagger, ppo = np.array(logp["actor0"]), np.array(logp["actor1"])
    assert np.allclose(dagger, peak, atol=1e-4), (dagger.min(), dagger.max(), peak)
    # a sample sits at the peak only where its noise is 0: chi-square(2) puts half of them 0.69 or more below
    assert np.median(peak - ppo) > 0.3 and np.all(ppo <= peak + 1e-4), (np.median(peak - ppo), peak)
