"""Fixtures shared by test files: a tiny N-LIMB run, trained once per session."""

from __future__ import annotations

import pytest
import torch
from grammar_files import SMALL_GRAMMAR, write_files
from learn_runs import EPISODE, ITERATION, ROLLOUT, TINY


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """Test models are tiny: intra-op threads only contend (on a busy 2-core box they made the
    PPO test 40x slower), and Warp's CPU kernels run on one thread anyway."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def small_grammar(tmp_path_factory):
    """A grammar of at most 6 bodies: every env step costs a fraction of a hexapod's."""
    return write_files(tmp_path_factory.mktemp("grammar"), SMALL_GRAMMAR)


@pytest.fixture(scope="session")
def nlimb_run(tmp_path_factory, small_grammar):
    """A finished 3-iteration N-LIMB run: T0 after 2, milestones at iterations 1, 2 and 3."""
    from nlimb.learn.train import main

    run = tmp_path_factory.mktemp("runs") / "nlimb"
    # Designs are resampled after 3 iterations (24 steps per env, more than an episode), so
    # every design has finished an episode and feeds the one update of p_phi.
    assert EPISODE < 3 * ROLLOUT
    assert main(["--out", str(run), "--grammar", str(small_grammar), "--steps", str(3 * ITERATION),
                 "--t0", str(2 * ITERATION), "--set", f"coopt.resample_every={3 * ROLLOUT}",
                 "--set", "coopt.design_batch=4", "--set", "coopt.top_designs=1", *TINY]) == 0
    return run
