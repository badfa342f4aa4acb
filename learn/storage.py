"""Rollout buffer for PPO: T steps x E envs of observation dicts and transition data.

Everything lives on one device and is preallocated on the first observation; filling it
does no host synchronisation. Observations are copied in when the action is chosen
(:meth:`RolloutStorage.add_obs`), because the engine may overwrite its tensors in place
while it steps; the rest of the transition follows in :meth:`RolloutStorage.add_step`.

Design structure (indices and masks) is stored per step by default. With
``freeze_structure=True`` it is stored once per env per rollout instead -- the trainer then
promises to change designs only between updates; a change mid-rollout is detected on the
device and reported by :meth:`RolloutStorage.check_structure` (which syncs, so PPO calls it
in ``update``).
"""

from __future__ import annotations

from typing import Iterator, Mapping

import torch

from .spaces import STRUCTURE_KEYS, Obs


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation.

    rewards, values, dones: (T, E) (dones as 0/1 floats: 1 where the episode ended after
    step t, by termination or timeout -- timeouts are bootstrapped into the reward before
    this, see ``PPO.process_env_step``); last_value: (E,) value of the observation after the
    last step. Returns advantages (T, E) and returns = advantages + values (T, E).
    """
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(T)):
        next_value = last_value if t == T - 1 else values[t + 1]
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * not_done - values[t]
        running = delta + gamma * lam * not_done * running
        advantages[t] = running
    return advantages, advantages + values


class RolloutStorage:
    """Preallocated (T, E, ...) buffers.

    Per step (T, E): ``actions`` (T,E,D), ``log_probs``, ``values``, ``rewards``, ``dones``,
    ``means`` (T,E,D), ``stds`` (T,E,D); after :meth:`compute_returns` also ``returns`` and
    ``advantages``. Observations in ``obs[key]`` with shape (T, E, ...) -- or (E, ...) for
    structure keys when ``freeze_structure``.
    """

    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        device: torch.device | str | None = None,
        freeze_structure: bool = False,
    ) -> None:
        self.num_steps = num_steps
        self.num_envs = num_envs
        self.device = torch.device(device) if device is not None else None
        self.freeze_structure = freeze_structure
        self.step = 0
        self._obs_written = False
        self.obs: dict[str, torch.Tensor] = {}
        self._allocated = False

    # -- allocation ---------------------------------------------------------------------------
    def _allocate(self, obs: Mapping[str, torch.Tensor]) -> None:
        T, E = self.num_steps, self.num_envs
        dev = self.device if self.device is not None else next(iter(obs.values())).device
        self.device = dev
        for k, v in obs.items():
            if v.shape[0] != E:
                raise ValueError(f"obs[{k!r}] has {v.shape[0]} envs, storage has {E}")
            frozen = self.freeze_structure and k in STRUCTURE_KEYS
            shape = tuple(v.shape) if frozen else (T, *v.shape)
            self.obs[k] = torch.zeros(shape, dtype=v.dtype, device=dev)
        D = obs["dof_mask"].shape[1]
        f32 = dict(dtype=torch.float32, device=dev)
        self.actions = torch.zeros(T, E, D, **f32)
        self.means = torch.zeros(T, E, D, **f32)
        self.stds = torch.zeros(T, E, D, **f32)
        self.log_probs = torch.zeros(T, E, **f32)
        self.values = torch.zeros(T, E, **f32)
        self.rewards = torch.zeros(T, E, **f32)
        self.dones = torch.zeros(T, E, **f32)
        self.returns = torch.zeros(T, E, **f32)
        self.advantages = torch.zeros(T, E, **f32)
        # Device-side flag: did a frozen structure tensor change during this rollout?
        self.structure_changed = torch.zeros((), dtype=torch.bool, device=dev)
        self._allocated = True

    # -- filling --------------------------------------------------------------------------------
    @property
    def is_full(self) -> bool:
        return self.step >= self.num_steps

    def add_obs(self, obs: Mapping[str, torch.Tensor]) -> None:
        """Copy the observation the next action is chosen from into slot ``step``."""
        if not self._allocated:
            self._allocate(obs)
        if self.is_full:
            raise RuntimeError("rollout storage is full; call update() (or clear()) first")
        t = self.step
        for k, buf in self.obs.items():
            src = obs[k]
            if self.freeze_structure and k in STRUCTURE_KEYS:
                if t == 0:
                    buf.copy_(src)
                else:
                    self.structure_changed |= (buf != src).any()
            else:
                buf[t].copy_(src)
        self._obs_written = True

    def add_step(
        self,
        actions: torch.Tensor,
        log_prob: torch.Tensor,
        value: torch.Tensor,
        mean: torch.Tensor,
        std: torch.Tensor,
        reward: torch.Tensor,
        done: torch.Tensor,
    ) -> None:
        """Complete slot ``step`` (its obs came from :meth:`add_obs`) and advance.

        actions, mean, std (E,D); log_prob, value, reward, done (E,).
        """
        if not self._obs_written:
            raise RuntimeError("add_obs() must come before add_step() for every step")
        t = self.step
        self.actions[t].copy_(actions)
        self.log_probs[t].copy_(log_prob)
        self.values[t].copy_(value)
        self.means[t].copy_(mean)
        self.stds[t].copy_(std)
        self.rewards[t].copy_(reward)
        self.dones[t].copy_(done)
        self._obs_written = False
        self.step += 1

    def clear(self) -> None:
        self.step = 0
        self._obs_written = False
        if self._allocated:
            self.structure_changed.zero_()

    def check_structure(self) -> None:
        """Raise if a frozen structure changed mid-rollout (host sync: call outside the rollout)."""
        if self.freeze_structure and self._allocated and bool(self.structure_changed):
            raise RuntimeError(
                "design structure changed during a rollout with freeze_structure=True; "
                "swap designs only between updates, or use freeze_structure=False"
            )

    # -- returns --------------------------------------------------------------------------------
    def compute_returns(
        self, last_value: torch.Tensor, gamma: float, lam: float, normalize_advantages: bool = True
    ) -> None:
        """GAE over the filled steps; optionally normalise advantages over the whole batch."""
        if not self.is_full:
            raise RuntimeError(f"storage holds {self.step}/{self.num_steps} steps")
        adv, ret = compute_gae(self.rewards, self.values, self.dones, last_value, gamma, lam)
        self.returns.copy_(ret)
        if normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        self.advantages.copy_(adv)

    # -- sampling -------------------------------------------------------------------------------
    def flat_obs(self, index: torch.Tensor) -> Obs:
        """Observations of flat sample indices ``t * E + e`` (N,) -> dict of (N, ...)."""
        return {k: self._at(buf, self.freeze_structure and k in STRUCTURE_KEYS, index) for k, buf in self.obs.items()}

    def _at(self, buf: torch.Tensor, frozen: bool, index: torch.Tensor) -> torch.Tensor:
        """Rows of flat sample indices ``t * E + e`` of a (T, E, ...) buffer, or of an (E, ...)
        one stored once per rollout (``frozen``)."""
        return buf[index % self.num_envs] if frozen else buf.flatten(0, 1)[index]

    def minibatch_indices(self, num_minibatches: int, num_epochs: int = 1,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """Flat sample indices of ``num_epochs * num_minibatches`` minibatches of equal size
        N // num_minibatches, a random permutation per epoch (its remainder dropped)
        -> (num_epochs * num_minibatches, size)."""
        N = self.num_steps * self.num_envs
        size = N // num_minibatches
        if size == 0:
            raise ValueError(f"{num_minibatches} minibatches for {N} samples")
        perms = [torch.randperm(N, device=self.device, generator=generator)[: num_minibatches * size]
                 for _ in range(num_epochs)]
        return torch.stack(perms).view(num_epochs * num_minibatches, size)

    def max_real_entries(self, indices: torch.Tensor) -> tuple[int, int]:
        """The most real bodies and the most real dofs in any one minibatch of ``indices``
        (from :meth:`minibatch_indices`). One host sync."""
        counts = torch.stack([self.obs["body_mask"].sum(-1), self.obs["dof_mask"].sum(-1)], -1)
        bodies, dofs = self._at(counts, self.freeze_structure, indices).sum(1).amax(0).tolist()
        return bodies, dofs

    def minibatches(
        self,
        num_minibatches: int,
        num_epochs: int = 1,
        generator: torch.Generator | None = None,
        indices: torch.Tensor | None = None,
    ) -> Iterator[dict]:
        """Yield the minibatches of ``indices`` (default: :meth:`minibatch_indices` of the
        other arguments), ``num_epochs * num_minibatches`` of equal size N // num_minibatches.

        Each is a dict: ``obs`` (dict of (M, ...)), ``actions`` (M,D), ``log_probs``,
        ``values``, ``returns``, ``advantages`` (M,), ``means``, ``stds`` (M,D).
        """
        if indices is None:
            indices = self.minibatch_indices(num_minibatches, num_epochs, generator)
        flat = {
            "actions": self.actions.flatten(0, 1),
            "log_probs": self.log_probs.flatten(),
            "values": self.values.flatten(),
            "returns": self.returns.flatten(),
            "advantages": self.advantages.flatten(),
            "means": self.means.flatten(0, 1),
            "stds": self.stds.flatten(0, 1),
        }
        for idx in indices:
            batch = {k: v[idx] for k, v in flat.items()}
            batch["obs"] = self.flat_obs(idx)
            yield batch
