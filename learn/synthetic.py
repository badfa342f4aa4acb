"""Random designs in the engine's observation format, and a tiny task on them.

For tests and engine-free smoke runs of the learner (e.g. timing PPO on a GPU before the
engine exists). Nothing here is physics: feature values are random.
"""

from __future__ import annotations

import torch

from .spaces import Obs, ObsSpec


def random_structure(
    num_envs: int,
    max_bodies: int = 8,
    max_geoms: int = 12,
    max_dofs: int = 12,
    min_bodies: int = 2,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> Obs:
    """Random tree designs, padded to the maxima; real entries first, padding after.

    Each env gets ``min_bodies..max_bodies`` bodies; body i > 0 hangs off a random earlier
    body; every body has at least one geom (more while slots last); non-root bodies get 0..3
    dofs while slots last. Returns the structure keys of the contract.
    """
    g = generator
    E, B, G, D = num_envs, max_bodies, max_geoms, max_dofs
    assert G >= B, "every body needs a geom"
    geom_body = torch.full((E, G), -1, dtype=torch.int32)
    dof_body = torch.full((E, D), -1, dtype=torch.int32)
    body_parent = torch.full((E, B), -1, dtype=torch.int32)
    body_mask = torch.zeros(E, B, dtype=torch.bool)
    for e in range(E):
        nb = int(torch.randint(min_bodies, B + 1, (), generator=g))
        body_mask[e, :nb] = True
        for i in range(1, nb):
            body_parent[e, i] = int(torch.randint(0, i, (), generator=g))
        # One geom per body, then extra geoms on random bodies.
        n_extra = int(torch.randint(0, G - nb + 1, (), generator=g))
        owners = list(range(nb)) + torch.randint(0, nb, (n_extra,), generator=g).tolist()
        geom_body[e, : len(owners)] = torch.tensor(sorted(owners), dtype=torch.int32)
        # 0..3 dofs per non-root body, as many as fit.
        dofs: list[int] = []
        for i in range(1, nb):
            k = int(torch.randint(0, 4, (), generator=g))
            dofs += [i] * min(k, D - len(dofs))
        if not dofs:  # a design with no actuator is useless for a controller test
            dofs = [1]
        dof_body[e, : len(dofs)] = torch.tensor(dofs, dtype=torch.int32)
    out = {
        "geom_body": geom_body,
        "dof_body": dof_body,
        "body_parent": body_parent,
        "body_mask": body_mask,
        "geom_mask": geom_body >= 0,
        "dof_mask": dof_body >= 0,
    }
    return {k: v.to(device) for k, v in out.items()}


def random_obs(
    structure: Obs,
    spec: ObsSpec = ObsSpec(),
    generator: torch.Generator | None = None,
    padding_value: float | None = 0.0,
) -> Obs:
    """Random float features (standard normal, with per-feature offsets and scales so a
    normaliser has something to do) for ``structure``. Padded entries are set to
    ``padding_value``, or left random if it is None."""
    g = generator
    E, B = structure["body_mask"].shape
    G = structure["geom_mask"].shape[1]
    D = structure["dof_mask"].shape[1]
    dev = structure["body_mask"].device

    def feat(shape: tuple[int, ...], mask: torch.Tensor | None) -> torch.Tensor:
        n = shape[-1]
        offset = torch.linspace(-3.0, 3.0, n)
        scale = torch.logspace(-1.0, 1.0, n)
        x = (torch.randn(shape, generator=g) * scale + offset).to(dev)
        if mask is not None and padding_value is not None:
            x = torch.where(mask.unsqueeze(-1), x, padding_value)
        return x

    obs = dict(structure)
    obs["body"] = feat((E, B, spec.body_dim), structure["body_mask"])
    obs["geom"] = feat((E, G, spec.geom_dim), structure["geom_mask"])
    obs["dof"] = feat((E, D, spec.dof_dim), structure["dof_mask"])
    obs["global"] = feat((E, spec.global_dim), None)
    obs["terrain"] = feat((E, spec.terrain_dim), None)
    return obs


class DofTargetBandit:
    """One-step contextual bandit over random designs.

    Every step draws fresh designs and features; the best action for dof d is
    ``0.8 * tanh(dof[d, 0] + body[body(d), 0])`` in normalised units, so the policy must read
    both the dof's own features and its body's token. Reward = -mean over real dofs of the
    squared error of the clipped action. Every step ends an episode (done, no timeout).
    """

    def __init__(
        self,
        num_envs: int,
        spec: ObsSpec = ObsSpec(),
        max_bodies: int = 6,
        max_geoms: int = 8,
        max_dofs: int = 8,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        self.num_envs = num_envs
        self.spec = spec
        self.sizes = (max_bodies, max_geoms, max_dofs)
        self.device = torch.device(device)
        self.generator = torch.Generator().manual_seed(seed)
        self.obs: Obs = {}

    def _sample(self) -> Obs:
        B, G, D = self.sizes
        s = random_structure(self.num_envs, B, G, D, generator=self.generator, device=self.device)
        return random_obs(s, self.spec, generator=self.generator)

    def target(self, obs: Obs) -> torch.Tensor:
        """(E,D) best actions (0 at padded dofs)."""
        dof_x = obs["dof"][..., 0]  # offset -3, scale 0.1 in random_obs
        body_idx = torch.where(obs["dof_mask"], obs["dof_body"].long(), 0)
        body_x = torch.gather(obs["body"][..., 0], 1, body_idx)
        z = (dof_x + 3.0) / 0.1 + (body_x + 3.0) / 0.1  # undo random_obs's offset/scale
        return torch.where(obs["dof_mask"], 0.8 * torch.tanh(0.7 * z), 0.0)

    def reset(self) -> Obs:
        self.obs = self._sample()
        return self.obs

    def step(self, actions: torch.Tensor) -> tuple[Obs, torch.Tensor, torch.Tensor, torch.Tensor]:
        """actions (E,D) -> next obs, reward (E,), done (E,) bool, timeout (E,) bool."""
        mask = self.obs["dof_mask"]
        err = (actions.clamp(-1.0, 1.0) - self.target(self.obs)).square()
        reward = -torch.where(mask, err, 0.0).sum(-1) / mask.sum(-1).clamp(min=1)
        done = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        timeout = torch.zeros_like(done)
        self.obs = self._sample()
        return self.obs, reward, done, timeout
