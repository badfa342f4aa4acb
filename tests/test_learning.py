"""The CPU default learns: a short run on Flat with a fixed seed beats the untrained policy.

Both policies are scored the same way, sampling their actions, on the same designs and seeds:
an untrained controller's wide Gaussian flails the robot over within a few dozen steps.
"""

from __future__ import annotations

import numpy as np
import torch

from nlimb.learn.config import build_config
from nlimb.learn.coopt import CoOptimizer
from nlimb.learn.evaluate import evaluate_designs


def test_short_flat_run_beats_untrained_policy():
    cfg = build_config(preset="cpu", overrides={
        "run": {"device": "cpu", "seed": 1, "steps": 16 * 32 * 12},
        "env": {"num_envs": 16, "terrain_count": 1, "max_episode_steps": 300},
        "ppo": {"num_steps": 32},
        "coopt": {"resample_every": 10_000},  # one fixed set of designs: measure the controller
    })
    coopt = CoOptimizer(cfg, frozen_distribution=True)
    designs = coopt.env.designs[:8]

    def score():
        returns, _ = evaluate_designs(coopt.ppo, coopt.grammar, designs, cfg.env, device="cpu", episodes=2,
                                      sizes=coopt.env.sizes, deterministic=False)
        return float(np.mean(returns))

    torch.manual_seed(0)
    before = score()
    while not coopt.done():
        coopt.run_iteration()
    torch.manual_seed(0)
    after = score()
    assert after > before + max(10.0, 0.5 * abs(before)), (before, after)
