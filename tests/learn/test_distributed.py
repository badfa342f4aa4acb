"""torch.distributed on the CPU (gloo, 2 processes): what must match, and a job that loses a rank.

- one PPO update of 2 ranks on a controlled rollout (the same obs, action noise and rewards,
  split by env) equals that of one process on the union: normaliser statistics to 1e-12 relative
  (float64, Chan merges vs one pass), gradients and parameters to float32 reduction order
  (rtol 1e-4 / atol 1e-6), the adaptive learning rate exactly; and the ranks agree bit for bit;
- a design update from every rank's derivations (gathered, replayed) equals the one-process
  update on ``DerivationBatch.cat`` to 1e-6, bit-identical across ranks;
- the co-optimisation loop keeps controller, normaliser and p_φ bit-identical across ranks;
- nlimb-train under torchrun: bad input; a resume on the same 2 ranks logs what the run that never
  stopped logged; resumes with 1 rank and back to 2 (fresh envs on rank 1); torchrun restarts;
- a rank killed (or stopped) makes the other exit 3 with one line, within the timeout.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from learn_runs import TINY

E, T = 4, 4  # envs per rank and rollout steps of the controlled update


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dist_env(rank: int, world: int, port: int) -> dict:
    return {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": str(world), "RANK": str(rank),
            "LOCAL_RANK": str(rank), "OMP_NUM_THREADS": "1"}


def spawn(fn, *args, world: int = 2):
    """Run fn(ctx, *args) on ``world`` gloo ranks; raises if any rank fails."""
    mp.spawn(_entry, args=(world, free_port(), fn, args), nprocs=world, join=True)


def _entry(rank, world, port, fn, args):
    os.environ.update(dist_env(rank, world, port))
    torch.set_num_threads(1)
    from nlimb.learn.distributed import init_from_env

    ctx = init_from_env(timeout_s=60)
    try:
        fn(ctx, *args)
    finally:
        ctx.close()


# ---- one controller update ---------------------------------------------------------------------
def _ppo_config():
    from nlimb.learn.ppo import PPOConfig

    # adaptive_update: the lr adapts from the last epoch's KL, which is clearly positive (the first
    # minibatch's is 0 up to rounding, and "0 or 1e-12" would pick different branches).
    return PPOConfig(num_steps=T, num_epochs=2, num_minibatches=1, schedule="adaptive_update", desired_kl=1e-4)


def _make_ppo(num_envs, ctx=None):
    from nlimb.learn.actor_critic import ActorCritic
    from nlimb.learn.distributed import DistributedPPO
    from nlimb.learn.ppo import PPO
    from nlimb.learn.spaces import ObsSpec

    torch.manual_seed(0)
    model = ActorCritic(ObsSpec(max_bodies=6, max_dofs=8), embed_dim=8, mlp_hidden=16, ff_dim=32, terrain_hidden=16,
                        head_hidden=16)
    return PPO(model, num_envs, _ppo_config()) if ctx is None else DistributedPPO(model, num_envs, _ppo_config(), ctx)


def _rollout_data(num_envs):
    """T steps of 2E envs: obs, action noise, rewards, dones (a fixed seed: every process the same)."""
    from nlimb.learn.spaces import ObsSpec
    from nlimb.learn.synthetic import random_obs, random_structure

    g = torch.Generator().manual_seed(1)
    spec = ObsSpec(max_bodies=6, max_dofs=8)
    obs = [random_obs(random_structure(num_envs, 6, 8, 8, generator=g), spec, generator=g) for _ in range(T + 1)]
    return {"obs": obs, "noise": torch.randn(T, num_envs, 8, generator=g), "rewards": torch.randn(T, num_envs, generator=g),
            "dones": torch.rand(T, num_envs, generator=g) < 0.3}


def _controlled_update(ppo, data, envs: slice):
    """PPO.act's steps with the action noise given (so every split sees the same rollout)."""
    from nlimb.learn.actor_critic import masked_gaussian_log_prob

    pick = lambda x: x[envs]  # noqa: E731
    for t in range(T):
        obs = {k: pick(v) for k, v in data["obs"][t].items()}
        with torch.no_grad():
            obs_n = ppo.normalize(obs, update=True)
            ppo.storage.add_obs(obs_n)
            mean, value = ppo.model(obs_n)
            std = ppo.model.action_std(mean)
            mask = obs["dof_mask"]
            actions = torch.where(mask, mean + std * pick(data["noise"][t]), 0.0)
            log_prob = masked_gaussian_log_prob(actions, mean, std, mask)
        ppo._pending = {"actions": actions, "log_prob": log_prob, "value": value, "mean": mean, "std": std}
        ppo.process_env_step(pick(data["rewards"][t]), pick(data["dones"][t]))
    ppo.compute_returns({k: pick(v) for k, v in data["obs"][T].items()})
    stats = ppo.update()
    return {
        "params": {k: v.detach().clone() for k, v in ppo.model.named_parameters()},
        "grads": {k: v.grad.detach().clone() for k, v in ppo.model.named_parameters()},
        "normalizer": {k: torch.stack([s[0].expand(s[1].shape), s[1], s[2]]) for k, s in ppo.normalizer.stats().items()},
        "learning_rate": ppo.learning_rate,
        "stats": stats,
    }


def _update_worker(ctx, out_dir):
    ppo = _make_ppo(E, ctx)
    result = _controlled_update(ppo, _rollout_data(2 * E), slice(ctx.rank * E, (ctx.rank + 1) * E))
    torch.save(result, Path(out_dir) / f"rank{ctx.rank}.pt")


@pytest.mark.slow
def test_update_matches_one_process_on_the_union(tmp_path):
    spawn(_update_worker, str(tmp_path))
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    single = _controlled_update(_make_ppo(2 * E), _rollout_data(2 * E), slice(None))
    for key in ("params", "grads", "normalizer"):
        for name in single[key]:
            assert torch.equal(ranks[0][key][name], ranks[1][key][name]), (key, name)  # bit-identical ranks
    assert ranks[0]["learning_rate"] == ranks[1]["learning_rate"] == single["learning_rate"]
    assert single["learning_rate"] != _ppo_config().learning_rate  # the schedule did adapt
    for name, s in single["normalizer"].items():
        torch.testing.assert_close(ranks[0]["normalizer"][name], s, rtol=1e-12, atol=1e-9)
    for name, g in single["grads"].items():
        torch.testing.assert_close(ranks[0]["grads"][name], g, rtol=1e-4, atol=1e-6)
    for name, p in single["params"].items():
        torch.testing.assert_close(ranks[0]["params"][name], p, rtol=1e-4, atol=1e-6)
    for k in ("policy_loss", "value_loss", "kl", "grad_norm"):
        assert ranks[0]["stats"][k] == pytest.approx(single["stats"][k], rel=1e-4, abs=1e-7), k


# ---- one design update ---------------------------------------------------------------------------
def _design_setup():
    from nlimb.grammar import load_grammar
    from nlimb.learn.design_dist import DesignDistribution
    from nlimb.learn.design_ppo import DesignPPO, DesignPPOConfig

    torch.manual_seed(0)
    dist = DesignDistribution(load_grammar("hexapod"))
    return dist, DesignPPO(dist, DesignPPOConfig(num_epochs=2, num_minibatches=2))


def _rank_records(dist, rank):
    records = dist.sample(5 + 3 * rank, torch.Generator().manual_seed(10 + rank))  # other counts and lengths
    returns = torch.randn(len(records), generator=torch.Generator().manual_seed(20 + rank))
    return records, returns


def _design_worker(ctx, out_dir):
    from nlimb.learn.distributed import gather_derivations

    dist, design_ppo = _design_setup()
    records, returns = gather_derivations(ctx, dist, *_rank_records(dist, ctx.rank))
    design_ppo.update(records, returns)  # no broadcast afterwards: identical by construction
    torch.save({"params": dist.state_dict(), "returns": returns}, Path(out_dir) / f"rank{ctx.rank}.pt")


@pytest.mark.slow
def test_design_update_uses_every_rank(tmp_path):
    from nlimb.learn.design_dist import DerivationBatch

    spawn(_design_worker, str(tmp_path))
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2)]
    dist, design_ppo = _design_setup()
    parts = [_rank_records(dist, r) for r in range(2)]
    design_ppo.update(DerivationBatch.cat([p[0] for p in parts], dist.pad), torch.cat([p[1] for p in parts]))
    assert torch.equal(ranks[0]["returns"], torch.cat([p[1] for p in parts]))
    for name, v in dist.state_dict().items():
        if torch.is_tensor(v) and v.is_floating_point():
            assert torch.equal(ranks[0]["params"][name], ranks[1]["params"][name]), name
            torch.testing.assert_close(ranks[0]["params"][name], v, rtol=1e-6, atol=1e-6)


# ---- the co-optimisation loop ----------------------------------------------------------------------
def _coopt_config(grammar):
    from nlimb.learn.config import build_config

    return build_config(overrides={
        "grammar": grammar, "run": {"device": "cpu", "steps": 10_000, "seed": 5},
        "env": {"num_envs": 2, "max_episode_steps": 6, "terrain_count": 1},
        "model": {"embed_dim": 8, "ff_dim": 32, "terrain_hidden": 16, "head_hidden": 16},
        "ppo": {"num_steps": 8, "num_minibatches": 2}, "coopt": {"t0": 32, "resample_every": 8, "design_batch": 4},
    })


def _fingerprint(coopt) -> torch.Tensor:
    """Every shared number, flattened: controller, its optimizer, normaliser, p_φ and its optimizer."""
    parts = [p.detach().double().flatten() for p in coopt.model.parameters()]
    parts += [b.double().flatten() for b in coopt.ppo.normalizer.buffers()]
    parts += [p.detach().double().flatten() for p in coopt.dist.parameters()]
    for opt in (coopt.ppo.optimizer, coopt.design_ppo.optimizer):
        for st in opt.state.values():
            parts += [v.double().flatten() for v in st.values() if torch.is_tensor(v)]
    parts.append(torch.tensor([coopt.ppo.learning_rate, coopt.env_steps, coopt.design_updates], dtype=torch.float64))
    return torch.cat(parts)


def _coopt_worker(ctx, grammar, out_dir):
    from nlimb.learn.coopt import CoOptimizer

    coopt = CoOptimizer(_coopt_config(grammar), dist_ctx=ctx)
    metrics = [coopt.run_iteration() for _ in range(4)]
    torch.save({"fingerprint": _fingerprint(coopt), "designs": [d.id for d in coopt.env.designs],
                "env_steps": coopt.env_steps, "design_updates": coopt.design_updates, "metrics": metrics,
                "counters": coopt.env.info["counters"].tolist()}, Path(out_dir) / f"rank{ctx.rank}.pt")


@pytest.mark.slow
def test_coopt_ranks_stay_identical(tmp_path, small_grammar):
    spawn(_coopt_worker, str(small_grammar), str(tmp_path))
    a, b = (torch.load(tmp_path / f"rank{r}.pt") for r in range(2))
    assert a["design_updates"] >= 2 and a["env_steps"] == 4 * 8 * 2 * 2  # steps of both ranks
    assert torch.equal(a["fingerprint"], b["fingerprint"])
    assert a["designs"] != b["designs"]  # each rank samples its own
    # Every metric is reduced over ranks (sums, means, the slowest rank's times): rank 0 logs all.
    assert a["metrics"] == b["metrics"]
    assert a["metrics"][-1]["env/falls"] == a["counters"][1] + b["counters"][1]
    assert a["metrics"][-1]["design/updates"] == a["design_updates"]


# ---- nlimb-train under torchrun -----------------------------------------------------------------
def _args(grammar, out, steps):
    return [*TINY, "--out", str(out), "--grammar", str(grammar), "--steps", str(steps), "--t0", "16", "--envs", "2",
            "--set", "env.max_episode_steps=6", "--set", "coopt.resample_every=8", "--set", "coopt.design_batch=4"]


def torchrun(nproc: int, args, timeout=300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
           "-m", "nlimb.learn.train", *args]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_torchrun_train_and_resume_with_other_rank_counts(tmp_path, small_grammar):
    from nlimb.learn.checkpoint import load_checkpoint

    # Bad input: rank 0 says why in one line, every rank exits 2 (torchrun itself then exits 1).
    procs = _launch_ranks(_args(small_grammar, tmp_path / "bad", 64) + ["--terrain", "hills"], 60, tmp_path)
    assert [p.wait(timeout=120) for p in procs] == [2, 2]
    errors = [line for r in range(2) for line in (tmp_path / f"rank{r}.err").read_text().splitlines()
              if line.startswith("nlimb-train:")]
    assert len(errors) == 1 and "terrain" in errors[0], errors

    run, straight = tmp_path / "run", tmp_path / "straight"
    per_iteration = 2 * 8 * 2  # ranks x steps x envs
    done = torchrun(2, _args(small_grammar, straight, 4 * per_iteration))
    assert done.returncode == 0, done.stderr[-3000:]
    first = torchrun(2, _args(small_grammar, run, 2 * per_iteration))
    assert first.returncode == 0, first.stderr[-3000:]
    assert (run / "summary.json").exists()
    state = load_checkpoint(run)
    assert state["world_size"] == 2 and len(state["rank_states"]) == 2 and state["counters"]["env_steps"] == 64
    assert [m["env_steps"] for m in _metrics(run)] == [32, 64]

    # The same ranks and envs: every rank continues its own envs, as if the run had never stopped.
    same = torchrun(2, ["--resume", str(run), "--set", "run.steps=128"])
    assert same.returncode == 0, same.stderr[-3000:]
    untimed = lambda ms: [{k: v for k, v in m.items() if not k.startswith(("time/", "fps/"))} for m in ms]  # noqa: E731
    assert untimed(_metrics(run)) == untimed(_metrics(straight))

    # One process: rank 0's envs come back, rank 1's retired designs join rank 0's buffer.
    from nlimb.learn.train import main

    assert main(["--resume", str(run), "--set", "run.steps=160"]) == 0
    assert [m["env_steps"] for m in _metrics(run)][-3:] == [128, 144, 160]  # 16 steps an iteration now
    one = load_checkpoint(run)  # a one-process checkpoint: no other rank's state
    assert one.get("world_size", 1) == 1 and not any(one.get("rank_states") or [])

    # Two ranks again from the one-process checkpoint: rank 1 starts fresh envs.
    again = torchrun(2, ["--resume", str(run), "--set", "run.steps=224"])
    assert again.returncode == 0, again.stderr[-3000:]
    assert "ranks [1] start fresh envs" in again.stdout
    m = _metrics(run)
    assert [x["iteration"] for x in m] == list(range(1, 9)) and [x["env_steps"] for x in m][-2:] == [192, 224]


def _launch_ranks(args, timeout_s: int, logs: Path):
    """Two ranks started by hand (no torchrun agent to clean up after a failure)."""
    port = free_port()
    procs = []
    for rank in range(2):
        env = {**os.environ, **dist_env(rank, 2, port)}
        with open(logs / f"rank{rank}.err", "w") as err:
            procs.append(subprocess.Popen([sys.executable, "-m", "nlimb.learn.train", *args, "--dist-timeout",
                                           str(timeout_s)], env=env, stdout=subprocess.DEVNULL, stderr=err))
    return procs


def _wait_for_metrics(run, procs, lines=1, limit=240):
    deadline = time.time() + limit
    while time.time() < deadline and all(p.poll() is None for p in procs):
        if (run / "metrics.jsonl").exists() and len((run / "metrics.jsonl").read_text().splitlines()) >= lines:
            return
        time.sleep(0.1)
    for p in procs:
        p.kill()
    pytest.fail("the ranks did not get going")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["kill", "hang"])
def test_a_lost_rank_stops_the_job_with_one_line(tmp_path, small_grammar, how):
    run = tmp_path / "run"
    timeout_s = 10
    procs = _launch_ranks(_args(small_grammar, run, 10**7), timeout_s, tmp_path)
    try:
        _wait_for_metrics(run, procs)
        os.kill(procs[1].pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        t = time.time()
        procs[0].wait(timeout=timeout_s + 60)
        elapsed = time.time() - t
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    err = (tmp_path / "rank0.err").read_text()
    assert procs[0].returncode == 3, err[-2000:]
    lines = [line for line in err.splitlines() if line.startswith("nlimb-train:")]
    assert len(lines) == 1 and "rank 0 of 2" in lines[0] and "died or hangs" in lines[0], err[-2000:]
    # A closed connection is noticed at the next collective; a hung rank after the timeout.
    assert elapsed < (30 if how == "kill" else timeout_s + 45)


@pytest.mark.slow
def test_sigterm_to_one_rank_stops_every_rank_with_a_checkpoint(tmp_path, small_grammar):
    from nlimb.learn.checkpoint import load_checkpoint

    run = tmp_path / "run"
    procs = _launch_ranks(_args(small_grammar, run, 10**7), 60, tmp_path)
    try:
        _wait_for_metrics(run, procs)
        os.kill(procs[1].pid, signal.SIGTERM)
        codes = [p.wait(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert codes == [143, 143], "\n".join((tmp_path / f"rank{r}.err").read_text()[-2000:] for r in range(2))
    state = load_checkpoint(run)
    assert state["iteration"] == len(_metrics(run)) and state["world_size"] == 2
    assert "continue with --resume" in (tmp_path / "rank0.err").read_text()


@pytest.mark.slow
def test_torchrun_restart_resumes_the_run(tmp_path, small_grammar):
    """torchrun --max-restarts 1: a worker killed mid-run, the job restarted, the same command resumes.
    TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1: without it torch's restarted workers read the old ranks'
    addresses from the shared rendezvous store and cannot connect (pytorch/pytorch#135712)."""
    run = tmp_path / "run"
    per_iteration = 2 * 8 * 2
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "--max-restarts=1",
           "-m", "nlimb.learn.train", *_args(small_grammar, run, 12 * per_iteration)]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["TORCH_DISABLE_SHARE_RDZV_TCP_STORE"] = "1"
    with open(tmp_path / "torchrun.log", "w") as log:
        agent = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            _wait_for_metrics(run, [agent], lines=3)
            workers = subprocess.run(["pgrep", "-P", str(agent.pid)], capture_output=True, text=True).stdout.split()
            assert len(workers) == 2, workers
            os.kill(int(workers[-1]), signal.SIGKILL)
            assert agent.wait(timeout=240) == 0, (tmp_path / "torchrun.log").read_text()[-3000:]
        finally:
            if agent.poll() is None:
                agent.kill()
                agent.wait()
    text = (tmp_path / "torchrun.log").read_text()
    assert "torchrun restart 1: resuming" in text
    m = _metrics(run)
    assert [x["iteration"] for x in m] == list(range(1, 13)) and m[-1]["env_steps"] == 12 * per_iteration


def test_watchdog_ends_a_wait_that_outlasts_its_limit():
    """The backstop for host waits no backend timeout covers: one line, exit 3."""
    code = ("import time; from nlimb.learn.distributed import Watchdog; "
            "w = Watchdog(1.0, 'rank 1 of 2'); w.enter('all_gather shapes'); time.sleep(30)")
    t = time.time()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 3 and time.time() - t < 20
    assert done.stderr.strip().splitlines()[-1].startswith("nlimb-train: rank 1 of 2: waited 1 s for the other ranks in "
                                                           "all_gather shapes")
