"""Do two trees train the same? Runs the same short CPU trainings with each tree's code and
compares their metrics row by row, bit for bit, timings aside.

An experiment's table may join runs whose code digests differ (nlimb/provenance.py) when the
change between them cannot touch those runs, e.g. a Gaps-only generator fix under Flat's runs.
This is the check that says so: same seeds, same settings, the same numbers.

    python tools/same_training.py OTHER_TREE [--terrain flat] [--out FILE.json]

OTHER_TREE is a checkout of the other commit (e.g. `git worktree add /tmp/old COMMIT`); this
script links its nlimb/engine etc. as the device set-up does, so it runs without installing.
Exit 0 when every case agrees, 1 when one differs, 2 on bad input.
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

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("grammar", "engine", "kernels", "learn", "assets")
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
    """nlimb/engine -> ../engine etc., so PYTHONPATH=tree imports that tree's code."""
    for name in PACKAGES:
        link = tree / "nlimb" / name
        if not link.exists():
            link.symlink_to(Path("..") / name)


def train(tree: Path, case: list[str], terrain: str, out: Path) -> Path:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONHASHSEED": "0"}
    argv = [sys.executable, "-c", "from nlimb.learn.train import main; main()",
            "--terrain", terrain, "--seed", "0", "--out", str(out), "--no-progress", *case]
    done = subprocess.run(argv, cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"training with {tree} failed: {(done.stderr or done.stdout).strip().splitlines()[-1:]}")
    return out / "metrics.jsonl"


def untimed(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith(TIMING_PREFIXES)}


def same_value(a, b) -> bool:
    """Equal, counting NaN (a metric with nothing to average, e.g. no episode ended) as equal to NaN."""
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def compare_metrics(a: Path, b: Path) -> list[str]:
    """The differences between two metrics.jsonl files, timings aside: [] when they agree."""
    rows_a = [untimed(json.loads(line)) for line in a.read_text().splitlines() if line.strip()]
    rows_b = [untimed(json.loads(line)) for line in b.read_text().splitlines() if line.strip()]
    problems = [] if len(rows_a) == len(rows_b) else [f"{len(rows_a)} rows against {len(rows_b)}"]
    for i, (ra, rb) in enumerate(zip(rows_a, rows_b)):
        for key in sorted(set(ra) | set(rb)):
            if not same_value(ra.get(key), rb.get(key)):
                problems.append(f"row {i + 1} {key}: {ra.get(key)!r} against {rb.get(key)!r}")
    return problems


def digest_of(tree: Path) -> str:
    done = subprocess.run([sys.executable, "-c", "from nlimb.provenance import code_digest; print(code_digest())"],
                          cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True)
    return done.stdout.strip() or "unknown"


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
            except RuntimeError as e:
                print(f"same_training: {name}: {e}", file=sys.stderr)
                return 2
            problems = compare_metrics(a, b)
            rows = len(a.read_text().splitlines())
            result["cases"][name] = {"args": CASES[name], "rows": rows, "differences": problems[:20]}
            print(f"same_training: {name}: {rows} metric rows, "
                  + ("identical, timings aside" if not problems else f"{len(problems)} differences: {problems[0]}"),
                  flush=True)
    result["same"] = all(not c["differences"] for c in result["cases"].values())
    if args.out:
        tmp_out = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp_out.write_text(json.dumps(result, indent=1) + "\n")
        tmp_out.replace(args.out)
    return 0 if result["same"] else 1


if __name__ == "__main__":
    sys.exit(main())
