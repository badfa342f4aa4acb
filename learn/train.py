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

import functools
import math
import os
import shutil
import sys
import traceback
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path

from ..engine.terrain import TerrainError
from ..files import write_atomic
from ..grammar import GrammarError, load_grammar
from ..threads import configure_threads
from ..workers import close_shared_pools, enable_auto_workers
from .baselines import generalization_study, plan_budget, run_baseline
from .checkpoint import CheckpointError, list_checkpoints, load_resumable, remove_orphans, running_code
from .cli import nlimb_run_config, overrides_from_args, parser, resolve_config, restarted_config, settings_source
from .config import ConfigError, TrainConfig, build_config, to_toml, validate_runtime
from .coopt import CoOptimizer
from .distributed import (
    EXIT_PEER_LOST,
    SINGLE_PROCESS,
    DistContext,
    DistributedError,
    PeerBadInput,
    SingleProcess,
    env_world_size,
    init_from_env,
    is_peer_failure,
    peer_failure_message,
)
from .logger import RunLogger, drop_metrics_after
from .report import write_run_outputs
from .runner import Runner, TrainingDiverged, stop_status

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 4  # the divergence guard stopped training (a non-finite loss, gradient or weight)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    enable_auto_workers()  # our entry points are safe for spawned workers to re-import
    configure_threads()  # before any torch work: its pools start at the first op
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
        return command(args, SINGLE_PROCESS)
    except KeyboardInterrupt:  # before the loop's own handler (which stops at the end of an iteration)
        print("nlimb-train: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - turned into one line below when it is bad input
        return exit_for(e, SINGLE_PROCESS)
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
    if args.dist_timeout <= 0:
        print("nlimb-train: error: --dist-timeout must be positive", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        ctx = init_from_env(args.dist_timeout)
    except DistributedError as e:
        print(f"nlimb-train: error: {e}", file=sys.stderr, flush=True)
        return EXIT_PEER_LOST
    try:
        return command(args, ctx)
    except PeerBadInput as e:  # rank 0 printed why
        return e.code
    except KeyboardInterrupt:
        print(f"nlimb-train: {ctx.where}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line for a lost rank or bad input
        if is_peer_failure(e):
            print(peer_failure_message(ctx, e, getattr(args, "run_dir", None)), file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(EXIT_PEER_LOST)  # no teardown: it could wait on the rank that is gone
        return exit_for(e, ctx)
    finally:
        close_shared_pools()
        ctx.close()


def exit_for(e: Exception, ctx: DistContext | SingleProcess) -> int:
    """The exit status of an error that ended the command, after one line saying why; a bug
    (not bad input) is raised again, with its traceback."""
    if isinstance(e, TrainingDiverged):  # every rank diverges together; rank 0 says so
        if ctx.is_main:
            print(f"nlimb-train: error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    message = _bad_input_message(e)
    if message is None:
        raise e
    print(f"nlimb-train: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _bad_input_message(e: Exception) -> str | None:
    if isinstance(e, (ConfigError, GrammarError, TerrainError, CheckpointError)):
        return str(e)
    if isinstance(e, OSError):  # the run folder: read-only, a file, an impossible path, a full disk
        return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else " ".join(str(e).split())
    return None


def command(args, ctx: DistContext | SingleProcess) -> int:
    """nlimb-train with parsed ``args``, in one process or as one rank of a torchrun job."""
    if args.algorithm == "generalization" and ctx.world_size == 1:
        return study(args)
    cfg, run_dir, resuming = agree(ctx, lambda: resolve_run(args, ctx))
    args.run_dir = run_dir  # for the message if a rank is lost
    if args.dry_run:
        if ctx.is_main:
            sys.stdout.write(to_toml(cfg))
        return 0
    return train(cfg, run_dir, resuming, Path(args.compare_with) if args.compare_with else None, dist_ctx=ctx,
                 force=args.force, source=settings_source(args))


def resolve_run(args, ctx: DistContext | SingleProcess) -> tuple[TrainConfig, Path, bool]:
    """(config, run folder, resuming) of the command, its combinations checked."""
    if ctx.world_size > 1 and (args.algorithm == "generalization" or args.study_run or args.compare_with):
        raise ConfigError("the baselines and the generalisation study run in one process; launch them without torchrun")
    if args.study_run:
        raise ConfigError("--from is for --algorithm generalization")
    cfg, run_dir, resuming = (restarted_config(args) if ctx.world_size > 1 else None) or resolve_config(args)
    if cfg.run.algorithm != "nlimb" and ctx.world_size > 1:
        raise ConfigError(f"--algorithm {cfg.run.algorithm} runs in one process; launch it without torchrun")
    if args.compare_with:
        nlimb_run_config(args.compare_with, "--compare-with")
        if cfg.run.algorithm == "nlimb":
            raise ConfigError("--compare-with is for a baseline run (--algorithm random-search or ablation)")
    if args.dry_run and cfg.run.algorithm != "nlimb":
        plan_budget(cfg, cfg.run.algorithm)  # a budget the baseline cannot split is bad input too
    validate_runtime(cfg)  # grammar, device, terrain, memory: before --dry-run says yes or a run writes anything
    return cfg, run_dir, resuming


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
    validate_runtime(cfg)
    if args.dry_run:
        sys.stdout.write(to_toml(cfg))
        return 0
    return generalization_study(cfg, run_dir)


def agree(ctx: DistContext | SingleProcess, fn, share: bool = True):
    """``fn()`` on rank 0 only, and its result on every rank (``share``; else None elsewhere).
    If it fails on rank 0 the other ranks raise PeerBadInput, and exit without a word."""
    if ctx.world_size == 1:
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


def train(cfg: TrainConfig, run_dir: Path, resuming: bool, compare_with: Path | None = None,
          dist_ctx: DistContext | SingleProcess = SINGLE_PROCESS, force: bool = False, source: str = "") -> int:
    """One N-LIMB (or baseline) run. Under torchrun (``dist_ctx`` of several ranks) this is one
    rank of the job: every rank trains, rank 0 alone reads and writes the run folder
    (checkpoints gather every rank's envs to it) and logs. Nothing is written before the run
    has started: a start that fails leaves the folder as it was."""
    ctx = dist_ctx
    created = ctx.is_main and not run_dir.exists()
    try:
        return start_and_train(cfg, run_dir, resuming, compare_with, ctx, force, source)
    except BaseException:
        # A start that failed before it logged or checkpointed anything leaves no folder of its own.
        metrics = run_dir / "metrics.jsonl"
        if created and not list_checkpoints(run_dir) and not (metrics.exists() and metrics.stat().st_size):
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def start_and_train(cfg: TrainConfig, run_dir: Path, resuming: bool, compare_with: Path | None,
                    ctx: DistContext | SingleProcess, force: bool, source: str) -> int:
    """train()'s work, on a run folder it may have created."""
    state = agree(ctx, lambda: open_run_folder(cfg, run_dir, resuming, force), share=False)  # on rank 0; split below
    if resuming and ctx.is_main and (warning := code_change_warning(state, run_dir)):
        print(warning, file=sys.stderr, flush=True)
    if cfg.run.algorithm != "nlimb":
        return run_baseline(cfg, run_dir, state, compare_with)

    if cfg.coopt.t0 >= cfg.run.steps and ctx.is_main:
        print(f"nlimb-train: warning: coopt.t0 = {cfg.coopt.t0:,} is at or above run.steps = {cfg.run.steps:,}: "
              "the design distribution will never be updated", file=sys.stderr)
    coopt = CoOptimizer(cfg, dist_ctx=ctx)
    if resuming:
        restore(coopt, state, ctx)
        state = None
    agree(ctx, lambda: start_run_folder(cfg, run_dir, resuming, coopt.iteration), share=False)
    if resuming and ctx.is_main:
        print(f"nlimb-train: resumed {run_dir} at iteration {coopt.iteration} ({coopt.env_steps:,} env steps)")
    entropies = coopt.history.entropies
    logger = RunLogger(run_dir, cfg, start_steps=coopt.env_steps, resumed=resuming, source=source,
                       dist_entropy=entropies[-1][1]["derivation"] if entropies else float("nan")) if ctx.is_main else None
    with Runner(run_dir, logger, keep_checkpoints=cfg.run.keep_checkpoints, ctx=ctx,
                milestones=milestone_steps(cfg)) as runner:
        finished = runner.learn(coopt)
    if not finished:
        by, code = stop_status(runner.stop_signal)
        if ctx.is_main:
            print(f"nlimb-train: stopped by {by} at iteration {coopt.iteration}; checkpoint saved, continue with "
                  f"--resume {run_dir}. Writing the interim outputs of the best so far", file=sys.stderr, flush=True)
            write_run_outputs(coopt, run_dir, interim=True)
        return code
    if not ctx.is_main:
        return 0
    summary = write_run_outputs(coopt, run_dir)
    best = summary["best_design"]
    print(f"nlimb-train: done, {coopt.env_steps:,} env steps. Best design {best['id']} "
          f"(return {'n/a' if best['return'] is None else format(best['return'], '.1f')}): {best['description']}. "
          f"Results in {run_dir}/")
    return 0


def open_run_folder(cfg: TrainConfig, run_dir: Path, resuming: bool, force: bool) -> dict | None:
    """Check the run folder before anything is built or written: it can be written, and it is
    this run's (its newest usable checkpoint, which fits ``cfg``, when resuming; else empty,
    or ``force``). Returns the checkpoint to resume from, or None."""
    check_writable(run_dir)
    if resuming:
        state = load_resumable(run_dir)
        check_resumable(cfg, state, run_dir)
        return state
    if list_checkpoints(run_dir):
        raise ConfigError(f"run folder {run_dir} already has checkpoints; resume it with --resume {run_dir} "
                          "or choose another --out")
    entries = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else []
    if entries and not force:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise ConfigError(f"run folder {run_dir} is not empty ({shown}); choose another --out, "
                          "or give --force to write into it")
    return None


def code_change_warning(state: dict, run_dir: Path) -> str | None:
    """A warning line when the checkpoint to resume was written by other code than this
    process runs (a checkpoint from before checkpoints named their code: None)."""
    old, new = state.get("code"), running_code()
    if old is None or old == new:
        return None
    return (f"nlimb-train: warning: {run_dir}'s last checkpoint was written by code {old}, and this is code {new}: "
            "from here on the run's physics or learning may differ from its start (nlimb/provenance.py)")


def check_writable(run_dir: Path) -> None:
    """Bad input (one line) if the run folder cannot be created or written."""
    existing = run_dir
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"cannot use {run_dir} as the run folder: {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write the run folder {run_dir}: {existing} is not writable")


def check_resumable(cfg: TrainConfig, state: dict, run_dir: Path) -> None:
    """Bad input (one line naming it) if the checkpoint ``state`` cannot continue as ``cfg``:
    another algorithm, grammar or network, or a checkpoint that lacks what it should hold."""
    path = state["path"]
    algorithm = state.get("algorithm", "nlimb")
    if algorithm != cfg.run.algorithm:
        raise ConfigError(f"{run_dir} is a {algorithm} run; resume it without --algorithm")
    saved = build_config(files=[run_dir / "config.toml"])
    for key in [f"model.{f.name}" for f in fields(cfg.model)] + ["env.sim.sphere_spacing"]:
        old, new = (functools.reduce(getattr, key.split("."), c) for c in (saved, cfg))
        if old != new:
            raise ConfigError(f"--resume {run_dir}: the run has {key} = {old}, not {new}; its controller's shapes "
                              "cannot change")
    needed = CoOptimizer.SHARED_KEYS + CoOptimizer.RANK_KEYS if algorithm == "nlimb" else ("ledger", "ppo", "stage")
    missing = [k for k in needed if k not in state]
    if missing or (algorithm == "nlimb" and not all(isinstance(state[k], dict) for k in ("ppo", "dist", "counters"))):
        raise CheckpointError(f"{path} is not a whole {algorithm} checkpoint"
                              + (f" (it lacks {', '.join(missing)})" if missing else ""))
    dist = state.get("dist") if algorithm == "nlimb" else None
    extra = dist.get("_extra_state") if isinstance(dist, dict) else None
    old_print = (extra.get("fingerprint") if isinstance(extra, dict) else None) or load_grammar(saved.grammar).fingerprint
    new_print = load_grammar(cfg.grammar).fingerprint
    if old_print != new_print:
        raise ConfigError(f"--resume {run_dir}: the grammar {cfg.grammar} (fingerprint {new_print}) is not the run's "
                          f"{saved.grammar} (fingerprint {old_print})")


@contextmanager
def checkpoint_fits(path: str):
    """Restoring a checkpoint that passed :func:`check_resumable` but still does not fit
    (damaged inside, or of another nlimb version) is one line, not a traceback."""
    try:
        yield
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as e:
        detail = " ".join(str(e).split())[:300] or type(e).__name__
        raise CheckpointError(f"{path} does not fit this run: {detail}") from None


def restore(coopt: CoOptimizer, state: dict | None, ctx: DistContext | SingleProcess) -> None:
    """Load the checkpoint ``state`` (read on rank 0, None elsewhere): the shared learner state
    on every rank, and each rank its own envs where the layout fits."""
    def split():
        with checkpoint_fits(state["path"]):
            return CoOptimizer.split_checkpoint(state, ctx.world_size), state["path"]

    (shared, parts), path = agree(ctx, split, share=False) or ((None, None), None)
    shared, path = ctx.broadcast_object((shared, path))
    part = ctx.scatter_objects(parts)
    with checkpoint_fits(path):
        coopt.load_shared_state(shared)
        restored = coopt.load_rank_state(*part)
    restored = ctx.gather_objects(restored)
    if ctx.is_main and not all(restored):
        fresh = [r for r, ok in enumerate(restored) if not ok]
        print(f"nlimb-train: ranks {fresh} start fresh envs and designs (the checkpoint has no envs of theirs "
              f"with {coopt.cfg.env.num_envs} envs); the learner state is restored on every rank")


def start_run_folder(cfg: TrainConfig, run_dir: Path, resuming: bool, iteration: int) -> None:
    """The run has started: its config.toml, no temporary files of an interrupted checkpoint
    write, and (resuming) no metrics past the checkpoint."""
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_orphans(run_dir)
    write_atomic(run_dir / "config.toml", to_toml(cfg))
    if resuming:
        drop_metrics_after(run_dir / "metrics.jsonl", iteration)


def milestone_steps(cfg: TrainConfig) -> list[int]:
    """Env steps where the generalisation study wants the universal controller: T0, where the
    design distribution starts to move, and the fractions generalization.milestones of the budget."""
    steps = {math.ceil(f * cfg.run.steps) for f in cfg.generalization.milestones}
    if 0 < cfg.coopt.t0 < cfg.run.steps:
        steps.add(cfg.coopt.t0)
    return sorted(steps)


if __name__ == "__main__":
    sys.exit(main())
