"""The training loop of every run: N-LIMB, each baseline stage and the generalisation study.

:meth:`Runner.learn` takes a :class:`Task` (a :class:`~nlimb.learn.coopt.CoOptimizer`, or a
baseline's stage) and runs, once per iteration: iterate -> wait for the checkpoint writer ->
log -> milestones -> checkpoint -> signals. SIGTERM and Ctrl-C set a stop flag; the run stops
at the end of the iteration, with a checkpoint of exactly that iteration, so ``--resume``
continues as if it had never stopped. Under torchrun every rank runs the same loop and stops
at the same iteration (any rank's signal stops all); only rank 0 writes.
"""

from __future__ import annotations

import functools
import signal
import time
from pathlib import Path
from typing import Protocol

from .checkpoint import CheckpointWriter, list_checkpoints, save_milestone
from .distributed import SINGLE_PROCESS, DistContext, SingleProcess
from .logger import RunLogger
from .ppo import DivergenceError


class TrainingDiverged(Exception):
    """The divergence guard stopped the run; the message is the one line for the user."""


def stop_status(sig: int | None) -> tuple[str, int]:
    """(what stopped a run, its exit status): Ctrl-C 130; SIGTERM, or another rank's signal, 143."""
    if sig == signal.SIGINT:
        return "Ctrl-C", 130
    return ("SIGTERM" if sig == signal.SIGTERM else "a signal to another rank"), 143


class Task(Protocol):
    """What a Runner trains, one iteration at a time."""

    iteration: int  # iterations done; a checkpoint's number
    env_steps: int  # env steps done (milestones count these)

    def done(self) -> bool: ...

    def run_iteration(self) -> dict: ...  # that iteration's metrics, with "iteration" and "env_steps"

    def checkpoint_due(self) -> bool: ...  # after an iteration: whether to checkpoint now

    def checkpoint_state(self) -> dict | None: ...  # a collective; None on ranks other than 0


class Runner:
    """One run folder's loop machinery: checkpoint writer, logger (rank 0 only), milestones
    (env steps at which a checkpoint is kept for good) and the stop signals, which are handled
    from construction to :meth:`close`."""

    def __init__(self, run_dir: Path, logger: RunLogger | None, *, keep_checkpoints: int,
                 ctx: DistContext | SingleProcess = SINGLE_PROCESS, milestones=()):
        self.run_dir, self.logger, self.ctx = Path(run_dir), logger, ctx
        self.writer = CheckpointWriter(run_dir, keep=keep_checkpoints)
        self.milestones = sorted(milestones)
        self.stop_signal: int | None = None  # the signal that asked this process to stop
        self.stopped = False  # the loop stopped on a signal (of any rank)
        self._previous = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._request_stop)
            # The signal may land on a gloo or c10d thread in a blocking call; restart that call
            # rather than fail it with EINTR, which those threads treat as fatal (SIGABRT).
            signal.siginterrupt(sig, False)

    def _request_stop(self, sig, frame) -> None:
        self.stop_signal = sig

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Let the checkpoint in flight finish, restore the signal handlers and close the logs
        (on an error too: TensorBoard keeps up to 2 minutes of events unwritten)."""
        self.writer.close()
        for sig, old in self._previous.items():
            signal.signal(sig, old)
        self._previous = {}
        if self.logger is not None:
            self.logger.close()

    def stopping(self) -> bool:
        """Whether any rank was asked to stop (every rank calls this at the same point)."""
        self.stopped = self.stopped or self.ctx.any(self.stop_signal is not None)
        return self.stopped

    def save(self, task: Task, write=None) -> float:
        """A checkpoint of ``task`` (``write``: the rolling writer's save by default): under
        torchrun every rank takes part, rank 0 writes. Returns the time taken to gather the
        state [s]."""
        start = time.perf_counter()
        snapshot = task.checkpoint_state()
        gathered = time.perf_counter() - start
        if snapshot is not None:
            (write or self.writer.save)(task.iteration, snapshot)
        return gathered

    def learn(self, task: Task) -> bool:
        """Train ``task`` until it is done (True) or a signal stops it (False, after a
        checkpoint of the last iteration). A non-finite loss, gradient or parameter stops it
        with :class:`TrainingDiverged` before that iteration is logged or checkpointed."""
        try:
            return self._learn(task)
        except DivergenceError as e:
            self.writer.close()  # the last checkpoint, finite, lands on disk
            last = list_checkpoints(self.run_dir)
            kept = f"the last finite checkpoint is {last[-1].relative_to(self.run_dir)}" if last else \
                "no checkpoint was written before"
            raise TrainingDiverged(f"training diverged at iteration {self._current}: {e}; {kept}") from None

    def _learn(self, task: Task) -> bool:
        self._current = task.iteration  # the iteration being run or checkpointed, for the guard's message
        if self.stopping():  # asked before this task began (between a search's stages)
            self.save(task)
            self.writer.wait()
            return False
        # The loop's own work after an iteration (the wait for the last checkpoint's write,
        # logging, the next checkpoint's snapshot), logged with the iteration that follows.
        gap: dict[str, float] = {}
        gap_start = None
        while not task.done():
            before, self._current = task.env_steps, task.iteration + 1
            if gap_start is not None:
                gap["time/between_s"] = time.perf_counter() - gap_start
            metrics = {**task.run_iteration(), **gap}
            gap_start = time.perf_counter()
            self.writer.wait()  # the last checkpoint is on disk before this iteration is logged
            waited = time.perf_counter() - gap_start
            if self.logger is not None:
                self.logger.log(metrics)
            if any(before < m <= task.env_steps for m in self.milestones):
                self.save(task, functools.partial(save_milestone, self.run_dir))
            snapshot_start = time.perf_counter()
            # wait: for the write of the checkpoint before this iteration, which took write_s
            # on the writer's thread; state (gathered to the host) and copy: the next one's.
            gap = {"time/checkpoint_wait_s": waited}
            written = self.writer.take_write_time()
            if written is not None:
                gap["time/checkpoint_write_s"] = written
            saved = task.checkpoint_due()
            if saved:
                gap["time/checkpoint_state_s"] = self.save(task)
                gap["time/checkpoint_copy_s"] = self.writer.copy_s
            gap["time/checkpoint_s"] = time.perf_counter() - snapshot_start
            if self.stopping():
                if not saved:
                    self.save(task)
                self.writer.wait()
                return False
        self.writer.wait()
        return True
