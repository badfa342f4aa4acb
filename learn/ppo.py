"""PPO for the universal controller: one algorithm, readable top to bottom.

Use, per iteration (E envs, T = ``config.num_steps``)::

    for _ in range(T):
        actions = ppo.act(obs)                  # (E,D), clipped to [-1, 1] for the engine
        obs, rewards, dones, timeouts, info = env.step(actions)
        ppo.process_env_step(rewards, dones, timeouts)
    ppo.compute_returns(obs)
    stats = ppo.update()                        # dict of python floats

``act`` and ``process_env_step`` stay on the device (no host syncs); ``update`` adapts the
learning rate on the device and syncs once, at the end, for the stats.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import torch
import torch.nn as nn

from .actor_critic import ActorCritic, TokenPacking, masked_gaussian_kl, plan_packing
from .normalizer import ObsNormalizer
from .spaces import Obs
from .storage import RolloutStorage


class DivergenceError(ArithmeticError):
    """Training produced a non-finite value; the message names the first one ("value loss is inf")."""


# update()'s stats that must stay finite, in the order they are reported.
_CHECKED_STATS = {"policy_loss": "policy loss", "value_loss": "value loss", "entropy": "policy entropy",
                  "bounds_loss": "bounds loss", "kl": "KL divergence", "grad_norm": "gradient norm"}


@dataclass
class PPOConfig:
    """PPO settings; the defaults are the authors' training settings (N-LIMB paper, section V)."""

    num_steps: int = 128  # rollout length per iteration
    num_epochs: int = 4
    minibatch_size: int = 8192  # used when num_minibatches is None
    num_minibatches: int | None = None  # set this for small env counts (overrides the size)
    learning_rate: float = 3e-4
    # "adaptive": rsl_rl-style, lr adapted before every minibatch step from the KL between the
    # rollout policy and the current one; "adaptive_update": once per update, from the mean
    # KL of the last epoch's minibatches (closer to the reference code, which adapted once per
    # iteration); "fixed".
    schedule: str = "adaptive"
    desired_kl: float = 0.04
    lr_factor: float = 1.5  # lr /= factor if kl > 2 desired, *= factor if kl < desired / 2
    min_lr: float = 1e-5
    # The reference code capped at 1e-3. With 1e-2 the value function (absent from the KL, so
    # the schedule keeps raising lr while the policy is slow to move) diverged in bf16 on a
    # synthetic task, on CPU and on a GPU.
    max_lr: float = 1e-3
    weight_decay: float = 0.018  # reference AdamW
    adam_eps: float = 1e-5  # reference AdamW
    gamma: float = 0.99
    lam: float = 0.95
    clip_param: float = 0.2
    use_clipped_value_loss: bool = True
    # Value loss is 0.5 * squared error, as in the reference code, so its 3.7 means the same.
    value_loss_coef: float = 3.7
    entropy_coef: float = 0.0
    # Penalty on action means beyond +-bounds_limit (the engine clips actions to [-1, 1], where
    # a mean outside gets no gradient from the surrogate). The reference used 100 with 1.1.
    bounds_loss_coef: float = 0.0
    bounds_limit: float = 1.1
    max_grad_norm: float = 1.0
    reward_scale: float = 0.01
    normalize_advantages: bool = True
    normalize_obs: bool = True
    obs_clip: float = 5.0
    clip_actions: bool = True  # act() returns actions clipped to [-1, 1]; the raw sample is stored
    freeze_structure: bool = False  # store design structure once per rollout (see storage.py)

    SCHEDULES = ("adaptive", "adaptive_update", "fixed")

    def validate(self) -> None:
        """Raise ValueError naming the first setting PPO cannot run with."""
        if self.schedule not in self.SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(self.SCHEDULES)}, got {self.schedule!r}")

    def minibatches_for(self, num_samples: int) -> int:
        """Number of minibatches for a rollout of ``num_samples`` = T * E samples."""
        if self.num_minibatches is not None:
            return self.num_minibatches
        return max(1, num_samples // self.minibatch_size)


class PPO:
    """Proximal policy optimisation of an :class:`ActorCritic` over a batch of designs.

    Args:
        actor_critic: the model (already on ``device``).
        num_envs: E, the number of envs stepped together.
        config: :class:`PPOConfig`.
        normalizer: observation normaliser; by default a fresh :class:`ObsNormalizer` if
            ``config.normalize_obs`` (on the model's device), else none.
        device: where storage lives; default the model's device.
    """

    def __init__(
        self,
        actor_critic: ActorCritic,
        num_envs: int,
        config: PPOConfig | None = None,
        normalizer: ObsNormalizer | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        self.config = cfg = config if config is not None else PPOConfig()
        cfg.validate()
        self.model = actor_critic
        if device is None:
            device = next(actor_critic.parameters()).device
        self.device = torch.device(device)
        if normalizer is None and cfg.normalize_obs:
            normalizer = ObsNormalizer(actor_critic.spec, clip=cfg.obs_clip).to(self.device)
        self.normalizer = normalizer
        self.num_envs = num_envs
        # The learning rate is a tensor on the model's device: the adaptive-KL schedule changes
        # it there before every minibatch step, with no host sync, and fused AdamW (one kernel
        # per step, on CUDA and CPU alike) reads it there.
        self._lr = torch.tensor(cfg.learning_rate, dtype=torch.float32, device=self.device)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(),
            lr=self._lr,
            eps=cfg.adam_eps,
            weight_decay=cfg.weight_decay,
            fused=True,
        )
        self.storage = RolloutStorage(
            cfg.num_steps, num_envs, self.device, freeze_structure=cfg.freeze_structure
        )
        self.training = True
        self._pending: dict[str, torch.Tensor] | None = None
        # The training forward: obs, actions, packing -> log_prob, entropy, value, mean, std.
        # Under torch.distributed, DistributedPPO routes it through a DDP module
        # (learn/distributed.py).
        self.train_forward = self.model.evaluate_with_dist
        # Run the update's per-token layers on the real bodies and dofs only (run.pack_tokens).
        self.pack_tokens = False

    # -- modes ----------------------------------------------------------------------------------
    def train_mode(self) -> None:
        """Rollouts update the normaliser statistics (default)."""
        self.training = True
        self.model.train()

    def eval_mode(self) -> None:
        """Freeze the normaliser (for evaluation / recording)."""
        self.training = False
        self.model.eval()

    def normalize(self, obs: Mapping[str, torch.Tensor], update: bool = False) -> Obs:
        """Normalise ``obs`` (optionally adding it to the statistics first)."""
        if self.normalizer is None:
            return dict(obs)
        if update:
            self.normalizer.update(obs)
        return self.normalizer.normalize(obs)

    # -- rollout --------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Choose actions for ``obs`` and record the pending transition.

        Returns (E,D) actions for the engine (clipped to [-1, 1] if ``config.clip_actions``;
        0 at padded dofs). The unclipped sample is what is stored and trained on.
        """
        if self.storage.step == 0:  # shapes/dtypes only: no device sync
            self.model.spec.validate(obs)
        obs_n = self.normalize(obs, update=self.training)
        self.storage.add_obs(obs_n)  # copy now: the engine may overwrite obs while stepping
        actions, log_prob, value, mean, std = self.model.act(obs_n)
        self._pending = {
            "actions": actions,
            "log_prob": log_prob,
            "value": value,
            "mean": mean,
            "std": std,
        }
        # A new tensor either way: with run.act_graph the model's outputs are a CUDA graph's,
        # overwritten by the next replay; _pending is copied into the storage before it.
        return actions.clamp(-1.0, 1.0) if self.config.clip_actions else actions.clone()

    @torch.no_grad()
    def act_inference(self, obs: Mapping[str, torch.Tensor], deterministic: bool = True) -> torch.Tensor:
        """Actions for evaluation: nothing recorded, statistics untouched. (E,D), clipped like
        :meth:`act`."""
        actions = self.model.act(self.normalize(obs, update=False), deterministic=deterministic)[0]
        return actions.clamp(-1.0, 1.0) if self.config.clip_actions else actions.clone()  # as act()

    @torch.no_grad()
    def process_env_step(
        self,
        rewards: torch.Tensor,
        dones: torch.Tensor,
        timeouts: torch.Tensor | None = None,
    ) -> None:
        """Record the step's outcome. rewards (E,); dones (E,) bool/0-1, true where an episode
        ended (terminated or timed out); timeouts (E,) bool/0-1, true where it ended by the
        time limit only.

        Rewards are scaled by ``reward_scale``. A timeout is not a real terminal state, so its
        return is bootstrapped: gamma * V(s_t) is added to the reward (the value of the
        observation the action was chosen from -- the true next state was already replaced by
        the reset; rsl_rl makes the same approximation).
        """
        if self._pending is None:
            raise RuntimeError("process_env_step() without a preceding act()")
        p = self._pending
        cfg = self.config
        r = rewards.to(torch.float32) * cfg.reward_scale
        if timeouts is not None:
            r = r + cfg.gamma * p["value"] * timeouts.to(torch.float32)
        self.storage.add_step(
            p["actions"], p["log_prob"], p["value"], p["mean"], p["std"], r, dones.to(torch.float32)
        )
        self._pending = None

    @torch.no_grad()
    def compute_returns(self, last_obs: Mapping[str, torch.Tensor]) -> None:
        """GAE with the value of the observation after the last step (not added to the stats)."""
        last_value = self.model.value(self.normalize(last_obs, update=False))
        cfg = self.config
        self.storage.compute_returns(last_value, cfg.gamma, cfg.lam, cfg.normalize_advantages)

    # -- update ---------------------------------------------------------------------------------
    @property
    def learning_rate(self) -> float:
        """The current learning rate (reading it waits for the device)."""
        return float(self._lr)

    @learning_rate.setter
    def learning_rate(self, value: float) -> None:
        self._lr.fill_(value)
        for group in self.optimizer.param_groups:  # a loaded optimizer state brings its own
            group["lr"] = self._lr

    def _adapt_learning_rate(self, kl: torch.Tensor) -> None:
        """Adaptive-KL schedule step, on the device: lr / factor if kl > 2 desired, lr * factor
        if 0 < kl < desired / 2, within [min_lr, max_lr]."""
        cfg = self.config
        lr = self._lr
        lower = (lr / cfg.lr_factor).clamp(min=cfg.min_lr)
        higher = (lr * cfg.lr_factor).clamp(max=cfg.max_lr)
        raise_it = (kl > 0.0) & (kl < 0.5 * cfg.desired_kl)
        lr.copy_(torch.where(kl > 2.0 * cfg.desired_kl, lower, torch.where(raise_it, higher, lr)))

    def update(self) -> dict[str, float]:
        """Run ``num_epochs`` passes of minibatch PPO over the stored rollout, then clear it.

        Returns means over minibatches of: policy_loss, value_loss, entropy, bounds_loss,
        kl (analytic KL(old || new), drives the schedule), approx_kl (Schulman's k3 estimate),
        clip_fraction, grad_norm; and learning_rate (its value after the update).
        """
        cfg = self.config
        self.storage.check_structure()
        num_mb = cfg.minibatches_for(self.storage.num_steps * self.storage.num_envs)
        sums: dict[str, torch.Tensor] = {}
        n = 0
        last_epoch_kl = torch.zeros((), device=self.device)
        indices = self.storage.minibatch_indices(num_mb, cfg.num_epochs)
        capacity = self._token_capacity(indices) if self.pack_tokens else None

        for i, batch in enumerate(self.storage.minibatches(num_mb, cfg.num_epochs, indices=indices)):
            obs = batch["obs"]
            mask = obs["dof_mask"]
            packing = None if capacity is None else self._packing(obs, capacity)
            log_prob, entropy, value, mean, std = self.train_forward(obs, batch["actions"], packing)

            with torch.no_grad():
                kl = masked_gaussian_kl(batch["means"], batch["stds"], mean, std, mask).mean()
            if cfg.schedule == "adaptive":
                self._adapt_learning_rate(kl)
            if i >= (cfg.num_epochs - 1) * num_mb:
                last_epoch_kl = last_epoch_kl + kl / num_mb

            # Clipped surrogate.
            log_ratio = log_prob - batch["log_probs"]
            ratio = torch.exp(log_ratio)
            adv = batch["advantages"]
            surrogate = -adv * ratio
            surrogate_clipped = -adv * ratio.clamp(1.0 - cfg.clip_param, 1.0 + cfg.clip_param)
            policy_loss = torch.max(surrogate, surrogate_clipped).mean()

            # Value loss, optionally clipped around the rollout's prediction.
            returns = batch["returns"]
            if cfg.use_clipped_value_loss:
                old = batch["values"]
                value_clipped = old + (value - old).clamp(-cfg.clip_param, cfg.clip_param)
                value_loss = 0.5 * torch.max(
                    (value - returns).square(), (value_clipped - returns).square()
                ).mean()
            else:
                value_loss = 0.5 * (value - returns).square().mean()

            # Mean of each design's summed entropy (padded dofs excluded in the model).
            entropy_mean = entropy.mean()

            excess = (mean.abs() - cfg.bounds_limit).clamp(min=0.0).square()
            bounds_loss = torch.where(mask, excess, 0.0).sum(-1).mean()

            loss = (
                policy_loss
                + cfg.value_loss_coef * value_loss
                - cfg.entropy_coef * entropy_mean
                + cfg.bounds_loss_coef * bounds_loss
            )

            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_grad_norm)
            self.optimizer.step()

            with torch.no_grad():
                step_stats = {
                    "policy_loss": policy_loss,
                    "value_loss": value_loss,
                    "entropy": entropy_mean,
                    "bounds_loss": bounds_loss,
                    "kl": kl,
                    "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
                    "clip_fraction": ((ratio - 1.0).abs() > cfg.clip_param).float().mean(),
                    "grad_norm": grad_norm,
                }
                for k, v in step_stats.items():
                    sums[k] = sums[k] + v.detach().float() if k in sums else v.detach().float()
            n += 1

        if cfg.schedule == "adaptive_update":
            self._adapt_learning_rate(last_epoch_kl)
        self.storage.clear()
        # One transfer for all stats.
        keys = list(sums)
        values = torch.stack([sums[k] for k in keys]).div(max(n, 1)).tolist()
        stats = dict(zip(keys, values))
        stats["learning_rate"] = self.learning_rate
        return stats

    # Packed rows come in multiples of this: the matmuls' tiles stay aligned.
    PACK_ROW_MULTIPLE = 64

    def _token_capacity(self, indices: torch.Tensor) -> tuple[int, int]:
        """Rows for the packed bodies and dofs of every minibatch of this update: the most real
        ones in any minibatch, rounded up, never above the padded count. One host sync."""
        bodies, dofs = self.storage.max_real_entries(indices)
        size = indices.shape[1]
        padded = size * self.storage.obs["body_mask"].shape[-1], size * self.storage.obs["dof_mask"].shape[-1]
        m = self.PACK_ROW_MULTIPLE
        return tuple(min(-(-max(real, 1) // m) * m, full) for real, full in zip((bodies, dofs), padded))

    @staticmethod
    def _packing(obs: Obs, capacity: tuple[int, int]) -> TokenPacking:
        packing = plan_packing(obs["body_mask"], obs["dof_mask"], *capacity)
        # The capacities change from update to update; marked dynamic, a compiled forward is
        # traced once for all of them instead of once per value.
        torch._dynamo.mark_dynamic(packing.body_rows, 0)
        torch._dynamo.mark_dynamic(packing.dof_rows, 0)
        return packing

    # -- the divergence guard -------------------------------------------------------------------
    def check_finite(self, stats: Mapping[str, float] | None = None, normalizer: bool = False) -> None:
        """Raise :class:`DivergenceError` naming the first non-finite value among ``stats`` (an
        update's losses and gradient norm), the parameters, and with ``normalizer`` the
        observation statistics. One device sync for the tensors."""
        for key, name in _CHECKED_STATS.items():
            if stats is not None and key in stats and not math.isfinite(stats[key]):
                raise DivergenceError(f"{name} is {stats[key]}")
        named = [(f"parameter {n}", p) for n, p in self.model.named_parameters()]
        if normalizer and self.normalizer is not None:
            named += [(f"observation normaliser {n}", t) for n, t in self.normalizer.state_dict().items()
                      if torch.is_tensor(t) and t.is_floating_point()]
        finite = torch.stack([torch.isfinite(t.detach()).all() for _, t in named]).tolist()
        for (name, t), ok in zip(named, finite):
            if not ok:
                bad = t.detach()[~torch.isfinite(t.detach())].flatten()[0].item()
                raise DivergenceError(f"{name} is {bad}")

    # -- checkpoints ----------------------------------------------------------------------------
    def load_policy_state(self, state: Mapping[str, Any]) -> None:
        """The network and observation normaliser of a :meth:`state_dict`, no optimiser: what
        acting needs (a milestone checkpoint keeps only this much)."""
        self.model.load_state_dict(state["model"])
        if self.normalizer is not None and state.get("normalizer") is not None:
            self.normalizer.load_state_dict(state["normalizer"])

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "normalizer": self.normalizer.state_dict() if self.normalizer is not None else None,
            "optimizer": self.optimizer.state_dict(),
            "learning_rate": self.learning_rate,
            "config": asdict(self.config),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.load_policy_state(state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.learning_rate = state["learning_rate"]
