"""Config validation: every setting has a range, checked before anything runs (learn/config.py)."""

from __future__ import annotations

import math
import re

import pytest
from grammar_files import recursive_grammar, write_files

from nlimb.learn.config import LIMITS, ConfigError, TrainConfig, build_config, numeric_fields, set_dotted
from nlimb.learn.train import main


def dry_run(capsys, tmp_path, *argv):
    status = main([*argv, "--dry-run", "--out", str(tmp_path / "run"), "--device", "cpu"])
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_line(status, err, *fragments):
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("nlimb-train: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_every_numeric_setting_has_a_range():
    names = {name for name, _ in numeric_fields(TrainConfig())}
    assert names == set(LIMITS)
    TrainConfig().validate()  # the defaults are inside their ranges


@pytest.mark.parametrize("setting, fragment", [
    ("run.checkpoint_every=0", "run.checkpoint_every must be in [1,"),
    ("ppo.num_minibatches=0", "ppo.num_minibatches must be in [1,"),
    ("ppo.num_minibatches=3", "ppo.num_minibatches (3) must divide"),
    ("ppo.learning_rate=-1", "ppo.learning_rate must be in (0, 1]"),
    ("model.num_heads=3", "model.num_heads (3) must divide model.embed_dim (16)"),
    ("model.embed_dim=0", "model.embed_dim must be in [1,"),
    ("run.eval_episodes=0", "run.eval_episodes must be in [1,"),
    ("ppo.learning_rate=nan", "ppo.learning_rate must be a finite number, got nan"),
    ("ppo.gamma=inf", "ppo.gamma must be a finite number, got inf"),
    ("ppo.gamma=1.5", "ppo.gamma must be in [0, 1]"),
    ("ppo.lam=-0.1", "ppo.lam must be in [0, 1]"),
    ("coopt.t0=-5", "coopt.t0 must be in [0,"),
    ("env.reward.progress=1e38", "env.reward.progress must be in [-1e+06, 1e+06]"),
    ("ppo.reward_scale=1e38", "ppo.reward_scale must be in (0, 1e+06]"),
    ("env.sim.gravity=0,0,nan", "env.sim.gravity must be a finite number"),
    ("generalization.milestones=0.5,inf", "generalization.milestones must be a finite number"),
    ("design.max_grad_norm=-1", "design.max_grad_norm must be above 0"),
    ("ppo.min_lr=0.01", "ppo.min_lr (0.01) is above ppo.max_lr (0.001)"),
    ("run.device=cuda:x", "run.device must be auto, cpu, cuda or cuda:N"),
])
def test_out_of_range_settings_fail_dry_run_in_one_line(capsys, tmp_path, setting, fragment):
    status, _, err = dry_run(capsys, tmp_path, "--set", setting)
    assert_one_line(status, err, fragment)
    assert not (tmp_path / "run").exists()


def test_a_seed_out_of_the_generators_range_is_one_line(capsys, tmp_path):
    status, _, err = dry_run(capsys, tmp_path, "--seed", "99999999999999999999")
    assert_one_line(status, err, "run.seed must be in [0, 2**31 - 1]")


def test_an_unknown_termination_ground_is_one_line(capsys, tmp_path):
    status, _, err = dry_run(capsys, tmp_path, "--set", "env.reward.termination_ground=floor")
    assert_one_line(status, err, "reward.termination_ground must be one of auto, start, terrain", "'floor'")


def just_outside(limit, end: float, integer: bool) -> float:
    """The nearest value beyond ``end`` of ``limit`` (``end`` itself where that end is open)."""
    if (limit.lo_open if end == limit.lo else limit.hi_open):
        return end
    step = 1 if integer else max(1.0, abs(end)) * 1e-3
    return end - step if end == limit.lo else end + step


def test_every_limit_is_enforced():
    """Each numeric setting just past each end of its range: validate() names it."""
    defaults = dict(numeric_fields(TrainConfig()))
    for name, limit in LIMITS.items():
        default = defaults[name]
        sample = default[0] if isinstance(default, tuple) else default
        integer = isinstance(sample, int) or name.endswith("num_minibatches")  # None: an int setting
        for end in (limit.lo, limit.hi):
            if not math.isfinite(end):
                continue
            value = just_outside(limit, end, integer)
            over: dict = {}
            set_dotted(over, name, [value] * len(default) if isinstance(default, tuple) else value)
            with pytest.raises(ConfigError, match=re.escape(name)):
                build_config(overrides=over)


def test_non_utf8_config_is_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'grammar = "\xff\xfe"\n')
    status, _, err = dry_run(capsys, tmp_path, "--config", str(bad))
    assert_one_line(status, err, "not UTF-8")
    status, _, err = dry_run(capsys, tmp_path, "--grammar", str(bad))
    assert_one_line(status, err, "not UTF-8")


def test_dry_run_loads_the_grammar(capsys, tmp_path):
    status, _, err = dry_run(capsys, tmp_path, "--grammar", "octopod")
    assert_one_line(status, err, "no grammar named 'octopod'")


def test_dry_run_refuses_an_unbounded_grammar(capsys, tmp_path):
    path = write_files(tmp_path, recursive_grammar(None))
    status, _, err = dry_run(capsys, tmp_path, "--grammar", str(path))
    assert_one_line(status, err, "can recurse without bound", "max_depth")


def test_dry_run_checks_the_device(capsys, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    status = main(["--dry-run", "--out", str(tmp_path / "run"), "--device", "cuda"])
    assert_one_line(status, capsys.readouterr().err, "run.device = cuda", "no CUDA device")


def test_envs_beyond_the_device_memory_fail_up_front(capsys, tmp_path):
    status, _, err = dry_run(capsys, tmp_path, "--envs", "1000000", "--steps", "1e9")
    assert_one_line(status, err, "env.num_envs = 1,000,000 needs at least", "envs fit")


def test_dry_run_checks_the_heightfield(capsys, tmp_path):
    import numpy as np

    big = tmp_path / "big.npy"
    np.save(big, np.zeros((5000, 4), np.float32))
    status, _, err = dry_run(capsys, tmp_path, "--terrain", str(big))
    assert_one_line(status, err, "5000x4 samples is larger than the limit of 4096x4096")


@pytest.mark.parametrize("argv, fragment", [
    (["--set", "run=5"], "'run' is a section, not a setting"),
    (["--set", "run=5", "--set", "run.seed=5"], "'run' is a section, not a setting"),
    (["--set", "run.seed=5", "--set", "run=5"], "'run' is a section, not a setting"),
    (["--set", "env.sim=3"], "'env.sim' is a section"),
    (["--set", "run.seed.x=1"], "'run.seed' is a setting, not a section"),
])
def test_set_names_the_key_that_is_wrong(capsys, tmp_path, argv, fragment):
    status, _, err = dry_run(capsys, tmp_path, *argv)
    assert_one_line(status, err, fragment)
