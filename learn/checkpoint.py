"""Checkpoints: written atomically, loaded with one clear error if corrupt or incompatible.

A checkpoint is one ``torch.save`` file holding the learner's state dicts, the env's physics
and episode state, the random generators and the loop's counters, so ``--resume`` continues
the same run rather than a similar one.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import torch

from ..files import write_atomic

FORMAT = "nlimb-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, corrupt, or from an incompatible run."""


def checkpoint_path(run_dir: str | Path, iteration: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"ckpt_{iteration:07d}.pt"


def save_checkpoint(run_dir: str | Path, iteration: int, state: dict, keep: int = 2) -> Path:
    """Write ``state`` for ``iteration`` atomically and prune all but the newest ``keep``."""
    path = _write(checkpoint_path(run_dir, iteration), iteration, state)
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def save_milestone(run_dir: str | Path, iteration: int, state: dict) -> Path:
    """A checkpoint kept for good (the generalisation study's), in checkpoints/milestones/."""
    return _write(Path(run_dir) / "checkpoints" / "milestones" / f"ckpt_{iteration:07d}.pt", iteration, state)


def _write(path: Path, iteration: int, state: dict) -> Path:
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, "iteration": iteration, **state}, buffer)
    write_atomic(path, buffer.getvalue())
    return path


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
        state = torch.load(path, map_location=map_location, weights_only=False)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, OSError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {e}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an nlimb checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')!r}; this nlimb reads {VERSION}")
    state["path"] = str(path)
    return state
