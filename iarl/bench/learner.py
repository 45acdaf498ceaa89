"""Learner throughput: a full IARL update against a bare torch loop on the same model and shapes.

Samples are training steps through forward + backward + Adam, counted `epochs` times per step (one
sample = one step of one sequence in one epoch). The IARL figure is the whole `IARL.update` call: the
no-grad passes for values / old policy / post-update KL, GAE, and the epochs. The bound is a bare loop
over the same minibatch shapes with the same nets: inputs prebuilt, losses reduced to plain MSEs, no
bookkeeping. ratio = iarl / bound (1.0 means the algorithm adds nothing).
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from iarl.algos.base import tune_malloc, tune_process
from iarl.algos.batch import Batch, rows_in_minibatches, synthetic_chunks
from iarl.algos.iarl import IARL
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import ActorCritic, check_seq_mode


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _bound(
    model_cfg: ModelConfig, algo_cfg: AlgoConfig, batch: Batch, epochs: int, seed: int
) -> tuple[int, float]:
    """A bare forward + backward + Adam loop over prebuilt minibatches; returns (samples, seconds)."""
    device = torch.device(algo_cfg.device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ActorCritic(model_cfg, algo_cfg.sigma2_init).to(device)
    opt_pi = torch.optim.Adam(model.policy.parameters(), lr=algo_cfg.lr_policy)
    opt_v = torch.optim.Adam(model.value.parameters(), lr=algo_cfg.lr_value)
    gen = torch.Generator().manual_seed(seed)
    mbs = [
        batch.inputs(rows.to(device)) for rows in rows_in_minibatches(batch.n_rows, algo_cfg.minibatch, gen)
    ]
    a_ref, target = batch.a_ref, batch.r_mix
    _sync(device)
    t0 = time.perf_counter()
    samples = 0
    for _ in range(epochs):
        for inp, step in mbs:
            mu, log_std = model.policy(inp)
            loss = (mu - a_ref[step]).pow(2).sum(-1).mean() + log_std.sum() * 0.0
            loss = loss + (model.value(inp) - target[step]).pow(2).mean()
            opt_pi.zero_grad(set_to_none=True)
            opt_v.zero_grad(set_to_none=True)
            loss.backward()
            opt_pi.step()
            opt_v.step()
            samples += int(step.shape[0])
    _sync(device)
    return samples, time.perf_counter() - t0


def run_mode(
    mode: str, seconds_budget: float = 60.0, device: str = "cpu", sequences: int = 64, seed: int = 0
) -> dict[str, float]:
    """Throughput of one seq mode within about `seconds_budget` seconds.

    The host may be shared, so the two loops alternate in rounds (bound, IARL, IARL, bound, ...) and the
    medians over rounds are reported, with the ratio taken within each round.
    """
    check_seq_mode(mode)
    tune_process()  # as a learner process has it (an Algorithm sets it too)
    model_cfg = ModelConfig()
    base = AlgoConfig(seq_mode=mode, device=device)
    dev = torch.device(device)
    batch = Batch.from_chunks(synthetic_chunks(sequences, base, model_cfg.lstm_hidden, seed=seed), base)
    dev_batch = batch.to(dev)

    # warm up (oneDNN / cuDNN pick kernels on first use), then time one epoch of the bound
    _bound(model_cfg, base, dev_batch, 1, seed)
    epoch_s = min(_bound(model_cfg, base, dev_batch, 1, seed)[1] for _ in range(2))
    # A round is one bound run and one update of `epochs` epochs each: ~ 2.1 x epochs x epoch_s (the
    # update's no-grad passes add ~ 3 / (6 x epochs)). The paper's 20 epochs where three rounds fit the
    # budget, fewer (>= 4) otherwise; medians need three rounds.
    epochs = int(max(4, min(base.epochs, seconds_budget / (3 * 2.1 * epoch_s))))
    rounds = int(max(1, min(5, seconds_budget / (2.1 * epochs * epoch_s))))
    cfg = dataclasses.replace(base, epochs=epochs)
    algo = IARL(model_cfg, cfg, seed=seed)
    iarl_sps, bound_sps, ratios, update_s = [], [], [], []
    for r in range(rounds):
        if r % 2 == 0:
            n, secs = _bound(model_cfg, cfg, dev_batch, epochs, seed)
            stats = algo.update(batch)
        else:
            stats = algo.update(batch)
            n, secs = _bound(model_cfg, cfg, dev_batch, epochs, seed)
        iarl_sps.append(stats["samples_per_s"])
        bound_sps.append(n / secs)
        ratios.append(iarl_sps[-1] / bound_sps[-1])
        update_s.append(stats["update_s"])
    return {
        "iarl_samples_per_s": statistics.median(iarl_sps),
        "bound_samples_per_s": statistics.median(bound_sps),
        "ratio": statistics.median(ratios),
        "iarl_best_samples_per_s": max(iarl_sps),
        "bound_best_samples_per_s": max(bound_sps),
        "ratio_best": max(iarl_sps) / max(bound_sps),
        "rounds": float(rounds),
        "epochs": float(epochs),
        "sequences": float(batch.n_rows),
        "frames": float(batch.n_steps),
        "minibatch_sequences": float(cfg.minibatch),
        "update_s": statistics.median(update_s),
    }


def matmul_flops(device: str = "cpu", n: int = 2048, seconds: float = 3.0) -> float:
    """FLOP/s of a large float32 matmul on this process's threads: what the same cores do at their best."""
    dev = torch.device(device)
    a = torch.randn(n, n, device=dev)
    b = torch.randn(n, n, device=dev)
    (a @ b).sum().item()  # warm-up
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        c = a @ b
        reps += 1
    _sync(dev)
    c.sum().item()
    return 2.0 * n**3 * reps / (time.perf_counter() - t0)


def update_flops_per_sample(mode: str, device: str = "cpu", sequences: int = 8) -> float:
    """FLOPs of one training sample (forward + backward of the policy and value nets, per step), counted
    by torch's FlopCounterMode on one minibatch of the bench's shapes."""
    from torch.utils.flop_counter import FlopCounterMode

    model_cfg = ModelConfig()
    cfg = AlgoConfig(seq_mode=mode, device=device)
    batch = Batch.from_chunks(synthetic_chunks(sequences, cfg, model_cfg.lstm_hidden, seed=0), cfg)
    model = ActorCritic(model_cfg, cfg.sigma2_init).to(torch.device(device))
    rows = torch.arange(batch.n_rows)
    inp, step = batch.to(torch.device(device)).inputs(rows)
    with FlopCounterMode(display=False) as counter:
        mu, _ = model.policy(inp)
        loss = mu.pow(2).mean() + model.value(inp).pow(2).mean()
        loss.backward()
    return counter.get_total_flops() / max(1, int(step.shape[0]))


def run(mode: str = "both", seconds_budget: float = 180.0, device: str = "cpu") -> dict:
    """Measure `mode` ("chunk", "window" or "both", splitting the budget). Prints nothing.

    Returns {"device", "threads", "malloc_tuned", "results": {mode: {iarl_samples_per_s,
    bound_samples_per_s, ratio (medians over rounds), iarl_best_samples_per_s, bound_best_samples_per_s,
    ratio_best, rounds, epochs, sequences, frames, minibatch_sequences, update_s}}}.
    """
    tune_process()
    modes = ("chunk", "window") if mode == "both" else (check_seq_mode(mode),)
    results = {m: run_mode(m, seconds_budget / len(modes), device) for m in modes}
    peak = matmul_flops(device)
    for m, r in results.items():
        per_sample = update_flops_per_sample(m, device)
        r["flops_per_sample"] = per_sample
        r["iarl_flops_per_s"] = r["iarl_samples_per_s"] * per_sample
        r["fraction_of_matmul_flops"] = r["iarl_flops_per_s"] / peak
    return {
        "matmul_flops_per_s": peak,
        "device": device,
        "threads": torch.get_num_threads(),
        "malloc_tuned": tune_malloc(),
        "results": results,
    }
