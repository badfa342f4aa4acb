"""Evaluate designs with a trained controller: one env per (design, episode), all in one batch."""

from __future__ import annotations

import copy

import numpy as np
import torch

from ..engine.env import EnvConfig, VecEnv
from .ppo import PPO


def load_controller(cfg, ppo_state: dict, device: torch.device) -> PPO:
    """A run's controller, rebuilt from its config the way its trainer built it, with a
    checkpoint's ``ppo_state`` loaded. Raises CheckpointError if the two do not fit."""
    from ..engine.model import PaddedSizes
    from ..grammar import load_grammar
    from .checkpoint import CheckpointError
    from .coopt import build_controller

    sizes = PaddedSizes.for_grammar(load_grammar(cfg.grammar), cfg.env.sim.sphere_spacing)
    ppo = build_controller(cfg, sizes, 1, device)
    try:
        ppo.load_state_dict(ppo_state)
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        detail = " ".join(str(e).split())[:300] or type(e).__name__  # one line
        raise CheckpointError(f"the checkpoint's controller does not fit the run's config (another nlimb version?): "
                              f"{detail}") from None
    return ppo


def load_run(run_dir, device: str = "auto"):
    """``(config, controller, checkpoint, warp device)`` of a run folder, the controller from
    its last checkpoint. Raises CheckpointError / ConfigError for a folder that cannot be used."""
    from pathlib import Path

    from .checkpoint import CheckpointError, load_checkpoint
    from .config import build_config
    from .coopt import resolve_devices

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: no such run folder")
    if not (run_dir / "config.toml").exists():
        raise CheckpointError(f"{run_dir}: no config.toml there (not an nlimb run folder?)")
    cfg = build_config(files=[run_dir / "config.toml"])
    wp_device, torch_device = resolve_devices(device)
    state = load_checkpoint(run_dir)
    if state.get("ppo") is None:  # a baseline run before its first candidate finished
        raise CheckpointError(f"{state['path']} holds no trained controller yet")
    return cfg, load_controller(cfg, state["ppo"], torch_device), state, wp_device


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
