"""The `nlimb` command line, in-process through main(), plus the installed console script."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from grammar_files import SMALL_COUNT, SMALL_GRAMMAR, branching_grammar, recursive_grammar, write_files

from nlimb import cli
from nlimb.grammar import Design, load_grammar

COMMANDS = ("count", "sample", "show", "export", "view")


def run(capsys, *argv):
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def assert_bad_input(status, out, err, *fragments):
    assert status == 2 and out == ""
    assert err.startswith("nlimb: error: ") and err.count("\n") == 1, err  # one line, no traceback
    for fragment in fragments:
        assert fragment in err, err


@pytest.fixture
def design_file(tmp_path):
    path = tmp_path / "design.json"
    load_grammar("hexapod").sample(seed=4).save(path)
    return path


# ---- help -------------------------------------------------------------------------------
def test_help_lists_every_command(capsys):
    status, out, _ = run(capsys, "--help")
    assert status == 0
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize(
    "command, options",
    [
        ("count", ["--grammar"]),
        ("sample", ["--grammar", "--seed", "--n", "--mode", "--out", "rules", "uniform", "examples:"]),
        ("show", ["DESIGN.json", "--grammar"]),
        ("export", ["DESIGN.json", "--usd", "--html", ".usdc"]),
        ("view", ["DESIGN.json", "--zmq-url", "--open", "Ctrl-C"]),
    ],
)
def test_command_help(capsys, command, options):
    status, out, _ = run(capsys, command, "--help")
    assert status == 0 and f"usage: nlimb {command}" in out and "examples:" in out
    for option in options:
        assert option in out


def test_version(capsys):
    status, out, _ = run(capsys, "--version")
    assert status == 0 and out.startswith("nlimb ")


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "required: COMMAND"),
        (["fly"], "invalid choice: 'fly'"),
        (["sample", "--n", "0"], "argument --n: must be at least 1"),
        (["sample", "--seed", "-1"], "argument --seed: must not be negative"),
        (["sample", "--mode", "designs"], "argument --mode: invalid choice"),
        (["show"], "required: DESIGN.json"),
    ],
)
def test_usage_errors(capsys, argv, message):
    status, out, err = run(capsys, *argv)
    assert status == 2 and out == "" and "usage: nlimb" in err and message in err


# ---- count ------------------------------------------------------------------------------
def test_count_reference_grammar(capsys):
    status, out, _ = run(capsys, "count")
    assert status == 0
    assert "designs  5992704" in out
    assert "largest  15 bodies, 14 joints, 30 dofs, 18 geoms" in out


def test_count_grammar_file(capsys, tmp_path):
    status, out, _ = run(capsys, "count", "--grammar", write_files(tmp_path, SMALL_GRAMMAR))
    assert status == 0 and f"designs  {SMALL_COUNT}" in out and "grammar  small" in out


def test_count_recursive_grammar(capsys, tmp_path):
    status, out, _ = run(capsys, "count", "--grammar", write_files(tmp_path, recursive_grammar()))
    assert status == 0 and "infinitely many" in out and "largest" not in out


def test_count_beyond_python_int_printing(capsys, tmp_path):
    # 18,787 digits: past the 4,300 that str(int) converts
    status, out, err = run(capsys, "count", "--grammar", write_files(tmp_path, branching_grammar(12)))
    assert status == 0 and err == ""
    assert "designs  1.8251e+18786 (18,787 digits)" in out


def test_count_of_a_runaway_depth_is_refused(capsys, tmp_path):
    # t(d) = 1 + t(d-1)**3: max_depth 40 would take 3**40 bits; counting stops with one line
    assert_bad_input(*run(capsys, "count", "--grammar", write_files(tmp_path, branching_grammar(40))),
                     "field 'max_depth'", "lower max_depth")


def test_count_of_a_non_utf8_grammar(capsys, tmp_path):
    path = tmp_path / "g.toml"
    path.write_bytes(b"[grammar]\nname = \"\xff\"\n")
    assert_bad_input(*run(capsys, "count", "--grammar", path), str(path), "not UTF-8")


# ---- sample -----------------------------------------------------------------------------
def test_uniform_sampling_past_float_range(capsys, tmp_path):
    # the chain with a second growing rule: c(d) = 2 + 6 c(d - 1), past 2**1024 at d = 400
    grow_a = '[[rule]]\nname = "grow_a"\nlhs = "CHAIN"\nroot = "l"\nnodes = [{ id = "l", symbol = "limb_a" }, ' \
             '{ id = "c", symbol = "CHAIN" }]\nedges = [{ parent = "l", child = "c", symbol = "J", mount = "end" }]\n'
    grammar = write_files(tmp_path, recursive_grammar(400) + grow_a)
    assert load_grammar(grammar).count() > 2**1024  # the float weights of rule counts were inf, the draw NaN
    status, out, err = run(capsys, "sample", "--grammar", grammar, "--mode", "uniform", "--n", "2", "--seed", "1")
    assert status == 0 and err == "" and len(out.splitlines()) == 2


def test_sampling_a_grammar_that_may_never_finish_is_refused(capsys, tmp_path):
    # 1.5 TREEs per TREE expanded and no max_depth: rule sampling ran forever
    assert_bad_input(*run(capsys, "sample", "--grammar", write_files(tmp_path, branching_grammar()), "--n", "5"),
                     "field 'max_depth'", "1.50 nonterminals per nonterminal", "may never finish")


def test_sampled_designs_are_bounded_in_size(capsys, tmp_path):
    # max_depth 12 bounds a derivation, but at 3**11 leaves: the sample stops at the element cap
    status, out, err = run(capsys, "sample", "--grammar", write_files(tmp_path, branching_grammar(12)), "--n", "20")
    assert_bad_input(status, "", err, "grew past 1024 elements")


def test_sampling_a_subcritical_unbounded_grammar_works(capsys, tmp_path):
    status, out, err = run(capsys, "sample", "--grammar", write_files(tmp_path, recursive_grammar()), "--n", "20")
    assert status == 0 and len(out.splitlines()) == 20


def test_sample_prints_one_line_per_design(capsys):
    status, out, _ = run(capsys, "sample", "--n", "4", "--seed", "9")
    assert status == 0
    lines = out.splitlines()
    rng = np.random.default_rng(9)
    expected = [load_grammar("hexapod").sample(rng=rng) for _ in range(4)]
    assert lines == [f"{d.id}  {d.describe()}" for d in expected]


def test_sample_is_reproducible_and_extends(capsys):
    _, five, _ = run(capsys, "sample", "--n", "5", "--seed", "3", "--mode", "uniform")
    _, again, _ = run(capsys, "sample", "--n", "5", "--seed", "3", "--mode", "uniform")
    _, two, _ = run(capsys, "sample", "--n", "2", "--seed", "3", "--mode", "uniform")
    _, rules, _ = run(capsys, "sample", "--n", "5", "--seed", "3")
    assert five == again and five.splitlines()[:2] == two.splitlines() and rules != five


def test_sample_writes_design_files(capsys, tmp_path):
    out_dir = tmp_path / "designs" / "new"
    status, out, _ = run(capsys, "sample", "--n", "6", "--seed", "1", "--out", out_dir)
    assert status == 0
    ids = [line.split()[0] for line in out.splitlines()]
    assert sorted(p.name for p in out_dir.iterdir()) == sorted({f"{i}.json" for i in ids})  # no temporary files left
    g = load_grammar("hexapod")
    for i in ids:
        assert Design.load(out_dir / f"{i}.json", grammar=g).id == i


def test_sample_out_is_a_file(capsys, tmp_path):
    blocker = tmp_path / "taken"
    blocker.write_text("")
    assert_bad_input(*run(capsys, "sample", "--out", blocker), str(blocker))


# ---- show -------------------------------------------------------------------------------
def test_show_summarises_a_design(capsys, design_file):
    design = Design.load(design_file)
    m = design.morphology
    status, out, _ = run(capsys, "show", design_file, "--grammar", "hexapod")
    assert status == 0
    assert f"design {design.id} (grammar hexapod)" in out
    assert f"{m.num_bodies} bodies, {m.num_joints} joints, {m.num_dofs} dofs" in out
    assert f"total mass {m.total_mass:.3f} kg" in out
    body_rows = [line for line in out.splitlines() if any(line.split()[2:3] == [p] for p in set(m.body_part))]
    assert len(body_rows) == m.num_bodies
    assert out.count("(mirror)") == int(m.body_mirrored.sum())
    assert len(out.splitlines()) == 4 + m.num_bodies + 2 + m.num_dofs  # header, bodies, blank + header, dofs


# ---- bad input --------------------------------------------------------------------------
def test_missing_design_file(capsys, tmp_path):
    assert_bad_input(*run(capsys, "show", tmp_path / "absent.json"), "absent.json: file not found")


def test_design_file_is_a_directory(capsys, tmp_path):
    assert_bad_input(*run(capsys, "show", tmp_path), "cannot read")


@pytest.mark.parametrize("command", [["show"], ["export", "--html", "x.html"], ["view"]], ids=lambda c: c[0])
@pytest.mark.parametrize(
    "text, message", [("{not json", "not valid JSON"), ('{"format": "nlimb-design", "version": 9}', "unsupported design format version 9")]
)
def test_corrupt_design_file(capsys, tmp_path, command, text, message):
    path = tmp_path / "bad.json"
    path.write_text(text)
    assert_bad_input(*run(capsys, command[0], path, *command[1:]), str(path), message)


def test_edited_design_file(capsys, design_file):
    design_file.write_text(design_file.read_text().replace('"id": "', '"id": "0', 1))
    assert_bad_input(*run(capsys, "show", design_file), "field 'id'", "does not match the morphology")


def test_design_from_another_grammar(capsys, tmp_path, design_file):
    grammar = write_files(tmp_path, SMALL_GRAMMAR)
    assert_bad_input(*run(capsys, "show", design_file, "--grammar", grammar), "does not replay in grammar 'small'")


def test_malformed_grammar(capsys, tmp_path):
    grammar = write_files(tmp_path, SMALL_GRAMMAR.replace("[[rule]]", "[[rule]", 1))
    for argv in (["count", "--grammar", grammar], ["sample", "--grammar", grammar]):
        assert_bad_input(*run(capsys, *argv), str(grammar), "not valid TOML")


def test_invalid_grammar(capsys, tmp_path):
    grammar = write_files(tmp_path, SMALL_GRAMMAR.replace('symbol = "J", mount = "end"', 'symbol = "J", mount = "ankle"'))
    assert_bad_input(*run(capsys, "count", "--grammar", grammar), "rule 'long_leg'", "field 'mount'")


def test_unknown_grammar_name(capsys):
    assert_bad_input(*run(capsys, "sample", "--grammar", "octopod"), "no grammar named 'octopod'")


def test_missing_grammar_file(capsys, tmp_path):
    assert_bad_input(*run(capsys, "count", "--grammar", tmp_path / "absent.toml"), "absent.toml: file not found")


# ---- export and view --------------------------------------------------------------------
def test_export_needs_an_output(capsys, design_file):
    assert_bad_input(*run(capsys, "export", design_file), "nothing to export")


def test_export_rejects_a_non_usd_name(capsys, design_file, tmp_path):
    assert_bad_input(*run(capsys, "export", design_file, "--usd", tmp_path / "robot.obj"), "robot.obj", ".usda, .usd, .usdc")
    assert not (tmp_path / "robot.obj").exists()


@pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("pxr", "meshcat")), reason="USD export needs usd-core, HTML needs meshcat"
)
def test_export_writes_usd_and_html(capsys, design_file, tmp_path):
    usd, html = tmp_path / "out" / "robot.usda", tmp_path / "out" / "robot.html"
    status, out, _ = run(capsys, "export", design_file, "--usd", usd, "--html", html)
    assert status == 0 and out.splitlines() == [f"wrote {usd}", f"wrote {html}"]
    assert usd.read_text().startswith("#usda") and "<html" in html.read_text()[:1000].lower()


def test_missing_engine_feature(capsys, design_file, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "nlimb.engine.viewer", None)  # makes the import fail
    status, out, err = run(capsys, "export", design_file, "--html", tmp_path / "x.html")
    assert status == 1 and out == "" and err.startswith("nlimb: error: the HTML viewer is not available") and err.count("\n") == 1


class FakeVisualizer:
    def url(self):
        return "http://127.0.0.1:7000/static/"


@pytest.fixture
def fake_viewer(monkeypatch):
    """Stands in for meshcat: records show() and close() calls instead of starting a server."""
    viewer = pytest.importorskip("nlimb.engine.viewer")
    calls = []
    monkeypatch.setattr(viewer, "show", lambda design, **kw: calls.append(("show", design.id, kw)) or FakeVisualizer())
    monkeypatch.setattr(viewer, "close", lambda vis: calls.append(("close",)))
    return calls


def test_view_into_a_running_server(capsys, design_file, fake_viewer):
    status, out, _ = run(capsys, "view", design_file, "--zmq-url", "tcp://127.0.0.1:6000", "--open")
    design_id = Design.load(design_file).id
    assert status == 0 and out == f"showing {design_id} at http://127.0.0.1:7000/static/\n"
    assert fake_viewer == [("show", design_id, {"zmq_url": "tcp://127.0.0.1:6000", "open_browser": True})]


def test_view_serves_until_interrupted(capsys, design_file, fake_viewer, monkeypatch):
    def interrupt(seconds):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.time, "sleep", interrupt)
    status, out, _ = run(capsys, "view", design_file)
    assert status == 0 and "press Ctrl-C" in out
    assert [c[0] for c in fake_viewer] == ["show", "close"]  # our meshcat server is stopped


# ---- the installed console script -------------------------------------------------------
def console_script() -> str:
    path = Path(sys.executable).parent / "nlimb"
    return str(path) if path.exists() else shutil.which("nlimb")


def test_console_script_help():
    result = subprocess.run([console_script(), "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "usage: nlimb" in result.stdout


def test_console_script_bad_grammar_path(tmp_path):
    grammar = write_files(tmp_path, "this is = not [valid toml")
    result = subprocess.run([console_script(), "count", "--grammar", str(grammar)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.startswith(f"nlimb: error: {grammar}: not valid TOML") and result.stderr.count("\n") == 1
    assert "Traceback" not in result.stderr


# ---- evaluate ---------------------------------------------------------------------------
def test_evaluate_warns_about_a_design_of_another_grammar(nlimb_run, small_grammar, tmp_path, capsys):
    # An edited copy of the run's grammar: the same robots fit the controller, the fingerprint differs.
    other = load_grammar(write_files(tmp_path, SMALL_GRAMMAR.replace('name = "small"', 'name = "small-edited"')))
    foreign = tmp_path / "foreign.json"
    other.sample(seed=1).save(foreign)
    status, out, err = run(capsys, "evaluate", nlimb_run, "--design", foreign, "--episodes", 1)
    assert status == 0 and out.count("return") == 1
    assert err.startswith(f"nlimb: warning: {foreign}: design ") and err.count("\n") == 1, err
    assert "is from grammar 'small-edited'" in err and "not the run's grammar 'small'" in err
    own = tmp_path / "own.json"
    load_grammar(small_grammar).sample(seed=1).save(own)
    status, _, err = run(capsys, "evaluate", nlimb_run, "--design", own, "--episodes", 1)
    assert status == 0 and err == ""
