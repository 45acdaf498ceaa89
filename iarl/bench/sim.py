"""`iarl bench sim`: env steps/s on one core against bare PyBullet work measured in the same run.

Bound: the PyBullet calls one env step cannot avoid (the contact queries, the ultrasonic ray batch and the
same 45 x 30 depth render), issued back to back with no Python logic around them. A second reference shows
what driving the drone through PyBullet's own solver would cost (24 `stepSimulation` calls per 0.1 s step
plus the render), the design the explicit dynamics in `drone.py` avoids.
"""

from __future__ import annotations

import time

import numpy as np

from iarl.config import SimConfig
from iarl.sim import scenarios as scen
from iarl.sim.bullet import pb
from iarl.sim.drone import DroneState
from iarl.sim.env import NavigationEnv


def _rate(fn, seconds: float) -> float:
    """Calls per second of `fn(i)`, timed over at least `seconds`."""
    n, start = 0, time.perf_counter()
    while True:
        fn(n)
        n += 1
        if n % 50 == 0 and time.perf_counter() - start >= seconds:
            return n / (time.perf_counter() - start)


def run(seconds: float = 3.0, gate_path: str | None = None) -> dict:
    sim = SimConfig()
    scenes = scen.generate()
    env = NavigationEnv(sim, scenes[:10])
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    actions = np.clip(rng.normal(0.3, 0.5, size=(4096, 2)), -1, 1)

    def env_step(i: int) -> None:
        _, _, terminated, truncated, _ = env.step(actions[i % 4096])
        if terminated or truncated:
            env.reset()

    env_rate = _rate(env_step, seconds)

    world = env.world
    state = DroneState(x=5.0, y=2.0, z=sim.height, yaw=sim.heading)
    checks = sim.collision_checks_per_step
    c = world.client

    def bare_engine(i: int) -> None:
        y = 2.0 + (i % 100) * 0.01
        for _ in range(checks):
            pb.resetBasePositionAndOrientation(world.drone_id, [5.0, y, 1.0], [0, 0, 0, 1], physicsClientId=c)
            pb.performCollisionDetection(physicsClientId=c)
            pb.getContactPoints(bodyA=world.drone_id, physicsClientId=c)
        world.ultrasonic(state)
        world.depth(state)

    bound_rate = _rate(bare_engine, seconds)

    substeps = env.drone.substeps

    def solver_stepping(i: int) -> None:
        for _ in range(substeps):
            pb.applyExternalForce(world.drone_id, -1, [0, 0, 0], [0, 0, 0], pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        world.depth(state)

    solver_rate = _rate(solver_stepping, seconds)

    result = {
        "env_steps_per_s": env_rate,
        "realtime_factor": env_rate * sim.dt,
        "bound_steps_per_s": bound_rate,
        "ratio_to_bound": env_rate / bound_rate,
        "pybullet_solver_steps_per_s": solver_rate,
        "speedup_vs_solver_dynamics": env_rate / solver_rate,
        "bound": f"{checks} contact queries + 1 ray batch + 1 depth render per step, no Python logic",
    }
    env.close()
    result.update(_policy_timing(seconds))
    if gate_path:
        result.update(_expert_timing(gate_path, seconds))
    return result


def _policy_timing(seconds: float) -> dict:
    """An actor's batch-1 policy step (chunk mode: policy and value LSTMs), with and without oneDNN, timed
    in alternation so a busy host weighs on both alike."""
    import torch

    from iarl.policy.model import PolicyRunner

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as an actor runs it
    rng = np.random.default_rng(0)
    depth = rng.random((30, 45), dtype=np.float32)
    features = rng.random(120, dtype=np.float32)
    rates: dict[bool, list[float]] = {True: [], False: []}
    runners = {flag: PolicyRunner(onednn=flag) for flag in rates}
    weights = runners[False].export_weights()
    runners[True].load_weights(weights)
    for _ in range(6):
        for flag, runner in runners.items():
            rates[flag].append(_rate(lambda _i, r=runner: r.step(depth, features, rng), seconds / 6))
    torch.set_num_threads(threads)
    without, with_ = float(np.median(rates[False])), float(np.median(rates[True]))
    return {
        "policy_steps_per_s": without,
        "policy_steps_per_s_onednn": with_,
        "policy_speedup_without_onednn": without / with_,
    }


def _expert_timing(gate_path: str, seconds: float) -> dict:
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel

    sim = SimConfig()
    env = NavigationEnv(sim, scen.generate()[:10], render=False)
    expert = Expert(gate=GateModel(gate_path), mode="gated")
    env.reset(seed=1)
    times: list[float] = []
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        priv = env.privileged()
        t = time.perf_counter()
        d = expert.act(priv)
        times.append(time.perf_counter() - t)
        _, _, terminated, truncated, _ = env.step(d.a_ref)
        if terminated or truncated:
            env.reset()
    env.close()
    arr = np.array(times) * 1e3
    return {
        "expert_ms_per_decision_median": float(np.median(arr)),
        "expert_ms_per_decision_p95": float(np.percentile(arr, 95)),
    }
