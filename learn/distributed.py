"""Several GPUs or machines: ``torchrun`` + torch.distributed, no scheme of our own.

``nlimb-train`` detects a torchrun launch from ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (more
than one process) and :func:`init_from_env` joins the process group: NCCL for CUDA tensors and
gloo for CPU tensors (``"cpu:gloo,cuda:nccl"`` where CUDA exists, plain gloo otherwise), every
collective bounded by ``timeout``. Rank r runs on ``cuda:LOCAL_RANK`` (or the CPU).

Each rank owns ``env.num_envs`` envs (the setting is *per rank*), samples its own designs from
the shared design distribution and rolls out with its own seeds (:func:`rank_seed`; rank 0 keeps
the run's seeds, so a one-process run is unchanged). What is shared, and how it stays identical:

- controller: gradients averaged by DDP. PPO calls model methods other than ``forward``, so the
  training forward goes through :class:`TrainForward`, a module whose forward is
  ``ActorCritic.evaluate_with_dist``, wrapped in DDP (the rollout's ``act`` / ``value`` run
  under no_grad on the bare model). Identical gradients, clipping and AdamW steps keep the
  parameters bit-identical;
- observation normaliser: every rank's (count, mean, M2) of the step's batch is all-gathered
  and Chan-merged in rank order (:class:`DistributedObsNormalizer`), so every rank holds the
  statistics of the combined batch, bit-identical across ranks;
- advantages are normalised with the mean and std of all ranks' advantages, the adaptive-KL
  learning rate adapts from the KL averaged over ranks, and PPO's logged stats are averaged;
- design distribution: the retired designs' compact choices and returns are all-gathered
  (:func:`gather_derivations`), rebuilt with ``DesignDistribution.replay`` (recorded log-probs
  kept), and every rank takes the same deterministic :meth:`DesignPPO.update`; rank 0's
  parameters and optimizer state are then broadcast (:func:`broadcast_module_state`), a no-op
  on deterministic hardware and a guarantee where kernels are not (CUDA atomics);
- env steps, episode statistics and throughput are summed over ranks.

A rank that dies or hangs: gloo/NCCL raise within ``timeout`` (at once for a closed
connection); :func:`is_peer_failure` recognises that and ``nlimb-train`` exits with one line.
:class:`Watchdog` is the backstop for host waits the backend does not bound.
"""

from __future__ import annotations

import datetime
import gc
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.nn.parallel import DistributedDataParallel

from .config import ConfigError
from .normalizer import ObsNormalizer, Stats, chan_merge
from .ppo import PPO, PPOConfig

EXIT_PEER_LOST = 3  # nlimb-train's exit status when another rank died or hung
DEFAULT_TIMEOUT_S = 600.0


class DistributedError(RuntimeError):
    """Joining the process group failed, or the launch does not fit (one line for the user)."""


class PeerBadInput(Exception):
    """Rank 0 rejected the input (and printed why); the other ranks exit with ``code`` silently."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def env_world_size() -> int:
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        return 1


def rank_seed(seed: int, rank: int, salt: int = 0) -> int:
    """A seed for ``rank``: ``seed`` itself for rank 0 without salt (a one-process run keeps its
    seeds), else a SeedSequence mix of (seed, rank, salt), below 2**31 (the env kernels take int32)."""
    if rank == 0 and salt == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**32, rank, salt]).generate_state(1)[0]) % 2**31


def resolve_devices(name: str) -> tuple[str, torch.device]:
    """("cpu" | "cuda:N" warp device, torch device) for a run.device value. Asking for CUDA
    where torch sees none is bad input (ConfigError)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name}: torch sees no CUDA device here")
        index = int(name.split(":")[1]) if ":" in name else torch.cuda.current_device()
        return f"cuda:{index}", torch.device("cuda", index)
    return "cpu", torch.device("cpu")


class SingleProcess:
    """The context of a run in one process: rank 0 of 1, whose collectives return their input,
    so the trainer has one code path for one process and for many."""

    rank = 0
    world_size = 1
    local_rank = 0
    is_main = True
    where = "this process"

    def devices(self, name: str) -> tuple[str, torch.device]:
        return resolve_devices(name)

    def controller(self, model: nn.Module, num_envs: int, config: PPOConfig) -> PPO:
        return PPO(model, num_envs, config)

    def waiting(self, what: str):
        return nullcontext()

    def all_reduce(self, x: torch.Tensor, op: str = "sum") -> torch.Tensor:
        return x

    def all_gather(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [x]

    def all_gather_padded(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [x]

    def broadcast_(self, tensors, src: int = 0) -> None:
        pass

    def broadcast_object(self, obj=None, src: int = 0):
        return obj

    def scatter_objects(self, objs: list | None = None, src: int = 0):
        return objs[0]

    def gather_objects(self, obj, dst: int = 0) -> list:
        return [obj]

    def any(self, flag: bool, device: torch.device | str = "cpu") -> bool:
        return flag

    def close(self) -> None:
        pass


SINGLE_PROCESS = SingleProcess()


@dataclass
class DistContext:
    """This process's place in the job and the collectives the trainer uses."""

    rank: int
    world_size: int
    local_rank: int
    timeout_s: float
    cuda: bool  # whether the process group has NCCL (the node has CUDA)
    watchdog: "Watchdog | None" = field(default=None, repr=False)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def where(self) -> str:
        return f"rank {self.rank} of {self.world_size}"

    # -- devices --------------------------------------------------------------------------------
    def devices(self, name: str) -> tuple[str, torch.device]:
        """(warp device, torch device) of this rank for run.device ``name``: the GPU LOCAL_RANK
        (a ``cuda:N`` setting is overridden: torchrun hands out the GPUs), or the CPU."""
        devices = resolve_devices(name)
        if devices[1].type == "cuda":
            return f"cuda:{self.local_rank}", torch.device("cuda", self.local_rank)
        return devices

    def controller(self, model: nn.Module, num_envs: int, config: PPOConfig) -> "DistributedPPO":
        """The controller's PPO: its update is that of every rank's combined batch."""
        return DistributedPPO(model, num_envs, config, self)

    # -- collectives ------------------------------------------------------------------------------
    @contextmanager
    def waiting(self, what: str):
        """Mark a host wait on the other ranks (a collective and the read of its result)."""
        if self.watchdog is None:
            yield
            return
        self.watchdog.enter(what)
        try:
            yield
        finally:
            self.watchdog.leave()

    def all_reduce(self, x: torch.Tensor, op: str = "sum") -> torch.Tensor:
        """In place; op sum, max or min."""
        ops = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX, "min": dist.ReduceOp.MIN}
        dist.all_reduce(x, op=ops[op])
        return x

    def all_gather(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Every rank's ``x`` (same shape everywhere), in rank order."""
        out = [torch.empty_like(x) for _ in range(self.world_size)]
        dist.all_gather(out, x.contiguous())
        return out

    def all_gather_padded(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Every rank's ``x`` (same dtype and number of dims, any sizes), in rank order."""
        shape = torch.tensor(list(x.shape), dtype=torch.long, device=x.device)
        with self.waiting("all_gather shapes"):
            shapes = [tuple(s.tolist()) for s in self.all_gather(shape)]
        top = [max(s[d] for s in shapes) for d in range(x.dim())]
        padded = x.new_zeros(top)
        padded[tuple(slice(0, n) for n in x.shape)] = x
        parts = self.all_gather(padded)
        return [p[tuple(slice(0, n) for n in s)] for p, s in zip(parts, shapes)]

    def broadcast_(self, tensors, src: int = 0) -> None:
        """In place, rank ``src``'s values into every rank's tensors (same shapes everywhere)."""
        for t in tensors:
            dist.broadcast(t.data if isinstance(t, nn.Parameter) else t, src)

    def broadcast_object(self, obj=None, src: int = 0):
        """Rank ``src``'s Python object on every rank (pickled, through gloo where it exists)."""
        box = [obj]
        with self.waiting("broadcast_object"):
            dist.broadcast_object_list(box, src=src, device=self._object_device())
        return box[0]

    def scatter_objects(self, objs: list | None = None, src: int = 0):
        """Rank ``src`` passes one object per rank; each rank gets its own."""
        out = [None]
        with self.waiting("scatter_objects"):
            dist.scatter_object_list(out, objs if self.rank == src else None, src=src)
        return out[0]

    def gather_objects(self, obj, dst: int = 0) -> list | None:
        """Every rank's object on rank ``dst`` (rank order); None elsewhere."""
        out = [None] * self.world_size if self.rank == dst else None
        with self.waiting("gather_objects"):
            dist.gather_object(obj, out, dst=dst)
        return out

    def any(self, flag: bool, device: torch.device | str = "cpu") -> bool:
        """Whether ``flag`` is true on any rank (every rank calls this at the same point)."""
        t = torch.tensor([1.0 if flag else 0.0], device=device)
        with self.waiting("any"):
            return bool(self.all_reduce(t, "max").item())

    def _object_device(self):
        return torch.device("cpu")

    def close(self) -> None:
        if self.watchdog is not None:
            self.watchdog.stop()
        if dist.is_initialized():
            gc.collect()  # free what still holds the process group (DDP's cycles) while it is alive
            dist.destroy_process_group()


def init_from_env(timeout_s: float = DEFAULT_TIMEOUT_S) -> DistContext | SingleProcess:
    """Join the process group of a torchrun launch; :data:`SINGLE_PROCESS` for a single process.

    Raises :class:`DistributedError` with one line if the rendezvous fails or times out.
    """
    world = env_world_size()
    if world <= 1:
        return SINGLE_PROCESS
    try:
        rank = int(os.environ["RANK"])
        local_rank = int(os.environ.get("LOCAL_RANK", rank))
    except (KeyError, ValueError):
        raise DistributedError(f"WORLD_SIZE={world} but RANK/LOCAL_RANK are missing or not integers "
                               "(launch with torchrun)") from None
    cuda = torch.cuda.is_available()
    if cuda:
        if local_rank >= torch.cuda.device_count():
            raise DistributedError(f"LOCAL_RANK {local_rank} but this node has {torch.cuda.device_count()} "
                                   "visible GPUs (lower --nproc-per-node or set CUDA_VISIBLE_DEVICES)")
        torch.cuda.set_device(local_rank)
    backend = "cpu:gloo,cuda:nccl" if cuda else "gloo"
    # The backend's threads start here and inherit this mask: SIGTERM and SIGINT then reach only
    # the main thread (whose Python handler stops the run), never a gloo or c10d thread mid-call.
    stop_signals = {signal.SIGTERM, signal.SIGINT}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
    try:
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    except Exception as e:  # noqa: BLE001 - one line for any rendezvous failure
        raise DistributedError(f"rank {rank} of {world}: could not join the process group "
                               f"({_one_line(e)})") from None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    watchdog = Watchdog(timeout_s + 30.0, f"rank {rank} of {world}")
    return DistContext(rank=rank, world_size=world, local_rank=local_rank, timeout_s=timeout_s, cuda=cuda,
                       watchdog=watchdog)


# ---- failures ------------------------------------------------------------------------------------
_PEER_PATTERNS = ("connection reset", "connection closed", "connection refused", "timed out", "timeout",
                  "gloo", "nccl", "processgroup", "broken pipe", "socket", "peer")


def is_peer_failure(e: BaseException) -> bool:
    """Whether ``e`` looks like a collective failing because another rank died or hung."""
    if hasattr(dist, "DistError") and isinstance(e, dist.DistError):
        return True
    if isinstance(e, (RuntimeError, ConnectionError, OSError)):
        text = str(e).lower()
        return any(p in text for p in _PEER_PATTERNS)
    return False


def peer_failure_message(ctx: DistContext, e: BaseException, run_dir=None) -> str:
    resume = f"; continue from the last checkpoint with --resume {run_dir}" if run_dir else ""
    return (f"nlimb-train: {ctx.where}: lost contact with the other ranks, one of them died or hangs "
            f"({_one_line(e)}); stopping{resume}")


def _one_line(e: BaseException, limit: int = 240) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Watchdog:
    """Backstop for host waits on other ranks: if one lasts longer than ``limit_s`` (the
    collective timeout plus a margin, so the backend's own error normally comes first), print
    one line and exit with :data:`EXIT_PEER_LOST` rather than hang."""

    def __init__(self, limit_s: float, where: str):
        self.limit_s = limit_s
        self.where = where
        self._since: float | None = None
        self._what = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nlimb-dist-watchdog", daemon=True)
        self._thread.start()

    def enter(self, what: str) -> None:
        self._what, self._since = what, time.monotonic()

    def leave(self) -> None:
        self._since = None

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            since = self._since
            if since is not None and time.monotonic() - since > self.limit_s:
                print(f"nlimb-train: {self.where}: waited {self.limit_s:.0f} s for the other ranks in "
                      f"{self._what}; one of them died or hangs; stopping", file=sys.stderr, flush=True)
                os._exit(EXIT_PEER_LOST)


# ---- the controller ------------------------------------------------------------------------------
class TrainForward(nn.Module):
    """The training forward of PPO as a module: ``forward`` is ``evaluate_with_dist``, so DDP
    sees (and all-reduces the gradient of) exactly what PPO.update backpropagates."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, obs, actions, packing=None):
        return self.model.evaluate_with_dist(obs, actions, packing)


class DistributedObsNormalizer(ObsNormalizer):
    """ObsNormalizer whose ``update`` merges every rank's batch exactly: (count, mean, M2) per
    key is all-gathered, combined in rank order with Chan's formulas and merged once, so every
    rank holds the statistics of the combined batch. State dict as ObsNormalizer's."""

    def __init__(self, *args, ctx: DistContext, **kwargs):
        super().__init__(*args, **kwargs)
        self.ctx = ctx

    @torch.no_grad()
    def update(self, obs) -> None:
        self.merge_stats(self.gather_stats(self.batch_stats(obs)))

    def gather_stats(self, stats) -> dict[str, Stats]:
        """Per-key statistics of the union of every rank's ``stats``."""
        parts = [self.unpack(flat) for flat in self.ctx.all_gather(self.pack(stats))]
        out = {}
        for k in self.keys:
            acc = parts[0][k]
            for p in parts[1:]:
                acc = chan_merge(acc, p[k])
            out[k] = acc
        return out


class DistributedPPO(PPO):
    """PPO whose update is that of the combined batch of every rank (see the module doc)."""

    def __init__(self, actor_critic: nn.Module, num_envs: int, config: PPOConfig, ctx: DistContext):
        self.ctx = ctx
        normalizer = None
        device = next(actor_critic.parameters()).device
        if config.normalize_obs:
            normalizer = DistributedObsNormalizer(actor_critic.spec, clip=config.obs_clip, ctx=ctx).to(device)
        super().__init__(actor_critic, num_envs, config, normalizer=normalizer)
        ids = [device.index] if device.type == "cuda" else None
        # Broadcasts rank 0's parameters at construction (the ActorCritic has no buffers). Every
        # parameter gets a gradient in evaluate_with_dist: no find_unused_parameters.
        self.ddp = DistributedDataParallel(TrainForward(actor_critic), device_ids=ids, output_device=ids[0] if ids else None)
        self.train_forward = self.ddp

    @torch.no_grad()
    def compute_returns(self, last_obs) -> None:
        """GAE per rank; advantages normalised with the mean and std of every rank's (two
        all-reduces in float64, std with n - 1 as torch.std)."""
        cfg = self.config
        last_value = self.model.value(self.normalize(last_obs, update=False))
        self.storage.compute_returns(last_value, cfg.gamma, cfg.lam, normalize_advantages=False)
        if not cfg.normalize_advantages:
            return
        adv = self.storage.advantages
        a = adv.double()
        s = torch.stack([a.sum(), torch.full((), float(a.numel()), dtype=torch.float64, device=a.device)])
        self.ctx.all_reduce(s)
        mean = s[0] / s[1]
        sq = (a - mean).square().sum()
        self.ctx.all_reduce(sq)
        std = (sq / (s[1] - 1.0).clamp(min=1.0)).sqrt()
        adv.copy_(((a - mean) / (std + 1e-8)).to(adv.dtype))

    def _adapt_learning_rate(self, kl: torch.Tensor) -> None:
        """The KL averaged over ranks drives the schedule: every rank keeps the same lr."""
        kl = kl.detach().clone()
        with self.ctx.waiting("kl all_reduce"):
            self.ctx.all_reduce(kl)
            super()._adapt_learning_rate(kl / self.ctx.world_size)

    def update(self) -> dict[str, float]:
        stats = super().update()
        keys = [k for k in stats if k != "learning_rate"]
        t = torch.tensor([stats[k] for k in keys], dtype=torch.float64, device=self.device)
        with self.ctx.waiting("ppo stats all_reduce"):
            values = (self.ctx.all_reduce(t) / self.ctx.world_size).tolist()
        stats.update(zip(keys, values))
        return stats


# ---- the design distribution ---------------------------------------------------------------------
def gather_derivations(ctx: DistContext, dist_model, records, returns):
    """Every rank's (records, returns), concatenated in rank order, on every rank.

    Only the compact choices travel -- positions, rules, step counts, the recorded log-probs and
    entropies, and the returns, one float64 (N, 5T + 2) tensor per rank -- and the states are
    rebuilt with ``dist_model.replay``; the recorded log-probs replace the replayed ones, so the
    result equals ``DerivationBatch.cat`` of every rank's records. ``records`` may be None
    (a rank with no retired designs). In one process they are returned as they are.
    """
    if ctx.world_size == 1:
        return records, returns
    dev = dist_model.device
    T = 0 if records is None else records.positions.shape[1]
    N = 0 if records is None else len(records)
    with ctx.waiting("all_gather design sizes"):
        sizes = [tuple(s.tolist()) for s in ctx.all_gather(torch.tensor([N, T], dtype=torch.long, device=dev))]
    Tm = max(t for _, t in sizes)
    Nm = max(n for n, _ in sizes)
    block = torch.zeros(Nm, 5 * Tm + 2, dtype=torch.float64, device=dev)
    if N:
        for j, name in enumerate(("positions", "rules", "log_probs", "entropies", "position_entropies")):
            block[:N, j * Tm : j * Tm + T] = getattr(records, name).to(dev, torch.float64)
        block[:N, 5 * Tm] = records.num_steps.to(dev, torch.float64)
        block[:N, 5 * Tm + 1] = returns.to(dev, torch.float64)
    full = torch.cat([b[:n] for b, (n, _) in zip(ctx.all_gather(block), sizes)])
    if full.shape[0] == 0:
        return None, torch.zeros(0, device=dev)
    col = lambda j: full[:, j * Tm : (j + 1) * Tm]  # noqa: E731
    num_steps = full[:, 5 * Tm].long()
    rec = dist_model.replay(col(0).long(), col(1).long(), num_steps)
    Tr = rec.positions.shape[1]
    for j, name in ((2, "log_probs"), (3, "entropies"), (4, "position_entropies")):
        x = col(j)[:, :Tr] if Tr <= Tm else torch.nn.functional.pad(col(j), (0, Tr - Tm))
        setattr(rec, name, x.to(getattr(rec, name).dtype))
    return rec, full[:, 5 * Tm + 1].to(torch.float32)


def broadcast_module_state(ctx: DistContext, module: nn.Module, optimizer: torch.optim.Optimizer | None = None,
                           src: int = 0) -> None:
    """Rank ``src``'s parameters, buffers (and optimizer state tensors) on every rank."""
    ctx.broadcast_(list(module.parameters()) + list(module.buffers()), src)
    if optimizer is not None:
        for p in module.parameters():
            ctx.broadcast_([v for v in optimizer.state.get(p, {}).values() if torch.is_tensor(v)], src)
