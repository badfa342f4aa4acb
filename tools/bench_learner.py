"""Benchmark of the controller's side of one training iteration, without the engine.

One iteration is what ``nlimb-train`` asks of the learner: ``--steps`` calls of ``PPO.act`` on
``--envs`` envs (with ``process_env_step``), then ``compute_returns`` and ``PPO.update``. The
observations are synthetic designs padded to ``--bodies``/``--geoms``/``--dofs`` slots (the
hexapod grammar's maxima by default), so only torch is needed. The first iteration (compiles)
is reported on its own; then the median of ``--repeats`` iterations, each between two device
synchronisations.

    python tools/bench_learner.py --device cuda                    # the gpu preset's shapes
    python tools/bench_learner.py --device cuda --tf32 off --small-matmuls on   # compare settings
    python tools/bench_learner.py --device cpu --envs 64 --minibatch 256 --compile off

The controller is built by ``build_controller``, as ``nlimb-train`` builds it; ``--compile``,
``--bf16``, ``--tf32`` and ``--small-matmuls`` are the ``run.*`` settings of the same names.

Next to the times it reports the achieved TFLOP/s of the rollout and of the update, from a
FLOP count of the model (``count_flops``: torch's FlopCounterMode over one eager iteration of
the same network on a few envs; FLOPs are linear in the samples, so the count per env step
holds at any env count).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace

import torch
from torch.utils.flop_counter import FlopCounterMode

from nlimb.files import write_atomic
from nlimb.learn import PPOConfig
from nlimb.learn.config import SWITCHES, RunConfig, TrainConfig
from nlimb.learn.coopt import autocast, build_controller, setting_on
from nlimb.learn.synthetic import random_obs, random_structure
from nlimb.provenance import code_digest, git_commit

# Kernel names to the kind of work they do, first match wins: what bounds the update is read
# from these totals (matmuls against memory-bound elementwise and normalisation kernels).
KERNEL_KINDS = (
    ("attention", ("fmha", "attention", "flash")),
    ("matmul", ("triton_tem_",)),  # Inductor's matmul templates, before its other kernels
    ("fused", ("triton_",)),  # Inductor's elementwise, reduction and norm kernels
    ("matmul", ("gemm", "nvjet", "cutlass", "xmma", "cublas", "sm90_", "sm80_")),
    ("optimizer", ("multi_tensor", "adam", "foreach")),
    ("copy", ("memcpy", "memset", "copy_kernel", "catarraybatched")),
)


def kernel_kind(name: str) -> str:
    """The kind of a GPU kernel, from its name (:data:`KERNEL_KINDS`; else "other")."""
    lower = name.lower()
    for kind, needles in KERNEL_KINDS:
        if any(n in lower for n in needles):
            return kind
    return "other"


def kernel_categories_ms(kernels) -> dict[str, float]:
    """(name, self time [ms]) pairs of GPU kernels -> total ms per kind, largest first, and "total"."""
    totals: dict[str, float] = {}
    for name, ms in kernels:
        kind = kernel_kind(name)
        totals[kind] = totals.get(kind, 0.0) + ms
    out = dict(sorted(((k, round(v, 3)) for k, v in totals.items()), key=lambda kv: -kv[1]))
    out["total"] = round(sum(totals.values()), 3)
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--envs", type=int, default=8192)
    p.add_argument("--steps", type=int, default=32, help="rollout length (act calls) per iteration")
    p.add_argument("--minibatch", type=int, default=32768)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--bodies", type=int, default=15)
    p.add_argument("--geoms", type=int, default=18)
    p.add_argument("--dofs", type=int, default=30)
    # Bodies uniform in [min, max]: with 5..15, 67% of the body slots and about 45% of the dof
    # slots are real, near the hexapod grammar's initial distribution (67% and 49%).
    p.add_argument("--min-bodies", type=int, default=5)
    defaults = RunConfig()
    for name in SWITCHES:
        p.add_argument("--" + name.replace("_", "-"), choices=("auto", "on", "off"), default=getattr(defaults, name),
                       help=f"run.{name} (default: {getattr(defaults, name)}, as nlimb-train)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--flop-envs", type=int, default=64, help="envs of the eager iteration that counts FLOPs")
    p.add_argument("--profile", default=None, help="write a torch.profiler table of one more iteration here")
    p.add_argument("--out", default=None, help="JSON file for the numbers")
    return p.parse_args(argv)


def flop_count_config(cfg: TrainConfig, steps: int) -> TrainConfig:
    """``cfg``'s network and PPO in eager mode, padded, for :func:`count_flops`."""
    counted = TrainConfig(model=cfg.model, ppo=cfg.ppo)
    # Nothing compiled: a frame that torch.compile meets under FlopCounterMode (a dispatch mode)
    # is marked to be skipped for good, so the timed controller would then run eager.
    counted.run.compile = counted.run.act_graph = "off"
    # The padded model's FLOPs, whatever the packing: TFLOP/s then compare like with like.
    counted.run.pack_attention = counted.run.pack_tokens = "off"
    counted.ppo = PPOConfig(**{**vars(cfg.ppo), "num_steps": steps, "num_minibatches": 1, "minibatch_size": 1})
    return counted


def count_flops(cfg: TrainConfig, structure_args: argparse.Namespace, num_envs: int, steps: int,
                dev: torch.device) -> tuple[float, float]:
    """(rollout, update) FLOPs per env step of the controller of ``cfg``: one eager iteration
    (``steps`` act calls on ``num_envs`` envs, then the returns and the PPO update) under
    FlopCounterMode, which counts the matmuls and attention of forward and backward passes."""
    counted = flop_count_config(cfg, steps)
    g = torch.Generator().manual_seed(1)
    a = structure_args
    structure = random_structure(num_envs, a.bodies, a.geoms, a.dofs, min(a.min_bodies, a.bodies), generator=g)
    obs = {k: v.to(dev) for k, v in random_obs(structure, generator=g).items()}
    ppo = build_controller(counted, SimpleNamespace(bodies=a.bodies, dofs=a.dofs), num_envs, dev)
    zeros = torch.zeros(num_envs, device=dev)
    with FlopCounterMode(display=False) as rollout:
        for _ in range(steps):
            ppo.act(obs)
            ppo.process_env_step(zeros, zeros.bool())
    with FlopCounterMode(display=False) as update:  # as timed: the returns' value pass, then the update
        ppo.compute_returns(obs)
        ppo.update()
    samples = num_envs * steps
    return rollout.get_total_flops() / samples, update.get_total_flops() / samples


def main(argv=None) -> int:
    args = parse_args(argv)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    E, T = args.envs, args.steps
    g = torch.Generator().manual_seed(0)
    structure = random_structure(E, args.bodies, args.geoms, args.dofs, min(args.min_bodies, args.bodies), generator=g)
    # A few distinct observations, so the normaliser and the rollout see changing inputs.
    bank = [{k: v.to(dev) for k, v in random_obs(structure, generator=g).items()} for _ in range(4)]

    cfg = TrainConfig()
    for name in SWITCHES:
        setattr(cfg.run, name, getattr(args, name))
    cfg.ppo = PPOConfig(num_steps=T, minibatch_size=args.minibatch, num_epochs=args.epochs)
    torch.manual_seed(0)
    if args.act_graph == "on" and dev.type != "cuda":
        raise SystemExit("bench_learner: --act-graph on needs a CUDA device (it replays CUDA graphs)")
    ppo = build_controller(cfg, SimpleNamespace(bodies=args.bodies, dofs=args.dofs), E, dev)
    bf16 = setting_on(cfg.run.bf16, dev)

    def iteration() -> tuple[float, float]:
        sync()
        t0 = time.perf_counter()
        for t in range(T):
            with autocast(cfg, dev):
                ppo.act(bank[t % len(bank)])
            done = torch.rand(E, device=dev) < 1e-3
            ppo.process_env_step(torch.randn(E, device=dev), done, done & (torch.rand(E, device=dev) < 0.5))
        sync()
        t1 = time.perf_counter()
        with autocast(cfg, dev):
            ppo.compute_returns(bank[0])
            ppo.update()
        sync()
        return t1 - t0, time.perf_counter() - t1

    rollout_flops, update_flops = count_flops(cfg, args, min(args.flop_envs, E), T, dev)
    first = sum(iteration())
    times = [iteration() for _ in range(args.repeats)]
    rollout = statistics.median(t[0] for t in times)
    update = statistics.median(t[1] for t in times)
    minibatches = ppo.config.minibatches_for(T * E) * args.epochs
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu"
    result = {
        "card": card, "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv), "git_commit": git_commit(), "code": code_digest(),
        "torch": torch.__version__, "settings": vars(args), "bf16": bf16,
        "first_iteration_s": first, "rollout_act_s": rollout, "update_s": update,
        "update_minibatch_ms": update / minibatches * 1e3,
        "learner_env_steps_per_s": T * E / (rollout + update),
        "rollout_mflop_per_env_step": rollout_flops / 1e6, "update_mflop_per_env_step": update_flops / 1e6,
        "rollout_tflops": rollout_flops * T * E / rollout / 1e12, "update_tflops": update_flops * T * E / update / 1e12,
        # Packed (the default; not with --pack-tokens off) the device does fewer: these rates
        # are the padded model's work per second.
        "flops_counted_for": "the padded model",
    }
    switches = ", ".join(f"{name} {getattr(args, name)}" for name in SWITCHES)
    print(f"{card}, torch {torch.__version__}, {switches} (bf16 {bf16}): "
          f"{T} x act at {E} envs {rollout * 1e3:.0f} ms, update {update * 1e3:.0f} ms "
          f"({minibatches} minibatches, {result['update_minibatch_ms']:.1f} ms each), first iteration {first:.1f} s, "
          f"learner alone {result['learner_env_steps_per_s']:,.0f} env-steps/s")
    print(f"FLOPs per env step (the padded model's): rollout {rollout_flops / 1e6:.1f} M, update {update_flops / 1e6:.1f} M "
          f"({args.epochs} epochs); achieved: rollout {result['rollout_tflops']:.1f} TFLOP/s, "
          f"update {result['update_tflops']:.1f} TFLOP/s")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=activities) as prof:
            iteration()
        key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
        averages = prof.key_averages()
        table = averages.table(sort_by=key, row_limit=40, max_name_column_width=90)
        if dev.type == "cuda":
            categories = kernel_categories_ms(
                (e.key, e.self_device_time_total / 1e3) for e in averages if e.device_type == torch.autograd.DeviceType.CUDA)
            result["profile_kernel_ms"] = categories
            table += "\n\nGPU kernel time of the profiled iteration by kind [ms]:\n" + "\n".join(
                f"  {kind:<12} {ms:9.1f}" for kind, ms in categories.items()) + "\n"
            print("profile, GPU kernel time by kind [ms]: " + ", ".join(f"{k} {v:.1f}" for k, v in categories.items()))
        write_atomic(Path(args.profile), table)
    if args.out:
        write_atomic(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
