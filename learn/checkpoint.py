"""Checkpoints: written atomically, loaded with one clear error if corrupt or incompatible.

A checkpoint is one ``torch.save`` file holding the learner's state dicts, the env's physics
and episode state, the random generators and the loop's counters, so ``--resume`` continues
the same run rather than a similar one.
"""

from __future__ import annotations

import copy
import functools
import io
import threading
import time
import zipfile
from pathlib import Path

import torch

from ..files import write_atomic
from ..provenance import code_digest

FORMAT = "nlimb-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, corrupt, or from an incompatible run."""


def checkpoint_path(run_dir: str | Path, iteration: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"ckpt_{iteration:07d}.pt"


class CheckpointWriter:
    """Rolling checkpoints of one run folder, each written to disk while training goes on.

    ``save`` takes a private copy of the state at once, in the caller's thread (tensors are
    copied on their own device, in stream order), so the file holds that moment even though
    the model keeps training. Serialising, writing, fsync and pruning then run on a background
    thread, overlapping the next iteration (28 MB at 8192 envs; in the loop, serialising was
    two thirds of the checkpoint's cost, docs/PERFORMANCE.md). At most one write is in flight.
    Call ``wait`` before logging the next iteration: then a kill loses at most one iteration,
    as with synchronous writes. A failed write raises from the next ``wait`` or ``save``.
    ``copy_s`` is the last checkpoint's copy time [s] (the caller's thread), and
    :meth:`take_write_time` the last write's (the background thread), for the loop's metrics.
    """

    def __init__(self, run_dir: str | Path, keep: int = 2):
        self.run_dir, self.keep = Path(run_dir), keep
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.copy_s = 0.0
        self._write_s: float | None = None

    def save(self, iteration: int, state: dict) -> Path:
        self.wait()
        path = checkpoint_path(self.run_dir, iteration)
        start = time.perf_counter()
        # deepcopy, not a walk over dicts: it keeps state dicts' _metadata and copies the
        # loop's own objects (its History) too.
        snapshot = copy.deepcopy(state)
        self.copy_s = time.perf_counter() - start
        self._thread = threading.Thread(target=self._run, args=(path, iteration, snapshot),
                                        name="nlimb-checkpoint", daemon=True)
        self._thread.start()
        return path

    def _run(self, path: Path, iteration: int, snapshot: dict) -> None:
        start = time.perf_counter()
        try:
            _store(path, _serialize(iteration, snapshot), self.run_dir, self.keep)
        except BaseException as e:  # raised in the training thread by wait()
            self._error = e
        self._write_s = time.perf_counter() - start

    def take_write_time(self) -> float | None:
        """Wall time [s] of the write finished since the last call (None if none was):
        serialising, writing, fsync and pruning."""
        write_s, self._write_s = self._write_s, None
        return write_s

    def close(self) -> None:
        """Let a write in flight finish, without raising (for cleanup on another error)."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def wait(self) -> None:
        """Block until the last checkpoint is on disk; raise its error if it failed."""
        self.close()
        if self._error is not None:
            error, self._error = self._error, None
            raise error


# What the generalisation study reads of a milestone (learn/baselines.py: study_checkpoints). The
# envs' state and the optimiser's are most of a checkpoint at the gpu preset, and milestones
# travel with their run between GPU slots.
MILESTONE_KEYS = ("algorithm", "counters", "ppo")


def policy_only(ppo_state: dict) -> dict:
    """A PPO state dict without its optimiser: what acting and evaluating need."""
    return {key: value for key, value in ppo_state.items() if key != "optimizer"}


def save_milestone(run_dir: str | Path, iteration: int, state: dict) -> Path:
    """A checkpoint kept for good (the generalisation study's), in checkpoints/milestones/: the
    controller (without its optimiser) and the counters; not resumable."""
    kept = {key: state[key] for key in MILESTONE_KEYS if key in state}
    kept["ppo"] = policy_only(kept["ppo"])
    return _write(Path(run_dir) / "checkpoints" / "milestones" / f"ckpt_{iteration:07d}.pt", iteration, kept)


def _write(path: Path, iteration: int, state: dict) -> Path:
    write_atomic(path, _serialize(iteration, state))
    return path


@functools.cache
def running_code() -> str:
    """The code digest of this process's code (nlimb/provenance.py), once: every checkpoint
    names the code that wrote it, so a resume under other code can say so."""
    return code_digest()


def _serialize(iteration: int, state: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, "iteration": iteration, "code": running_code(), **state}, buffer)
    return buffer.getvalue()


def _store(path: Path, data: bytes, run_dir: str | Path, keep: int) -> None:
    write_atomic(path, data)
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The rolling checkpoints, oldest first (milestones are not among them)."""
    return sorted((Path(run_dir) / "checkpoints").glob("ckpt_*.pt"))


def list_milestones(run_dir: str | Path) -> list[Path]:
    return sorted((Path(run_dir) / "checkpoints" / "milestones").glob("ckpt_*.pt"))


def load_checkpoint(path_or_run: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint file, or the newest one in a run folder."""
    path = Path(path_or_run)
    if path.is_dir():
        found = list_checkpoints(path)
        if not found:
            raise CheckpointError(f"no checkpoints in {path / 'checkpoints'}")
        path = found[-1]
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = path.read_bytes()
        # torch.load does not check the zip's CRCs: a flipped bit would load as a silently wrong
        # tensor. zipfile's testzip does.
        damaged = zipfile.ZipFile(io.BytesIO(data)).testzip()
        if damaged is not None:
            raise CheckpointError(f"{damaged} fails its CRC check")
        state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - a torn or damaged file fails in many ways, all one line
        detail = " ".join(str(e).split())[:200] or type(e).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {detail}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an nlimb checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')!r}; this nlimb reads {VERSION}")
    _check_controllers_finite(state, path)
    state["path"] = str(path)
    return state


def _check_controllers_finite(state: dict, path: Path) -> None:
    """Refuse a checkpoint whose controller (the run's, a baseline's best, universal or stage
    one) has a non-finite weight or observation statistic: it came from a diverged run."""
    stage = state.get("stage")
    controllers = {"controller": state.get("ppo"), "universal controller": state.get("universal"),
                   "stage controller": stage.get("state", {}).get("ppo") if isinstance(stage, dict) else None}
    for what, ppo in controllers.items():
        if not isinstance(ppo, dict):
            continue
        for part in ("model", "normalizer"):
            tensors = ppo.get(part)
            for name, t in tensors.items() if isinstance(tensors, dict) else ():
                if torch.is_tensor(t) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
                    raise CheckpointError(f"{path}: its {what} has non-finite values ({part} {name}); "
                                          "it comes from a run that diverged")


def load_resumable(run_dir: str | Path, log=print) -> dict:
    """The newest usable checkpoint of a run folder. An unusable newer one (corrupt, torn,
    non-finite) is skipped with one line through ``log``; if none is usable, the newest one's
    error is raised."""
    found = list_checkpoints(run_dir)
    if not found:
        raise CheckpointError(f"no checkpoints in {Path(run_dir) / 'checkpoints'}")
    first_error = None
    for path in reversed(found):
        try:
            state = load_checkpoint(path)
        except CheckpointError as e:
            first_error = first_error or e
            continue
        if first_error is not None:
            log(f"nlimb-train: {first_error}; resuming from {path.name}, the newest usable checkpoint")
        return state
    raise first_error


def remove_orphans(run_dir: str | Path) -> None:
    """Delete the temporary files of checkpoint writes a kill cut short."""
    for folder in (Path(run_dir) / "checkpoints", Path(run_dir) / "checkpoints" / "milestones"):
        for tmp in folder.glob(".ckpt_*.tmp"):
            tmp.unlink(missing_ok=True)
