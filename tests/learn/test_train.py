"""nlimb-train end to end on the CPU: learning, outputs, bad input, and kill -9 then --resume."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nlimb.learn.train import main

# A tiny network and short rollouts: the point is the loop, not the final gait.
TINY = [
    "--set", "model.embed_dim=8", "--set", "model.ff_dim=32", "--set", "model.terrain_hidden=16",
    "--set", "model.head_hidden=16", "--set", "ppo.num_steps=16", "--set", "env.max_episode_steps=200",
    "--set", "run.eval_episodes=1", "--set", "env.terrain_count=1",
]


def read_metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_bad_input_is_one_line(tmp_path, capsys):
    for argv in (["--terrain", "hills"], ["--envs", "0"], ["--set", "nope.x=1"], ["--grammar", str(tmp_path / "missing.toml")],
                 ["--resume", str(tmp_path)], ["--steps", "1e2"], ["--set", "run.tf32=maybe"]):
        assert main(argv + ["--out", str(tmp_path / "run"), "--device", "cpu"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("nlimb-train: error: "), err
    assert not (tmp_path / "run").exists()  # a failed start leaves nothing behind


def test_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--out", str(run), "--device", "cpu", "--envs", "4", "--steps", "64", *TINY, "--no-progress"]) == 0
    ckpt = sorted((run / "checkpoints").glob("*.pt"))[-1]
    ckpt.write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert main(["--resume", str(run), "--set", "run.steps=128"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "corrupt" in err[0]
    assert (run / "best_design.json").exists()  # nothing already written was lost


def test_progress_shows_the_design_entropy_from_the_first_iteration(tmp_path, capsys):
    run = tmp_path / "run"
    # Four iterations of 4 envs x 16 steps: the timings between iterations need at least three.
    assert main(["--out", str(run), "--device", "cpu", "--envs", "4", "--steps", "256", *TINY, "--no-progress"]) == 0
    out = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("nlimb-train:", "iter "))]
    # Without a terminal: a first line with the run folder, the budget and the preset, then
    # each iteration's share of the budget and the time left.
    assert out[0] == f"nlimb-train: run folder {run}, 256 env steps, preset cpu", out[0]
    lines = [line for line in out if line.startswith("iter ")]
    for i, line in enumerate(lines, 1):
        assert f" {100 * 64 * i / 256:5.1f}% ETA " in line and line.split("ETA ")[1].split()[0].count(":") == 2, line
    entropies = [float(line.split("entropy ")[1]) for line in lines]
    assert lines and all(math.isfinite(h) and h > 0 for h in entropies), lines
    metrics = read_metrics(run)
    # p_phi's own entropy from the first iteration on (and at each design update: none here),
    # shown until the next estimate; the envs' designs' is design/env_entropy.
    assert "design/dist_entropy" in metrics[0] and all("design/dist_entropy" not in m for m in metrics[1:])
    assert all(abs(h - metrics[0]["design/dist_entropy"]) <= 0.005 for h in entropies)
    assert all(math.isfinite(m["design/env_entropy"]) and "design/entropy" not in m for m in metrics)
    assert len(metrics) == len(entropies)
    # The loop's clock runs on, and its rate counts every step since the loop started.
    loop = [m["time/loop_s"] for m in metrics]
    assert all(b > a > 0 for a, b in zip(loop, loop[1:]))
    assert metrics[-1]["fps/loop"] == metrics[-1]["env_steps"] / loop[-1]
    # The loop's own work after an iteration is logged with the next one, its parts within it.
    assert "time/between_s" not in metrics[0]
    for m in metrics[1:]:
        assert 0 < m["time/checkpoint_wait_s"] + m["time/checkpoint_s"] <= m["time/between_s"]
        assert 0 < m["time/checkpoint_state_s"] + m["time/checkpoint_copy_s"] <= m["time/checkpoint_s"]
    # Each write after the first checkpoint's is timed (the first is waited for after iteration 2).
    assert "time/checkpoint_write_s" not in metrics[1]
    assert len(metrics) == 4 and all(m["time/checkpoint_write_s"] > 0 for m in metrics[2:])


@pytest.mark.slow
def test_kill_and_resume_matches_uninterrupted(tmp_path):
    """A run killed with SIGKILL and resumed logs the same metrics as one that never stopped."""
    args = ["--device", "cpu", "--envs", "6", "--steps", str(6 * 16 * 8), "--t0", "96", "--seed", "3",
            "--set", "coopt.resample_every=32", "--set", "coopt.design_batch=6", *TINY, "--no-progress"]
    straight = tmp_path / "straight"
    assert main(["--out", str(straight), *args]) == 0
    killed = tmp_path / "killed"
    # The same intra-op thread count as this process (conftest pins it to one), so float sums agree.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "nlimb.learn.train", "--out", str(killed), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if (killed / "metrics.jsonl").exists() and len((killed / "metrics.jsonl").read_text().splitlines()) >= 4:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    checkpoints = sorted((killed / "checkpoints").glob("*.pt"))
    assert checkpoints, "no checkpoint survived the kill"
    logged = len(read_metrics(killed))
    assert int(checkpoints[-1].stem.split("_")[1]) >= logged - 1  # at most one iteration lost
    assert main(["--resume", str(killed)]) == 0
    a, b = read_metrics(straight), read_metrics(killed)
    assert [m["iteration"] for m in b] == [m["iteration"] for m in a]
    for x, y in zip(a, b):
        for key in ("env_steps", "episode_return", "ppo/policy_loss", "ppo/value_loss", "design/return_mean"):
            if key in x:
                assert x[key] == y[key] or (x[key] != x[key] and y[key] != y[key]), (x["iteration"], key)
    assert json.loads((straight / "summary.json").read_text())["best_design"]["id"] == \
        json.loads((killed / "summary.json").read_text())["best_design"]["id"]


def test_tensorboard_keeps_every_step_once_across_a_resume(tmp_path, small_grammar):
    """Killed after logging iteration 3 but before its checkpoint, then resumed from 2: every
    tag holds each step exactly once, the checkpoint's own step included."""
    from learn_runs import ITERATION
    from learn_runs import TINY as SMALL
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    args = ["--grammar", str(small_grammar), *SMALL, "--set", "run.checkpoint_every=2"]
    assert main(["--out", str(run), "--steps", str(3 * ITERATION), *args]) == 0
    (run / "checkpoints" / "ckpt_0000003.pt").unlink()  # as if killed before iteration 3's checkpoint
    assert main(["--resume", str(run), "--set", f"run.steps={4 * ITERATION}"]) == 0
    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert "episode_return" in tags and "ppo/value_loss" in tags
    for tag in ("ppo/value_loss", "time/iteration_s", "fps/total"):
        assert [e.step for e in events.Scalars(tag)] == [ITERATION * i for i in range(1, 5)], tag


def test_learn_imports_point_one_way():
    """No import cycles among learn/'s modules (counting imports inside functions too), and the
    training driver imports nothing inside its functions."""
    import ast

    learn = Path(__file__).resolve().parents[2] / "learn"
    imports, inner = {}, {}
    for path in learn.glob("*.py"):
        tree = ast.parse(path.read_text())
        nested = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                  for n in ast.walk(f)}
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                names = [node.module.split(".")[0]] if node.module else [a.name for a in node.names]
                found.update(names)
                if id(node) in nested:
                    inner.setdefault(path.stem, []).append(node.lineno)
        imports[path.stem] = found & {p.stem for p in learn.glob("*.py")}

    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in imports[start])

    assert not [m for m in imports if reaches(m, m)]
    driver = ("train", "cli", "runner", "logger", "coopt", "baselines", "distributed", "checkpoint", "ppo")
    assert not {m: lines for m, lines in inner.items() if m in driver}
