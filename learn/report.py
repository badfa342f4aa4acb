"""The run folder's results: best design (JSON, USD, gait HTML), plots and a summary.

Plots follow the paper's figures: the reward of designs sampled from the distribution over
training (mean and standard deviation, with dashed lines for baselines found in the run
folder's ``baselines.json``), and, when ``generalization.json`` exists, the universal
controller's return as a fraction of separately trained controllers'.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..files import write_atomic
from .evaluate import evaluate_designs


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
    if t0:
        ax.axvline(t0, color="grey", linestyle=":", label="T0: design updates start")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save_figure(fig, path)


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


def _save_figure(fig, path: Path) -> Path:
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue())
    return path


def write_design_outputs(ppo, grammar, design, env_config, run_dir: Path, *, device, sizes, terrain,
                         log=print) -> dict:
    """best_design.json, .usda and gait.html (one deterministic episode under ``ppo``) of ``design``.

    Returns the files written, by kind, relative to ``run_dir``.
    """
    _, trajectory = evaluate_designs(ppo, grammar, [design], env_config, device=device, episodes=1, record=0,
                                     sizes=sizes)
    files = {}
    design.save(run_dir / "best_design.json")
    files["design"] = "best_design.json"
    try:
        from ..engine import export_usd

        export_usd(design, run_dir / "best_design.usda")
        files["usd"] = "best_design.usda"
    except ImportError as e:  # usd-core missing (e.g. a bare GPU image)
        log(f"skipping USD export: {e}")
    try:
        from ..engine.viewer import write_html

        write_html(design, run_dir / "gait.html", trajectory=trajectory, terrain=terrain)
        files["gait"] = "gait.html"
    except ImportError as e:
        log(f"skipping the gait animation: {e}")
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


def write_run_outputs(coopt, run_dir: str | Path, log=print, interim: bool = False) -> dict:
    """Evaluate the distribution's top designs, save the best one and its gait, plots, summary.
    ``interim``: of a run stopped before its end (marked so; --resume writes the final ones)."""
    run_dir = Path(run_dir)
    cfg = coopt.cfg
    k = max(1, cfg.coopt.top_designs)
    top = coopt.builder.top_designs(coopt.dist, k, num_samples=max(512, 64 * k), generator=coopt.generator)
    greedy, greedy_log_prob = coopt.builder.most_likely_design(coopt.dist)
    candidates = [d for d, _, _ in top]
    if greedy.id not in {d.id for d in candidates}:
        candidates.append(greedy)
    probability = {d.id: p for d, p, _ in top}
    returns, _ = evaluate_designs(coopt.ppo, coopt.grammar, candidates, cfg.env, device=coopt.wp_device,
                                  episodes=cfg.run.eval_episodes, sizes=coopt.env.sizes)
    mean_returns = returns.mean(axis=1)
    best_index = int(np.nanargmax(mean_returns)) if np.isfinite(mean_returns).any() else 0
    best = candidates[best_index]
    files = write_design_outputs(coopt.ppo, coopt.grammar, best, cfg.env, run_dir, device=coopt.wp_device,
                                 sizes=coopt.env.sizes, terrain=coopt.env.terrain[0], log=log)
    lines = baseline_lines(run_dir)
    if plot_design_rewards(coopt.history, run_dir / "design_rewards.png", lines, cfg.coopt.t0 if not coopt.frozen_distribution else None):
        files["design_rewards_plot"] = "design_rewards.png"
    study_path = run_dir / "generalization.json"
    if study_path.exists() and plot_generalization(json.loads(study_path.read_text()), run_dir / "generalization.png"):
        files["generalization_plot"] = "generalization.png"

    entropy = coopt.history.entropies[-1][1] if coopt.history.entropies else coopt.dist.entropy(
        num_samples=512, generator=coopt.generator)
    summary = {
        "env_steps": coopt.env_steps,
        "iterations": coopt.iteration,
        "design_updates": coopt.design_updates,
        "converged": coopt.converged,
        "terrain": cfg.env.terrain,
        "grammar": cfg.grammar,
        "entropy": entropy,
        "most_likely_design": {"id": greedy.id, "greedy_log_prob": greedy_log_prob, "description": greedy.describe()},
        "best_design": {"id": best.id, "description": best.describe(), "return": _finite(mean_returns[best_index]),
                        "probability": probability.get(best.id)},
        "top_designs": [
            {"id": d.id, "probability": probability.get(d.id), "return": _finite(r), "description": d.describe()}
            for d, r in zip(candidates, mean_returns)
        ],
        "baselines": lines,
        "files": files,
        "interim": interim,
    }
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=1))
    write_atomic(run_dir / "summary.md", summary_markdown(summary))
    return summary


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def summary_markdown(s: dict) -> str:
    fmt = lambda x, spec=".3g": "n/a" if x is None else format(x, spec)  # noqa: E731
    out = [
        f"# nlimb run: {s['grammar']} on {s['terrain']}",
        "",
        *(["**Interim**: the run was stopped before its end; `--resume` completes it.", ""] if s.get("interim") else []),
        f"- env steps: {s['env_steps']:,} in {s['iterations']} iterations; design updates: {s['design_updates']}"
        f"{' (converged)' if s['converged'] else ''}",
        "- design distribution entropy (nats): " + ", ".join(f"{k} {v:.3g}" for k, v in s["entropy"].items()),
        f"- best design: `{s['best_design']['id']}`, return {fmt(s['best_design']['return'])}: {s['best_design']['description']}",
        f"- most likely design: `{s['most_likely_design']['id']}`: {s['most_likely_design']['description']}",
        "",
        "| design | probability | return | description |",
        "|---|---|---|---|",
    ]
    for d in s["top_designs"]:
        out.append(f"| `{d['id']}` | {fmt(d['probability'])} | {fmt(d['return'])} | {d['description']} |")
    if s["baselines"]:
        out += ["", "Baselines (best return): " + ", ".join(f"{k} {v:.3g}" for k, v in s["baselines"].items())]
    out += ["", "Files: " + ", ".join(f"{k}: `{v}`" for k, v in s["files"].items()), ""]
    return "\n".join(out)
