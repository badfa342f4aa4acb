"""The run folder's results: best design (JSON, USD), its gait (HTML, GIF, animated USD),
pictures of the top designs, plots and a summary that says whether anything walks.

Plots follow the paper's figures: the reward of designs sampled from the distribution over
training (mean and standard deviation, with dashed lines for baselines found in the run
folder's ``baselines.json``), and, when ``generalization.json`` exists, the universal
controller's return as a fraction of separately trained controllers'.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import numpy as np

from ..engine.media import write_design_grid, write_gait_gif
from ..engine.usd_gait import write_gait_usd
from ..files import write_atomic
from .evaluate import WALKING_SPEED, evaluate_controllers, evaluate_episodes, initial_controller
from .logger import read_metrics


def plot_design_rewards(history, path: Path, baselines: dict | None = None, t0: int | None = None) -> Path | None:
    """Figure: reward of sampled designs over training (paper Fig. 5), PNG, atomically."""
    if not history.design_rewards:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, mean, std, _ = (np.array(v) for v in zip(*history.design_rewards))
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(steps, mean, color="C0", label="N-LIMB: designs sampled from p_phi")
    ax.fill_between(steps, mean - std, mean + std, color="C0", alpha=0.25)
    for k, (name, value) in enumerate((baselines or {}).items()):
        ax.axhline(value, color=f"C{k + 1}", linestyle="--", label=name)
    return _save_over_steps(fig, ax, path, t0, "episode return")


def plot_generalization(study: dict, path: Path) -> Path | None:
    """Figure: universal controller's return / separately trained controllers' (paper Fig. 6)."""
    points = study.get("checkpoints") or []
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [p["env_steps"] for p in points]
    # None: no design had a positive separately trained return to compare with; no bar.
    frac = [np.nan if p["fraction"] is None else p["fraction"] for p in points]
    if np.isnan(frac).all():
        return None
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    ax.bar([str(s) for s in steps], frac, color="C0")
    if study.get("t0"):
        ax.set_title(f"design updates start at {study['t0']:,} steps", fontsize=8)
    ax.set_xlabel("environment steps of the universal controller")
    ax.set_ylabel("fraction of separately trained return")
    ax.set_ylim(min(0.0, np.nanmin(frac) * 1.1), max(1.0, np.nanmax(frac) * 1.1))
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save_figure(fig, path)


def plot_design_entropy(metrics_path: Path, history, path: Path, t0: int | None = None) -> Path | None:
    """Figure: the design distribution's own entropy over training (``design/dist_entropy`` in
    metrics.jsonl; the checkpointed estimates where a run logged none), PNG, atomically."""
    points = [(m["env_steps"], m["design/dist_entropy"]) for m in read_metrics(metrics_path)
              if isinstance(m.get("design/dist_entropy"), (int, float))]
    if not points:
        points = [(step, e["derivation"]) for step, e in history.entropies if "derivation" in e]
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, values = zip(*sorted(points))
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(steps, values, marker="o", markersize=3, color="C0", label="entropy of p_phi (derivation, nats)")
    return _save_over_steps(fig, ax, path, t0, "entropy [nats]")


def _save_over_steps(fig, ax, path: Path, t0: int | None, ylabel: str) -> Path:
    """A figure over env steps, finished (T0 marked, labels, legend, grid) and saved."""
    if t0:
        ax.axvline(t0, color="grey", linestyle=":", label="T0: design updates start")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save_figure(fig, path)


def _save_figure(fig, path: Path) -> Path:
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue())
    return path


def write_design_outputs(ppo, grammar, design, env_config, run_dir: Path, *, device, sizes, terrain,
                         log=print, extra: dict | None = None, recorded: tuple | None = None) -> dict:
    """The outputs of ``design`` under ``ppo`` from one recorded deterministic episode:
    best_design.json (with that episode's return, distance, speed and length, and ``extra``),
    .usda, gait.html, gait.gif and best_gait.usda (animated). ``recorded``: ``(Evaluation, i)``
    where design ``i`` of that evaluation is ``design``, its first episode recorded under
    ``ppo``; else the episode is run here.

    Returns the files written, by kind, relative to ``run_dir``.
    """
    if recorded is None:
        recorded = evaluate_episodes(ppo, grammar, [design], env_config, device=device, episodes=1, record=0,
                                     sizes=sizes), 0
    episode, index = recorded
    stats = episode.design_stats(index, episode=0)
    files = {}
    record = {**json.loads(design.to_json()), **(extra or {}), "gait_episode": stats, "walking_rule": WALKING_RULE}
    write_atomic(run_dir / "best_design.json", json.dumps(record, indent=1))
    files["design"] = "best_design.json"
    caption = [f"design {design.id}",
               f"return {fmt_return(stats['return'])}   speed {fmt_speed(stats['forward_speed_mps'])}"
               f"{'' if stats['walking'] else '   (not walking)'}"]
    traj = episode.trajectories.get(index)
    try:
        from ..engine import export_usd

        export_usd(design, run_dir / "best_design.usda")
        files["usd"] = "best_design.usda"
        if traj is not None:
            write_gait_usd(design, traj, run_dir / "best_gait.usda", control_dt=episode.control_dt)
            files["gait_usd"] = "best_gait.usda"
    except ImportError as e:  # usd-core missing (e.g. a bare GPU image)
        log(f"skipping USD export: {e}")
    try:
        from ..engine.viewer import write_html

        write_html(design, run_dir / "gait.html", trajectory=traj, terrain=terrain, caption=caption,
                   title=f"nlimb design {design.id}")
        files["gait"] = "gait.html"
    except ImportError as e:
        log(f"skipping the gait animation: {e}")
    if traj is not None:
        write_gait_gif(design, traj, run_dir / "gait.gif", control_dt=episode.control_dt, caption=caption,
                       terrain=terrain)
        files["gait_video"] = "gait.gif"
    return files


def baseline_lines(run_dir: Path) -> dict:
    """{name: best return} of the baselines recorded in the run folder's baselines.json."""
    path = Path(run_dir) / "baselines.json"
    baselines = json.loads(path.read_text()) if path.exists() else {}
    return {name: b["best_return"] for name, b in baselines.items() if isinstance(b, dict) and "best_return" in b}


def merge_baseline(run_dir: str | Path, name: str, result: dict) -> dict:
    """Record a baseline's result in an N-LIMB run folder and redraw what shows it.

    ``run_dir/baselines.json`` gets ``result`` under ``name`` (read, update and atomic rewrite
    under a lock, so baselines finishing together both land); then the reward plot gets its
    dashed line and summary.json/.md their baselines entry. Returns the merged baselines.json.
    """
    import fcntl

    from .checkpoint import list_checkpoints, load_checkpoint
    from .config import load_toml

    run_dir = Path(run_dir)
    path = run_dir / "baselines.json"
    with open(run_dir / ".baselines.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        merged = json.loads(path.read_text()) if path.exists() else {}
        merged[name] = result
        write_atomic(path, json.dumps(merged, indent=1))
    lines = baseline_lines(run_dir)
    if list_checkpoints(run_dir):  # the run's reward history is in its checkpoints
        t0 = load_toml(run_dir / "config.toml").get("coopt", {}).get("t0")
        plot_design_rewards(load_checkpoint(run_dir)["history"], run_dir / "design_rewards.png", lines, t0)
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        summary["baselines"] = lines
        write_atomic(summary_path, json.dumps(summary, indent=1))
        write_atomic(run_dir / "summary.md", summary_markdown(summary))
    return merged


def write_run_outputs(coopt, run_dir: str | Path, log=None, interim: bool = False) -> dict:
    """Evaluate the distribution's top designs with the initial and the final controller; save
    the best one, its gait (HTML, GIF, animated USD), the pictures, the plots and the summary.

    ``interim``: the run stopped before its budget (a signal); the outputs say so, and a
    resumed run that finishes writes them again. Prints a line as each stage starts.
    """
    run_dir = Path(run_dir)
    cfg = coopt.cfg
    start = time.perf_counter()
    say = log or functools.partial(print, flush=True)

    def progress(message):
        say(f"nlimb-train: outputs: {message} [{time.perf_counter() - start:.0f} s]")

    k = max(1, cfg.coopt.top_designs)
    # Many samples, but not more than the run's scale pays for (a 4-env test run gets 256).
    samples = max(64 * k, min(MODE_SAMPLES, 64 * coopt.envs_total))
    progress(f"sampling {samples:,} designs for the most probable ones")
    top = coopt.builder.top_designs(coopt.dist, k, num_samples=samples, generator=coopt.generator)
    candidates = [d for d, _, _ in top]
    probability = {d.id: p for d, p, _ in top}
    episodes = cfg.run.eval_episodes
    # One batch for both controllers: on a CPU the per-step cost, not the env count, dominates.
    progress(f"evaluating {len(candidates)} designs x {episodes} episodes with the final controller and the "
             "initial one (rebuilt from the run's seed), recording each design's first episode")
    final, initial = evaluate_controllers(
        [coopt.ppo, initial_controller(cfg, coopt.env.sizes, coopt.device)], coopt.grammar, candidates, cfg.env,
        device=coopt.wp_device, episodes=episodes, record=range(len(candidates)), sizes=coopt.env.sizes)
    mean_returns = final.returns.mean(axis=1)
    best_index = int(np.nanargmax(mean_returns)) if np.isfinite(mean_returns).any() else 0
    best = candidates[best_index]
    rows = [{"id": d.id, "probability": probability.get(d.id), "description": d.describe(),
             **final.design_stats(i), "initial": initial.design_stats(i)} for i, d in enumerate(candidates)]
    best_row = rows[best_index]
    mode_design, mode_probability, _ = top[0]
    entropy = coopt.history.entropies[-1][1] if coopt.history.entropies else coopt.dist.entropy(
        num_samples=512, generator=coopt.generator)
    progress(f"writing the gait of the best design {best.id} (HTML, GIF, animated USD)")
    files = write_design_outputs(coopt.ppo, coopt.grammar, best, cfg.env, run_dir, device=coopt.wp_device,
                                 sizes=coopt.env.sizes, log=say,
                                 terrain=coopt.env.terrain[best_index * episodes % coopt.env.terrain.count],  # its env's
                                 extra={"interim": interim, "evaluation": best_row, "env_steps": coopt.env_steps},
                                 recorded=(final, best_index))
    progress("drawing the designs and the plots")
    write_design_grid(candidates, [_design_caption(i, r) for i, r in enumerate(rows)], run_dir / "designs.png")
    files["designs_picture"] = "designs.png"
    lines = baseline_lines(run_dir)
    t0 = cfg.coopt.t0 if not coopt.frozen_distribution else None
    if plot_design_rewards(coopt.history, run_dir / "design_rewards.png", lines, t0):
        files["design_rewards_plot"] = "design_rewards.png"
    if plot_design_entropy(run_dir / "metrics.jsonl", coopt.history, run_dir / "design_entropy.png", t0):
        files["design_entropy_plot"] = "design_entropy.png"
    study_path = run_dir / "generalization.json"
    if study_path.exists() and plot_generalization(json.loads(study_path.read_text()), run_dir / "generalization.png"):
        files["generalization_plot"] = "generalization.png"
    training_s, sessions = training_wall_clock(run_dir / "metrics.jsonl")
    summary = {
        "interim": interim,
        "env_steps": coopt.env_steps,
        "steps_budget": cfg.run.steps,
        "iterations": coopt.iteration,
        "design_updates": coopt.design_updates,
        "converged": coopt.converged,
        "terrain": cfg.env.terrain,
        "grammar": cfg.grammar,
        "wall_clock": {"training_s": training_s, "sessions": sessions,
                       "outputs_s": round(time.perf_counter() - start, 1)},
        "entropy": entropy,
        "walking_rule": WALKING_RULE,
        "eval_episodes": episodes,
        "mode_design": {"id": mode_design.id, "probability": mode_probability, "samples": samples,
                        "description": mode_design.describe()},
        "best_design": best_row,
        "top_designs": rows,
        "verdict": verdict(rows, best_row, coopt.env_steps),
        "baselines": lines,
        "files": files,
    }
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=1))
    write_atomic(run_dir / "summary.md", summary_markdown(summary))
    progress(f"wrote summary.md and {len(files)} other files")
    return summary


WALKING_RULE = (f"walking: the root travels forward (+x) more than {WALKING_SPEED} m/s x the episode time limit "
                "in a deterministic episode (a fall within seconds does not count, however fast)")
MODE_SAMPLES = 1024  # designs sampled to find the most probable ones


def verdict(rows: list, best: dict, env_steps: int) -> str:
    """One plain sentence or two: does anything walk, and did training help the best design."""
    walkers = [r for r in rows if r["walking"]]
    gain = (f"Under the initial controller the best design scored {fmt_return(best['initial']['return'])} "
            f"at {fmt_speed(best['initial']['forward_speed_mps'])}; now {fmt_return(best['return'])} "
            f"at {fmt_speed(best['forward_speed_mps'])}.")
    if not walkers:
        fastest = max((r["forward_speed_mps"] for r in rows if r["forward_speed_mps"] is not None), default=None)
        farthest = max((r["forward_distance_m"] for r in rows if r["forward_distance_m"] is not None), default=None)
        return (f"No design walks: none of the top designs keeps moving forward at {WALKING_SPEED} m/s over an "
                f"episode (farthest {fmt_distance(farthest)}, fastest {fmt_speed(fastest)} before its episode "
                f"ended). {env_steps:,} env steps did not teach a gait; the returns come from staying upright. "
                f"Train longer (--steps) or on a GPU. {gain}")
    travel = (f"travels {fmt_distance(best['forward_distance_m'])} forward at {fmt_speed(best['forward_speed_mps'])}")
    if best["walking"]:
        return f"{len(walkers)} of {len(rows)} top designs walk; the best design (by return) {travel}. {gain}"
    return (f"{len(walkers)} of {len(rows)} top designs walk, but not the best design by return, which only {travel} "
            f"(the fastest: {max(walkers, key=lambda r: r['forward_speed_mps'])['id']} at "
            f"{fmt_speed(max(r['forward_speed_mps'] for r in walkers))}). {gain}")


def fmt_return(x) -> str:
    return "n/a" if x is None else f"{x:.1f}"


def fmt_speed(x) -> str:
    return "n/a" if x is None else f"{_unsigned_zero(x, 3)} m/s"


def fmt_distance(x) -> str:
    return "n/a" if x is None else f"{_unsigned_zero(x, 2)} m"


def _unsigned_zero(x: float, digits: int) -> str:
    """``x`` to ``digits`` decimals, with no minus sign on a value that rounds to zero."""
    text = f"{x:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def fmt_probability(x) -> str:
    return "n/a" if x is None else f"{x:.4f}"


def _design_caption(i: int, row: dict) -> list[str]:
    return [f"#{i + 1} {row['id']}  p {fmt_probability(row['probability'])}",
            f"return {fmt_return(row['return'])}  {fmt_speed(row['forward_speed_mps'])}"
            f"{'  walking' if row['walking'] else ''}"]


def training_wall_clock(metrics_path: Path) -> tuple[float | None, int]:
    """(seconds, sessions) of training loop time in metrics.jsonl: each session's last
    ``time/loop_s`` (it restarts from 0 in a resumed session), summed."""
    total, last, sessions = 0.0, None, 0
    for m in read_metrics(metrics_path):
        loop_s = m.get("time/loop_s")
        if loop_s is None:
            continue
        if last is None or loop_s < last:
            total += last or 0.0
            sessions += 1
        last = loop_s
    return (round(total + (last or 0.0), 1) if sessions else None), sessions


def summary_markdown(s: dict) -> str:
    """summary.md: one format per quantity throughout (returns .1f, speeds m/s .3f, distances m .2f)."""
    wall = s["wall_clock"]
    training = "n/a" if wall["training_s"] is None else f"{wall['training_s'] / 60:.1f} min"
    best, mode = s["best_design"], s["mode_design"]
    out = [f"# nlimb run: {s['grammar']} on {s['terrain']}", ""]
    if s["interim"]:
        out += [f"**Interim results**: the run stopped at {s['env_steps']:,} of {s['steps_budget']:,} env steps. "
                "`nlimb-train --resume` on this folder finishes it and writes them again.", ""]
    out += [
        f"**{s['verdict']}**",
        "",
        f"- env steps: {s['env_steps']:,} of {s['steps_budget']:,} in {s['iterations']} iterations; design updates: "
        f"{s['design_updates']}{' (converged)' if s['converged'] else ''}",
        f"- wall-clock: training loop {training} over {wall['sessions']} session(s); these outputs "
        f"{wall['outputs_s']:.0f} s",
        "- design distribution entropy (nats): " + ", ".join(f"{k} {v:.2f}" for k, v in s["entropy"].items()),
        f"- best design `{best['id']}`: return {fmt_return(best['return'])}, "
        f"{fmt_distance(best['forward_distance_m'])} forward at {fmt_speed(best['forward_speed_mps'])} over "
        f"{_fmt_length(best['episode_length'])} steps{' (walking)' if best['walking'] else ' (not walking)'}: "
        f"{best['description']}",
        f"- most probable design (mode among {mode['samples']:,} samples) `{mode['id']}`, probability "
        f"{fmt_probability(mode['probability'])}: {mode['description']}",
        f"- {s['walking_rule']}; each design evaluated over {s['eval_episodes']} deterministic episode(s) with "
        "the initial controller (before training) and the final one",
        "",
        "| design | probability | return initial → final | forward distance | forward speed | episode steps "
        "| walking | description |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d in s["top_designs"]:
        i = d["initial"]
        out.append(f"| `{d['id']}` | {fmt_probability(d['probability'])} | {fmt_return(i['return'])} → "
                   f"{fmt_return(d['return'])} | {fmt_distance(i['forward_distance_m'])} → "
                   f"{fmt_distance(d['forward_distance_m'])} | {fmt_speed(i['forward_speed_mps'])} → "
                   f"{fmt_speed(d['forward_speed_mps'])} | {_fmt_length(i['episode_length'])} → "
                   f"{_fmt_length(d['episode_length'])} | {'yes' if d['walking'] else 'no'} | {d['description']} |")
    if s["baselines"]:
        out += ["", "Baselines (best return): " + ", ".join(f"{k} {fmt_return(v)}" for k, v in s["baselines"].items())]
    files = s["files"]
    out.append("")
    for kind in ("gait_video", "designs_picture", "design_rewards_plot", "design_entropy_plot", "generalization_plot"):
        if kind in files:
            out += [f"![{kind.replace('_', ' ')}]({files[kind]})", ""]
    out += ["Files: " + ", ".join(f"{k}: [`{v}`]({v})" for k, v in files.items()), ""]
    return "\n".join(out)


def _fmt_length(x) -> str:
    return "n/a" if x is None else f"{x:.0f}"
