"""Compare training runs: the loop's clock and the learning curves, side by side.

    python tools/compare_runs.py plain=runs/a packed=runs/b --plot curves.png --out compare.json

Each argument is LABEL=PATH, PATH a run folder (its metrics.jsonl, and summary.json for the best
design's return where the run finished) or a metrics.jsonl itself. For each run it prints and
writes:
- the loop's clock: env steps per second of ``time/loop_s`` (checkpoints, logging and design
  resamples included), the median over iterations 2 to the end, and the mean over them;
- the first iteration's loop time (compiles and graph captures);
- the medians of the iteration's parts (``time/rollout_s``, ``time/update_s``);
- the mean return of designs sampled from the distribution at the last design update
  (``design/return_mean`` and ``_std``) and the best design's return from the summary.

The plot puts every run's mean-return curve in one figure: the envs' mean episode return at each
iteration, and the sampled designs' mean and standard deviation at each design update (paper
Fig. 5). A resumed run's clock restarts in each session; an iteration whose clock went backwards
starts a session and is left out of the rates, as the session's first iteration is.
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
from pathlib import Path

from matplotlib.figure import Figure  # no pyplot: a figure for a file only, no backend or window

from nlimb.files import write_atomic
from nlimb.learn.logger import read_metrics

EXIT_BAD_INPUT = 2


class InputError(Exception):
    pass


def parse_run(arg: str) -> tuple[str, Path, Path | None]:
    """LABEL=PATH -> (label, metrics.jsonl, summary.json or None)."""
    label, sep, path = arg.partition("=")
    if not sep or not label or not path:
        raise InputError(f"{arg!r}: expected LABEL=PATH (a run folder or its metrics.jsonl)")
    path = Path(path)
    metrics = path / "metrics.jsonl" if path.is_dir() else path
    if not metrics.is_file():
        raise InputError(f"{label}: no metrics.jsonl at {metrics}")
    summary = metrics.parent / "summary.json"
    return label, metrics, summary if summary.is_file() else None


def loop_clock(rows: list[dict]) -> dict:
    """Rates on the loop's clock over every iteration after its session's first."""
    rates, steps, seconds = [], 0, 0.0
    for before, after in zip(rows, rows[1:]):
        dt = after["time/loop_s"] - before["time/loop_s"]
        if dt <= 0:  # a resumed session's clock starts again
            continue
        ds = after["env_steps"] - before["env_steps"]
        rates.append(ds / dt)
        steps, seconds = steps + ds, seconds + dt
    return {
        "median_env_steps_per_s": statistics.median(rates) if rates else None,
        "mean_env_steps_per_s": steps / seconds if seconds else None,
        "iterations_timed": len(rates),
    }


def median_of(rows: list[dict], key: str) -> float | None:
    values = [m[key] for m in rows[1:] if isinstance(m.get(key), (int, float))]
    return statistics.median(values) if values else None


def summarise(label: str, metrics_path: Path, summary_path: Path | None) -> dict:
    rows = [m for m in read_metrics(metrics_path) if "env_steps" in m and "time/loop_s" in m]
    if len(rows) < 2:
        raise InputError(f"{label}: {metrics_path} has {len(rows)} timed iteration(s); a rate needs 2 or more")
    design = [m for m in rows if "design/return_mean" in m]
    best = None
    if summary_path is not None:
        best = (json.loads(summary_path.read_text()).get("best_design") or {}).get("return")
    return {
        "label": label,
        "metrics": str(metrics_path),
        "iterations": len(rows),
        "env_steps": rows[-1]["env_steps"],
        "first_iteration_loop_s": rows[0]["time/loop_s"],
        "loop_clock": loop_clock(rows),
        "median_rollout_s": median_of(rows, "time/rollout_s"),
        "median_update_s": median_of(rows, "time/update_s"),
        "last_design_return": ({"env_steps": design[-1]["env_steps"], "mean": design[-1]["design/return_mean"],
                                "std": design[-1].get("design/return_std")} if design else None),
        "best_design_return": best,
        "curve": {
            "env_steps": [m["env_steps"] for m in rows],
            "episode_return": [m.get("episode_return") for m in rows],
            "design_env_steps": [m["env_steps"] for m in design],
            "design_return_mean": [m["design/return_mean"] for m in design],
            "design_return_std": [m.get("design/return_std") or 0.0 for m in design],
        },
    }


def table(runs: list[dict]) -> str:
    def num(x, fmt="{:,.0f}"):
        return "-" if x is None else fmt.format(x)

    lines = ["| run | iterations | loop clock, median (env-steps/s) | mean after the first | first iteration | "
             "rollout / update (median s) | sampled designs' return (last update) | best design's return |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in runs:
        last = r["last_design_return"]
        sampled = "-" if last is None else f"{last['mean']:,.0f} ± {last['std'] or 0:,.0f}"
        lines.append(
            f"| {r['label']} | {r['iterations']} | {num(r['loop_clock']['median_env_steps_per_s'])} | "
            f"{num(r['loop_clock']['mean_env_steps_per_s'])} | {r['first_iteration_loop_s']:.1f} s | "
            f"{num(r['median_rollout_s'], '{:.3f}')} / {num(r['median_update_s'], '{:.3f}')} | "
            f"{sampled} | "
            f"{num(r['best_design_return'])} |")
    return "\n".join(lines)


def plot(runs: list[dict], path: Path, title: str) -> None:
    fig = Figure(figsize=(7, 4), dpi=120)
    ax = fig.subplots()
    # Each run's error bars a little to the side, so overlapping bands stay readable.
    shift = 0.004 * max(r["env_steps"] for r in runs)
    for k, r in enumerate(runs):
        c = r["curve"]
        best = "" if r["best_design_return"] is None else f", best design {r['best_design_return']:,.0f}"
        ax.plot(c["env_steps"], c["episode_return"], color=f"C{k}", linewidth=0.8, alpha=0.6,
                label=f"{r['label']}: envs' mean episode return")
        if c["design_env_steps"]:
            mean, std = c["design_return_mean"], c["design_return_std"]
            ax.errorbar([x + k * shift for x in c["design_env_steps"]], mean, yerr=std, color=f"C{k}", marker="o", markersize=4,
                        capsize=3, linewidth=1.6, label=f"{r['label']}: sampled designs, mean ± std{best}")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    write_atomic(path, buffer.getvalue())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=PATH")
    p.add_argument("--plot", help="PNG of the runs' mean-return curves in one figure")
    p.add_argument("--title", default="mean return over training")
    p.add_argument("--out", help="JSON of the figures and curves")
    args = p.parse_args(argv)
    try:
        parsed = [parse_run(a) for a in args.runs]
        labels = [label for label, _, _ in parsed]
        if len(set(labels)) != len(labels):
            raise InputError(f"labels must differ, got {', '.join(labels)}")
        runs = [summarise(*run) for run in parsed]
    except (InputError, json.JSONDecodeError) as e:
        print(f"compare_runs: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(table(runs))
    if args.plot:
        plot(runs, Path(args.plot), args.title)
        print(f"wrote {args.plot}")
    if args.out:
        write_atomic(Path(args.out), json.dumps({"runs": runs}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
