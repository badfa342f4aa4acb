"""nlimb-train's command line: the arguments, and the run's config and folder they resolve to."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import torch

from .checkpoint import list_checkpoints
from .config import ConfigError, TrainConfig, build_config, load_toml, preset_names, set_dotted


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nlimb-train",
        description="Co-optimise legged-robot designs from a graph grammar and one universal transformer "
        "controller (N-LIMB). Writes checkpoints, logs, the best design (JSON, USD), its gait (HTML), "
        "plots and a summary into the run folder.",
        epilog="Precedence: defaults < --preset < --config < the options above < --set. "
        "Examples: nlimb-train  (small CPU run) | nlimb-train --preset paper-gaps --out runs/gaps | "
        "nlimb-train --resume runs/gaps | nlimb-train --algorithm random-search --compare-with runs/gaps | "
        "nlimb-train --algorithm generalization --from runs/gaps --set generalization.designs=16",
    )
    p.add_argument("--algorithm", choices=["nlimb", "random-search", "ablation", "generalization"],
                   help="nlimb (default): co-optimise designs and the universal controller; random-search, "
                   "ablation: the paper's baselines on the same budget run.steps (training, screening and scoring "
                   "episodes all count, an evaluation episode at its full length), settings in [baselines]; generalization: "
                   "the universal controller of the run given with --from against controllers trained separately, "
                   "settings in [generalization]")
    p.add_argument("--compare-with", metavar="RUN_DIR",
                   help="for a baseline: add its best return to this N-LIMB run's baselines.json, plot and summary. "
                   "Unless --preset or --config is given, the baseline starts from that run's config.toml "
                   "(same terrain, budget, network), in RUN_DIR-<algorithm> unless --out is given")
    p.add_argument("--from", dest="study_run", metavar="RUN_DIR",
                   help="for --algorithm generalization: the N-LIMB run to study (its config.toml, with --set changes)")
    p.add_argument("--config", metavar="FILE", action="append", default=[], help="TOML config file (may repeat)")
    p.add_argument("--preset", choices=preset_names(), help="a shipped configuration (default: cpu without a GPU, gpu with one)")
    p.add_argument("--terrain", metavar="KIND", help="flat, gaps, walls, or a .npy/.png heightfield path")
    p.add_argument("--grammar", metavar="NAME_OR_FILE", help="grammar name (hexapod) or a grammar TOML file")
    p.add_argument("--envs", type=int, metavar="N", help="parallel environments (per process under torchrun)")
    p.add_argument("--steps", type=float, metavar="N", help="budget in environment steps, e.g. 5e7")
    p.add_argument("--t0", type=float, metavar="N", help="env steps before the design distribution starts to update")
    p.add_argument("--seed", type=int, metavar="N", help="random seed")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="auto: CUDA if present, else CPU")
    p.add_argument("--out", metavar="DIR", help="run folder (default: runs/<preset>-<terrain>-s<seed>)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--force", action="store_true",
                   help="write into a non-empty --out folder that holds no checkpoints (its files may be replaced)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override any config field, e.g. --set ppo.learning_rate=1e-4 --set env.sim.substeps=6")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (log lines instead)")
    p.add_argument("--dry-run", action="store_true", help="validate the configuration, print it and exit")
    p.add_argument("--dist-timeout", type=float, default=600.0, metavar="SECONDS",
                   help="under torchrun: how long a rank waits for the others in a collective before the job "
                   "stops with an error (a rank that died is noticed at once)")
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
    if args.algorithm not in (None, "generalization"):
        set_dotted(over, "run.algorithm", args.algorithm)
    if args.no_progress:
        set_dotted(over, "run.progress", False)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        set_dotted(over, key.strip(), value.strip())
    return over


def default_preset() -> str:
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
    if args.compare_with and not (args.preset or args.config):
        # A fair comparison: the N-LIMB run's own terrain, budget, network and PPO settings.
        cfg = build_config(files=[nlimb_run_config(args.compare_with, "--compare-with")], overrides=over)
        if "out" not in over.get("run", {}):
            cfg.run.out = f"{Path(args.compare_with)}-{cfg.run.algorithm}"
        return cfg, Path(cfg.run.out), False
    preset = args.preset or (None if args.config else default_preset())
    cfg = build_config(preset=preset, files=args.config, overrides=over)
    if "out" not in over.get("run", {}) and not any("out" in load_toml(f).get("run", {}) for f in args.config):
        cfg.run.out = str(Path("runs") / f"{preset or 'custom'}-{Path(cfg.env.terrain).stem}-s{cfg.run.seed}")
    return cfg, Path(cfg.run.out), False


def settings_source(args) -> str:
    """Where a run's settings come from, in words, as :func:`resolve_config` takes them."""
    if args.resume:
        return f"settings of {Path(args.resume) / 'config.toml'}"
    if args.compare_with and not (args.preset or args.config):
        return f"settings of {Path(args.compare_with) / 'config.toml'}"
    if args.config:
        return "config " + ", ".join(args.config) + (f" over preset {args.preset}" if args.preset else "")
    return f"preset {args.preset or default_preset()}"


def nlimb_run_config(run_dir: str, option: str) -> Path:
    """config.toml of the N-LIMB run folder given with ``option``."""
    saved = Path(run_dir) / "config.toml"
    if not saved.exists():
        raise ConfigError(f"{option} {run_dir}: no config.toml there (not an nlimb run folder?)")
    algorithm = load_toml(saved).get("run", {}).get("algorithm", "nlimb")
    if algorithm != "nlimb":
        raise ConfigError(f"{option} {run_dir}: that is a {algorithm} run, not an N-LIMB one")
    return saved


def restarted_config(args) -> tuple[TrainConfig, Path, bool] | None:
    """After torchrun restarted the workers (``--max-restarts``, TORCHELASTIC_RESTART_COUNT > 0),
    the same command resumes its run folder from the last checkpoint instead of refusing it."""
    try:
        restarts = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") or 0)
    except ValueError:
        restarts = 0
    if restarts <= 0 or args.resume:
        return None
    cfg, run_dir, _ = resolve_config(args)
    if not list_checkpoints(run_dir) or not (run_dir / "config.toml").exists():
        return None
    cfg = build_config(files=[run_dir / "config.toml"], overrides=overrides_from_args(args))
    cfg.run.out = str(run_dir)
    print(f"nlimb-train: torchrun restart {restarts}: resuming {run_dir} from its last checkpoint", flush=True)
    return cfg, run_dir, True
