"""The CUDA lane (``pytest -m cuda``): paths that only exist on a GPU, checked against the plain
ones. Skipped without CUDA; CI has none, so run it on the GPU machine."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import warp as wp

from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.grammar import load_grammar
from nlimb.learn import PPOConfig
from nlimb.learn.config import TrainConfig
from nlimb.learn.coopt import build_controller
from nlimb.learn.synthetic import random_obs, random_structure

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="needs a CUDA GPU"),
]

OBSERVATIONS = ("obs_body", "obs_geom", "obs_dof", "obs_global", "obs_terrain")
EPISODE = ("reward", "done", "timeout", "episode_step", "episode_return")


def test_cuda_graph_step_matches_the_plain_step():
    """VecEnv.step replays one captured CUDA graph; stepped launch by launch, the same envs must
    give the same observations, rewards and resets, bit for bit, over episode ends."""
    grammar = load_grammar("hexapod")
    designs = [grammar.sample(seed=s) for s in range(16)]
    envs = [VecEnv(grammar, EnvConfig(num_envs=len(designs), cuda_graph=graph, max_episode_steps=40, seed=3),
                   device="cuda", designs=designs) for graph in (True, False)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(0)
    for step in range(100):
        actions = torch.from_numpy(rng.uniform(-1, 1, (len(designs), envs[0].sizes.dofs)).astype(np.float32)).cuda()
        for env in envs:
            env.step(actions)
        torch.cuda.synchronize()
        outputs = [(name, lambda env, n=name: getattr(env, n)) for name in OBSERVATIONS]
        outputs += [(name, lambda env, n=name: getattr(env.episode, n)) for name in EPISODE]
        for name, array_of in outputs:
            graphed, plain = (array_of(env).numpy() for env in envs)
            np.testing.assert_array_equal(graphed, plain, err_msg=f"{name} at step {step}")
    assert envs[0]._graph is not None and envs[1]._graph is None


def test_graphed_act_matches_the_plain_act_and_trains():
    """run.act_graph: the rollout's act() replays CUDA graphs. Its means, stds, values and the
    log-probs of its samples must be those of the plain act() on the same weights and inputs (the
    sampled noise comes from the compiled graph's own random stream), and a PPO iteration on its
    rollout must run and stay finite."""
    E, T, bodies, dofs = 256, 6, 8, 12
    g = torch.Generator().manual_seed(0)
    structure = random_structure(E, bodies, 8, dofs, generator=g)
    bank = [{k: v.cuda() for k, v in random_obs(structure, generator=g).items()} for _ in range(3)]
    controllers = []
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False  # process-wide; float32 on both sides
    for setting in ("on", "off"):
        cfg = TrainConfig()
        cfg.run.act_graph, cfg.run.compile, cfg.run.bf16, cfg.run.tf32 = setting, "off", "off", "off"
        cfg.ppo = PPOConfig(num_steps=T, num_minibatches=2, num_epochs=1)
        torch.manual_seed(0)
        controllers.append(build_controller(cfg, SimpleNamespace(bodies=bodies, dofs=dofs), E, torch.device("cuda")))
    graphed, plain = controllers
    assert "act" in vars(graphed.model) and "act" not in vars(plain.model)  # the graph replaces act() only
    plain.model.load_state_dict(graphed.model.state_dict())
    done = torch.zeros(E, device="cuda", dtype=torch.bool)
    kept_log_probs = []
    try:
        for t in range(T):
            obs = bank[t % len(bank)]
            actions = graphed.act(obs)
            kept = {k: v.clone() for k, v in graphed._pending.items()}
            kept_log_probs.append(kept["log_prob"])
            plain_actions = plain.act(obs)
            for ppo in controllers:
                ppo.process_env_step(torch.ones(E, device="cuda"), done, done)
            # The plain controller's statistics saw the same obs: evaluate the graph's samples on it.
            log_prob, _, value, mean, std = plain.model.evaluate_with_dist(plain.normalize(obs), kept["actions"])
            for name, ref in (("log_prob", log_prob), ("value", value), ("mean", mean), ("std", std)):
                torch.testing.assert_close(kept[name], ref, rtol=1e-4, atol=1e-4, msg=name)
            assert actions.shape == plain_actions.shape and bool((actions.abs() <= 1).all())
            torch.testing.assert_close(graphed.act_inference(obs), plain.act_inference(obs), rtol=1e-4, atol=1e-4)
        # Each stored step is a copy: later replays left it alone.
        for t in range(T):
            torch.testing.assert_close(graphed.storage.log_probs[t], kept_log_probs[t], rtol=0, atol=0)
        graphed.compute_returns(bank[0])
        stats = graphed.update()
        assert all(np.isfinite(v) for v in stats.values())
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32


def test_packed_attention_matches_one_env_per_sequence_on_cuda():
    """The controller on a GPU joins envs into shared attention sequences (memory-efficient
    kernel, block-diagonal mask). Outputs and gradients must be those of one env per sequence,
    in float32 and under bf16 autocast."""
    from nlimb.learn.actor_critic import envs_per_sequence

    E, bodies, dofs = 512, 15, 30
    g = torch.Generator().manual_seed(0)
    obs = {k: v.cuda() for k, v in random_obs(random_structure(E, bodies, 18, dofs, generator=g), generator=g).items()}
    assert envs_per_sequence(E, bodies, torch.device("cuda")) == 4
    cfg = TrainConfig()
    cfg.run.compile, cfg.run.tf32 = "off", "off"
    torch.manual_seed(0)
    model = build_controller(cfg, SimpleNamespace(bodies=bodies, dofs=dofs), E, torch.device("cuda")).model
    for dtype, tol in ((torch.float32, 1e-4), (torch.bfloat16, 3e-2)):
        results = []
        for pack in (None, 1):
            for layer in model.encoder.layers:
                layer.envs_per_sequence = pack
            model.zero_grad()
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
                mean, value = model(obs)
            (mean.square().sum() + value.square().sum()).backward()
            # The forward leaves some parameters alone (log_std: only the distribution reads it).
            results.append((mean, value, [p.grad.clone() for p in model.parameters() if p.grad is not None]))
        (m0, v0, g0), (m1, v1, g1) = results
        assert len(g0) == len(g1) > 10
        torch.testing.assert_close(m0, m1, rtol=tol, atol=tol)
        torch.testing.assert_close(v0, v1, rtol=tol, atol=tol)
        for a, b in zip(g0, g1):
            torch.testing.assert_close(a, b, rtol=tol, atol=tol * max(1.0, b.abs().max().item()))


def test_bf16_norms_on_cuda_compile_and_match_float32_norms():
    """run.bf16_norms under CUDA autocast, where layer norms would return float32: the encoder's
    residual stream is bf16, and the compiled model's outputs and gradients stay within bf16's
    error of the float32-norm model's."""
    E, bodies, dofs = 512, 15, 30
    g = torch.Generator().manual_seed(0)
    obs = {k: v.cuda() for k, v in random_obs(random_structure(E, bodies, 18, dofs, generator=g), generator=g).items()}
    try:
        results = _bf16_norm_runs(obs, E, bodies, dofs)
    finally:
        torch._dynamo.reset()
    (m0, v0, g0), (m1, v1, g1) = results
    assert len(g0) == len(g1) > 10
    torch.testing.assert_close(m1, m0, rtol=5e-2, atol=5e-2 * m0.abs().max().item())
    torch.testing.assert_close(v1, v0, rtol=5e-2, atol=5e-2 * v0.abs().max().item())
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=0.1, atol=0.1 * max(1e-3, b.abs().max().item()))


def _bf16_norm_runs(obs, E, bodies, dofs):
    """The compiled controller with run.bf16_norms off, then at its default (auto): (mean, value,
    gradients) of each, after checking the encoder's input dtype in an eager forward."""
    results = []
    for setting in ("off", "auto"):
        cfg = TrainConfig()
        cfg.run.tf32, cfg.run.bf16_norms = "off", setting
        torch.manual_seed(0)
        model = build_controller(cfg, SimpleNamespace(bodies=bodies, dofs=dofs), E, torch.device("cuda")).model
        seen = []
        hook = model.encoder.layers[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0].dtype))
        with torch.autocast("cuda", dtype=torch.bfloat16), torch.no_grad():
            model.forward(obs)  # eager: model.compile() replaced __call__ only
        hook.remove()
        assert seen == [torch.bfloat16 if setting == "auto" else torch.float32]
        with torch.autocast("cuda", dtype=torch.bfloat16):
            mean, value = model(obs)  # compiled (run.compile auto)
        (mean.square().sum() + value.square().sum()).backward()
        results.append((mean, value, [p.grad.clone() for p in model.parameters() if p.grad is not None]))
    return results


def test_token_packing_is_the_cuda_default_and_matches_the_padded_update():
    """run.pack_tokens: auto packs the update's tokens on a GPU too, and there the packed update
    (its row plan and gathers on CUDA) leaves the same losses and parameters as the padded one
    (float32 rounding apart)."""
    runs = [_update_with_pack_tokens(setting, torch.device("cuda")) for setting in ("auto", "off")]
    (packs, stats1, params1), (unpacked, stats0, params0) = runs
    assert packs and not unpacked
    for k in ("policy_loss", "value_loss", "kl"):
        assert stats1[k] == pytest.approx(stats0[k], rel=1e-3, abs=1e-5), k
    for a, b in zip(params1, params0):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def _update_with_pack_tokens(setting: str, device: torch.device):
    """One float32 PPO iteration (4 acts on 256 envs of random designs, the returns, 2 epochs of
    2 minibatches) of a controller built with run.pack_tokens ``setting`` -> (whether it packs,
    update stats, parameters after). The same seeds every call, so the rollouts are the same."""
    E, T, bodies, dofs = 256, 4, 8, 12
    g = torch.Generator().manual_seed(0)
    structure = random_structure(E, bodies, 8, dofs, generator=g)
    bank = [{k: v.to(device) for k, v in random_obs(structure, generator=g).items()} for _ in range(3)]
    rewards = torch.randn(E, generator=g).to(device)
    cfg = TrainConfig()
    cfg.run.compile, cfg.run.bf16, cfg.run.tf32, cfg.run.act_graph = "off", "off", "off", "off"
    cfg.run.pack_tokens = setting
    cfg.ppo = PPOConfig(num_steps=T, num_minibatches=2, num_epochs=2)
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False  # process-wide; float32 on both sides
    try:
        torch.manual_seed(0)
        ppo = build_controller(cfg, SimpleNamespace(bodies=bodies, dofs=dofs), E, device)
        done = torch.zeros(E, dtype=torch.bool, device=device)
        for t in range(T):
            ppo.act(bank[t % len(bank)])
            ppo.process_env_step(rewards, done, done)
        ppo.compute_returns(bank[0])
        stats = ppo.update()
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32
    return ppo.pack_tokens, stats, [p.detach().clone() for p in ppo.model.parameters()]
