"""The CUDA lane (``pytest -m cuda``): paths that only exist on a GPU, checked against the plain
ones. Skipped without CUDA; CI has none, so run it on the GPU machine."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.grammar import load_grammar

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="needs a CUDA GPU"),
]

OUTPUTS = ("obs_body", "obs_geom", "obs_dof", "obs_global", "obs_terrain", "reward", "done", "timeout",
           "episode_step", "episode_return")


def test_cuda_graph_step_matches_the_plain_step():
    """VecEnv.step replays one captured CUDA graph; stepped launch by launch, the same envs must
    give the same observations, rewards and resets, bit for bit, over episode ends."""
    grammar = load_grammar("hexapod")
    designs = [grammar.sample(seed=s) for s in range(16)]
    envs = [VecEnv(grammar, EnvConfig(num_envs=len(designs), cuda_graph=graph, max_episode_steps=40, seed=3),
                   device="cuda", designs=designs) for graph in (True, False)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(0)
    for step in range(100):
        actions = torch.from_numpy(rng.uniform(-1, 1, (len(designs), envs[0].sizes.dofs)).astype(np.float32)).cuda()
        for env in envs:
            env.step(actions)
        torch.cuda.synchronize()
        for name in OUTPUTS:
            graphed, plain = (getattr(env, name).numpy() for env in envs)
            np.testing.assert_array_equal(graphed, plain, err_msg=f"{name} at step {step}")
    assert envs[0]._graph is not None and envs[1]._graph is None
