"""The CPU default learns: a short run on Flat with a fixed seed beats the untrained policy.

Both policies are scored the same way, sampling their actions, on the same designs and seeds.
Early on, the untrained controller's wide Gaussian flails the robots over and pays for its
torques; within ~20k steps the per-step reward and the episode return rise clearly. Returns
are heavy-tailed (a robot that tumbles backwards loses hundreds), so the score is the median.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nlimb.learn.config import build_config
from nlimb.learn.coopt import CoOptimizer
from nlimb.learn.evaluate import evaluate_designs

ENVS, ROLLOUT, ITERATIONS = 16, 32, 40


@pytest.mark.slow
def test_short_flat_run_beats_untrained_policy():
    cfg = build_config(preset="cpu", overrides={
        "run": {"device": "cpu", "seed": 1, "steps": ENVS * ROLLOUT * ITERATIONS},
        "env": {"num_envs": ENVS, "terrain_count": 1, "max_episode_steps": 300},
        "ppo": {"num_steps": ROLLOUT},
        "coopt": {"resample_every": 10 * ROLLOUT * ITERATIONS},  # fixed designs: measure the controller
    })
    coopt = CoOptimizer(cfg, frozen_distribution=True)
    designs = coopt.env.designs

    def score():
        torch.manual_seed(0)
        returns, _ = evaluate_designs(coopt.ppo, coopt.grammar, designs, cfg.env, device="cpu", episodes=4,
                                      sizes=coopt.env.sizes, deterministic=False)
        return float(np.median(returns))

    before = score()
    while not coopt.done():
        coopt.run_iteration()
    after = score()
    assert after > before + 5.0, (before, after)
