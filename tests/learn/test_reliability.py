"""nlimb-train never trains on NaN and never damages a run folder: the divergence guard, --resume
and --out checks, exact Ctrl-C stops, one line for every error a user can cause, and a fuzz
of damaged checkpoints."""

from __future__ import annotations

import errno
import io
import json
import random
import shutil
import signal
import struct
import zipfile

import pytest
import torch
from learn_runs import ITERATION, TINY

from nlimb import cli
from nlimb.learn import checkpoint as ckpt
from nlimb.learn import ppo as ppo_module
from nlimb.learn import train as train_module
from nlimb.learn.checkpoint import FORMAT, VERSION, list_checkpoints, load_checkpoint
from nlimb.learn.train import EXIT_DIVERGED, main


def tiny(run, grammar, *extra, steps=ITERATION):
    return ["--out", str(run), "--grammar", str(grammar), "--steps", str(steps), *TINY, *extra]


def error_line(capsys, prefix="nlimb-train: error: ") -> str:
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "warning" not in line]
    assert len(err) == 1 and err[0].startswith(prefix), err
    return err[0]


def snapshot(folder) -> dict:
    """Every file under ``folder`` and its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def untimed(run) -> list[dict]:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in m.items() if not k.startswith(("time/", "fps/"))} for m in lines]


@pytest.fixture
def run_copy(nlimb_run, tmp_path):
    """A copy of the finished 3-iteration run, to damage or resume."""
    return shutil.copytree(nlimb_run, tmp_path / "copy")


# ---- the divergence guard --------------------------------------------------------------------
# The settings that blew a run up are out of range now and refused before anything runs;
# the guard is tested on runs that go non-finite from within, at a chosen update.
@pytest.mark.parametrize("setting", ["ppo.learning_rate=1e3", "ppo.reward_scale=1e38", "env.reward.progress=1e38"])
def test_settings_that_diverge_are_refused_up_front(small_grammar, tmp_path, capsys, setting):
    run = tmp_path / "run"
    assert main(tiny(run, small_grammar, "--set", setting, steps=3 * ITERATION)) == 2
    assert setting.partition("=")[0] in error_line(capsys)
    assert not run.exists()


@pytest.fixture
def diverge_at(monkeypatch):
    """``diverge_at(n, what)``: PPO's n-th update (1-based) goes non-finite: ``"parameter"`` leaves
    a weight NaN (a step that blew up), ``"loss"`` reports an infinite value loss."""
    update = ppo_module.PPO.update

    def arm(n, what):
        calls = {"n": 0}

        def poisoned(self):
            stats = update(self)
            calls["n"] += 1
            if calls["n"] == n:
                if what == "parameter":
                    with torch.no_grad():
                        next(self.model.parameters()).view(-1)[0] = float("nan")
                else:
                    stats = {**stats, "value_loss": float("inf")}
            return stats

        monkeypatch.setattr(ppo_module.PPO, "update", poisoned)

    return arm


@pytest.mark.parametrize("what, quantity", [("parameter", " is nan"), ("loss", "value loss is inf")])
def test_divergence_stops_at_once_with_one_line(small_grammar, tmp_path, capsys, diverge_at, what, quantity):
    run = tmp_path / "run"
    diverge_at(1, what)
    assert main(tiny(run, small_grammar, steps=3 * ITERATION)) == EXIT_DIVERGED
    line = error_line(capsys)
    assert line.startswith("nlimb-train: error: training diverged at iteration 1: ") and quantity in line, line
    assert "no checkpoint was written before" in line
    assert not list_checkpoints(run) and not (run / "checkpoints" / "milestones").exists()
    assert not (run / "best_design.json").exists() and not (run / "summary.json").exists()


def test_divergence_keeps_the_last_finite_checkpoint(run_copy, capsys, diverge_at):
    """Late divergence, keep_checkpoints=2: the checkpoints before it stay as they were."""
    before = snapshot(run_copy)
    diverge_at(1, "parameter")  # the resumed run's first update: iteration 4
    assert main(["--resume", str(run_copy), "--set", f"run.steps={6 * ITERATION}",
                 "--set", "run.keep_checkpoints=2"]) == EXIT_DIVERGED
    line = error_line(capsys)
    assert "training diverged at iteration 4: " in line and "checkpoints/ckpt_0000003.pt" in line, line
    after = snapshot(run_copy)
    for name, data in before.items():
        if name.startswith("checkpoints/") or name in ("best_design.json", "summary.json"):
            assert after[name] == data, name
    assert not any(name.startswith("checkpoints/") and name not in before for name in after)
    assert load_checkpoint(run_copy)["counters"]["iteration"] == 3


def test_nan_controller_is_refused_by_every_loader(run_copy, capsys):
    newest = list_checkpoints(run_copy)[-1]
    state = torch.load(newest, weights_only=False)
    name = next(iter(state["ppo"]["model"]))
    state["ppo"]["model"][name] = torch.full_like(state["ppo"]["model"][name], float("nan"))
    torch.save(state, newest)
    with pytest.raises(ckpt.CheckpointError, match="non-finite"):
        load_checkpoint(newest)
    assert cli.main(["evaluate", str(run_copy), "--sample", "1"]) == 2
    line = error_line(capsys, "nlimb: error: ")
    assert "non-finite" in line and "diverged" in line


def test_check_finite_names_the_first_bad_quantity():
    model = torch.nn.Linear(2, 2)
    model.spec = None
    ppo = ppo_module.PPO.__new__(ppo_module.PPO)
    ppo.model, ppo.normalizer = model, None
    ppo.check_finite({"policy_loss": 0.5, "value_loss": 1.0, "grad_norm": 0.1})
    with pytest.raises(ppo_module.DivergenceError, match="^value loss is inf$"):
        ppo.check_finite({"policy_loss": 0.5, "value_loss": float("inf"), "grad_norm": float("nan")})
    with torch.no_grad():
        model.bias[1] = float("nan")
    with pytest.raises(ppo_module.DivergenceError, match="^parameter bias is nan$"):
        ppo.check_finite({"policy_loss": 0.5})


# ---- --resume and --out never damage a run folder ----------------------------------------------
@pytest.mark.parametrize("change, named", [(["--grammar", "hexapod"], "grammar hexapod"),
                                           (["--set", "model.embed_dim=16"], "model.embed_dim = 8, not 16")])
def test_incompatible_resume_is_refused_before_anything_is_written(run_copy, capsys, change, named):
    before = snapshot(run_copy)
    assert main(["--resume", str(run_copy), *change]) == 2
    assert named in error_line(capsys)
    assert snapshot(run_copy) == before
    assert main(["--resume", str(run_copy), "--set", f"run.steps={3 * ITERATION}"]) == 0  # still resumable


def test_a_resume_under_other_code_says_so(run_copy, capsys, monkeypatch):
    """Every checkpoint names the code that wrote it; a resume under other code warns, in one
    line naming both, and goes on; under the same code (or from a checkpoint that names none)
    it says nothing."""
    (last,) = list_checkpoints(run_copy)[-1:]
    assert load_checkpoint(last)["code"] == ckpt.running_code()
    assert train_module.code_change_warning({"code": ckpt.running_code()}, run_copy) is None
    assert train_module.code_change_warning({}, run_copy) is None
    monkeypatch.setattr(train_module, "running_code", lambda: "0123456789abcdef")
    assert main(["--resume", str(run_copy), "--set", f"run.steps={3 * ITERATION}"]) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "written by code" in line]
    assert len(warnings) == 1 and ckpt.running_code() in warnings[0] and "this is code 0123456789abcdef" in warnings[0]


def test_out_refuses_a_folder_that_is_not_empty_unless_forced(small_grammar, tmp_path, capsys):
    run = tmp_path / "mine"
    run.mkdir()
    (run / "notes.txt").write_text("a user's own file")
    (run / "metrics.jsonl").write_text('{"iteration": 7, "env_steps": 1}\n')
    before = snapshot(run)
    assert main(tiny(run, small_grammar)) == 2
    assert "is not empty" in error_line(capsys) and snapshot(run) == before
    # --force writes into it: a run of its own, with its own metrics, and the user's file kept.
    assert main(tiny(run, small_grammar, "--force", "--t0", str(ITERATION))) == 0
    assert [m["iteration"] for m in untimed(run)] == [1]
    assert (run / "notes.txt").read_text() == "a user's own file"
    assert "warning: coopt.t0" in capsys.readouterr().err  # --t0 at the budget: no design update


def test_failed_start_leaves_nothing_behind(tmp_path, capsys):
    run = tmp_path / "new" / "run"
    assert main(["--out", str(run), "--device", "cpu", "--grammar", str(tmp_path / "missing.toml")]) == 2
    error_line(capsys)
    assert not (tmp_path / "new").exists()


def test_a_start_failing_once_its_folder_exists_removes_it(small_grammar, tmp_path, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "metrics.jsonl")

    monkeypatch.setattr(train_module, "RunLogger", full)
    assert main(tiny(tmp_path / "run", small_grammar)) == 2
    assert "No space left on device" in error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_run_folder_oserrors_are_one_line(small_grammar, tmp_path, capsys):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    for out in (a_file, a_file / "run", "/proc/nlimb-run"):
        assert main(tiny(out, small_grammar)) == 2
        assert str(out) in error_line(capsys) or "/proc" in str(out)
    assert a_file.read_text() == "x"


def test_full_disk_in_the_checkpoint_thread_is_one_line(small_grammar, tmp_path, capsys, monkeypatch):
    def full(path, data, run_dir, keep):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ckpt, "_store", full)
    assert main(tiny(tmp_path / "run", small_grammar, steps=2 * ITERATION)) == 2
    assert "No space left on device" in error_line(capsys)


# ---- exact stops -------------------------------------------------------------------------------
@pytest.mark.slow
def test_ctrl_c_then_resume_equals_an_uninterrupted_run(small_grammar, tmp_path, monkeypatch, capsys):
    args = ["--seed", "5", "--t0", str(ITERATION), "--set", "coopt.resample_every=16", "--set", "coopt.design_batch=4"]
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert main(tiny(straight, small_grammar, *args, steps=4 * ITERATION)) == 0
    update, calls = ppo_module.PPO.update, []

    def ctrl_c_in_the_second_update(self):
        calls.append(1)
        if len(calls) == 2:  # mid-iteration: the rollout done, the update not
            signal.raise_signal(signal.SIGINT)
        return update(self)

    monkeypatch.setattr(ppo_module.PPO, "update", ctrl_c_in_the_second_update)
    assert main(tiny(stopped, small_grammar, *args, steps=4 * ITERATION)) == 130
    assert "stopped by Ctrl-C at iteration 2" in capsys.readouterr().err
    assert [p.name for p in list_checkpoints(stopped)][-1] == "ckpt_0000002.pt"
    # The stopped run still reports: interim outputs of the best so far; --resume completes them.
    assert json.loads((stopped / "summary.json").read_text())["interim"] is True
    assert (stopped / "best_design.json").exists() and "Interim" in (stopped / "summary.md").read_text()
    monkeypatch.setattr(ppo_module.PPO, "update", update)
    assert main(["--resume", str(stopped)]) == 0
    assert json.loads((stopped / "summary.json").read_text())["interim"] is False
    assert untimed(stopped) == untimed(straight)
    a, b = load_checkpoint(straight), load_checkpoint(stopped)
    for key, value in a["ppo"]["model"].items():
        assert torch.equal(value, b["ppo"]["model"][key]), key


# ---- temp files and damaged checkpoints ----------------------------------------------------------
def test_orphans_are_removed_and_a_corrupt_newest_checkpoint_falls_back(run_copy, capsys):
    orphan = run_copy / "checkpoints" / ".ckpt_0000004.pt.k1ll3d.tmp"
    orphan.write_bytes(b"half a checkpoint")
    newest = list_checkpoints(run_copy)[-1]
    newest.write_bytes(newest.read_bytes()[:1000])
    assert main(["--resume", str(run_copy), "--set", f"run.steps={3 * ITERATION}"]) == 0
    out = capsys.readouterr().out
    assert f"{newest.name} is corrupt" in out and "resuming from ckpt_0000002.pt" in out, out
    assert not orphan.exists()
    assert load_checkpoint(run_copy)["counters"]["iteration"] == 3  # iteration 3 again, written whole


def damaged_checkpoints(good: bytes):
    """(what, bytes) of checkpoints damaged in the ways a disk, a kill or a user damages them."""
    for cut in (0, 20, len(good) // 3, len(good) - 30):
        yield f"truncated to {cut} bytes", good[:cut]
    rng = random.Random(15)
    archive = zipfile.ZipFile(io.BytesIO(good))
    stored = [info for info in archive.infolist() if info.compress_size > 0]
    for info in rng.sample(stored, 3):  # a bit flipped inside a stored file's data
        name_len, extra_len = struct.unpack("<HH", good[info.header_offset + 26 : info.header_offset + 30])
        start = info.header_offset + 30 + name_len + extra_len
        data = bytearray(good)
        data[start + rng.randrange(info.compress_size)] ^= 1 << rng.randrange(8)
        yield f"a bit flipped in {info.filename}", bytes(data)
    for what, state in (("a list", [1, 2]), ("another format", {"format": "zip", "version": VERSION}),
                        ("an empty checkpoint", {"format": FORMAT, "version": VERSION, "algorithm": "nlimb"}),
                        ("strings for state dicts", {"format": FORMAT, "version": VERSION, "algorithm": "nlimb",
                                                     **{k: "x" for k in ("ppo", "dist", "design_ppo", "counters",
                                                                         "history", "env", "records", "buffer",
                                                                         "design_return_sum", "design_episodes",
                                                                         "generator", "torch_rng", "cuda_rng")}})):
        buffer = io.BytesIO()
        torch.save(state, buffer)
        yield what, buffer.getvalue()


def test_fuzz_damaged_checkpoints_on_resume(run_copy, capsys):
    """Every damaged checkpoint: one line, exit 2, and every file as it was."""
    for path in list_checkpoints(run_copy)[:-1]:
        path.unlink()  # no older checkpoint to fall back to
    newest = list_checkpoints(run_copy)[-1]
    good = newest.read_bytes()
    for what, data in damaged_checkpoints(good):
        newest.write_bytes(data)
        before = snapshot(run_copy)
        assert main(["--resume", str(run_copy), "--set", f"run.steps={4 * ITERATION}"]) == 2, what
        error_line(capsys)
        assert snapshot(run_copy) == before, what
