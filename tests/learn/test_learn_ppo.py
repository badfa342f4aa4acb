"""PPO: GAE against numpy (dones, timeouts), storage, checkpoints, and learning a tiny task."""

import numpy as np
import pytest
import torch

from nlimb.learn.actor_critic import ActorCritic
from nlimb.learn.ppo import PPO, PPOConfig
from nlimb.learn.spaces import STRUCTURE_KEYS
from nlimb.learn.storage import RolloutStorage, compute_gae
from nlimb.learn.synthetic import DofTargetBandit, random_obs, random_structure


def small_model(**kw) -> ActorCritic:
    args = dict(embed_dim=16, mlp_hidden=32, ff_dim=64, terrain_hidden=32, head_hidden=64)
    args.update(kw)
    return ActorCritic(**args)


def numpy_gae(rewards, values, dones, last_value, gamma, lam):
    """The textbook recursion, one env and one step at a time."""
    T, E = rewards.shape
    adv = np.zeros((T, E))
    for e in range(E):
        running = 0.0
        for t in reversed(range(T)):
            next_value = last_value[e] if t == T - 1 else values[t + 1, e]
            not_done = 1.0 - dones[t, e]
            delta = rewards[t, e] + gamma * next_value * not_done - values[t, e]
            running = delta + gamma * lam * not_done * running
            adv[t, e] = running
    return adv, adv + values


def test_gae_matches_numpy():
    rng = np.random.default_rng(0)
    T, E = 11, 5
    r, v = rng.normal(size=(T, E)), rng.normal(size=(T, E))
    d = (rng.random((T, E)) < 0.25).astype(np.float64)
    last = rng.normal(size=E)
    adv, ret = compute_gae(*(torch.tensor(x) for x in (r, v, d, last)), gamma=0.97, lam=0.9)
    adv_np, ret_np = numpy_gae(r, v, d, last, 0.97, 0.9)
    np.testing.assert_allclose(adv.numpy(), adv_np, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), ret_np, rtol=1e-12, atol=1e-12)


class ScriptedEnv:
    """Random designs, random rewards, random terminations and timeouts."""

    def __init__(self, E, seed=0):
        self.E = E
        self.g = torch.Generator().manual_seed(seed)
        self.structure = random_structure(E, 5, 7, 6, generator=self.g)

    def obs(self):
        return random_obs(self.structure, generator=self.g)

    def step(self):
        reward = torch.randn(self.E, generator=self.g) * 10
        timeout = torch.rand(self.E, generator=self.g) < 0.2
        done = timeout | (torch.rand(self.E, generator=self.g) < 0.2)
        return self.obs(), reward, done, timeout


def test_process_env_step_and_returns_match_numpy_with_timeouts():
    torch.manual_seed(0)
    T, E = 9, 6
    cfg = PPOConfig(num_steps=T, num_minibatches=2, normalize_advantages=False, reward_scale=0.01)
    ppo = PPO(small_model(), E, cfg)
    env = ScriptedEnv(E)
    obs = env.obs()
    raw_r, dones, timeouts = [], [], []
    for _ in range(T):
        actions = ppo.act(obs)
        assert actions.abs().max() <= 1.0
        assert torch.all(actions[~obs["dof_mask"]] == 0)
        obs, r, d, to = env.step()
        ppo.process_env_step(r, d, to)
        raw_r.append(r)
        dones.append(d)
        timeouts.append(to)
    assert dones[0].dtype == torch.bool  # bool dones/timeouts are accepted
    ppo.compute_returns(obs)

    st = ppo.storage
    values = st.values.double().numpy()
    with torch.no_grad():
        last_value = ppo.model.value(ppo.normalize(obs)).double().numpy()
    d = torch.stack(dones).double().numpy()
    to = torch.stack(timeouts).double().numpy()
    # Timeouts bootstrap with the value of the state the action was taken in (rsl_rl style).
    rewards = torch.stack(raw_r).double().numpy() * 0.01 + cfg.gamma * values * to
    adv_np, ret_np = numpy_gae(rewards, values, d, last_value, cfg.gamma, cfg.lam)
    np.testing.assert_allclose(st.rewards.numpy(), rewards, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.advantages.numpy(), adv_np, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(st.returns.numpy(), ret_np, rtol=1e-4, atol=1e-5)

    stats = ppo.update()
    assert set(stats) >= {"policy_loss", "value_loss", "entropy", "approx_kl", "kl",
                          "clip_fraction", "learning_rate", "grad_norm"}
    assert all(isinstance(v, float) and np.isfinite(v) for v in stats.values())
    assert ppo.storage.step == 0  # cleared for the next rollout


def fill(storage, env, steps, change_at=None):
    for t in range(steps):
        obs = env.obs()
        if t == change_at:
            obs["dof_mask"] = ~obs["dof_mask"]
        storage.add_obs(obs)
        D = obs["dof_mask"].shape[1]
        z = torch.full((env.E, D), float(t))
        storage.add_step(z, z[:, 0], z[:, 0], z, z, z[:, 0], z[:, 0])


def test_frozen_structure_storage_matches_per_step():
    T, E = 4, 5
    per_step, frozen = RolloutStorage(T, E), RolloutStorage(T, E, freeze_structure=True)
    fill(per_step, ScriptedEnv(E, seed=3), T)
    fill(frozen, ScriptedEnv(E, seed=3), T)
    assert frozen.obs["dof_mask"].shape == (E, 6) and per_step.obs["dof_mask"].shape == (T, E, 6)
    idx = torch.randperm(T * E)
    a, b = per_step.flat_obs(idx), frozen.flat_obs(idx)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    frozen.check_structure()  # nothing changed

    changed = RolloutStorage(T, E, freeze_structure=True)
    fill(changed, ScriptedEnv(E, seed=3), T, change_at=2)
    with pytest.raises(RuntimeError, match="structure changed"):
        changed.check_structure()


def test_minibatches_cover_the_rollout():
    T, E = 4, 6
    st = RolloutStorage(T, E)
    fill(st, ScriptedEnv(E), T)
    st.compute_returns(torch.zeros(E), 0.99, 0.95, normalize_advantages=False)
    batches = list(st.minibatches(num_minibatches=3, num_epochs=2))
    assert len(batches) == 6 and all(b["actions"].shape[0] == 8 for b in batches)
    # Each epoch is a permutation: every step value t appears E times.
    seen = torch.cat([b["log_probs"] for b in batches[:3]])
    assert torch.equal(torch.bincount(seen.long()), torch.full((T,), E))
    for b in batches:
        assert set(b["obs"]) >= set(STRUCTURE_KEYS)


def roll_out(ppo, env, steps):
    """``steps`` of act, env step and process_env_step from env's observations, then the returns."""
    obs = env.obs()
    for _ in range(steps):
        ppo.act(obs)
        obs, r, d, to = env.step()
        ppo.process_env_step(r, d, to)
    ppo.compute_returns(obs)


def test_state_dict_roundtrip():
    torch.manual_seed(0)
    env = ScriptedEnv(4)
    ppo = PPO(small_model(), 4, PPOConfig(num_steps=2, num_minibatches=1))
    roll_out(ppo, env, 2)
    ppo.update()
    other = PPO(small_model(), 4, PPOConfig(num_steps=2, num_minibatches=1))
    other.load_state_dict(ppo.state_dict())
    assert other.learning_rate == ppo.learning_rate
    obs = env.obs()
    torch.testing.assert_close(other.act_inference(obs), ppo.act_inference(obs))


def test_ppo_learns_dof_target_bandit():
    """A one-step task on random designs whose best action per dof depends on that dof's
    and its body's features: the trained policy must clearly beat the untrained one."""
    torch.manual_seed(0)
    E = 64
    env = DofTargetBandit(E, seed=1)
    cfg = PPOConfig(num_steps=8, num_minibatches=4, num_epochs=4, learning_rate=1e-3,
                    reward_scale=1.0)
    ppo = PPO(small_model(init_std=0.5), E, cfg)

    def greedy_reward(agent, n=4):
        """Mean reward of the policy's mean action over n fresh batches of designs."""
        total = 0.0
        for _ in range(n):
            total += env.step(agent.act_inference(env.obs))[1].mean().item()
        return total / n

    obs = env.reset()
    untrained = greedy_reward(ppo)
    sampled = []
    for _ in range(12):
        rewards = []
        for _ in range(cfg.num_steps):
            obs, r, d, to = env.step(ppo.act(obs))
            ppo.process_env_step(r, d, to)
            rewards.append(r.mean())
        ppo.compute_returns(obs)
        stats = ppo.update()
        sampled.append(torch.stack(rewards).mean().item())
        obs = env.obs
    trained = greedy_reward(ppo)
    assert np.isfinite(list(stats.values())).all()
    assert trained > untrained + 0.15, (untrained, trained)
    assert trained > 0.3 * untrained, (untrained, trained)  # >= 70% of the squared error gone
    assert sampled[-1] > sampled[0] + 0.15, sampled


@pytest.mark.parametrize("schedule", ["adaptive", "adaptive_update", "fixed"])
def test_learning_rate_schedules(schedule):
    """KL far below target: 'adaptive' raises lr before (nearly) every minibatch step,
    'adaptive_update' once per update, 'fixed' never; always within [min_lr, max_lr]."""
    torch.manual_seed(0)
    env = ScriptedEnv(8)
    cfg = PPOConfig(num_steps=4, num_minibatches=2, num_epochs=2, schedule=schedule,
                    desired_kl=1e3, learning_rate=1e-4, max_lr=1e-3)
    ppo = PPO(small_model(), 8, cfg)
    roll_out(ppo, env, cfg.num_steps)
    lr = ppo.update()["learning_rate"]
    assert ppo.optimizer.param_groups[0]["lr"] == lr
    if schedule == "fixed":
        assert lr == pytest.approx(1e-4, rel=1e-7)  # a float32 tensor on the model's device
    elif schedule == "adaptive_update":
        assert lr == pytest.approx(1.5e-4)
    else:  # the first minibatch sees KL exactly 0 (no step yet) and leaves lr alone
        assert lr == pytest.approx(1e-4 * 1.5**3)


def test_adaptive_schedule_runs_on_the_device_without_host_reads(monkeypatch):
    """The KL-driven step changes the optimiser's lr tensor in place, never calling .item()."""
    ppo = PPO(small_model(), 8, PPOConfig(desired_kl=0.01, learning_rate=1e-4, min_lr=2e-5, max_lr=2e-4))
    lr = ppo.optimizer.param_groups[0]["lr"]
    monkeypatch.setattr(torch.Tensor, "item", lambda self: pytest.fail("host read in the schedule"))
    steps = [(0.03, 1e-4 / 1.5), (0.03, 1e-4 / 1.5**2), (0.03, 1e-4 / 1.5**3), (0.03, 2e-5),  # down to min_lr
             (0.001, 3e-5), (0.01, 3e-5), (0.0, 3e-5), (float("nan"), 3e-5), (0.001, 4.5e-5), (0.001, 6.75e-5)]
    for kl, expected in steps:
        ppo._adapt_learning_rate(torch.tensor(kl))
        assert ppo.optimizer.param_groups[0]["lr"] is lr
        assert float(lr) == pytest.approx(expected, rel=1e-6), kl
    monkeypatch.undo()
    for _ in range(8):
        ppo._adapt_learning_rate(torch.tensor(0.001))
    assert ppo.learning_rate == pytest.approx(2e-4, rel=1e-6)  # capped at max_lr


@pytest.mark.parametrize("freeze", [False, True])
def test_max_real_entries_counts_every_minibatch(freeze):
    """The packing's capacity: the most real bodies and dofs of any minibatch, counted from the
    same indices that minibatches() then serves."""
    T, E = 4, 6
    st = RolloutStorage(T, E, freeze_structure=freeze)
    fill(st, ScriptedEnv(E, seed=2), T)
    indices = st.minibatch_indices(3, num_epochs=2)
    assert indices.shape == (6, 8)
    batches = list(st.minibatches(3, indices=indices))
    bodies = max(int(b["obs"]["body_mask"].sum()) for b in batches)
    dofs = max(int(b["obs"]["dof_mask"].sum()) for b in batches)
    assert st.max_real_entries(indices) == (bodies, dofs)


def test_update_with_packed_tokens_matches_the_padded_update():
    """run.pack_tokens: the same rollout, updated with and without packing, leaves the same
    parameters and losses (float32 rounding apart) -- and the packing really was used."""
    E = 8
    env = ScriptedEnv(E, seed=4)
    runs = []
    for pack in (False, True):
        torch.manual_seed(0)
        ppo = PPO(small_model(), E, PPOConfig(num_steps=4, num_minibatches=2, num_epochs=2))
        ppo.pack_tokens = pack
        env.g.manual_seed(4)
        roll_out(ppo, env, 4)
        calls = []
        forward = ppo.train_forward
        ppo.train_forward = lambda o, a, packing: calls.append(packing) or forward(o, a, packing)
        stats = ppo.update()
        runs.append((stats, [p.detach().clone() for p in ppo.model.parameters()], calls))
    (stats0, params0, calls0), (stats1, params1, calls1) = runs
    assert all(c is None for c in calls0) and len(calls1) == 4
    rows = [c.body_rows.shape[0] for c in calls1]
    assert max(rows) < 16 * 5  # fewer rows than the padded 16 samples x 5 body slots
    for k in ("policy_loss", "value_loss", "kl"):
        assert stats1[k] == pytest.approx(stats0[k], rel=1e-4, abs=1e-6), k
    for a, b in zip(params1, params0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=2e-5)


def test_packed_update_compiles_once_for_every_capacity():
    """The packing's row counts change from update to update; marked dynamic, they must not
    make torch.compile trace the update's forward again (a recompile costs seconds on a GPU)."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    torch.manual_seed(0)
    E = 16
    model = small_model()
    model.compile(dynamic=False, backend="eager")  # tracing only: the guards are the same
    ppo = PPO(model, E, PPOConfig(num_steps=4, num_minibatches=2, num_epochs=2))
    ppo.pack_tokens = True
    capacities = set()
    token_capacity = ppo._token_capacity
    ppo._token_capacity = lambda indices: capacities.add(token_capacity(indices)) or token_capacity(indices)
    for update in range(4):
        g = torch.Generator().manual_seed(update)
        structure = random_structure(E, 8, 12, 12, min_bodies=2 + update, generator=g)
        for _ in range(4):
            obs = random_obs(structure, generator=g)
            ppo.act(obs)
            ppo.process_env_step(torch.randn(E), torch.zeros(E, dtype=torch.bool))
        ppo.compute_returns(obs)
        ppo.update()
    assert len(capacities) > 1  # the designs changed the row counts
    assert counters["stats"]["unique_graphs"] == 2  # the rollout's no-grad forward, the update's
    torch._dynamo.reset()
