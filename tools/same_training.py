"""Do two trees train the same? Runs the same short CPU trainings with each tree's code and
compares their metrics row by row, bit for bit, timings aside; the whole terrain bank each
tree builds for the run; and the settings both trees resolved.

An experiment's table may join runs whose code digests differ (nlimb/provenance.py) when the
change between them cannot touch those runs, e.g. a Gaps-only generator fix under Flat's runs.
This is the check that says so: same seeds, same settings, the same numbers, the same ground.

    python tools/same_training.py OTHER_TREE [--terrain flat] [--out FILE.json]

OTHER_TREE is a checkout of the other commit (e.g. `git worktree add /tmp/old COMMIT`); this
script links its nlimb/engine etc. as the device set-up does, and runs each tree's code from
that tree (its folder as the working directory and PYTHONPATH), without installing.
Exit 0 when every case agrees, 1 when one differs, 2 on bad input.

What it cannot see: the CUDA-only paths (graphs, packed attention, torch.compile), and states
the short runs never reach, except through the terrain's heights, which it compares whole.
Settings that only one tree has are listed, not counted: the metrics say whether they matter.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from experiments import PROFILES  # noqa: E402

from nlimb.files import write_atomic  # noqa: E402
from nlimb.learn.config import load_toml  # noqa: E402
from nlimb.learn.logger import read_metrics  # noqa: E402
from nlimb.provenance import CODE_DIRS  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
# The top-level folders the nlimb package maps in (nlimb/ itself aside).
PACKAGES = tuple(d for d in CODE_DIRS if d != "nlimb")
# Wall-clock measurements, which differ between any two runs.
TIMING_PREFIXES = ("time/", "fps/")

# N-LIMB at the CPU default (design updates included), and the two baselines at the driver's
# tiny sizes, which fit their plans into a few hundred steps.
CASES = {
    "nlimb": ["--steps", "30000", "--set", "run.host_workers=0", "--set", "run.eval_episodes=1"],
    "random-search": ["--algorithm", "random-search", "--steps", "640", *PROFILES["tiny"].args],
    "ablation": ["--algorithm", "ablation", "--steps", "640", *PROFILES["tiny"].args],
}


def link_packages(tree: Path) -> None:
    """nlimb/engine -> ../engine etc., so that code run from ``tree`` imports ``tree``'s packages."""
    for name in PACKAGES:
        link = tree / "nlimb" / name
        if not link.exists():
            link.symlink_to(Path("..") / name)


# In the tree under test: the sha256 of the terrain bank its code builds for a run's config.toml.
BANK_DIGEST = """
import hashlib, sys, tomllib
from nlimb.engine.terrain import make_bank
env = tomllib.loads(open(sys.argv[1]).read())["env"]
bank = make_bank(env["terrain"], env["terrain_count"], seed=env["terrain_seed"], **env["terrain_params"])
print(bank.heights.shape, hashlib.sha256(bank.heights.tobytes()).hexdigest())
"""


def in_tree(tree: Path, argv: list[str]) -> str:
    """Runs ``python argv`` with ``tree``'s code (its folder first on sys.path); its stdout."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONHASHSEED": "0"}
    done = subprocess.run([sys.executable, *argv], cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr or done.stdout).strip().splitlines()
        raise RuntimeError(f"{tree}: {last[-1] if last else f'exit {done.returncode}'}")
    return done.stdout


def train(tree: Path, case: list[str], terrain: str, out: Path) -> Path:
    in_tree(tree, ["-c", "from nlimb.learn.train import main; main()",
                   "--terrain", terrain, "--seed", "0", "--out", str(out), "--no-progress", *case])
    return out


def settings(config: Path) -> dict[str, object]:
    """A run's resolved settings, flattened to dotted keys (its output folder aside)."""
    flat: dict[str, object] = {}

    def walk(prefix, value):
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(f"{prefix}{k}.", v)
        else:
            flat[prefix[:-1]] = value
    walk("", load_toml(config))
    flat.pop("run.out", None)
    return flat


def compare_runs(runs: dict[Path, Path]) -> tuple[list[str], dict]:
    """The differences that count between two trees' run folders ({tree: run}, this tree's first):
    metrics, terrain bank, settings both have; and the settings only one has."""
    (this, other) = runs.values()
    problems = compare_metrics(this / "metrics.jsonl", other / "metrics.jsonl")
    banks = [in_tree(tree, ["-c", BANK_DIGEST, str(run / "config.toml")]).strip()
             for tree, run in runs.items()]
    if banks[0] != banks[1]:
        problems.append(f"terrain bank: {banks[0]} against {banks[1]}")
    a, b = settings(this / "config.toml"), settings(other / "config.toml")
    problems += [f"setting {k}: {a[k]!r} against {b[k]!r}" for k in sorted(a.keys() & b.keys()) if a[k] != b[k]]
    only = {"this": sorted(a.keys() - b.keys()), "other": sorted(b.keys() - a.keys())}
    return problems, {"terrain_bank": banks[0], "settings_only_in": only}


def untimed(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith(TIMING_PREFIXES)}


def same_value(a, b) -> bool:
    """Equal, counting NaN (a metric with nothing to average, e.g. no episode ended) as equal to NaN."""
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def compare_metrics(a: Path, b: Path) -> list[str]:
    """The differences between two metrics.jsonl files, timings aside: [] when they agree."""
    rows_a, rows_b = [untimed(row) for row in read_metrics(a)], [untimed(row) for row in read_metrics(b)]
    problems = [] if len(rows_a) == len(rows_b) else [f"{len(rows_a)} rows against {len(rows_b)}"]
    for i, (ra, rb) in enumerate(zip(rows_a, rows_b)):
        for key in sorted(set(ra) | set(rb)):
            if not same_value(ra.get(key), rb.get(key)):
                problems.append(f"row {i + 1} {key}: {ra.get(key)!r} against {rb.get(key)!r}")
    return problems


def digest_of(tree: Path) -> str:
    try:
        return in_tree(tree, ["-c", "from nlimb.provenance import code_digest; print(code_digest())"]).strip()
    except RuntimeError:
        return "unknown"


def commit_of(tree: Path) -> str:
    done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True)
    return done.stdout.strip() or "unknown"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("other", type=Path, help="a checkout of the other tree")
    p.add_argument("--terrain", default="flat")
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    p.add_argument("--out", type=Path, help="write the result as JSON here")
    args = p.parse_args(argv)
    other = args.other.resolve()
    if other == ROOT:
        print("same_training: the other tree is this one; give a checkout of the other commit", file=sys.stderr)
        return 2
    if not (other / "nlimb" / "provenance.py").exists():
        print(f"same_training: {other} is not an nlimb checkout", file=sys.stderr)
        return 2
    link_packages(ROOT)
    link_packages(other)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
              "command": " ".join(["python", "tools/same_training.py", *(argv if argv is not None else sys.argv[1:])]),
              "commits": {"this": commit_of(ROOT), "other": commit_of(other)},
              "terrain": args.terrain, "trees": {"this": digest_of(ROOT), "other": digest_of(other)}, "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            try:
                a = train(ROOT, CASES[name], args.terrain, Path(tmp) / f"{name}-this")
                b = train(other, CASES[name], args.terrain, Path(tmp) / f"{name}-other")
                problems, seen = compare_runs({ROOT: a, other: b})
            except RuntimeError as e:
                print(f"same_training: {name}: training failed: {e}", file=sys.stderr)
                return 2
            rows = len(read_metrics(a / "metrics.jsonl"))
            result["cases"][name] = {"args": CASES[name], "rows": rows, **seen, "differences": problems[:20]}
            print(f"same_training: {name}: {rows} metric rows and the terrain bank "
                  + ("identical, timings aside" if not problems else f"differ in {len(problems)} places: {problems[0]}"),
                  flush=True)
    result["same"] = all(not c["differences"] for c in result["cases"].values())
    if args.out:
        write_atomic(args.out, json.dumps(result, indent=1) + "\n")
    return 0 if result["same"] else 1


if __name__ == "__main__":
    sys.exit(main())
