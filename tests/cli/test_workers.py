"""HostPool: worker processes give the same designs and packed rows as the main process."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from engine_helpers import DEVICE

from nlimb import workers
from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.model import DesignPacker, PackedRows, PaddedSizes, pack_design
from nlimb.engine.simulator import SimConfig
from nlimb.grammar import load_grammar
from nlimb.learn.design_builder import DesignBuilder
from nlimb.learn.design_dist import DesignDistribution
from nlimb.workers import HostPool, default_workers


@pytest.fixture(scope="module")
def pool():
    with HostPool(2, min_batch=8) as p:
        yield p


def test_designs_and_packing_match_the_main_process(pool):
    grammar = load_grammar("hexapod")
    dist = DesignDistribution(grammar)
    serial, parallel = DesignBuilder(grammar), DesignBuilder(grammar, host_pool=pool)
    a, rec_a = serial.sample_designs(dist, 40, torch.Generator().manual_seed(0))
    b, rec_b = parallel.sample_designs(dist, 40, torch.Generator().manual_seed(0))
    assert torch.equal(rec_a.rules, rec_b.rules)
    assert [d.id for d in a] == [d.id for d in b]
    assert [d.derivation for d in a] == [d.derivation for d in b]
    # The cache still hands out one Design object per derivation tree.
    again = parallel.designs(rec_b)
    assert all(x is y for x, y in zip(again, b))

    spacing = SimConfig().sphere_spacing
    packer = DesignPacker(PaddedSizes.for_grammar(grammar, spacing), spacing)
    mine = [pack_design(d.morphology, packer.sizes, spacing) for d in a]
    batches = pool.map_batches(packer, a)
    assert len(batches) > 1  # really split over the workers
    theirs = PackedRows.concat(batches)
    assert theirs.ids == [d.id for d in a]
    for k in mine[0].arrays:
        np.testing.assert_array_equal(np.stack([x.arrays[k] for x in mine]), theirs.arrays[k], err_msg=k)
    np.testing.assert_array_equal(theirs.per_design["env_num_spheres"], [x.num_spheres for x in mine])
    picked = theirs.take([3, 0])
    assert picked.ids == [a[3].id, a[0].id]
    np.testing.assert_array_equal(picked.arrays["link_mass"][1], theirs.arrays["link_mass"][0])


def test_designs_built_and_packed_by_one_worker_set_the_same_envs(pool):
    """The coopt's resample path: workers build the sampled designs and pack them for the env,
    and the env takes those rows: its arrays equal those of an env that packed them itself."""
    grammar = load_grammar("hexapod")
    first = [grammar.sample(rng=np.random.default_rng(1)) for _ in range(24)]
    plain = VecEnv(grammar, EnvConfig(num_envs=24), device=DEVICE, designs=first)
    given = VecEnv(grammar, EnvConfig(num_envs=24), device=DEVICE, designs=first)
    builder = DesignBuilder(grammar, host_pool=pool)
    records = DesignDistribution(grammar).sample(24, torch.Generator().manual_seed(2))
    designs, packed = builder.designs_packed(records, given.packer)
    assert len(packed) > 1 and sum(len(rows) for rows in packed) == len({d.id for d in designs})
    assert [d.id for d in designs] == [d.id for d in builder.designs(records)]
    given.sim.model.host_pool = None  # it must not pack: every row it needs is given
    plain.set_designs(np.arange(24), designs)
    given.set_designs(np.arange(24), designs, packed=packed)
    for name, arr in plain.sim.model.arrays.items():
        np.testing.assert_array_equal(arr.numpy(), given.sim.model.arrays[name].numpy(), err_msg=name)
    # Rows packed for other padded sizes or sphere spacings are refused before anything moves:
    # they would scatter out of bounds, or put spheres where this model has none.
    fresh = [grammar.sample(rng=np.random.default_rng(5))]
    for other in (DesignPacker(dataclasses.replace(given.sizes, links=given.sizes.links + 1), given.packer.sphere_spacing),
                  DesignPacker(given.sizes, given.packer.sphere_spacing * 2.0)):
        with pytest.raises(ValueError, match="another model"):
            given.set_designs([0], fresh, packed=[other(fresh)])
    given.sim.model.host_pool = HostPool(0)
    for env in (plain, given):  # and the refused design was not taken for uploaded
        env.set_designs([0], fresh)
    np.testing.assert_array_equal(plain.sim.model.arrays["link_mass"].numpy(), given.sim.model.arrays["link_mass"].numpy())
    # Already in the table: nothing to upload, and the given rows are not needed.
    given.set_designs(np.arange(24), designs[::-1])
    plain.set_designs(np.arange(24), designs[::-1])
    np.testing.assert_array_equal(plain.sim.model.arrays["link_mass"].numpy(), given.sim.model.arrays["link_mass"].numpy())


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
    for cores, expected in ((None, 0), (1, 0), (2, 1), (5, 4), (64, 8)):  # one per spare core, at most 8
        monkeypatch.setattr(workers.os, "cpu_count", lambda: cores)
        assert default_workers(1023) == 0 and default_workers(4096) == expected, cores
    with HostPool(0) as p:
        assert p.map_chunks(sorted, [3, 1, 2]) == [1, 2, 3] and p._executor is None
        assert p.map_batches(sorted, [3, 1, 2]) == [[1, 2, 3]]
    with HostPool(4, min_batch=100) as p:
        assert p.map_chunks(sorted, [3, 1, 2]) == [1, 2, 3] and p._executor is None
    with pytest.raises(ValueError, match="workers"):
        HostPool(-1)
