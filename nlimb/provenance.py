"""Where a measurement's code came from: the commit, and a digest of the code itself.

Benchmarks and the experiment driver record both with every result, so a figure names the
code it ran even on a GPU machine whose copy of the tree has no usable .git.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # the checkout: nlimb/, engine/, learn/, ...

# The folders whose files make the code a run executes (the package, its data, the presets).
CODE_DIRS = ("nlimb", "engine", "kernels", "grammar", "learn", "assets")


def code_digest(root: Path | None = None) -> str:
    """SHA-256 (first 16 hex digits) of every file the runs execute or read, by path and
    content: two results with the same digest ran the same code, whatever their commits (a
    commit that changes only docs or tools leaves it). Computed from the files, so it holds on
    a GPU machine whose tree travels without .git; links (the device's nlimb/engine -> ../engine)
    and caches are skipped."""
    root = root or ROOT
    h = hashlib.sha256()
    for top in CODE_DIRS:
        for folder, dirs, files in os.walk(root / top):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__" and not (Path(folder) / d).is_symlink())
            for name in sorted(files):
                path = Path(folder) / name
                if path.is_symlink() or name.endswith((".pyc", ".tmp")):
                    continue
                h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def git_commit() -> str:
    """The checkout's commit, + "+dirty" with uncommitted changes to tracked files; where there
    is no git, NLIMB_COMMIT if set, else "unknown"."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        head = None
    if head is None or head.returncode != 0:
        return os.environ.get("NLIMB_COMMIT", "unknown")
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
