"""Evaluate designs with a trained controller: one env per (design, episode), all in one batch."""

from __future__ import annotations

import copy

import numpy as np
import torch

from ..engine.env import EnvConfig, VecEnv
from .ppo import PPO


@torch.no_grad()
def evaluate_designs(ppo: PPO, grammar, designs, env_config: EnvConfig, *, device: str, episodes: int = 1,
                     deterministic: bool = True, record: int | None = None, sizes=None, seed: int = 12345):
    """Mean return of each design over ``episodes`` episodes under ``ppo``'s controller.

    Returns ``(returns, trajectory)``: returns (len(designs), episodes) float array of each
    episode's total reward; trajectory (T, B, 7) world body poses (position, quaternion
    x, y, z, w) of design ``record``'s first episode, or None.
    """
    designs = list(designs)
    n = len(designs) * episodes
    cfg = copy.deepcopy(env_config)
    cfg.num_envs = n
    cfg.seed = seed
    env = VecEnv(grammar, cfg, device=device, designs=[d for d in designs for _ in range(episodes)], sizes=sizes)
    obs = env.reset()
    tdev = env.torch_device
    returns = torch.full((n,), float("nan"), device=tdev)
    finished = torch.zeros(n, dtype=torch.bool, device=tdev)
    frames = []
    record_env = None if record is None else record * episodes
    body_link = env.sim.model.body_link.numpy()[:, record_env] if record is not None else None
    nb = designs[record].morphology.num_bodies if record is not None else 0
    was_training = ppo.training
    ppo.eval_mode()
    try:
        for _ in range(cfg.max_episode_steps):
            actions = ppo.act_inference(obs, deterministic=deterministic)
            obs, reward, done, timeout, info = env.step(actions)
            first = done & ~finished
            returns = torch.where(first, info["episode_return"], returns)
            finished |= done
            # A finished env has already been reset: its episode's last pose is gone.
            if record is not None and not bool(finished[record_env]):
                pos = env.sim.link_pos.numpy()[body_link[:nb], record_env]
                rot = env.sim.link_rot.numpy()[body_link[:nb], record_env]
                frames.append(np.concatenate([pos, rot], axis=1))
            if bool(finished.all()):
                break
    finally:
        if was_training:
            ppo.train_mode()
    trajectory = np.stack(frames) if frames else None
    return returns.view(len(designs), episodes).cpu().numpy(), trajectory
