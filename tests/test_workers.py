"""HostPool: worker processes give the same designs and packed rows as the main process."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from engine_helpers import DEVICE
from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.model import PaddedSizes, pack_designs
from nlimb.engine.simulator import SimConfig
from nlimb.grammar import load_grammar
from nlimb.learn.design_dist import DesignDistribution
from nlimb import workers
from nlimb.workers import HostPool, default_workers


@pytest.fixture(scope="module")
def pool():
    with HostPool(2, min_batch=8) as p:
        yield p


def test_designs_and_packing_match_the_main_process(pool):
    grammar = load_grammar("hexapod")
    serial, parallel = DesignDistribution(grammar), DesignDistribution(grammar)
    parallel.host_pool = pool
    a, rec_a = serial.sample_designs(40, torch.Generator().manual_seed(0))
    b, rec_b = parallel.sample_designs(40, torch.Generator().manual_seed(0))
    assert torch.equal(rec_a.rules, rec_b.rules)
    assert [d.id for d in a] == [d.id for d in b]
    assert [d.derivation for d in a] == [d.derivation for d in b]
    # The cache still hands out one Design object per derivation tree.
    again = parallel.designs(rec_b)
    assert all(x is y for x, y in zip(again, b))

    spacing = SimConfig().sphere_spacing
    sizes = PaddedSizes.for_grammar(grammar, spacing)
    mine = pack_designs([d.morphology for d in a], sizes, spacing)
    theirs = pool.map_chunks(pack_designs, [d.morphology for d in a], sizes, spacing)
    assert len(mine) == len(theirs) == len(a)
    for x, y in zip(mine, theirs):
        assert x.arrays.keys() == y.arrays.keys() and x.num_spheres == y.num_spheres
        for k in x.arrays:
            np.testing.assert_array_equal(x.arrays[k], y.arrays[k], err_msg=k)


def test_envs_swapped_through_a_pool_match(pool):
    grammar = load_grammar("hexapod")
    rng = np.random.default_rng(0)
    first = [grammar.sample(rng=rng) for _ in range(12)]
    fresh = [grammar.sample(rng=rng) for _ in range(12)]
    plain = VecEnv(grammar, EnvConfig(num_envs=12), device=DEVICE, designs=first)
    pooled = VecEnv(grammar, EnvConfig(num_envs=12), device=DEVICE, designs=first, host_pool=pool)
    for env in (plain, pooled):
        env.set_designs(np.arange(12), fresh)
    for name, arr in plain.sim.model.arrays.items():
        np.testing.assert_array_equal(arr.numpy(), pooled.sim.model.arrays[name].numpy(), err_msg=name)


def test_small_batches_and_zero_workers_stay_in_process(monkeypatch):
    monkeypatch.setattr(workers, "_auto_enabled", False)  # as in a user's script
    assert default_workers(4096) == 0  # only on request: a script may lack a main guard
    monkeypatch.setattr(workers, "_auto_enabled", True)  # as under nlimb-train
    assert default_workers(1023) == 0 and default_workers(4096) >= 0
    with HostPool(0) as p:
        assert p.map_chunks(sorted, [3, 1, 2]) == [1, 2, 3] and p._executor is None
    with HostPool(4, min_batch=100) as p:
        assert p.map_chunks(sorted, [3, 1, 2]) == [1, 2, 3] and p._executor is None
    with pytest.raises(ValueError, match="workers"):
        HostPool(-1)
