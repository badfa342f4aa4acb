"""Design resamples overlapped with training (coopt.overlap_resample, learn/coopt.py)."""

from __future__ import annotations

import json
import signal
import time

import pytest
import torch
from learn_runs import ITERATION, TINY

from nlimb.learn import design_builder
from nlimb.learn import ppo as ppo_module
from nlimb.learn.checkpoint import list_checkpoints, load_checkpoint
from nlimb.learn.train import main

# Resample every 4 iterations (T = 8 steps): with the overlap, designs retire after iteration 3
# (24 steps per env, more than an episode) and are set after iteration 4, as without it.
SCHEDULE = ["--seed", "5", "--t0", str(ITERATION), "--set", "coopt.resample_every=32", "--set", "coopt.design_batch=4"]
BUILD_DELAY = 1.0  # [s] a slow host build
UPDATE_DELAY = 0.7  # [s] a slow controller update


def run(path, grammar, overlap, *extra, steps=5 * ITERATION):
    return main(["--out", str(path), "--grammar", str(grammar), "--steps", str(steps), *TINY, *SCHEDULE,
                 "--set", f"coopt.overlap_resample={overlap}", *extra])


def metrics(path) -> list[dict]:
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


def untimed(path) -> list[dict]:
    return [{k: v for k, v in m.items() if not k.startswith(("time/", "fps/"))} for m in metrics(path)]


@pytest.fixture
def slow_build(monkeypatch):
    build = design_builder.build_and_pack

    def slow(choices, grammar, pack):
        time.sleep(BUILD_DELAY)
        return build(choices, grammar, pack)

    monkeypatch.setattr(design_builder, "build_and_pack", slow)


@pytest.mark.slow
def test_overlapped_resample_waits_less_than_its_build(small_grammar, tmp_path, slow_build, monkeypatch):
    update = ppo_module.PPO.update

    def slow_update(self):  # an iteration long enough to hide most of the build behind
        time.sleep(UPDATE_DELAY)
        return update(self)

    monkeypatch.setattr(ppo_module.PPO, "update", slow_update)
    assert run(tmp_path / "off", small_grammar, "off") == 0
    assert run(tmp_path / "on", small_grammar, "on") == 0
    off, on = metrics(tmp_path / "off"), metrics(tmp_path / "on")
    resampled = [m["iteration"] for m in off if "time/resample_wait_s" in m]
    assert resampled == [4] == [m["iteration"] for m in on if "time/resample_wait_s" in m]
    # Without the overlap the loop waits for the whole build; with it, the build ran during the
    # iteration before (its rollout and update took longer than what is left of the build).
    for m in off:
        if "time/resample_wait_s" in m:
            assert m["time/resample_wait_s"] >= m["time/resample_build_s"] >= BUILD_DELAY
    for m in on:
        if "time/resample_wait_s" in m:
            assert m["time/resample_build_s"] >= BUILD_DELAY
            trained = m["time/rollout_s"] + m["time/update_s"]  # while the build ran
            assert trained >= UPDATE_DELAY
            assert m["time/resample_wait_s"] <= max(0.0, m["time/resample_build_s"] - trained) + 0.3
    # The retirement (returns, p_φ's update) comes one iteration before the resample.
    assert [m["iteration"] for m in off if "design/return_mean" in m] == [4]
    assert [m["iteration"] for m in on if "design/return_mean" in m] == [3]
    assert [m["iteration"] for m in on if "design/updates" in m] == [3]


@pytest.mark.slow
def test_a_longer_lead_retires_designs_that_many_iterations_before_the_resample(small_grammar, tmp_path):
    # Resample every 6 iterations, retire 2 before: after 4 iterations (32 steps per env).
    assert run(tmp_path / "run", small_grammar, "on", "--set", "coopt.resample_every=48",
               "--set", "coopt.overlap_lead=2", steps=6 * ITERATION) == 0
    m = metrics(tmp_path / "run")
    assert [x["iteration"] for x in m if "design/return_mean" in x] == [4]
    assert [x["iteration"] for x in m if "time/resample_wait_s" in x] == [6]


@pytest.mark.slow
def test_ctrl_c_with_a_build_in_flight_then_resume_equals_an_uninterrupted_run(small_grammar, tmp_path,
                                                                               monkeypatch, capsys):
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert run(straight, small_grammar, "on") == 0
    update, calls = ppo_module.PPO.update, []

    def ctrl_c_in_the_third_update(self):
        calls.append(1)
        if len(calls) == 3:  # iteration 3 retires its designs: the checkpoint has a build in flight
            signal.raise_signal(signal.SIGINT)
        return update(self)

    monkeypatch.setattr(ppo_module.PPO, "update", ctrl_c_in_the_third_update)
    assert run(stopped, small_grammar, "on") == 130
    assert "stopped by Ctrl-C at iteration 3" in capsys.readouterr().err
    last = list_checkpoints(stopped)[-1]
    assert last.name == "ckpt_0000003.pt" and load_checkpoint(last)["next_records"] is not None
    monkeypatch.setattr(ppo_module.PPO, "update", update)
    assert main(["--resume", str(stopped)]) == 0
    assert untimed(stopped) == untimed(straight)
    a, b = load_checkpoint(straight), load_checkpoint(stopped)
    for key, value in a["ppo"]["model"].items():
        assert torch.equal(value, b["ppo"]["model"][key]), key
    assert torch.equal(a["design_return_sum"], b["design_return_sum"])
    # A run that ends where designs retire, resumed with a larger budget: the same again.
    short = tmp_path / "short"
    assert run(short, small_grammar, "on", steps=3 * ITERATION) == 0
    assert load_checkpoint(list_checkpoints(short)[-1])["next_records"] is not None
    assert main(["--resume", str(short), "--set", f"run.steps={5 * ITERATION}"]) == 0
    assert untimed(short) == untimed(straight)


@pytest.mark.parametrize("setting, message", [
    ("run.act_graph=on", "run.act_graph=on needs a CUDA device (it replays CUDA graphs), not cpu"),
    ("coopt.overlap_resample=maybe", "coopt.overlap_resample must be auto, on or off, got 'maybe'"),
])
def test_impossible_settings_are_one_line(small_grammar, tmp_path, capsys, setting, message):
    assert run(tmp_path / "run", small_grammar, "auto", "--set", setting) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "warning" not in line]
    assert err == [f"nlimb-train: error: {message}"]


def test_a_design_still_in_its_first_episode_is_scored_by_its_return_so_far(small_grammar):
    """Retired designs all feed p_φ: those that finished episodes with their mean, and those still
    in their first (they have not fallen since the swap) with that episode's return so far. Left
    out, the longest walkers would be left out whenever the window is under the time limit."""
    from nlimb.learn.config import build_config
    from nlimb.learn.coopt import CoOptimizer

    cfg = build_config(overrides={
        "grammar": str(small_grammar), "run": {"device": "cpu", "steps": 10_000, "seed": 3},
        "env": {"num_envs": 6, "max_episode_steps": 12, "terrain_count": 1},
        "model": {"embed_dim": 8, "ff_dim": 32, "terrain_hidden": 16, "head_hidden": 16},
        "ppo": {"num_steps": 8, "num_minibatches": 2},
        "coopt": {"t0": 0, "resample_every": 64, "design_batch": 10_000, "overlap_resample": "off"},
    })
    coopt = CoOptimizer(cfg)
    coopt.run_iteration()  # 8 of a 12-step limit: some designs have fallen, some have not
    episodes, sums = coopt.design_episodes.clone(), coopt.design_return_sum.clone()
    running = coopt.env.info["running_return"].clone()
    assert (episodes == 0).any() and (running != 0).any()
    coopt.retire_designs()
    [(records, returns)] = coopt.buffer
    assert len(records) == cfg.env.num_envs  # every env's design, not only those that finished
    expected = torch.where(episodes > 0, sums / episodes.clamp(min=1), running)
    torch.testing.assert_close(returns, expected)
