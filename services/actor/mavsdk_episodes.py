"""The real-drone actor's episodes: observations built as the simulation's, one policy decision per step, the
steps recorded as chunks (`iarl.rollout.ChunkRecorder`), and newer weights taken at chunk boundaries
(docs/architecture.md, "Wire" for the chunk, "Real drones" for the flight).

A step's reward and outcome are known only at the next observation, so each decision waits as `Pending`
until the next step (or the episode's end) closes it.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from services.actor.mavsdk_telemetry import Snapshot

log = logging.getLogger("actor")

REAL_SCENARIO = 1000  # the chunk's scenario field for real flights (the simulation's scenes are 0..99)


@dataclass(frozen=True)
class Pending:
    """A decision waiting for its next observation."""

    action: Any  # the action stored (a_ref where g = 1, else the policy's), float32 (2,)
    a_ref: Any  # float32 (2,)
    g: int
    logp: float


@dataclass
class Episode:
    recorder: Any  # iarl.rollout.ChunkRecorder
    frame: Any  # iarl.mavlink.frames.EntryFrame
    goal: tuple[float, float]  # in the simulation's frame
    steps: int = 0
    pending: Pending | None = None
    last_obs: dict | None = None
    interventions: int = 0
    reward: float = 0.0  # the closed steps' r so far, for the pilot console's view


class Episodes:
    """The policy, its weights and the episodes it flies; `emit(chunk)` sends a finished chunk, `telemetry`
    (an `iarl.wire.telemetry.TelemetryTap`, or None) gets a view of each step for the pilot console, and
    `on_end(episode_end)` (an `iarl.wire.codec.EpisodeEnd`) hears how each episode ended, for the learner's
    record of training episodes."""

    def __init__(
        self,
        args: argparse.Namespace,
        runner: Any,
        watcher: Any,
        version: int,
        m: dict,
        emit,
        telemetry: Any = None,
        on_end: Any = None,
    ) -> None:
        import numpy as np

        from iarl.config import SEQ_LEN, SimConfig
        from iarl.sim.sensors import Sensors

        self.args, self.runner, self.watcher, self.version, self.m, self._emit = (
            args,
            runner,
            watcher,
            version,
            m,
            emit,
        )
        self.telemetry = telemetry
        self.on_end = on_end
        self.np = np
        self.seq_len = SEQ_LEN
        self.sensors = Sensors(None, SimConfig())  # encode() only: the ranges come from the vehicle
        self.rng = np.random.default_rng([args.seed, 0x1A21])
        self.episode: Episode | None = None
        self.episodes = 0  # ended, for --max-episodes
        self.episode_id = self.next_seq = int(time.time() * 1000) * 1000  # never reused by a restarted actor

    def emit(self, chunk: Any) -> None:
        self._emit(chunk)
        self.next_seq = chunk.seq + 1

    def new(self, frame: Any, goal: tuple[float, float]) -> None:
        from iarl.rollout import ChunkRecorder

        self.take_newer_weights()
        self.runner.reset()
        rec = ChunkRecorder(
            self.args.actor, self.episode_id, self.version, REAL_SCENARIO, self.emit, seq_start=self.next_seq
        )
        self.episode = Episode(rec, frame, goal)
        self.episode_id += 1
        log.info("episode %d starts", self.episode_id)

    def take_newer_weights(self) -> None:
        w = self.watcher.take_newer(self.version)
        if w is not None:
            self.runner.load_weights(w.tensors)
            self.version = w.version
            self.m["version"].set(self.version)
            if self.episode is not None:
                self.episode.recorder.version = w.version

    def observe(self, state: Any, ranges: tuple[float, float, float], depth: Any) -> dict:
        """The policy's observation, as `iarl.sim.sensors.Sensors.encode` builds it in the simulation."""
        from iarl.sim.sensors import goal_angle

        s = state
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        scalars = self.np.array(
            [s.vx * cy + s.vy * sy, s.vx * sy - s.vy * cy, *ranges, goal_angle(s, self.episode.goal)],
            dtype=self.np.float64,
        )
        return self.sensors.encode(depth, scalars)

    def _close_pending(self, obs: dict, state: Any, terminated: bool, truncated: bool) -> None:
        from iarl.sim.env import base_reward

        ep = self.episode
        p = ep.pending
        if p is None:
            return
        r = base_reward(state.vx, state.vy, state.x, state.y, ep.goal)
        ep.recorder.after_step(p.action, p.a_ref, p.g, r, terminated, truncated, p.logp, obs)
        ep.pending = None
        ep.steps += 1
        ep.reward += float(r)
        self.m["frames"].inc()
        if p.g:
            self.m["interventions"].inc()
            ep.interventions += 1

    def _ended(self, ep: Episode, why: str) -> None:
        self.episode = None
        self.episodes += 1
        self.m["episodes"].inc()
        if self.on_end is not None:
            from iarl.wire.codec import EpisodeEnd

            # a real flight ends at its goal, its time limit, a hold, a hand-over or a stop: no collision is
            # sensed here (a crash ends in a hold), and every step of it is published (no episode is dropped)
            self.on_end(
                EpisodeEnd(
                    actor=self.args.actor,
                    episode=ep.recorder.episode,
                    version=self.version,
                    scenario=REAL_SCENARIO,
                    steps=ep.steps,
                    interventions=ep.interventions,
                    collision=False,
                    success=why == "goal",
                    kept=True,
                    reward=ep.reward,
                )
            )
        log.info(
            "episode %d ended (%s): %d steps, %d under the pilot",
            self.episode_id,
            why,
            ep.steps,
            ep.interventions,
        )

    def end(self, why: str, snap: Snapshot, terminated: bool = False) -> None:
        """End the episode here (a hold, the pilot, a stop): its open step closes with the last observation."""
        ep = self.episode
        if ep is None:
            return
        if ep.pending is not None:
            state = ep.frame.state(*snap.pos, *snap.att)
            self._close_pending(ep.last_obs, state, terminated, not terminated)
        self._ended(ep, why)

    def step(self, g: int, a_ref: Any, snap: Snapshot, depth: Any) -> Any:
        """One decision with the observation of now: closes the pending step, opens the next. Returns the
        policy's (clipped) action, or None when the episode ended here (the goal or the time limit)."""
        np = self.np
        ep = self.episode
        state = ep.frame.state(*snap.pos, *snap.att)
        obs = self.observe(state, snap.ranges, depth)
        fwd, _right = ep.frame.offset(snap.north, snap.east)
        success = fwd >= self.args.goal[0]
        time_up = ep.steps + (ep.pending is not None) >= self.args.max_steps
        self._close_pending(obs, state, success, time_up and not success)
        if success or time_up:
            self._ended(ep, "goal" if success else "time limit")
            return None
        if ep.recorder.t % self.seq_len == 0:  # a chunk boundary: newer weights may come in
            self.take_newer_weights()
        ep.recorder.before_step(self.runner, obs)
        action, logp, _mu = self.runner.step(obs["depth"], obs["features"], self.rng)
        a_ref = np.zeros(2, np.float32) if a_ref is None else np.asarray(a_ref, np.float32)
        stored = a_ref if g else action
        ep.pending = Pending(np.asarray(stored, np.float32), a_ref, int(g), float(logp))
        ep.last_obs = obs
        flown = np.clip(action, -1.0, 1.0)
        if self.telemetry is not None:
            self.telemetry.offer(lambda: self._view(ep, state, obs, flown, a_ref, int(g)))
        return flown

    def _view(self, ep: Episode, state: Any, obs: dict, action: Any, a_ref: Any, g: int) -> Any:
        """The step as the pilot console shows it, in the simulation's frame of the entry (scenario -1: a real
        drone has no known map). The pilot on the radio is not a probability: p is g."""
        from iarl.wire.codec import Telemetry
        from iarl.wire.telemetry import depth_to_uint8

        np = self.np
        return Telemetry(
            actor=self.args.actor,
            backend="mavsdk",
            episode=int(ep.recorder.episode),
            step=ep.steps,
            scenario=-1,
            version=int(self.version),
            t=time.time(),
            pos=np.array([state.x, state.y, state.z]),
            vel=np.array([state.vx, state.vy, state.vz]),
            att=np.array([state.roll, state.pitch, state.yaw]),
            depth=depth_to_uint8(obs["depth"]),
            action=action,
            a_ref=np.clip(a_ref, -1.0, 1.0),
            g=g,
            p=float(g),
            reward=ep.reward,
            interventions=ep.interventions + g,
        )

    def relabel_pending(self, a_ref: Any) -> None:
        """The open step's setpoint was blocked by the pilot's switch: the step is the pilot's (g = 1)."""
        ep = self.episode
        if ep is None or ep.pending is None:
            return
        a = self.np.asarray(a_ref, self.np.float32)
        ep.pending = Pending(a, a, 1, ep.pending.logp)
