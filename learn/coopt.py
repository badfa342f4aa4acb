"""N-LIMB's co-optimisation loop (paper Algorithm 1): one universal controller, one design distribution.

Each iteration rolls out every env for ``ppo.num_steps`` control steps and updates the
controller θ with PPO. Every ``coopt.resample_every`` control steps per env the envs get fresh
designs from the distribution p_φ, written into the envs in place. Once ``coopt.t0`` env steps
have passed, the designs that were just retired feed the distribution's update: each design's
return is the mean return of the episodes it finished, or, for a design still in its first
episode at the retirement (it has not fallen), that episode's return so far; every ``coopt.design_batch``
designs p_φ takes a PPO step toward the better ones. The run stops at the step budget, or
when p_φ has converged (its most likely design is ``coopt.convergence_prob`` probable).

With ``coopt.overlap_resample`` on (auto: when there are host workers), the next designs are
built while the controller trains: the retirement (the designs' returns, p_φ's update when due,
sampling the next designs from the updated p_φ) moves L = ``coopt.overlap_lead`` iterations
earlier, to the iteration after which fewer than L x ``ppo.num_steps`` steps per env remain
before the resample; the host workers build and pack the sampled designs during the next L
iterations' rollouts and updates, and the resample itself, at the same env step as without the
overlap, only sets them in the envs. So designs are sampled from the same p_φ as without the
overlap and each design still runs ``coopt.resample_every`` steps per env, but its return (for
p_φ) counts the episodes it finished in all of them except the last L iterations' (those still
train the controller). It needs ``coopt.resample_every`` of at least L + 1 iterations.

Each design's return comes from the training rollouts themselves (the reference ran extra
evaluation episodes for fresh designs; here the freshly resampled training designs are those
designs, so no env steps are spent twice). All env steps count toward the budget.

Nothing in the rollout loop synchronises with the host: episode statistics accumulate in
device tensors and are read once per iteration.

Under torchrun (``dist_ctx``, learn/distributed.py) each rank runs this loop on its own
``env.num_envs`` envs with its own designs and seeds; the controller, the normaliser, the design
distribution and the counters stay identical on every rank, env steps count over all ranks
(for the budget and T0), and ``coopt.design_batch`` counts the designs of all ranks.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..engine.env import VecEnv
from ..grammar import load_grammar
from ..kernels.reward import EpisodeCounter
from ..workers import default_workers, shared_pool
from .actor_critic import ActorCritic
from .config import ConfigError, TrainConfig
from .design_builder import DesignBuilder
from .design_dist import DerivationBatch, DesignDistribution
from .design_ppo import DesignPPO
from .distributed import (
    SINGLE_PROCESS,
    DistContext,
    SingleProcess,
    broadcast_module_state,
    gather_derivations,
    rank_seed,
    resolve_devices,  # noqa: F401 - the run's devices, also for learn/evaluate.py
)
from .ppo import PPO
from .spaces import ObsSpec

# Iterations between checks of the observation normaliser for non-finite statistics (checked at
# every checkpoint too); the parameters and losses are checked after every update.
NORMALIZER_CHECK_EVERY = 10


@dataclass
class History:
    """What the plots and the summary need, appended as the run goes."""

    design_rewards: list = field(default_factory=list)  # (env_steps, mean, std, count) per resample
    iterations: list = field(default_factory=list)  # (env_steps, mean episode return) per iteration
    entropies: list = field(default_factory=list)  # (env_steps, entropy dict) per design update


def build_controller(cfg: TrainConfig, sizes, num_envs: int, device: torch.device,
                     dist_ctx: DistContext | SingleProcess = SINGLE_PROCESS) -> PPO:
    """The universal controller (actor-critic and its PPO) for envs padded to ``sizes``.

    Everything that loads a run's controller builds it here, so its checkpoint always fits.
    With ``dist_ctx`` a DistContext of several ranks it is a DistributedPPO: the same network
    and state dict, its update that of every rank's combined batch.
    """
    spec = ObsSpec(max_bodies=max(sizes.bodies, 1), max_dofs=max(sizes.dofs, 1))
    m = cfg.model
    model = ActorCritic(
        spec, embed_dim=m.embed_dim, num_heads=m.num_heads, ff_dim=m.ff_dim, num_layers=m.num_layers,
        terrain_hidden=m.terrain_hidden, head_hidden=m.head_hidden, init_std=m.init_std,
    ).to(device)
    if setting_on(cfg.run.tf32, device):
        # Process-wide. It speeds the float32 matmuls: all of them without bf16, few with it
        # (docs/PERFORMANCE.md).
        torch.backends.cuda.matmul.allow_tf32 = True
    model.keep_norms_in_autocast_dtype(cfg.run.bf16_norms != "off")
    for layer in model.encoder.layers:
        layer.envs_per_sequence = None if cuda_opt_in(cfg.run.pack_attention, device) else 1
    if setting_on(cfg.run.compile, device):
        # In place: state_dict keys and checkpoints stay those of the plain model. Static shapes:
        # the rollout's and the update's batch sizes each get their own kernels; dynamic ones
        # made the update slower (docs/PERFORMANCE.md).
        options = {}
        if setting_on(cfg.run.small_matmuls, device):
            # Inductor's pass for memory-bound matmuls: a bmm with two of m, n, k under 32 becomes
            # a fused product-and-sum. On the plain-maths attention (15x64 @ 64x15 per env and
            # head) it made the update slower (docs/PERFORMANCE.md), hence off by default; on
            # CUDA the attention is one fused kernel, which this pass leaves alone.
            options["post_grad_fusion_options"] = {"decompose_mm_pass": {}}
        model.compile(dynamic=False, options=options or None)
    if cuda_opt_in(cfg.run.act_graph, device):
        model.act = graphed(model.act)  # an instance attribute: state_dict and checkpoints unchanged
    ppo = dist_ctx.controller(model, num_envs, cfg.ppo)
    # Packed, the update measured at least as fast as padded on the CPU and on the GPU
    # (docs/PERFORMANCE.md).
    ppo.pack_tokens = cfg.run.pack_tokens != "off"
    return ppo


def cuda_opt_in(setting: str, device: torch.device) -> bool:
    """A GPU-only speed-up switch (run.act_graph, run.pack_attention): "auto" and "on" mean on
    with CUDA and off elsewhere (both were measured faster, docs/PERFORMANCE.md). A training run
    refuses act_graph=on elsewhere (see CoOptimizer); a controller loaded elsewhere, e.g. to
    evaluate, runs plain, and the CPU never packs the attention (its plain maths would only do
    more work on the longer sequences)."""
    return setting != "off" and device.type == "cuda"


def graphed(act):
    """``act`` compiled to replay CUDA graphs (torch.compile mode="reduce-overhead"), one per
    batch shape: the rollout's sequential forwards at a fixed batch cost one launch each. A
    replay overwrites the last one's outputs, so a caller copies what it keeps before the next
    call (PPO.act: storage.add_step copies the step, the returned actions are a new tensor)."""
    compiled = torch.compile(act, mode="reduce-overhead", dynamic=False)

    @functools.wraps(act)
    def replay(*args, **kwargs):
        torch.compiler.cudagraph_mark_step_begin()  # the last replay's outputs are consumed
        return compiled(*args, **kwargs)

    return replay


def overlap_on(cfg: TrainConfig, host_workers: int) -> bool:
    """coopt.overlap_resample: "auto" overlaps where host workers build the designs; never with
    a resample more often than every overlap_lead + 1 iterations (the retirement would come
    before the last resample)."""
    setting = cfg.coopt.overlap_resample
    fits = cfg.coopt.resample_every >= (cfg.coopt.overlap_lead + 1) * cfg.ppo.num_steps
    return fits and (setting == "on" or (setting == "auto" and host_workers > 0))


def setting_on(setting: str, device: torch.device) -> bool:
    """run.compile / bf16 / tf32 / small_matmuls: "auto" pays off on CUDA only (docs/PERFORMANCE.md)."""
    return setting == "on" or (setting == "auto" and device.type == "cuda")


def autocast(cfg: TrainConfig, device: torch.device):
    """bf16 autocast for the controller's forward and backward passes where enabled."""
    enabled = setting_on(cfg.run.bf16, device)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


class CoOptimizer:
    """Holds the env, controller, design distribution and counters of one N-LIMB run."""

    def __init__(self, cfg: TrainConfig, *, frozen_distribution: bool = False, designs=None,
                 dist_ctx: DistContext | SingleProcess = SINGLE_PROCESS):
        """``designs``: the envs' first designs (one per env) instead of samples of p_φ, e.g. the
        baselines' single design; ``records`` is then None until the first resample."""
        self.cfg = cfg
        self.frozen_distribution = frozen_distribution  # the ablation: p_φ stays uniform
        # Several ranks (torchrun) or one process: learn/distributed.py.
        self.ctx = ctx = dist_ctx
        self.rank, self.world_size = ctx.rank, ctx.world_size
        self.wp_device, self.device = ctx.devices(cfg.run.device)
        if cfg.run.act_graph == "on" and self.device.type != "cuda":
            raise ConfigError(f"run.act_graph=on needs a CUDA device (it replays CUDA graphs), not {self.device.type}")
        torch.manual_seed(cfg.run.seed)  # the same on every rank: shared networks start identical
        self.grammar = load_grammar(cfg.grammar)
        self.dist = DesignDistribution(self.grammar).to(self.device)
        workers = cfg.run.host_workers if cfg.run.host_workers >= 0 else default_workers(cfg.env.num_envs)
        host_pool = shared_pool(workers)
        self.builder = DesignBuilder(self.grammar, host_pool=host_pool)  # Design objects of p_φ's samples
        self.generator = torch.Generator(device=self.device).manual_seed(self._rank_seed(cfg.run.seed))
        E = cfg.env.num_envs  # per rank
        if designs is None:
            designs, self.records = self.builder.sample_designs(self.dist, E, self.generator)
        else:
            self.records = None
        env_cfg = cfg.env if self.rank == 0 else replace(cfg.env, seed=self._rank_seed(cfg.env.seed))
        self.env = VecEnv(self.grammar, env_cfg, device=self.wp_device, designs=designs, host_pool=host_pool)
        self.ppo = build_controller(cfg, self.env.sizes, E, self.device, dist_ctx=ctx)
        self.model = self.ppo.model
        broadcast_module_state(ctx, self.dist)  # identical anyway (same seed); now guaranteed
        if self.rank:
            torch.manual_seed(self._rank_seed(cfg.run.seed))  # own action noise and minibatches
        self.design_ppo = DesignPPO(self.dist, cfg.design)
        self.history = History()
        self.env_steps = 0
        self.iteration = 0
        self.steps_since_resample = 0
        self.design_updates = 0
        self.converged = False
        self.buffer: list[tuple[DerivationBatch, torch.Tensor]] = []
        self.overlap = overlap_on(cfg, host_pool.workers)
        # Sampled from p_φ at the retirement, set in the envs at the next resample; and their
        # build, in the background while the envs run (overlap only).
        self.next_records: DerivationBatch | None = None
        self._next_build = None
        self._zero_accumulators()
        self.obs = self.env.reset()

    def _rank_seed(self, seed: int, salt: int = 0) -> int:
        return rank_seed(seed, self.rank, salt)

    @property
    def envs_total(self) -> int:
        """Envs of all ranks (each rank has ``env.num_envs``)."""
        return self.env.num_envs * self.world_size

    # ---- the loop ----------------------------------------------------------------------------
    def _zero_accumulators(self):
        E, dev = self.env.num_envs, self.device
        self.design_return_sum = torch.zeros(E, device=dev)
        self.design_episodes = torch.zeros(E, device=dev)

    @property
    def design_updates_active(self) -> bool:
        return not self.frozen_distribution and self.env_steps >= self.cfg.coopt.t0

    def done(self) -> bool:
        return self.env_steps >= self.cfg.run.steps or self.converged

    def checkpoint_due(self) -> bool:
        """After an iteration: every ``run.checkpoint_every`` iterations, and at the end."""
        return self.iteration % self.cfg.run.checkpoint_every == 0 or self.done()

    def run_iteration(self) -> dict:
        """One rollout, one controller update, and a design resample when one is due."""
        cfg, env, ppo = self.cfg, self.env, self.ppo
        T, E, dev = cfg.ppo.num_steps, env.num_envs, self.device
        t0 = time.perf_counter()
        ep_return = torch.zeros((), device=dev)
        ep_length = torch.zeros((), device=dev)
        ep_count = torch.zeros((), device=dev)
        terms = torch.zeros(len(env.term_names), device=dev)
        ppo.train_mode()
        obs = self.obs
        for _ in range(T):
            with autocast(cfg, dev):
                actions = ppo.act(obs)
            obs, reward, done, timeout, info = env.step(actions)
            ppo.process_env_step(reward, done, timeout)
            finished = done.float()
            returned = info["episode_return"] * finished
            self.design_return_sum += returned
            self.design_episodes += finished
            ep_return += returned.sum()
            ep_length += (info["episode_length"].float() * finished).sum()
            ep_count += finished.sum()
            terms += info["reward_terms"].sum(0)
        self.obs = obs
        t1 = time.perf_counter()
        with autocast(cfg, dev):
            ppo.compute_returns(obs)
            update = ppo.update()
        # The divergence guard: no iteration is counted, logged or checkpointed past a non-finite value.
        ppo.check_finite(update, normalizer=(self.iteration + 1) % NORMALIZER_CHECK_EVERY == 0)
        stats = {f"ppo/{k}": v for k, v in update.items()}
        t2 = time.perf_counter()
        self.iteration += 1
        self.env_steps += T * self.envs_total
        self.steps_since_resample += T

        sums = torch.cat([torch.stack([ep_return, ep_length, ep_count]), terms]).double()
        with self.ctx.waiting("episode stats all_reduce"):  # episodes of every rank
            sums = self.ctx.all_reduce(sums).tolist()
        ep_return, ep_length, ep_count, terms = sums[0], sums[1], sums[2], sums[3:]
        count = float(ep_count)
        metrics = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "episodes": count,
            "episode_return": float(ep_return) / count if count else float("nan"),
            "episode_length": float(ep_length) / count if count else float("nan"),
            **{f"reward/{n}": v / (T * self.envs_total) for n, v in zip(env.term_names, terms)},
            **stats,
        }
        if self.steps_since_resample >= cfg.coopt.resample_every:
            metrics.update(self.resample())
        elif self.retirement_due():
            metrics.update(self.retire_designs())
            if not self.done():  # else a run resumed with a larger budget builds them
                self._next_build = self.builder.host_pool.background(self._build, self.next_records.choices())
        t3 = time.perf_counter()
        counters = env.info["counters"].tolist()
        # A resample's timings exist on every rank at the same iteration: reduced with the others.
        resample_keys = [k for k in ("time/resample_wait_s", "time/resample_build_s") if k in metrics]
        times = [t1 - t0, t2 - t1, t3 - t2, t3 - t0, *(metrics.pop(k) for k in resample_keys)]
        fps = [T * E / (t1 - t0), T * E / (t3 - t0)]
        # The mean derivation entropy [nats] of the designs now in the envs (not p_φ's own: that
        # is design/dist_entropy, estimated from fresh samples at the start and at each update).
        entropy = float(self.records.entropy.mean()) if self.records is not None else float("nan")
        with self.ctx.waiting("iteration stats all_reduce"):  # throughput and env counters summed over ranks
            added = self.ctx.all_reduce(torch.tensor(fps + counters + [entropy], dtype=torch.float64,
                                                     device=dev)).tolist()
            times = self.ctx.all_reduce(torch.tensor(times, dtype=torch.float64, device=dev), "max").tolist()  # slowest
        fps, counters, entropy = added[:2], [int(c) for c in added[2:-1]], added[-1] / self.world_size
        metrics.update(zip(resample_keys, times[4:]))
        if self.iteration == 1 and "design/dist_entropy" not in metrics:
            # p_φ's entropy before any update, so its curve starts at the start. Its own
            # generator: the training samples stay those of a run that does not log it.
            start = self.entropy_estimate(torch.Generator(device=self.device).manual_seed(self.cfg.run.seed))
            self.history.entropies.append((0, start))
            metrics["design/dist_entropy"] = start["derivation"]
        metrics.update({
            "design/env_entropy": entropy,
            "time/rollout_s": times[0], "time/update_s": times[1], "time/resample_s": times[2],
            "time/iteration_s": times[3], "fps/rollout": fps[0], "fps/total": fps[1],
            "env/falls": counters[EpisodeCounter.FALLS], "env/timeouts": counters[EpisodeCounter.TIMEOUTS],
            "env/explosions": counters[EpisodeCounter.EXPLOSIONS],
        })
        if count:
            self.history.iterations.append((self.env_steps, metrics["episode_return"]))
        return metrics

    def retirement_due(self) -> bool:
        """With the overlap, after an iteration: the resample comes within ``coopt.overlap_lead``
        iterations (at the budget's end too, so a run resumed with a larger one goes on as if it
        had it all along)."""
        c = self.cfg.coopt
        lead = c.overlap_lead * self.cfg.ppo.num_steps
        return self.overlap and self.next_records is None and self.steps_since_resample + lead >= c.resample_every

    def resample(self) -> dict:
        """Set fresh designs in the envs in place: those sampled and built since the retirement
        ``coopt.overlap_lead`` iterations before (overlap), else retire the envs' designs (feeding p_φ's update) and
        sample and build fresh ones now. ``time/resample_wait_s``: how long the loop waited for
        the designs' build; ``time/resample_build_s``: how long the build took."""
        out = self.retire_designs() if self.next_records is None else {}
        wait_start = time.perf_counter()
        if self._next_build is None:
            designs, packed, build_s = self._build(self.next_records)
        else:
            designs, packed, build_s = self._next_build.result()
        out["time/resample_wait_s"] = time.perf_counter() - wait_start
        out["time/resample_build_s"] = build_s
        self.env.set_designs(np.arange(self.env.num_envs), designs, packed=packed)
        self.records, self.next_records, self._next_build = self.next_records, None, None
        self.obs = self.env.obs
        self._zero_accumulators()
        self.steps_since_resample = 0
        # How much of the padded layout the new designs fill: what padding costs the controller.
        fill = torch.stack([self.obs["body_mask"].float().mean(), self.obs["dof_mask"].float().mean()])
        out["design/body_slot_fill"], out["design/dof_slot_fill"] = (self.ctx.all_reduce(fill) / self.world_size).tolist()
        return out

    def _build(self, records) -> tuple[list, list, float]:
        """(designs, packed rows, wall time [s]) of ``records`` (or their choices); the workers
        that build the designs also pack them for the env."""
        start = time.perf_counter()
        designs, packed = self.builder.designs_packed(records, self.env.packer)
        return designs, packed, time.perf_counter() - start

    def retire_designs(self) -> dict:
        """The envs' designs' returns so far feed p_φ's update (once due), then the next designs
        are sampled from p_φ into :attr:`next_records`."""
        cfg = self.cfg
        out = {}
        # A design still in its first episode has not fallen since the swap: it is scored by that
        # episode so far. Left out, the designs that walk longest would teach p_φ nothing
        # whenever the window is under an episode's time limit (the overlap's retirement comes L
        # iterations early: 992 of the gpu preset's 1024 steps). So every env's design counts.
        r = torch.where(self.design_episodes > 0, self.design_return_sum / self.design_episodes.clamp(min=1),
                        self.env.info["running_return"])
        r_all = torch.cat(self.ctx.all_gather_padded(r))  # every rank's designs
        if r_all.numel():
            self.history.design_rewards.append(
                (self.env_steps, float(r_all.mean()), float(r_all.std()) if r_all.numel() > 1 else 0.0,
                 int(r_all.numel()))
            )
            out["design/return_mean"] = self.history.design_rewards[-1][1]
            out["design/return_std"] = self.history.design_rewards[-1][2]
        if self.design_updates_active and r_all.numel():
            if self.records is not None:  # designs not drawn from p_φ teach it nothing
                self.buffer.append((self.records, r))
            if self.buffered_designs() >= cfg.coopt.design_batch:
                out.update(self.update_distribution())
        self.next_records = self.dist.sample(self.env.num_envs, self.generator)
        return out

    def _set_fresh_designs(self) -> None:
        """Sample a design for every env and set them in place."""
        self.next_records, self._next_build = self.dist.sample(self.env.num_envs, self.generator), None
        designs, packed, _ = self._build(self.next_records)
        self.env.set_designs(np.arange(self.env.num_envs), designs, packed=packed)
        self.records, self.next_records = self.next_records, None

    def buffered_designs(self) -> int:
        """Retired designs waiting for p_φ's update, on all ranks."""
        n = sum(len(rec) for rec, _ in self.buffer)
        with self.ctx.waiting("buffer count all_reduce"):
            return int(self.ctx.all_reduce(torch.tensor([n], dtype=torch.long, device=self.device)).item())

    def update_distribution(self) -> dict:
        records = returns = None
        if self.buffer:
            records = DerivationBatch.cat([rec for rec, _ in self.buffer], self.dist.pad)
            returns = torch.cat([ret for _, ret in self.buffer])
        self.buffer.clear()
        # Every rank's retired designs, in rank order, on every rank; then the same update.
        records, returns = gather_derivations(self.ctx, self.dist, records, returns)
        stats = {f"design/{k}": v for k, v in self.design_ppo.update(records, returns).items()}
        broadcast_module_state(self.ctx, self.dist, self.design_ppo.optimizer)
        self.design_updates += 1
        entropy = self.entropy_estimate(self.generator)
        _, log_prob = self.builder.most_likely_design(self.dist)
        # Sampled estimates: rank 0's, so every rank stops at the same update.
        top_prob, log_prob = self.rank0_values([self.top_probability(), log_prob])
        self.history.entropies.append((self.env_steps, entropy))
        self.converged = top_prob >= self.cfg.coopt.convergence_prob
        stats.update({f"design/entropy_{k}": v for k, v in entropy.items()})
        stats.update({"design/dist_entropy": entropy["derivation"], "design/updates": self.design_updates,
                      "design/top_probability": top_prob, "design/greedy_log_prob": log_prob})
        return stats

    def entropy_estimate(self, generator: torch.Generator) -> dict:
        """p_φ's entropy estimates [nats] (DesignDistribution.entropy), rank 0's on every rank."""
        entropy = self.dist.entropy(num_samples=min(2048, 4 * self.envs_total), generator=generator)
        return dict(zip(entropy, self.rank0_values(list(entropy.values()))))

    def rank0_values(self, values: list[float]) -> list[float]:
        """Rank 0's ``values`` on every rank (sampled estimates: so every rank decides alike)."""
        v = torch.tensor(values, dtype=torch.float64, device=self.device)
        with self.ctx.waiting("design estimates broadcast"):
            self.ctx.broadcast_([v])
            return v.tolist()

    def top_probability(self) -> float:
        """Estimated probability of the most likely design."""
        top = self.builder.top_designs(self.dist, 1, num_samples=min(2048, 4 * self.envs_total), generator=self.generator)
        return float(top[0][1]) if top else 0.0

    # ---- checkpoints -------------------------------------------------------------------------
    # Shared by every rank (identical there) / each rank's own (its envs, designs and generators).
    SHARED_KEYS = ("ppo", "dist", "design_ppo", "counters", "history")
    RANK_KEYS = ("env", "records", "next_records", "buffer", "design_return_sum", "design_episodes", "generator",
                 "torch_rng", "cuda_rng")

    def shared_state(self) -> dict:
        return {
            "ppo": self.ppo.state_dict(),
            "dist": self.dist.state_dict(),
            "design_ppo": self.design_ppo.state_dict(),
            "counters": {"env_steps": self.env_steps, "iteration": self.iteration, "design_updates": self.design_updates,
                         "steps_since_resample": self.steps_since_resample, "converged": self.converged},
            "history": self.history,
        }

    def rank_state(self) -> dict:
        cuda_rng = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        return {
            "env": self.env.state_dict(),
            "records": None if self.records is None else self.records.checkpoint_state(),
            # Designs retired, the next ones sampled, their build (overlap) in flight: redone on resume.
            "next_records": None if self.next_records is None else self.next_records.checkpoint_state(),
            "buffer": [(rec.checkpoint_state(), ret.cpu()) for rec, ret in self.buffer],
            "design_return_sum": self.design_return_sum.cpu(),
            "design_episodes": self.design_episodes.cpu(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": cuda_rng,
        }

    def state_dict(self) -> dict:
        """This process's whole state (one process: exactly what a checkpoint holds)."""
        return {**self.shared_state(), **self.rank_state()}

    def checkpoint_state(self) -> dict | None:
        """What a checkpoint holds. Under torchrun a collective (every rank calls it) that returns
        the state on rank 0 and None elsewhere: the shared state and rank 0's own at the top
        level, as a one-process checkpoint (so every tool reads it the same), and
        ``rank_states[r]`` the own state of rank r >= 1. Raises DivergenceError rather than
        checkpoint a non-finite controller."""
        self.ppo.check_finite(normalizer=True)
        ranks = self.ctx.gather_objects(self.rank_state())
        if not self.ctx.is_main:
            return None
        return {**self.shared_state(), **ranks[0], "world_size": self.world_size, "rank_states": [None, *ranks[1:]]}

    @classmethod
    def split_checkpoint(cls, state: dict, world_size: int) -> tuple[dict, list]:
        """(shared state, one (own state or None, extra buffers) per rank of a run of
        ``world_size`` ranks) from a checkpoint written by any number of ranks. Rank r gets
        the saved rank r's own state if there was one; the retired designs (and returns) of
        saved ranks beyond ``world_size`` go to rank 0, so p_φ's next update still sees them."""
        shared = {k: state[k] for k in cls.SHARED_KEYS}
        saved = [{k: state.get(k) for k in cls.RANK_KEYS}, *(state.get("rank_states") or [None])[1:]]
        parts = [(saved[r] if r < len(saved) else None, []) for r in range(world_size)]
        parts[0] = (parts[0][0], [b for rs in saved[world_size:] if rs for b in rs["buffer"]])
        return shared, parts

    def load_state_dict(self, state: dict) -> None:
        """Restore a checkpoint in one process (written by any number of ranks: see
        :meth:`split_checkpoint`)."""
        shared, parts = self.split_checkpoint(state, 1)
        self.load_shared_state(shared)
        self.load_rank_state(*parts[0])

    def load_shared_state(self, state: dict) -> None:
        self.ppo.load_state_dict(state["ppo"])
        self.dist.load_state_dict(state["dist"])
        self.design_ppo.load_state_dict(state["design_ppo"])
        c = state["counters"]
        self.env_steps, self.iteration, self.design_updates = c["env_steps"], c["iteration"], c["design_updates"]
        self.steps_since_resample, self.converged = c["steps_since_resample"], c["converged"]
        self.history = state["history"]

    def _restore_records(self, saved) -> DerivationBatch:
        if isinstance(saved, DerivationBatch):  # checkpoints before the compact form
            return saved.to(self.device)
        return self.dist.restore(saved)

    def load_rank_state(self, state: dict | None, extra_buffers=()) -> bool:
        """Restore this rank's own state if ``state`` has envs of this layout (as many envs);
        else keep what can be kept (its retired designs) and start fresh envs with designs
        sampled from the restored p_φ and generators seeded from (seed, rank, iteration).
        Call after :meth:`load_shared_state`. Returns whether the envs were restored."""
        dev = self.device
        buffers = [*(state["buffer"] if state else []), *extra_buffers]
        self.buffer = [(self._restore_records(rec), ret.to(dev)) for rec, ret in buffers]
        restored = state is not None and len(VecEnv.state_design_ids(state["env"])) == self.env.num_envs
        if restored:
            self.env.load_state_dict(state["env"])
            self.records = None if state["records"] is None else self._restore_records(state["records"])
            saved_next = state.get("next_records")  # absent from checkpoints before the overlap
            self.next_records = None if saved_next is None else self._restore_records(saved_next)
            if self.next_records is not None:
                self._next_build = self.builder.host_pool.background(self._build, self.next_records.choices())
            self.design_return_sum = state["design_return_sum"].to(dev)
            self.design_episodes = state["design_episodes"].to(dev)
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            if state.get("cuda_rng") is not None and dev.type == "cuda":
                torch.cuda.set_rng_state(state["cuda_rng"], dev)
        else:
            seed = self._rank_seed(self.cfg.run.seed, salt=self.iteration + 1)
            self.generator.manual_seed(seed)
            torch.manual_seed(seed)
            self._set_fresh_designs()
            self._zero_accumulators()
        self.obs = self.env.obs
        return restored
