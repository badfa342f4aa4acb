"""Evaluate designs with a trained controller: one env per (design, episode), all in one batch."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from ..engine.env import EnvConfig, VecEnv
from ..grammar import load_grammar
from .coopt import build_controller
from .design_dist import DesignDistribution
from .ppo import PPO


def load_controller(cfg, ppo_state: dict, device: torch.device) -> PPO:
    """A run's controller for acting, rebuilt from its config the way its trainer built it,
    with a checkpoint's ``ppo_state`` loaded (its optimiser, if any, is not: nothing here
    trains it). Raises CheckpointError if the two do not fit."""
    from ..engine.model import PaddedSizes
    from ..grammar import load_grammar
    from .checkpoint import CheckpointError
    from .coopt import build_controller

    sizes = PaddedSizes.for_grammar(load_grammar(cfg.grammar), cfg.env.sim.sphere_spacing)
    ppo = build_controller(cfg, sizes, 1, device)
    try:
        ppo.load_policy_state(ppo_state)
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        detail = " ".join(str(e).split())[:300] or type(e).__name__  # one line
        raise CheckpointError(f"the checkpoint's controller does not fit the run's config (another nlimb version?): "
                              f"{detail}") from None
    return ppo


def initial_controller(cfg, sizes, device: torch.device) -> PPO:
    """The run's controller before its first update, rebuilt from its seed: CoOptimizer seeds
    torch with ``run.seed``, builds the design distribution (whose networks draw first) and
    then the controller; this does the same, leaving torch's global generator as it was."""
    saved = torch.get_rng_state()
    try:
        torch.manual_seed(cfg.run.seed)
        DesignDistribution(load_grammar(cfg.grammar))
        return build_controller(cfg, sizes, 1, device)
    finally:
        torch.set_rng_state(saved)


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


#: A design walks when its root travels forward (along +x) faster than this [m/s] averaged over
#: the whole episode time limit: a robot lying still scores about 1 a step from the survival
#: terms, and one that lunges and falls within a second has a high speed over its short episode;
#: neither travels WALKING_SPEED x the time limit (1.67 m at the default 1000 steps of 1/60 s).
WALKING_SPEED = 0.1


@dataclass
class Evaluation:
    """Episodes of each design under one controller: arrays (designs, episodes) unless noted."""

    returns: np.ndarray  # total reward of each episode
    distance: np.ndarray  # [m] root displacement along +x from the reset to the episode's last step
    length: np.ndarray  # [control steps] episode length
    control_dt: float  # [s] one control step
    time_limit_s: float  # [s] the episode time limit (max_episode_steps control steps)
    trajectories: dict = field(default_factory=dict)  # design index -> (T, B, 7) body poses, first episode

    @property
    def trajectory(self) -> np.ndarray | None:
        """The first recorded design's trajectory, or None."""
        return next(iter(self.trajectories.values()), None)

    @property
    def duration(self) -> np.ndarray:
        """[s] each episode's duration."""
        return self.length * self.control_dt

    @property
    def speed(self) -> np.ndarray:
        """[m/s] each episode's mean forward speed."""
        return self.distance / np.maximum(self.duration, 1e-9)

    def design_stats(self, i: int, episode: int | None = None) -> dict:
        """Means over design ``i``'s episodes (or of that one ``episode``), JSON-ready (None for a
        number that is not finite)."""
        e = slice(None) if episode is None else slice(episode, episode + 1)
        speed = float(np.mean(self.speed[i, e]))
        pace = float(np.mean(self.distance[i, e])) / self.time_limit_s  # over the whole time limit
        return {
            "return": _finite(np.mean(self.returns[i, e])),
            "forward_distance_m": _finite(np.mean(self.distance[i, e])),
            "forward_speed_mps": _finite(speed),
            "episode_length": _finite(np.mean(self.length[i, e])),
            "episode_s": _finite(np.mean(self.duration[i, e])),
            "walking": bool(np.isfinite(pace) and pace > WALKING_SPEED),
        }


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


@torch.no_grad()
def evaluate_designs(ppo: PPO, grammar, designs, env_config: EnvConfig, *, device: str, episodes: int = 1,
                     deterministic: bool = True, record: int | None = None, sizes=None, seed: int = 12345):
    """Each design's episode returns under ``ppo``'s controller: :func:`evaluate_episodes`'s
    ``(returns, trajectory)``."""
    result = evaluate_episodes(ppo, grammar, designs, env_config, device=device, episodes=episodes,
                               deterministic=deterministic, record=record, sizes=sizes, seed=seed)
    return result.returns, result.trajectory


@torch.no_grad()
def evaluate_episodes(ppo: PPO, grammar, designs, env_config: EnvConfig, *, device: str, episodes: int = 1,
                      deterministic: bool = True, record: int | None = None, sizes=None,
                      seed: int = 12345) -> Evaluation:
    """Run ``episodes`` episodes of every design under ``ppo``'s controller, all in one batch.

    Each episode's return, forward distance and length; with ``record``, the trajectory (T, B, 7)
    of world body poses (position, quaternion x, y, z, w) of design ``record``'s first episode.
    """
    return evaluate_controllers([ppo], grammar, designs, env_config, device=device, episodes=episodes,
                                deterministic=deterministic, record=() if record is None else (record,), sizes=sizes,
                                seed=seed)[0]


@torch.no_grad()
def evaluate_controllers(controllers, grammar, designs, env_config: EnvConfig, *, device: str, episodes: int = 1,
                         deterministic: bool = True, record=(), sizes=None, seed: int = 12345) -> list[Evaluation]:
    """:func:`evaluate_episodes` for several controllers at once: one env batch of every
    (controller, design, episode), each controller acting on its own envs, so the per-step
    cost is paid once. ``record``: indices of designs whose first episode under the first
    controller is recorded (``Evaluation.trajectories``). Returns one Evaluation per controller."""
    designs = list(designs)
    per = len(designs) * episodes  # envs per controller
    n = per * len(controllers)
    cfg = copy.deepcopy(env_config)
    cfg.num_envs = n
    cfg.seed = seed
    env = VecEnv(grammar, cfg, device=device, designs=[d for _ in controllers for d in designs for _ in range(episodes)],
                 sizes=sizes)
    obs = env.reset()
    tdev = env.torch_device
    returns = torch.full((n,), float("nan"), device=tdev)
    lengths = torch.full((n,), float("nan"), device=tdev)
    root = env.root_position  # (n, 3) zero-copy view
    start_x = root[:, 0].clone()
    last_x = start_x.clone()
    distance = torch.full((n,), float("nan"), device=tdev)
    finished = torch.zeros(n, dtype=torch.bool, device=tdev)
    record = list(record)
    frames = {i: [] for i in record}
    modes = [c.training for c in controllers]
    for c in controllers:
        c.eval_mode()
    try:
        for _ in range(cfg.max_episode_steps):
            actions = torch.cat([c.act_inference({k: v[j * per:(j + 1) * per] for k, v in obs.items()},
                                                 deterministic=deterministic) for j, c in enumerate(controllers)])
            obs, reward, done, timeout, info = env.step(actions)
            first = done & ~finished
            returns = torch.where(first, info["episode_return"], returns)
            lengths = torch.where(first, info["episode_length"].float(), lengths)
            # A finished env has already been reset: its last pose is the one before this step.
            distance = torch.where(first, last_x - start_x, distance)
            last_x = root[:, 0].clone()
            finished |= done
            live = [i for i in record if not bool(finished[i * episodes])]
            if live:
                poses = env.body_poses([i * episodes for i in live])
                for k, i in enumerate(live):
                    n_bodies = poses.num_bodies[k]
                    frames[i].append(np.concatenate([poses.pos[k, :n_bodies], poses.rot[k, :n_bodies]], axis=1))
            if bool(finished.all()):
                break
    finally:
        for c, was_training in zip(controllers, modes):
            if was_training:
                c.train_mode()
    shape = (len(controllers), len(designs), episodes)
    out = [returns.view(shape).cpu().numpy(), distance.view(shape).cpu().numpy(), lengths.view(shape).cpu().numpy()]
    trajectories = {i: np.stack(f) for i, f in frames.items() if f}
    return [Evaluation(returns=out[0][j], distance=out[1][j], length=out[2][j], control_dt=float(cfg.sim.control_dt),
                       time_limit_s=cfg.max_episode_steps * float(cfg.sim.control_dt), trajectories=trajectories if j == 0 else {}) for j in range(len(controllers))]
