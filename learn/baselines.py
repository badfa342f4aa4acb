"""The paper's comparisons (V-B) and the generalisation study (V-D), on N-LIMB's own budget.

**Random Search** (``--algorithm random-search``): ``baselines.candidates`` designs from the
initial distribution (every nonterminal picks a rule uniformly), each trained separately with
a fresh controller -- the same network and PPO settings, every env holding that one design.
The best (design, controller) pair wins.

**Ablation** (``--algorithm ablation``): a universal controller trained with the design
distribution frozen at uniform for ``baselines.ablation_fraction`` of the budget; it screens
``baselines.ablation_screen`` random designs, one deterministic episode each; the
``baselines.ablation_top`` best are then fine-tuned separately, each from a copy of the
universal controller (weights, observation statistics, optimiser), with the rest of the
budget. The best fine-tuned pair wins.

A candidate's score is its mean return over ``run.eval_episodes`` deterministic episodes.

**Budget.** The same ``run.steps`` as N-LIMB, and every env step simulated for the search
counts: training rollouts, screening episodes and the evaluation that scores a candidate.
An evaluation episode is charged at its full length, ``env.max_episode_steps``, even when the
robot fell earlier, so the whole plan is fixed before the run starts and never exceeds the
budget. Training comes in whole PPO iterations (``ppo.num_steps x env.num_envs`` steps); what
a candidate's even share leaves over goes to the next candidate, so less than one iteration's
steps stay unspent, and none when the budget divides. The winner's gait recording is not
charged (N-LIMB's final evaluation is not either).

**Generalisation** (``--algorithm generalization --from RUN``): ``generalization.designs``
designs from the initial distribution, each trained separately for
``generalization.budget_fraction x run.steps`` env steps; then for each milestone checkpoint
of the N-LIMB run, the mean over designs of (universal controller's return on the design) /
(its separate controller's return), over the designs whose separate return is positive (a
ratio to a non-positive return says nothing).

Every stage (the universal controller, each separately trained design) is a
:class:`CoOptimizer`, checkpointed with the ledger of finished stages every
``run.checkpoint_every`` iterations and after each stage, so ``--resume`` continues the stage
in progress and never redoes a finished one.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import numpy as np

from ..engine.model import PaddedSizes
from ..engine.terrain import make_bank
from ..files import write_atomic
from ..grammar import Design, load_grammar
from .checkpoint import (
    CheckpointError,
    list_checkpoints,
    list_milestones,
    load_checkpoint,
    load_resumable,
    policy_only,
    remove_orphans,
)
from .config import ConfigError, TrainConfig, to_toml
from .coopt import CoOptimizer
from .distributed import resolve_devices
from .evaluate import evaluate_designs, load_controller
from .logger import RunLogger, drop_metrics_after
from .report import merge_baseline, plot_generalization, write_design_outputs
from .runner import Runner, stop_status


# ---- the budget plan -------------------------------------------------------------------------
def split_budget(steps: int, parts: int, iteration_steps: int, eval_steps: int, knob: str) -> list[int]:
    """Training iterations of ``parts`` candidates sharing ``steps``, each paying ``eval_steps``
    for its score; a share's remainder after whole iterations goes to the next candidate.
    ``knob`` names the setting to lower when a share is too small."""
    plan = []
    for i in range(parts):
        share = steps // (parts - i)
        iterations = (share - eval_steps) // iteration_steps
        if iterations < 1:
            raise ConfigError(
                f"a share of {share:,} env steps per candidate does not fit one PPO iteration "
                f"({iteration_steps:,} = ppo.num_steps x env.num_envs) plus the candidate's evaluation "
                f"({eval_steps:,} = run.eval_episodes x env.max_episode_steps); raise run.steps or lower {knob}")
        plan.append(iterations)
        steps -= iterations * iteration_steps + eval_steps
    return plan


def plan_budget(cfg: TrainConfig, algorithm: str) -> dict:
    """The whole run's plan: iterations of each stage and the steps charged for evaluations."""
    b = cfg.baselines
    total = cfg.run.steps
    iteration_steps = cfg.ppo.num_steps * cfg.env.num_envs
    eval_steps = cfg.run.eval_episodes * cfg.env.max_episode_steps
    if algorithm == "random-search":
        return {"candidates": split_budget(total, b.candidates, iteration_steps, eval_steps, "baselines.candidates")}
    universal = int(b.ablation_fraction * total) // iteration_steps
    screen_steps = b.ablation_screen * cfg.env.max_episode_steps
    rest = total - universal * iteration_steps - screen_steps
    if universal < 1 or rest < 0:
        raise ConfigError(
            f"ablation: {b.ablation_fraction:g} of run.steps = {total:,} gives the universal controller {universal} PPO "
            f"iterations and leaves {rest:,} env steps after screening {b.ablation_screen} designs "
            f"({screen_steps:,} steps at env.max_episode_steps each); raise run.steps or lower baselines.ablation_screen")
    return {"universal": universal, "screen_steps": screen_steps,
            "candidates": split_budget(rest, b.ablation_top, iteration_steps, eval_steps,
                                       "baselines.ablation_top or baselines.ablation_fraction")}


def initial_designs(grammar, n: int, seed: int) -> list[Design]:
    """``n`` designs from the initial distribution: every nonterminal picks a rule uniformly."""
    rng = np.random.default_rng(seed)
    return [grammar.sample(rng=rng, mode="rules") for _ in range(n)]


# ---- stages, ledger and checkpoints ----------------------------------------------------------
class Search:
    """The stages of one search run folder, the ledger of finished ones, and its checkpoints.

    The ledger (plain data, checkpointed) holds each finished stage's result by name, the env
    steps spent by finished stages, their PPO iterations, and the best pair's name. ``total``
    is the env steps the plan spends, for progress reports. ``state`` is the checkpoint to
    continue from; it must be of the same algorithm and plan.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, algorithm: str, plan: dict, total: int,
                 state: dict | None = None):
        self.cfg, self.run_dir, self.algorithm, self.total = cfg, Path(run_dir), algorithm, total
        self.wp_device, self.device = resolve_devices(cfg.run.device)
        self.grammar = load_grammar(cfg.grammar)
        self.sizes = PaddedSizes.for_grammar(self.grammar, cfg.env.sim.sphere_spacing)
        self.iteration_steps = cfg.ppo.num_steps * cfg.env.num_envs
        if state is not None:  # checked before anything in the folder is touched
            if state.get("algorithm", "nlimb") != algorithm:
                raise CheckpointError(f"{state['path']} is from a {state.get('algorithm', 'nlimb')} run, not {algorithm}")
            if state["ledger"]["plan"] != plan:
                raise ConfigError(f"{run_dir} was planned as {state['ledger']['plan']}, its settings now give {plan}; "
                                  "resume it with its own budget settings, or start a new run")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        remove_orphans(self.run_dir)
        write_atomic(self.run_dir / "config.toml", to_toml(cfg))
        if state is None:
            self.ledger = {"plan": plan, "results": {}, "spent": 0, "iterations": 0, "best": None}
            self.best = self.universal = self.stage = None
        else:
            self.ledger = state["ledger"]
            self.best, self.universal, self.stage = state["ppo"], state["universal"], state["stage"]
            drop_metrics_after(self.run_dir / "metrics.jsonl", state["iteration"])
        stage_steps = self.stage["state"]["counters"]["env_steps"] if self.stage else 0
        progress = copy.deepcopy(cfg)
        progress.run.steps = total
        logger = RunLogger(self.run_dir, progress, start_steps=self.ledger["spent"] + stage_steps,
                           resumed=state is not None)
        self.runner = Runner(self.run_dir, logger, keep_checkpoints=cfg.run.keep_checkpoints)

    def close(self) -> None:
        """Let the checkpoint in flight finish and close the logs (also after an error)."""
        self.runner.close()

    @property
    def results(self) -> dict:
        return self.ledger["results"]

    def state(self, stage: dict | None = None) -> dict:
        """A checkpoint's content: the ledger, the best pair's and the universal controllers, and
        the stage in progress. "ppo" is the best pair's controller: what `nlimb evaluate` loads
        from any run folder; it is only ever evaluated, so it is kept without its optimiser (at
        the gpu preset, a fifth of a checkpoint that travels between GPU slots)."""
        best = policy_only(self.best) if self.best is not None else None
        return {"algorithm": self.algorithm, "ledger": self.ledger, "ppo": best, "universal": self.universal,
                "stage": stage}

    def checkpoint(self) -> None:
        self.runner.writer.save(self.ledger["iterations"], self.state())

    def finish(self, name: str, result: dict, iterations: int, steps: int) -> None:
        self.results[name] = result
        self.ledger["spent"] += steps
        self.ledger["iterations"] += iterations
        self.checkpoint()

    def train(self, name: str, trainer: CoOptimizer, iterations: int, extra: dict) -> None:
        """Run ``iterations`` PPO iterations of ``trainer``, continuing stage ``name`` if the
        checkpoint was taken inside it."""
        if self.stage is not None and self.stage["name"] == name:
            trainer.load_state_dict(self.stage["state"])
        self.stage = None
        if not self.runner.learn(Stage(self, name, trainer, iterations, extra)):
            raise Stopped(self.runner.stop_signal)

    def stage_config(self, iterations: int) -> TrainConfig:
        cfg = copy.deepcopy(self.cfg)
        cfg.run.steps = iterations * self.iteration_steps
        return cfg

    # ---- the stages ------------------------------------------------------------------------
    def train_design(self, name: str, design: Design, iterations: int, index: int, init: dict | None = None) -> dict:
        """Train a controller on ``design`` alone (fresh, or from the controller state ``init``),
        then score it; the result is the ledger's entry ``name``."""
        if name in self.results:
            return self.results[name]
        cfg = self.stage_config(iterations)
        # Every env keeps this one design: the frozen distribution's resample is never due.
        cfg.coopt.resample_every = iterations * cfg.ppo.num_steps + 1
        trainer = CoOptimizer(cfg, frozen_distribution=True, designs=[design] * cfg.env.num_envs)
        if init is not None:
            # A copy: the optimiser would otherwise step the universal controller's moments in place.
            trainer.ppo.load_state_dict(copy.deepcopy(init))
        self.train(name, trainer, iterations, {"candidate": index})
        episodes = self.cfg.run.eval_episodes
        returns, _ = evaluate_designs(trainer.ppo, self.grammar, [design], self.cfg.env, device=self.wp_device,
                                      episodes=episodes, sizes=self.sizes)
        eval_steps = episodes * self.cfg.env.max_episode_steps
        result = {"design": design.to_json(), "id": design.id, "description": design.describe(),
                  "init": "universal" if init is not None else "fresh", "iterations": iterations,
                  "train_steps": trainer.env_steps, "eval_steps": eval_steps,
                  "returns": returns[0].tolist(), "return": float(returns[0].mean())}
        best = self.results.get(self.ledger["best"]) if self.ledger["best"] else None
        if best is None or result["return"] > best["return"]:
            self.best, self.ledger["best"] = trainer.ppo.state_dict(), name
        self.finish(name, result, iterations, trainer.env_steps + eval_steps)
        print(f"nlimb-train: {name}: design {design.id}, return {result['return']:.3f} after "
              f"{trainer.env_steps:,} training steps ({self.ledger['spent']:,} of {self.total:,} env steps spent)")
        return result

    def train_universal(self, iterations: int) -> dict:
        """The ablation's universal controller: N-LIMB with p_phi frozen at uniform."""
        if "universal" not in self.results:
            trainer = CoOptimizer(self.stage_config(iterations), frozen_distribution=True)
            self.train("universal", trainer, iterations, {})
            self.universal = trainer.ppo.state_dict()
            self.finish("universal", {"iterations": iterations, "train_steps": trainer.env_steps}, iterations,
                        trainer.env_steps)
            print(f"nlimb-train: universal controller trained for {trainer.env_steps:,} env steps")
        return self.universal

    def screen(self, designs: list[Design], universal: dict) -> np.ndarray:
        """One deterministic episode of each design under the universal controller."""
        if "screen" not in self.results:
            ppo = load_controller(self.cfg, universal, self.device)
            returns, _ = evaluate_designs(ppo, self.grammar, designs, self.cfg.env, device=self.wp_device, episodes=1,
                                          sizes=self.sizes)
            steps = len(designs) * self.cfg.env.max_episode_steps
            self.finish("screen", {"ids": [d.id for d in designs], "returns": returns[:, 0].tolist(),
                                   "eval_steps": steps}, 0, steps)
            print(f"nlimb-train: screened {len(designs)} designs with the universal controller")
        return np.array(self.results["screen"]["returns"])


class Stopped(Exception):
    """A signal stopped the search (its checkpoint is saved); ``signal`` is the signal's number."""

    def __init__(self, signal: int | None):
        super().__init__(signal)
        self.signal = signal


class Stage:
    """One stage's training as the runner sees it: the search's global counters (so metrics.jsonl
    reads as one run over the whole budget) and the search's checkpoint with the stage in it."""

    def __init__(self, search: Search, name: str, trainer: CoOptimizer, iterations: int, extra: dict):
        self.search, self.name, self.trainer, self.iterations, self.extra = search, name, trainer, iterations, extra

    @property
    def iteration(self) -> int:
        return self.search.ledger["iterations"] + self.trainer.iteration

    @property
    def env_steps(self) -> int:
        return self.search.ledger["spent"] + self.trainer.env_steps

    def done(self) -> bool:
        return self.trainer.iteration >= self.iterations

    def run_iteration(self) -> dict:
        return {**self.trainer.run_iteration(), **self.extra, "iteration": self.iteration, "env_steps": self.env_steps}

    def checkpoint_due(self) -> bool:
        """Every run.checkpoint_every iterations of the stage; its end is checkpointed once it is scored."""
        return self.trainer.iteration % self.search.cfg.run.checkpoint_every == 0 and not self.done()

    def checkpoint_state(self) -> dict:
        self.trainer.ppo.check_finite(normalizer=True)  # never a checkpoint of a diverged controller
        return self.search.state({"name": self.name, "state": self.trainer.state_dict()})


# ---- the algorithms --------------------------------------------------------------------------
def random_search(search: Search) -> list[str]:
    cfg = search.cfg
    plan = search.ledger["plan"]["candidates"]
    designs = initial_designs(search.grammar, len(plan), cfg.run.seed)
    names = [f"candidate {i + 1}/{len(plan)}" for i in range(len(plan))]
    for i, (name, design, iterations) in enumerate(zip(names, designs, plan)):
        search.train_design(name, design, iterations, i)
    return names


def ablation(search: Search) -> list[str]:
    cfg = search.cfg
    plan = search.ledger["plan"]
    universal = search.train_universal(plan["universal"])
    designs = initial_designs(search.grammar, cfg.baselines.ablation_screen, cfg.run.seed)
    returns = search.screen(designs, universal)
    top = np.argsort(-returns, kind="stable")[: len(plan["candidates"])]
    names = [f"fine-tune {k + 1}/{len(top)}" for k in range(len(top))]
    for k, (name, i, iterations) in enumerate(zip(names, top, plan["candidates"])):
        search.train_design(name, designs[i], iterations, k, init=universal)
    return names


def run_baseline(cfg: TrainConfig, run_dir: Path, state: dict | None, compare_with: Path | None = None) -> int:
    """nlimb-train --algorithm random-search | ablation: the search (continuing from the
    checkpoint ``state`` if given), then its outputs."""
    algorithm = cfg.run.algorithm
    plan = plan_budget(cfg, algorithm)  # a bad budget fails before anything is written
    search = Search(cfg, run_dir, algorithm, plan, cfg.run.steps, state)
    if state is not None:
        print(f"nlimb-train: resumed {run_dir}: {', '.join(search.results) or 'no stage'} done, "
              f"{search.ledger['spent']:,} env steps spent")
    try:
        names = (random_search if algorithm == "random-search" else ablation)(search)
        search.runner.writer.wait()
    except Stopped as e:
        by, code = stop_status(e.signal)
        print(f"nlimb-train: stopped by {by}; checkpoint saved, continue with --resume {run_dir}", file=sys.stderr)
        return code
    finally:
        search.close()
    result = write_baseline_outputs(search, names)
    if compare_with is not None:
        merge_baseline(compare_with, algorithm, {k: result[k] for k in ("best_return", "best_design", "env_steps")}
                       | {"run": str(run_dir)})
        print(f"nlimb-train: added {algorithm} to {compare_with / 'baselines.json'} and its plot")
    print(f"nlimb-train: done, {algorithm}: best design {result['best_design']} (return {result['best_return']:.3f}): "
          f"{result['best_description']}. {result['env_steps']:,} of {cfg.run.steps:,} env steps. Results in {run_dir}/")
    return 0


def write_baseline_outputs(search: Search, names: list[str]) -> dict:
    """baseline.json, and the best pair's design JSON, USD and gait as an N-LIMB run writes them."""
    cfg, ledger = search.cfg, search.ledger
    best = search.results[ledger["best"]]
    design = Design.from_json(best["design"])
    env = cfg.env
    terrain = make_bank(env.terrain, env.terrain_count, seed=env.terrain_seed, **env.terrain_params)[0]
    files = write_design_outputs(load_controller(cfg, search.best, search.device), search.grammar, design, env,
                                 search.run_dir, device=search.wp_device, sizes=search.sizes, terrain=terrain)
    candidates = [{"name": n, **{k: v for k, v in search.results[n].items() if k != "design"}} for n in names]
    eval_steps = sum(c["eval_steps"] for c in candidates) + search.results.get("screen", {}).get("eval_steps", 0)
    result = {
        "algorithm": search.algorithm,
        "best_return": best["return"],
        "best_design": best["id"],
        "best_description": best["description"],
        "best_candidate": ledger["best"],
        "env_steps": ledger["spent"],
        "budget": {"run_steps": cfg.run.steps, "spent": ledger["spent"], "unspent": cfg.run.steps - ledger["spent"],
                   "evaluation_steps": eval_steps, "training_steps": ledger["spent"] - eval_steps,
                   "iteration_steps": search.iteration_steps, "plan": ledger["plan"],
                   "evaluation": "every evaluation episode is charged env.max_episode_steps steps"},
        "terrain": env.terrain,
        "grammar": cfg.grammar,
        "candidates": candidates,
        "files": files,
    }
    if "universal" in search.results:
        result["universal"] = search.results["universal"]
        result["screen"] = search.results["screen"]
    write_atomic(search.run_dir / "baseline.json", json.dumps(result, indent=1))
    return result


# ---- the generalisation study ----------------------------------------------------------------
def generalization_study(cfg: TrainConfig, run_dir: Path) -> int:
    """nlimb-train --algorithm generalization --from RUN: writes RUN/generalization.json and .png.

    The separately trained controllers live in RUN/generalization/, a run folder of their own
    (config, metrics, checkpoints): running the command again continues where it stopped.
    """
    g = cfg.generalization
    points = study_checkpoints(run_dir)
    work = run_dir / "generalization"
    iteration_steps = cfg.ppo.num_steps * cfg.env.num_envs
    plan = {"designs": g.designs, "iterations": max(1, int(g.budget_fraction * cfg.run.steps) // iteration_steps)}
    state = load_resumable(work) if list_checkpoints(work) else None
    total = g.designs * (plan["iterations"] * iteration_steps + cfg.run.eval_episodes * cfg.env.max_episode_steps)
    search = Search(cfg, work, "generalization", plan, total, state)
    designs = initial_designs(search.grammar, g.designs, cfg.run.seed)
    try:
        separate = [search.train_design(f"design {i + 1}/{len(designs)}", d, plan["iterations"], i)["return"]
                    for i, d in enumerate(designs)]
        search.runner.writer.wait()
    except Stopped as e:
        by, code = stop_status(e.signal)
        print(f"nlimb-train: stopped by {by}; checkpoint saved, run the same command to continue", file=sys.stderr)
        return code
    finally:
        search.close()

    checkpoints = []
    for path, steps, ppo_state in points:
        # Scored like the separate controllers: run.eval_episodes deterministic episodes.
        universal = load_controller(cfg, ppo_state, search.device)
        returns, _ = evaluate_designs(universal, search.grammar, designs, cfg.env, device=search.wp_device,
                                      episodes=cfg.run.eval_episodes, sizes=search.sizes)
        returns = returns.mean(axis=1)
        ratios = [float(u / s) if s > 0 else None for u, s in zip(returns, separate)]
        valid = [r for r in ratios if r is not None]
        checkpoints.append({
            "env_steps": steps,
            "fraction": float(np.mean(valid)) if valid else None,
            "budget_fraction": steps / cfg.run.steps,
            "designs_compared": len(valid),
            "universal_returns": returns.tolist(),
            "ratios": ratios,
            "checkpoint": str(path.relative_to(run_dir)),
        })
        print(f"nlimb-train: universal controller at {steps:,} steps: "
              + (f"{checkpoints[-1]['fraction']:.3f}" if valid else "n/a") + " of the separate controllers' return")
    study = {
        "t0": cfg.coopt.t0,
        "run_steps": cfg.run.steps,
        "separate_steps": plan["iterations"] * iteration_steps,
        "episodes": cfg.run.eval_episodes,
        "designs": [{"id": d.id, "description": d.describe(), "separate_return": s} for d, s in zip(designs, separate)],
        "checkpoints": checkpoints,
    }
    write_atomic(run_dir / "generalization.json", json.dumps(study, indent=1))
    plotted = plot_generalization(study, run_dir / "generalization.png")
    print(f"nlimb-train: wrote {run_dir / 'generalization.json'}" + (f" and {plotted}" if plotted else
          " (no plot: no design's separate controller has a positive return)"))
    return 0


def study_checkpoints(run_dir: Path) -> list[tuple[Path, int, dict]]:
    """(checkpoint, env steps, controller state) of an N-LIMB run's milestones and its last
    checkpoint, by env steps."""
    found = {}
    for path in list_milestones(run_dir) + list_checkpoints(run_dir)[-1:]:
        state = load_checkpoint(path)
        if state.get("algorithm", "nlimb") != "nlimb":
            raise CheckpointError(f"{path} is from a {state['algorithm']} run; the study needs an N-LIMB run")
        found.setdefault(state["counters"]["env_steps"], (path, state["ppo"]))
    if not found:
        raise CheckpointError(f"no checkpoints in {run_dir / 'checkpoints'} (not an nlimb run folder?)")
    return [(path, steps, ppo) for steps, (path, ppo) in sorted(found.items())]
