"""``nlimb-train``: co-optimise robot designs and one universal controller (N-LIMB).

Without a GPU the default is a small CPU run that finishes in minutes; with one, a single-GPU
run. Presets cover the paper's three experiments. Everything goes into the run folder:

    config.toml         the resolved configuration
    metrics.jsonl       one line of metrics per iteration
    tb/                 TensorBoard logs (every loss, return, reward term, timing)
    checkpoints/        written atomically every run.checkpoint_every iterations
    best_design.json    the best design found, and .usda of it
    gait.html           its gait, a self-contained meshcat animation
    design_rewards.png  reward of sampled designs over training
    summary.json / .md  top designs with probabilities and returns
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path

from ..files import write_atomic
from .config import ConfigError, TrainConfig, build_config, load_toml, preset_names, set_dotted, to_toml

EXIT_BAD_INPUT = 2


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nlimb-train",
        description="Co-optimise legged-robot designs from a graph grammar and one universal transformer "
        "controller (N-LIMB). Writes checkpoints, logs, the best design (JSON, USD), its gait (HTML), "
        "plots and a summary into the run folder.",
        epilog="Precedence: defaults < --preset < --config < the options above < --set. "
        "Examples: nlimb-train  (small CPU run) | nlimb-train --preset paper-gaps --out runs/gaps | "
        "nlimb-train --resume runs/gaps",
    )
    p.add_argument("--config", metavar="FILE", action="append", default=[], help="TOML config file (may repeat)")
    p.add_argument("--preset", choices=preset_names(), help="a shipped configuration (default: cpu without a GPU, gpu with one)")
    p.add_argument("--terrain", metavar="KIND", help="flat, gaps, walls, or a .npy/.png heightfield path")
    p.add_argument("--grammar", metavar="NAME_OR_FILE", help="grammar name (hexapod) or a grammar TOML file")
    p.add_argument("--envs", type=int, metavar="N", help="parallel environments")
    p.add_argument("--steps", type=float, metavar="N", help="budget in environment steps, e.g. 5e7")
    p.add_argument("--t0", type=float, metavar="N", help="env steps before the design distribution starts to update")
    p.add_argument("--seed", type=int, metavar="N", help="random seed")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="auto: CUDA if present, else CPU")
    p.add_argument("--out", metavar="DIR", help="run folder (default: runs/<preset>-<terrain>-s<seed>)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override any config field, e.g. --set ppo.learning_rate=1e-4 --set env.sim.substeps=6")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (log lines instead)")
    p.add_argument("--dry-run", action="store_true", help="validate the configuration, print it and exit")
    return p


def overrides_from_args(args) -> dict:
    over: dict = {}
    simple = {"terrain": "env.terrain", "grammar": "grammar", "envs": "env.num_envs", "seed": "run.seed",
              "device": "run.device", "out": "run.out"}
    for name, key in simple.items():
        value = getattr(args, name)
        if value is not None:
            set_dotted(over, key, value)
    for name, key in (("steps", "run.steps"), ("t0", "coopt.t0")):
        value = getattr(args, name)
        if value is not None:
            if not math.isfinite(value) or value != int(value):
                raise ConfigError(f"--{name} must be a whole number of steps, got {value}")
            set_dotted(over, key, int(value))
    if args.seed is not None:
        set_dotted(over, "env.seed", args.seed)
    if args.no_progress:
        set_dotted(over, "run.progress", False)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        set_dotted(over, key.strip(), value.strip())
    return over


def default_preset() -> str:
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def resolve_config(args) -> tuple[TrainConfig, Path, bool]:
    """(config, run folder, resuming)."""
    over = overrides_from_args(args)
    if args.resume:
        run_dir = Path(args.resume)
        saved = run_dir / "config.toml"
        if not saved.exists():
            raise ConfigError(f"--resume {run_dir}: no config.toml there (not an nlimb run folder?)")
        if args.preset or args.config:
            raise ConfigError("--resume uses the run's own config.toml; give changes with --set or --steps")
        cfg = build_config(files=[saved], overrides=over)
        cfg.run.out = str(run_dir)
        return cfg, run_dir, True
    preset = args.preset or (None if args.config else default_preset())
    cfg = build_config(preset=preset, files=args.config, overrides=over)
    if "out" not in over.get("run", {}) and not any("out" in load_toml(f).get("run", {}) for f in args.config):
        cfg.run.out = str(Path("runs") / f"{preset or 'custom'}-{Path(cfg.env.terrain).stem}-s{cfg.run.seed}")
    return cfg, Path(cfg.run.out), False


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg, run_dir, resuming = resolve_config(args)
        if args.dry_run:
            sys.stdout.write(to_toml(cfg))
            return 0
        return train(cfg, run_dir, resuming)
    except KeyboardInterrupt:
        print("nlimb-train: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - turned into one line below when it is bad input
        message = _bad_input_message(e)
        if message is None:
            raise
        print(f"nlimb-train: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _bad_input_message(e: Exception) -> str | None:
    from ..engine.terrain import TerrainError
    from ..grammar import GrammarError
    from .checkpoint import CheckpointError

    if isinstance(e, (ConfigError, GrammarError, TerrainError, CheckpointError)):
        return str(e)
    if isinstance(e, RuntimeError) and "run.device" in str(e):
        return str(e)
    return None


def train(cfg: TrainConfig, run_dir: Path, resuming: bool) -> int:
    from .checkpoint import list_checkpoints, load_checkpoint, save_checkpoint
    from .coopt import CoOptimizer

    state = None
    if resuming:
        state = load_checkpoint(run_dir)
    elif list_checkpoints(run_dir):
        raise ConfigError(f"run folder {run_dir} already has checkpoints; resume it with --resume {run_dir} "
                          "or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / "config.toml", to_toml(cfg))

    coopt = CoOptimizer(cfg)
    if state is not None:
        coopt.load_state_dict(state)
        drop_metrics_after(run_dir / "metrics.jsonl", coopt.iteration)
        print(f"nlimb-train: resumed {run_dir} at iteration {coopt.iteration} ({coopt.env_steps:,} env steps)")
    logger = RunLogger(run_dir, cfg, start_steps=coopt.env_steps, resumed=state is not None)
    stop = {"now": False}
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("now", True))
    try:
        while not coopt.done() and not stop["now"]:
            metrics = coopt.run_iteration()
            logger.log(metrics)
            if coopt.iteration % cfg.run.checkpoint_every == 0 or coopt.done():
                save_checkpoint(run_dir, coopt.iteration, coopt.state_dict(), keep=cfg.run.keep_checkpoints)
    except KeyboardInterrupt:
        save_checkpoint(run_dir, coopt.iteration, coopt.state_dict(), keep=cfg.run.keep_checkpoints)
        logger.close()
        print(f"nlimb-train: interrupted; checkpoint saved, continue with --resume {run_dir}", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    logger.close()
    if stop["now"]:
        save_checkpoint(run_dir, coopt.iteration, coopt.state_dict(), keep=cfg.run.keep_checkpoints)
        print(f"nlimb-train: stopped by SIGTERM; continue with --resume {run_dir}", file=sys.stderr)
        return 143
    from .report import write_run_outputs

    summary = write_run_outputs(coopt, run_dir)
    best = summary["best_design"]
    print(f"nlimb-train: done, {coopt.env_steps:,} env steps. Best design {best['id']} "
          f"(return {best['return']}): {best['description']}. Results in {run_dir}/")
    return 0


def drop_metrics_after(path: Path, iteration: int) -> None:
    """Forget metrics of iterations past the checkpoint: a resumed run logs them again."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            if json.loads(line).get("iteration", 0) <= iteration:
                kept.append(line if line.endswith("\n") else line + "\n")
        except json.JSONDecodeError:  # the line a kill cut short
            pass
    write_atomic(path, "".join(kept))


class RunLogger:
    """metrics.jsonl, TensorBoard and the progress bar."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, start_steps: int = 0, resumed: bool = False):
        from torch.utils.tensorboard import SummaryWriter

        self.jsonl = open(run_dir / "metrics.jsonl", "a")
        # purge_step: TensorBoard drops events past the checkpoint, which the resumed run rewrites.
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start_steps if resumed else None)
        self.bar = None
        self.entropy = float("nan")
        if cfg.run.progress and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.run.steps, initial=start_steps, unit="step", unit_scale=True, dynamic_ncols=True)
        self.last = start_steps

    def log(self, m: dict) -> None:
        self.jsonl.write(json.dumps({k: v for k, v in m.items() if _is_number(v)}) + "\n")
        self.jsonl.flush()
        step = m["env_steps"]
        for k, v in m.items():
            if k not in ("iteration", "env_steps") and _is_number(v) and math.isfinite(v):
                self.tb.add_scalar(k, v, step)
        self.entropy = m.get("design/entropy_derivation", self.entropy)
        text = {"fps": f"{m['fps/total']:,.0f}", "return": f"{m['episode_return']:.2f}", "entropy": f"{self.entropy:.2f}"}
        if self.bar is not None:
            self.bar.update(step - self.last)
            self.bar.set_postfix(text)
        else:
            print(f"iter {m['iteration']:5d} steps {step:>12,} " + " ".join(f"{k} {v}" for k, v in text.items()), flush=True)
        self.last = step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.tb.close()
        self.jsonl.close()


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


if __name__ == "__main__":
    sys.exit(main())
