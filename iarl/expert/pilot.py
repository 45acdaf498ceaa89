"""The simulated people of G's data (supplement, "Details of The Expert Simulation").

The paper trained G on frames labelled by human pilots who intervened while an imperfect RL policy flew. Here
the human is `SafetyPilot`: it takes over when the clearance predicted over a short horizon falls below a
margin, reacts with a delay, keeps control a minimum time and hands back only when clear by a larger margin
(hysteresis), as a person would. `ImperfectDriver` is the imperfect policy it watches.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from iarl.config import ExpertConfig, SimConfig
from iarl.sim import scenarios as scen
from iarl.sim.drone import DroneState


class SafetyPilot:
    """A simulated human safety pilot: the labelling rule for G."""

    def __init__(self, sim: SimConfig | None = None, ecfg: ExpertConfig | None = None) -> None:
        self.sim = sim or SimConfig()
        self.ecfg = ecfg or ExpertConfig()
        self._horizon = np.linspace(0.0, self.ecfg.pilot_lookahead_s, 6)
        self.reset()

    def reset(self) -> None:
        self.in_control = False
        self._held = 0
        self._seen: collections.deque = collections.deque(
            [False] * (self.ecfg.pilot_reaction_steps + 1), maxlen=self.ecfg.pilot_reaction_steps + 1
        )

    def predicted_gap(self, state: DroneState, geom: scen.Obstacles) -> float:
        """Smallest gap between the drone's frame and any obstacle if it kept its velocity for the horizon."""
        px = state.x + state.vx * self._horizon
        py = state.y + state.vy * self._horizon
        return float(geom.clearance(px, py).min()) - self.sim.drone_radius

    def decide(self, state: DroneState, geom: scen.Obstacles) -> bool:
        """Whether the pilot has control at this step."""
        gap = self.predicted_gap(state, geom)
        self._seen.append(gap < self.ecfg.pilot_take_over_clearance)
        if not self.in_control:
            if self._seen[0]:  # what the pilot saw `reaction_steps` ago
                self.in_control, self._held = True, 0
        else:
            self._held += 1
            if self._held >= self.ecfg.pilot_min_hold_steps and gap > self.ecfg.pilot_hand_back_clearance:
                self.in_control = False
                # the danger seen before handing back is dealt with: do not react to it again
                self._seen.extend([False] * self._seen.maxlen)
        return self.in_control


class ImperfectDriver:
    """Stands in for the paper's not-yet-converged RL policy: half the expert, half a goal-seeker that
    ignores obstacles, plus slowly varying (Ornstein-Uhlenbeck) noise. It collides often on its own."""

    def __init__(
        self,
        rng: np.random.Generator,
        sim: SimConfig | None = None,
        expert_weight: float = 0.4,
        noise: float = 0.35,
    ) -> None:
        self.rng, self.sim = rng, sim or SimConfig()
        self.expert_weight, self.noise = expert_weight, noise
        self._ou = np.zeros(2)

    def reset(self) -> None:
        self._ou = np.zeros(2)

    def act(self, state: DroneState, a_ref: np.ndarray) -> np.ndarray:
        goal = self.sim.goal
        dx, dy = goal[0] - state.x, goal[1] - state.y
        norm = max(math.hypot(dx, dy), 1e-6)
        cy, sy = math.cos(state.yaw), math.sin(state.yaw)
        want_f = 0.5 * (dx * cy + dy * sy) / norm
        want_r = 0.5 * (dx * sy - dy * cy) / norm
        v_f, v_r = state.vx * cy + state.vy * sy, state.vx * sy - state.vy * cy
        seek = np.clip([2.0 * (want_f - v_f) + 0.3, 2.0 * (want_r - v_r)], -1.0, 1.0)
        self._ou += -0.15 * self._ou + self.noise * math.sqrt(0.3) * self.rng.standard_normal(2)
        a = self.expert_weight * np.asarray(a_ref) + (1 - self.expert_weight) * seek + self._ou
        return np.clip(a, -1.0, 1.0).astype(np.float32)
