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
    """metrics.jsonl, TensorBoard and the progress bar."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, start_steps: int = 0, resumed: bool = False):
        # A fresh run's metrics replace any of an earlier run (a folder given with --force).
        self.jsonl = open(run_dir / "metrics.jsonl", "a" if resumed else "w")
        # purge_step: TensorBoard drops events past the checkpoint, which the resumed run rewrites.
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start_steps if resumed else None)
        self.bar = None
        if cfg.run.progress and sys.stderr.isatty():
            self.bar = tqdm(total=cfg.run.steps, initial=start_steps, unit="step", unit_scale=True, dynamic_ncols=True)
        self.last = self.start_steps = start_steps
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
