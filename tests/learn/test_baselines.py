"""Random Search, the ablation and the generalisation study, end to end on the CPU: budgets,
outputs, resume after kill -9, and the results landing in the N-LIMB run's folder."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from learn_runs import EPISODE, ITERATION, TINY

from nlimb import cli
from nlimb.learn import baselines
from nlimb.learn.baselines import plan_budget, split_budget
from nlimb.learn.checkpoint import list_milestones, load_checkpoint
from nlimb.learn.config import ConfigError, build_config
from nlimb.learn.train import main


def read_json(path):
    return json.loads(path.read_text())


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nlimb-train: error: "), err
    return err[0]


# ---- the plan ----------------------------------------------------------------------------
def test_split_budget_is_exact_or_leaves_less_than_an_iteration():
    assert split_budget(3 * (2 * 32 + 20), 3, 32, 20, "x") == [2, 2, 2]
    for steps in range(3 * 52, 3 * 52 + 200):
        plan = split_budget(steps, 3, 32, 20, "x")
        spent = sum(i * 32 + 20 for i in plan)
        assert steps - 32 < spent <= steps
    with pytest.raises(ConfigError, match="does not fit one PPO iteration.*lower baselines.candidates"):
        split_budget(3 * 51, 3, 32, 20, "baselines.candidates")


def test_ablation_plan():
    cfg = build_config(overrides={"run": {"steps": 10_000, "eval_episodes": 2}, "env": {"num_envs": 4, "max_episode_steps": 50},
                                  "ppo": {"num_steps": 8},
                                  "baselines": {"ablation_fraction": 0.5, "ablation_screen": 10, "ablation_top": 3}})
    plan = plan_budget(cfg, "ablation")
    assert plan["universal"] == 5000 // 32 and plan["screen_steps"] == 10 * 50
    spent = plan["universal"] * 32 + plan["screen_steps"] + sum(i * 32 + 2 * 50 for i in plan["candidates"])
    assert 10_000 - 32 < spent <= 10_000
    cfg.baselines.ablation_screen = 200  # 10,000 steps of screening: more than half the budget
    with pytest.raises(ConfigError, match="lower baselines.ablation_screen"):
        plan_budget(cfg, "ablation")


# ---- random search ----------------------------------------------------------------------
def test_random_search_spends_the_budget_and_joins_the_nlimb_plot(nlimb_run, tmp_path, capsys):
    out = tmp_path / "random"
    steps = 2 * (2 * ITERATION + EPISODE)  # 2 candidates x (2 iterations + 1 scoring episode)
    # --compare-with: the baseline takes the N-LIMB run's config (grammar, network, envs) as its own.
    assert main(["--algorithm", "random-search", "--compare-with", str(nlimb_run), "--out", str(out),
                 "--steps", str(steps), "--set", "baselines.candidates=2", "--no-progress"]) == 0
    result = read_json(out / "baseline.json")
    assert result["algorithm"] == "random-search"
    assert result["budget"]["spent"] == result["env_steps"] == steps and result["budget"]["unspent"] == 0
    assert result["budget"]["evaluation_steps"] == 2 * EPISODE
    assert [(c["train_steps"], c["eval_steps"], c["init"]) for c in result["candidates"]] == [(2 * ITERATION, EPISODE, "fresh")] * 2
    assert len({c["id"] for c in result["candidates"]}) == 2
    assert result["best_return"] == max(c["return"] for c in result["candidates"])
    assert read_json(out / "best_design.json")["id"] == result["best_design"]
    assert (out / "best_design.usda").exists() and (out / "gait.html").exists()
    metrics = read_metrics(out)
    assert [m["iteration"] for m in metrics] == [1, 2, 3, 4]
    assert [m["env_steps"] for m in metrics] == [32, 64, 64 + EPISODE + 32, 64 + EPISODE + 64]
    assert [m["candidate"] for m in metrics] == [0, 0, 1, 1]

    assert read_json(nlimb_run / "baselines.json")["random-search"]["best_return"] == result["best_return"]
    assert read_json(nlimb_run / "summary.json")["baselines"]["random-search"] == result["best_return"]
    assert "random-search" in (nlimb_run / "summary.md").read_text()
    assert (nlimb_run / "design_rewards.png").exists()

    # The best pair's controller is kept without its optimiser (it is only ever evaluated).
    best = load_checkpoint(out)["ppo"]
    assert "optimizer" not in best and {"model", "normalizer"} <= set(best)

    # nlimb evaluate reads a baseline run folder too: its controller is the best candidate's.
    capsys.readouterr()
    assert cli.main(["evaluate", str(out), "--sample", "1"]) == 0
    assert f"best candidate, {result['best_candidate']}" in capsys.readouterr().out


def test_baseline_bad_input_is_one_line(nlimb_run, tmp_path, capsys):
    run = tmp_path / "run"
    config = (nlimb_run / "config.toml").read_text()
    for argv in (["--algorithm", "random-search", "--compare-with", str(tmp_path)],  # no run there
                 ["--algorithm", "ablation", "--resume", str(nlimb_run)],  # an N-LIMB run
                 ["--algorithm", "random-search", "--compare-with", str(nlimb_run), "--steps", "100"],  # budget too small
                 ["--compare-with", str(nlimb_run)],  # not a baseline
                 ["--algorithm", "generalization"],  # no --from
                 ["--from", str(nlimb_run)]):  # --from without the study
        assert main(argv + ["--out", str(run)]) == 2, argv
        one_error_line(capsys)
    assert not run.exists() and (nlimb_run / "config.toml").read_text() == config


def test_killed_random_search_resumes_without_redoing_candidates(small_grammar, tmp_path, monkeypatch, capsys):
    run = tmp_path / "killed"
    steps = 3 * (2 * ITERATION + EPISODE)
    args = ["--algorithm", "random-search", "--grammar", str(small_grammar), "--out", str(run), "--steps", str(steps),
            "--set", "baselines.candidates=3", *TINY]
    proc = subprocess.Popen([sys.executable, "-m", "nlimb.learn.train", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:  # kill inside the second candidate
        metrics = (run / "metrics.jsonl").read_text().splitlines() if (run / "metrics.jsonl").exists() else []
        if any(json.loads(line).get("candidate") == 1 for line in metrics if line.endswith("}")):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    first = load_checkpoint(run)["ledger"]["results"]["candidate 1/3"]

    built = []

    class CountingCoOptimizer(baselines.CoOptimizer):
        def __init__(self, *a, **k):
            built.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(baselines, "CoOptimizer", CountingCoOptimizer)
    assert main(["--resume", str(run)]) == 0
    assert "resumed" in capsys.readouterr().out
    assert len(built) == 2  # candidates 2 and 3 only
    result = read_json(run / "baseline.json")
    assert {k: v for k, v in result["candidates"][0].items() if k != "name"} == \
        {k: v for k, v in first.items() if k != "design"}
    assert result["budget"]["spent"] == steps
    assert [m["iteration"] for m in read_metrics(run)] == [1, 2, 3, 4, 5, 6]  # nothing logged twice


def test_sigterm_stops_a_search_at_the_end_of_an_iteration(small_grammar, tmp_path, monkeypatch, capsys):
    """The baselines run through the same loop: SIGTERM mid-update stops at the end of that
    iteration with its checkpoint, and --resume gives the uninterrupted run's metrics."""
    from nlimb.learn import ppo as ppo_module

    steps = 2 * (2 * ITERATION + EPISODE)
    args = ["--algorithm", "random-search", "--grammar", str(small_grammar), "--steps", str(steps),
            "--set", "baselines.candidates=2", *TINY]
    assert main([*args, "--out", str(tmp_path / "straight")]) == 0
    update, calls = ppo_module.PPO.update, []

    def sigterm_in_the_third_update(self):  # candidate 2's first iteration
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGTERM)
        return update(self)

    monkeypatch.setattr(ppo_module.PPO, "update", sigterm_in_the_third_update)
    run = tmp_path / "stopped"
    assert main([*args, "--out", str(run)]) == 143
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert load_checkpoint(run)["iteration"] == 3 and [m["iteration"] for m in read_metrics(run)] == [1, 2, 3]
    monkeypatch.setattr(ppo_module.PPO, "update", update)
    assert main(["--resume", str(run)]) == 0
    untimed = lambda ms: [{k: v for k, v in m.items() if not k.startswith(("time/", "fps/"))} for m in ms]  # noqa: E731
    assert untimed(read_metrics(run)) == untimed(read_metrics(tmp_path / "straight"))
    assert read_json(run / "baseline.json")["best_return"] == read_json(tmp_path / "straight" / "baseline.json")["best_return"]


# ---- the ablation -----------------------------------------------------------------------
def same_tensors(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_tensors(x, y) for x, y in zip(a, b))
    return torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b


def test_ablation_spends_the_budget(small_grammar, tmp_path, monkeypatch):
    out = tmp_path / "ablation"
    universal = {}
    finish = baselines.Search.finish

    def keep_universal(self, name, *args):
        finish(self, name, *args)
        if name == "universal":
            universal["state"] = copy.deepcopy(self.universal)

    monkeypatch.setattr(baselines.Search, "finish", keep_universal)
    # Universal controller 2 iterations (0.3 of the budget, rounded down to iterations),
    # 4 screening episodes, then 2 designs fine-tuned for 1 iteration and scored with 1 episode.
    steps = 2 * ITERATION + 4 * EPISODE + 2 * (ITERATION + EPISODE)
    assert main(["--algorithm", "ablation", "--grammar", str(small_grammar), "--out", str(out), "--steps", str(steps),
                 "--set", "baselines.ablation_fraction=0.3", "--set", "baselines.ablation_screen=4",
                 "--set", "baselines.ablation_top=2", "--set", "coopt.resample_every=8", *TINY]) == 0
    result = read_json(out / "baseline.json")
    assert result["budget"]["spent"] == steps and result["budget"]["plan"] == \
        {"universal": 2, "screen_steps": 4 * EPISODE, "candidates": [1, 1]}
    assert result["universal"]["train_steps"] == 2 * ITERATION
    screen = result["screen"]
    assert screen["eval_steps"] == 4 * EPISODE and len(screen["returns"]) == 4
    ranked = [i for _, i in sorted(zip(screen["returns"], screen["ids"]), key=lambda p: -p[0])]
    assert [c["id"] for c in result["candidates"]] == ranked[:2]  # the best screened designs, best first
    assert all(c["init"] == "universal" and c["train_steps"] == ITERATION for c in result["candidates"])
    assert result["best_return"] == max(c["return"] for c in result["candidates"])
    assert (out / "gait.html").exists() and read_json(out / "best_design.json")["id"] == result["best_design"]
    # Fine-tuning trained copies: the universal controller (and its optimiser) did not move.
    assert same_tensors(load_checkpoint(out)["universal"], universal["state"])


# ---- the generalisation study -----------------------------------------------------------
def test_generalization_study_writes_json_and_plot(nlimb_run, monkeypatch, capsys):
    milestones = sorted(load_checkpoint(p)["counters"]["env_steps"] for p in list_milestones(nlimb_run))
    assert milestones == [ITERATION, 2 * ITERATION, 3 * ITERATION]  # 0.05 and 0.25 of the budget; 0.5 and T0; the end
    # A milestone is the controller without its optimiser, and no env state: it travels with its run.
    last = load_checkpoint(list_milestones(nlimb_run)[-1])
    assert set(last) - {"format", "version", "iteration", "code", "path"} <= {"algorithm", "counters", "ppo"}
    assert "optimizer" not in last["ppo"] and {"model", "normalizer"} <= set(last["ppo"])
    assert same_tensors(last["ppo"]["model"], load_checkpoint(nlimb_run)["ppo"]["model"])
    argv = ["--algorithm", "generalization", "--from", str(nlimb_run), "--set", "generalization.designs=2",
            "--set", "generalization.budget_fraction=0.34"]
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    study = read_json(nlimb_run / "generalization.json")
    assert study["t0"] == 2 * ITERATION and study["separate_steps"] == ITERATION and len(study["designs"]) == 2
    points = study["checkpoints"]
    assert [p["env_steps"] for p in points] == milestones
    separate = [d["separate_return"] for d in study["designs"]]
    for p in points:
        assert len(p["universal_returns"]) == 2
        expected = [u / s if s > 0 else None for u, s in zip(p["universal_returns"], separate)]
        assert p["ratios"] == pytest.approx(expected)
        valid = [r for r in p["ratios"] if r is not None]
        assert p["fraction"] == (pytest.approx(sum(valid) / len(valid)) if valid else None)
    # Seeded: a design's separate controller has a positive return, so the ratios are plotted.
    assert any(p["fraction"] is not None for p in points), points
    assert (nlimb_run / "generalization.png").stat().st_size > 0 and "generalization.png" in out, out

    # Again: the separately trained controllers are in RUN/generalization/, nothing is retrained.
    monkeypatch.setattr(baselines, "CoOptimizer", None)
    assert main(argv) == 0
    assert read_json(nlimb_run / "generalization.json") == study
