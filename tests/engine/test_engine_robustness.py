"""An exploding env is caught in the dynamics kernel, reset and counted, and no other env notices."""

from __future__ import annotations

import numpy as np
import torch
from engine_helpers import DEVICE, largest_hexapod, make_sim, set_state, smallest_quadruped

from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.grammar import load_grammar
from nlimb.kernels.dynamics import EnvStatus
from nlimb.kernels.reward import EpisodeCounter

E = 4
STEPS = 30
# (control step, env, what): env 1 gets a 1000 m/s root speed, env 2 a NaN joint speed
FAULTS = {10: (1, "speed"), 20: (2, "nan")}


def corrupt(env, e, what):
    sim = env.sim
    if what == "speed":
        v = sim.state.root_vel.numpy()
        v[e, 3] = 1000.0
        sim.state.root_vel.assign(v)
    else:
        qd = sim.state.joint_qd.numpy()
        qd[3, e] = np.nan
        sim.state.joint_qd.assign(qd)


def snapshot(env):
    d, ep = env.sim.state, env.episode
    arrays = dict(root_pos=d.root_pos, root_rot=d.root_rot, root_vel=d.root_vel, env_status=d.env_status,
                  reward=ep.reward, reward_terms=ep.reward_terms, done=ep.done, timeout=ep.timeout,
                  episode_step=ep.episode_step, obs_body=env.obs_body, obs_dof=env.obs_dof, obs_global=env.obs_global,
                  obs_terrain=env.obs_terrain)
    out = {k: a.numpy().copy() for k, a in arrays.items()}
    out.update(joint_q=d.joint_q.numpy().T.copy(), joint_qd=d.joint_qd.numpy().T.copy(),
               link_pos=d.link_pos.numpy().transpose(1, 0, 2).copy())
    return out


def run(grammar, designs, faults):
    """STEPS control steps of random actions (seeded; reset noise on); returns per-step snapshots."""
    env = VecEnv(grammar, EnvConfig(num_envs=E, seed=3), device=DEVICE, designs=designs)
    rng = np.random.default_rng(4)
    history = []
    for step in range(STEPS):
        if step in faults:
            corrupt(env, *faults[step])
        actions = torch.from_numpy(rng.uniform(-1, 1, (E, env.sizes.dofs)).astype(np.float32))
        env.step(actions)
        history.append((snapshot(env), env.info["counters"].numpy().copy(), env.info["episode_length"].numpy().copy()))
    return history


def test_exploding_env_is_reset_counted_and_isolated():
    """Faults injected between steps: each is flagged in the kernel and reported on that step as
    done + timeout with a zero reward, counted in counters[EpisodeCounter.EXPLOSIONS], and the env restarts with a finite
    state; envs 0 and 3 follow trajectories bit-identical to a run without the faults (and the
    faulty envs too, up to their fault)."""
    g = load_grammar("hexapod")
    designs = [largest_hexapod(g), smallest_quadruped(g), g.sample(seed=5), g.sample(seed=6)]
    clean = run(g, designs, {})
    faulty = run(g, designs, FAULTS)
    assert clean[-1][1][EpisodeCounter.EXPLOSIONS] == 0  # no explosion of its own in the clean run
    explosions = 0
    for step, ((a, ca, _), (b, cb, lb)) in enumerate(zip(clean, faulty)):
        same_envs = [0, 3] + [e for s, (e, _) in FAULTS.items() if step < s]
        for k in a:
            np.testing.assert_array_equal(a[k][same_envs], b[k][same_envs], err_msg=f"step {step} {k}")
        if step in FAULTS:
            e = FAULTS[step][0]
            explosions += 1
            assert b["done"][e] and b["timeout"][e]
            assert b["reward"][e] == 0.0 and not b["reward_terms"][e].any()
            assert lb[e] >= 1  # the exploded episode's length is reported
            assert b["episode_step"][e] == 0 and b["env_status"][e] == 0
            for k in ("root_pos", "root_vel", "joint_q", "joint_qd", "obs_body", "obs_dof", "obs_global"):
                assert np.isfinite(b[k][e]).all(), k
            assert np.abs(b["root_vel"][e]).max() < 1.0  # a fresh episode, not the 1000 m/s state
        assert cb[EpisodeCounter.EXPLOSIONS] == explosions
        assert (cb[EpisodeCounter.FALLS] + cb[EpisodeCounter.TIMEOUTS] + cb[EpisodeCounter.EXPLOSIONS]
                == cb[EpisodeCounter.FINISHED])  # every finished episode is a fall, a timeout or an explosion
        assert not b["env_status"].any()  # nothing stays flagged past its step


def test_kernel_flags_and_freezes_exploded_env():
    """Simulator level: a NaN root twist and a 1e4 rad/s joint speed (still above MAX_JOINT_SPEED
    after one substep of implicit joint damping; 600 rad/s is not, and rightly is not flagged)
    are flagged EnvStatus.EXPLODED by the dynamics kernel in the substep they appear; a flagged env
    is no longer advanced, and the healthy env steps bit-identically to itself alone."""
    g = load_grammar("hexapod")
    d = smallest_quadruped(g)
    alone = make_sim([d])
    trio = make_sim([d, d, d])
    z = float(alone.model.env_rest_height.numpy()[0]) + 0.2
    set_state(alone, root_pos=[[0, 0, z]])
    twist = np.zeros((3, 6))
    twist[1, 4] = np.nan
    qd = np.zeros((trio.sizes.links, 3))
    qd[2, 2] = 1.0e4
    set_state(trio, root_pos=[[0, 0, z]] * 3, root_vel=twist, joint_qd=qd)
    alone.step()
    trio.step()
    np.testing.assert_array_equal(trio.state.env_status.numpy(), [0, EnvStatus.EXPLODED, EnvStatus.EXPLODED])
    frozen = trio.state.root_pos.numpy()[1:].copy(), trio.state.joint_q.numpy()[:, 1:].copy()
    for _ in range(3):
        alone.step()
        trio.step()
    np.testing.assert_array_equal(trio.state.root_pos.numpy()[1:], frozen[0])
    np.testing.assert_array_equal(trio.state.joint_q.numpy()[:, 1:], frozen[1])
    for name in ("root_pos", "root_rot", "root_vel"):
        np.testing.assert_array_equal(getattr(alone.state, name).numpy()[0], getattr(trio.state, name).numpy()[0],
                                      err_msg=name)
    for name in ("joint_q", "joint_qd", "link_pos", "link_vel", "contact_force"):
        np.testing.assert_array_equal(getattr(alone.state, name).numpy()[:, 0], getattr(trio.state, name).numpy()[:, 0],
                                      err_msg=name)
