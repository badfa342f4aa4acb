"""CPU threads for torch and its OpenMP pool, set once at the start of an entry point.

A CPU run here is many small tensor ops (the default model is 16 wide) between Warp kernel
launches, which run on the calling thread. Intra-op threads gain little on such ops, and when
the cores are shared with other work, threads that wait for each other at every op's barrier
lose far more (docs/PERFORMANCE.md has the measurements). So by default torch gets half the
cores this process may run on, at most 4 (1 on a 2-core machine), and one inter-op thread;
spawned worker processes get one (they inherit ``OMP_NUM_THREADS``). ``NLIMB_THREADS``
overrides the count. Warp's CPU kernels need no setting: each launch runs on the calling thread.
"""

from __future__ import annotations

import os

import torch

MAX_DEFAULT_THREADS = 4


def available_cpus() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_threads(cpus: int | None = None) -> int:
    """Half the cores, at most MAX_DEFAULT_THREADS, at least 1."""
    return max(1, min(MAX_DEFAULT_THREADS, (cpus or available_cpus()) // 2))


def configure_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads (``threads``, else ``NLIMB_THREADS``, else
    :func:`default_threads`) and one inter-op thread; spawned processes get one thread each
    unless ``OMP_NUM_THREADS`` is already set. Returns the intra-op thread count."""
    if threads is None:
        env = os.environ.get("NLIMB_THREADS", "").strip()
        threads = int(env) if env.isdigit() and int(env) > 0 else default_threads()
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only possible before the first inter-op parallel work; it stays as it was
        pass
    # Read by torch/OpenMP as a spawned worker starts: the workers' work is Python and numpy.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return threads
