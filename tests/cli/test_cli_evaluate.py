"""`nlimb evaluate`: a trained run's controller on a design file or on sampled designs, and its
bad input (one line, exit 2)."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from nlimb import cli
from nlimb.grammar import load_grammar

RESULT = re.compile(r"^([0-9a-f]{16})  return (-?[0-9.]+) ± ([0-9.]+)  \S")


def run(capsys, *argv):
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def assert_bad_input(status, out, err, *fragments):
    assert status == 2 and out == "", (status, out)
    assert err.startswith("nlimb: error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err


def test_evaluate_design_file_with_gait(nlimb_run, small_grammar, tmp_path, capsys):
    design = load_grammar(small_grammar).sample(seed=5)
    design.save(tmp_path / "d.json")
    status, out, _ = run(capsys, "evaluate", nlimb_run, "--design", tmp_path / "d.json", "--episodes", 2,
                         "--html", tmp_path / "gait.html")
    assert status == 0, out
    lines = out.splitlines()
    assert "controller after 96 env steps" in lines[0] and "2 deterministic episodes" in lines[0]
    match = RESULT.match(lines[1])
    assert match and match.group(1) == design.id and np.isfinite(float(match.group(2)))
    assert lines[2] == f"wrote {tmp_path / 'gait.html'} (gait of {design.id})"
    assert "meshcat" in (tmp_path / "gait.html").read_text()[:100_000].lower()


def test_evaluate_sample_is_reproducible(nlimb_run, small_grammar, capsys):
    status, out, _ = run(capsys, "evaluate", nlimb_run, "--sample", 3, "--seed", 2, "--terrain", "gaps")
    assert status == 0 and "terrain gaps" in out.splitlines()[0]
    rng = np.random.default_rng(2)
    expected = [load_grammar(small_grammar).sample(rng=rng, mode="rules").id for _ in range(3)]
    results = [RESULT.match(line) for line in out.splitlines()[1:4]]
    assert [m.group(1) for m in results] == expected
    best = max(results, key=lambda m: float(m.group(2)))
    assert out.splitlines()[4] == f"best: {best.group(1)}  return {best.group(2)}"


def test_evaluate_bad_input(nlimb_run, tmp_path, capsys):
    assert_bad_input(*run(capsys, "evaluate", tmp_path / "missing", "--sample", 1), "no such run folder")
    assert_bad_input(*run(capsys, "evaluate", tmp_path, "--sample", 1), "no config.toml")
    broken = tmp_path / "broken"
    shutil.copytree(nlimb_run, broken)
    sorted((broken / "checkpoints").glob("ckpt_*.pt"))[-1].write_bytes(b"not a checkpoint")
    assert_bad_input(*run(capsys, "evaluate", broken, "--sample", 1), "corrupt")
    (tmp_path / "bad.json").write_text("{not json")
    assert_bad_input(*run(capsys, "evaluate", nlimb_run, "--design", tmp_path / "bad.json"), "not valid JSON")
    assert_bad_input(*run(capsys, "evaluate", nlimb_run, "--design", tmp_path / "none.json"), "file not found")
    hexapod = load_grammar("hexapod").sample(seed=0)  # larger than the run grammar's largest design
    hexapod.save(tmp_path / "hexapod.json")
    assert_bad_input(*run(capsys, "evaluate", nlimb_run, "--design", tmp_path / "hexapod.json"), "more than the largest")
    assert_bad_input(*run(capsys, "evaluate", nlimb_run, "--sample", 1, "--terrain", "hills"), "unknown terrain 'hills'")


@pytest.mark.parametrize("argv, message", [
    (["evaluate"], "required: RUN_DIR"),
    (["evaluate", "run"], "one of the arguments --design --sample is required"),
    (["evaluate", "run", "--sample", "2", "--design", "d.json"], "not allowed with argument"),
    (["evaluate", "run", "--sample", "0"], "argument --sample: must be at least 1"),
])
def test_evaluate_usage_errors(capsys, argv, message):
    status, out, err = run(capsys, *argv)
    assert status == 2 and out == "" and "usage: nlimb evaluate" in err and message in err
