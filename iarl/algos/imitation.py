"""Imitation baselines (paper section 3.1): behaviour cloning (`sl`) and DAgger (`dagger`).

Both minimise eq. Supervised-Learning, the squared error ||mu_theta(s_t) - a_ref_t||^2 (summed over the
two action dims, averaged over steps), on every valid step: in these modes the expert runs at every step,
so a_ref is always recorded. Only the policy net trains; the value net rides along unchanged so actors
load one uniform set of weights. sigma gets no gradient from this loss.
"""

from __future__ import annotations

import time

import torch

from iarl.algos.base import Algorithm
from iarl.algos.batch import Batch, rows_in_minibatches
from iarl.config import AlgoConfig, ModelConfig

DAGGER_MAX_FRAMES = 500_000  # ~1.4 GB of float16 frames in chunk mode; AlgoConfig.dagger_max_frames overrides


class Supervised(Algorithm):
    """The shared supervised loop: epochs of minibatches of sequences, MSE of mu_theta vs a_ref."""

    def __init__(self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, seed: int = 0) -> None:
        super().__init__(model_cfg, algo_cfg, seed)
        self.opt_pi = torch.optim.Adam(self.policy.parameters(), lr=algo_cfg.lr_policy)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"policy": self.opt_pi}

    @torch.no_grad()
    def mse(self, data: Batch) -> float:
        """Mean over valid steps of ||mu_theta(s) - a_ref||^2 with the current weights."""
        b = data.to(self.device)
        total = torch.zeros((), device=self.device)
        for rows in torch.arange(b.n_rows, device=self.device).split(64):
            inp, step = b.inputs(rows)
            total += (self.policy(inp)[0] - b.a_ref[step]).pow(2).sum(-1).sum()
        return float(total / max(1, b.n_steps))

    def fit(self, data: Batch, epochs: int) -> dict[str, float]:
        t_start = time.perf_counter()
        self.check_batch(data)
        b = data.to(self.device)
        epoch_losses: list[torch.Tensor] = []
        for _ in range(epochs):
            losses = []
            for rows in rows_in_minibatches(b.n_rows, self.algo_cfg.minibatch, self.generator):
                inp, step = b.inputs(rows.to(self.device))
                mu, _ = self.policy(inp)
                loss = (mu - b.a_ref[step]).pow(2).sum(-1).mean()
                self.opt_pi.zero_grad(set_to_none=True)
                loss.backward()
                self.opt_pi.step()
                losses.append(loss.detach())
            epoch_losses.append(torch.stack(losses).mean())
        elapsed = time.perf_counter() - t_start
        self.iterations += 1
        first = float(epoch_losses[0]) if epoch_losses else 0.0
        last = float(epoch_losses[-1]) if epoch_losses else 0.0
        return {
            "policy_loss": last,
            "imitation_loss": last,  # mean over the last epoch's minibatches
            "imitation_loss_first_epoch": first,
            "sigma": self.sigma(),
            "train_frames": float(b.n_steps),
            "epochs": float(epochs),
            "update_s": elapsed,
            "samples_per_s": epochs * b.n_steps / elapsed if elapsed > 0 else 0.0,
            "iteration": float(self.iterations),
            "trained": 1.0,
        }


class SL(Supervised):
    """Behaviour cloning: `sl_epochs` epochs over the frames it is given (flown by pi_ref)."""

    name = "sl"

    def _update(self, batch: Batch) -> dict[str, float]:
        self.frames += batch.n_steps
        return self.fit(batch, self.algo_cfg.sl_epochs) | {"frames": float(batch.n_steps)}


class DAgger(Supervised):
    """Aggregate every batch (flown by pi_theta, a_ref recorded); retrain `epochs` epochs over the whole
    aggregate each time `dagger_aggregate_frames` new frames have arrived. The aggregate keeps depth and
    features as float16 and drops the oldest frames beyond `max_frames`."""

    name = "dagger"

    def __init__(
        self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, seed: int = 0, max_frames: int | None = None
    ) -> None:
        super().__init__(model_cfg, algo_cfg, seed)
        self.max_frames = int(max_frames or getattr(algo_cfg, "dagger_max_frames", DAGGER_MAX_FRAMES))
        self.parts: list[Batch] = []
        self.new_frames = 0

    @property
    def dataset_frames(self) -> int:
        return sum(p.n_steps for p in self.parts)

    def _evict(self) -> None:
        excess = self.dataset_frames - self.max_frames
        while excess > 0 and self.parts:
            oldest = self.parts[0]
            if oldest.n_steps <= excess:
                self.parts.pop(0)
                excess -= oldest.n_steps
                continue
            self.parts[0] = oldest.without_oldest_frames(excess)
            break

    def _update(self, batch: Batch) -> dict[str, float]:
        self.check_batch(batch)
        self.frames += batch.n_steps
        self.parts.append(batch.to("cpu").with_depth_dtype(torch.float16))
        self.new_frames += batch.n_steps
        self._evict()
        stats = {"frames": float(batch.n_steps), "new_frames": float(self.new_frames)}
        if self.new_frames < self.algo_cfg.dagger_aggregate_frames:
            return stats | {
                "trained": 0.0,
                "dataset_frames": float(self.dataset_frames),
                "sigma": self.sigma(),
            }
        data = Batch.concat(self.parts)
        self.parts = [data]  # one block from now on: the next concat copies each frame once more only
        epochs = self.algo_cfg.epochs
        if self.algo_cfg.dagger_equal_budget:  # as many gradient samples as `epochs` over the new frames
            epochs = max(1, round(epochs * self.new_frames / max(1, data.n_steps)))
        self.new_frames = 0
        return (
            self.fit(data, epochs)
            | stats
            | {"dataset_frames": float(data.n_steps), "refit_epochs": float(epochs)}
        )

    def extra_state(self) -> dict:
        # the aggregate is part of the state: a resumed DAgger must train on the same data (float16, so
        # ~2.8 kB per frame in chunk mode, twice that in window mode)
        parts = [p.state_dict() for p in self.parts]
        return {"new_frames": self.new_frames, "max_frames": self.max_frames, "dataset": parts}

    def load_extra_state(self, state: dict) -> None:
        self.new_frames = int(state["new_frames"])
        self.max_frames = int(state["max_frames"])
        self.parts = [Batch.from_state_dict(p) for p in state["dataset"]]

    def rollback_extra_state(self) -> dict:
        # the parts by reference, not copied (up to 1.4 GB): an update only appends, replaces parts[0] by a
        # selection, or concatenates into a new Batch; it never writes into a part
        return {"new_frames": self.new_frames, "max_frames": self.max_frames, "parts": list(self.parts)}

    def load_rollback_extra_state(self, state: dict) -> None:
        self.new_frames, self.max_frames = state["new_frames"], state["max_frames"]
        self.parts = list(state["parts"])
