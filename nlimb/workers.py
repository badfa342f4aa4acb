"""Worker processes for the host-side bursts of a training run.

Resampling thousands of designs is pure Python and numpy: replaying each derivation into a
Design and packing it for the engine, seconds for a batch on one core, long beside an
iteration (docs/PERFORMANCE.md). A
:class:`HostPool` spreads such a batch over spawned processes. The functions it maps are pure,
so results do not depend on the number of workers.

Workers ignore SIGINT and SIGTERM: the training process owns those and stops at the end of an
iteration. A worker also exits on its own once its parent is gone, for example after a kill -9.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from typing import Callable, Sequence

_auto_enabled = False


def enable_auto_workers() -> None:
    """Let :func:`default_workers` choose workers. nlimb-train calls this: spawned workers
    re-import the main module, which is safe for our entry points but not for a user's script
    without an ``if __name__ == "__main__":`` guard, so library use gets workers only on request."""
    global _auto_enabled
    _auto_enabled = True


def default_workers(num_items: int) -> int:
    """Once enabled: one worker per spare CPU core, at most 8, for batches of at least 1024
    items; else 0."""
    if not _auto_enabled or num_items < 1024:
        return 0
    return max(0, min(8, (os.cpu_count() or 1) - 1))


class HostPool:
    """Maps a function over chunks of a list in ``workers`` processes. It starts them on first
    use, and runs serially for batches under ``min_batch`` or when ``workers`` is 0."""

    def __init__(self, workers: int, min_batch: int = 256):
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.workers = workers
        self.min_batch = min_batch
        self._executor: ProcessPoolExecutor | None = None
        self._background: ThreadPoolExecutor | None = None

    def map_chunks(self, fn: Callable[..., list], items: Sequence, *args) -> list:
        """``fn(chunk, *args)`` over consecutive chunks of ``items``, concatenated in order. ``fn``
        must be a module-level function or a picklable callable that returns one result per
        item."""
        return [result for batch in self.map_batches(fn, items, *args) for result in batch]

    def map_batches(self, fn: Callable, items: Sequence, *args) -> list:
        """``fn(chunk, *args)`` over consecutive chunks of ``items``: the list of its results,
        one per chunk, in order (a single chunk when serial, none for no items)."""
        items = list(items)
        tasks = self.stream(fn, *args, total=len(items))
        for i in range(0, len(items), tasks.chunk):
            tasks.submit(items[i : i + tasks.chunk])
        return tasks.results()

    def stream(self, fn: Callable, *args, total: int) -> "TaskStream":
        """Tasks ``fn(chunk, *args)`` for a batch of about ``total`` items, handed over a chunk
        at a time, so the caller can prepare the next chunk while workers run the last. Serial
        (each task runs at once, in this process) with no workers or under ``min_batch`` items."""
        if self.workers == 0 or total < max(self.min_batch, 1):
            return TaskStream(fn, args, None, max(total, 1))
        if self._executor is None:
            # spawn: the parent holds CUDA contexts and library threads that a fork would copy.
            self._executor = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_worker_init, initargs=(os.getpid(),))
        # Two chunks per worker even out their lengths.
        return TaskStream(fn, args, self._executor, -(-total // (2 * self.workers)))

    def background(self, fn: Callable, *args) -> Future:
        """``fn(*args)`` on this pool's one background thread, calls run one after another: the
        caller goes on while ``fn`` hands chunks to the workers and waits for them (a wait that
        holds no GIL), and takes the result with ``.result()``."""
        if self._background is None:
            self._background = ThreadPoolExecutor(1, thread_name_prefix="host-pool")
        return self._background.submit(fn, *args)

    def close(self) -> None:
        if self._background is not None:
            self._background.shutdown(wait=True, cancel_futures=True)
            self._background = None
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def __enter__(self) -> "HostPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TaskStream:
    """Tasks of one :meth:`HostPool.stream`: ``submit`` chunks (of about ``chunk`` items), then
    ``results`` gives ``fn``'s result for each, in submission order."""

    def __init__(self, fn: Callable, args: tuple, executor: ProcessPoolExecutor | None, chunk: int):
        self.fn, self.args, self.executor, self.chunk = fn, args, executor, chunk
        self._futures: list[Future] = []

    def submit(self, items: list) -> None:
        if self.executor is not None:
            self._futures.append(self.executor.submit(self.fn, items, *self.args))
        else:
            done = Future()
            done.set_result(self.fn(items, *self.args))
            self._futures.append(done)

    def results(self) -> list:
        return [future.result() for future in self._futures]


_SHARED: dict[int, HostPool] = {}


def shared_pool(workers: int) -> HostPool:
    """This process's pool of ``workers`` workers: the trainers a baseline builds one after
    another share it instead of each spawning its own."""
    if workers not in _SHARED:
        _SHARED[workers] = HostPool(workers)
    return _SHARED[workers]


def close_shared_pools() -> None:
    for pool in _SHARED.values():
        pool.close()
    _SHARED.clear()


def _worker_init(parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    def exit_when_orphaned():
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=exit_when_orphaned, daemon=True).start()
