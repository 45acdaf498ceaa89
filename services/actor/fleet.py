"""The simulated actor's flight loop: K drones (`iarl actor --envs K`) flown in lockstep with one batched
policy forward and one expert round trip a step (docs/architecture.md, "Roles": Sample Factory's many
environments per worker).

Each drone is what one actor was before: its own scene, episode, LSTM state, generator, simulated pilot (a slot
of the expert service), grant of frames (`grant/<drone>`), sequence numbers and chunks (`traj/<drone>`), so the
learner, flow control and the evaluator see K drones as K actors. A drone whose grant is spent parks (its chunk
cut) while the others fly on, and the parked ones ask again at most every `POLL_S`; when none may fly the
loop waits. Weights
change for every drone at once (one runner): each drone's chunk is cut first, so a chunk has one version.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from iarl.config import ACTION_DIM
from iarl.policy.model import BatchPolicyRunner
from iarl.rollout import ChunkRecorder, EpisodeStats, Flight
from iarl.trajectory import Chunk
from iarl.wire.expert_client import RemoteExpert
from services.actor.credit import POLL_S, CreditClient

log = logging.getLogger("actor")


@dataclass
class Drone:
    """One drone of the actor: what it flies with, and its episode under way."""

    slot: int
    name: str
    env: object  # NavigationEnv
    rng: np.random.Generator
    credit: CreditClient
    telemetry: object | None = None  # TelemetryTap
    seq: int = 0  # next chunk's sequence number
    episode_id: int = 0
    flight: Flight | None = None
    recorder: ChunkRecorder | None = None
    scenario: int = -1
    held: list[Chunk] = field(default_factory=list)  # an IARL episode's chunks, published at its end


class Fleet:
    """Flies the actor's drones until `stop` (or `max_episodes` episodes in all)."""

    def __init__(
        self,
        drones: list[Drone],
        runner: BatchPolicyRunner,
        expert: RemoteExpert | None,
        scenes: list,
        *,
        version: int,
        use_weights: Callable[[int], int],
        publish: Callable[[str, Chunk], None],
        episode_ended: Callable[[Drone, EpisodeStats, bool], None],
        hold_episodes: bool,
        flies_mean: bool,
        stop: threading.Event,
        m: dict,
        max_episodes: int = 0,
    ) -> None:
        self.drones, self.runner, self.expert, self.scenes = drones, runner, expert, scenes
        self.version, self.use_weights, self.publish = version, use_weights, publish
        self.episode_ended, self.hold_episodes, self.flies_mean = episode_ended, hold_episodes, flies_mean
        self.stop, self.m, self.max_episodes = stop, m, max_episodes
        self.episodes = 0
        self._next_ask = 0.0  # the parked drones ask for grants again from then on

    # --- episodes ---------------------------------------------------------------------------------------

    def _start_episode(self, d: Drone) -> None:
        scene = self.scenes[int(d.rng.integers(len(self.scenes)))]
        d.held = []
        emit = d.held.append if self.hold_episodes else (lambda c, name=d.name: self.publish(name, c))
        d.recorder = ChunkRecorder(d.name, d.episode_id, self.version, scene.index, emit, seq_start=d.seq)
        hook = d.telemetry.hook(d.recorder) if d.telemetry is not None else None
        d.flight = Flight(d.env, d.rng, scene=scene, recorder=d.recorder, on_transition=hook)
        d.scenario = scene.index
        self.runner.reset(d.slot)

    def _end_episode(self, d: Drone, interrupted: bool = False) -> None:
        stats = d.flight.stats
        d.seq += d.recorder.chunks
        d.episode_id += 1
        kept = not (stats.collision and self.hold_episodes)
        self.episode_ended(d, stats, interrupted)
        if not kept:
            self.m["dropped_collided"].inc(len(d.held))
            self.m["dropped_collided_frames"].inc(sum(len(c) for c in d.held))
        else:
            for chunk in d.held:
                self.publish(d.name, chunk)
        d.held = []

    # --- grants and weights -----------------------------------------------------------------------------

    def _flying(self) -> list[Drone]:
        """The drones with frames granted, after asking for the parked ones when it is their turn.

        A drone that has just spent its grant asks at once, each one: a wait here would idle it every slice, and
        the learner closes its epoch only when every grant is reported spent (otherwise it waits out the
        drone's lease, 10 s). The parked drones that have already reported ask one after the other and stop at
        the first the learner refuses: it would refuse the rest alike (the epoch's frames are all granted, or
        it is updating), and after a refusal they ask again in POLL_S. So while the learner updates the actor
        asks once every POLL_S whatever K is, as a single drone does; each ask runs Python in the learner's
        process, and K x 20 asks a second slowed its update by a third (`iarl bench cluster`)."""
        now = time.monotonic()
        newest = self.version
        parked = [d for d in self.drones if d.credit.remaining <= 0]
        for d in parked:
            d.recorder.cut(d.flight.obs)  # what was flown under the spent grant goes out before we ask
        turn = now >= self._next_ask
        for d in parked:
            reports = d.credit.unreported and d.credit.answered
            if not (reports or turn):
                continue
            if d.credit.ask():
                newest = max(newest, d.credit.version)
            else:
                # refused: the others that have nothing new to report ask again in POLL_S
                self._next_ask, turn = now + POLL_S, False
        if newest > self.version:
            # one runner flies every drone: cut every chunk, so each is flown by one version, then swap
            for d in self.drones:
                d.recorder.cut(d.flight.obs)
            self.version = self.use_weights(newest)
            for d in self.drones:
                d.recorder.version = self.version
        return [d for d in self.drones if d.credit.remaining > 0]

    # --- the loop ---------------------------------------------------------------------------------------

    def run(self) -> None:
        for d in self.drones:
            self._start_episode(d)
        waiting_since: float | None = None
        try:
            while not self.stop.is_set():
                flying = self._flying()
                if not flying:
                    waiting_since = waiting_since or time.monotonic()
                    self.stop.wait(POLL_S / 5)
                    continue
                if waiting_since is not None:
                    self.m["credit_wait"].inc(time.monotonic() - waiting_since)
                    waiting_since = None
                if not self._step(flying):
                    return
        except InterruptedError:
            pass
        # stopped: an episode cut short did not end; what it had kept goes out as a single actor's did
        for d in self.drones:
            if d.flight is not None and not d.flight.done:
                self._end_episode(d, interrupted=True)

    def _step(self, flying: list[Drone]) -> bool:
        """One step of every drone in `flying`; False once `max_episodes` episodes have ended."""
        for d in flying:
            d.credit.spend()
        self.m["frames"].inc(len(flying))  # Prometheus's rate() of it is the actor's frames/s
        slots = [d.slot for d in flying]
        decisions = (
            self.expert.decide(slots, [d.env.privileged() for d in flying])
            if self.expert is not None
            else [None] * len(flying)
        )
        for d in flying:
            d.flight.record(self.runner.slot(d.slot))
        depth = np.stack([d.flight.obs["depth"] for d in flying])
        features = np.stack([d.flight.obs["features"] for d in flying])
        # each drone draws from its own generator, as a single drone's PolicyRunner.step does
        eps = None if self.flies_mean else np.stack([d.rng.standard_normal(ACTION_DIM) for d in flying])
        actions, logps, _ = self.runner.step(np.array(slots), depth, features, eps, self.flies_mean)
        for d, decision, action, logp in zip(flying, decisions, actions, logps, strict=True):
            if d.flight.advance(decision, action, float(logp)):
                self._end_episode(d)
                self.episodes += 1
                if self.max_episodes and self.episodes >= self.max_episodes:
                    return False
                self._start_episode(d)
        return True
