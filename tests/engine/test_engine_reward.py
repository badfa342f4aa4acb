"""The reward and termination kernel against numpy, from states recorded during a short run.

Each control step is run as VecEnv runs it (substeps, reward and termination, resets), with
the state recorded between the physics and the reward kernel, so the numpy reference sees
exactly the state the kernel scored (falling envs are reset right after)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from engine_helpers import DEVICE, largest_hexapod, quat_xyzw_to_matrix, smallest_quadruped

from nlimb.engine.env import EnvConfig, RewardConfig, VecEnv, resets, rewards, termination_from_start
from nlimb.engine.terrain import TerrainBank, height_at_np
from nlimb.grammar import load_grammar

E = 4
STEPS = 60
TERMINATION = 0.3  # m: the smallest design's rest height (0.195 m) is below it, the largest's is above


def recompute(rec, designs, w: RewardConfig, target, dt, bank, env_terrain):
    """Reference terms [progress, alive, upright, heading, action, energy, joint_limits, death]
    in float64 from the reference formulas, each joint's own limits, and the fall rule."""
    terms = np.zeros((E, 8))
    fell = np.zeros(E, bool)
    for e, d in enumerate(designs):
        m = d.morphology
        D = m.num_dofs
        x, xp = rec["root_pos"][e], rec["prev_root_pos"][e]
        R = quat_xyzw_to_matrix(rec["root_rot"][e])
        def dist(p):
            return np.hypot(target[0] - p[0], target[1] - p[1])
        terms[e, 0] = w.progress * (dist(xp) - dist(x)) / dt
        terms[e, 1] = w.alive
        terms[e, 2] = max(0.0, w.upright * R[2, 2])
        heading = R[:2, 0] / np.linalg.norm(R[:2, 0])
        to_target = (target - x[:2]) / np.linalg.norm(target - x[:2])
        terms[e, 3] = max(0.0, w.heading * heading @ to_target)
        a = np.clip(rec["actions"][e, :D], -1.0, 1.0)
        q, qd = rec["joint_q"][1:D + 1, e], rec["joint_qd"][1:D + 1, e]
        terms[e, 4] = -w.action * np.sum(a * a)
        terms[e, 5] = -w.energy * np.sum(np.abs(a * qd))
        scaled = (q - (m.dof_upper + m.dof_lower) / 2) / ((m.dof_upper - m.dof_lower) / 2)
        terms[e, 6] = -w.joint_limits * np.count_nonzero(np.abs(scaled) > w.limit_fraction)
        start_ground = height_at_np(bank.heights, env_terrain[e], bank.cell, bank.origin, *bank.spawn_xy)
        ground = start_ground if termination_from_start(w.termination_ground, bank) else \
            height_at_np(bank.heights, env_terrain[e], bank.cell, bank.origin, x[0], x[1])
        fell[e] = x[2] - ground < w.termination_height or x[2] < start_ground - w.fall_depth
        if fell[e]:
            terms[e, 1:4] = 0.0
            terms[e, 7] = w.death
    return terms, fell


@pytest.fixture(scope="module")
def run():
    """60 steps of actions U(-1.5, 1.5) (clipped to [-1, 1] by the kernels), starting with joints
    pressed against their limits so the joint-limit term fires."""
    g = load_grammar("hexapod")
    designs = [largest_hexapod(g), smallest_quadruped(g), g.sample(seed=7), g.sample(seed=8)]
    reward = RewardConfig(termination_height=TERMINATION)
    env = VecEnv(g, EnvConfig(num_envs=E, reward=reward, seed=1), device=DEVICE, designs=designs)
    sim = env.sim
    env.reset()
    # every other DOF 0.5% inside a limit (alternating sides), robots lifted 0.3 m clear of the ground
    q = sim.state.joint_q.numpy()
    for e, d in enumerate(designs):
        m = d.morphology
        span = m.dof_upper - m.dof_lower
        near = np.where(np.arange(m.num_dofs) % 4 == 0, m.dof_upper - 0.005 * span, m.dof_lower + 0.005 * span)
        q[1:m.num_dofs + 1, e] = np.where(np.arange(m.num_dofs) % 2 == 0, near, q[1:m.num_dofs + 1, e])
    sim.state.joint_q.assign(q)
    pos = sim.state.root_pos.numpy()
    pos[:, 2] += 0.3
    sim.state.root_pos.assign(pos)
    env.episode.prev_root_pos.assign(pos)
    sim.forward_kinematics()

    rng = np.random.default_rng(0)
    records = []
    for _ in range(STEPS):
        env.actions.copy_(torch.from_numpy(rng.uniform(-1.5, 1.5, (E, env.sizes.dofs)).astype(np.float32)))
        rec = {"prev_root_pos": env.episode.prev_root_pos.numpy().astype(np.float64)}
        sim.step()  # VecEnv._control_step's stages, one by one, to record the scored state
        d, ep = sim.state, env.episode
        rec.update({k: getattr(d, k).numpy().astype(np.float64)
                    for k in ("root_pos", "root_rot", "joint_q", "joint_qd", "actions")})
        rec["status"] = d.env_status.numpy().copy()
        rewards(sim.model, d, ep, sim.grid, env.task)
        rec.update(reward=ep.reward.numpy().copy(), terms=ep.reward_terms.numpy().copy(), done=ep.done.numpy().copy(),
                   timeout=ep.timeout.numpy().copy(), finished_return=ep.finished_return.numpy().copy())
        resets(sim.model, d, ep, sim.grid, env.task)
        env.observe()
        records.append(rec)
    return env, designs, reward, records


def test_reward_terms_match_numpy(run):
    """Every term and the total, every env, every step, within 1e-5 absolute (measured <= 1e-6;
    terms reach 8). Before the progress term avoided cancelling two float32 distances of ~1000 m,
    it was quantised to 6e-5 m / dt * 3.8 = 0.014 and missed this by up to 7e-3."""
    env, designs, w, records = run
    target = np.asarray(env.task.target_xy, np.float64)
    env_terrain = env.sim.state.env_terrain.numpy()
    for step, rec in enumerate(records):
        assert not rec["status"].any()
        terms, fell = recompute(rec, designs, w, target, env.config.sim.control_dt, env.terrain, env_terrain)
        for k, name in enumerate(env.term_names):
            np.testing.assert_allclose(rec["terms"][:, k], terms[:, k], atol=1e-5, rtol=0, err_msg=f"step {step} {name}")
        np.testing.assert_allclose(rec["reward"], terms.sum(1), atol=1e-5, rtol=0, err_msg=f"step {step} total")
        np.testing.assert_array_equal(rec["done"], fell, err_msg=f"step {step}")
        assert not rec["timeout"].any()


def test_run_exercises_every_term(run):
    """The recorded run covers falls and non-falls, joints at their limits, clipped actions, and
    states where each joint's own limits and the reference's |q| > 0.99 rad rule disagree."""
    env, designs, w, records = run
    terms = np.array([r["terms"] for r in records])  # (steps, E, 8)
    done = np.array([r["done"] for r in records])
    assert done.sum() >= 3 and (~done).sum() >= 3 * STEPS
    assert (terms[..., 6] < 0).sum() >= 20  # joint-limit penalties fired
    assert np.any(np.abs(np.array([r["actions"] for r in records])) > 1.0)
    disagree = 0
    for rec in records:
        for e, d in enumerate(designs):
            m = d.morphology
            q = rec["joint_q"][1:m.num_dofs + 1, e]
            scaled = (q - (m.dof_upper + m.dof_lower) / 2) / ((m.dof_upper - m.dof_lower) / 2)
            disagree += np.count_nonzero((np.abs(scaled) > w.limit_fraction) != (np.abs(q) > 0.99))
    assert disagree >= 20
    for k in (0, 2, 3, 4, 5):
        assert np.abs(terms[..., k]).max() > 1e-3, k


def test_episode_returns_add_up(run):
    """A finished episode's return is the sum of its step rewards (float32 accumulation, 1e-4
    per step)."""
    env, designs, w, records = run
    running = np.zeros(E)
    length = np.zeros(E, int)
    checked = 0
    for rec in records:
        running += rec["reward"]
        length += 1
        for e in np.flatnonzero(rec["done"]):
            np.testing.assert_allclose(rec["finished_return"][e], running[e], atol=1e-4 * length[e])
            running[e], length[e] = 0.0, 0
            checked += 1
    assert checked >= 3


@pytest.mark.parametrize("kind", ["walls", "gaps"])
def test_fall_rule_ground(kind):
    """On the generated terrains a fall is judged from the start's ground, as the reference
    judged it (world z): a root 5 cm above a wall's top lies on it, not fallen, and a root sunk
    to the start's ground level over a gap has fallen; measured from the terrain under the root
    ("terrain", for user heightfields) the two swap. Far from any feature both rules agree."""
    g = load_grammar("hexapod")
    found = {}
    for ground in ("auto", "start", "terrain"):
        env = VecEnv(g, EnvConfig(num_envs=3, terrain=kind, terrain_count=1,
                                  reward=RewardConfig(termination_ground=ground)),
                     device=DEVICE, designs=[largest_hexapod(g)] * 3)
        env.reset()
        bank = env.terrain
        profile = bank.heights[0, :, 0]
        xs = bank.origin[0] + np.arange(len(profile)) * bank.cell
        i = int(np.flatnonzero(profile > 0.3)[0]) if kind == "walls" else int(np.flatnonzero(profile < 0)[0])
        feature_x = xs[i] + 0.02
        # env 0 over the feature, at the start's ground + 0.05 m (gap) or the wall's top + 0.05 m;
        # env 1 on the flat start, 0.05 m up (fallen by both rules); env 2 on the flat start, 0.3 m up
        pos = env.sim.state.root_pos.numpy()
        pos[0] = (feature_x, 0.0, max(profile[i], 0.0) + 0.05)
        pos[1] = (0.0, 0.0, 0.05)
        pos[2] = (0.0, 0.0, 0.3)
        env.sim.state.root_pos.assign(pos)
        env.episode.prev_root_pos.assign(pos)
        rewards(env.sim.model, env.sim.state, env.episode, env.sim.grid, env.task)
        found[ground] = env.episode.done.numpy().tolist()
    over_feature_falls = kind == "gaps"
    assert found["auto"] == found["start"] == [over_feature_falls, True, False]
    assert found["terrain"] == [not over_feature_falls, True, False]
    # The same heights stacked by hand (as tools/stability.py rolls them) are not the
    # generators' layout, whatever their kind says: "auto" measures from the terrain there.
    made = TerrainBank(bank.heights, bank.cell, bank.origin, bank.spawn_xy, kind)
    assert bank.generated and not made.generated
    assert termination_from_start("auto", bank) and not termination_from_start("auto", made)
    assert termination_from_start("start", made) and not termination_from_start("terrain", bank)
