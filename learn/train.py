"""``nlimb-train``: co-optimise robot designs and one universal controller (N-LIMB).

Without a GPU the default is a small CPU run that finishes in minutes; with one, a single-GPU
run. Presets cover the paper's three experiments. Everything goes into the run folder:

    config.toml         the resolved configuration
    metrics.jsonl       one line of metrics per iteration
    tb/                 TensorBoard logs (every loss, return, reward term, timing)
    checkpoints/        written atomically every run.checkpoint_every iterations; milestones/
                        keeps those at T0 and at generalization.milestones for good
    best_design.json    the best design found, and .usda of it
    gait.html           its gait, a self-contained meshcat animation
    design_rewards.png  reward of sampled designs over training
    summary.json / .md  top designs with probabilities and returns

``--algorithm random-search | ablation`` runs the paper's baselines on the same budget instead
(learn/baselines.py): their run folder gets baseline.json and the best pair's design and gait,
and ``--compare-with RUN`` adds the result to RUN's baselines.json and reward plot.
``--algorithm generalization --from RUN`` runs the generalisation study of an N-LIMB run and
writes RUN/generalization.json and .png.

Several GPUs or machines: launch the same command with torchrun (``torchrun --nproc-per-node 4
-m nlimb.learn.train ...``). Every rank steps its own ``env.num_envs`` envs (the setting is per
rank: 4 ranks x 1024 envs roll out 4096), the budget ``run.steps`` and T0 count the env steps of
all ranks, and only rank 0 logs and writes the run folder (learn/distributed.py has the rest).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import signal
import sys
import time
import traceback
from pathlib import Path

from ..files import write_atomic
from ..threads import configure_threads
from ..workers import close_shared_pools, enable_auto_workers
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


def nlimb_run_config(run_dir: str, option: str) -> Path:
    """config.toml of the N-LIMB run folder given with ``option``."""
    saved = Path(run_dir) / "config.toml"
    if not saved.exists():
        raise ConfigError(f"{option} {run_dir}: no config.toml there (not an nlimb run folder?)")
    algorithm = load_toml(saved).get("run", {}).get("algorithm", "nlimb")
    if algorithm != "nlimb":
        raise ConfigError(f"{option} {run_dir}: that is a {algorithm} run, not an N-LIMB one")
    return saved


def study(args) -> int:
    """--algorithm generalization --from RUN."""
    if not args.study_run:
        raise ConfigError("--algorithm generalization needs --from RUN_DIR, the N-LIMB run to study")
    extra = [name for name, given in (("--resume", args.resume), ("--preset", args.preset), ("--config", args.config),
                                      ("--compare-with", args.compare_with), ("--out", args.out)) if given]
    if extra:
        raise ConfigError(f"--algorithm generalization studies the --from run with its own config.toml and writes "
                          f"into it; {', '.join(extra)} cannot be used with it (give changes with --set)")
    run_dir = Path(args.study_run)
    cfg = build_config(files=[nlimb_run_config(args.study_run, "--from")], overrides=overrides_from_args(args))
    if args.dry_run:
        sys.stdout.write(to_toml(cfg))
        return 0
    from .baselines import generalization_study

    return generalization_study(cfg, run_dir)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    enable_auto_workers()  # our entry points are safe for spawned workers to re-import
    configure_threads()  # before any torch work: its pools start at the first op
    from .distributed import env_world_size

    if env_world_size() > 1:
        try:
            code = main_distributed(args)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
        except BaseException:  # not bad input: a bug; its traceback, then the same clean exit
            traceback.print_exc()
            code = 1
        exit_rank(code)
    try:
        if args.algorithm == "generalization":
            return study(args)
        if args.study_run:
            raise ConfigError("--from is for --algorithm generalization")
        cfg, run_dir, resuming = resolve_config(args)
        if args.compare_with:
            nlimb_run_config(args.compare_with, "--compare-with")
            if cfg.run.algorithm == "nlimb":
                raise ConfigError("--compare-with is for a baseline run (--algorithm random-search or ablation)")
        if args.dry_run:
            if cfg.run.algorithm != "nlimb":
                from .baselines import plan_budget

                plan_budget(cfg, cfg.run.algorithm)  # a budget the baseline cannot split is bad input too
            sys.stdout.write(to_toml(cfg))
            return 0
        return train(cfg, run_dir, resuming, Path(args.compare_with) if args.compare_with else None)
    except KeyboardInterrupt:
        print("nlimb-train: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - turned into one line below when it is bad input
        message = _bad_input_message(e)
        if message is None:
            raise
        print(f"nlimb-train: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        close_shared_pools()


def exit_rank(code: int) -> None:
    """End a torchrun rank, its work closed and written, without interpreter finalisation.
    There, objects that still held the process group (DDP's, in reference cycles) were freed
    while a gloo thread needed the GIL, and a rank that had stopped cleanly died with SIGABRT
    ("terminate called without an active exception", seen twice in tests)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main_distributed(args) -> int:
    """main() of one rank of a torchrun launch: rank 0 resolves the config (and reads any
    checkpoint) and hands it to the others, so the ranks need no shared filesystem."""
    from .distributed import (EXIT_PEER_LOST, DistributedError, PeerBadInput, init_from_env, is_peer_failure,
                              peer_failure_message)

    if args.dist_timeout <= 0:
        print("nlimb-train: error: --dist-timeout must be positive", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        ctx = init_from_env(args.dist_timeout)
    except DistributedError as e:
        print(f"nlimb-train: error: {e}", file=sys.stderr, flush=True)
        return EXIT_PEER_LOST
    run_dir = None
    try:
        def setup():
            if args.algorithm == "generalization" or args.study_run or args.compare_with:
                raise ConfigError("the baselines and the generalisation study run in one process; "
                                  "launch them without torchrun")
            resolved = restarted_config(args) or resolve_config(args)
            if resolved[0].run.algorithm != "nlimb":
                raise ConfigError(f"--algorithm {resolved[0].run.algorithm} runs in one process; launch it without torchrun")
            return resolved

        cfg, run_dir, resuming = agree(ctx, setup)
        if args.dry_run:
            if ctx.is_main:
                sys.stdout.write(to_toml(cfg))
            return 0
        return train(cfg, run_dir, resuming, dist_ctx=ctx)
    except PeerBadInput as e:  # rank 0 printed why
        return e.code
    except KeyboardInterrupt:
        print(f"nlimb-train: {ctx.where}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line for a lost rank or bad input
        if is_peer_failure(e):
            print(peer_failure_message(ctx, e, run_dir), file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(EXIT_PEER_LOST)  # no teardown: it could wait on the rank that is gone
        message = _bad_input_message(e)
        if message is None:
            raise
        print(f"nlimb-train: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        close_shared_pools()
        ctx.close()


def restarted_config(args) -> tuple[TrainConfig, Path, bool] | None:
    """After torchrun restarted the workers (``--max-restarts``, TORCHELASTIC_RESTART_COUNT > 0),
    the same command resumes its run folder from the last checkpoint instead of refusing it."""
    from .checkpoint import list_checkpoints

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


def agree(ctx, fn, share: bool = True):
    """``fn()`` on rank 0 only, and its result on every rank (``share``; else None elsewhere).
    If it fails on rank 0 the other ranks raise PeerBadInput, and exit without a word."""
    from .distributed import PeerBadInput

    if ctx is None:
        return fn()
    if ctx.is_main:
        try:
            value = fn()
        except Exception as e:
            ctx.broadcast_object(("error", EXIT_BAD_INPUT if _bad_input_message(e) is not None else 1))
            raise
        ctx.broadcast_object(("ok", value if share else None))
        return value
    kind, value = ctx.broadcast_object()
    if kind == "error":
        raise PeerBadInput(value)
    return value


def _bad_input_message(e: Exception) -> str | None:
    from ..engine.terrain import TerrainError
    from ..grammar import GrammarError
    from .checkpoint import CheckpointError

    if isinstance(e, (ConfigError, GrammarError, TerrainError, CheckpointError)):
        return str(e)
    return None


def train(cfg: TrainConfig, run_dir: Path, resuming: bool, compare_with: Path | None = None, dist_ctx=None) -> int:
    """One N-LIMB (or baseline) run. With ``dist_ctx`` this is one rank of a torchrun job: every
    rank trains, rank 0 alone reads and writes the run folder (checkpoints gather every rank's
    envs to it) and logs."""
    from .checkpoint import CheckpointWriter, list_checkpoints, load_checkpoint, save_milestone
    from .coopt import CoOptimizer

    ctx = dist_ctx
    main_rank = ctx is None or ctx.is_main

    def prepare():
        state = None
        if resuming:
            state = load_checkpoint(run_dir)
        elif list_checkpoints(run_dir):
            raise ConfigError(f"run folder {run_dir} already has checkpoints; resume it with --resume {run_dir} "
                              "or choose another --out")
        if state is not None and state.get("algorithm", "nlimb") != cfg.run.algorithm:
            raise ConfigError(f"{run_dir} is a {state.get('algorithm', 'nlimb')} run; resume it without --algorithm")
        if cfg.run.algorithm == "nlimb":
            run_dir.mkdir(parents=True, exist_ok=True)
            write_atomic(run_dir / "config.toml", to_toml(cfg))
        return state

    state = agree(ctx, prepare, share=False)  # the checkpoint stays on rank 0; split below
    if cfg.run.algorithm != "nlimb":
        from .baselines import run_baseline

        return run_baseline(cfg, run_dir, state, compare_with)

    coopt = CoOptimizer(cfg, dist_ctx=ctx)
    if ctx is None:
        if state is not None:
            coopt.load_state_dict(state)
    elif resuming:
        # Shared learner state to every rank; each rank its own envs where the layout fits.
        shared, parts = CoOptimizer.split_checkpoint(state, ctx.world_size) if main_rank else (None, None)
        state = None
        coopt.load_shared_state(ctx.broadcast_object(shared))
        restored = ctx.gather_objects(coopt.load_rank_state(*ctx.scatter_objects(parts)))
        if main_rank and not all(restored):
            fresh = [r for r, ok in enumerate(restored) if not ok]
            print(f"nlimb-train: ranks {fresh} start fresh envs and designs (the checkpoint has no envs of theirs "
                  f"with {cfg.env.num_envs} envs); the learner state is restored on every rank")
    if resuming and main_rank:
        drop_metrics_after(run_dir / "metrics.jsonl", coopt.iteration)
        print(f"nlimb-train: resumed {run_dir} at iteration {coopt.iteration} ({coopt.env_steps:,} env steps)")
    logger = RunLogger(run_dir, cfg, start_steps=coopt.env_steps, resumed=resuming) if main_rank else None

    writer = CheckpointWriter(run_dir, keep=cfg.run.keep_checkpoints)

    def save(write) -> float:
        """A checkpoint: under torchrun every rank takes part, rank 0 writes. Returns the
        time taken to gather its state [s]."""
        start = time.perf_counter()
        snapshot = coopt.checkpoint_state()
        gathered = time.perf_counter() - start
        if snapshot is not None:
            write(coopt.iteration, snapshot)
        return gathered

    stop = {"now": False}
    handler = lambda *_: stop.__setitem__("now", True)  # noqa: E731
    previous = {signal.SIGTERM: signal.signal(signal.SIGTERM, handler)}
    if ctx is not None:  # every rank gets Ctrl-C; all stop together at the end of an iteration
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, handler)
    for sig in previous:
        # The signal may land on a gloo or c10d thread in a blocking call; restart that call
        # rather than fail it with EINTR, which those threads treat as fatal (SIGABRT).
        signal.siginterrupt(sig, False)

    def stopping() -> bool:
        return ctx.any(stop["now"]) if ctx is not None else stop["now"]

    try:
        milestones = milestone_steps(cfg)
        # The loop's own work after an iteration (the wait for the last checkpoint's write,
        # logging, the next checkpoint's snapshot), logged with the iteration that follows.
        gap: dict[str, float] = {}
        gap_start = None
        while not coopt.done() and not stopping():
            before = coopt.env_steps
            if gap_start is not None:
                gap["time/between_s"] = time.perf_counter() - gap_start
            metrics = {**coopt.run_iteration(), **gap}
            gap_start = time.perf_counter()
            writer.wait()  # the last checkpoint is on disk before this iteration is logged
            waited = time.perf_counter() - gap_start
            if logger is not None:
                logger.log(metrics)
            if any(before < m <= coopt.env_steps for m in milestones):
                save(functools.partial(save_milestone, run_dir))
            snapshot_start = time.perf_counter()
            # wait: for the write of the checkpoint before this iteration, which took write_s
            # on the writer's thread; state (gathered to the host) and copy: the next one's.
            gap = {"time/checkpoint_wait_s": waited}
            written = writer.take_write_time()
            if written is not None:
                gap["time/checkpoint_write_s"] = written
            if coopt.iteration % cfg.run.checkpoint_every == 0 or coopt.done():
                gap["time/checkpoint_state_s"] = save(writer.save)
                gap["time/checkpoint_copy_s"] = writer.copy_s
            gap["time/checkpoint_s"] = time.perf_counter() - snapshot_start
        writer.wait()
    except KeyboardInterrupt:
        if ctx is not None:  # ranks may be anywhere: no collective checkpoint
            raise
        writer.save(coopt.iteration, coopt.state_dict())
        writer.wait()
        logger.close()
        print(f"nlimb-train: interrupted; checkpoint saved, continue with --resume {run_dir}", file=sys.stderr)
        return 130
    finally:
        writer.close()  # an error still leaves the last iteration's checkpoint on disk
        for sig, old in previous.items():
            signal.signal(sig, old)
        if logger is not None:  # on an error too: TensorBoard keeps up to 2 minutes of events unwritten
            logger.close()
    # Under torchrun the loop ends early on every rank when any rank got the signal.
    if stop["now"] if ctx is None else not coopt.done():
        save(writer.save)
        writer.wait()
        if main_rank:
            print(f"nlimb-train: stopped by {'SIGTERM' if ctx is None else 'a signal'}; continue with --resume {run_dir}",
                  file=sys.stderr)
        return 143
    if not main_rank:
        return 0
    from .report import write_run_outputs

    summary = write_run_outputs(coopt, run_dir)
    best = summary["best_design"]
    print(f"nlimb-train: done, {coopt.env_steps:,} env steps. Best design {best['id']} "
          f"(return {'n/a' if best['return'] is None else format(best['return'], '.1f')}): {best['description']}. "
          f"Results in {run_dir}/")
    return 0


def milestone_steps(cfg: TrainConfig) -> list[int]:
    """Env steps where the generalisation study wants the universal controller: T0, where the
    design distribution starts to move, and the fractions generalization.milestones of the budget."""
    steps = {math.ceil(f * cfg.run.steps) for f in cfg.generalization.milestones}
    if 0 < cfg.coopt.t0 < cfg.run.steps:
        steps.add(cfg.coopt.t0)
    return sorted(steps)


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
        if cfg.run.progress and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.run.steps, initial=start_steps, unit="step", unit_scale=True, dynamic_ncols=True)
        self.last = self.start_steps = start_steps
        self.start = time.perf_counter()

    def log(self, m: dict) -> None:
        # The loop's own clock, compiles, checkpoints and logging included: fps/total counts
        # only the iteration.
        loop_s = time.perf_counter() - self.start
        m = {**m, "time/loop_s": loop_s, "fps/loop": (m["env_steps"] - self.start_steps) / max(loop_s, 1e-9)}
        self.jsonl.write(json.dumps({k: v for k, v in m.items() if _is_number(v)}) + "\n")
        self.jsonl.flush()
        step = m["env_steps"]
        for k, v in m.items():
            if k not in ("iteration", "env_steps") and _is_number(v) and math.isfinite(v):
                self.tb.add_scalar(k, v, step)
        entropy = m.get("design/entropy", float("nan"))
        text = {"fps": f"{m['fps/total']:,.0f}", "return": f"{m['episode_return']:.2f}", "entropy": f"{entropy:.2f}"}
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
