"""What a run folder gives back: honest metrics (distance, speed, walking, initial vs final),
the gait as GIF and animated USD, the design grid, the entropy plot, and the thread setup."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from learn_runs import EPISODE
from PIL import Image

from nlimb.engine import media
from nlimb.grammar import Design, load_grammar
from nlimb.learn import report
from nlimb.learn.evaluate import WALKING_SPEED, evaluate_episodes, initial_controller
from nlimb.threads import configure_threads, default_threads


def glide(m, frames=120, speed=0.6, dt=1 / 60):
    """The rest pose sliding along +x at ``speed`` [m/s]: (T, B, 7)."""
    traj = np.repeat(media.rest_poses(m)[None], frames, 0)
    traj[:, :, 0] += speed * dt * np.arange(frames)[:, None]
    return traj


@pytest.fixture(scope="module")
def design():
    g = load_grammar("hexapod")
    return next(d for d in (g.sample(seed=s) for s in range(100)) if d.morphology.num_dofs >= 12)


def tiny_config(grammar):
    from nlimb.learn.config import build_config

    return build_config(overrides={
        "grammar": str(grammar), "run": {"device": "cpu", "steps": 10_000, "seed": 5},
        "env": {"num_envs": 2, "max_episode_steps": 12, "terrain_count": 1},
        "model": {"embed_dim": 8, "ff_dim": 32, "terrain_hidden": 16, "head_hidden": 16},
        "ppo": {"num_steps": 8, "num_minibatches": 2}, "coopt": {"t0": 32, "resample_every": 8, "design_batch": 4},
    })


# ---- honest metrics --------------------------------------------------------------------------
def test_run_summary_gives_distance_speed_walking_and_the_gain(nlimb_run):
    summary = json.loads((nlimb_run / "summary.json").read_text())
    assert summary["interim"] is False and summary["env_steps"] == summary["steps_budget"]
    assert summary["wall_clock"]["training_s"] > 0 and summary["wall_clock"]["sessions"] == 1
    for row in [summary["best_design"], *summary["top_designs"]]:
        for stats in (row, row["initial"]):  # the initial controller's and the final one's
            assert set(stats) >= {"return", "forward_distance_m", "forward_speed_mps", "episode_length", "walking"}
            speed = stats["forward_speed_mps"]
            assert speed == pytest.approx(stats["forward_distance_m"] / stats["episode_s"])
            limit = EPISODE / 60  # the tiny runs' episode time limit [s]
            assert stats["walking"] == (stats["forward_distance_m"] > WALKING_SPEED * limit)
    mode = summary["mode_design"]
    assert mode["samples"] >= 256 and 0 < mode["probability"] <= 1
    assert mode["probability"] == max(d["probability"] for d in summary["top_designs"])
    assert summary["verdict"] and str(WALKING_SPEED) in summary["walking_rule"]
    assert {"gait.gif", "designs.png", "best_gait.usda", "design_entropy.png", "gait.html"} <= set(summary["files"].values())
    for name in summary["files"].values():
        assert (nlimb_run / name).exists(), name

    md = (nlimb_run / "summary.md").read_text()
    assert "![gait video](gait.gif)" in md and "![designs picture](designs.png)" in md
    assert "![design entropy plot](design_entropy.png)" in md and "best_gait.usda" in md
    assert "m/s" in md and "forward distance" in md and "wall-clock" in md
    # One format for returns throughout: one decimal, never an exponent.
    returns = re.findall(r"return (-?\d[\d.e+]*\d)", md) + [x for pair in re.findall(
        r"\| (-?\d[\d.e+]*\d) → (-?\d[\d.e+]*\d) \| (?:-?[\d.]+|n/a) m", md) for x in pair]
    assert len(returns) >= 3
    for r in returns:
        assert re.fullmatch(r"-?\d+\.\d", r), r

    best = json.loads((nlimb_run / "best_design.json").read_text())
    assert Design.load(nlimb_run / "best_design.json").id == best["id"] == summary["best_design"]["id"]
    assert best["interim"] is False and best["evaluation"]["forward_speed_mps"] == summary["best_design"]["forward_speed_mps"]
    assert set(best["gait_episode"]) >= {"return", "forward_distance_m", "forward_speed_mps", "episode_length"}


def test_verdict_says_plainly_when_nothing_walks():
    still = {"return": 1038.6, "forward_distance_m": 0.002, "forward_speed_mps": 0.0001, "episode_length": 1000.0,
             "walking": False}
    row = {**still, "id": "abc", "initial": dict(still, **{"return": 900.0})}
    text = report.verdict([row], row, 250_000)
    assert text.startswith("No design walks") and "did not teach a gait" in text and "250,000" in text
    assert "farthest 0.00 m" in text
    walker = {**row, "id": "def", "forward_speed_mps": 0.4, "forward_distance_m": 6.0, "walking": True}
    assert report.verdict([row, walker], row, 1).startswith("1 of 2 top designs walk, but not the best")
    assert report.verdict([walker], walker, 1).startswith("1 of 1 top designs walk; the best design")


def test_number_formats():
    assert report.fmt_speed(-0.0004) == "0.000 m/s" and report.fmt_speed(-0.02) == "-0.020 m/s"
    assert report.fmt_distance(-0.001) == "0.00 m" and report.fmt_return(1038.64) == "1038.6"
    assert report.fmt_return(None) == report.fmt_speed(None) == "n/a"


def test_training_wall_clock_sums_sessions(tmp_path):
    path = tmp_path / "metrics.jsonl"
    loops = [10.0, 20.0, 30.0, 5.0, 12.0]  # a resumed session restarts the loop clock
    path.write_text("".join(json.dumps({"iteration": i, "time/loop_s": s}) + "\n" for i, s in enumerate(loops))
                    + '{"iteration": 9, "time/lo')  # a line a kill cut short
    assert report.training_wall_clock(path) == (42.0, 2)
    assert report.training_wall_clock(tmp_path / "none.jsonl") == (None, 0)


def test_episode_distance_is_the_roots_travel_and_initial_controller_is_the_runs(small_grammar):
    from nlimb.learn.coopt import CoOptimizer

    cfg = tiny_config(small_grammar)
    coopt = CoOptimizer(cfg)
    rebuilt = initial_controller(cfg, coopt.env.sizes, coopt.device)
    state = torch.get_rng_state()
    for k, v in coopt.ppo.state_dict().items():  # the run's controller at iteration 0
        if torch.is_tensor(v):
            assert torch.equal(v, rebuilt.state_dict()[k]), k
    assert torch.equal(torch.get_rng_state(), state)  # and the global generator is left alone
    designs = coopt.env.designs[:2]
    result = evaluate_episodes(coopt.ppo, coopt.grammar, designs, cfg.env, device="cpu", episodes=2, record=0,
                               sizes=coopt.env.sizes)
    assert result.returns.shape == result.distance.shape == result.length.shape == (2, 2)
    traj = result.trajectory
    # The root's travel up to the episode's last step (the trajectory starts one step in).
    assert len(traj) == result.length[0, 0] - 1
    assert result.distance[0, 0] == pytest.approx(traj[-1, 0, 0] - coopt.env.terrain.spawn_xy[0], abs=1e-5)
    np.testing.assert_allclose(result.speed, result.distance / (result.length * cfg.env.sim.control_dt))
    # Walking is judged over the whole time limit: a short fast lunge is not a gait.
    assert result.time_limit_s == pytest.approx(12 / 60)
    result.distance[0] = 0.5 * WALKING_SPEED * result.time_limit_s
    result.length[0] = 1  # an episode that ended at once: fast, but not far
    assert result.design_stats(0)["forward_speed_mps"] > WALKING_SPEED and not result.design_stats(0)["walking"]
    result.distance[0] = 1.5 * WALKING_SPEED * result.time_limit_s
    assert result.design_stats(0)["walking"]


def test_interim_outputs_are_marked_and_progress_is_printed(small_grammar, tmp_path, monkeypatch):
    from nlimb.learn.coopt import CoOptimizer

    monkeypatch.setattr(report, "MODE_SAMPLES", 64)
    cfg = tiny_config(small_grammar)
    cfg.coopt.top_designs = 2
    cfg.run.eval_episodes = 1
    coopt = CoOptimizer(cfg)
    coopt.run_iteration()
    lines = []
    summary = report.write_run_outputs(coopt, tmp_path, log=lines.append, interim=True)
    assert summary["interim"] is True and json.loads((tmp_path / "best_design.json").read_text())["interim"] is True
    assert "**Interim results**" in (tmp_path / "summary.md").read_text()
    assert len(lines) >= 5 and all(line.startswith("nlimb-train: outputs: ") for line in lines)
    assert re.search(r"\[\d+ s\]$", lines[-1])


# ---- pictures and clips ---------------------------------------------------------------------
def robot_columns(frame: Image.Image) -> np.ndarray:
    """Columns of the frame's robot pixels (saturated colours: the ground and sky are greyish)."""
    rgb = np.asarray(frame.convert("RGB"), float)
    saturated = rgb.max(-1) - rgb.min(-1) > 60
    saturated[:60] = False  # the caption
    return np.nonzero(saturated)[1]


def test_gait_gif_follows_the_robot(design, tmp_path):
    traj = glide(design.morphology, frames=240)  # 2.4 m in 4 s
    path = media.write_gait_gif(design, traj, tmp_path / "gait.gif", control_dt=1 / 60, caption=["design x"],
                                max_frames=40)
    gif = Image.open(path)
    assert gif.n_frames == 40 and gif.size == (400, 300)
    assert gif.info["duration"] == pytest.approx(1000 * 6 / 60, abs=10)  # real time: every 6th step
    centres = []
    for k in (0, gif.n_frames - 1):
        gif.seek(k)
        centres.append(robot_columns(gif).mean())
    # 2.4 m is far more than the view's width at this scale; the robot stays in the middle.
    assert abs(centres[1] - centres[0]) < 20 and abs(centres[0] - 200) < 60
    with pytest.raises(ValueError, match="shape"):
        media.write_gait_gif(design, traj[:, :-1], tmp_path / "bad.gif", control_dt=1 / 60)
    assert not (tmp_path / "bad.gif").exists()


def test_design_grid_has_a_tile_per_design(tmp_path):
    g = load_grammar("hexapod")
    designs = [g.sample(seed=s) for s in range(4)]
    path = media.write_design_grid(designs, [[d.id] for d in designs], tmp_path / "designs.png", columns=3,
                                   tile=(200, 150))
    sheet = Image.open(path)
    assert sheet.size == (600, 300)
    for k in range(4):  # every tile shows a robot; the empty sixth is blank
        tile = sheet.crop(((k % 3) * 200, (k // 3) * 150, (k % 3 + 1) * 200, (k // 3 + 1) * 150))
        assert len(robot_columns(tile)) > 50
    assert len(robot_columns(sheet.crop((400, 150, 600, 300)))) == 0


def test_heightfield_gaps_show_dark(tmp_path, design):
    heights = np.zeros((200, 200))
    heights[:, :] = -2.0  # all a gap: the ground is drawn darker than flat ground
    dark = np.asarray(media.render_frame(design, terrain=(heights, 0.05, (-5.0, -5.0))), float)
    flat = np.asarray(media.render_frame(design), float)
    assert dark[-40:].mean() < flat[-40:].mean() - 40


def test_animated_usd_has_time_samples(design, tmp_path):
    pxr = pytest.importorskip("pxr")
    from nlimb.engine.usd_gait import GROUND_PATH, write_gait_usd

    m = design.morphology
    traj = glide(m, frames=90)
    path = write_gait_usd(design, traj, tmp_path / "best_gait.usda", control_dt=1 / 60, max_frames=45)
    stage = pxr.Usd.Stage.Open(str(path))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (0, 44, 30)
    prims = {int(p.GetAttribute("nlimb:bodyIndex").Get()): p for p in stage.GetPrimAtPath("/World/Robot").GetChildren()
             if p.GetAttribute("nlimb:bodyIndex").HasValue()}
    assert sorted(prims) == list(range(m.num_bodies))
    for b in (0, m.num_bodies - 1):
        xf = pxr.UsdGeom.Xformable(prims[b])
        for t in (0, 20, 44):
            np.testing.assert_allclose(xf.ComputeLocalToWorldTransform(t).ExtractTranslation(), traj[2 * t, b, :3],
                                       atol=1e-6)
    ground = pxr.UsdGeom.Mesh(stage.GetPrimAtPath(GROUND_PATH))
    xs = [p[0] for p in ground.GetPointsAttr().Get()]
    assert min(xs) < traj[..., 0].min() and max(xs) > traj[..., 0].max()
    with pytest.raises(ValueError, match=".usda"):
        write_gait_usd(design, traj, tmp_path / "g.usdc", control_dt=1 / 60)


def test_entropy_plot_reads_dist_entropy_from_metrics(tmp_path):
    from nlimb.learn.coopt import History

    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("".join(json.dumps({"env_steps": s, "design/dist_entropy": 30.0 - s / 100}) + "\n"
                               for s in (32, 64, 96)))
    assert report.plot_design_entropy(metrics, History(), tmp_path / "e.png", t0=50) == tmp_path / "e.png"
    assert Image.open(tmp_path / "e.png").size[0] > 300
    # No such key and no estimates: no plot.
    assert report.plot_design_entropy(tmp_path / "none.jsonl", History(), tmp_path / "f.png") is None


# ---- threads ---------------------------------------------------------------------------------
def test_thread_setup(monkeypatch):
    assert default_threads(2) == 1 and default_threads(1) == 1 and default_threads(6) == 3 and default_threads(64) == 4
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("NLIMB_THREADS", "2")
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        assert configure_threads() == 2 and torch.get_num_threads() == 2
        import os

        assert os.environ["OMP_NUM_THREADS"] == "1"  # for spawned workers
        assert configure_threads(1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_resample_logs_how_much_of_the_padding_the_designs_fill(small_grammar):
    """design/body_slot_fill and dof_slot_fill: the new designs' share of the padded slots."""
    from nlimb.learn.coopt import CoOptimizer

    coopt = CoOptimizer(tiny_config(small_grammar))
    out = coopt.resample()
    bodies = sum(d.morphology.num_bodies for d in coopt.env.designs) / coopt.obs["body_mask"].numel()
    assert 0.0 < out["design/body_slot_fill"] <= 1.0 and 0.0 < out["design/dof_slot_fill"] <= 1.0
    assert out["design/body_slot_fill"] == pytest.approx(float(coopt.obs["body_mask"].float().mean()))
    assert out["design/body_slot_fill"] == pytest.approx(bodies)
    assert out["design/dof_slot_fill"] == pytest.approx(float(coopt.obs["dof_mask"].float().mean()))
