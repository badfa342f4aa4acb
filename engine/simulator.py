"""Batched simulation of different robots side by side on shared terrain.

A :class:`Simulator` owns the packed model, the reduced-coordinate state of every env and the
terrain bank, and advances all envs by one control step: ``substeps`` times contacts then
articulated dynamics. It knows nothing of rewards or learning (see :mod:`.env`).

Its state is a :class:`State` of Warp arrays, its designs a
:class:`~nlimb.engine.model.PackedModel`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields

import numpy as np
import warp as wp

from ..kernels import contact, dynamics, observation, reset, reward, scatter, sensing
from ..kernels.contact import ContactLaw, ContactOutputs, TerrainHeights, terrain_contacts, terrain_contacts_search
from ..kernels.dynamics import step_articulations
from .model import DEFAULT_SPHERE_SPACING, PackedModel, PaddedSizes
from .terrain import TerrainBank

INTEGRATORS = {"euler": dynamics.Integrator.SEMI_IMPLICIT_EULER, "rk4": dynamics.Integrator.RK4,
               "verlet": dynamics.Integrator.VERLET}
KERNEL_MODULES = (contact, dynamics, observation, reset, reward, scatter, sensing)
_loaded_on: set[str] = set()


def load_kernels(device) -> None:
    """Compile (or load from Warp's cache) every kernel module of the step at once, in threads.

    Warp would compile each module at its first launch, one after another, which with a cold
    cache is a large part of a start (docs/PERFORMANCE.md). In parallel the largest module,
    dynamics, sets the time. A no-op after the first call per device.
    """
    device = wp.get_device(device)
    if device.alias in _loaded_on:
        return
    modules = [wp.get_module(m.__name__) for m in KERNEL_MODULES]
    wp.force_load(device=device, modules=modules, max_workers=min(os.cpu_count() or 1, len(modules)))
    _loaded_on.add(device.alias)


@dataclass
class SimConfig:
    """Physics settings. Defaults come from the stability study in docs/STABILITY.md."""

    control_dt: float = 1.0 / 60.0  # s
    substeps: int = 6  # dt = 1/360 s: the fewest with no explosions at 1.5x the contact stiffness
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)  # m/s^2
    contact_stiffness: float = 4.0e4  # N/m per contact sphere: ~3 mm resting, ~27 mm p99.9 in impacts
    # Normal damping per sphere as a ratio of critical for the sphere's mass share, 2 zeta sqrt(k m_s)
    # (implicit, so any value is stable): 5 lands light and heavy links alike without rebound.
    contact_damping_ratio: float = 5.0
    friction_stiffness: float = 2.0e4  # N/m per sphere: the stick-slip anchor spring (0: viscous friction)
    friction_damping: float = 25.0  # N s/m per sphere, on the tangential velocity while sticking
    slip_velocity: float = 0.4  # m/s: viscous-friction regularisation (second corner face, or no anchors)
    terrain_friction: float = 1.0  # multiplies each part's friction coefficient
    limit_stiffness: float = 500.0  # N m/rad past a joint limit (implicit: stable at any value)
    limit_damping: float = 5.0  # N m s/rad past a joint limit (implicit)
    implicit_joints: bool = True  # joint damping, stiffness and limits linearly implicit
    # "euler": semi-implicit Euler with implicit joint and contact gains (stable with contacts and
    # limits: the default). "rk4": fourth order with every force explicit, for contact-free accuracy:
    # it conserves momentum and energy without the projection (docs/STABILITY.md). "verlet": second
    # order at about Euler's cost in flight (it too conserves a free, unactuated robot without the
    # projection), Euler wherever a contact pushes or a joint is past a limit. Under random full-gear
    # torques redrawn every control step, with the joints' damping and springs, its momentum drifts
    # no less than Euler's (more on the largest design), so the projection stays needed: not the default.
    integrator: str = "euler"
    conserve_momentum: bool = True  # project each substep onto momentum + external impulse
    sphere_spacing: float = DEFAULT_SPHERE_SPACING  # contact spheres per capsule, in radii

    @property
    def dt(self) -> float:
        return self.control_dt / self.substeps

    def contact_damping(self, sphere_mass: float) -> float:
        """Normal damping [N s/m] of a contact sphere of mass share ``sphere_mass`` [kg] (see kernels/contact.py)."""
        return 2.0 * self.contact_damping_ratio * (self.contact_stiffness * sphere_mass) ** 0.5

    def validate(self):
        problems = []
        if not self.control_dt > 0:
            problems.append(f"control_dt must be positive, got {self.control_dt}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            problems.append(f"substeps must be a positive integer, got {self.substeps}")
        for name in ("contact_stiffness", "contact_damping_ratio", "slip_velocity", "limit_stiffness", "limit_damping",
                     "terrain_friction", "sphere_spacing", "friction_stiffness", "friction_damping"):
            v = getattr(self, name)
            if not (v >= 0) or (name in ("slip_velocity", "sphere_spacing") and v == 0):
                problems.append(f"{name} must be {'positive' if name in ('slip_velocity', 'sphere_spacing') else 'non-negative'}, got {v}")
        if self.integrator not in INTEGRATORS:
            problems.append(f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if problems:
            raise ValueError("; ".join(problems))


def _saved():
    """A state field a checkpoint keeps."""
    return field(default=None, metadata=dict(derived=False))


def _derived():
    """A state field recomputed from the saved ones (forward kinematics, the contact kernel)."""
    return field(default=None, metadata=dict(derived=True))


@dataclass(eq=False)  # compared and hashed by identity, like the arrays it holds
class State:
    """Every env's physics state as Warp arrays (SI units), ``E`` envs, ``L`` link slots and
    ``S`` contact-sphere slots. Fields marked saved are what a checkpoint keeps; the others are
    functions of them, recomputed on load."""

    root_pos: wp.array = _saved()
    """Root origin in the world, [E] vec3 [m]."""
    root_rot: wp.array = _saved()
    """Root orientation, root axes to world, [E] quat (x, y, z, w)."""
    root_vel: wp.array = _saved()
    """Root twist in root coordinates, [E] spatial_vector (omega [rad/s], v [m/s]), v the root origin's velocity."""
    joint_q: wp.array = _saved()
    """Hinge angle of link l >= 1 (dof l - 1), [L, E] float [rad] (row 0 unused)."""
    joint_qd: wp.array = _saved()
    """Hinge speed of link l >= 1, [L, E] float [rad/s] (row 0 unused)."""
    env_status: wp.array = _saved()
    """Bits of :class:`~nlimb.kernels.dynamics.EnvStatus`, [E] int32 (0: healthy)."""
    root_acc: wp.array = _saved()
    """Root accelerations of the last two substeps (0: the latest), root coordinates, [2, E]
    spatial_vector ([rad/s^2], [m/s^2]): the Verlet integrator's memory (zero after a reset;
    [0, E] under the other integrators, which keep none)."""
    joint_qdd: wp.array = _saved()
    """Hinge accelerations of the last two substeps, [2, L, E] float [rad/s^2] (row 0 of L unused):
    the Verlet integrator's memory ([0, L, E] under the others)."""
    actions: wp.array = _saved()
    """Actions in [-1, 1] held over the control step, [E, max(D, 1)] float (times ``dof_gear``: torque)."""
    env_terrain: wp.array = _saved()
    """Terrain of the bank each env stands on, [E] int32."""
    env_fixed_base: wp.array = _saved()
    """Whether each env's root is fixed in the world, [E] int32 (0 or 1)."""
    contact_spring: wp.array = _saved()
    """Each sphere's stick-slip friction spring elongation, world, [S, E] vec3 [m]."""
    contact_anchored: wp.array = _saved()
    """Whether each sphere's friction spring is in use, [S, E] int32 (0 or 1)."""
    link_pos: wp.array = _derived()
    """Link origin in the world (forward kinematics), [L, E] vec3 [m]."""
    link_rot: wp.array = _derived()
    """Link orientation, link axes to world, [L, E] quat (x, y, z, w)."""
    link_vel: wp.array = _derived()
    """Link twist in world coordinates at the world origin, [L, E] spatial_vector (omega [rad/s], v [m/s])."""
    contact_force: wp.array = _derived()
    """Explicit part of each sphere's contact force, world, per substep, [S, E] vec3 [N]."""
    contact_point: wp.array = _derived()
    """Where that force acts, world, [S, E] vec3 [m]."""
    contact_gain: wp.array = _derived()
    """Gain of the contact force's implicit part (see kernels/contact.py), [S, E] mat33 [N s/m]."""
    contact_depth: wp.array = _derived()
    """Penetration depth of each sphere, [S, E] float [m] (0 out of contact)."""
    contact_path: wp.array = _derived()
    """The path each sphere's contact query took this substep, [S, E] int32: ``PATH_CLEAR``,
    ``PATH_LEVEL`` or ``PATH_SEARCH`` of :mod:`nlimb.kernels.contact`."""
    contact_search_queue: wp.array = _derived()
    """The spheres whose query took ``PATH_SEARCH`` this substep, as ``s * E + e``, in the first
    ``contact_search_count[0]`` entries, in no set order, [S * E] int32."""
    contact_search_count: wp.array = _derived()
    """How many spheres ``contact_search_queue`` holds, [1] int32."""
    contacts: ContactOutputs = _derived()
    """contact_spring ... contact_depth as one Warp struct: the same arrays."""
    links: dynamics.LinkPoses = _derived()
    """link_pos, link_rot and link_vel as one Warp struct: the same arrays."""
    reduced: dynamics.ReducedState = _derived()
    """The reduced-state fields above (root_pos ... joint_qdd) as one Warp struct: the same arrays."""
    scratch: dynamics.AbaScratch = _derived()
    """Work arrays of forward kinematics and the dynamics, [L, E] each (nothing kept between steps)."""
    rk_q: wp.array = _derived()
    """Runge-Kutta work: joint angles at the substep's start, [L, E] float [rad] ([L, 1] unless rk4)."""
    rk_qd: wp.array = _derived()
    """Joint speeds the ABA's velocity-product terms use: the Runge-Kutta stage's or Verlet's
    midpoint estimate, [L, E] float [rad/s] ([L, 1] under Euler, which uses joint_qd itself)."""
    rk_dq: wp.array = _derived()
    """Runge-Kutta work: weighted sum of the angle slopes, [L, E] float [rad/s] ([L, 1] unless rk4)."""
    rk_dqd: wp.array = _derived()
    """Runge-Kutta work: weighted sum of the speed slopes, [L, E] float [rad/s^2] ([L, 1] unless rk4)."""

    @classmethod
    def saved_fields(cls) -> list[str]:
        """Names of the fields a checkpoint keeps, in declaration order."""
        return [f.name for f in fields(cls) if not f.metadata["derived"]]


@dataclass(frozen=True)
class TerrainGrid:
    """The terrain bank on the device: what the contact, reward, reset and sensing kernels read."""

    heights: wp.array
    """Heights of every terrain of the bank, [K, nx, ny] float [m]; ``heights[k, i, j]`` is at
    world ``(origin + (i, j) * cell)``."""
    cell: float
    """Grid spacing [m]."""
    origin: wp.vec2
    """World xy of cell (0, 0) [m]."""
    top: wp.array
    """Each terrain's highest sample, [K] float [m]: a contact piece above it is clear."""


# ---- stages: each launches its kernel on the typed model and state ------------------------------
def forward_kinematics(m: PackedModel, d: State):
    """World link poses and twists (``d.link_*``) from the reduced state."""
    wp.launch(
        dynamics.forward_kinematics, dim=d.root_pos.shape[0],
        inputs=[m.articulation, d.reduced, d.scratch.v, d.scratch.Rw],
        outputs=[d.links],
        device=d.root_pos.device,
    )


def contacts(m: PackedModel, d: State, grid: TerrainGrid, opt: SimConfig):
    """Every contact sphere against its env's terrain: forces, gains and depths of one substep
    (the clear and level-ground spheres, then those that need the triangle search)."""
    law = ContactLaw()
    law.dt, law.stiffness, law.damping_ratio = float(opt.dt), opt.contact_stiffness, opt.contact_damping_ratio
    law.slip_velocity, law.terrain_friction = opt.slip_velocity, opt.terrain_friction
    law.friction_stiffness, law.friction_damping = opt.friction_stiffness, opt.friction_damping
    terrain = TerrainHeights()
    terrain.heights, terrain.top, terrain.cell, terrain.origin = grid.heights, grid.top, float(grid.cell), grid.origin
    model = [m.contact_spheres, terrain, d.env_terrain, law]
    d.contact_search_count.zero_()
    wp.launch(terrain_contacts, dim=d.contact_force.shape, device=d.root_pos.device,
              inputs=[*model, d.links], outputs=[d.contacts, d.contact_path, d.contact_search_queue, d.contact_search_count])
    wp.launch(terrain_contacts_search, dim=d.contact_force.shape, device=d.root_pos.device,
              inputs=[*model, d.links, d.contact_search_queue, d.contact_search_count], outputs=[d.contacts])


def articulation(m: PackedModel, d: State, opt: SimConfig, dt: float | None = None):
    """One substep of articulated dynamics under the held contact forces (``dt`` [s], default ``opt.dt``)."""
    wp.launch(
        step_articulations, dim=d.root_pos.shape[0],
        inputs=[m.articulation, wp.vec3(*opt.gravity), float(opt.dt if dt is None else dt), opt.limit_stiffness,
                opt.limit_damping, int(opt.implicit_joints), int(INTEGRATORS[opt.integrator]),
                int(opt.conserve_momentum),
                d.env_fixed_base, d.actions, d.contact_force, d.contact_point, d.contact_gain,
                d.reduced, d.scratch, d.rk_q, d.rk_qd, d.rk_dq, d.rk_dqd],
        outputs=[d.links],
        device=d.root_pos.device,
    )


def physics_step(m: PackedModel, d: State, grid: TerrainGrid, opt: SimConfig):
    """One control step: ``opt.substeps`` times contacts then articulated dynamics, actions held."""
    for _ in range(opt.substeps):
        contacts(m, d, grid, opt)
        articulation(m, d, opt)


class Simulator:
    """Envs of padded designs on a bank of terrains; ``step`` advances them by ``control_dt``."""

    def __init__(self, sizes: PaddedSizes, num_envs: int, terrain: TerrainBank, *, config: SimConfig | None = None, device=None,
                 host_pool=None):
        self.config = config or SimConfig()
        self.config.validate()
        self.device = wp.get_device(device)
        load_kernels(self.device)
        self.num_envs = num_envs
        self.sizes = sizes
        self.model = PackedModel(sizes, num_envs, self.device, sphere_spacing=self.config.sphere_spacing, host_pool=host_pool)
        self.terrain = terrain
        dev = self.device
        L, S, E = sizes.links, sizes.spheres, num_envs
        memory = 2 if self.config.integrator == "verlet" else 0
        def zeros(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=dev)
        heights = np.asarray(terrain.heights, np.float32)
        self.grid = TerrainGrid(wp.array(heights, dtype=float, device=dev), float(terrain.cell), wp.vec2(*terrain.origin),
                                wp.array(heights.reshape(terrain.count, -1).max(axis=1), dtype=float, device=dev))
        self.state = State(
            root_pos=zeros(E, wp.vec3),
            root_rot=wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (E, 1)), dtype=wp.quat, device=dev),
            root_vel=zeros(E, wp.spatial_vector),
            joint_q=zeros((L, E), float), joint_qd=zeros((L, E), float),
            env_status=zeros(E, wp.int32),
            # Verlet's memory: empty under the other integrators, so their checkpoints and resets
            # carry none of it
            root_acc=zeros((memory, E), wp.spatial_vector), joint_qdd=zeros((memory, L, E), float),
            actions=zeros((E, max(sizes.dofs, 1)), float),
            env_terrain=zeros(E, wp.int32), env_fixed_base=zeros(E, wp.int32),
            contact_spring=zeros((S, E), wp.vec3), contact_anchored=zeros((S, E), wp.int32),
            link_pos=zeros((L, E), wp.vec3), link_rot=zeros((L, E), wp.quat), link_vel=zeros((L, E), wp.spatial_vector),
            contact_force=zeros((S, E), wp.vec3), contact_point=zeros((S, E), wp.vec3),
            contact_gain=zeros((S, E), wp.mat33), contact_depth=zeros((S, E), float),
            contact_path=zeros((S, E), wp.int32),
            contact_search_queue=zeros(S * E, wp.int32), contact_search_count=zeros(1, wp.int32),
            scratch=dynamics.AbaScratch(),
            # Runge-Kutta work arrays: one column when the integrator has none (Verlet uses rk_qd)
            **{k: zeros((L, E if self.config.integrator == "rk4" else 1), float) for k in ("rk_q", "rk_dq", "rk_dqd")},
            rk_qd=zeros((L, E if self.config.integrator in ("rk4", "verlet") else 1), float),
        )
        for name, var in dynamics.AbaScratch.vars.items():
            setattr(self.state.scratch, name, zeros((L, E), var.type.dtype))
        self.state.reduced = dynamics.ReducedState()
        for name in dynamics.ReducedState.vars:
            setattr(self.state.reduced, name, getattr(self.state, name))
        self.state.links = dynamics.LinkPoses()
        for name in dynamics.LinkPoses.vars:
            setattr(self.state.links, name, getattr(self.state, f"link_{name}"))
        self.state.contacts = ContactOutputs()
        for name in ContactOutputs.vars:
            setattr(self.state.contacts, name, getattr(self.state, f"contact_{name}"))

    # ---- designs and state ----------------------------------------------------------------
    def set_designs(self, env_ids, designs, packed=()):
        """Swap the designs of ``env_ids`` in place (their state must be reset afterwards).
        Returns the env ids on the device (see :meth:`PackedModel.set_designs`)."""
        return self.model.set_designs(env_ids, designs, packed)

    def forward_kinematics(self):
        """Recompute world link poses and twists from the reduced state."""
        forward_kinematics(self.model, self.state)

    def contacts(self):
        """The contact stage alone (one substep's forces)."""
        contacts(self.model, self.state, self.grid, self.config)

    def dynamics(self, dt: float):
        """The articulated-dynamics stage alone, by ``dt`` [s]."""
        articulation(self.model, self.state, self.config, dt)

    def step(self):
        """Advance every env by one control step, holding ``state.actions`` for all substeps."""
        physics_step(self.model, self.state, self.grid, self.config)
