"""IARL (Imitation) with PPO, supplement eq. IARL-PPO, read top to bottom.

    L_pi(theta) = - mean_{g=0}[ A_t * pi_theta(a_t|s_t) / pi_theta'(a_t|s_t) ]
                  + beta  * mean_{g=0}[ KL(pi_theta'(.|s_t) || pi_theta(.|s_t)) ]
                  + alpha * mean_{g=1}[ ||mu_theta(s_t) - a_ref_t||^2 ]
    L_V(phi)    =   mean_{all valid t}[ (V_phi(s_t) - V_hat_t)^2 ]                       (eq. ValueLoss)

A_t is GAE over all steps (the value backs up through intervened states) with r_mix = r - b g (eq.
IARL-Reward); V_hat_t is the n-step target of eq. ValueEstimate. Choices the paper leaves open:

* pi_theta'(a_t|s_t) in the ratio is the *behaviour* log-prob the actor stored (Chunk.logp), so data from
  an older weights version is corrected by the stored ratio. The KL term uses the mean and sigma of
  pi_theta' recomputed once per iteration with the weights before the update (the chunk stores no mean).
* A minibatch is 32 *sequences* (chunks of up to 25 steps; in window mode each step is its own 25-frame
  window built from shared frame embeddings), not 32 steps: a recurrent step needs its sequence.
* Advantages are normalised (zero mean, unit std) over the g = 0 steps, the only ones the surrogate sees.
* The means are over the minibatch's g = 0 (resp. g = 1, resp. valid) steps; an empty set gives 0.
* beta is adapted once per iteration from the mean KL over the batch's g = 0 steps, measured after the
  epochs, exactly as the PPO paper's adaptive-KL variant.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from iarl.algos.base import Algorithm
from iarl.algos.batch import Batch, rows_in_minibatches
from iarl.algos.returns import gae, nstep_returns
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import gaussian_kl, gaussian_logp

EVAL_ROWS = 64  # rows per no-grad forward in the passes before and after the epochs


def adapt_beta(beta: float, kl: float, d_targ: float) -> float:
    """PPO paper, section 4: d < d_targ / 1.5 -> beta / 2; d > d_targ * 1.5 -> beta * 2."""
    if kl < d_targ / 1.5:
        return beta / 2.0
    if kl > d_targ * 1.5:
        return beta * 2.0
    return beta


class IARL(Algorithm):
    name = "iarl"
    uses_expert = True  # False: every valid step is on-policy (plain PPO)

    def __init__(self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, alpha: float | None = None, seed: int = 0):
        super().__init__(model_cfg, algo_cfg, seed)
        self.alpha = float(algo_cfg.alpha if alpha is None else alpha)
        self.beta = float(algo_cfg.beta_init)
        self.opt_pi = torch.optim.Adam(self.policy.parameters(), lr=algo_cfg.lr_policy)
        self.opt_v = torch.optim.Adam(self.value.parameters(), lr=algo_cfg.lr_value)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"policy": self.opt_pi, "value": self.opt_v}

    def extra_state(self) -> dict:
        return {"beta": self.beta, "alpha": self.alpha}

    def load_extra_state(self, state: dict) -> None:
        self.beta, self.alpha = float(state["beta"]), float(state["alpha"])

    # --- passes without gradient ----------------------------------------------------------------------

    @torch.no_grad()
    def evaluate(self, b: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """V(s_t) and pi's mean for every step, and V(next obs) for every row, with the current weights."""
        values = torch.zeros(b.n_steps, device=b.device)
        mu = torch.zeros(b.n_steps, 2, device=b.device)
        boot = torch.zeros(b.n_rows, device=b.device)
        for rows in torch.arange(b.n_rows, device=b.device).split(EVAL_ROWS):
            inp, step = b.inputs(rows, with_next=True)
            is_step = step >= 0
            v = self.value(inp)
            values[step[is_step]] = v[is_step]
            boot[rows] = v[~is_step]  # exactly one next-observation output per row, in row order
            mu[step[is_step]] = self.policy(inp)[0][is_step]
        return values, mu, boot

    @torch.no_grad()
    def mean_kl(self, b: Batch, old_mu: torch.Tensor, old_log_std: torch.Tensor, on: torch.Tensor) -> float:
        """mean over on-policy steps of KL(pi_theta' || pi_theta) with the current weights."""
        total = torch.zeros((), device=b.device)
        for rows in torch.arange(b.n_rows, device=b.device).split(EVAL_ROWS):
            inp, step = b.inputs(rows)
            mu, log_std = self.policy(inp)
            total += (gaussian_kl(old_mu[step], old_log_std, mu, log_std) * on[step]).sum()
        return float(total / on.sum().clamp(min=1))

    # --- the update -----------------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        cfg = self.algo_cfg
        t_start = time.perf_counter()
        b = batch.to(self.device)
        # steps flown by pi_theta (g = 0) carry the surrogate and the KL; g = 1 steps the imitation term
        intervened = b.g if self.uses_expert else torch.zeros_like(b.g)
        on = ~intervened

        # 1. values V(s_t), V(s_{T+1}) and pi_theta' = the weights before this update
        values, old_mu, boot = self.evaluate(b)
        old_log_std = self.policy.log_std.detach().clone()

        # 2. GAE advantages and n-step targets over each contiguous segment, with r_mix
        ends = b.segment_ends()
        next_values = torch.cat([values[1:], values.new_zeros(1)])  # V(s_{t+1}) inside a segment
        next_values[ends] = boot[b.row[ends]]  # V(next obs) where the segment stops
        np_args = [x.cpu().numpy() for x in (b.r_mix, values, next_values, b.terminated, ends)]
        adv_np = gae(*np_args, gamma=cfg.gamma, lam=cfg.lam)
        target_np = nstep_returns(np_args[0], *np_args[2:], gamma=cfg.gamma)
        adv = torch.from_numpy(adv_np).to(self.device)
        target = torch.from_numpy(target_np).to(self.device)

        # 3. normalise advantages over the g = 0 steps
        if int(on.sum()) > 1:
            adv = (adv - adv[on].mean()) / (adv[on].std() + 1e-8)

        # 4. epochs of minibatches of `minibatch` sequences
        n_on = on.sum()
        sums = {k: [] for k in ("policy_loss", "surrogate", "kl_mb", "imitation_loss", "value_loss", "ratio")}
        for _ in range(cfg.epochs):
            for rows in rows_in_minibatches(b.n_rows, cfg.minibatch, self.generator):
                inp, step = b.inputs(rows.to(self.device))
                on_mb, int_mb = on[step], intervened[step]
                n0, n1 = on_mb.sum().clamp(min=1), int_mb.sum().clamp(min=1)

                mu, log_std = self.policy(inp)
                # ratio pi_theta / pi_theta'(behaviour); masking the log-ratio (not the product) keeps a
                # g = 1 step's stored logp, which is not of pi_theta, from ever reaching exp()
                logp = gaussian_logp(b.action[step], mu, log_std)
                ratio = torch.exp(torch.where(on_mb, logp - b.logp[step], torch.zeros_like(logp)))
                surrogate = -(adv[step] * ratio * on_mb).sum() / n0
                kl = (gaussian_kl(old_mu[step], old_log_std, mu, log_std) * on_mb).sum() / n0
                imitation = ((mu - b.a_ref[step]).pow(2).sum(-1) * int_mb).sum() / n1
                policy_loss = surrogate + self.beta * kl + self.alpha * imitation

                value_loss = (self.value(inp) - target[step]).pow(2).mean()  # every valid step

                # the two nets share no parameters: one backward fills both sets of gradients
                self.opt_pi.zero_grad(set_to_none=True)
                self.opt_v.zero_grad(set_to_none=True)
                (policy_loss + value_loss).backward()
                self.opt_pi.step()
                self.opt_v.step()

                parts = (policy_loss, surrogate, kl, imitation, value_loss, (ratio * on_mb).sum() / n0)
                for k, v in zip(sums, parts, strict=True):
                    sums[k].append(v.detach())

        # 5. adaptive KL penalty from the mean KL of the whole batch after the epochs
        d = self.mean_kl(b, old_mu, old_log_std, on)
        beta_used = self.beta
        self.beta = adapt_beta(self.beta, d, cfg.d_targ)

        self.iterations += 1
        self.frames += b.n_steps
        elapsed = time.perf_counter() - t_start
        stats = {k: float(torch.stack(v).mean()) if v else 0.0 for k, v in sums.items()}
        var_t = float(target.var()) if b.n_steps > 1 else 0.0
        stats |= {
            "kl": d,
            "beta": self.beta,
            "beta_used": beta_used,
            "alpha": self.alpha,
            "sigma": self.sigma(),
            "explained_variance": 1.0 - float((target - values).var()) / var_t if var_t > 0 else 0.0,
            "adv_raw_mean": float(np.mean(adv_np)) if b.n_steps else 0.0,
            "target_mean": float(target.mean()),
            "frames": float(b.n_steps),
            "on_policy_frames": float(n_on),
            "intervened_frac": float(intervened.float().mean()),
            "sequences": float(b.n_rows),
            "epochs": float(cfg.epochs),
            "update_s": elapsed,
            "samples_per_s": cfg.epochs * b.n_steps / elapsed if elapsed > 0 else 0.0,
            "iteration": float(self.iterations),
            "trained": 1.0,
        }
        return stats
