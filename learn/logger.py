"""A run's logs: metrics.jsonl (one line per iteration), TensorBoard, and the progress bar."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from ..files import write_atomic
from .config import TrainConfig


class RunLogger:
    """metrics.jsonl, TensorBoard and the progress: a bar on a terminal, else one line per
    iteration with the share of the budget done and the time left. ``source`` says where the
    settings came from (e.g. "preset cpu"), for the first line; ``dist_entropy`` is the last
    estimate of the design distribution's entropy (a resumed run's), shown until the next."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, start_steps: int = 0, resumed: bool = False,
                 source: str = "", dist_entropy: float = float("nan")):
        # A fresh run's metrics replace any of an earlier run (a folder given with --force).
        self.jsonl = open(run_dir / "metrics.jsonl", "a" if resumed else "w")
        # purge_step: TensorBoard drops the events after the checkpoint (at start_steps, logged
        # already), which the resumed run logs again; a fresh run drops any earlier run's.
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start_steps + 1 if resumed else 0)
        self.total = cfg.run.steps
        self.bar = None
        if cfg.run.progress and sys.stderr.isatty():
            self.bar = tqdm(total=cfg.run.steps, initial=start_steps, unit="step", unit_scale=True, dynamic_ncols=True)
        else:
            print(f"nlimb-train: run folder {run_dir}, {self.total:,} env steps"
                  + (f" from {start_steps:,}" if resumed else "") + (f", {source}" if source else ""), flush=True)
        self.last = self.start_steps = start_steps
        self.dist_entropy = dist_entropy
        self.start = time.perf_counter()

    def log(self, m: dict) -> None:
        # The loop's own clock, compiles, checkpoints and logging included: fps/total counts
        # only the iteration.
        loop_s = time.perf_counter() - self.start
        m = {**m, "time/loop_s": loop_s, "fps/loop": (m["env_steps"] - self.start_steps) / max(loop_s, 1e-9)}
        self.jsonl.write(json.dumps({k: v for k, v in m.items() if is_number(v)}) + "\n")
        self.jsonl.flush()
        step = m["env_steps"]
        for k, v in m.items():
            if k not in ("iteration", "env_steps") and is_number(v) and math.isfinite(v):
                self.tb.add_scalar(k, v, step)
        self.dist_entropy = m.get("design/dist_entropy", self.dist_entropy)
        text = {"fps": f"{m['fps/total']:,.0f}", "return": f"{m['episode_return']:.2f}",
                "entropy": f"{self.dist_entropy:.2f}"}
        if self.bar is not None:
            self.bar.update(step - self.last)
            self.bar.set_postfix(text)
        else:
            left = (self.total - step) / m["fps/loop"] if m["fps/loop"] > 0 else float("nan")
            eta = duration(left) if math.isfinite(left) else "?"
            print(f"iter {m['iteration']:5d} steps {step:>12,} {100 * step / max(self.total, 1):5.1f}% ETA {eta} "
                  + " ".join(f"{k} {v}" for k, v in text.items()), flush=True)
        self.last = step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.tb.close()
        self.jsonl.close()


def duration(seconds: float) -> str:
    """H:MM:SS."""
    s = max(0, round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def read_metrics(path: Path) -> list[dict]:
    """Every whole line of a metrics.jsonl, in order ([] if there is none)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the line a kill cut short
            pass
    return rows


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


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)
