"""One interface for every expert: given privileged state, return (g, a_ref, p_intervene).

The simulated expert is the reference policy pi_ref (cost-to-go planner + MPC) plus the intervention model:
`gated` draws g ~ Bernoulli(G(s)) from the XGBoost model (the paper's setting), `rule` uses the simulated
safety pilot directly, `always` hands every step to pi_ref (SL data), `never` only reports a_ref (DAgger
labels, the Normal Test). A real drone's expert is its safety pilot (RC switch = g, sticks = a_ref).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig
from iarl.expert.gate import GateModel, gate_features
from iarl.expert.mpc import MPC
from iarl.expert.pilot import SafetyPilot
from iarl.expert.planner import plan_for
from iarl.sim import scenarios as scen
from iarl.sim.env import Privileged

MODES = ("gated", "rule", "always", "never")


@dataclass(frozen=True)
class Decision:
    g: int
    a_ref: np.ndarray  # float32 (2,) in [-1, 1]
    p: float  # probability of intervention


class Expert:
    def __init__(
        self,
        sim: SimConfig | None = None,
        ecfg: ExpertConfig | None = None,
        scfg: ScenarioConfig | None = None,
        gate: GateModel | None = None,
        mode: str = "gated",
        seed: int | list[int] = 0,
        scenes: list | None = None,
    ) -> None:
        """`scenes`: the scene list of `scen.generate(scfg, sim, ecfg)` when the caller has it (an expert service
        holds one expert per drone, all on the same scenes)."""
        if mode not in MODES:
            raise ValueError(f"unknown expert mode {mode!r}: choose one of {', '.join(MODES)}")
        if mode == "gated" and gate is None:
            raise ValueError("the gated expert needs a gate model (iarl gate fit)")
        self.sim, self.ecfg, self.scfg = sim or SimConfig(), ecfg or ExpertConfig(), scfg or ScenarioConfig()
        self.gate, self.mode = gate, mode
        self.rng = np.random.default_rng(seed)
        self.scenes = scenes if scenes is not None else scen.generate(self.scfg, self.sim, self.ecfg)
        self.mpc = MPC(self.sim, self.ecfg)
        self.pilot = SafetyPilot(self.sim, self.ecfg)
        self.scenario: int | None = None
        self.geometry: scen.Obstacles | None = None
        self.plan = None
        self._hold = 0  # steps the gated expert still keeps control (ExpertConfig.gate_hold_steps)
        self._spacing = self.ecfg.ref_speed * self.sim.dt

    def reset(self, scenario: int) -> None:
        """Start of an episode in scene `scenario` (0..99)."""
        if scenario != self.scenario:
            scene = self.scenes[scenario]
            self.geometry = scene.geometry(self.scfg, self.sim)
            self.plan = plan_for(scene, self.sim, self.ecfg, self.scfg)
            self.scenario = scenario
        self.pilot.reset()
        self._hold = 0

    def reference_action(self, priv: Privileged) -> np.ndarray:
        """a_ref: the MPC's first action toward the next three planned positions."""
        s = priv.state
        targets = np.array(self.plan.targets(s.x, s.y, self.ecfg.mpc_horizon, self._spacing))
        return self.mpc.first_action(s, targets)

    def act(self, priv: Privileged) -> Decision:
        a_ref, decision = self._reference(priv)
        if decision is not None:
            return decision
        return self._gated(a_ref, self.gate.prob(self.gate_input(priv)))

    def gate_input(self, priv: Privileged) -> np.ndarray:
        """G's features of this drone's state (the gated mode's input)."""
        return gate_features(priv.state, self.geometry, self.ecfg.n_nearest)

    def _reference(self, priv: Privileged) -> tuple[np.ndarray, Decision | None]:
        """a_ref, and the decision itself in every mode but `gated` (which needs G's probability)."""
        if priv.scenario != self.scenario:
            self.reset(priv.scenario)
        a_ref = self.reference_action(priv)
        if self.mode == "always":
            return a_ref, Decision(1, a_ref, 1.0)
        if self.mode == "never":
            return a_ref, Decision(0, a_ref, 0.0)
        if self.mode == "rule":
            g = int(self.pilot.decide(priv.state, self.geometry))
            return a_ref, Decision(g, a_ref, float(g))
        return a_ref, None

    def _gated(self, a_ref: np.ndarray, p: float) -> Decision:
        """The gated mode's draw g ~ Bernoulli(p), and the hold after a take-over."""
        if self._hold > 0:  # still holding from an earlier take-over (ExpertConfig.gate_hold_steps)
            self._hold -= 1
            return Decision(1, a_ref, p)
        g = int(self.rng.random() < p)
        if g:
            self._hold = max(0, self.ecfg.gate_hold_steps - 1)
        return Decision(g, a_ref, p)


def act_batch(experts: list[Expert], privs: list[Privileged]) -> list[Decision]:
    """`experts[i].act(privs[i])` for K drones, with G's predictions for all of them in one call: an actor's
    K drones (`iarl actor --envs K`) ask their expert service once a step. Each drone keeps its own expert
    (its scene, its pilot's state, its hold, its draws), so the decisions equal K separate `act` calls."""
    if len(experts) != len(privs):
        raise ValueError(f"{len(experts)} experts for {len(privs)} states")
    prepared = [e._reference(p) for e, p in zip(experts, privs, strict=True)]
    gated = [i for i, (_, d) in enumerate(prepared) if d is None]
    out = [d for _, d in prepared]
    if gated:
        gate = experts[gated[0]].gate
        if any(experts[i].gate is not gate for i in gated):
            raise ValueError("a batch of gated experts must share one gate model")
        probs = gate.probs(np.stack([experts[i].gate_input(privs[i]) for i in gated]))
        for i, p in zip(gated, probs, strict=True):
            out[i] = experts[i]._gated(prepared[i][0], float(p))
    return out  # type: ignore[return-value]
