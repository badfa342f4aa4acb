"""Experiment driver: the paper's runs (section VI) in resumable chunks, and docs/RESULTS.md.

For each terrain x method (``nlimb``, ``random-search``, ``ablation``) x seed it runs one
``nlimb-train`` run, all with the same budget of env steps (the baselines count their training,
screening and evaluation episodes in it; learn/baselines.py) and design updates from a tenth
of it (T0 = budget / 10); then the generalisation study (``--algorithm generalization --from``)
of the first seed's N-LIMB run on the chosen terrains.

GPU time comes in slots of a few minutes, so every run goes in chunks of at most
``--chunk-minutes``: the driver starts ``nlimb-train`` (or ``--resume RUN``), sends SIGTERM at
the chunk's end and waits for it to stop. N-LIMB stops at the end of an iteration with a
checkpoint (exit 143) and loses nothing; a process without a SIGTERM handler dies and resumes
from its last checkpoint (``run.checkpoint_every`` iterations, 1 by default); the study
continues from its own checkpoints in RUN/generalization/. After every chunk the state file
(``DIR/state.json``, written atomically) records each run's status, its chunks, env steps,
wall time, and the commit and card of every chunk, so running the command again continues
whichever run is unfinished. ``--parallel N`` runs chunks of N runs at once, each its own process
on the same card (never two runs of one terrain and seed); a chunk records the seconds it shared
the card (``shared_s``), and the report says how much of a method's wall time was shared.

    python tools/experiments.py plan                      # the runs, budget and estimated time
    python tools/experiments.py run --max-minutes 9       # chunks until the time is spent
    python tools/experiments.py run --only gaps/ablation  # only these runs (terrain/method/seed)
    python tools/experiments.py status
    python tools/experiments.py report                    # docs/results/ and docs/RESULTS.md
    python tools/experiments.py restore --from docs/results   # a lost folder, rebuilt from a report
    python tools/experiments.py redo --only gaps --why "..."  # these runs start again, the reason kept
    python tools/experiments.py equate --from same.json     # two codes train alike (tools/same_training.py)

Between GPU slots, each a fresh machine, the folder travels in part (tools/device/experiments_chunk.sh):

    python tools/experiments.py export --to .exp/experiments   # here: what later chunks read
    python tools/experiments.py export --to .exp/packed --packed   # or that, compressed, and there:
    python tools/experiments.py unpack --dir .exp/packed/experiments --archive .exp/packed/experiments.tgz
    python tools/experiments.py run --dir .exp/experiments --max-minutes 7   # there
    python tools/experiments.py pack --dir .exp/experiments --archive $OUT/experiments.tgz  # there
    python tools/experiments.py unpack --archive /work/.device/N/experiments.tgz           # here

The experiment folder is the only home of unfinished runs' checkpoints; ``report`` keeps the
state file and every run's raw files in docs/results, with the milestones (controllers only) of
a finished N-LIMB run whose study has yet to finish. If the folder is lost (a fresh workspace),
``restore --from docs/results`` rebuilds it: finished runs keep their results, an unfinished run
starts again (its chunks kept as ``lost_chunks``), and a study whose N-LIMB run's milestones
were not kept waits for ``redo --only TERRAIN/nlimb/SEED``.

Each chunk records ``git rev-parse HEAD`` (``+dirty`` with uncommitted changes; in an exported
copy, the commit it was exported at, since the GPU machine's tree has another .git; or
``NLIMB_COMMIT=<hash>``) and the card (``torch.cuda.get_device_name()``, or CPU). The run folders must survive between slots:
the state file names them relative to ``--dir``, so the folder can move as a whole.

The protocol (``--profile``, ``--budget``, ``--seeds``, ``--terrains``, ``--methods``,
``--generalization``, ``--grammar``, ``--set``) is fixed by the first ``plan`` or ``run`` in the
state file; later commands use it, and refuse options that contradict it. ``--profile gpu`` is the
real protocol; ``--profile tiny`` is the same protocol on the CPU at a budget of a few hundred
env steps, for the test.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import math
import os
import platform
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tarfile
import textwrap
import time
from collections import Counter
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import torch
from matplotlib.figure import Figure  # no pyplot: figures for files only, no backend or window

from nlimb.files import write_atomic
from nlimb.learn import cli
from nlimb.learn.baselines import plan_budget
from nlimb.learn.checkpoint import list_checkpoints, list_milestones, load_checkpoint
from nlimb.learn.config import ConfigError
from nlimb.learn.logger import read_metrics
from nlimb.provenance import ROOT, code_digest, git_commit

EXIT_BAD_INPUT = 2
STATE_FORMAT, STATE_VERSION = "nlimb-experiments", 1
TERRAINS = ("flat", "gaps", "walls")
METHODS = ("nlimb", "random-search", "ablation")
STUDY = "generalization"
# The reference's N-LIMB returns at 1e9 env steps, in its units: the episode's reward scaled
# by 0.01, as its PPO scaled rewards (paper VI).
REFERENCE_RETURNS = {"flat": 170.1, "gaps": 123.5, "walls": 81.7}
REFERENCE_SCALE = 0.01
# The figures' colours per method, the same in every figure.
COLOURS = {"nlimb": "C0", "random-search": "C1", "ablation": "C2"}


@dataclass(frozen=True)
class Profile:
    """Settings every run of a protocol shares, and what the plan's estimate assumes."""

    preset: str  # nlimb-train --preset
    budget: int  # default env steps per run
    args: tuple[str, ...]  # more nlimb-train options for every run
    steps_per_s: float  # throughput assumed before a chunk has measured one [env steps/s]
    start_s: float  # start-up and outputs of one chunk, assumed likewise [s]
    torch_threads: int | None  # OMP/MKL threads of each run (None: torch's default)
    min_chunk_s: float  # a chunk shorter than this is not started: it would train little past its start-up [s]


PROFILES = {
    # The gpu preset (8192 envs x 32 steps) on one card, at about 255,000 env-steps/s with
    # learning, resamples and checkpoints (the loop's mean, docs/PERFORMANCE.md); 100M steps is
    # the issue's least budget. One rolling checkpoint per run: run folders travel between GPU
    # slots, and every copy counts.
    "gpu": Profile("gpu", 100_000_000, ("--set", "run.keep_checkpoints=1"), 255_000.0, 90.0, None, 120.0),
    # The bookkeeping, not the gait: a network of a few thousand weights, 4 envs x 8 steps per
    # iteration, 20-step episodes, and the baselines shrunk so that 320 steps fit their plans.
    "tiny": Profile("cpu", 320, (
        "--device", "cpu", "--envs", "4",
        "--set", "model.embed_dim=8", "--set", "model.ff_dim=32", "--set", "model.terrain_hidden=16",
        "--set", "model.head_hidden=16", "--set", "ppo.num_steps=8", "--set", "env.max_episode_steps=20",
        "--set", "env.terrain_count=1", "--set", "run.eval_episodes=1", "--set", "coopt.resample_every=24",
        "--set", "coopt.design_batch=4", "--set", "coopt.top_designs=1", "--set", "baselines.candidates=2",
        "--set", "baselines.ablation_screen=2", "--set", "baselines.ablation_top=1",
        "--set", "generalization.designs=2", "--set", "generalization.budget_fraction=0.2",
        "--set", "run.host_workers=0",
    ), 60.0, 10.0, 1, 0.0),
}


class DriverError(Exception):
    """Bad input to the driver: one line, exit 2."""


def now_utc() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


# ---- the protocol and its runs ----------------------------------------------------------------
PROTOCOL_OPTIONS = ("profile", "budget", "seeds", "terrains", "methods", "generalization", "grammar", "sets")


def make_protocol(args, saved: dict | None) -> dict:
    """The protocol: the saved one, with the options given checked against it; or, with no
    state yet, the options given over the profile's defaults."""
    given = {name: getattr(args, name) for name in PROTOCOL_OPTIONS if getattr(args, name) is not None}
    if saved is not None:
        differ = [f"--{name} ({saved[name]!r} in the state file)" for name, value in given.items()
                  if normalise(name, value) != saved[name]]
        if differ:
            raise DriverError(f"{args.dir}/state.json was planned with other settings: {', '.join(differ)}; "
                              "leave them out, or use another --dir")
        return saved
    profile = given.get("profile", "gpu")
    budget = normalise("budget", given.get("budget", PROFILES[profile].budget))
    protocol = {
        "profile": profile,
        "budget": budget,
        "t0": budget // 10,  # the paper's proportion: design updates from 1e8 of 1e9 steps
        "seeds": normalise("seeds", given.get("seeds", [0, 1])),
        "terrains": normalise("terrains", given.get("terrains", list(TERRAINS))),
        "methods": normalise("methods", given.get("methods", list(METHODS))),
        "generalization": normalise("generalization", given.get("generalization", None)),
        "grammar": given.get("grammar"),
        "sets": normalise("sets", given.get("sets", [])),
    }
    if protocol["generalization"] is None:
        protocol["generalization"] = protocol["terrains"][:1]
    if len(protocol["seeds"]) != len(set(protocol["seeds"])):
        raise DriverError(f"--seeds repeats a seed: {protocol['seeds']}")
    if "nlimb" not in protocol["methods"] and protocol["generalization"]:
        raise DriverError("the generalisation study needs the nlimb method; add it to --methods or give --generalization none")
    unknown = [t for t in protocol["generalization"] if t not in protocol["terrains"]]
    if unknown:
        raise DriverError(f"--generalization {' '.join(unknown)}: not among --terrains {' '.join(protocol['terrains'])}")
    return protocol


def normalise(name: str, value):
    """An option's value as the state file keeps it."""
    if name == "budget":
        if not math.isfinite(value) or value != int(value) or value <= 0:
            raise DriverError(f"--budget must be a positive whole number of env steps, got {value}")
        return int(value)
    if name == "generalization" and value is not None:
        return [] if value == ["none"] else list(value)
    if name in ("seeds", "terrains", "methods", "sets") and value is not None:
        return list(value)
    return value


def run_key(terrain: str, method: str, seed: int) -> str:
    return f"{terrain}/{method}/s{seed}"


def planned_runs(protocol: dict) -> list[dict]:
    """Every run, in the order the driver does them: per terrain, seed by seed the methods,
    then the terrain's generalisation study (of its first seed's N-LIMB run)."""
    runs = []
    for terrain in protocol["terrains"]:
        for seed in protocol["seeds"]:
            for method in protocol["methods"]:
                runs.append({"key": run_key(terrain, method, seed), "terrain": terrain, "method": method,
                             "seed": seed, "dir": f"{terrain}/{method}-s{seed}"})
        if terrain in protocol["generalization"]:
            seed = protocol["seeds"][0]
            runs.append({"key": run_key(terrain, STUDY, seed), "terrain": terrain, "method": STUDY, "seed": seed,
                         "dir": f"{terrain}/nlimb-s{seed}/generalization"})
    return runs


def nlimb_dir(run: dict) -> str:
    return f"{run['terrain']}/nlimb-s{run['seed']}"


def matches(key: str, patterns: list[str] | None) -> bool:
    """``--only`` patterns: terrain[/method[/seed]], the seed as 1 or s1."""
    if not patterns:
        return True
    parts = key.split("/")
    for pattern in patterns:
        want = [p for p in pattern.strip("/").split("/") if p]
        if len(want) == 3 and not want[2].startswith("s"):
            want[2] = f"s{want[2]}"
        if want == parts[:len(want)]:
            return True
    return False


# ---- the state file ---------------------------------------------------------------------------
class Experiment:
    """One experiment folder: its state file and run folders."""

    def __init__(self, root: Path, protocol: dict, state: dict | None):
        self.root, self.protocol = root, protocol
        self.profile = PROFILES[protocol["profile"]]
        self.runs = planned_runs(protocol)
        self.state = state or {"format": STATE_FORMAT, "version": STATE_VERSION, "created": now_utc(),
                               "protocol": protocol, "runs": {}}
        for run in self.runs:
            self.state["runs"].setdefault(run["key"], {"dir": run["dir"], "status": "pending", "env_steps": 0,
                                                       "wall_s": 0.0, "chunks": []})

    @staticmethod
    def load_state(root: Path) -> dict | None:
        path = root / "state.json"
        if not path.exists():
            return None
        try:
            state = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DriverError(f"{path} is not a readable state file: {e}") from None
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise DriverError(f"{path} is not an experiments state file")
        if state.get("version") != STATE_VERSION:
            raise DriverError(f"{path} has version {state.get('version')!r}; this driver reads {STATE_VERSION}")
        return state

    def save(self) -> None:
        self.state["updated"] = now_utc()
        write_atomic(self.root / "state.json", json.dumps(self.state, indent=1))

    def record(self, run: dict) -> dict:
        return self.state["runs"][run["key"]]

    def path(self, relative: str) -> Path:
        return self.root / relative

    def urgency(self, run: dict) -> tuple[bool, bool, int]:
        """Sort key of the runs to do: a started run first (partial, or failed with steps
        done), then a study that can start, then seed by seed in the plan's order (the sort is
        stable). The first two hold data that every export must carry until they finish: a
        started run's checkpoint, the milestones the study reads. Seed by seed, so that GPU time
        cut short leaves every terrain and method with a seed rather than one terrain with all."""
        record = self.record(run)
        started = record["status"] == "partial" or (record["status"] == "failed" and record["env_steps"] > 0)
        return not started, run["method"] != STUDY, run["seed"]

    def nlimb_record(self, run: dict) -> dict:
        """The state record of the N-LIMB run of ``run``'s terrain and seed (a study's source)."""
        return self.state["runs"][run_key(run["terrain"], "nlimb", run["seed"])]

    def blocked(self, run: dict) -> bool:
        """The study waits for its N-LIMB run, and cannot start without that run's milestones."""
        return run["method"] == STUDY and (self.nlimb_record(run)["status"] != "done" or self.milestones_lost(run))

    def shown_status(self, run: dict) -> str:
        """The recorded status, with "blocked" for a pending study that cannot start yet (as
        ``status`` and the report show it)."""
        status = self.record(run)["status"]
        return "blocked" if status == "pending" and self.blocked(run) else status

    def milestones_lost(self, run: dict) -> bool:
        """The study is unfinished, its N-LIMB run is done, and that run's milestone checkpoints
        are gone (a folder rebuilt by ``restore``, which has no checkpoints)."""
        return run["method"] == STUDY and self.record(run)["status"] != "done" \
            and self.nlimb_record(run)["status"] == "done" and not list_milestones(self.path(nlimb_dir(run)))

    def forget(self, run: dict, why: str) -> None:
        """``run`` starts again: its chunks move to ``lost_chunks`` (with ``why``), and its steps
        and wall time no longer count."""
        record = self.record(run)
        record.setdefault("lost_chunks", []).extend({**c, "lost": why} for c in record["chunks"])
        record.update(status="pending", env_steps=0, wall_s=0.0, chunks=[])

    # ---- commands of a run -----------------------------------------------------------------
    def fresh_command(self, run: dict) -> list[str]:
        p = self.protocol
        argv = [*common_options(self), "--terrain", run["terrain"], "--steps", str(p["budget"]), "--t0", str(p["t0"]),
                "--seed", str(run["seed"]), "--out", str(self.path(run["dir"])), "--no-progress"]
        if run["method"] != "nlimb":
            argv += ["--algorithm", run["method"]]
        return argv

    def command(self, run: dict) -> tuple[list[str], str]:
        """nlimb-train's arguments for the next chunk of ``run``, and how it starts."""
        if run["method"] == STUDY:  # it continues from RUN/generalization/ by itself
            self.clear_unusable(run)
            return ["--algorithm", STUDY, "--from", str(self.path(nlimb_dir(run))), "--no-progress"], "study"
        compare = []
        nlimb = self.path(nlimb_dir(run))
        if run["method"] != "nlimb" and (nlimb / "config.toml").exists():
            # Its best return joins the N-LIMB run's baselines.json, reward plot and summary.
            compare = ["--compare-with", str(nlimb)]
        if self.clear_unusable(run):
            return self.fresh_command(run) + compare, "fresh"
        return ["--resume", str(self.path(run["dir"])), "--no-progress", *compare], "resume"

    def clear_unusable(self, run: dict) -> bool:
        """True if the run starts afresh. A folder a chunk left without any checkpoint holds
        nothing to resume from (a stop during start-up); it goes, so the fresh start neither
        trips over it nor appends to its metrics."""
        folder = self.path(run["dir"])
        if list_checkpoints(folder):
            return False
        if folder.exists():
            shutil.rmtree(folder)
        return True

    def done_marker(self, run: dict) -> Path:
        name = {"nlimb": "summary.json", STUDY: "../generalization.json"}.get(run["method"], "baseline.json")
        return (self.path(run["dir"]) / name).resolve()

    def progress(self, run: dict) -> int:
        """Env steps the run has logged (its metrics' last line)."""
        return int(last_metrics(self.path(run["dir"]) / "metrics.jsonl").get("env_steps", 0))

    def validate(self) -> None:
        """Every run's configuration and budget plan, before anything runs (one line if bad)."""
        for run in self.runs:
            if run["method"] == STUDY:
                continue
            try:
                cfg, _, _ = cli.resolve_config(cli.parser().parse_args(self.fresh_command(run)))
                if run["method"] != "nlimb":
                    plan_budget(cfg, run["method"])
            except ConfigError as e:
                raise DriverError(f"{run['key']}: {e}") from None


def common_options(exp: Experiment) -> list[str]:
    """The nlimb-train options every run of the protocol shares."""
    p = exp.protocol
    return ["--preset", exp.profile.preset, *exp.profile.args, *(["--grammar", p["grammar"]] if p["grammar"] else []),
            *(item for s in p["sets"] for item in ("--set", s))]


def last_metrics(path: Path) -> dict:
    """The last whole line of a metrics.jsonl ({} if none)."""
    if not path.exists():
        return {}
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 65536))
        lines = f.read().decode(errors="replace").splitlines()
    for line in reversed(lines):
        try:
            return json.loads(line)
        except json.JSONDecodeError:  # the line a kill cut short
            continue
    return {}


def running_commit(exp: Experiment) -> str:
    """The commit of the code a chunk runs: NLIMB_COMMIT if set; in an exported copy, the
    commit it was exported at (the GPU machine's copy of the tree travels with its own code but
    not this checkout's .git); else :func:`git_commit`."""
    if os.environ.get("NLIMB_COMMIT"):
        return os.environ["NLIMB_COMMIT"]
    carried = exp.root / CARRIED
    if carried.exists():
        exported_at = json.loads(carried.read_text()).get("commit")
        if exported_at:
            return exported_at
    return git_commit()


def card_name(exp: Experiment) -> str:
    """The card the runs use: what torch names, or CPU where they run on the CPU."""
    on_cpu = "cpu" in exp.profile.args or "run.device=cpu" in exp.protocol["sets"]
    if on_cpu or not torch.cuda.is_available():
        return "CPU"
    return torch.cuda.get_device_name()


# ---- running chunks ---------------------------------------------------------------------------
class Stop:
    """SIGTERM / Ctrl-C to the driver: every chunk in flight stops cleanly, then the driver."""

    def __init__(self):
        self.signal = None
        self.previous = {s: signal.signal(s, self.handle) for s in (signal.SIGTERM, signal.SIGINT)}

    def handle(self, signum, _frame):
        self.signal = signum

    def restore(self):
        for s, old in self.previous.items():
            signal.signal(s, old)


class Chunk:
    """One chunk of ``run`` in flight: its ``nlimb-train`` process, until the monotonic time
    ``end`` (or ``--chunk-iterations`` iterations). ``poll`` signals and reaps it, ``finish``
    records how it ended: finished, stopped, terminated, killed, interrupted (the driver was
    stopped) or failed."""

    def __init__(self, exp: Experiment, run: dict, end: float, args, commit: str, code: str, card: str):
        self.exp, self.run, self.end, self.args = exp, run, end, args
        self.record = exp.record(run)
        argv, start_kind = exp.command(run)
        self.log_path = exp.root / "logs" / (run["key"].replace("/", "_") + ".log")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.metrics_path = exp.path(run["dir"]) / "metrics.jsonl"
        before = 0 if start_kind == "fresh" else exp.progress(run)
        self.first_iteration = last_metrics(self.metrics_path).get("iteration", 0) if start_kind != "fresh" else 0
        self.chunk = {"index": len(self.record["chunks"]) + 1, "started": now_utc(), "start": start_kind,
                      "commit": commit, "code": code, "card": card, "host": platform.node(), "env_steps_before": before}
        self.record["status"], self.record["active"] = "running", self.chunk
        exp.save()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        threads = exp.profile.torch_threads  # tiny networks: more threads only contend
        if threads is None and args.parallel > 1 and "OMP_NUM_THREADS" not in os.environ:
            threads = max(1, (os.cpu_count() or 1) // args.parallel)  # the runs share the host's cores
        if threads:
            env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        print(f"experiments: {run['key']} chunk {self.chunk['index']} ({start_kind}, {before:,} env steps)", flush=True)
        self.started = self.polled = time.monotonic()
        self.shared_s = 0.0  # wall time with another chunk on the same machine
        self.signalled = self.killed = self.ended_at = None
        with open(self.log_path, "a") as log:
            log.write(f"\n==== chunk {self.chunk['index']} {self.chunk['started']}: nlimb-train {' '.join(argv)}\n")
            log.flush()
            self.proc = subprocess.Popen([sys.executable, "-m", "nlimb.learn.train", *argv], stdout=log,
                                         stderr=subprocess.STDOUT, env=env)

    def poll(self, stop: Stop, others: int) -> bool:
        """Signal the process when its time is up (or the driver is stopped), kill it once the
        grace has run out; True once it has exited. ``others``: chunks running beside it."""
        at = time.monotonic()
        if others:
            self.shared_s += at - self.polled
        self.polled = at
        if self.proc.poll() is not None:
            return True
        if self.signalled is None:
            iterations = self.args.chunk_iterations and \
                last_metrics(self.metrics_path).get("iteration", 0) - self.first_iteration >= self.args.chunk_iterations
            if at >= self.end or stop.signal is not None or iterations:
                self.proc.send_signal(signal.SIGTERM)  # N-LIMB: stop at the iteration's end, checkpointed
                self.signalled = at
        elif self.killed is None and at - self.signalled > self.args.grace:
            self.proc.kill()
            self.killed = at
        return False

    def finish(self, stop: Stop) -> str:
        exp, run, record, chunk = self.exp, self.run, self.record, self.chunk
        self.ended_at = time.monotonic()
        wall = self.ended_at - self.started
        code = self.proc.returncode
        if code == 0 and exp.done_marker(run).exists():
            ended = "finished"
        elif (self.signalled is not None or stop.signal is not None) and \
                code in (143, 130, -signal.SIGTERM, -signal.SIGINT, -signal.SIGKILL):
            # 143/130: stopped at an iteration's end with a checkpoint; -SIGTERM: a process without
            # a handler died, and resumes from its last checkpoint; -SIGKILL: the grace ran out.
            # (A Ctrl-C reaches the run as well as the driver, and may end it before the SIGTERM.)
            ended = {143: "stopped", 130: "stopped", -signal.SIGTERM: "terminated"}.get(code, "killed")
            if stop.signal is not None:
                ended = "interrupted"
        else:
            ended = "failed"
        after = exp.progress(run)
        chunk.update(wall_s=round(wall, 3), exit=code, ended=ended, env_steps_after=after)
        if self.shared_s > 0:
            chunk["shared_s"] = round(min(self.shared_s, wall), 3)
        if ended == "failed":
            chunk["log_tail"] = self.log_path.read_text(errors="replace").splitlines()[-15:]
        del record["active"]
        record["chunks"].append(chunk)
        record["wall_s"] = round(record["wall_s"] + wall, 3)
        record["env_steps"] = final_steps(exp, run) if ended == "finished" else after
        record["status"] = {"finished": "done", "failed": "failed"}.get(ended, "partial")
        exp.save()
        print(f"experiments: {run['key']} chunk {chunk['index']} {ended} after {wall:.0f} s at "
              f"{record['env_steps']:,} env steps (exit {code})" + (f"; log: {self.log_path}" if ended == "failed" else ""),
              flush=True)
        return ended


def final_steps(exp: Experiment, run: dict) -> int:
    """A finished run's env steps: as its result file states them (the study: its ledger's,
    scoring episodes included)."""
    if run["method"] == STUDY:
        return int(load_checkpoint(exp.path(run["dir"]))["ledger"]["spent"])
    data = json.loads(exp.done_marker(run).read_text())
    return int(data["env_steps"])


def chunk_steps(chunk: dict) -> int:
    """The env steps a chunk added (none if it ended before it logged any)."""
    return max(0, (chunk.get("env_steps_after") or 0) - chunk["env_steps_before"])


def close_abandoned_chunks(exp: Experiment) -> None:
    """A chunk left 'running' by a driver that was killed: recorded as lost, the run resumes."""
    for run in exp.runs:
        record = exp.record(run)
        chunk = record.pop("active", None)
        if chunk is not None:
            chunk.update(ended="driver-killed", env_steps_after=exp.progress(run), wall_s=None)
            record["chunks"].append(chunk)
            record["env_steps"] = chunk["env_steps_after"]
            record["status"] = "partial"
    exp.save()


def forget_lost_progress(exp: Experiment) -> None:
    """An unfinished run that recorded env steps but has no checkpoint left to resume from (its
    folder was rebuilt by ``restore``) starts again, and says so."""
    def progress_lost(run: dict) -> bool:
        record = exp.record(run)
        return record["status"] not in ("done", "pending") and record["env_steps"] > 0 \
            and not list_checkpoints(exp.path(run["dir"]))

    lost = [r for r in exp.runs if progress_lost(r)]
    for run in lost:
        print(f"experiments: {run['key']}: its checkpoints are gone ({exp.record(run)['env_steps']:,} env steps "
              "recorded); it starts again", flush=True)
        exp.forget(run, "checkpoints gone")
    if lost:
        exp.save()


def report_lost_milestones(exp: Experiment) -> None:
    for run in exp.runs:
        if exp.milestones_lost(run):
            nlimb = run_key(run["terrain"], "nlimb", run["seed"])
            print(f"experiments: {run['key']} cannot start: the milestone checkpoints of {nlimb} are gone; "
                  f"`experiments.py redo --only {nlimb}` runs it again, and the study after it", flush=True)


def shares_folder(a: dict, b: dict) -> bool:
    """Runs of one terrain and seed write into the N-LIMB run's folder (a baseline's
    ``--compare-with`` redraws its plot and summary; the study trains from its milestones), so
    they never run at the same time."""
    return a["terrain"] == b["terrain"] and a["seed"] == b["seed"]


def next_run(exp: Experiment, args, skip: set[str], busy: list[dict]) -> dict | None:
    """The most urgent run that may start beside the ``busy`` ones, or None."""
    todo = sorted((r for r in exp.runs if matches(r["key"], args.only) and exp.record(r)["status"] != "done"
                   and r["key"] not in skip and not exp.blocked(r) and not any(shares_folder(r, b) for b in busy)),
                  key=exp.urgency)
    return todo[0] if todo else None


def command_run(exp: Experiment, args) -> int:
    close_abandoned_chunks(exp)
    forget_lost_progress(exp)
    report_lost_milestones(exp)
    commit, code, card = running_commit(exp), code_digest(), card_name(exp)
    started = time.monotonic()
    deadline = started + args.max_minutes * 60 if args.max_minutes is not None else math.inf
    stop = Stop()
    failed_now, active, ran, parallel = set(), [], [], args.parallel
    try:
        while True:
            # Chunks start until --parallel run at once. Once too little time is left for one,
            # the driver only waits for those running.
            while stop.signal is None and len(active) < parallel and (args.max_chunks is None or len(ran) < args.max_chunks):
                run = next_run(exp, args, failed_now, [c.run for c in active])
                if run is None:
                    break
                now = time.monotonic()
                end = min(now + args.chunk_minutes * 60, deadline - args.grace)
                if end - now < max(exp.profile.min_chunk_s, 1.0):
                    if not active:
                        print(f"experiments: {(deadline - now) / 60:.1f} min left, too little for another chunk", flush=True)
                    break
                ran.append(Chunk(exp, run, end, args, commit, code, card))
                active.append(ran[-1])
            if not active:
                break
            time.sleep(0.1)
            for chunk in list(active):
                if chunk.poll(stop, len(active) - 1):
                    active.remove(chunk)
                    if chunk.finish(stop) == "failed":
                        failed_now.add(chunk.run["key"])
                        # Beside another run it may have run out of the card's memory: one at a time
                        # from here, so that every freed slot does not start another that fails too.
                        parallel = 1
    finally:
        for chunk in active:  # the driver itself failed: no run goes on unwatched
            chunk.proc.terminate()
        for chunk in active:
            try:
                chunk.proc.wait(timeout=args.grace)
            except subprocess.TimeoutExpired:
                chunk.proc.kill()
        stop.restore()
    if ran:  # the same rate for one chunk at a time and several: steps over the chunks' span
        added = sum(chunk_steps(c.chunk) for c in ran)
        span = max(c.ended_at for c in ran) - ran[0].started
        print(f"experiments: {len(ran)} chunk(s) added {added:,} env steps in {span:.0f} s from the first's start to the "
              f"last's end ({added / max(span, 1e-9):,.0f} env-steps/s)", flush=True)
    print_status(exp, args.only)
    if stop.signal is not None:
        return 130 if stop.signal == signal.SIGINT else 143
    return 1 if failed_now else 0


# ---- plan and status --------------------------------------------------------------------------
def estimate_s(exp: Experiment, run: dict, chunk_s: float) -> tuple[int, float]:
    """(env steps, seconds) still to go for ``run`` in chunks of ``chunk_s``: at the throughput
    its method's chunks measured so far, else the profile's, and a start-up per chunk."""
    steps = run_steps(exp, run)
    if exp.record(run)["status"] == "done":
        return 0, 0.0
    # A chunk that shared the card (--parallel) ran slower than one run alone would.
    alone = [c for key, rec in exp.state["runs"].items() if key.split("/")[1] == run["method"]
             for c in rec["chunks"] if not c.get("shared_s")]
    done_steps = sum(chunk_steps(c) for c in alone)
    done_wall = sum(c.get("wall_s") or 0 for c in alone)
    rate = done_steps / done_wall if done_steps > 0 and done_wall > 0 else exp.profile.steps_per_s
    left = max(0, steps - exp.record(run)["env_steps"])
    training_s = left / rate
    chunks = max(1, math.ceil(training_s / max(chunk_s - exp.profile.start_s, 1.0)))
    return left, training_s + chunks * exp.profile.start_s


def run_steps(exp: Experiment, run: dict) -> int:
    """The env steps ``run`` spends: the budget, or the study's separately trained controllers."""
    if run["method"] != STUDY:
        return exp.protocol["budget"]
    cfg, _, _ = cli.resolve_config(cli.parser().parse_args(exp.fresh_command({**run, "method": "nlimb"})))
    iteration = cfg.ppo.num_steps * cfg.env.num_envs
    iterations = max(1, int(cfg.generalization.budget_fraction * cfg.run.steps) // iteration)
    return cfg.generalization.designs * (iterations * iteration + cfg.run.eval_episodes * cfg.env.max_episode_steps)


def command_plan(exp: Experiment, args) -> int:
    p = exp.protocol
    print(f"profile {p['profile']} (nlimb-train --preset {exp.profile.preset}), budget {p['budget']:,} env steps per "
          f"run, design updates from T0 = {p['t0']:,}, seeds {', '.join(map(str, p['seeds']))}; chunks of at most "
          f"{args.chunk_minutes:g} min")
    print(f"{'run':<28} {'folder':<34} {'env steps':>14} {'left':>14} {'est. time':>10}")
    total_s = 0.0
    for run in exp.runs:
        if not matches(run["key"], args.only):
            continue
        left, seconds = estimate_s(exp, run, args.chunk_minutes * 60)
        total_s += seconds
        print(f"{run['key']:<28} {run['dir']:<34} {run_steps(exp, run):>14,} {left:>14,} {seconds / 60:>8.1f} m")
    print(f"estimated time left: {total_s / 3600:.2f} h, start-up of every chunk included")
    print(design_update_schedule(exp))
    return 0


def design_update_schedule(exp: Experiment) -> str:
    """How often an N-LIMB run of the protocol resamples and updates p_φ (learn/coopt.py): every
    retired design counts, and an update takes the buffer once it holds coopt.design_batch."""
    first = next(r for r in exp.runs if r["method"] == "nlimb")
    cfg, _, _ = cli.resolve_config(cli.parser().parse_args(exp.fresh_command(first)))
    c, envs = cfg.coopt, cfg.env.num_envs
    window = c.resample_every * envs
    resamples = [k * window for k in range(1, cfg.run.steps // window + 1)]
    buffered, updates = 0, 0
    for at in resamples:
        if at >= c.t0:
            buffered += envs
            if buffered >= c.design_batch:
                updates, buffered = updates + 1, 0
    return (f"N-LIMB: designs resampled every {window:,} env steps ({c.resample_every} per env), "
            f"{len(resamples)} resamples, about {updates} design-distribution updates of "
            f"{max(envs, c.design_batch):,} designs or more after T0")


def print_status(exp: Experiment, only=None) -> None:
    print(f"{'run':<28} {'status':<9} {'env steps':>14} {'of':>14} {'chunks':>6} {'wall':>9}  last chunk")
    counts: dict[str, int] = {}
    for run in exp.runs:
        if not matches(run["key"], only):
            continue
        rec = exp.record(run)
        status = exp.shown_status(run)
        counts[status] = counts.get(status, 0) + 1
        last = rec["chunks"][-1] if rec["chunks"] else None
        where = f"{last['ended']} ({last['commit'][:12]}, {last['card']})" if last else ""
        print(f"{run['key']:<28} {status:<9} {rec['env_steps']:>14,} {run_steps(exp, run):>14,} "
              f"{len(rec['chunks']):>6} {rec['wall_s'] / 60:>7.1f} m  {where}")
    print("runs: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))


def command_status(exp: Experiment, args) -> int:
    print_status(exp, args.only)
    report_lost_milestones(exp)
    return 0


def command_redo(exp: Experiment, args) -> int:
    """The runs of ``--only`` start again from nothing (an N-LIMB run's study with it, as it lives
    in that run's folder); their folders here go, their chunks are kept as ``lost_chunks``. A
    baseline that finished earlier keeps its result; only the redone N-LIMB run's own comparison
    (its baselines.json and reward plot) lacks it unless that baseline is redone too."""
    if not args.only:
        raise DriverError("redo needs --only TERRAIN[/METHOD[/SEED]]: the runs to start again")
    chosen = [r for r in exp.runs if matches(r["key"], args.only)]
    chosen += [r for r in exp.runs if r["method"] == STUDY and r not in chosen
               and any(c["method"] == "nlimb" and nlimb_dir(c) == nlimb_dir(r) for c in chosen)]
    for run in chosen:
        exp.forget(run, f"redo: {args.why}" if args.why else "redo")
        shutil.rmtree(exp.path(run["dir"]), ignore_errors=True)
        print(f"experiments: {run['key']} will start again")
    exp.save()
    return 0


def command_equate(exp: Experiment, args) -> int:
    """Records ``tools/same_training.py``'s finding (``--from`` its JSON) that two code digests
    train alike on a terrain, so that a table of that terrain joining runs of both is not
    flagged as mixed code. Only a finding of identical metrics is recorded."""
    if not args.source:
        raise DriverError("equate needs --from FILE.json (the output of tools/same_training.py --out)")
    path = Path(args.source)
    try:
        check = json.loads(path.read_text())
        codes, terrain, cases, same = sorted(set(check["trees"].values())), check["terrain"], sorted(check["cases"]), check["same"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise DriverError(f"{path} is not a tools/same_training.py result ({type(e).__name__}: {e})") from None
    if same is not True:
        raise DriverError(f"{path}: the two trees did not train alike; nothing recorded")
    if not cases:
        raise DriverError(f"{path} checked no case: nothing to record")
    if len(codes) != 2 or "unknown" in codes:
        raise DriverError(f"{path} compares codes {', '.join(codes)}: two known digests are needed")
    if terrain not in exp.protocol["terrains"]:
        raise DriverError(f"{path} checked terrain {terrain!r}, which this experiment does not run")
    entry = {"codes": codes, "terrain": terrain, "cases": cases, "evidence": str(path)}
    records = exp.state.setdefault("equivalent_codes", [])
    if entry not in records:
        records.append(entry)
        exp.save()
    print(f"experiments: codes {' and '.join(codes)} train alike on {terrain} ({', '.join(cases)}; {path})")
    return 0


def command_restore(root: Path, args) -> int:
    """Rebuilds the experiment folder from a report's copy (``--from docs/results``: the state file,
    every run's raw files and a waiting study's milestones), for when the folder itself was lost.
    Finished runs keep their results; an unfinished one starts again when it next runs."""
    if not args.source:
        raise DriverError("restore needs --from FOLDER (a report's results/, e.g. docs/results)")
    source = Path(args.source)
    state = Experiment.load_state(source)
    if state is None:
        raise DriverError(f"{source} has no state.json: not a report's results folder")
    if Experiment.load_state(root) is not None:
        raise DriverError(f"{root} already holds an experiment; restore only rebuilds a lost one")
    tmp = root.with_name(f"{root.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    # The report's figures are drawn again from the raw data, and its account is the report's:
    # neither is the experiment's.
    shutil.copytree(source, tmp, ignore=lambda folder, names: ["figures", DISCUSSION] if Path(folder) == source else [])
    gzipped = {**{kept: kept.with_name("metrics.jsonl") for kept in tmp.rglob(METRICS_KEPT)},
               **{kept: kept.with_suffix("") for kept in (tmp / "logs").glob("*.log.gz")}}
    for kept, plain in gzipped.items():
        write_atomic(plain, gzip.decompress(kept.read_bytes()))
        kept.unlink()
    root.parent.mkdir(parents=True, exist_ok=True)
    replace_folder(tmp, root)
    exp = Experiment(root, state["protocol"], state)
    forget_lost_progress(exp)
    print(f"experiments: restored {root} from {source}")
    print_status(exp)
    report_lost_milestones(exp)
    return 0


# ---- moving an experiment between machines ----------------------------------------------------
# A GPU slot is a fresh machine that takes at most 64 MiB in and returns at most 8 files of at most
# 16 MiB (64 MiB together). `export` copies here what later chunks read; the slot runs chunks in
# that copy and `pack`s what changed, results included, in parts; `unpack` lays them in here.
CARRIED = ".carried.json"  # in an exported copy: each file it was given and its SHA-256
CHANGES = ".changes.json"  # first in a packed archive: the files it holds, and those deleted
PACKED = "experiments.tgz"  # `export --packed`: the copy as this archive's parts in --to
RESULT_SUFFIXES = (".gif", ".png", ".usda", ".html")  # outputs that no later chunk reads
PART_BYTES = 15 * 2**20
CALL_CARRY_MIB = 64.0  # what one GPU call carries: the working tree and the exported copy together


def travelling_tree_bytes(root: Path = ROOT) -> int | None:
    """Bytes of the checkout that every GPU call carries (tracked files and untracked ones git
    does not ignore); None without git."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=root,
                                capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if listed.returncode != 0:
        return None
    paths = (root / name for name in listed.stdout.decode(errors="replace").split("\0") if name)
    return sum(path.stat().st_size for path in paths if path.is_file())


def export_limit_mib(tree_bytes: int | None) -> float:
    """The largest copy a call can carry beside a working tree of ``tree_bytes`` (1 MiB kept
    spare); 56 MiB where the tree's size is unknown."""
    return 56.0 if tree_bytes is None else CALL_CARRY_MIB - tree_bytes / 2**20 - 1.0


def file_roles(exp: Experiment) -> dict[Path, str]:
    """Every file of the experiment folder (relative paths) that a slot deals with, and its role:
    "carry" (a later chunk reads it) or "result" (written there, needed here only); the rest is
    left behind. Checkpoints are carried while their run is unfinished, milestones while their
    run's study is, metrics while their run is unfinished."""
    done = {r["dir"] for r in exp.runs if exp.record(r)["status"] == "done"}
    waiting = {nlimb_dir(r) for r in exp.runs if r["method"] == STUDY and exp.record(r)["status"] != "done"}
    roles = {}
    for rel in sorted(p.relative_to(exp.root) for p in exp.root.rglob("*") if p.is_file()):
        parts = rel.parts
        if rel.name in (CARRIED, CHANGES) or rel.name.endswith(".tmp") or "tb" in parts:
            continue  # tb/: TensorBoard's copy of metrics.jsonl
        if "checkpoints" in parts:
            run_dir = "/".join(parts[:parts.index("checkpoints")])
            if (run_dir in waiting) if "milestones" in parts else (run_dir not in done):
                roles[rel] = "carry"
        elif rel.suffix in RESULT_SUFFIXES or (rel.name == "metrics.jsonl" and str(rel.parent) in done):
            roles[rel] = "result"  # a finished run's metrics: no later chunk reads them
        else:
            roles[rel] = "carry"
    return roles


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def replace_folder(tmp: Path, dest: Path) -> None:
    """``tmp`` becomes ``dest``; an earlier ``dest`` goes only once the new one is in place."""
    old = dest.with_name(f"{dest.name}.old-{os.getpid()}")
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)


def command_export(exp: Experiment, args) -> int:
    if not args.to:
        raise DriverError("export needs --to FOLDER (where the copy for a GPU slot goes)")
    dest = Path(args.to)
    if dest.resolve() == exp.root.resolve() or exp.root.resolve() in dest.resolve().parents:
        raise DriverError(f"--to {dest} is inside the experiment folder {exp.root}")
    if dest.exists() and not dest.is_dir():
        raise DriverError(f"--to {dest} is a file, not a folder")
    if dest.exists() and any(dest.iterdir()) and not is_export(dest):
        raise DriverError(f"--to {dest} holds something other than an exported experiment; not replaced")
    # Read once: the manifest's digests are of the very bytes that travel.
    contents = {str(rel): (exp.root / rel).read_bytes() for rel, role in file_roles(exp).items() if role == "carry"}
    carried = {name: hashlib.sha256(data).hexdigest() for name, data in contents.items()}
    manifest = json.dumps({"from": str(exp.root.resolve()), "commit": git_commit(), "files": carried}, indent=1)
    blob = None
    if args.packed:  # checkpoints of padded sims and optimiser moments shrink to about 0.6
        blob = archive_bytes({"experiment_created": exp.state["created"], "state_updated": exp.state.get("updated"),
                              "packed": now_utc(), "changed": [*carried, CARRIED], "deleted": []},
                             {**contents, CARRIED: manifest.encode()})
    size = len(blob) if blob is not None else sum(map(len, contents.values()))
    limit, why = args.max_mib, "--max-mib"
    if limit is None:
        tree = travelling_tree_bytes()
        limit = export_limit_mib(tree)
        why = f"what a call carries beside the {tree / 2**20:.1f} MiB working tree" if tree is not None else "the default"
    if size > limit * 2**20:
        biggest = sorted(contents, key=lambda name: -len(contents[name]))[:3]
        raise DriverError(f"the copy would be {size / 2**20:.1f} MiB{' packed' if blob is not None else ''}, over "
                          f"{why} ({limit:.1f} MiB) (largest: {', '.join(biggest)})"
                          + ("" if blob is not None else "; --packed compresses it"))
    tmp = dest.with_name(f"{dest.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if blob is not None:
        write_parts(tmp / PACKED, blob)
    else:
        for name, data in {**contents, CARRIED: manifest.encode()}.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_bytes(data)
    replace_folder(tmp, dest)
    how = f"packed as {dest / PACKED}.part* (unpack there)" if blob is not None else f"to {dest}"
    print(f"experiments: exported {len(contents)} files, {size / 2**20:.1f} MiB, {how}")
    return 0


def is_export(folder: Path) -> bool:
    """Whether ``folder`` holds an earlier export: a copy with its manifest, or packed parts and
    nothing else (a call's returned files beside them are not an export)."""
    names = [p.name for p in folder.iterdir()]
    return CARRIED in names or (bool(names) and all(re.fullmatch(rf"{re.escape(PACKED)}\.part\d\d", n) for n in names))


def archive_bytes(manifest: dict, files: dict[str, bytes]) -> bytes:
    """A gzipped tar of ``manifest`` (as CHANGES, first) and the named ``files``: what `unpack` reads."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        for name, data in {CHANGES: json.dumps(manifest, indent=1).encode(), **files}.items():
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(data), 0o644, int(time.time())
            tar.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def write_parts(archive: Path, blob: bytes) -> int:
    """``blob`` as ``archive``.part00, .part01, ... of PART_BYTES each (earlier parts removed);
    returns how many."""
    for stale in archive.parent.glob(f"{archive.name}.part*"):
        stale.unlink()
    parts = [blob[i:i + PART_BYTES] for i in range(0, len(blob), PART_BYTES)] or [b""]
    for n, part in enumerate(parts):
        write_atomic(archive.with_name(f"{archive.name}.part{n:02d}"), part)
    return len(parts)


def command_pack(exp: Experiment, args) -> int:
    if not args.archive:
        raise DriverError("pack needs --archive PATH (its parts are PATH.part00, PATH.part01, ...)")
    carried_path = exp.root / CARRIED
    carried = json.loads(carried_path.read_text())["files"] if carried_path.exists() else {}
    changed = [rel for rel in file_roles(exp) if carried.get(str(rel)) != digest(exp.root / rel)]
    deleted = [rel for rel in carried if not (exp.root / rel).exists()]
    manifest = {"experiment_created": exp.state["created"], "state_updated": exp.state.get("updated"),
                "packed": now_utc(), "changed": [str(r) for r in changed], "deleted": deleted}
    blob = archive_bytes(manifest, {str(rel): (exp.root / rel).read_bytes() for rel in changed})
    archive = Path(args.archive)
    parts = write_parts(archive, blob)
    print(f"experiments: packed {len(changed)} changed files ({len(deleted)} deleted) in {parts} part(s), "
          f"{len(blob) / 2**20:.1f} MiB, as {archive}.part*")
    if parts > args.max_parts:
        raise DriverError(f"{parts} parts are more than --max-parts {args.max_parts}: the rest will not come back")
    return 0


def read_archive(archive: Path) -> tuple[dict, dict[str, bytes]]:
    """(manifest, {path: bytes}) of ``archive``'s parts, checked whole and safe to lay out."""
    parts = sorted(archive.parent.glob(f"{archive.name}.part*"))
    if not parts:
        raise DriverError(f"no parts at {archive}.part00 ...")
    numbers = [p.name.rsplit(".part", 1)[1] for p in parts]
    if numbers != [f"{n:02d}" for n in range(len(parts))]:
        raise DriverError(f"the parts of {archive} are not .part00 to .part{len(parts) - 1:02d} without a gap: "
                          f"{', '.join(numbers)}")
    try:
        with tarfile.open(fileobj=io.BytesIO(b"".join(p.read_bytes() for p in parts)), mode="r:gz") as tar:
            files = {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}
    except (tarfile.TarError, EOFError, OSError) as e:
        raise DriverError(f"{archive}: not a whole archive (a part missing or cut short?): {e}") from None
    if CHANGES not in files:
        raise DriverError(f"{archive}: no {CHANGES} in it (not made by `experiments.py pack`)")
    manifest = json.loads(files.pop(CHANGES))
    for name in [*files, *manifest["deleted"]]:
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise DriverError(f"{archive}: refusing the path {name!r}")
    if "state.json" not in files:
        raise DriverError(f"{archive}: no state.json in it")
    return manifest, files


def command_unpack(root: Path, args) -> int:
    if not args.archive:
        raise DriverError("unpack needs --archive PATH (the PATH of PATH.part00 ...)")
    archive = Path(args.archive.removesuffix(".part00"))
    manifest, files = read_archive(archive)
    incoming = json.loads(files["state.json"])
    local = Experiment.load_state(root)
    if local is not None and CARRIED in files:
        raise DriverError(f"{archive} is an export for a GPU machine; unpack it into a new folder there, "
                          f"not into the experiment {root}")
    if local is not None:
        if local["created"] != incoming.get("created"):
            raise DriverError(f"{archive} is of another experiment (created {incoming.get('created')}) than "
                              f"{root} (created {local['created']})")
        if (local.get("updated") or "") > (incoming.get("updated") or ""):
            raise DriverError(f"{root}/state.json ({local.get('updated')}) is newer than the archive's "
                              f"({incoming.get('updated')}): unpacking it would lose progress")
    for name, data in sorted(files.items(), key=lambda item: item[0] == "state.json"):  # the state last
        write_atomic(root / name, data)
    for name in manifest["deleted"]:
        if name not in files:
            (root / name).unlink(missing_ok=True)
    print(f"experiments: unpacked {len(files)} files ({len(manifest['deleted'])} deleted) from {archive} "
          f"into {root}, state of {incoming.get('updated')}")
    return 0


# ---- the report -------------------------------------------------------------------------------
ENTROPY_KEYS = ("design/dist_entropy", "design/entropy_derivation", "design/entropy")
# The run folder's plots, kept with the raw data but not shown as pictures of designs.
PLOTS = ("design_rewards.png", "generalization.png")
# Files of a run folder kept as raw data (checkpoints and TensorBoard logs are not).
RAW_FILES = ("config.toml", "metrics.jsonl", "summary.json", "summary.md", "baseline.json", "baselines.json",
             "generalization.json", "best_design.json", "best_design.usda")
# What the report draws or writes itself from a finished run's best_design.json: a picture, and
# the USD file where the run could not write one (a GPU machine without usd-core).
DESIGN_PICTURE, DESIGN_USD = "best_design.png", "best_design.usda"
METRICS_KEPT = "metrics.jsonl.gz"  # a run's metrics.jsonl, as the report keeps it
# The paper's generalisation study peaked at about this fraction before T0 (paper VI-C).
PAPER_GENERALIZATION_PEAK = 0.8


def best_return(exp: Experiment, run: dict) -> float | None:
    """The run's best design-control pair's return (unscaled episode return), if finished."""
    if exp.record(run)["status"] != "done":
        return None
    data = json.loads(exp.done_marker(run).read_text())
    value = data["best_design"]["return"] if run["method"] == "nlimb" else data["best_return"]
    return None if value is None else float(value)


def mean_std(values: list[float]) -> str:
    if not values:
        return "n/a"
    scaled = [v * REFERENCE_SCALE for v in values]
    if len(scaled) == 1:
        return f"{scaled[0]:.2f} (1 seed)"
    return f"{statistics.mean(scaled):.2f} ± {statistics.stdev(scaled):.2f}"


def provenance(exp: Experiment, runs: list[dict]) -> str:
    """The commits, code digests and cards of the chunks behind ``runs``; flagged when the code
    or the card differ (commits that changed only docs or tools do not count), unless ``equate``
    recorded that the codes train alike on these runs' terrain."""
    chunks = [c for r in runs for c in exp.record(r)["chunks"]]
    commits = sorted({c["commit"][:12] for c in chunks})
    cards = sorted({c["card"] for c in chunks})
    if not commits:
        return "no chunk has run yet"
    # Chunks from before the digest was recorded count by their commit.
    codes = {c.get("code") or f"commit {c['commit']}" for c in chunks}
    text = f"commit {', '.join(commits)}; code {', '.join(sorted(codes))}; card {', '.join(cards)}"
    terrains = {r["terrain"] for r in runs}
    # The study trains N-LIMB's controller and separate ones the same way N-LIMB does.
    methods = {"nlimb" if r["method"] == STUDY else r["method"] for r in runs}
    alike = equated(exp, codes, terrains.pop(), methods) if len(codes) > 1 and len(terrains) == 1 else []
    if alike:
        text += f" (the codes train alike here: {'; '.join(alike)})"
    return text + (" (**mixed**: these runs are not all from the same code and card)"
                   if (len(codes) > 1 and not alike) or len(cards) > 1 else "")


def equated(exp: Experiment, codes: set[str], terrain: str, methods: set[str]) -> list[str]:
    """The evidence, one line per ``equate`` record, that joins all of ``codes`` into one on
    ``terrain`` for ``methods`` (a record counts only if it checked every one of them; records
    chain: A ~ B and B ~ C join A and C); [] if they stay apart."""
    records = [e for e in exp.state.get("equivalent_codes", [])
               if e["terrain"] == terrain and methods <= set(e["cases"])]
    joined, used = {min(codes)}, []
    grew = True
    while grew:
        grew = False
        for entry in records:
            if entry not in used and joined & set(entry["codes"]):
                joined |= set(entry["codes"])
                used.append(entry)
                grew = True
    if not codes <= joined:
        return []
    return [f"{' and '.join(e['codes'])} gave identical metrics in `tools/same_training.py` "
            f"({', '.join(e['cases'])}; {e['evidence']})" for e in used]


def png_bytes(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


# Characters of the provenance footer a line holds at its size, across the figure's width.
FOOTER_LINE_CHARS = 140


def figure_axes(title: str, footer: str):
    fig = Figure(figsize=(6.4, 3.8), dpi=120)
    ax = fig.subplots()
    ax.set_title(title, fontsize=9)
    # Wrapped, as many commits and codes would run past the figure's edge on one line.
    lines = textwrap.wrap(footer, FOOTER_LINE_CHARS) or [""]
    fig.text(0.01, 0.01, "\n".join(lines), fontsize=6, color="grey", va="bottom")
    fig.footer_lines = len(lines)
    ax.grid(alpha=0.3)
    return fig, ax


def finish_figure(fig, ax, exp: Experiment, ylabel: str, path: Path) -> None:
    """T0's line, the axes' labels and the legend; then the PNG, atomically."""
    ax.axvline(exp.protocol["t0"], color="grey", linestyle=":", label="T0")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    layout_above_footer(fig)
    write_atomic(path, png_bytes(fig))


def layout_above_footer(fig) -> None:
    fig.tight_layout(rect=(0, 0.01 + 0.025 * fig.footer_lines, 1, 1))


def seeds_label(seeds: int, unfinished: int) -> str:
    """"2 seeds", "1 seed, 1 unfinished": how many runs a curve averages, and how many of them
    have not spent their budget yet."""
    return f"{seeds} seed{'s' if seeds != 1 else ''}" + (f", {unfinished} unfinished" if unfinished else "")


def plot_returns(exp: Experiment, terrain: str, path: Path, footer: str) -> bool:
    """Returns of designs sampled from p_phi over training (mean over seeds, +-1 std of the
    sampled designs), with each method's best pair as a dashed line (paper Fig. 5)."""
    runs = [r for r in exp.runs if r["terrain"] == terrain]
    curves, unfinished = [], 0
    for run in runs:
        if run["method"] == "nlimb":
            rows = [m for m in read_metrics(exp.path(run["dir"]) / "metrics.jsonl") if "design/return_mean" in m]
            if rows:
                curves.append({m["env_steps"]: (m["design/return_mean"], m["design/return_std"]) for m in rows})
                unfinished += exp.record(run)["status"] != "done"
    lines = {m: [v for r in runs if r["method"] == m and (v := best_return(exp, r)) is not None]
             for m in exp.protocol["methods"]}
    if not curves and not any(lines.values()):
        return False
    fig, ax = figure_axes(f"{terrain}: returns of sampled designs over training", footer)
    if curves:
        steps = sorted(set.intersection(*(set(c) for c in curves)))
        mean = [statistics.mean(c[s][0] for c in curves) * REFERENCE_SCALE for s in steps]
        std = [statistics.mean(c[s][1] for c in curves) * REFERENCE_SCALE for s in steps]
        ax.plot(steps, mean, color=COLOURS["nlimb"], label=f"N-LIMB: designs from p_phi ({seeds_label(len(curves), unfinished)})")
        ax.fill_between(steps, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                        color=COLOURS["nlimb"], alpha=0.2)
    for method, values in lines.items():
        if values:
            ax.axhline(statistics.mean(values) * REFERENCE_SCALE, color=COLOURS[method], linestyle="--",
                       label=f"{method}: best pair (mean of {len(values)})")
    finish_figure(fig, ax, exp, "episode return x 0.01", path)
    return True


def plot_entropy(exp: Experiment, terrain: str, path: Path, footer: str) -> bool:
    """Entropy of p_phi over training, per N-LIMB seed."""
    fig = ax = None
    for run in exp.runs:
        if run["terrain"] != terrain or run["method"] != "nlimb":
            continue
        rows = read_metrics(exp.path(run["dir"]) / "metrics.jsonl")
        # p_phi's own entropy where logged; else the estimate at each design update; else the
        # mean derivation entropy of the envs' current designs.
        key = next((k for k in ENTROPY_KEYS if any(k in m for m in rows)), ENTROPY_KEYS[-1])
        points = [(m["env_steps"], m[key]) for m in rows if isinstance(m.get(key), (int, float)) and math.isfinite(m[key])]
        if not points:
            continue
        if fig is None:
            fig, ax = figure_axes(f"{terrain}: entropy of the design distribution", footer)
        ax.plot(*zip(*points), label=f"seed {run['seed']} ({key})")
    if fig is None:
        return False
    finish_figure(fig, ax, exp, "entropy [nats]", path)
    return True


def plot_generalization(exp: Experiment, study: dict, path: Path, footer: str) -> bool:
    """The universal controller's return as a fraction of separately trained controllers' at its
    milestones, with T0 and the paper's peak (paper Fig. 6)."""
    points = [(p["env_steps"], p["fraction"]) for p in study.get("checkpoints") or [] if p["fraction"] is not None]
    if not points:
        return False
    fig, ax = figure_axes("universal controller / separately trained controllers, on designs of the initial "
                          "distribution", footer)
    ax.plot(*zip(*points), marker="o", color=COLOURS["nlimb"], label="N-LIMB's universal controller (mean ratio)")
    ax.axhline(PAPER_GENERALIZATION_PEAK, color="grey", linestyle="--", label="paper: peak before T0 (about 0.8)")
    ax.set_ylim(min(0.0, min(f for _, f in points) * 1.1), max(1.0, max(f for _, f in points) * 1.1))
    finish_figure(fig, ax, exp, "fraction of separately trained return", path)
    return True


def gather_raw(exp: Experiment, results: Path, animated: set[str]) -> dict[str, list[str]]:
    """Copies each run's raw files (metrics gzipped) and its pictures into ``results``, and the gait
    animations of the ``animated`` runs; returns the copied files per run key, relative to ``results``.
    A file an earlier report left there that this run no longer has (a set-aside run's, a gait
    whose run no longer wins) goes, and a run yet to start keeps no folder."""
    copied: dict[str, list[str]] = {}
    for run in exp.runs:
        if run["method"] == STUDY:
            continue
        source, target = exp.path(run["dir"]), results / run["dir"]
        if exp.record(run)["status"] == "pending":  # whether or not a folder is left here
            shutil.rmtree(target, ignore_errors=True)
            continue
        if not source.exists():
            continue
        names = [n for n in RAW_FILES if (source / n).exists()]
        names += sorted(p.name for p in source.glob("*.png") if p.name != DESIGN_PICTURE)  # (a restore's copy)
        if run["key"] in animated:
            names += sorted(p.name for p in (*source.glob("gait*"), *source.glob("best_gait.usda")))
        done = exp.record(run)["status"] == "done" and (source / "best_design.json").exists()
        to_draw = [DESIGN_PICTURE] + ([] if DESIGN_USD in names else [DESIGN_USD]) if done else []
        kept = [METRICS_KEPT if n == "metrics.jsonl" else n for n in names]
        for stale in (p for p in (target.iterdir() if target.exists() else []) if p.is_file() and p.name not in kept + to_draw):
            stale.unlink()
        for name in names:
            data = (source / name).read_bytes()
            if name == "metrics.jsonl":  # a quarter of the size; mtime 0 keeps the bytes the same
                name, data = METRICS_KEPT, gzip.compress(data, mtime=0)
            write_atomic(target / name, data)
        drawn = write_design_files(source / "best_design.json", target, to_draw,
                                   [run["key"], *provenance(exp, [run]).split(" (")[0].split("; ")])
        copied[run["key"]] = [f"{run['dir']}/{n}" for n in kept + drawn]
        keep_milestones(exp, run, source, target)
    # The chunks' console output (compiles, stops, resumes), gzipped as the metrics are.
    logs = {log.name + ".gz": log for log in (exp.root / "logs").glob("*.log")}
    for stale in (results / "logs").glob("*.log.gz"):
        if stale.name not in logs:
            stale.unlink()
    for name, log in logs.items():
        write_atomic(results / "logs" / name, gzip.compress(log.read_bytes(), mtime=0))
    write_atomic(results / "state.json", json.dumps(exp.state, indent=1))
    return copied


def write_design_files(design_json: Path, target: Path, names: list[str], caption: list[str]) -> list[str]:
    """Writes ``names`` (of DESIGN_PICTURE, DESIGN_USD) of the design in ``design_json`` into
    ``target``, the picture captioned with the lines of ``caption`` (the run and where it ran)
    below the design's id; returns those written. Without usd-core here, the USD file is left out with a
    line that says so."""
    if not names:
        return []
    from nlimb.engine.media import render_frame
    from nlimb.grammar.design import Design

    design = Design.load(design_json)
    written = []
    if DESIGN_PICTURE in names:
        m = design.morphology
        picture = render_frame(design, size=(560, 360),
                               caption=[f"design {design.id}: {m.num_bodies} bodies, {m.num_dofs} dofs", *caption])
        buffer = io.BytesIO()
        picture.save(buffer, format="PNG")
        write_atomic(target / DESIGN_PICTURE, buffer.getvalue())
        written.append(DESIGN_PICTURE)
    if DESIGN_USD in names:
        try:
            from nlimb.engine.usd import export_usd

            export_usd(design, target / DESIGN_USD)
            written.append(DESIGN_USD)
        except ImportError as exc:
            print(f"experiments: {target / DESIGN_USD} not written: {exc}", flush=True)
    return written


def design_anatomy(morphology) -> str:
    """A design's body plan in words: the limbs (chains of bodies from the torso to a free end),
    the torso (every other body: the root and the bodies below which the tree branches), and the
    joints with their dofs (a joint kind has the same dofs wherever it is used: the part library
    defines them). ``morphology``: a Morphology or best_design.json's ``morphology``."""
    get = (lambda k: morphology[k]) if isinstance(morphology, dict) else (lambda k: getattr(morphology, k))
    parent, part, joint, dof_body = get("body_parent"), get("body_part"), get("body_joint"), get("dof_body")
    n = len(parent)
    children = [[c for c in range(n) if parent[c] == b] for b in range(n)]

    def chain(b):  # the bodies from b down to a free end, or None where the subtree branches
        bodies = [b]
        while len(children[bodies[-1]]) == 1:
            bodies.append(children[bodies[-1]][0])
        return bodies if not children[bodies[-1]] else None

    limbs, torso = [], [0]
    for b in range(1, n):
        if b in torso or any(b in limb for limb in limbs):
            continue
        bodies = chain(b) if parent[b] in torso else None
        if bodies is not None:
            limbs.append(bodies)
        else:
            torso.append(b)
    links = Counter(len(limb) for limb in limbs)
    joints = Counter(joint[1:])
    dofs = Counter(joint[b] for b in dof_body)  # dofs per joint kind
    torso_joints = sorted({joint[b] for b in torso[1:]})
    return (f"torso of {len(torso)} link{'s' if len(torso) != 1 else ''}"
            + (f" joined by {', '.join(torso_joints)}" if torso_joints else "")
            + f"; {len(limbs)} limb{'s' if len(limbs) != 1 else ''}"
            + (" (" + ", ".join(f"{links[k]} of {k} link{'s' if k != 1 else ''}" for k in sorted(links)) + ")" if limbs else "")
            + f"; {len(dof_body)} dofs" + (" in " if joints else "")
            + ", ".join(f"{c}x {k} ({dofs[k] // c} dof{'s' if dofs[k] // c != 1 else ''} each)" for k, c in sorted(joints.items()))
            + "; parts " + ", ".join(f"{c}x {k}" for k, c in sorted(Counter(part).items())))


def best_design_anatomy(run_dir: Path) -> str | None:
    """The body plan of the run's best_design.json, or None where it has none to read."""
    try:
        return design_anatomy(json.loads((run_dir / "best_design.json").read_text())["morphology"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def keep_milestones(exp: Experiment, run: dict, source: Path, target: Path) -> None:
    """A finished N-LIMB run whose study has yet to finish: its milestone checkpoints (the
    controller only) go with the raw data, so that ``restore`` can bring the study back after the
    folder is lost; once the study is done (or has none) the copy goes. An unfinished run's are
    never kept: a restore starts that run again, and its milestones with it."""
    kept = target / "checkpoints" / "milestones"
    study = next((r for r in exp.runs if r["method"] == STUDY and nlimb_dir(r) == run["dir"]), None)
    waiting = (run["method"] == "nlimb" and exp.record(run)["status"] == "done" and study is not None
               and exp.record(study)["status"] != "done")
    milestones = list_milestones(source) if waiting else []
    names = {m.name for m in milestones}
    for stale in (kept.glob("ckpt_*.pt") if kept.exists() else []):
        if stale.name not in names:
            stale.unlink()
    for path in milestones:
        if not (kept / path.name).exists() or digest(kept / path.name) != digest(path):
            write_atomic(kept / path.name, path.read_bytes())
    for folder in (kept, kept.parent):
        if folder.exists() and not any(folder.iterdir()):
            folder.rmdir()


def command_report(exp: Experiment, args) -> int:
    docs = Path(args.docs)
    results = docs / "results"
    p = exp.protocol
    # The gait animations (a few MB each) of each terrain's best pair only: every GPU call carries
    # the repository, results included, within its 64 MiB. Every finished run keeps a still picture.
    best = set()
    for terrain in p["terrains"]:
        scored = [(v, r["key"]) for r in exp.runs if r["terrain"] == terrain and r["method"] != STUDY
                  and (v := best_return(exp, r)) is not None]
        if scored:
            best.add(max(scored)[1])
    copied = gather_raw(exp, results, best)
    out = [
        "# Results: the paper's experiments on Flat, Gaps and Walls",
        "",
        f"Generated by `python tools/experiments.py report` from `{exp.root}` ({now_utc()}); the raw data "
        "(each run's config, metrics, summary or baseline result, best design and pictures, its chunks' console "
        "logs, and the driver's state file with every chunk's commit and card) is in `results/`. Paper section VI; issue 20.",
        "",
        f"Status: {sum(exp.record(r)['status'] == 'done' for r in exp.runs)} of {len(exp.runs)} runs done "
        "(the table at the end lists them).",
        "",
        "## Protocol",
        "",
        f"- Profile `{p['profile']}`: every run is `nlimb-train {' '.join(common_options(exp))}` with its terrain, "
        "seed, budget, T0 and method.",
        f"- Budget: {p['budget']:,} env steps per run and method, design updates from T0 = {p['t0']:,} "
        "(a tenth, as the paper's 1e8 of 1e9). The baselines spend the same budget on training, screening and "
        "scoring episodes (each scoring episode charged at full length); N-LIMB's budget is its training, and its "
        "final evaluation of the top designs is not charged (learn/baselines.py).",
        f"- Seeds: {', '.join(map(str, p['seeds']))}. Methods: {', '.join(p['methods'])}. Generalisation study on: "
        f"{', '.join(p['generalization']) or 'none'}.",
        f"- {design_update_schedule(exp)}; the reference updated p_φ every 4,096 designs of 2048 envs "
        "resampled every ~3000 steps, about 80 updates in 1e9 steps.",
        "- Returns are the episode return of the best design-control pair (mean over `run.eval_episodes` "
        "deterministic episodes), mean ± std over seeds, **multiplied by 0.01**: our `episode_return` sums the "
        "unscaled per-step reward, while the reference reported returns of rewards scaled by 0.01 (its PPO's "
        "reward scale; ours scales the same way, inside PPO only). The reward terms and weights are the "
        "reference's, but the physics differs (our Warp engine, not IsaacGym), and joint limits are checked "
        "against each joint's own range, so only the ordering of methods is comparable, not the numbers.",
        "- Terrains and falls as the reference implementation has them: Gaps and Walls lay every feature after "
        "a flat stretch of its spacing, and their sizes ramp up from zero (the first gap has no width, the first "
        "wall no height), so the first real gap is 4-8 m from the spawn point and at most 0.2 m wide, the first "
        "real wall 6.5-8.5 m out and at most 0.1 m high; a fall is the root below "
        "0.08 m over the start's ground (world z), so a body lying on a wall's top has not fallen and one sunk "
        "into a gap has (engine/terrain.py, `env.reward.termination_ground`). One difference stays: the "
        "reference also reset, after each rollout, every env that had made no progress in 100 steps; ours "
        "runs each episode to its end or its fall.",
        "",
    ]
    for terrain in p["terrains"]:
        out += terrain_section(exp, terrain, docs, results, copied)
    out += claims_section(exp)
    out += discussion_section(results)
    out += ["## Runs", "", "Which runs are done, and their chunks (`python tools/experiments.py status` shows the same):", "",
            "| run | status | env steps | chunks | wall time | commit | code | card |", "|---|---|---|---|---|---|---|---|"]
    for run in exp.runs:
        rec = exp.record(run)
        commits = sorted({c["commit"][:12] for c in rec["chunks"]})
        codes = sorted({c.get("code", "-") for c in rec["chunks"]})
        cards = sorted({c["card"] for c in rec["chunks"]})
        status = exp.shown_status(run) + set_aside_note(rec)
        out.append(f"| {run['key']} | {status} | {rec['env_steps']:,} | {len(rec['chunks'])} | "
                   f"{rec['wall_s'] / 60:.1f} min{shared_note(rec['chunks'])} | {', '.join(commits) or '-'} | "
                   f"{', '.join(codes) or '-'} | {', '.join(cards) or '-'} |")
    out.append("")
    write_atomic(docs / "RESULTS.md", "\n".join(out))
    print(f"experiments: wrote {docs / 'RESULTS.md'} and {results}/")
    return 0


def set_aside_note(record: dict) -> str:
    """What a run's record set aside (chunks whose work does not count), by reason, with their
    commits and cards: "" where nothing was."""
    lost: dict[str, list[dict]] = {}
    for chunk in record.get("lost_chunks", []):
        lost.setdefault(chunk["lost"], []).append(chunk)
    notes = []
    for why, chunks in lost.items():
        steps = sum(chunk_steps(c) for c in chunks)
        if steps:
            where = ", ".join(sorted({f"{c['commit'][:12]} on {c['card']}" for c in chunks}))
            notes.append(f"{steps:,} env steps of earlier chunks ({where}) set aside, not counted: {why}")
    return "".join(f"; {n}" for n in notes)


def shared_note(chunks: list[dict]) -> str:
    """How much of these chunks' wall time shared the card with another run's (--parallel)."""
    shared = sum(c.get("shared_s", 0.0) for c in chunks)
    if not shared:
        return ""
    return f" ({shared / sum(c['wall_s'] or 0.0 for c in chunks):.0%} of it beside another run's chunk)"


def terrain_section(exp: Experiment, terrain: str, docs: Path, results: Path, copied: dict) -> list[str]:
    runs = [r for r in exp.runs if r["terrain"] == terrain]
    method_runs = [r for r in runs if r["method"] != STUDY]
    where = provenance(exp, method_runs)
    footer = f"nlimb {terrain}: {where.split(' (')[0]}"
    out = [f"## {terrain.capitalize()}", "", f"Reference (paper, N-LIMB at 1e9 env steps): "
           f"{REFERENCE_RETURNS.get(terrain, float('nan')):.1f}. Provenance: {where}.", "",
           "| method | seeds done | best return x 0.01 (mean ± std) | per seed | env steps per run | wall time per run |",
           "|---|---|---|---|---|---|"]
    for method in exp.protocol["methods"]:
        mine = [r for r in method_runs if r["method"] == method]
        done = [r for r in mine if exp.record(r)["status"] == "done"]
        values = [best_return(exp, r) for r in done]
        values = [v for v in values if v is not None]
        per_seed = ", ".join(f"s{r['seed']} {v * REFERENCE_SCALE:.2f}" for r in done
                             if (v := best_return(exp, r)) is not None) or "-"
        steps = ", ".join(sorted({f"{exp.record(r)['env_steps']:,}" for r in done})) or "-"
        wall = (f"{statistics.mean(exp.record(r)['wall_s'] for r in done) / 60:.1f} min" if done else "-")
        wall += shared_note([c for r in done for c in exp.record(r)["chunks"]])
        out.append(f"| {method} | {len(done)}/{len(mine)} | {mean_std(values)} | {per_seed} | {steps} | {wall} |")
    out.append("")
    figures = docs / "results" / "figures"
    if plot_returns(exp, terrain, figures / f"returns_{terrain}.png", footer):
        out += [f"![returns over training on {terrain}](results/figures/returns_{terrain}.png)", "",
                f"Returns of designs sampled from the design distribution over training ({where}).", ""]
    if plot_entropy(exp, terrain, figures / f"entropy_{terrain}.png", footer):
        out += [f"![design-distribution entropy on {terrain}](results/figures/entropy_{terrain}.png)", "",
                f"Entropy of the design distribution over training ({where}).", ""]
    out += designs_section(exp, method_runs, copied)
    for run in runs:
        if run["method"] != STUDY or exp.record(run)["status"] != "done":
            continue
        study = json.loads((exp.path(nlimb_dir(run)) / "generalization.json").read_text())
        study_where = provenance(exp, [run])
        out += [f"### Generalisation ({run['key']})", "",
                f"Universal controller against {len(study['designs'])} separately trained controllers "
                f"({study['separate_steps']:,} env steps each); {study_where}.", "",
                "| env steps | fraction of budget | fraction of separate return | designs compared |", "|---|---|---|---|"]
        for point in study["checkpoints"]:
            fraction = "n/a" if point["fraction"] is None else f"{point['fraction']:.3f}"
            out.append(f"| {point['env_steps']:,} | {point['budget_fraction']:.2f} | {fraction} | {point['designs_compared']} |")
        out.append("")
        if plot_generalization(exp, study, figures / f"generalization_{terrain}.png", f"nlimb {terrain}: {study_where}"):
            out += [f"![generalisation on {terrain}](results/figures/generalization_{terrain}.png)", "",
                    f"The universal controller's return as a fraction of the separately trained ones' ({study_where}).", ""]
    return out


def designs_section(exp: Experiment, runs: list[dict], copied: dict) -> list[str]:
    """Each finished run's best design, what N-LIMB's distribution converged to, and pictures."""
    rows = []
    for run in runs:
        if exp.record(run)["status"] != "done":
            continue
        data = json.loads(exp.done_marker(run).read_text())
        if run["method"] == "nlimb":
            best = data["best_design"]
            design, description = best["id"], best["description"]
            mode = data["mode_design"]
            top = ", ".join(f"`{d['id']}` p {'n/a' if d.get('probability') is None else format(d['probability'], '.3g')}"
                            for d in data.get("top_designs", [])[:3])
            distribution = (f"mode `{mode['id']}` p {mode['probability']:.3g}; top sampled: {top or '-'}; "
                            f"converged: {'yes' if data['converged'] else 'no'}")
        else:
            design, description, distribution = data["best_design"], data["best_description"], "-"
        anatomy = best_design_anatomy(exp.path(run["dir"])) or description
        files = copied.get(run["key"], [])
        pictures = " ".join(f"![{run['key']}](results/{f})" for f in sorted(files, key=lambda f: DESIGN_PICTURE not in f)
                            if f.endswith(".png") and Path(f).name not in PLOTS)
        linked = " ".join(f"[{Path(f).name}](results/{f})" for f in files
                          if "/gait" in f or f.endswith(".usda")) or "-"
        rows.append(f"| {run['key']} | `{design}` | {anatomy} | {gait_travel(exp.path(run['dir']))} | "
                    f"{distribution} | {linked} | {pictures or '-'} |")
    if not rows:
        return []
    return ["Best designs (the gait animations, GIF, HTML and animated USD, are kept for the terrain's best pair, "
            "every run keeps a still picture and its USD; travel is the recorded deterministic episode's, along the "
            "course; a limb is a chain of bodies from the torso to a free end, the torso every other body):", "",
            "| run | best design | body plan | travel | design distribution | files | pictures |",
            "|---|---|---|---|---|---|---|", *rows, ""]


def gait_travel(run_dir: Path) -> str:
    """The forward distance, speed and length of the best design's recorded gait episode
    (best_design.json's ``gait_episode``), or "-" where the run wrote none."""
    try:
        episode = json.loads((run_dir / "best_design.json").read_text())["gait_episode"]
        return (f"{episode['forward_distance_m']:.1f} m at {episode['forward_speed_mps']:.2f} m/s "
                f"in {episode['episode_s']:.1f} s{'' if episode['walking'] else ' (not walking)'}")
    except (OSError, ValueError, KeyError, TypeError):
        return "-"


def claims_section(exp: Experiment) -> list[str]:
    """The paper's five claims (issue 20) against the numbers, terrain by terrain, each with its
    evidence; a claim whose runs are unfinished says so."""
    out = ["## The paper's claims, checked", "",
           "Each line is computed from the files in `results/`; returns x 0.01, means over the finished seeds.", ""]
    terrains = exp.protocol["terrains"]
    means = {t: method_means(exp, t) for t in terrains}

    def order(terrain, a, b):
        m = means[terrain]
        if a not in m or b not in m:
            return f"{a} vs {b}: not all runs done"
        ratio = f", {m[a] / m[b]:.2f}x" if m[b] > 0 else ""
        seeds = {x: seeds_done(exp, terrain, x) for x in (a, b)}
        unfinished = "" if all(all(v) for v in seeds.values()) else \
            " so far (" + ", ".join(f"{x} {sum(v)} of {len(v)} seeds" for x, v in seeds.items()) + ")"
        return f"{a} {m[a]:.2f} > {b} {m[b]:.2f}{ratio}: {'holds' if m[a] > m[b] else '**fails**'}{unfinished}"

    out.append("1. N-LIMB's best design-control pair beats Random Search by a large margin.")
    out += [f"   - {t}: {order(t, 'nlimb', 'random-search')}." for t in terrains]
    out.append("2. The ablation falls below N-LIMB on Gaps and Walls, and beats Random Search.")
    out += [f"   - {t}: " + "; ".join([order(t, "ablation", "random-search")]
                                       + ([order(t, "nlimb", "ablation")] if t != "flat" else [])) + "." for t in terrains]
    out.append("3. The returns of designs sampled from the design distribution rise above the best baseline and "
               "ablation pairs (the returns figure's dashed lines).")
    out += [f"   - {t}: {sampled_above_baselines(exp, t, means[t])}." for t in terrains]
    out.append("4. The design distribution converges (in the paper, to hexapods whose body links are joined by "
               "ball joints).")
    out += [f"   - {r['key']}: {convergence(exp, r)}." for r in exp.runs if r["method"] == "nlimb"]
    out.append(f"5. The universal controller's return as a fraction of separately trained controllers' rises while "
               f"the distribution is fixed (to about {PAPER_GENERALIZATION_PEAK:.0%} in the paper), then falls as it "
               f"specialises.")
    studies = [r for r in exp.runs if r["method"] == STUDY]
    out += [f"   - {r['key']}: {generalization_verdict(exp, r)}." for r in studies] or ["   - no study planned."]
    out.append("")
    return out


DISCUSSION = "discussion.md"


def discussion_section(results: Path) -> list[str]:
    """The account of what reproduced and what did not, and why: written by hand in
    ``results/discussion.md`` (the numbers above are the report's, the reading is a person's)."""
    out = ["## What reproduced, what did not, and why", ""]
    path = results / DISCUSSION
    if not path.exists():
        return out + [f"No account yet: it is written by hand in `results/{DISCUSSION}` once runs are done.", ""]
    return out + [f"(By hand, from `results/{DISCUSSION}`; check its date against the runs above.)", "",
                  path.read_text().strip(), ""]


def seeds_done(exp: Experiment, terrain: str, method: str) -> list[bool]:
    """Whether each seed's run of ``method`` on ``terrain`` is done, in the plan's order."""
    return [exp.record(r)["status"] == "done" for r in exp.runs if r["terrain"] == terrain and r["method"] == method]


def method_means(exp: Experiment, terrain: str) -> dict[str, float]:
    """Each method's best return x 0.01 on ``terrain``, mean over its finished seeds."""
    means = {}
    for method in exp.protocol["methods"]:
        values = [v for r in exp.runs if r["terrain"] == terrain and r["method"] == method
                  and (v := best_return(exp, r)) is not None]
        if values:
            means[method] = statistics.mean(values) * REFERENCE_SCALE
    return means


def last_sampled_return(exp: Experiment, run: dict) -> tuple[int, float, float] | None:
    """(env steps, mean, std) x 0.01 of the designs sampled at a finished N-LIMB run's last design update."""
    if exp.record(run)["status"] != "done":
        return None
    rows = [m for m in read_metrics(exp.path(run["dir"]) / "metrics.jsonl") if "design/return_mean" in m]
    if not rows:
        return None
    last = rows[-1]
    return last["env_steps"], last["design/return_mean"] * REFERENCE_SCALE, last["design/return_std"] * REFERENCE_SCALE


def sampled_above_baselines(exp: Experiment, terrain: str, means: dict[str, float]) -> str:
    runs = [r for r in exp.runs if r["terrain"] == terrain and r["method"] == "nlimb"]
    last = [v for r in runs if (v := last_sampled_return(exp, r)) is not None]
    others = [m for m in exp.protocol["methods"] if m != "nlimb"]
    if not last:
        return "no N-LIMB run done"
    mean = statistics.mean(v[1] for v in last)
    std = statistics.mean(v[2] for v in last)
    verdicts = [f"{m} {means[m]:.2f}: {'above' if mean > means[m] else '**below**'}"
                + (" (within one std)" if abs(mean - means[m]) < std else "") if m in means else f"{m}: not done"
                for m in others]
    held = all(mean > means[m] for m in others if m in means)
    # Final only once every seed of every method here is done, as claims 1 and 2 say.
    complete = all(all(seeds_done(exp, terrain, m)) for m in ("nlimb", *others))
    verdict = ("holds" if held else "**fails**") if complete else ("holds so far" if held else "**fails** so far")
    return (f"sampled designs' mean {mean:.2f} ± {std:.2f} at the last update ({len(last)} seed"
            f"{'s' if len(last) != 1 else ''}) against " + "; ".join(verdicts) + f"; so the claim {verdict}")


def convergence(exp: Experiment, run: dict) -> str:
    if exp.record(run)["status"] != "done":
        return "not done"
    summary = json.loads(exp.done_marker(run).read_text())
    rows = read_metrics(exp.path(run["dir"]) / "metrics.jsonl")
    entropy = [m["design/dist_entropy"] for m in rows
               if isinstance(m.get("design/dist_entropy"), (int, float)) and math.isfinite(m["design/dist_entropy"])]
    mode = summary["mode_design"]
    text = (f"entropy {entropy[0]:.1f} -> {entropy[-1]:.1f} nats; " if entropy else "") + \
        f"most probable design `{mode['id']}` at p {mode['probability']:.3g} of {mode['samples']:,} samples"
    if anatomy := best_design_anatomy(exp.path(run["dir"])):
        text += f"; best design's body plan: {anatomy}"
    threshold = cli.resolve_config(cli.parser().parse_args(exp.fresh_command(run)))[0].coopt.convergence_prob
    return text + (f"; {'converged' if summary['converged'] else '**not converged**'} (the run's test: the most "
                   f"probable design at p >= {threshold:g})")


def generalization_verdict(exp: Experiment, run: dict) -> str:
    if exp.record(run)["status"] != "done":
        return "not done"
    study = json.loads((exp.path(nlimb_dir(run)) / "generalization.json").read_text())
    points = [(p["env_steps"], p["fraction"]) for p in study["checkpoints"] if p["fraction"] is not None]
    fixed = [f for steps, f in points if steps <= study["t0"] * 1.05]  # the milestone at T0 counts as fixed
    after = [f for steps, f in points if steps > study["t0"] * 1.05]
    if len(fixed) < 2 or not after:
        return "too few milestones to tell"
    rises = fixed[-1] > fixed[0]
    falls = after[-1] < max(fixed)
    return (f"{fixed[0]:.2f} -> {fixed[-1]:.2f} while fixed (rises: {'holds' if rises else '**fails**'}; "
            f"peak {max(fixed):.2f} against the paper's about {PAPER_GENERALIZATION_PEAK:.1f}), then "
            f"{', '.join(f'{f:.2f}' for f in after)} after T0 (falls: {'holds' if falls else '**fails**'})")


# ---- the command line -------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/experiments.py", description=__doc__.splitlines()[0])
    p.add_argument("command", choices=["plan", "run", "status", "report", "export", "pack", "unpack", "restore",
                                        "redo", "equate"],
                   help="plan: fix the protocol in DIR/state.json and print its runs and estimated time; run: do "
                   "chunks; status: what is done; report: RESULTS.md and the raw data; export: copy what later "
                   "chunks read to --to, for a GPU slot; pack (there): what changed, as --archive's parts; "
                   "unpack (here): lay those parts into DIR; restore: rebuild a lost DIR from a report's "
                   "--from results folder; redo: start the --only runs again; equate: record --from's "
                   "tools/same_training.py finding that two codes train alike on a terrain")
    p.add_argument("--dir", default="runs/experiments", help="experiment folder: state.json, logs/, run folders")
    p.add_argument("--profile", choices=sorted(PROFILES), help="gpu: the real protocol (default); tiny: on the CPU, for the test")
    p.add_argument("--budget", type=float, help="env steps per run (gpu default 1e8)")
    p.add_argument("--seeds", type=int, nargs="+", help="seeds (default 0 1)")
    p.add_argument("--terrains", nargs="+", choices=TERRAINS, help="default: flat gaps walls")
    p.add_argument("--methods", nargs="+", choices=METHODS, help="default: nlimb random-search ablation")
    p.add_argument("--generalization", nargs="+", metavar="TERRAIN",
                   help="terrains for the generalisation study (default: the first terrain; none: no study)")
    p.add_argument("--grammar", help="nlimb-train --grammar for every run")
    p.add_argument("--set", dest="sets", action="append", metavar="KEY=VALUE", help="nlimb-train --set for every run")
    p.add_argument("--only", action="append", metavar="TERRAIN[/METHOD[/SEED]]", help="run/plan/status these runs only")
    p.add_argument("--max-minutes", type=float, help="run: stop starting chunks after this long (default: no limit)")
    p.add_argument("--chunk-minutes", type=float, default=9.0, help="longest chunk of one run (default 9)")
    p.add_argument("--chunk-iterations", type=int, help="also end a chunk after this many iterations")
    p.add_argument("--max-chunks", type=int, help="run: at most this many chunks")
    p.add_argument("--parallel", type=int, default=1,
                   help="run: chunks of different runs at once on this machine, each its own process "
                        "(default 1; runs of one terrain and seed never run together)")
    # An N-LIMB run checkpoints before it writes its interim outputs, so a kill inside the grace
    # loses only those; a longer grace is GPU time spent waiting.
    p.add_argument("--grace", type=float, default=30.0,
                   help="seconds a run gets after SIGTERM to stop at its iteration's end before it is killed")
    p.add_argument("--docs", default="docs", help="report: where RESULTS.md and results/ go")
    p.add_argument("--to", help="export: the folder of the copy (replaced if it is an earlier export)")
    p.add_argument("--packed", action="store_true",
                   help=f"export: the copy as one compressed archive's parts, --to/{PACKED}.part00 ..., which "
                        "`unpack --archive` lays out there (a partial run's checkpoint carries in about 0.6 of its size)")
    p.add_argument("--from", dest="source", help="restore: a report's results folder (docs/results); "
                   "equate: tools/same_training.py's JSON")
    p.add_argument("--why", help="redo: why the runs start again (kept with their set-aside chunks)")
    p.add_argument("--max-mib", type=float, default=None,
                   help="export: refuse a copy larger than this; default: 64 MiB (what a GPU call carries) "
                        "less the working tree that travels with it and 1 MiB spare")
    p.add_argument("--archive", help="pack/unpack: PATH of the parts PATH.part00, PATH.part01, ...")
    p.add_argument("--max-parts", type=int, default=7, help="pack: fail if it takes more parts (a call returns 8 files)")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return parser().parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        for name in ("max_minutes", "chunk_minutes", "chunk_iterations", "max_chunks", "parallel", "grace", "max_mib",
                     "max_parts"):
            value = getattr(args, name)
            if value is not None and not value > 0:
                raise DriverError(f"--{name.replace('_', '-')} must be positive, got {value}")
        root = Path(args.dir)
        if args.command == "unpack":  # into a folder that may hold no experiment yet
            return command_unpack(root, args)
        if args.command == "restore":
            return command_restore(root, args)
        saved = Experiment.load_state(root)
        protocol = make_protocol(args, saved["protocol"] if saved else None)
        exp = Experiment(root, protocol, saved)
        if saved is None and args.command in ("status", "report", "export", "pack", "redo", "equate"):
            raise DriverError(f"no state file in {root}: nothing has run there (start with: run --dir {root})")
        unmatched = [pattern for pattern in args.only or [] if not any(matches(r["key"], [pattern]) for r in exp.runs)]
        if unmatched:
            raise DriverError(f"--only {' '.join(unmatched)} matches no run (runs are TERRAIN/METHOD/sSEED, "
                              f"e.g. {exp.runs[0]['key']})")
        if args.command in ("plan", "run"):  # the protocol is fixed from here on
            exp.validate()
            root.mkdir(parents=True, exist_ok=True)
            exp.save()
        return {"plan": command_plan, "run": command_run, "status": command_status, "report": command_report,
                "export": command_export, "pack": command_pack, "redo": command_redo, "equate": command_equate}[
            args.command](exp, args)
    except DriverError as e:
        print(f"experiments: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
