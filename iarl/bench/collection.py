"""`iarl bench collection`: what one collected frame costs, part by part, with one drone per actor and with K.

The parts of an actor's step, each timed alone on the same recorded flight (one core, torch on one thread, as
an actor runs):

- **env step**: physics, contact queries, ultrasonic rays, features and reward, without the depth camera;
- **depth render**: the 45 x 30 TinyRenderer image the policy sees;
- **policy forward** and **value forward**: the two nets' encoders and LSTM steps (the value net runs on the
  actor only to carry its LSTM state to each chunk's start), batch 1 (`PolicyRunner`'s path, no oneDNN) or
  batched over K drones (`BatchPolicyRunner`'s);
- **expert compute**: pi_ref's planner lookup and MPC, G's features and its prediction (`act_batch` for K);
- **codec**: encoding the frame's share of a 25-step chunk with its validation;
- **expert round trip over Zenoh**: a real router and `iarl expert serve`, one query a step (single or batch),
  minus the expert's own compute: the transport, the two processes' wake-ups and (de)serialisation.

The sum is the CPU-and-wait cost of one frame on one actor; the bound of collection per core is its inverse.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

import numpy as np


def _per_call(fn, n: int) -> float:
    """Seconds per call of `fn(i)` over `n` calls, after a few to warm up."""
    for i in range(min(5, n)):
        fn(i)
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n


def _flight(env, steps: int, seed: int = 0) -> list:
    """States and observations of a flight with a random policy (what the parts are timed on)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed, options={"scene": env.scenes[0]})
    out = []
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(np.clip(rng.normal(0.2, 0.6, 2), -1, 1))
        out.append((env.privileged(), obs))
        if term or trunc:
            env.reset(seed=int(rng.integers(1000)))
    return out


def _zenoh_round_trip(envs: int, privs: list, steps: int, log_dir: Path) -> float:
    """Seconds per expert query of `envs` drones over a real router and `iarl expert serve`."""
    import threading

    from iarl.bench.cluster import free_port
    from iarl.process import spawn_iarl, stop_children, wait_listening
    from iarl.wire.expert_client import RemoteExpert
    from iarl.wire.session import open_session

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = [spawn_iarl(["router", "--listen", endpoint], log_dir / "router.log")]
    try:
        if not wait_listening(port, 20.0, procs[0]):
            raise RuntimeError(f"the router did not start on {endpoint}")
        common = ["--run", "bench", "--connect", endpoint]
        procs.append(spawn_iarl(["expert", "serve", "--actor", "a0", *common], log_dir / "expert.log"))
        session = open_session("client", [endpoint], connect_timeout_s=10.0)
        try:

            class _Quiet(dict):
                def __missing__(self, key):
                    return _Null()

            remote = RemoteExpert(session, "bench", "a0", 2.0, 60.0, threading.Event(), _Quiet())
            slots = list(range(envs))
            # the expert's start-up (its gate, the scenes' plans) is not timed, nor said: the actor's "holding"
            # warnings are for a cluster, not for a bench waiting on purpose
            quiet = logging.getLogger("actor")
            level = quiet.level
            quiet.setLevel(logging.ERROR)
            try:
                remote.decide(slots, privs[:envs])
            finally:
                quiet.setLevel(level)
            return _per_call(lambda i: remote.decide(slots, privs[i % 50 : i % 50 + envs]), steps)
        finally:
            session.close()
    finally:
        stop_children(procs[::-1], 10.0)


class _Null:
    def observe(self, *_a) -> None:
        pass

    def inc(self, *_a) -> None:
        pass

    def reject(self, *_a) -> None:
        pass


def _costs(envs: int, flight: list, env, steps: int, log_dir: Path) -> dict:
    import torch

    from iarl.expert.expert import Expert, act_batch
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import BatchPolicyRunner, PolicyRunner
    from iarl.rollout import ChunkRecorder
    from iarl.wire import codec

    obs = [o for _, o in flight]
    privs = [p for p, _ in flight]
    k = envs
    depth = np.stack([o["depth"] for o in obs[:64]])
    feats = np.stack([o["features"] for o in obs[:64]])
    per_frame: dict[str, float] = {}

    # the two nets, batch 1 (PolicyRunner's path) or batched (BatchPolicyRunner's), each alone
    model = (PolicyRunner() if k == 1 else BatchPolicyRunner(k)).model
    onednn = k >= BatchPolicyRunner.ONEDNN_FROM
    h = torch.zeros(1, k, model.cfg.lstm_hidden)

    def net_step(net):
        def step(i: int) -> None:
            j = (i * k) % (64 - k)
            d = torch.from_numpy(depth[j : j + k])
            f = torch.from_numpy(feats[j : j + k])
            with torch.inference_mode(), torch.backends.mkldnn.flags(enabled=onednn):
                net.lstm(net.encoder(d, f).unsqueeze(1), (h, h))

        return step

    per_frame["policy_forward"] = _per_call(net_step(model.policy), steps) / k
    per_frame["value_forward"] = _per_call(net_step(model.value), steps) / k

    # the env step without and with its depth camera
    rng = np.random.default_rng(1)
    actions = np.clip(rng.normal(0.2, 0.6, (4096, 2)), -1, 1)

    def env_step(i: int) -> None:
        _, _, term, trunc, _ = env.step(actions[i % 4096])
        if term or trunc:
            env.reset(seed=i)

    env.reset(seed=0)
    with_render = _per_call(env_step, steps)
    env.render_depth = False
    without = _per_call(env_step, steps)
    env.render_depth = True
    per_frame["env_step"] = without
    per_frame["depth_render"] = max(0.0, with_render - without)

    # the expert's own compute (K drones through one G prediction)
    gate = GateModel(ensure_default_gate(log=lambda _m: None))
    experts = [Expert(gate=gate, seed=[0, i]) for i in range(k)]
    scenes = experts[0].scenes
    for e in experts[1:]:
        e.scenes = scenes
    expert_s = _per_call(lambda i: act_batch(experts, privs[i % 50 : i % 50 + k]), steps) / k
    per_frame["expert_compute"] = expert_s

    # the codec: a 25-step chunk encoded with its validation, per frame
    chunks: list = []
    rec = ChunkRecorder("a0", 1, 0, 0, chunks.append)
    runner = PolicyRunner()
    for t in range(25):
        rec.before_step(runner, obs[t])
        rec.after_step(
            np.zeros(2, np.float32), np.zeros(2, np.float32), 0, 0.0, False, False, -1.0, obs[t + 1]
        )
    rec.cut(obs[25])
    per_frame["codec"] = _per_call(lambda i: codec.encode_chunk(chunks[0]), 50) / len(chunks[0])

    rtt = _zenoh_round_trip(k, privs, steps, log_dir) / k
    per_frame["expert_zenoh_overhead"] = max(0.0, rtt - expert_s)
    total = sum(per_frame.values())
    return {
        "envs": k,
        "per_frame_ms": {name: 1e3 * v for name, v in per_frame.items()},
        "total_ms": 1e3 * total,
        "frames_per_s_per_core_bound": 1.0 / total,
    }


def run(envs: list[int], steps: int = 300) -> dict:
    """The breakdown for each drone count in `envs`, one after the other in this process."""
    from iarl.policy.model import one_thread
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    env = NavigationEnv(scenes=scen.split(scen.generate())[0])
    try:
        flight = _flight(env, 200)
        with one_thread(), tempfile.TemporaryDirectory(prefix="iarl-bench-collection-") as tmp:
            results = [_costs(k, flight, env, steps, Path(tmp)) for k in envs]
    finally:
        env.close()
    base = results[0]["total_ms"]
    for r in results:
        r["speedup_vs_first"] = base / r["total_ms"]
    return {"steps": steps, "settings": results}
