"""A start-up policy from recorded flights (paper section 5): `iarl finetune CHECKPOINT --data DATASET`.

Before IARL flies a real drone, the paper collects 100,000 frames of the pilot's manipulation and fine-tunes the
simulation-trained policy and value nets on them. Here the recorded flights are the learner's dataset
(`iarl/dataset.py`, one Parquet row per step). `finetune`:

- rebuilds each episode's steps in order and cuts them into the learner's 25-step windows with the frames before
  them as context (the window sequence mode, which needs no stored LSTM state);
- holds out a part of the episodes (seeded), so the label error it reports is on flights it did not fit;
- fits the policy's mean to the labels a_ref (the SL baseline's squared error) on the steps where the pilot had
  control (g = 1: on a recorded pilot flight, every step), or on every step with a label (`labels="all"`);
- fits the value net to the episodes' discounted returns of r_mix = r - b g, through IARL's value normaliser;
- writes an IARL checkpoint that `iarl learner --init-from` starts from (`initial_weights`).

An episode's last recorded step bootstraps nothing: the dataset does not hold the observation after it, so a
return there is the rewards' sum to the end of the recording.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iarl.config import DEPTH_H, DEPTH_W, SEQ_LEN, ModelConfig, SimConfig

LABELS = ("intervened", "all")


class FinetuneError(ValueError):
    """Data that cannot make a start-up policy (too few episodes, no labelled step): one line for the user."""


@dataclasses.dataclass
class Episodes:
    """The dataset's steps as window-mode chunks, and which episode each chunk belongs to."""

    chunks: list  # iarl.trajectory.Chunk
    episode_of: list[tuple[str, int]]  # (actor, episode) of each chunk


def episode_chunks(table) -> Episodes:
    """Window-mode chunks of every recorded episode (a pyarrow table of `iarl.dataset.schema()`), in step order;
    a gap in an episode's steps (a chunk never archived) starts a new run of windows without context across it."""
    from iarl.trajectory import Chunk

    if table.num_rows == 0:
        raise FinetuneError("the dataset holds no step")
    cols = {name: table.column(name) for name in table.column_names}
    actor = np.asarray(cols["actor"].to_pylist(), dtype=object)
    episode = cols["episode"].to_numpy()
    t = cols["t"].to_numpy()

    def fixed(name: str, *shape: int) -> np.ndarray:
        return cols[name].combine_chunks().values.to_numpy().reshape(-1, *shape).astype(np.float32)

    depth, features = fixed("depth", DEPTH_H, DEPTH_W), fixed("features", cols["features"].type.list_size)
    action, a_ref = fixed("action", 2), fixed("a_ref", 2)
    scalars = {n: cols[n].to_numpy() for n in ("g", "reward", "terminated", "truncated", "logp", "version")}
    scenario = cols["scenario"].to_numpy()
    order = np.lexsort((t, episode, actor))
    chunks, owner = [], []
    seq: dict[str, int] = {}
    i = 0
    while i < len(order):
        # one run: the same episode, steps t, t + 1, ... with no gap
        j = i + 1
        while (
            j < len(order)
            and actor[order[j]] == actor[order[i]]
            and episode[order[j]] == episode[order[i]]
            and t[order[j]] == t[order[j - 1]] + 1
        ):
            j += 1
        run = order[i:j]
        for start in range(0, len(run), SEQ_LEN):
            steps = run[start : start + SEQ_LEN]
            ctx = run[max(0, start - (SEQ_LEN - 1)) : start]
            nxt = run[start + len(steps)] if start + len(steps) < len(run) else steps[-1]
            name = str(actor[steps[0]])
            seq[name] = seq.get(name, -1) + 1
            terminated = scalars["terminated"][steps].astype(np.uint8)
            truncated = scalars["truncated"][steps].astype(np.uint8)
            if start + len(steps) == len(run) and not (terminated[-1] or truncated[-1]):
                truncated[-1] = 1  # the recording ends here: the last window ends its episode's data
            chunks.append(
                Chunk(
                    actor=name,
                    episode=int(episode[steps[0]]),
                    seq=seq[name],
                    version=int(scalars["version"][steps[0]]),
                    scenario=int(scenario[steps[0]]),
                    t0=int(t[steps[0]]),
                    depth=depth[steps],
                    features=features[steps],
                    action=action[steps],
                    a_ref=a_ref[steps],
                    g=scalars["g"][steps].astype(np.uint8),
                    reward=scalars["reward"][steps].astype(np.float32),
                    terminated=terminated,
                    truncated=truncated,
                    logp=scalars["logp"][steps].astype(np.float32),
                    next_depth=depth[nxt],
                    next_features=features[nxt],
                    state=np.zeros((0, ModelConfig().lstm_hidden), np.float32),
                    context_depth=depth[ctx],
                    context_features=features[ctx],
                )
            )
            owner.append((name, int(episode[steps[0]])))
        i = j
    return Episodes(chunks, owner)


def split_episodes(episodes: Episodes, holdout: float, seed: int) -> tuple[list, list]:
    """(fit, held-out) chunks, whole episodes on each side; at least one episode held out and one fitted."""
    names = sorted(set(episodes.episode_of))
    if len(names) < 2:
        raise FinetuneError(f"the dataset holds {len(names)} episode(s): a held-out part needs at least 2")
    rng = np.random.default_rng(seed)
    n_out = min(len(names) - 1, max(1, round(holdout * len(names))))
    out = {names[k] for k in rng.permutation(len(names))[:n_out]}
    fit = [c for c, e in zip(episodes.chunks, episodes.episode_of, strict=True) if e not in out]
    held = [c for c, e in zip(episodes.chunks, episodes.episode_of, strict=True) if e in out]
    return fit, held


def discounted_returns(batch, gamma: float):
    """G_t = r_mix_t + gamma G_{t+1} along each episode's rows (a row links to the next with `link_next`); zero
    after a termination and after the last recorded step."""
    import torch

    g = torch.zeros(batch.n_steps)
    ret = 0.0
    rows = batch.row.tolist()
    r = batch.r_mix.tolist()
    done = (batch.terminated | batch.truncated).tolist()
    link = batch.link_next.tolist()
    for k in range(batch.n_steps - 1, -1, -1):
        last_of_row = k == batch.n_steps - 1 or rows[k + 1] != rows[k]
        if done[k] or (last_of_row and not link[rows[k]]):
            ret = 0.0
        ret = r[k] + gamma * ret
        g[k] = ret
    return g


def initial_weights(algo, path: str | Path) -> dict[str, Any]:
    """Load a checkpoint's (or a study pair's final_weights.npz's) policy and value nets into `algo`, and its
    value normaliser where both have one; nothing else (optimizers, counters) carries over. Returns what was
    loaded. Raises ValueError (one line) for a file that does not hold this model."""
    from iarl.algos import CheckpointError, load_checkpoint
    from iarl.export import ExportError, load_policy

    path = Path(path)
    norm = None
    if path.suffix.lower() == ".pt":
        # read once: the nets and, where both have one, the value normaliser
        try:
            ckpt = load_checkpoint(path, model=algo.model)
        except CheckpointError as e:
            raise ValueError(str(e)) from None
        algo.model.load_weights({k: v.detach().cpu().numpy() for k, v in ckpt["state"]["model"].items()})
        extra = ckpt["state"].get("extra") or {}
        norm = extra.get("value_norm") if isinstance(extra, dict) else None
        if isinstance(norm, dict) and getattr(algo, "value_norm", None) is not None:
            algo.value_norm.load_state_dict(norm)
        else:
            norm = None
        kind, version = "checkpoint", int(ckpt["extra"].get("version", 0))
    else:
        try:
            source = load_policy(path)
        except ExportError as e:
            raise ValueError(str(e)) from None
        algo.model.load_weights(source.weights)
        kind, version = source.kind, source.version
    return {"path": str(path), "kind": kind, "version": version, "value_norm": norm is not None}


def _errors(algo, batch, labelled) -> dict[str, float]:
    """Held-out figures: the policy mean's squared error on the labels, and the value's on the returns."""
    import torch

    with torch.no_grad():
        b = batch
        sq, n, v_sq = 0.0, 0, 0.0
        returns = discounted_returns(b, algo.algo_cfg.gamma)
        for rows in torch.arange(b.n_rows).split(64):
            inp, step = b.inputs(rows)
            mu = algo.policy(inp)[0]
            mask = labelled[step]
            sq += float((mu[mask] - b.a_ref[step][mask]).pow(2).sum())
            n += int(mask.sum())
            v = algo.value_norm.denormalize(algo.value(inp)) if algo.value_norm else algo.value(inp)
            v_sq += float((v - returns[step]).pow(2).sum())
        return {
            "label_mse": sq / max(1, n),
            "value_mse": v_sq / max(1, b.n_steps),
            "labelled_steps": float(n),
        }


def finetune(
    data: Sequence[Path],
    out: Path,
    start: Path | None = None,
    *,
    epochs: int = 20,
    holdout: float = 0.1,
    labels: str = "intervened",
    seed: int = 0,
    sim: SimConfig | None = None,
    progress: Callable[[int, dict], None] | None = None,
) -> dict[str, Any]:
    """Fit a start-up policy on the datasets `data` from `start` (a checkpoint or final_weights.npz; None: an
    untrained one) and save it to `out`; the held-out errors before and after, and the sizes."""
    import torch

    from iarl.algos import Batch, make_algorithm, save_checkpoint
    from iarl.algos.batch import rows_in_minibatches
    from iarl.config import preset
    from iarl.dataset import read_table

    if labels not in LABELS:
        raise FinetuneError(f"labels must be one of {', '.join(LABELS)}")
    sim = sim or SimConfig()
    episodes = episode_chunks(read_table(data))
    fit_chunks, held_chunks = split_episodes(episodes, holdout, seed)
    cfg = dataclasses.replace(preset("paper").algo, algo="iarl", seq_mode="window")
    algo = make_algorithm("iarl", ModelConfig(), cfg, seed=seed)
    loaded = initial_weights(algo, start) if start is not None else None
    b = sim.intervention_penalty
    fit, held = Batch.from_chunks(fit_chunks, cfg, b), Batch.from_chunks(held_chunks, cfg, b)

    def wanted(batch) -> torch.Tensor:
        return batch.g.clone() if labels == "intervened" else torch.ones(batch.n_steps, dtype=torch.bool)

    fit_labelled, held_labelled = wanted(fit), wanted(held)
    if not bool(fit_labelled.any()):
        raise FinetuneError("no step of the fitted episodes has a label (g = 1): pass --labels all")
    before = _errors(algo, held, held_labelled)
    returns = discounted_returns(fit, cfg.gamma)
    if algo.value_norm is not None:
        algo.value_norm.update(returns, algo.value.head)
    targets = algo.value_norm.normalize(returns) if algo.value_norm is not None else returns
    for epoch in range(epochs):
        pi_losses, v_losses = [], []
        for rows in rows_in_minibatches(fit.n_rows, cfg.minibatch, algo.generator):
            inp, step = fit.inputs(rows)
            mask = fit_labelled[step]
            if bool(mask.any()):
                mu = algo.policy(inp)[0]
                loss = (mu[mask] - fit.a_ref[step][mask]).pow(2).sum(-1).mean()
                algo.opt_pi.zero_grad(set_to_none=True)
                loss.backward()
                algo.opt_pi.step()
                pi_losses.append(float(loss))
            v_loss = (algo.value(inp) - targets[step]).pow(2).mean()
            algo.opt_v.zero_grad(set_to_none=True)
            v_loss.backward()
            algo.opt_v.step()
            v_losses.append(float(v_loss))
        if progress is not None:
            progress(
                epoch + 1,
                {
                    "label_loss": float(np.mean(pi_losses or [math.nan])),
                    "value_loss": float(np.mean(v_losses)),
                },
            )
    after = _errors(algo, held, held_labelled)
    result = {
        "start": loaded,
        "episodes": len(set(episodes.episode_of)),
        "fit_steps": fit.n_steps,
        "held_out_steps": held.n_steps,
        "labels": labels,
        "epochs": epochs,
        "held_out_before": before,
        "held_out_after": after,
        "out": str(out),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, algo, extra={"version": 0, "frames_total": 0, "finetune": result})
    return result
