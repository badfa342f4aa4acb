"""PPO for the design distribution (the paper, section IV; the authors' settings for the design updates).

Each design gets one return (an episode under the current controller). Returns are normalised
over the batch, ``A_n = (R_n - mean) / (std + eps)``, and the design's advantage is applied to
*every expansion step* of its derivation, each step a separate PPO sample with its own clipped
ratio (the reference's choice; per-step ratios ``exp(log pi(a_t|s_t) - log pi_old(a_t|s_t))``,
not the whole-derivation ratio, whose product of up to ~24 factors would clip almost always).
At the old parameters the gradient is ``sum_t grad log pi(a_t|s_t) A_n = grad log p(derivation)
A_n``, i.e. REINFORCE on the derivation with a normalised-return baseline.

Loss per minibatch of steps (means over the minibatch's steps):

    L = -mean(min(rho_t A, clip(rho_t, 1 - eps, 1 + eps) A)) - entropy_coef * mean(H(pi(.|s_t)))

Steps from all designs are pooled and shuffled into ``num_minibatches`` minibatches per epoch;
a design with more expansion steps therefore weighs more, as in the reference.

Distributed use: :meth:`DesignPPO.update` is a pure function of (records, returns, generator,
parameters, optimizer state). Give every rank the *same* records and returns (all-gather the
compact choices -- ``positions``, ``rules``, ``num_steps``, ``log_probs`` -- and rebuild states
with ``DesignDistribution.replay`` or ``DerivationBatch.cat``) and the same generator seed, and
every rank takes identical steps, so parameters stay identical without gradient all-reduce.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from .design_dist import DerivationBatch, DesignDistribution


@dataclass
class DesignPPOConfig:
    """Design-update settings; reference values where it gives them (entropy 0.02, lr 1e-3)."""

    learning_rate: float = 1e-3
    num_epochs: int = 4
    num_minibatches: int = 4
    clip_param: float = 0.2
    entropy_coef: float = 0.02
    max_grad_norm: float | None = 1.0
    weight_decay: float = 0.0  # AdamW; 0 = Adam
    adam_eps: float = 1e-8
    normalize_returns: bool = True
    return_eps: float = 1e-8
    # Re-evaluate the "old" log-probs under the current parameters instead of using the ones
    # recorded at sampling (use when records were replayed or parameters changed since).
    recompute_old_log_probs: bool = False
    seed: int = 0  # shuffling seed when update() gets no generator (with the update count)
    length_buckets: int = 4  # forward passes per minibatch, by state length (a speed knob only)


class DesignPPO:
    """Clipped-ratio policy-gradient updates of a :class:`DesignDistribution`."""

    def __init__(self, dist: DesignDistribution, config: DesignPPOConfig | None = None):
        self.dist = dist
        self.config = cfg = config or DesignPPOConfig()
        self.optimizer = torch.optim.AdamW(
            dist.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps, weight_decay=cfg.weight_decay
        )
        self.num_updates = 0

    def advantages(self, returns: torch.Tensor) -> torch.Tensor:
        """Per-design advantages: the returns, normalised over the batch if configured."""
        r = returns.to(self.dist.device, torch.float32)
        if not self.config.normalize_returns:
            return r
        if r.numel() < 2:
            return torch.zeros_like(r)
        return (r - r.mean()) / (r.std() + self.config.return_eps)

    def update(self, records: DerivationBatch, returns: torch.Tensor, generator: torch.Generator | None = None) -> dict:
        """One design update from N derivations and their N returns; returns float stats.

        ``generator`` (a ``torch.Generator``, any device) drives the minibatch shuffle; without one, a
        generator seeded from ``config.seed`` and the update count is used, so the update is
        deterministic (and identical on every rank given identical inputs).
        """
        cfg, dist, dev = self.config, self.dist, self.dist.device
        records = records.to(dev)
        returns = torch.as_tensor(returns)
        if returns.shape != (len(records),):
            raise ValueError(f"need one return per design: {len(records)} designs, returns of shape {tuple(returns.shape)}")
        if generator is None:
            generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.num_updates)
        adv_design = self.advantages(returns)
        n_idx, t_idx = records.step_mask.nonzero(as_tuple=True)
        num = n_idx.numel()
        tok, dep, par = records.tokens[n_idx, t_idx], records.depth[n_idx, t_idx], records.parent[n_idx, t_idx]
        lens, pos, rule = records.lengths[n_idx, t_idx], records.positions[n_idx, t_idx], records.rules[n_idx, t_idx]
        adv = adv_design[n_idx]
        if cfg.recompute_old_log_probs:
            with torch.no_grad():
                old, _ = dist.step_log_probs(records)
            old = old[n_idx, t_idx]
        else:
            old = records.log_probs[n_idx, t_idx].to(torch.float32)

        was_training = dist.training
        dist.train()
        sums = {"policy_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0, "grad_norm": 0.0}
        count = 0
        mb = max(1, -(-num // cfg.num_minibatches))
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(num, generator=generator, device=generator.device).to(dev)
            for s in range(0, num, mb):
                i = perm[s : s + mb]
                # Sorted by state length and cut into buckets, each cropped to its own longest
                # state: the same loss and gradient (summed over buckets), about half the work.
                i = i[torch.argsort(lens[i], stable=True)]
                self.optimizer.zero_grad(set_to_none=True)
                acc = torch.zeros(4, device=dev, dtype=torch.float64)
                for j in i.tensor_split(min(cfg.length_buckets, i.numel())):
                    logp, ent = dist.evaluate(tok[j], dep[j], par[j], lens[j], pos[j], rule[j])
                    log_ratio = logp - old[j]
                    ratio = log_ratio.exp()
                    a = adv[j]
                    surrogate = torch.min(ratio * a, ratio.clamp(1.0 - cfg.clip_param, 1.0 + cfg.clip_param) * a)
                    loss = (-surrogate.sum() - cfg.entropy_coef * ent.sum()) / i.numel()
                    loss.backward()
                    with torch.no_grad():
                        acc += torch.stack([
                            -surrogate.sum(), ent.sum(), ((ratio - 1.0) - log_ratio).sum(),
                            ((ratio - 1.0).abs() > cfg.clip_param).float().sum(),
                        ]).double()
                if cfg.max_grad_norm is not None:
                    gn = nn.utils.clip_grad_norm_(dist.parameters(), cfg.max_grad_norm)
                else:
                    gn = torch.sqrt(sum((p.grad.detach() ** 2).sum() for p in dist.parameters() if p.grad is not None))
                self.optimizer.step()
                acc = (acc / i.numel()).tolist()
                for k, v in zip(("policy_loss", "entropy", "approx_kl", "clip_fraction"), acc):
                    sums[k] += v
                sums["grad_norm"] += float(gn)
                count += 1
        dist.train(was_training)
        self.num_updates += 1
        stats = {k: v / max(count, 1) for k, v in sums.items()}
        r = returns.to(torch.float64)
        stats.update(
            return_mean=float(r.mean()),
            return_std=float(r.std()) if r.numel() > 1 else 0.0,
            derivation_entropy=float(records.entropy.mean()),
            rule_entropy=float(records.rule_entropy.mean()),
            steps_per_design=float(records.num_steps.float().mean()),
            num_designs=len(records),
            learning_rate=self.optimizer.param_groups[0]["lr"],
        )
        return stats

    # ---- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "dist": self.dist.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "num_updates": self.num_updates,
            "config": asdict(self.config),
        }

    def load_state_dict(self, state: dict):
        self.dist.load_state_dict(state["dist"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
