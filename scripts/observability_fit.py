"""How well can pi_ref's action be predicted from what the policy sees, and from what it does not? (docs/results.md)

    python scripts/observability_fit.py CHECKPOINT [FRAMES] [--data=F.npz] [--inputs policy,+plan,...]

Flies FRAMES (default 30,000) on the training scenes with the checkpoint's policy through the gated expert,
as IARL trains, and records at every step the policy's observation, pi_ref's action a_ref (its label on every
frame, as DAgger's), G's probability (and what it would be with the drone level), and four things the policy
never sees: a ring of 16 range rays round the drone, the ten nearest obstacles in the body frame (G's own
features), the planner's next three targets and the drone's attitude. It then fits the same regressor (the policy's conv + LSTM over 25-frame sequences, tanh head) to
a_ref from four inputs, each from the same seed, trained on the episodes of 4 scenes in 5 and scored on the
held-out fifth of the scenes:

  policy      the policy's observation (depth, velocity, three ultrasonic ranges, goal angle)
  +ring       ... and the 16 rays (two-hot binned as the ultrasonic ranges are)
  +nearest    ... and the ten nearest obstacles (G's features)
  +plan       ... and the planner's next three targets (where pi_ref is going, from the whole map)
  +attitude   the policy's observation and the drone's pitch, roll and their rates (an IMU's, which the
              paper's policy is not given)
  +attitude+plan  both
  route       the policy's observation with its goal angle replaced by the planned route's direction (the
              angle to the planner's next target), the same 120 features
  route+attitude  ... and the attitude

It prints one JSON line per input: the held-out mean squared error per action axis over all steps, over
the steps where G's probability exceeds 0.05 (near obstacles), and over the steps where G took over; and the
same for predicting zero, for scale. Run it alone: on 2 cores it slows a training run beside it.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from iarl.algos import make_algorithm
from iarl.algos.checkpoint import load_checkpoint
from iarl.config import DEPTH_H, DEPTH_W, N_BINS, N_FEATURES, SEQ_LEN, ExpertConfig, ModelConfig, preset
from iarl.expert.expert import Expert
from iarl.expert.gate import GateModel, gate_features
from iarl.expert.gate_fit import ensure_default_gate
from iarl.policy.model import FrameEncoder, PolicyRunner
from iarl.rollout import run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv
from iarl.sim.sensors import two_hot

RING = np.linspace(-math.pi, math.pi, 16, endpoint=False)  # 16 rays, 22.5 degrees apart, + to the right
HELD_OUT = 5  # scenes whose index % 5 == 0 are held out
DANGER_P = 0.05
EPOCHS = 8
INPUTS = ("policy", "+ring", "+nearest", "+plan", "+attitude", "+attitude+plan", "route", "route+attitude")


def collect(ckpt_path: str, frames: int, seed: int = 11) -> dict[str, np.ndarray]:
    torch.set_num_threads(1)  # one env step at a time: more threads only contend
    run_cfg = preset("quick")
    algo = make_algorithm("iarl", ModelConfig(), run_cfg.algo, seed=0)
    algo.load_state_dict(load_checkpoint(ckpt_path)["state"])
    runner = PolicyRunner(ModelConfig(), algo.algo_cfg.seq_mode)
    runner.load_weights(algo.export_weights())
    scenes = scen.split(scen.generate())[0]
    env = NavigationEnv(scenes=scenes)
    ecfg = ExpertConfig()
    expert = Expert(ecfg=ecfg, gate=GateModel(ensure_default_gate()), mode="gated", seed=seed)
    rng = np.random.default_rng([seed, 1])
    cols: dict[str, list] = {
        k: []
        for k in ("depth", "features", "ring", "nearest", "plan", "attitude", "p_level", "a_ref", "p", "g")
    }
    episode_of: list[int] = []
    scene_of: list[int] = []
    spacing = ecfg.ref_speed * env.cfg.dt
    t0 = time.monotonic()
    episode = 0

    def record_state(_obs: dict) -> None:
        s = env.privileged().state
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        cols["ring"].append(env.world.ranges(s, RING))
        gf = gate_features(s, env.geometry, ecfg.n_nearest)
        cols["nearest"].append(gf[4:])
        gf[0:2] = 0.0  # G's probability had the drone been level: how much of G's call is the tilt
        cols["p_level"].append(expert.gate.prob(gf))
        rel = np.array(expert.plan.targets(s.x, s.y, ecfg.mpc_horizon, spacing)) - (s.x, s.y)
        cols["plan"].append(np.stack([rel @ (cy, sy), rel @ (sy, -cy)], axis=1).reshape(-1))
        tilt, rate = env.cfg.max_tilt, env.cfg.max_tilt / env.cfg.dt
        cols["attitude"].append([s.pitch / tilt, s.roll / tilt, s.pitch_rate / rate, s.roll_rate / rate])

    def on_transition(info) -> None:
        cols["depth"].append(info.obs["depth"].astype(np.float16))
        cols["features"].append(info.obs["features"].astype(np.float32))
        cols["a_ref"].append(info.decision.a_ref)
        cols["p"].append(info.decision.p)
        cols["g"].append(info.g)
        episode_of.append(episode)
        scene_of.append(env.scene.index)

    while len(episode_of) < frames:
        scene = scenes[int(rng.integers(len(scenes)))]
        expert.reset(scene.index)
        run_episode(
            env, runner, expert.act, rng, scene, before_step=record_state, on_transition=on_transition
        )
        episode += 1
        n = len(episode_of)
        print(
            f"collected {n}/{frames} frames, {n / (time.monotonic() - t0):.0f}/s", file=sys.stderr, end="\r"
        )
    env.close()
    print(file=sys.stderr)
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["episode"], out["scene"] = np.asarray(episode_of), np.asarray(scene_of)
    return out


def inputs(data: dict[str, np.ndarray], name: str) -> np.ndarray:
    """The per-frame feature vector of one input; obstacle coordinates scaled to about [-1, 1] by 4 m."""
    parts = [data["features"]]
    if name.startswith("route"):  # the goal angle's 20 bins replaced by the planned route's direction
        route = data["plan"].reshape(len(data["plan"]), -1, 2)[:, 0]
        angle = np.arctan2(route[:, 1], route[:, 0])
        parts = [data["features"][:, : N_FEATURES - N_BINS], two_hot(angle, -math.pi, math.pi)]
    if name == "route+attitude":
        parts.append(data["attitude"])
    if name.startswith("+attitude"):
        parts.append(data["attitude"])
    if name == "+attitude+plan":
        parts.append(data["plan"] / 0.1)
    if name in ("+ring", "+nearest", "+plan"):
        parts.append(two_hot(data["ring"].reshape(-1), 0.0, 4.0).reshape(len(data["ring"]), -1))
    if name in ("+nearest", "+plan"):
        near = data["nearest"].reshape(len(data["nearest"]), -1, 3)
        present = ~np.isnan(near[:, :, 1])
        coords = np.nan_to_num(near[:, :, 1:] / 4.0).reshape(len(near), -1)
        parts += [coords, present.astype(np.float32)]
    if name == "+plan":
        parts.append(data["plan"] / 0.1)
    return np.concatenate(parts, axis=1).astype(np.float32)


class Regressor(nn.Module):
    """The policy's structure (iarl.policy.model: frame encoder, LSTM, tanh head) on n_features features."""

    def __init__(self, n_features: int, cfg: ModelConfig = ModelConfig()) -> None:  # noqa: B008
        super().__init__()
        self.encoder = FrameEncoder(cfg, n_features)
        self.lstm = nn.LSTM(cfg.frame_embed, cfg.lstm_hidden, batch_first=True)
        self.head = nn.Linear(cfg.lstm_hidden, 2)

    def forward(self, depth: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """depth (B, T, H, W), feats (B, T, F) -> actions (B, T, 2)."""
        b, t = depth.shape[:2]
        e = self.encoder(depth.reshape(b * t, DEPTH_H, DEPTH_W), feats.reshape(b * t, -1))
        out, _ = self.lstm(e.view(b, t, -1))
        return torch.tanh(self.head(out))


def sequences(data: dict[str, np.ndarray]) -> np.ndarray:
    """Start rows of non-overlapping SEQ_LEN-frame sequences inside one episode each."""
    starts = []
    ep = data["episode"]
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        starts.extend(rows[0 : len(rows) - SEQ_LEN + 1 : SEQ_LEN])
    return np.asarray(starts)


def fit(data: dict[str, np.ndarray], name: str, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    feats = torch.from_numpy(inputs(data, name))
    depth = torch.from_numpy(data["depth"].astype(np.float32))
    target = torch.from_numpy(data["a_ref"].astype(np.float32))
    starts = sequences(data)
    held = (data["scene"][starts] % HELD_OUT) == 0
    train, test = starts[~held], starts[held]
    offs = np.arange(SEQ_LEN)
    model = Regressor(feats.shape[1])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = np.random.default_rng(seed)
    t0 = time.monotonic()
    for epoch in range(EPOCHS):
        for mb in np.array_split(gen.permutation(train), max(1, len(train) // 32)):
            idx = torch.from_numpy(mb[:, None] + offs)
            loss = ((model(depth[idx], feats[idx]) - target[idx]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        print(f"{name}: epoch {epoch + 1}/{EPOCHS}, {time.monotonic() - t0:.0f} s", file=sys.stderr, end="\r")
    print(file=sys.stderr)
    with torch.no_grad():
        seen = torch.from_numpy(train[: len(test)][:, None] + offs)
        train_mse = float(((model(depth[seen], feats[seen]) - target[seen]) ** 2).mean())
        idx = torch.from_numpy(test[:, None] + offs)
        err = ((model(depth[idx], feats[idx]) - target[idx]) ** 2).mean(-1).reshape(-1).numpy()
    rows = (test[:, None] + offs).reshape(-1)
    zero = (data["a_ref"][rows] ** 2).mean(-1)
    danger, taken = data["p"][rows] > DANGER_P, data["g"][rows] == 1

    def split(e: np.ndarray) -> dict:
        return {"all": float(e.mean()), "p>0.05": float(e[danger].mean()), "g=1": float(e[taken].mean())}

    return {
        "input": name,
        "features": int(feats.shape[1]),
        "train_mse": train_mse,
        "held_out_mse": split(err),
        "predict_zero_mse": split(zero),
        "held_out_steps": {"all": len(rows), "p>0.05": int(danger.sum()), "g=1": int(taken.sum())},
        "train_sequences": len(train),
        "seconds": round(time.monotonic() - t0),
    }


def main() -> None:
    torch.set_num_threads(2)
    args = [a for a in sys.argv[1:] if not a.startswith("--")][:2]
    cache = next((a.split("=", 1)[1] for a in sys.argv[1:] if a.startswith("--data=")), None)
    if cache and Path(cache).is_file():
        data = dict(np.load(cache))
    else:
        data = collect(args[0], int(args[1]) if len(args) > 1 else 30_000)
        if cache:
            np.savez_compressed(cache, **data)
    n = len(data["g"])
    summary = {
        "frames": n,
        "episodes": len(np.unique(data["episode"])),
        "ir": float(data["g"].mean()),
        "mean_p": float(data["p"].mean()),
        "mean_p_level": float(data["p_level"].mean()),
        "a_ref_mean_square": float((data["a_ref"] ** 2).mean()),
        "a_ref_saturated": float((np.abs(data["a_ref"]) > 0.99).mean()),
    }
    print(json.dumps(summary), flush=True)
    names = sys.argv[sys.argv.index("--inputs") + 1].split(",") if "--inputs" in sys.argv else INPUTS
    for name in names:
        print(json.dumps(fit(data, name)), flush=True)


if __name__ == "__main__":
    main()
