"""A vectorised locomotion environment over torch tensors, every env holding its own design.

``step(actions)`` runs the whole control step on the device, as a list of stages (functions
below and in :mod:`.simulator`, each launching its kernels on the typed model and state): the
substeps (contacts and articulated dynamics), rewards and termination, resets of finished envs,
observations and terrain sensing. On CUDA the sequence is captured once in a CUDA graph and replayed. Everything
the learner reads (observations, rewards, dones, timeouts, info) is a torch view of a Warp
array: zero-copy, and overwritten by the next step, so copy what you keep.

Finished envs are reset inside the step; the observation returned for them is the first of
their next episode, and ``info["episode_return"]`` etc. hold the finished episode's totals
where ``done`` is set; ``info["running_return"]`` is every env's current episode's return so far.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields

import numpy as np
import torch
import warp as wp

from ..grammar import Design, Grammar
from ..kernels.observation import (
    BODY_FEATURES,
    DOF_FEATURES,
    GEOM_FEATURES,
    GLOBAL_FEATURES,
    body_observations,
    dof_observations,
    geom_observations,
    global_observations,
)
from ..kernels.reset import advance_counter, reset_envs
from ..kernels.reward import NUM_COUNTERS, NUM_TERMS, TERM_NAMES, EpisodeTotals, RewardWeights, reward_and_termination
from ..kernels.scatter import scatter_env_values
from ..kernels.sensing import SENSE_COUNT, terrain_sensing
from .model import PackedModel, PaddedSizes
from .simulator import SimConfig, Simulator, State, TerrainGrid, physics_step
from .terrain import TerrainBank, make_bank

TERMINATION_GROUNDS = ("auto", "start", "terrain")


def termination_from_start(setting: str, bank: TerrainBank) -> bool:
    """Whether the fall test measures the root's height from the start's ground (RewardConfig.termination_ground)."""
    return setting == "start" or (setting == "auto" and bank.generated)


@dataclass
class RewardConfig:
    """Reward weights (the reference's) and the termination rule."""

    progress: float = 3.8
    alive: float = 0.5
    upright: float = 0.1
    heading: float = 0.5
    action: float = 0.035
    energy: float = 0.01
    joint_limits: float = 0.2
    death: float = -2.0
    limit_fraction: float = 0.99  # |q scaled to [-1, 1] by its limits| above this counts as at the limit
    termination_height: float = 0.08  # m above termination_ground
    fall_depth: float = 1.0  # m below the start's ground (a fall into a gap) also ends the episode
    # What termination_height is measured from: "start", the ground at the spawn point (the
    # reference's rule, world z on its terrains, so a body lying on a wall's top or sagging into a
    # gap is judged as on the start's ground); "terrain", the ground under the root (hills and
    # slopes of a user heightfield); "auto": start on a bank the generators built (Flat, Gaps,
    # Walls: TerrainBank.generated), terrain on any other.
    termination_ground: str = "auto"


@dataclass
class EnvConfig:
    """Task settings. ``terrain`` is "flat", "gaps", "walls" or a path to a .npy/.png heightfield."""

    num_envs: int = 64  # per process: under torchrun each rank steps this many (N ranks: N x num_envs)
    terrain: str = "flat"
    terrain_count: int = 4  # seeded terrains in the bank; env e uses terrain e % count
    terrain_seed: int = 0
    terrain_params: dict = field(default_factory=dict)
    max_episode_steps: int = 1000
    joint_position_noise: float = 0.2  # rad
    joint_velocity_noise: float = 0.1  # rad/s
    target_distance: float = 1000.0  # m along +x from the spawn point
    seed: int = 0
    cuda_graph: bool = True
    sim: SimConfig = field(default_factory=SimConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def validate(self):
        if self.reward.termination_ground not in TERMINATION_GROUNDS:
            raise ValueError(f"reward.termination_ground must be one of {', '.join(TERMINATION_GROUNDS)}, "
                             f"got {self.reward.termination_ground!r}")
        if int(self.num_envs) != self.num_envs or self.num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {self.num_envs}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be positive, got {self.max_episode_steps}")
        if self.terrain_count < 1:
            raise ValueError(f"terrain_count must be positive, got {self.terrain_count}")
        self.sim.validate()


def torch_device(device: wp.context.Device) -> torch.device:
    return torch.device("cpu" if device.is_cpu else f"cuda:{device.ordinal}")


def _host_copy(array: wp.array) -> torch.Tensor:
    """A CPU tensor holding a copy of ``array``: on CUDA ``numpy()`` already copies to the host,
    on the CPU it is a live view, so only there is it copied again."""
    host = array.numpy()
    return torch.from_numpy(host.copy() if array.device.is_cpu else host)


@dataclass(eq=False)  # compared and hashed by identity, like the arrays it holds
class EpisodeState:
    """Every env's episode bookkeeping and step outputs as Warp arrays, ``E`` envs and ``T``
    reward terms (:data:`~nlimb.kernels.reward.TERM_NAMES`). A checkpoint keeps all but the struct view."""

    prev_root_pos: wp.array = None
    """Root position at the previous control step (the progress term's start), [E] vec3 [m]."""
    episode_step: wp.array = None
    """Control steps taken in the current episode, [E] int32."""
    episode_return: wp.array = None
    """Reward summed over the current episode, [E] float."""
    episode_terms: wp.array = None
    """Each reward term summed over the current episode, [E, T] float."""
    counter: wp.array = None
    """Reset launches so far, [1] int32: seeds the reset noise, so graph replays draw fresh noise."""
    counters: wp.array = None
    """Finished episodes by how they ended, cumulative, [len(EpisodeCounter)] int32 (kernels.reward.EpisodeCounter)."""
    force_reset: wp.array = None
    """Envs to restart at the next reset launch whether done or not, [E] int32 (0 or 1)."""
    done: wp.array = None
    """Whether the episode ended at this step (fall, explosion or time limit), [E] bool."""
    timeout: wp.array = None
    """Whether it ended by the time limit or an explosion, not a fall, [E] bool."""
    reward: wp.array = None
    """This step's reward, [E] float."""
    reward_terms: wp.array = None
    """This step's reward terms, [E, T] float."""
    finished_return: wp.array = None
    """Return of each env's last finished episode, [E] float."""
    finished_length: wp.array = None
    """Length of each env's last finished episode, [E] int32 [control steps]."""
    finished_terms: wp.array = None
    """Reward terms summed over each env's last finished episode, [E, T] float."""
    totals: EpisodeTotals = field(default=None, metadata=dict(derived=True))
    """The running episode's fields (prev_root_pos ... episode_terms) as one Warp struct: the same arrays."""


@dataclass(frozen=True)
class Task:
    """The task's constants as the kernels read them."""

    weights: RewardWeights
    """Reward weights and the termination rule (a Warp struct of :class:`RewardConfig`)."""
    spawn_xy: wp.vec2
    """Where every episode starts, world xy [m]."""
    spawn_ground: wp.array
    """Each terrain's height at the spawn point, [K] float [m] (resets and the fall-depth rule)."""
    target_xy: wp.vec2
    """The point the progress reward heads for, world xy [m]."""
    control_dt: float
    """Control step [s]."""
    max_episode_steps: int
    """Episode time limit [control steps]."""
    joint_position_noise: float
    """Half-width of the reset's uniform joint-angle noise [rad]."""
    joint_velocity_noise: float
    """Half-width of the reset's uniform joint-speed noise [rad/s]."""
    seed: int
    """Seed of the reset noise."""


# ---- stages: each launches its kernels on the typed model and state -----------------------------
def rewards(m: PackedModel, d: State, ep: EpisodeState, grid: TerrainGrid, task: Task):
    """This step's reward and terms, termination, episode totals and the finished episodes' records."""
    wp.launch(
        reward_and_termination, dim=d.root_pos.shape[0],
        inputs=[m.dof_lower, m.dof_upper, m.env_num_dofs, grid.heights, float(grid.cell), grid.origin, d.env_terrain,
                task.spawn_ground, task.weights, task.target_xy, float(task.control_dt), int(task.max_episode_steps),
                d.reduced, d.actions, ep.totals],
        outputs=[ep.reward, ep.reward_terms, ep.done, ep.timeout, ep.finished_return, ep.finished_length,
                 ep.finished_terms, ep.counters],
        device=d.root_pos.device,
    )


def resets(m: PackedModel, d: State, ep: EpisodeState, grid: TerrainGrid, task: Task, use_done: bool = True):
    """Restart the envs flagged in ``ep.force_reset`` (and the done ones if ``use_done``) at the spawn
    point with fresh noise, their link poses recomputed."""
    dev = d.root_pos.device
    wp.launch(advance_counter, dim=1, inputs=[ep.counter], device=dev)
    wp.launch(
        reset_envs, dim=d.root_pos.shape[0],
        inputs=[m.articulation, m.env_rest_height, m.sphere_radius,
                grid.heights, float(grid.cell), grid.origin, d.env_terrain, task.spawn_ground, task.spawn_xy,
                float(task.joint_position_noise), float(task.joint_velocity_noise), int(task.seed), int(use_done),
                ep.counter, ep.done, ep.force_reset, d.reduced, ep.totals, d.contact_anchored,
                d.scratch.v, d.scratch.Rw],
        outputs=[d.links],
        device=dev,
    )


def observations(m: PackedModel, d: State, grid: TerrainGrid, task: Task, body_out: wp.array, geom_out: wp.array,
                 dof_out: wp.array, global_out: wp.array):
    """Per-body, per-geom, per-dof and global observations from the current state."""
    dev, E = d.root_pos.device, d.root_pos.shape[0]
    wp.launch(body_observations, dim=(body_out.shape[1], E),
              inputs=[m.body_link, m.link_mass, m.link_com, m.link_inertia, m.env_num_bodies,
                      d.link_pos, d.link_rot, d.link_vel], outputs=[body_out], device=dev)
    wp.launch(geom_observations, dim=(geom_out.shape[1], E),
              inputs=[m.geom_link, m.geom_from, m.geom_to, m.geom_radius, m.geom_density, m.geom_friction,
                      m.env_num_geoms, d.link_pos, d.link_rot], outputs=[geom_out], device=dev)
    if m.dof_body.shape[1] > 0:
        wp.launch(dof_observations, dim=(m.dof_body.shape[1], E),
                  inputs=[m.link_axis, m.dof_lower, m.dof_upper, m.dof_gear, m.dof_armature, m.dof_stiffness,
                          m.dof_damping, m.env_num_dofs, d.joint_q, d.joint_qd, d.link_rot],
                  outputs=[dof_out], device=dev)
    wp.launch(global_observations, dim=E,
              inputs=[grid.heights, float(grid.cell), grid.origin, d.env_terrain, task.target_xy,
                      d.root_pos, d.root_rot, d.root_vel], outputs=[global_out], device=dev)


def sensing(d: State, grid: TerrainGrid, terrain_out: wp.array):
    """Terrain heights sampled around each root, in its heading frame."""
    wp.launch(terrain_sensing, dim=(SENSE_COUNT, d.root_pos.shape[0]),
              inputs=[grid.heights, float(grid.cell), grid.origin, d.env_terrain, d.root_pos, d.root_rot],
              outputs=[terrain_out], device=d.root_pos.device)


@dataclass
class BodyPoses:
    """World poses of every env's design bodies (each body's mass-carrying link), CPU copies.
    ``B`` is the padded body count; slots past an env's own bodies hold zeros."""

    root_pos: np.ndarray
    """Root origin, (E, 3) [m]."""
    pos: np.ndarray
    """Body frame origins, (E, B, 3) [m]."""
    rot: np.ndarray
    """Body orientations, body axes to world, (E, B, 4) quaternions (x, y, z, w)."""
    num_bodies: np.ndarray
    """Bodies of each env's design, (E,) int."""


class VecEnv:
    """Locomotion envs of different designs. Build from a grammar (padding to its largest design)."""

    def __init__(self, grammar: Grammar, config: EnvConfig | None = None, *, device=None, designs=None,
                 sizes: PaddedSizes | None = None, terrain: TerrainBank | None = None, host_pool=None):
        self.config = config or EnvConfig()
        self.config.validate()
        self.grammar = grammar
        self.device = wp.get_device(device)
        self.torch_device = torch_device(self.device)
        cfg = self.config
        E = self.num_envs = int(cfg.num_envs)
        self.terrain = terrain or make_bank(cfg.terrain, cfg.terrain_count, seed=cfg.terrain_seed, **cfg.terrain_params)
        self.sizes = sizes or PaddedSizes.for_grammar(grammar, cfg.sim.sphere_spacing)
        self.sim = Simulator(self.sizes, E, self.terrain, config=cfg.sim, device=self.device, host_pool=host_pool)
        dev = self.device
        def zeros(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=dev)
        B, G, D = self.sizes.bodies, self.sizes.geoms, max(self.sizes.dofs, 1)
        self.sim.state.env_terrain.assign(np.arange(E, dtype=np.int32) % self.terrain.count)
        spawn = self.terrain.spawn_xy
        w = RewardWeights()
        for name in ("progress", "alive", "upright", "heading", "action", "energy", "joint_limits", "death",
                     "limit_fraction", "termination_height", "fall_depth"):
            setattr(w, name, float(getattr(cfg.reward, name)))
        w.termination_from_start = int(termination_from_start(cfg.reward.termination_ground, self.terrain))
        self.task = Task(
            weights=w, spawn_xy=wp.vec2(*spawn),
            spawn_ground=wp.array(self.terrain.height_at(np.arange(self.terrain.count), *spawn).astype(np.float32),
                                  dtype=float, device=dev),
            target_xy=wp.vec2(spawn[0] + cfg.target_distance, spawn[1]), control_dt=float(cfg.sim.control_dt),
            max_episode_steps=int(cfg.max_episode_steps), joint_position_noise=float(cfg.joint_position_noise),
            joint_velocity_noise=float(cfg.joint_velocity_noise), seed=int(cfg.seed),
        )
        # state_dict's derivations of the designs in use, as JSON, rebuilt when those change.
        self._derivation_ids: set[str] = set()
        self._derivations_json = "{}"

        self.episode = EpisodeState(
            prev_root_pos=zeros(E, wp.vec3), episode_step=zeros(E, wp.int32), episode_return=zeros(E, float),
            episode_terms=zeros((E, NUM_TERMS), float), counter=zeros(1, wp.int32),
            counters=zeros(NUM_COUNTERS, wp.int32),  # indexed by kernels.reward.EpisodeCounter
            force_reset=wp.array(np.ones(E, np.int32), dtype=wp.int32, device=dev),
            done=zeros(E, wp.bool), timeout=zeros(E, wp.bool), reward=zeros(E, float),
            reward_terms=zeros((E, NUM_TERMS), float), finished_return=zeros(E, float),
            finished_length=zeros(E, wp.int32), finished_terms=zeros((E, NUM_TERMS), float),
        )
        self.episode.totals = EpisodeTotals()
        for name in EpisodeTotals.vars:
            setattr(self.episode.totals, name, getattr(self.episode, name))
        self._ones = wp.full(E, 1, dtype=wp.int32, device=dev)  # set_designs' reset flags
        self.obs_body = zeros((E, B, BODY_FEATURES), float)
        self.obs_geom = zeros((E, G, GEOM_FEATURES), float)
        self.obs_dof = zeros((E, D, DOF_FEATURES), float)
        self.obs_global = zeros((E, GLOBAL_FEATURES), float)
        self.obs_terrain = zeros((E, SENSE_COUNT), float)

        m = self.sim.model
        def t(a):
            return wp.to_torch(a)
        #: observation dict (see nlimb.learn.spaces): zero-copy torch views
        self.obs = {
            "body": t(self.obs_body), "geom": t(self.obs_geom), "dof": t(self.obs_dof),
            "global": t(self.obs_global), "terrain": t(self.obs_terrain),
            "geom_body": t(m.geom_body), "dof_body": t(m.dof_body), "body_parent": t(m.body_parent),
            "body_mask": t(m.body_mask), "geom_mask": t(m.geom_mask), "dof_mask": t(m.dof_mask),
        }
        self.actions = t(self.sim.state.actions)
        self._root_pos_t = t(self.sim.state.root_pos)
        ep = self.episode
        self.reward_t, self.done_t, self.timeout_t = t(ep.reward), t(ep.done), t(ep.timeout)
        self.info = {
            "reward_terms": t(ep.reward_terms), "episode_return": t(ep.finished_return),
            "running_return": t(ep.episode_return),
            "episode_length": t(ep.finished_length), "episode_terms": t(ep.finished_terms),
            "counters": t(ep.counters),
        }
        self.term_names = TERM_NAMES
        self._graph = None
        self._stream = wp.get_stream(dev) if dev.is_cuda else None

        if designs is None:
            rng = np.random.default_rng(cfg.seed)
            designs = [grammar.sample(rng=rng) for _ in range(E)]
        self.set_designs(np.arange(E), designs)

    # ---- designs ---------------------------------------------------------------------------
    @property
    def designs(self) -> list[Design]:
        return list(self.sim.model.designs)

    @property
    def packer(self):
        """Packs designs for this env's model (:class:`~nlimb.engine.model.DesignPacker`): its
        PackedRows may be handed to :meth:`set_designs`."""
        return self.sim.model.packer

    def set_designs(self, env_ids, designs, packed=()):
        """Swap the designs of ``env_ids`` in place; those envs restart their episodes.
        ``packed``: PackedRows of :attr:`packer` for some of them, made beforehand."""
        env_ids = np.asarray(env_ids, dtype=np.int32).reshape(-1)
        with self._on_stream():
            ids = self.sim.set_designs(env_ids, designs, packed)
            n = len(env_ids)
            wp.launch(scatter_env_values, dim=n, inputs=[ids, self._ones[:n], self.episode.force_reset],
                      device=self.device)
            self._reset_and_observe(use_done=False)
        self._sync_torch()

    # ---- reading the state ------------------------------------------------------------------
    @property
    def root_position(self) -> torch.Tensor:
        """Every env's root origin, (E, 3) [m]: a zero-copy view, overwritten by the next step."""
        return self._root_pos_t

    def body_poses(self, env_ids=None) -> BodyPoses:
        """World poses of the design bodies of ``env_ids`` (default: every env), copied to the host."""
        st, m = self.sim.state, self.sim.model
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        with self._on_stream():
            link_pos, link_rot, root_pos = st.link_pos.numpy(), st.link_rot.numpy(), st.root_pos.numpy()
            body_link, num_bodies = m.body_link.numpy()[:, ids], m.env_num_bodies.numpy()[ids]
        used = body_link >= 0  # [B, n]; padding slots read link 0 and are zeroed below
        links = np.where(used, body_link, 0)
        pos = np.where(used[..., None], link_pos[links, ids[None, :]], 0.0).transpose(1, 0, 2)
        rot = np.where(used[..., None], link_rot[links, ids[None, :]], 0.0).transpose(1, 0, 2)
        return BodyPoses(root_pos=root_pos[ids].copy(), pos=np.ascontiguousarray(pos, np.float32),
                         rot=np.ascontiguousarray(rot, np.float32), num_bodies=num_bodies.astype(np.int64))

    # ---- checkpoints -----------------------------------------------------------------------
    # A checkpoint keeps State's saved fields and all of EpisodeState; link poses, contacts and
    # observations are functions of them, recomputed on load.
    _EPISODE_FIELDS = tuple(f.name for f in fields(EpisodeState) if not f.metadata.get("derived"))
    _RETIRED_SIM_FIELDS = ("contact_anchor",)  # older checkpoints' friction anchors: the springs restart at rest
    # Verlet's memory, [0, ...] under the other integrators: a checkpoint of another integrator
    # (or from before it existed) leaves the reset's zeros, from which Verlet starts as after a reset.
    _INTEGRATOR_MEMORY = ("root_acc", "joint_qdd")

    def state_dict(self) -> dict:
        """Everything needed to continue bit-for-bit: designs, physics state, episode state.

        A design of this grammar is stored as its derivation, replayed on load: a training run
        checkpoints every iteration, and serialising thousands of morphologies each time cost
        seconds. Others (e.g. loaded from a file) are stored as design JSON. The derivations
        and the envs' design ids are one string each, and the arrays CPU tensors: torch.save
        runs a Python hook for every object it pickles, and thousands of strings and small numpy
        arrays made most of a checkpoint's serialisation, holding the GIL on the writer thread
        while the training loop waited for it (docs/PERFORMANCE.md)."""
        designs = self.designs
        unique = {d.id: d for d in designs}
        replayable = {i: d for i, d in unique.items() if d.derivation and d.grammar_fingerprint == self.grammar.fingerprint}
        # One "path<TAB>rule" line per step, rebuilt only when the designs in use change (at
        # resamples): building thousands of texts was most of a snapshot.
        if replayable.keys() != self._derivation_ids:
            self._derivation_ids = set(replayable)
            self._derivations_json = json.dumps(
                {i: "\n".join(f"{path}\t{rule}" for path, rule in d.derivation) for i, d in replayable.items()})
        return {
            "derivations": self._derivations_json,
            "designs": {i: d.to_json() for i, d in unique.items() if i not in replayable},
            "env_design": "\n".join(d.id for d in designs),
            "sim": {k: _host_copy(getattr(self.sim.state, k)) for k in State.saved_fields()},
            "env": {k: _host_copy(getattr(self.episode, k)) for k in self._EPISODE_FIELDS},
        }

    @staticmethod
    def state_design_ids(state: dict) -> list[str]:
        """The design id of every env of a :meth:`state_dict` (or of an older checkpoint's)."""
        ids = state["env_design"]
        return ids.split("\n") if isinstance(ids, str) else list(ids)

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` taken from an env of the same size and grammar (older
        checkpoints' plain dicts, lists and numpy arrays load too)."""
        derivations = state.get("derivations", {})
        if isinstance(derivations, str):
            derivations = json.loads(derivations)
        table = {i: Design.from_json(text) for i, text in state["designs"].items()}
        table |= {i: self._replay(i, text) for i, text in derivations.items()}
        designs = [table[i] for i in self.state_design_ids(state)]
        if len(designs) != self.num_envs:
            raise ValueError(f"checkpoint has {len(designs)} envs, this env has {self.num_envs}")
        saved = set(State.saved_fields())
        unknown = [k for k in state["sim"] if k not in saved and k not in self._RETIRED_SIM_FIELDS]
        unknown += [k for k in state["env"] if k not in self._EPISODE_FIELDS]
        if unknown:
            raise ValueError(f"checkpoint has state this env does not know: {', '.join(sorted(unknown))}")
        self.set_designs(np.arange(self.num_envs), designs)
        with self._on_stream():
            # A field missing from an older checkpoint keeps the reset's value; retired ones are dropped.
            for k, v in state["sim"].items():
                if k not in saved:
                    continue
                array, v = getattr(self.sim.state, k), np.asarray(v)
                if k in self._INTEGRATOR_MEMORY and v.shape[:array.ndim] != array.shape:
                    continue  # another integrator's memory
                array.assign(v)
            for k, v in state["env"].items():
                getattr(self.episode, k).assign(np.asarray(v))
            self.sim.forward_kinematics()
            self.observe()
        self._sync_torch()

    def _replay(self, design_id: str, derivation: str) -> Design:
        design = Design.from_derivation(self.grammar, [tuple(line.split("\t")) for line in derivation.splitlines()])
        if design.id != design_id:
            raise ValueError(f"design {design_id} of the checkpoint does not replay in grammar "
                             f"{self.grammar.name!r} (did the grammar or its parts change?)")
        return design

    # ---- stepping --------------------------------------------------------------------------
    def reset(self) -> dict[str, torch.Tensor]:
        """Restart every env's episode; returns the observation dict."""
        with self._on_stream():
            self.episode.force_reset.fill_(1)
            self._reset_and_observe(use_done=False)
        self._sync_torch()
        return self.obs

    def step(self, actions: torch.Tensor):
        """Apply ``actions`` (E, D) in [-1, 1] for one control step.

        Returns ``(obs, reward, done, timeout, info)``, all torch views on the env's device.
        """
        if actions is not self.actions:
            self.actions.copy_(actions)
        if self._stream is not None:
            self._stream.wait_stream(wp.stream_from_torch(torch.cuda.current_stream(self.torch_device)))
            if self.config.cuda_graph:
                if self._graph is None:
                    with wp.ScopedCapture(device=self.device, stream=self._stream) as capture:
                        self._control_step()
                    self._graph = capture.graph
                wp.capture_launch(self._graph, stream=self._stream)
            else:
                with wp.ScopedStream(self._stream):
                    self._control_step()
            self._sync_torch()
        else:
            self._control_step()
        return self.obs, self.reward_t, self.done_t, self.timeout_t, self.info

    def _sync_torch(self):
        if self._stream is not None:
            wp.stream_from_torch(torch.cuda.current_stream(self.torch_device)).wait_stream(self._stream)

    def _on_stream(self):
        return wp.ScopedStream(self._stream) if self._stream is not None else _NullContext()

    def _control_step(self):
        """The control step's stages, in order (captured as one CUDA graph on a GPU)."""
        m, d, ep, grid, task = self.sim.model, self.sim.state, self.episode, self.sim.grid, self.task
        physics_step(m, d, grid, self.config.sim)
        rewards(m, d, ep, grid, task)
        resets(m, d, ep, grid, task)
        observations(m, d, grid, task, self.obs_body, self.obs_geom, self.obs_dof, self.obs_global)
        sensing(d, grid, self.obs_terrain)

    def _reset_and_observe(self, use_done: bool = True):
        resets(self.sim.model, self.sim.state, self.episode, self.sim.grid, self.task, use_done)
        self.observe()

    def observe(self):
        """Write the observation arrays from the current state."""
        m, d, grid = self.sim.model, self.sim.state, self.sim.grid
        observations(m, d, grid, self.task, self.obs_body, self.obs_geom, self.obs_dof, self.obs_global)
        sensing(d, grid, self.obs_terrain)


class _NullContext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
