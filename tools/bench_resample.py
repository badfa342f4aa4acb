"""Benchmark of a design resample's parts, without the engine's kernels.

A resample of ``nlimb-train`` samples a derivation for every env from p_φ (on the device),
builds each new design and packs it into the engine's padded rows (on the host, in
``run.host_workers`` processes), and, once the design distribution learns, first updates p_φ and
estimates its entropy and top design. This times each part at ``--envs`` envs:

- ``sample``: ``DesignDistribution.sample``, between two device synchronisations;
- ``two_pass``: the designs built by one pool pass and the distinct ones packed by another (the
  main process pickles every morphology back out to a worker), as before commit cebd55e;
- ``fused``: ``designs_packed``, as ``nlimb-train`` does it: each worker packs the designs it
  built, and returns stacked rows. Its rows are checked against the two-pass rows;
- ``overlapped``: the fused pass on the pool's background thread (as ``coopt.overlap_resample``
  builds the next designs) while this thread runs a stand-in for an iteration's training (small
  matmuls, about as long as the fused pass alone): ``work_s`` that work's wall time beside the
  build (``alone_s`` without it: the difference is what the build's main-process share costs
  the loop) and ``wait_s`` the wait for the build after it;
- ``design_update`` and ``estimates``: ``DesignPPO.update`` on ``--design-batch`` designs with
  random returns, then ``entropy`` and ``top_designs`` as ``CoOptimizer.update_distribution``,
  each on a fresh p_φ and fresh samples (``top_designs`` builds the designs it ranks).

Host parts report wall time and the main process's CPU time (its threads included: the
pool's result thread unpickles there). Medians of ``--repeats``, each on freshly sampled designs.

    python tools/bench_resample.py --device cuda --workers 8 15      # the gpu preset's size
    python tools/bench_resample.py --device cpu --envs 512 --workers 0 1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from nlimb.engine.model import DesignPacker, PackedRows, PaddedSizes
from nlimb.engine.simulator import SimConfig
from nlimb.files import write_atomic
from nlimb.grammar import load_grammar
from nlimb.learn.design_builder import DesignBuilder
from nlimb.learn.design_dist import DesignDistribution
from nlimb.learn.design_ppo import DesignPPO, DesignPPOConfig
from nlimb.workers import HostPool


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--grammar", default="hexapod")
    p.add_argument("--envs", type=int, default=8192, help="designs per resample (the gpu preset's envs)")
    p.add_argument("--design-batch", type=int, default=4096, help="designs per p_φ update (coopt.design_batch)")
    p.add_argument("--workers", type=int, nargs="+", default=[0, max(0, min(8, (os.cpu_count() or 1) - 1))],
                   help="host worker processes to compare (0: the main process alone)")
    p.add_argument("--estimate-samples", type=int, default=None,
                   help="samples for the entropy and top-design estimates (default: as nlimb-train, min(2048, 4 x envs))")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None, help="JSON file for the numbers")
    return p.parse_args(argv)


def timed(fn, sync):
    """(result, wall s, main-process CPU s) of fn()."""
    sync()
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    sync()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def stand_in_work(steps: int, dev: torch.device) -> float:
    """Wall time [s] of ``steps`` small matmuls on ``dev``, each read back: the host-bound kind
    of work a rollout step is."""
    x = torch.randn(64, 64, device=dev)
    start = time.perf_counter()
    for _ in range(steps):
        x = torch.tanh(x @ x)
    float(x[0, 0])
    return time.perf_counter() - start


def main(argv=None) -> int:
    args = parse_args(argv)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    grammar = load_grammar(args.grammar)
    spacing = SimConfig().sphere_spacing
    packer = DesignPacker(PaddedSizes.for_grammar(grammar, spacing), spacing)
    seeds = iter(range(1, 1_000_000))

    def fresh_dist(pool: HostPool) -> tuple[DesignDistribution, DesignBuilder]:
        torch.manual_seed(0)  # the same p_φ every time; empty design caches
        dist = DesignDistribution(grammar).to(dev)
        return dist, DesignBuilder(grammar, host_pool=pool)

    def sample(dist):
        return dist.sample(args.envs, torch.Generator(device=dev).manual_seed(next(seeds)))

    result = {"workers": {}}
    for workers in args.workers:
        with HostPool(workers) as pool:
            warm, warm_builder = fresh_dist(pool)
            warm_builder.designs_packed(sample(warm), packer)  # starts the workers; compiles nothing
            runs = {"sample": [], "two_pass": [], "fused": []}
            overlapped = {"work_s": [], "alone_s": [], "wait_s": []}
            for _ in range(args.repeats):
                dist, builder = fresh_dist(pool)
                records, wall, cpu = timed(lambda: sample(dist), sync)
                runs["sample"].append((wall, cpu))

                def two_pass():
                    designs = builder.designs(records)
                    distinct = list({d.id: d for d in designs}.values())  # as the design table packs
                    return designs, PackedRows.concat(pool.map_batches(packer, distinct))

                def fused_pass():
                    designs, parts = builder.designs_packed(records, packer)
                    return designs, PackedRows.concat(parts)  # as set_designs joins them

                (designs, rows), wall, cpu = timed(two_pass, sync)
                runs["two_pass"].append((wall, cpu))
                dist, builder = fresh_dist(pool)  # build again from scratch, the other way
                (fused_designs, fused), wall, cpu = timed(fused_pass, sync)
                runs["fused"].append((wall, cpu))
                # The fused pass packs each new design once; the two-pass one every env's.
                row_of = {i: r for r, i in enumerate(rows.ids)}
                if [d.id for d in fused_designs] != [d.id for d in designs] or set(fused.ids) != set(row_of):
                    raise SystemExit("bench_resample: the fused pass built other designs than the two-pass one")
                same = rows.take([row_of[i] for i in fused.ids])
                for name, arr in same.arrays.items():
                    if not np.array_equal(arr, fused.arrays[name]):
                        raise SystemExit(f"bench_resample: fused rows differ from two-pass rows in {name}")
                # As long as the fused pass, by a rate measured on 200 steps.
                steps = max(1, int(200 * runs["fused"][-1][0] / stand_in_work(200, dev)))
                overlapped["alone_s"].append(stand_in_work(steps, dev))
                dist, builder = fresh_dist(pool)
                build = pool.background(fused_pass)
                overlapped["work_s"].append(stand_in_work(steps, dev))
                wait = time.perf_counter()
                build.result()
                overlapped["wait_s"].append(time.perf_counter() - wait)
            result["workers"][str(workers)] = {
                part: {"wall_s": statistics.median(w for w, _ in t), "cpu_s": statistics.median(c for _, c in t)}
                for part, t in runs.items()
            }
            r = result["workers"][str(workers)]
            r["overlapped"] = {k: statistics.median(v) for k, v in overlapped.items()}
            o = r["overlapped"]
            print(f"{workers:2d} workers, {args.envs} designs: sample {r['sample']['wall_s']:.3f} s; "
                  f"build then pack {r['two_pass']['wall_s']:.3f} s (main CPU {r['two_pass']['cpu_s']:.3f}); "
                  f"fused {r['fused']['wall_s']:.3f} s (main CPU {r['fused']['cpu_s']:.3f}); overlapped: "
                  f"{o['alone_s']:.3f} s of work took {o['work_s']:.3f} s, then waited {o['wait_s']:.3f} s", flush=True)

    n = min(args.design_batch, args.envs)
    num = args.estimate_samples or min(2048, 4 * args.envs)
    updates, estimates = [], []
    with HostPool(max(args.workers)) as pool:
        for repeat in range(args.repeats + 1):  # the first warms up
            # Fresh caches and samples each time: top_designs builds the designs it ranks.
            dist, builder = fresh_dist(pool)
            design_ppo = DesignPPO(dist, DesignPPOConfig())
            records = dist.sample(n, torch.Generator(device=dev).manual_seed(next(seeds)))
            returns = torch.randn(n, device=dev, generator=torch.Generator(device=dev).manual_seed(repeat))
            update_s = timed(lambda: design_ppo.update(records, returns), sync)[1]
            estimate_s = timed(lambda: (dist.entropy(num_samples=num, generator=torch.Generator(device=dev).manual_seed(next(seeds))),
                                        builder.top_designs(dist, 1, num_samples=num,
                                                            generator=torch.Generator(device=dev).manual_seed(next(seeds)))),
                               sync)[1]
            if repeat:
                updates.append(update_s)
                estimates.append(estimate_s)
    result.update({"design_update_s": statistics.median(updates), "estimates_s": statistics.median(estimates)})
    print(f"p_φ update on {n} designs {result['design_update_s']:.3f} s; entropy and top design from {num} "
          f"samples each {result['estimates_s']:.3f} s", flush=True)

    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu"
    result = {"card": card, "host_cpus": os.cpu_count(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join(sys.argv), "torch": torch.__version__, "settings": vars(args), **result}
    if args.out:
        write_atomic(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
