"""Typed configuration with the paper's defaults, and the presets of `iarl up`.

Every number that comes from the paper says where; the ones we chose say why.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# --- observation layout (supplement Table S1) --------------------------------------------------------
DEPTH_H, DEPTH_W = 30, 45  # the 45 x 30 depth image, stored row-major as (H, W)
N_BINS = 20  # every scalar feature is discretised into 20 two-hot bins
# order of the 120 binned features: body vx, body vy (forward, right), ultrasonic left/front/right, goal angle
FEATURE_NAMES = ("vel_fwd", "vel_right", "us_left", "us_front", "us_right", "goal_angle")
N_FEATURES = N_BINS * len(FEATURE_NAMES)  # 120
ACTION_DIM = 2  # (pitch, roll) in [-1, 1]; +pitch flies forward (+y), +roll flies right (+x)
SEQ_LEN = 25  # the LSTM sees the last 25 frames (2.5 s)
GOAL_FEATURES = ("goal", "route")  # what the goal-angle feature points at (SimConfig.goal_feature)


@dataclass(frozen=True)
class SimConfig:
    """The simulated world of paper section 5.1 (docs/architecture.md, "Layout": sim/)."""

    dt: float = 0.1  # decisions at 10 Hz
    physics_hz: int = 240  # inner attitude / altitude / yaw loops (paper section 4.1: >= 240 Hz)
    max_steps: int = 600  # 60 s
    arena_x: tuple[float, float] = (0.0, 10.0)
    arena_y: tuple[float, float] = (0.0, 10.0)
    start: tuple[float, float] = (5.0, -1.0)
    goal: tuple[float, float] = (5.0, 11.0)
    goal_y: float = 11.0  # success when y >= goal_y
    height: float = 1.0
    heading: float = 1.5707963267948966  # +y, radians from world +x
    drone_radius: float = 0.19  # 0.38 m frame
    mass: float = 1.6
    max_tilt: float = 0.1  # action 1.0 means 0.1 rad
    # Aerodynamic drag per unit mass: linear + quadratic, so speed at full tilt settles near 1.16 m/s.
    drag_linear: float = 0.5
    drag_quadratic: float = 0.3
    collision_checks_per_step: int = 4  # contact queries per 0.1 s: at <= 1.2 m/s that is <= 3 cm apart
    # sensors
    hfov_deg: float = 87.0  # RealSense D4xx depth
    depth_max: float = 10.0  # clip range (m); depth is scaled to [0, 1] by this
    depth_near: float = 0.1
    ultrasonic_max: float = 4.0
    vel_range: float = 1.2  # body velocity bins span [-vel_range, vel_range] m/s
    depth_noise: float = 0.0  # std of additive noise on the scaled depth
    scalar_noise: float = 0.0  # std of additive noise on the scalars before binning (in their units)
    obs_delay_steps: int = 0  # the real drone saw 0.3-0.4 s: set 3 or 4 for sim-to-real studies
    # What the goal-angle feature points at. "goal": the goal point (the paper's "angle of direction to the
    # goal"). "route" (not the paper's; docs/results.md, "What pi_ref's labels depend on"): the next waypoint of
    # a route planned over the scene's map, as a navigation stack's global planner gives it (the expert's
    # cost-to-go, so the route keeps the planner's clearance).
    goal_feature: str = "goal"
    # reward (paper section 5.1)
    collision_penalty: float = 25.0
    intervention_penalty: float = 5.0  # b in r_mix = r - b g

    def __post_init__(self) -> None:
        if self.goal_feature not in GOAL_FEATURES:
            raise ValueError(f"goal_feature {self.goal_feature!r}: choose one of {', '.join(GOAL_FEATURES)}")


@dataclass(frozen=True)
class ScenarioConfig:
    n_scenes: int = 100
    n_train: int = 90  # scenes 0..89 are the paper's training set; 90..99 are its 10 test scenes
    # the last n_validation of the paper's 90 training scenes (80..89) are held out as validation scenes:
    # actors never fly them, and every choice (a hyperparameter, a deviation, G's design, a checkpoint) is judged
    # on them or on training statistics, so the test scenes are flown only for the report
    n_validation: int = 10
    base_seed: int = 2018
    min_obstacles: int = 8
    max_obstacles: int = 15
    wall_thickness: float = 0.1  # the paper gives width x height only; thin walls
    # obstacles are placed with centres in this box, keeping the start and goal areas clear
    place_x: tuple[float, float] = (0.5, 9.5)
    place_y: tuple[float, float] = (1.0, 9.0)


@dataclass(frozen=True)
class ExpertConfig:
    grid: int = 300  # 300 x 300 cells (supplement)
    grid_y: tuple[float, float] = (-1.5, 11.5)  # the grid covers the arena plus the start and the goal line
    inflate_margin: float = 0.15  # obstacles are inflated by drone radius + this margin
    # soft clearance cost of the planner (see iarl.expert.planner): a move costs up to 1 + clearance_weight
    # times its length at zero gap, falling to 1x at preferred_gap (beyond the pilot's 0.30 m take-over)
    preferred_gap: float = 0.9
    clearance_weight: float = 8.0
    # The supplement plans at 0.20 m/s. The start-to-goal line alone is 12 m, which at 0.20 m/s takes the
    # whole 600-step limit, so an expert at that speed could never reach the goal. We plan at 0.30 m/s.
    ref_speed: float = 0.30
    mpc_horizon: int = 3  # the next three planned positions are the targets
    mpc_input_weight: float = 1e-4
    # simulated safety pilot (labels for G)
    pilot_lookahead_s: float = 1.0
    pilot_take_over_clearance: float = 0.30  # predicted clearance (m) below which the pilot takes over
    pilot_hand_back_clearance: float = 0.60  # hysteresis: hand back only when clear by this much
    pilot_reaction_steps: int = 2  # 0.2 s reaction time
    pilot_min_hold_steps: int = 5  # once in, the pilot keeps control at least 0.5 s
    gate_frames: int = 50_000
    # What G models. "onset": the probability that the pilot seizes control in a state where the drone flies
    # itself (frames during the pilot's holds are left out of G's data); "control": whether the pilot is in
    # control at all. The pilot holds control by its own state (reaction delay, minimum hold, hysteresis),
    # which G's features cannot see, so a "control" G is soft far from danger (0.9 m here), and drawing g
    # from it afresh at every step takes over from a competent line (docs/results.md, "What holds IR").
    gate_labels: str = "control"
    # Steps the gated expert keeps control once G's draw took over (a person holds the sticks a while); 0 is
    # the paper's reading, a fresh draw from G at every step. Only meaningful with an "onset" G.
    gate_hold_steps: int = 0
    n_nearest: int = 10  # top-10 nearest obstacles are G's features


@dataclass(frozen=True)
class ModelConfig:
    """Policy and value nets share this structure, with separate parameters (paper section 4.2)."""

    conv_channels: tuple[int, int, int, int] = (16, 32, 32, 64)  # four conv + pool layers
    lstm_hidden: int = 128
    frame_embed: int = 128  # per-frame embedding (conv output + 120 features, projected) fed to the LSTM


@dataclass(frozen=True)
class AlgoConfig:
    """IARL-PPO and the baselines (supplement Table S2)."""

    algo: str = "iarl"  # iarl | iarl-noim | ppo | sl | dagger
    gamma: float = 0.96
    lam: float = 0.98
    lr_policy: float = 1e-4
    lr_value: float = 1e-3
    # The paper's minibatch is 32 samples (25-frame windows). Ours are 32 *sequences* (chunks of up to 25
    # steps): a recurrent step needs its sequence, and whole sequences keep the update fast on 2 cores. The
    # price is fewer gradient steps per epoch than the paper's (about 25x); see docs/results.md.
    minibatch: int = 32
    epochs: int = 20
    iteration_frames: int = 10_000
    d_targ: float = 0.003
    beta_init: float = 1.0
    alpha: float = 2.0  # imitation weight; 0 for iarl-noim
    loss_mean: str = (
        "all_steps"  # all_steps | per_term: what divides each sum of eq. IARL-PPO (iarl.algos.iarl)
    )
    # Intervention replay (a deviation, off by default): the paper's imitation term sees an intervened step in
    # the one iteration that collected it. With imitation_replay_frames > 0 the rows holding g = 1 steps are
    # kept (float16, oldest out beyond this many frames, as DAgger keeps its aggregate), and every minibatch
    # adds imitation_replay_rows of them, whose intervened steps enter the imitation term at the same weight
    # as the minibatch's own (docs/results.md, "Intervention replay").
    imitation_replay_frames: int = 0
    imitation_replay_rows: int = 4
    # Action repeat (supplement Table S2: 4 "in RL and IARL"): pi_theta draws an action every action_repeat
    # steps and the drone flies it until the next draw; the policy still sees every 10 Hz frame, and a step the
    # expert flew ends the hold. Only the drawn steps enter the surrogate and the KL (Chunk.sampled). The paper
    # does not say whether gamma and lambda are per step or per decision; with discount_per_decision they are
    # per decision (per step gamma ** (1 / action_repeat)). Default 1, 10 Hz decisions: see README, deviations.
    # Only `iarl ablate` flies it (the actors and the evaluator of a cluster run fly one decision per step).
    action_repeat: int = 1
    discount_per_decision: bool = False
    sigma2_init: float = 1.8
    normalize_values: bool = True  # critic learns running-normalised targets (iarl.algos.value_norm)
    seq_mode: str = "chunk"  # chunk | window
    seq_len: int = SEQ_LEN
    sl_epochs: int = 50
    dagger_aggregate_frames: int = 50_000  # the paper's period; the learner sets total_frames / dagger_refits
    dagger_refits: int = 20  # aggregation periods over a run: 1M / 50,000 in the paper
    # Refit on the aggregate with epochs * new / aggregate epochs (at least 1), so each refit does as many
    # gradient samples as the other methods' iterations on the same new frames: an equal compute budget. The
    # paper's 20 full epochs over a growing aggregate cost ~10x IARL's update at 20 refits (`paper` keeps it).
    dagger_equal_budget: bool = False
    dagger_max_frames: int = 500_000  # aggregate cap (float16 frames, about 1.4 GB in chunk mode)
    max_policy_lag: int = 2  # chunks older than this many versions are dropped
    drop_collided_iarl_episodes: bool = True  # the paper dropped the ~5% collided IARL episodes
    device: str = "cpu"


@dataclass(frozen=True)
class RunConfig:
    sim: SimConfig = field(default_factory=SimConfig)
    scenarios: ScenarioConfig = field(default_factory=ScenarioConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    total_frames: int = 1_000_000
    actors: int = 2
    eval_every: int = 1  # evaluate every k-th weights version


def _with(cfg: Any, **changes: Any) -> Any:
    return dataclasses.replace(cfg, **changes)


def preset(name: str) -> RunConfig:
    """`smoke`: a couple of minutes; `quick`: the README's job; `paper`: the paper's 1M frames; `real`: the
    paper's real-drone iterations (5,000 frames, 20 epochs)."""
    base = RunConfig()
    if name == "paper":
        return base
    if name == "quick":
        # 2 cores, well under an hour: iterations of 2,000 frames (the paper: 10,000; its real-drone runs:
        # 5,000) so the adaptive-KL budget d_targ is spent 50 times, 10 epochs of minibatches of 8 sequences
        # (about 200 samples, the paper's are 32), and the policy's lr scaled by the square root of that
        # ratio (1e-4 -> 3e-4), the rule for Adam (Malladi et al., 2022). docs/results.md has the runs.
        return _with(
            base,
            total_frames=100_000,
            algo=_with(
                base.algo,
                iteration_frames=2_000,
                epochs=10,
                minibatch=8,
                lr_policy=3e-4,
                sl_epochs=10,  # SL trains each iteration's pi_ref frames as often as IARL trains its own
                dagger_refits=10,
                dagger_equal_budget=True,
            ),
        )
    if name == "smoke":
        return _with(
            base,
            total_frames=3_000,
            algo=_with(
                base.algo,
                iteration_frames=1_000,
                epochs=1,
                sl_epochs=1,
                dagger_refits=3,
                dagger_equal_budget=True,
            ),
        )
    if name == "real":
        # the paper's real-world runs (section 5): IARL from a start-up policy with a person watching, 5,000
        # frames and 20 epochs an iteration, the paper's other settings
        return _with(base, algo=_with(base.algo, iteration_frames=5_000, epochs=20))
    raise ValueError(f"unknown preset {name!r}: choose {', '.join(PRESETS)}")


PRESETS = ("smoke", "quick", "paper", "real")
# the learner's LSTM input (docs/architecture.md, "Wire"): the stored state at a chunk's start, or the paper's
# 25-frame window
SEQ_MODES = ("chunk", "window")


def dagger_period(algo_cfg: AlgoConfig, total_frames: int) -> int:
    """DAgger's aggregation period, scaled with the run (the paper: 20 periods of 50,000 in 1M frames) so a
    short run trains too; never shorter than an iteration. Each period ends in one refit, one weights version."""
    return max(algo_cfg.iteration_frames, total_frames // max(1, algo_cfg.dagger_refits))


def cache_dir() -> Path:
    """Where generated artefacts (scenes, the default gate model) are cached: $IARL_CACHE or ~/.cache/iarl."""
    return Path(os.environ.get("IARL_CACHE", Path.home() / ".cache" / "iarl"))


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _override_value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def config_overrides(pairs: list[str], cfg_class: type, flag: str) -> dict[str, Any]:
    """`["alpha=10", "goal_feature=route"]` -> {"alpha": 10, "goal_feature": "route"}, checked against
    `cfg_class`'s fields so a typo is one clear error (ValueError naming `flag`), not a silent no-op."""
    fields = {f.name for f in dataclasses.fields(cfg_class)}
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(
                f"{flag} {pair!r}: expected FIELD=VALUE with FIELD one of {cfg_class.__name__}'s"
            )
        out[key] = _override_value(text)
    return out


def sim_config(pairs: list[str] | None, base: SimConfig | None = None) -> SimConfig:
    """The SimConfig of `--sim FIELD=VALUE` flags (iarl up, the actor, the evaluator, iarl eval, iarl ablate)."""
    return dataclasses.replace(base or SimConfig(), **config_overrides(pairs or [], SimConfig, "--sim"))
