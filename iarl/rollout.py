"""Flying one episode with the policy and, optionally, an expert that may take over (paper Algorithm 1).

Shared by the actor service (which records chunks), the evaluator (Normal Test and Intervention Aided
Test) and offline tools, so every place blends actions the same way: where the expert takes over (g = 1)
the drone flies a_ref, otherwise the policy's sample; the policy still sees every frame, so its LSTM state
follows the whole flight.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from iarl.config import ACTION_DIM, SEQ_LEN
from iarl.expert.expert import Decision
from iarl.policy.model import PolicyRunner
from iarl.sim.env import NavigationEnv, Privileged, mixed_reward
from iarl.trajectory import STEP_ARRAYS, Chunk

# decides for one step from privileged state; None means no expert in the loop
ExpertFn = Callable[[Privileged], Decision]
_NO_REF = np.zeros(ACTION_DIM, np.float32)


@dataclass(frozen=True)
class StepInfo:
    """One step as flown, for observers such as the actor's telemetry (`iarl.wire.telemetry`)."""

    index: int  # 0-based step of the episode (the step of the expert query that preceded it)
    obs: dict  # what the policy saw
    action: np.ndarray  # the policy's raw sample, flown or not
    decision: Decision | None  # the expert's answer, None without an expert
    g: int
    r: float
    terminated: bool
    truncated: bool


@dataclass
class EpisodeStats:
    scenario: int
    steps: int = 0
    reward: float = 0.0  # sum of r (the Normal Test's R_NT)
    reward_mix: float = 0.0  # sum of r_mix = r - b g (the Intervention Aided Test's R_IAT)
    interventions: int = 0
    collision: bool = False
    success: bool = False

    @property
    def intervention_rate(self) -> float:
        return self.interventions / max(1, self.steps)


@dataclass
class ChunkRecorder:
    """Cuts an episode into self-contained chunks of at most SEQ_LEN steps."""

    actor: str
    episode: int
    version: int
    scenario: int
    emit: Callable[[Chunk], None]
    seq_start: int = 0
    t: int = 0
    chunks: int = 0
    _rows: dict = field(default_factory=dict)
    _start: dict = field(default_factory=dict)

    def before_step(self, runner: PolicyRunner, obs: dict) -> None:
        if not self._rows:
            ctx_d, ctx_f = runner.context()
            self._start = {
                "t0": self.t,
                "state": runner.chunk_start_state(),
                "context_depth": ctx_d,
                "context_features": ctx_f,
            }
            self._rows = {k: [] for k in STEP_ARRAYS}
        self._rows["depth"].append(obs["depth"])
        self._rows["features"].append(obs["features"])

    def after_step(
        self,
        action: np.ndarray,
        a_ref: np.ndarray,
        g: int,
        r: float,
        terminated: bool,
        truncated: bool,
        logp: float,
        next_obs: dict,
        sampled: bool | None = None,
    ) -> None:
        """`sampled`: `action` is pi_theta's draw at this step (default: wherever the expert did not fly)."""
        rows = self._rows
        rows["action"].append(action)
        rows["a_ref"].append(a_ref)
        rows["g"].append(g)
        rows["reward"].append(r)
        rows["terminated"].append(terminated)
        rows["truncated"].append(truncated)
        rows["logp"].append(logp)
        rows["sampled"].append(not g if sampled is None else sampled)
        self.t += 1
        if len(rows["reward"]) == SEQ_LEN or terminated or truncated:
            self._flush(next_obs)

    def cut(self, obs: dict) -> None:
        """End the current chunk here (its value bootstraps from `obs`), e.g. before the actor pauses for a
        grant or changes weights, so every chunk is flown by one weights version."""
        if self._rows and self._rows["reward"]:
            self._flush(obs)

    def _flush(self, next_obs: dict) -> None:
        r = self._rows
        chunk = Chunk(
            actor=self.actor,
            episode=self.episode,
            seq=self.seq_start + self.chunks,
            version=self.version,
            scenario=self.scenario,
            t0=self._start["t0"],
            depth=np.stack(r["depth"]).astype(np.float32),
            features=np.stack(r["features"]).astype(np.float32),
            action=np.stack(r["action"]).astype(np.float32),
            a_ref=np.stack(r["a_ref"]).astype(np.float32),
            g=np.array(r["g"], np.uint8),
            reward=np.array(r["reward"], np.float32),
            terminated=np.array(r["terminated"], np.uint8),
            truncated=np.array(r["truncated"], np.uint8),
            logp=np.array(r["logp"], np.float32),
            sampled=np.array(r["sampled"], np.uint8),
            next_depth=next_obs["depth"].astype(np.float32),
            next_features=next_obs["features"].astype(np.float32),
            state=self._start["state"],
            context_depth=self._start["context_depth"],
            context_features=self._start["context_features"],
        )
        self.chunks += 1
        self._rows = {}
        self.emit(chunk)


class Flight:
    """One drone's episode, advanced a step at a time: Algorithm 1's blend of pi_theta and the expert, the
    action-repeat hold, the chunk recorder and the episode's statistics.

    `run_episode` flies one with a `PolicyRunner`; the actor's K drones (`iarl actor --envs K`) fly K of them
    with one batched forward a step (`BatchPolicyRunner`), so both fly by the same rules. Per step: `record(
    runner)` (before pi_theta's forward: the chunk-start state), then `advance(decision, action, logp)`.
    """

    def __init__(
        self,
        env: NavigationEnv,
        rng: np.random.Generator,
        scene=None,
        recorder: ChunkRecorder | None = None,
        action_repeat: int = 1,
        on_step: Callable[[int, Decision | None], None] | None = None,
        on_transition: Callable[[StepInfo], None] | None = None,
    ) -> None:
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be at least 1, not {action_repeat}")
        self.env, self.recorder, self.action_repeat = env, recorder, action_repeat
        self.on_step, self.on_transition = on_step, on_transition
        self.obs, info = env.reset(
            seed=int(rng.integers(2**31)), options={"scene": scene} if scene is not None else None
        )
        self.stats = EpisodeStats(scenario=info["scenario"])
        self.done = False
        self._held, self._held_logp, self._hold_left = (
            None,
            0.0,
            0,
        )  # the draw flown, its log-prob, steps left

    def record(self, runner) -> None:
        """Before pi_theta's forward on `self.obs`: the recorder keeps the frame (and, at a chunk's start, the
        runner's LSTM state)."""
        if self.recorder is not None:
            self.recorder.before_step(runner, self.obs)

    def advance(self, decision: Decision | None, action: np.ndarray, logp: float) -> bool:
        """Fly one step: a_ref where the expert takes over (g = 1), else pi_theta's `action` (its raw draw or
        mean, log-prob `logp`) or the draw still held under action repeat. True when the episode ended."""
        env, stats = self.env, self.stats
        obs = self.obs
        g = decision.g if decision is not None else 0
        a_ref = decision.a_ref if decision is not None else _NO_REF
        drew = self._hold_left == 0 and not g
        if g:
            self._hold_left = 0  # the expert's take-over ends the hold
        elif drew:
            self._held, self._held_logp, self._hold_left = action, logp, self.action_repeat - 1
        else:
            action, logp, self._hold_left = self._held, self._held_logp, self._hold_left - 1
        flown = a_ref if g else action
        next_obs, r, terminated, truncated, info = env.step(np.clip(flown, -1.0, 1.0))
        stats.steps += 1
        stats.reward += r
        stats.reward_mix += mixed_reward(r, g, env.cfg)
        stats.interventions += g
        if self.recorder is not None:
            # a_mix as stored: a_ref where the expert flew, the raw sample otherwise
            self.recorder.after_step(
                np.asarray(flown, np.float32), a_ref, g, r, terminated, truncated, float(logp), next_obs, drew
            )
        if self.on_step is not None:
            self.on_step(g, decision)
        if self.on_transition is not None:
            self.on_transition(StepInfo(stats.steps - 1, obs, action, decision, g, r, terminated, truncated))
        self.obs = next_obs
        if terminated or truncated:
            stats.collision, stats.success = bool(info["collision"]), bool(info["success"])
            self.done = True
        return self.done


def run_episode(
    env: NavigationEnv,
    runner: PolicyRunner,
    expert: ExpertFn | None,
    rng: np.random.Generator,
    scene=None,
    deterministic: bool = False,
    recorder: ChunkRecorder | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_step: Callable[[int, Decision | None], None] | None = None,
    before_step: Callable[[dict], None] | None = None,
    on_transition: Callable[[StepInfo], None] | None = None,
    action_repeat: int = 1,
) -> EpisodeStats:
    """Fly one episode; `expert=None` is the Normal Test / pure RL, otherwise Algorithm 1's blend (`Flight`).

    `action_repeat` k (AlgoConfig.action_repeat): pi_theta's draw (or its mean) is flown for k steps before
    the next draw counts; the policy still runs on every frame, so its LSTM follows the whole flight, and a
    step the expert flew ends the hold (pi_theta draws afresh when it gets control back).

    `before_step(obs)` runs before every step, before the expert is asked: the actor waits there for a grant
    of frames (iarl.flow) and swaps weights; it may raise InterruptedError to abandon the episode.
    `on_transition(StepInfo)` runs after every step with what `on_step` lacks (the policy's action even where
    the expert flew, the reward): the actor's telemetry; it must be cheap."""
    flight = Flight(env, rng, scene, recorder, action_repeat, on_step, on_transition)
    runner.reset()
    while True:
        if before_step is not None:
            before_step(flight.obs)
        decision = expert(env.privileged()) if expert is not None else None
        flight.record(runner)
        obs = flight.obs
        action, logp, _mu = runner.step(obs["depth"], obs["features"], rng, deterministic=deterministic)
        if flight.advance(decision, action, logp):
            return flight.stats
        if should_stop is not None and should_stop():
            return flight.stats
