"""VecEnv's contract: zero-copy torch views, in-place design swaps that touch only their envs
and match a fresh env, padding and masks, episode timeouts and fall terminations."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest
import torch
from engine_helpers import DEVICE, largest_hexapod, smallest_quadruped

from nlimb.engine.env import EnvConfig, EpisodeState, RewardConfig, VecEnv
from nlimb.engine.model import ENV_FIELDS, SLOT_FIELDS, STRUCTURE_FIELDS, pack_design
from nlimb.engine.simulator import SimConfig, State
from nlimb.grammar import Design, load_grammar

NO_NOISE = dict(joint_position_noise=0.0, joint_velocity_noise=0.0)


@pytest.fixture(scope="module")
def grammar():
    return load_grammar("hexapod")


@pytest.fixture(scope="module")
def designs(grammar):
    """The largest and smallest designs and two sampled ones (all different)."""
    ds = [largest_hexapod(grammar), smallest_quadruped(grammar), grammar.sample(seed=1), grammar.sample(seed=2)]
    assert len({d.id for d in ds}) == 4
    return ds


def make_env(grammar, designs, **config):
    return VecEnv(grammar, EnvConfig(num_envs=len(designs), **config), device=DEVICE, designs=list(designs))


def random_actions(env, rng):
    return torch.from_numpy(rng.uniform(-1, 1, (env.num_envs, env.sizes.dofs)).astype(np.float32))


def state_arrays(env):
    """Every per-env array of the sim and env, as numpy, with the axis that indexes envs."""
    sim, out = env.sim, {}
    for name in ("root_pos", "root_rot", "root_vel", "env_status", "env_terrain"):
        out[name] = (getattr(sim.state, name).numpy().copy(), 0)
    for name in ("joint_q", "joint_qd", "link_pos", "link_rot", "link_vel", "contact_force"):
        out[name] = (getattr(sim.state, name).numpy().copy(), 1)
    for name in ("prev_root_pos", "episode_step", "episode_return", "episode_terms", "reward", "done", "timeout"):
        out[name] = (getattr(env.episode, name).numpy().copy(), 0)
    for name in ("obs_body", "obs_geom", "obs_dof", "obs_global", "obs_terrain"):
        out[name] = (getattr(env, name).numpy().copy(), 0)
    return out


def model_arrays(env):
    m = env.sim.model
    out = {name: (m.arrays[name].numpy().copy(), 1) for name in SLOT_FIELDS}
    out.update({name: (m.arrays[name].numpy().copy(), 0) for name in list(ENV_FIELDS) + list(STRUCTURE_FIELDS)})
    return out


def take(arrays, e):
    return {k: np.take(a, e, axis=axis) for k, (a, axis) in arrays.items()}


def assert_same(a: dict, b: dict, what=""):
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}{k}")


# ---- checkpoints -------------------------------------------------------------------------------
def test_state_dict_round_trip(grammar, designs):
    """Grammar designs are stored as derivations and replayed, others as design JSON; a restored
    env continues exactly as the original."""
    foreign = Design(designs[2].morphology)  # no derivation, as if loaded from a file
    env = make_env(grammar, [designs[0], designs[1], foreign, designs[3]])
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(random_actions(env, rng))
    state = env.state_dict()
    assert set(json.loads(state["derivations"])) == {designs[0].id, designs[1].id, designs[3].id}
    assert set(state["designs"]) == {foreign.id}
    restored = make_env(grammar, [designs[3]] * 4)
    restored.load_state_dict(state)
    assert [d.id for d in restored.designs] == [d.id for d in env.designs]
    actions = random_actions(env, rng)
    env.step(actions)
    restored.step(actions)
    # Link slots past a design's bodies hold whatever the env's earlier designs left there.
    real = lambda e: {k: a for k, (a, _) in state_arrays(e).items() if not k.startswith(("link_", "contact_"))}  # noqa: E731
    assert_same(real(env), real(restored))

    # Checkpoints from before the packed form (a dict, a list and numpy arrays) load the same.
    older = make_env(grammar, [designs[3]] * 4)
    older.load_state_dict({**state, "derivations": json.loads(state["derivations"]),
                           "env_design": state["env_design"].split("\n"),
                           "sim": {k: v.numpy() for k, v in state["sim"].items()},
                           "env": {k: v.numpy() for k, v in state["env"].items()}})
    older.step(actions)
    assert_same(real(env), real(older))

    texts = json.loads(state["derivations"])
    texts[designs[0].id] = texts[designs[1].id]
    with pytest.raises(ValueError, match="does not replay"):
        restored.load_state_dict({**state, "derivations": json.dumps(texts)})


def test_checkpoint_holds_the_typed_state(grammar, designs):
    """The checkpoint is State's saved fields and EpisodeState's arrays; one from before a field
    existed (here env_fixed_base, with the retired friction anchors) loads, and state the env
    does not know is refused by name."""
    env = make_env(grammar, designs[:2])
    env.step(random_actions(env, np.random.default_rng(0)))
    state = env.state_dict()
    assert list(state["sim"]) == State.saved_fields()
    assert "link_pos" not in state["sim"] and "contact_force" not in state["sim"]
    assert list(state["env"]) == [f.name for f in fields(EpisodeState) if f.name != "totals"]
    sim_state = {k: v for k, v in state["sim"].items() if k != "env_fixed_base"}
    sim_state["contact_anchor"] = state["sim"]["contact_spring"]
    older = make_env(grammar, designs[:2])
    older.load_state_dict({**state, "sim": sim_state})
    np.testing.assert_array_equal(older.sim.state.root_pos.numpy(), env.sim.state.root_pos.numpy())
    with pytest.raises(ValueError, match="does not know: bogus"):
        older.load_state_dict({**state, "env": {**state["env"], "bogus": state["env"]["counter"]}})


def test_checkpoints_load_across_integrators(grammar, designs):
    """Verlet's memory (root_acc, joint_qdd) has no rows under the other integrators, so their
    checkpoints carry none. Checkpoints of Euler, of Verlet and from before the memory existed
    load into an env of either integrator; where the saved memory does not fit, it restarts
    from the reset's zeros. Verlet's own checkpoint continues bit for bit."""
    rng = np.random.default_rng(0)
    states = {}
    for integrator in ("euler", "verlet"):
        env = make_env(grammar, designs[:2], sim=SimConfig(integrator=integrator))
        for _ in range(2):
            env.step(random_actions(env, rng))
        states[integrator] = env.state_dict()
    assert states["euler"]["sim"]["joint_qdd"].numel() == 0 and states["verlet"]["sim"]["joint_qdd"].abs().max() > 0
    older = {**states["euler"], "sim": {k: v for k, v in states["euler"]["sim"].items() if k not in ("root_acc", "joint_qdd")}}
    actions = random_actions(env, rng)
    env.step(actions)  # the Verlet env, past its checkpoint
    for integrator in ("euler", "verlet"):
        for source, state in (("euler", states["euler"]), ("older", older), ("verlet", states["verlet"])):
            loaded = make_env(grammar, designs[:2], sim=SimConfig(integrator=integrator))
            loaded.load_state_dict(state)
            st = loaded.sim.state
            np.testing.assert_array_equal(st.root_pos.numpy(), state["sim"]["root_pos"].numpy())
            assert st.joint_qdd.shape[0] == (2 if integrator == "verlet" else 0)
            if integrator == source == "verlet":
                np.testing.assert_array_equal(st.joint_qdd.numpy(), state["sim"]["joint_qdd"].numpy())
                loaded.step(actions)
                np.testing.assert_array_equal(st.root_pos.numpy(), env.sim.state.root_pos.numpy())
            else:
                assert not st.joint_qdd.numpy().any() and not st.root_acc.numpy().any()
                loaded.step(actions)


def test_body_poses_are_the_bodies_links(grammar, designs):
    """body_poses gives each design body's link pose (zeros in padding slots) and the root."""
    env = make_env(grammar, designs)
    env.step(random_actions(env, np.random.default_rng(1)))
    st, m = env.sim.state, env.sim.model
    link_pos, link_rot, body_link = st.link_pos.numpy(), st.link_rot.numpy(), m.body_link.numpy()
    poses = env.body_poses([2, 0])
    for k, e in enumerate([2, 0]):
        n = designs[e].morphology.num_bodies
        assert poses.num_bodies[k] == n
        np.testing.assert_array_equal(poses.pos[k, :n], link_pos[body_link[:n, e], e])
        np.testing.assert_array_equal(poses.rot[k, :n], link_rot[body_link[:n, e], e])
        assert not poses.pos[k, n:].any() and not poses.rot[k, n:].any()
        np.testing.assert_array_equal(poses.root_pos[k], st.root_pos.numpy()[e])
    assert env.body_poses().pos.shape == (len(designs), env.sizes.bodies, 3)
    np.testing.assert_array_equal(env.root_position.numpy(), st.root_pos.numpy())


# ---- zero-copy views ---------------------------------------------------------------------------
def test_torch_views_are_zero_copy(grammar, designs):
    """Observations, rewards, dones, timeouts, info and actions are torch views of the Warp
    arrays (same data pointer), returned again by every step, and see every step's values."""
    env = make_env(grammar, designs[:2])
    m = env.sim.model
    obs = env.reset()
    views = {
        "body": env.obs_body, "geom": env.obs_geom, "dof": env.obs_dof, "global": env.obs_global,
        "terrain": env.obs_terrain, "geom_body": m.geom_body, "dof_body": m.dof_body, "body_parent": m.body_parent,
        "body_mask": m.body_mask, "geom_mask": m.geom_mask, "dof_mask": m.dof_mask,
    }
    assert set(obs) == set(views)
    for k, arr in views.items():
        assert obs[k].data_ptr() == arr.ptr, k
    global_before = obs["global"]
    actions = torch.full((2, env.sizes.dofs), 0.3)
    o, r, d, t, info = env.step(actions)
    assert o is obs and o["global"] is global_before
    ep = env.episode
    for tensor, arr in ((r, ep.reward), (d, ep.done), (t, ep.timeout), (env.actions, env.sim.state.actions),
                        (info["reward_terms"], ep.reward_terms), (info["episode_return"], ep.finished_return),
                        (info["episode_length"], ep.finished_length), (info["episode_terms"], ep.finished_terms),
                        (info["counters"], ep.counters)):
        assert tensor.data_ptr() == arr.ptr
    # the view held from before the step shows the step's values
    np.testing.assert_array_equal(global_before.numpy(), env.obs_global.numpy())
    assert np.any(global_before.numpy()[:, 5:8] != 0)  # the robots move
    np.testing.assert_array_equal(env.sim.state.actions.numpy(), np.float32(0.3))
    env.actions[1, 0] = -0.7  # and writing through the actions view writes the Warp array
    assert env.sim.state.actions.numpy()[1, 0] == np.float32(-0.7)


# ---- in-place design swaps -----------------------------------------------------------------------
def test_set_designs_touches_only_its_envs(grammar, designs):
    """Swapping env 1's design leaves every other env's model rows and state bit-for-bit; env 1
    gets exactly the packed design and a fresh episode."""
    env = make_env(grammar, designs[:3])
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(random_actions(env, rng))
    model_before, state_before = model_arrays(env), state_arrays(env)
    env.set_designs([1], [designs[3]])
    model_after, state_after = model_arrays(env), state_arrays(env)
    for e in (0, 2):
        assert_same(take(model_before, e), take(model_after, e), f"env {e} model ")
        assert_same(take(state_before, e), take(state_after, e), f"env {e} state ")
    packed = pack_design(designs[3].morphology, env.sizes)
    for name in list(SLOT_FIELDS) + list(STRUCTURE_FIELDS):
        np.testing.assert_array_equal(take(model_after, 1)[name], packed.arrays[name], err_msg=name)
    assert env.designs[1] is designs[3]
    assert env.episode.episode_step.numpy()[1] == 0 and env.episode.episode_step.numpy()[0] == 5


def test_swapped_env_matches_fresh_env(grammar, designs):
    """With reset noise off, an env given a design by set_designs (after others have run) steps
    bit-identically to env 1 of a fresh VecEnv built with that design, under the same actions."""
    a = make_env(grammar, [designs[0], designs[1], designs[2]], **NO_NOISE)
    b = make_env(grammar, [designs[0], designs[3], designs[2]], **NO_NOISE)
    rng = np.random.default_rng(1)
    for _ in range(4):
        a.step(random_actions(a, rng))
    a.set_designs([1], [designs[3]])
    assert_same(take(model_arrays(a), 1), take(model_arrays(b), 1), "model ")
    for step in range(20):
        actions = random_actions(a, rng)
        a.step(actions)
        b.step(actions)
        assert_same(take(state_arrays(a), 1), take(state_arrays(b), 1), f"step {step} ")


# ---- padding -----------------------------------------------------------------------------------
def check_padding(env):
    obs = {k: v.numpy() for k, v in env.obs.items()}
    for e, d in enumerate(env.designs):
        m = d.morphology
        B, G, D = m.num_bodies, m.num_geoms, m.num_dofs
        for key, n, size in (("body_mask", B, env.sizes.bodies), ("geom_mask", G, env.sizes.geoms),
                             ("dof_mask", D, env.sizes.dofs)):
            np.testing.assert_array_equal(obs[key][e], np.arange(size) < n, err_msg=key)
        for key, values, size in (("body_parent", m.body_parent, env.sizes.bodies), ("geom_body", m.geom_body, env.sizes.geoms),
                                  ("dof_body", m.dof_body, env.sizes.dofs)):
            np.testing.assert_array_equal(obs[key][e], np.concatenate([values, -np.ones(size - len(values))]), err_msg=key)
        for key, n in (("body", B), ("geom", G), ("dof", D)):
            assert not obs[key][e, n:].any(), (e, key)
            assert np.abs(obs[key][e, :n]).sum(-1).min() > 0, (e, key)  # real slots are not empty


def test_padding_and_masks(grammar, designs):
    """Masks and structure arrays match each design's sizes (padding -1 / False); observations of
    padded slots are exactly zero after reset, after steps, and after shrinking an env's design
    (no stale values from the larger one)."""
    env = make_env(grammar, designs[:3])
    assert (env.sizes.bodies, env.sizes.dofs) == (15, 30)
    check_padding(env)
    rng = np.random.default_rng(2)
    for _ in range(3):
        env.step(random_actions(env, rng))
    check_padding(env)
    env.set_designs([0, 2], [designs[1], designs[0]])  # largest -> smallest, sampled -> largest
    check_padding(env)
    env.step(random_actions(env, rng))
    check_padding(env)


# ---- episode ends --------------------------------------------------------------------------------
def test_timeout_at_max_episode_steps(grammar, designs):
    """Zero actions, max_episode_steps = 5: steps 1-4 are not done; step 5 is done and a timeout
    for every env with episode length 5; the envs restart at the spawn point (twice over 10
    steps; without reset noise, exactly at the rest height on flat ground)."""
    env = make_env(grammar, designs[:3], max_episode_steps=5, **NO_NOISE)
    E = env.num_envs
    zero = torch.zeros(E, env.sizes.dofs)
    for cycle in range(2):
        for step in range(1, 6):
            _, _, done, timeout, info = env.step(zero)
            assert bool(done.all()) == bool(timeout.all()) == (step == 5), (cycle, step)
            assert not done.any() or step == 5
        np.testing.assert_array_equal(info["episode_length"].numpy(), 5)
        np.testing.assert_array_equal(env.episode.episode_step.numpy(), 0)
        np.testing.assert_array_equal(info["counters"].numpy(), [E * (cycle + 1), 0, E * (cycle + 1), 0])
        rest = env.sim.model.env_rest_height.numpy()
        spawn = np.column_stack([np.tile(env.terrain.spawn_xy, (E, 1)), rest])
        np.testing.assert_array_equal(env.sim.state.root_pos.numpy(), spawn.astype(np.float32))
        assert not env.sim.state.joint_q.numpy().any() and not env.sim.state.root_vel.numpy().any()


def test_fall_termination_above_the_terrain_under_the_root(grammar, designs):
    """termination_height = 0.5 m on the gaps terrain, measured from the terrain under the root
    (termination_ground "terrain"): a robot at its rest height (< 0.5 m) falls; one 3 m up does
    not; one 0.3 m above the rim of a 3 m deep gap does not. A fall is done, not a timeout, and
    scores the death term."""
    env = make_env(grammar, designs[:3], terrain="gaps", terrain_count=1,
                   reward=RewardConfig(termination_height=0.5, termination_ground="terrain"), **NO_NOISE)
    bank = env.terrain
    gap_x = bank.origin[0] + bank.cell * np.flatnonzero(bank.heights[0, :, 0] < -1.0)
    gap_x = gap_x[np.flatnonzero(np.diff(gap_x) < 1.5 * bank.cell)[2]]  # a sample inside a gap
    pos = env.sim.state.root_pos.numpy()
    pos[0, 2] = 3.0  # high above flat ground
    pos[2, :2], pos[2, 2] = (gap_x, 0.0), 0.3  # over the gap, below 0.5 m from the rim
    assert pos[1, 2] < 0.5  # env 1 at its rest height
    env.sim.state.root_pos.assign(pos)
    env.sim.forward_kinematics()
    _, reward, done, timeout, info = env.step(torch.zeros(3, env.sizes.dofs))
    np.testing.assert_array_equal(done.numpy(), [False, True, False])
    assert not timeout.any()
    terms = info["reward_terms"].numpy()
    names = list(env.term_names)
    assert terms[1, names.index("death")] == -2.0
    for k in ("alive", "upright", "heading"):
        assert terms[1, names.index(k)] == 0.0
    assert terms[0, names.index("death")] == terms[2, names.index("death")] == 0.0
    assert terms[0, names.index("alive")] == 0.5
    np.testing.assert_array_equal(info["counters"].numpy(), [1, 1, 0, 0])
    assert info["episode_length"].numpy()[1] == 1
    np.testing.assert_allclose(info["episode_return"].numpy()[1], reward.numpy()[1], rtol=1e-6)


def test_fall_into_a_gap_ends_the_episode(tmp_path, grammar, designs):
    """Over a pit 3 m deep, a robot 1.5 m down stands far above the pit's floor, but it is more
    than fall_depth (1 m) below the start's ground: a fall. One 0.5 m down is not (yet)."""
    heights = np.full((200, 81), -3.0, np.float32)
    heights[:30] = 0.0  # flat start, the pit from x = 1 m on
    np.save(tmp_path / "pit.npy", heights)
    env = make_env(grammar, designs[:2], terrain=str(tmp_path / "pit.npy"), terrain_count=1, **NO_NOISE)
    pos = env.sim.state.root_pos.numpy()
    pos[:, 0] += 8.0  # well inside the pit: nothing to touch
    pos[0, 2], pos[1, 2] = -1.5, -0.5
    env.sim.state.root_pos.assign(pos)
    env.sim.forward_kinematics()
    _, _, done, timeout, info = env.step(torch.zeros(2, env.sizes.dofs))
    np.testing.assert_array_equal(done.numpy(), [True, False])
    assert not timeout.any()
    assert info["reward_terms"].numpy()[0, list(env.term_names).index("death")] == -2.0


def test_every_kernel_module_is_loaded_up_front():
    """load_kernels covers each of our Warp modules that holds a kernel, so none is left to
    compile serially at its first launch."""
    import importlib
    import pkgutil
    import sys

    import warp as wp

    import nlimb.kernels
    from nlimb.engine import simulator

    for info in pkgutil.iter_modules(nlimb.kernels.__path__):
        importlib.import_module(f"nlimb.kernels.{info.name}")
    with_kernels = {name for name in list(sys.modules) if name.startswith("nlimb.") and wp.get_module(name).kernels}
    assert with_kernels == {m.__name__ for m in simulator.KERNEL_MODULES}
    simulator.load_kernels(DEVICE)
    for m in simulator.KERNEL_MODULES:
        assert wp.get_module(m.__name__).execs, m.__name__
