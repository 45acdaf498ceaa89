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
* The three sums of eq. IARL-PPO sit inside one expectation, so with AlgoConfig.loss_mean = "all_steps"
  (default) each is divided by the minibatch's number of valid steps: an intervened step weighs alpha, an
  on-policy step its advantage, whatever the intervention rate. "per_term" instead takes each term's mean
  over its own steps (g = 0, resp. g = 1), which weighs the imitation term 1 / IR times more; at an IR of
  3% that swamped the surrogate, and the KL penalty it drove up inflated sigma. The reported surrogate,
  kl_mb and imitation_loss are always per-step means over their own steps (what one would plot).
* With AlgoConfig.normalize_values (default) the critic fits (V_hat - m) / s for running statistics m, s
  of all targets seen, and V = s * V_phi + m; eq. ValueLoss is then in those units (iarl.algos.value_norm).
* beta is adapted once per iteration from the mean KL over the batch's g = 0 steps, measured after the
  epochs, exactly as the PPO paper's adaptive-KL variant.

Intervention replay (AlgoConfig.imitation_replay_frames > 0, not the paper's): the rows of past batches that
hold g = 1 steps are kept, and each minibatch draws imitation_replay_rows of them; their intervened steps join
the imitation sum (divided as the minibatch's own are), and nothing else of them enters a loss: their actions
and advantages belong to older policies.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from iarl.algos.base import Algorithm
from iarl.algos.batch import Batch, rows_in_minibatches
from iarl.algos.returns import gae, nstep_returns
from iarl.algos.value_norm import ValueNormalizer
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import SeqInputs, gaussian_kl, gaussian_logp

EVAL_ROWS = 64  # rows per no-grad forward in the passes before and after the epochs
# |log pi_theta - log pi_theta'| is clamped before exp(): a behaviour logp far from the policy's (a stale or
# forged chunk) would otherwise give a ratio of inf, a NaN gradient and NaN weights. exp(20) ~ 5e8 is far beyond
# any ratio of real data (PPO's own trust region keeps them near 1), so ordinary batches see no change.
LOG_RATIO_CLAMP = 20.0


def adapt_beta(beta: float, kl: float, d_targ: float) -> float:
    """PPO paper, section 4: d < d_targ / 1.5 -> beta / 2; d > d_targ * 1.5 -> beta * 2."""
    if kl < d_targ / 1.5:
        return beta / 2.0
    if kl > d_targ * 1.5:
        return beta * 2.0
    return beta


@dataclass
class IterationData:
    """What an iteration computes once, before its epochs (flat over the batch's valid steps)."""

    on: torch.Tensor  # bool: pi_theta drew the action flown (Batch.sampled); surrogate and KL run here
    imitated: torch.Tensor  # bool: the expert flew (g = 1) and the imitation term runs over these
    values: torch.Tensor  # V(s_t) before the update
    adv: torch.Tensor  # GAE advantages, normalised over `on`
    target: torch.Tensor  # n-step value targets
    target_norm: torch.Tensor  # the same, in the critic's normalised units
    old_mu: torch.Tensor  # pi_theta' mean
    old_log_std: torch.Tensor  # pi_theta' log sigma
    adv_raw_mean: float


def compute_targets(
    b: Batch, values: torch.Tensor, boot: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages and n-step targets with r_mix over the batch's segments (see iarl.algos.returns).

    values: V(s_t) per flat step; boot: V(next obs) per row, used where a segment stops.
    """
    ends = b.segment_ends()
    next_values = torch.cat([values[1:], values.new_zeros(1)])  # V(s_{t+1}) inside a segment
    next_values[ends] = boot[b.row[ends]]  # V(next obs) where the segment stops
    r, v, nv, term, e = (x.cpu().numpy() for x in (b.r_mix, values, next_values, b.terminated, ends))
    adv = gae(r, v, nv, term, e, gamma=gamma, lam=lam)
    target = nstep_returns(r, nv, term, e, gamma=gamma)
    return torch.from_numpy(adv).to(values.device), torch.from_numpy(target).to(values.device)


def step_discounts(cfg: AlgoConfig) -> tuple[float, float]:
    """(gamma, lambda) per 10 Hz step: the configured ones, or with `discount_per_decision` their
    action_repeat-th roots, so that one decision of action_repeat steps is discounted by gamma."""
    if cfg.action_repeat < 1:
        raise ValueError(f"action_repeat must be at least 1, not {cfg.action_repeat}")
    if not cfg.discount_per_decision:
        return cfg.gamma, cfg.lam
    k = 1.0 / cfg.action_repeat
    return cfg.gamma**k, cfg.lam**k


class IARL(Algorithm):
    name = "iarl"
    uses_expert = True  # False: every valid step is on-policy (plain PPO)

    def __init__(
        self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, alpha: float | None = None, seed: int = 0
    ):
        super().__init__(model_cfg, algo_cfg, seed)
        if algo_cfg.loss_mean not in ("all_steps", "per_term"):
            raise ValueError(f"loss_mean must be all_steps or per_term, not {algo_cfg.loss_mean!r}")
        self.alpha = float(algo_cfg.alpha if alpha is None else alpha)
        self.beta = float(algo_cfg.beta_init)
        self.opt_pi = torch.optim.Adam(self.policy.parameters(), lr=algo_cfg.lr_policy)
        self.opt_v = torch.optim.Adam(self.value.parameters(), lr=algo_cfg.lr_value)
        # the critic learns normalised targets (see iarl.algos.value_norm); V in return units is
        # denormalize(value(s)) everywhere below
        self.value_norm = ValueNormalizer() if algo_cfg.normalize_values else None
        self.replay: Batch | None = None  # past rows holding g = 1 steps (intervention replay)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"policy": self.opt_pi, "value": self.opt_v}

    def extra_state(self) -> dict:
        norm = self.value_norm.state_dict() if self.value_norm is not None else None
        replay = self.replay.state_dict() if self.replay is not None else None
        return {"beta": self.beta, "alpha": self.alpha, "value_norm": norm, "replay": replay}

    def load_extra_state(self, state: dict) -> None:
        self.beta, self.alpha = float(state["beta"]), float(state["alpha"])
        if self.value_norm is not None and state.get("value_norm") is not None:
            self.value_norm.load_state_dict(state["value_norm"])
        replay = state.get("replay")
        self.replay = Batch.from_state_dict(replay) if replay is not None else None

    def rollback_extra_state(self) -> dict:
        # the replay by reference: an update replaces it by a new Batch and never writes into the old one
        norm = self.value_norm.state_dict() if self.value_norm is not None else None
        return {"beta": self.beta, "alpha": self.alpha, "value_norm": norm, "replay_ref": self.replay}

    def load_rollback_extra_state(self, state: dict) -> None:
        self.load_extra_state({k: v for k, v in state.items() if k != "replay_ref"})
        self.replay = state["replay_ref"]

    # --- intervention replay --------------------------------------------------------------------------

    @property
    def replay_frames(self) -> int:
        return self.replay.n_steps if self.replay is not None else 0

    def remember_interventions(self, b: Batch) -> None:
        """Keep `b`'s rows that hold a g = 1 step (float16, on the CPU); the oldest go beyond the limit."""
        limit = self.algo_cfg.imitation_replay_frames
        if limit <= 0 or not self.uses_expert:
            return
        with_g = torch.zeros(b.n_rows, dtype=torch.bool, device=b.device)
        with_g[b.row[b.g]] = True
        if not bool(with_g.any()):
            return
        new = b.select(with_g.nonzero().squeeze(1)).to("cpu").with_depth_dtype(torch.float16)
        kept = new if self.replay is None else Batch.concat([self.replay, new])
        excess = kept.n_steps - limit
        if excess > 0:
            kept = kept.without_oldest_frames(excess)
        self.replay = kept

    def replay_rows(self) -> torch.Tensor | None:
        """Rows of the replay for one minibatch, drawn uniformly with replacement (None when off or empty)."""
        if self.replay is None or self.replay.n_rows == 0 or self.algo_cfg.imitation_replay_rows <= 0:
            return None
        n = self.algo_cfg.imitation_replay_rows
        return torch.randint(self.replay.n_rows, (n,), generator=self.generator).sort().values

    def replay_imitation(self, replay: Batch, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sum over the rows' intervened steps of ||mu_theta(s) - a_ref||^2, and how many steps that is."""
        inp, step = replay.inputs(rows)
        mu, _ = self.policy(inp)
        intervened = replay.g[step]
        return ((mu - replay.a_ref[step]).pow(2).sum(-1) * intervened).sum(), intervened.sum().float()

    def values_of(self, inp: SeqInputs) -> torch.Tensor:
        """V(s) in return units."""
        v = self.value(inp)
        return self.value_norm.denormalize(v) if self.value_norm is not None else v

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
            v = self.values_of(inp)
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

    def losses(
        self,
        b: Batch,
        rows: torch.Tensor,
        t: IterationData,
        replay: tuple[Batch, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """eq. IARL-PPO and eq. ValueLoss on one minibatch of rows (means over the minibatch's steps);
        `replay` (a Batch and its rows) adds those rows' intervened steps to the imitation sum."""
        inp, step = b.inputs(rows)
        on, intervened = t.on[step], t.imitated[step]
        n0, n1 = on.sum().clamp(min=1), intervened.sum().clamp(min=1)
        shared = self.algo_cfg.loss_mean == "all_steps"
        n_all = torch.tensor(float(step.shape[0]), device=step.device).clamp(min=1)

        mu, log_std = self.policy(inp)
        # ratio pi_theta / pi_theta' against the stored behaviour log-prob; masking the log-ratio (not the
        # product) keeps a g = 1 step's stored logp, which is not of pi_theta, from ever reaching exp()
        logp = gaussian_logp(b.action[step], mu, log_std)
        log_ratio = torch.where(on, logp - b.logp[step], torch.zeros_like(logp))
        ratio = torch.exp(log_ratio.clamp(-LOG_RATIO_CLAMP, LOG_RATIO_CLAMP))
        surrogate_sum = -(t.adv[step] * ratio * on).sum()
        kl_sum = (gaussian_kl(t.old_mu[step], t.old_log_std, mu, log_std) * on).sum()
        imitation_sum = ((mu - b.a_ref[step]).pow(2).sum(-1) * intervened).sum()
        n_replayed = torch.zeros((), device=step.device)
        if replay is not None:
            replay_sum, n_replayed = self.replay_imitation(*replay)
            imitation_sum = imitation_sum + replay_sum
            n1 = (intervened.sum() + n_replayed).clamp(min=1)
        d0, d1 = (n_all, n_all) if shared else (n0, n1)
        policy_loss = (surrogate_sum + self.beta * kl_sum) / d0 + self.alpha * imitation_sum / d1
        surrogate, kl, imitation = surrogate_sum / n0, kl_sum / n0, imitation_sum / n1

        value_loss = (self.value(inp) - t.target_norm[step]).pow(2).mean()  # every valid step
        return {
            "policy_loss": policy_loss,
            "surrogate": surrogate,
            "kl_mb": kl,
            "imitation_loss": imitation,
            "value_loss": value_loss,
            "ratio_mean": (ratio * on).sum() / n0,
            "ratio": ratio,
            "step": step,
            "replayed_steps": n_replayed,
        }

    def prepare(self, b: Batch) -> IterationData:
        """Steps 1-3 of an iteration: values, pi_theta', advantages and targets (no gradient)."""
        cfg = self.algo_cfg
        # steps where pi_theta drew the action flown (g = 0, and the first step of each hold under action
        # repeat) carry the surrogate and the KL; g = 1 steps the imitation term
        on = b.sampled & ~b.g if self.uses_expert else b.sampled.clone()
        imitated = b.g.clone() if self.uses_expert else torch.zeros_like(b.g)
        # 1. values V(s_t), V(s_{T+1}) and pi_theta' = the weights before this update
        values, old_mu, boot = self.evaluate(b)
        # 2. GAE advantages and n-step targets over each contiguous segment, with r_mix; under action repeat a
        # draw's advantage takes its held steps' TD residuals at (gamma lambda)^l, as GAE takes any later step's
        gamma, lam = step_discounts(cfg)
        adv, target = compute_targets(b, values, boot, gamma, lam)
        adv_raw_mean = float(adv.mean()) if b.n_steps else 0.0
        # 3. normalise advantages over the g = 0 steps
        if int(on.sum()) > 1:
            adv = (adv - adv[on].mean()) / (adv[on].std() + 1e-8)
        old_log_std = self.policy.log_std.detach().clone()
        # 4. fold the targets into the critic's normalisation (keeping V(s) as it is) and scale them
        if self.value_norm is not None:
            self.value_norm.update(target, head=self.value.head)
            target_norm = self.value_norm.normalize(target)
        else:
            target_norm = target
        return IterationData(
            on, imitated, values, adv, target, target_norm, old_mu, old_log_std, adv_raw_mean
        )

    def _update(self, batch: Batch) -> dict[str, float]:
        cfg = self.algo_cfg
        t_start = time.perf_counter()
        self.check_batch(batch)
        b = batch.to(self.device)
        t = self.prepare(b)

        # 5. epochs of minibatches of `minibatch` sequences
        keys = ("policy_loss", "surrogate", "kl_mb", "imitation_loss", "value_loss", "ratio_mean")
        keys += ("replayed_steps",)
        sums: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        replay = self.replay.to(self.device) if self.replay is not None else None
        for _ in range(cfg.epochs):
            for rows in rows_in_minibatches(b.n_rows, cfg.minibatch, self.generator):
                picked = self.replay_rows()
                from_replay = (replay, picked.to(self.device)) if picked is not None else None
                out = self.losses(b, rows.to(self.device), t, from_replay)
                # the two nets share no parameters: one backward fills both sets of gradients
                self.opt_pi.zero_grad(set_to_none=True)
                self.opt_v.zero_grad(set_to_none=True)
                (out["policy_loss"] + out["value_loss"]).backward()
                self.opt_pi.step()
                self.opt_v.step()
                for k in keys:
                    sums[k].append(out[k].detach())

        # 6. adaptive KL penalty from the mean KL of the whole batch after the epochs
        d = self.mean_kl(b, t.old_mu, t.old_log_std, t.on)
        beta_used = self.beta
        self.beta = adapt_beta(self.beta, d, cfg.d_targ)

        self.remember_interventions(b)  # after the epochs: the replay holds past batches only
        self.iterations += 1
        self.frames += b.n_steps
        elapsed = time.perf_counter() - t_start
        stats = {k: float(torch.stack(v).mean()) if v else 0.0 for k, v in sums.items()}
        # how well the weights before this update fit the take-overs they had not yet seen: what the imitation
        # term carries from one batch to the next (imitation_loss is the fit on the batch being trained)
        incoming = t.imitated
        stats["imitation_loss_incoming"] = (
            float((t.old_mu[incoming] - b.a_ref[incoming]).pow(2).sum(-1).mean())
            if bool(incoming.any())
            else 0.0
        )
        var_t = float(t.target.var()) if b.n_steps > 1 else 0.0
        stats |= {
            "kl": d,
            "beta": self.beta,
            "beta_used": beta_used,
            "alpha": self.alpha,
            "sigma": self.sigma(),
            "explained_variance": 1.0 - float((t.target - t.values).var()) / var_t if var_t > 0 else 0.0,
            "adv_raw_mean": t.adv_raw_mean,
            "target_mean": float(t.target.mean()),
            "value_norm_std": self.value_norm.std if self.value_norm is not None else 1.0,
            "frames": float(b.n_steps),
            "on_policy_frames": float(t.on.sum()),
            "intervened_frac": float(b.g.float().mean()),
            "sequences": float(b.n_rows),
            "epochs": float(cfg.epochs),
            "update_s": elapsed,
            "samples_per_s": cfg.epochs * b.n_steps / elapsed if elapsed > 0 else 0.0,
            "iteration": float(self.iterations),
            "replay_frames": float(self.replay_frames),
            "trained": 1.0,
        }
        return stats
