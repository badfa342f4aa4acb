"""The benchmark tools run on the CPU and write what they say (timings are not checked)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def load_tool(name: str):
    """tools/NAME.py as a module (tools/ is no package), registered once, for its dataclasses."""
    key = f"nlimb_tool_{name}"
    if key in sys.modules:
        return sys.modules[key]
    spec = importlib.util.spec_from_file_location(key, TOOLS / f"{name}.py")
    module = sys.modules[key] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_learner_writes_its_numbers(tmp_path, capsys):
    tool = load_tool("bench_learner")
    out, table = tmp_path / "learner.json", tmp_path / "profile.txt"
    argv = ["--device", "cpu", "--envs", "8", "--steps", "4", "--minibatch", "16", "--epochs", "2",
            "--bodies", "4", "--geoms", "6", "--dofs", "5", "--compile", "off", "--repeats", "1",
            "--out", str(out), "--profile", str(table)]
    assert tool.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["settings"]["envs"] == 8 and result["bf16"] is False
    assert result["git_commit"] and len(result["code"]) == 16  # the code it ran, as bench.py records
    assert result["update_s"] > 0 and result["rollout_act_s"] > 0 and result["learner_env_steps_per_s"] > 0
    # The update runs forward and backward (3x a forward: two products per matmul backward) over
    # every sample once per epoch, 2 epochs here.
    rollout, update = result["rollout_mflop_per_env_step"], result["update_mflop_per_env_step"]
    assert 2 * 2.5 * rollout < update < 2 * 3.5 * rollout
    assert result["update_tflops"] > 0 and result["rollout_tflops"] > 0
    assert "aten::" in table.read_text()
    assert "update" in capsys.readouterr().out


def test_bench_learner_counts_flops_with_nothing_compiled():
    """A frame torch.compile meets under FlopCounterMode is skipped for good, so a compiled
    count would leave the timed controller eager: the count's config compiles nothing."""
    from nlimb.learn.config import TrainConfig

    cfg = TrainConfig()
    cfg.run.compile = cfg.run.act_graph = cfg.run.pack_tokens = cfg.run.pack_attention = "on"
    counted = load_tool("bench_learner").flop_count_config(cfg, steps=4)
    run = counted.run
    assert (run.compile, run.act_graph, run.pack_attention, run.pack_tokens) == ("off",) * 4
    assert counted.ppo.num_steps == 4 and counted.ppo.num_minibatches == 1


@pytest.mark.slow
def test_bench_resample_times_each_part_and_checks_the_fused_rows(tmp_path, capsys):
    tool = load_tool("bench_resample")
    out = tmp_path / "resample.json"
    argv = ["--device", "cpu", "--envs", "300", "--workers", "0", "1", "--design-batch", "32",
            "--estimate-samples", "32", "--repeats", "1", "--out", str(out)]
    assert tool.main(argv) == 0  # exits non-zero if the fused rows differ from the two-pass ones
    result = json.loads(out.read_text())
    for workers in ("0", "1"):
        parts = result["workers"][workers]
        assert all(parts[p]["wall_s"] > 0 for p in ("sample", "two_pass", "fused"))
        assert parts["overlapped"]["work_s"] > 0 and parts["overlapped"]["wait_s"] >= 0
    assert result["design_update_s"] > 0 and result["estimates_s"] > 0
    assert "fused" in capsys.readouterr().out


def test_bench_times_ours_and_newton_on_the_same_designs(tmp_path, capsys):
    tool = load_tool("bench")
    out = tmp_path / "bench.json"
    argv = ["--device", "cpu", "--envs", "4", "--steps", "2", "--repeats", "1", "--warmup", "2", "--designs", "2",
            "--newton-steps", "1", "--newton-repeats", "1", "--newton-warmup", "1", "--out", str(out)]
    report = tool.main(argv)
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))  # the file holds what main returned
    assert report["settings"]["envs"] == [4] and set(report["results"]) == {"4"}
    result = report["results"]["4"]
    assert set(result["ours"]["stages"]) >= {"contacts", "articulation", "reward_termination", "sensing"}
    assert result["ours"]["env_steps_per_s"] > 0 and result["newton"]["env_steps_per_s"] > 0
    assert result["newton"]["finite"] and result["ours_over_newton"] > 0
    assert "ratio" in capsys.readouterr().out


def test_contact_census_counts_every_sphere_and_level_ground_takes_the_closed_form(capsys):
    """On Flat every touching piece takes the closed form (no triangle search), and some of them
    penetrate (the census's depth, at the same pose, is the kernel's query's)."""
    tool = load_tool("contact_census")
    counts = tool.main(["--terrain", "flat", "--envs", "4", "--designs", "2", "--steps", "40"])
    assert counts["search"] == 0 and counts["level"] > 0
    assert counts["level"] >= counts["penetrating"] > 0
    assert "closed form" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("ptxas") is None, reason="ptxas (CUDA toolkit) not on PATH")
def test_kernel_registers_reads_ptxas_for_each_kernel(capsys):
    """The contact kernel for clear and level-ground spheres keeps its registers low and never
    spills (the triangle search has a kernel of its own for that reason)."""
    tool = load_tool("kernel_registers")
    found = tool.kernel_resources("nlimb.kernels.contact", 90)
    assert set(found) == {"terrain_contacts", "terrain_contacts_search"}
    assert found["terrain_contacts"]["registers"] < 128 and found["terrain_contacts"]["spill_stores"] == 0
    assert found["terrain_contacts_search"]["registers"] > found["terrain_contacts"]["registers"]


def test_kernel_registers_without_ptxas_says_so_in_one_line(monkeypatch, capsys):
    tool = load_tool("kernel_registers")
    monkeypatch.setattr(tool.shutil, "which", lambda name: None)
    assert tool.main(["nlimb.kernels.contact"]) == 2
    err = capsys.readouterr().err.strip()
    assert "ptxas not found" in err and len(err.splitlines()) == 1


def test_edge_terrains_put_edges_under_the_feet(tmp_path, capsys):
    """The bench's edge heightfields load as terrains, start the robot on solid ground, and make
    the contact census take the triangle search, which the generated terrains' start never does."""
    import numpy as np

    from nlimb.engine.terrain import make_bank

    assert load_tool("edge_terrains").main(["--out", str(tmp_path)]) == 0
    gaps, steps = tmp_path / "gaps_at_spawn.npy", tmp_path / "steps_at_spawn.npy"
    for path in (gaps, steps):
        bank = make_bank(str(path), 1)
        assert bank.heights.shape[1:] == (121, 81)
    heights = np.load(gaps)
    assert np.all(heights[18:23] == 0.0) and heights.min() == pytest.approx(-0.3)
    assert len(np.unique(np.load(steps))) == 4
    counts = load_tool("contact_census").main(["--terrain", str(steps), "--envs", "4", "--designs", "2", "--steps", "20"])
    assert counts["search"] > 0


def test_edge_terrains_bad_folder_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert load_tool("edge_terrains").main(["--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot create" in err and len(err.splitlines()) == 1


def _write_metrics(path: Path, sessions: list[list[tuple[int, float]]]) -> None:
    """metrics.jsonl of (env_steps, loop_s) rows, one list a session (its clock restarts)."""
    rows = []
    for session in sessions:
        for steps, loop_s in session:
            rows.append({"iteration": len(rows) + 1, "env_steps": steps, "time/loop_s": loop_s,
                         "time/rollout_s": 0.25, "time/update_s": 0.5, "episode_return": steps / 1000})
    rows[-1].update({"design/return_mean": 40.0, "design/return_std": 5.0})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"iteration": 99, "env_st')  # a cut line


def test_compare_runs_reads_the_loop_clock_across_sessions_and_plots_the_curves(tmp_path, capsys):
    tool = load_tool("compare_runs")
    # 1000 steps an iteration; the first run's second session restarts its clock at 0.
    _write_metrics(tmp_path / "a" / "metrics.jsonl", [[(1000, 10.0), (2000, 11.0), (3000, 12.0)],
                                                      [(4000, 9.0), (5000, 9.5)]])
    (tmp_path / "a" / "summary.json").write_text(json.dumps({"best_design": {"return": 123.0}}))
    _write_metrics(tmp_path / "b.jsonl", [[(1000, 5.0), (2000, 7.0), (3000, 9.0)]])
    out, png = tmp_path / "compare.json", tmp_path / "curves.png"
    argv = [f"a={tmp_path / 'a'}", f"b={tmp_path / 'b.jsonl'}", "--plot", str(png), "--out", str(out)]
    assert tool.main(argv) == 0
    a, b = json.loads(out.read_text())["runs"]
    # a: iterations 2, 3 at 1000 steps/s and the second session's second at 2000; its first is left out.
    assert a["loop_clock"]["iterations_timed"] == 3 and a["loop_clock"]["median_env_steps_per_s"] == 1000
    assert a["loop_clock"]["mean_env_steps_per_s"] == pytest.approx(3000 / 2.5)
    assert a["first_iteration_loop_s"] == 10.0 and a["best_design_return"] == 123.0
    assert a["last_design_return"] == {"env_steps": 5000, "mean": 40.0, "std": 5.0}
    assert b["loop_clock"]["median_env_steps_per_s"] == 500 and b["best_design_return"] is None
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "| a | 5 | 1,000 |" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["nolabel"], "expected LABEL=PATH"),
    (["x=/no/such/run"], "no metrics.jsonl"),
    (["x={short}"], "1 timed iteration"),
    (["x={short2}", "x={short2}"], "labels must differ"),
])
def test_compare_runs_names_bad_input_in_one_line(tmp_path, capsys, args, message):
    tool = load_tool("compare_runs")
    _write_metrics(tmp_path / "short" / "metrics.jsonl", [[(1000, 1.0)]])
    _write_metrics(tmp_path / "short2" / "metrics.jsonl", [[(1000, 1.0), (2000, 2.0)]])
    argv = [a.format(short=tmp_path / "short", short2=tmp_path / "short2") for a in args]
    assert tool.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bench_learner_sorts_kernels_by_kind():
    """The profile's totals per kind of kernel, from names as a Hopper profile gives them."""
    tool = load_tool("bench_learner")
    kernels = [
        ("nvjet_sm90_tst_128x192_64x5_2x1_v_bz_coopB_NNN", 20.0),
        ("void cutlass::Kernel2<cutlass_80_tensorop_bf16_s16816gemm_relu_bf16_256x128_64x3_nt_align8>", 5.0),
        ("fmha_cutlassB_bf16_aligned_64x64_k64_sm80(PyTorchMemEffAttention::AttentionBackwardKernel)", 8.0),
        ("triton_per_fused__to_copy_add_native_layer_norm_backward_view_30", 2.0),
        ("triton_per_fused__to_copy__unsafe_view_add_cat_expand_native_layer_norm_native_layer_no", 1.0),
        ("triton_tem_fused_mm_3", 1.0),
        ("void at::native::(anonymous namespace)::multi_tensor_apply_kernel<FusedAdam>", 1.0),
        ("Memcpy DtoD (Device -> Device)", 0.5),
        ("void at::native::vectorized_elementwise_kernel<4, at::native::FillFunctor<float>>", 0.25),
    ]
    assert tool.kernel_categories_ms(kernels) == {"matmul": 26.0, "attention": 8.0, "fused": 3.0, "optimizer": 1.0,
                                                  "copy": 0.5, "other": 0.25, "total": 38.75}


def test_same_training_compares_metrics_timings_aside(tmp_path):
    """tools/same_training.py: rows agree when every value but the timings is equal (NaN equal
    to NaN); a changed value, a missing key or a missing row is named."""
    same = load_tool("same_training")
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    rows = [{"iteration": 1, "episode_return": float("nan"), "time/update_s": 0.5, "fps/loop": 9.0},
            {"iteration": 2, "episode_return": 3.25, "ppo/kl": 0.01}]
    a.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    b.write_text("\n".join(json.dumps({**r, "time/update_s": 0.7, "fps/loop": 8.0}) for r in rows) + "\n")
    assert same.compare_metrics(a, b) == []
    b.write_text("\n".join(json.dumps(r) for r in [rows[0], {**rows[1], "ppo/kl": 0.011}]) + "\n")
    assert same.compare_metrics(a, b) == ["row 2 ppo/kl: 0.01 against 0.011"]
    b.write_text(json.dumps({k: v for k, v in rows[0].items() if k != "episode_return"}) + "\n")
    assert same.compare_metrics(a, b) == ["2 rows against 1", "row 1 episode_return: nan against None"]
    assert same.main([str(tmp_path)]) == 2  # not a checkout
