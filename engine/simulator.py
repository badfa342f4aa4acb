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
from ..kernels.contact import terrain_contacts
from ..kernels.dynamics import forward_kinematics, step_articulations
from .model import DEFAULT_SPHERE_SPACING, PackedModel, PaddedSizes
from .terrain import TerrainBank

INTEGRATORS = {"euler": dynamics.Integrator.SEMI_IMPLICIT_EULER, "rk4": dynamics.Integrator.RK4}
KERNEL_MODULES = (contact, dynamics, observation, reset, reward, scatter, sensing)
_loaded_on: set[str] = set()


def load_kernels(device) -> None:
    """Compile (or load from Warp's cache) every kernel module of the step at once, in threads.

    Warp would compile each module at its first launch, one after another: with a cold cache,
    ~50 s of a fresh H200 machine's start, and 13.7 s of an 8-env CPU start here (8.8 s with
    two threads). In parallel the largest module, dynamics, sets the time. A no-op after the
    first call per device.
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
    # it conserves momentum and energy without the projection (docs/STABILITY.md).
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

    @classmethod
    def saved_fields(cls) -> list[str]:
        """Names of the fields a checkpoint keeps, in declaration order."""
        return [f.name for f in fields(cls) if not f.metadata["derived"]]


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
        zeros = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)
        #: The terrain bank's heights, [terrain, x cell, y cell] float [m], and the world xy [m] of cell (0, 0).
        self.terrain_heights = wp.array(terrain.heights, dtype=float, device=dev)
        self.terrain_origin = wp.vec2(*terrain.origin)
        self.state = State(
            root_pos=zeros(E, wp.vec3),
            root_rot=wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (E, 1)), dtype=wp.quat, device=dev),
            root_vel=zeros(E, wp.spatial_vector),
            joint_q=zeros((L, E), float), joint_qd=zeros((L, E), float),
            env_status=zeros(E, wp.int32),
            actions=zeros((E, max(sizes.dofs, 1)), float),
            env_terrain=zeros(E, wp.int32), env_fixed_base=zeros(E, wp.int32),
            contact_spring=zeros((S, E), wp.vec3), contact_anchored=zeros((S, E), wp.int32),
            link_pos=zeros((L, E), wp.vec3), link_rot=zeros((L, E), wp.quat), link_vel=zeros((L, E), wp.spatial_vector),
            contact_force=zeros((S, E), wp.vec3), contact_point=zeros((S, E), wp.vec3),
            contact_gain=zeros((S, E), wp.mat33), contact_depth=zeros((S, E), float),
        )
        self._articulation = dynamics.ArticulationModel()
        for name in dynamics.ArticulationModel.vars:
            setattr(self._articulation, name, getattr(self.model, name))
        #: Work arrays of forward kinematics and the dynamics, [link, env] (no state between steps).
        self.scratch = dynamics.AbaScratch()
        for name, var in dynamics.AbaScratch.vars.items():
            setattr(self.scratch, name, zeros((L, E), var.type.dtype))
        # Runge-Kutta stages: [link, env] (one column when the integrator has none)
        stage_envs = E if self.config.integrator == "rk4" else 1
        self._stages = [zeros((L, stage_envs), float) for _ in range(4)]

    # ---- designs and state ----------------------------------------------------------------
    def set_designs(self, env_ids, designs, packed=()):
        """Swap the designs of ``env_ids`` in place (their state must be reset afterwards).
        Returns the env ids on the device (see :meth:`PackedModel.set_designs`)."""
        return self.model.set_designs(env_ids, designs, packed)

    def forward_kinematics(self):
        """Recompute world link poses and twists from the reduced state."""
        m, st = self.model, self.state
        wp.launch(
            forward_kinematics, dim=self.num_envs,
            inputs=[m.link_parent, m.link_joint_pos, m.link_joint_rot, m.link_axis, m.env_num_links,
                    st.root_pos, st.root_rot, st.root_vel, st.joint_q, st.joint_qd,
                    self.scratch.v, self.scratch.Rw],
            outputs=[st.link_pos, st.link_rot, st.link_vel],
            device=self.device,
        )

    # ---- stepping -------------------------------------------------------------------------
    def contacts(self):
        m, c, st = self.model, self.config, self.state
        wp.launch(
            terrain_contacts, dim=(self.sizes.spheres, self.num_envs),
            inputs=[m.sphere_link, m.sphere_from, m.sphere_to, m.sphere_radius, m.sphere_friction, m.sphere_mass, m.env_num_spheres,
                    self.terrain_heights, float(self.terrain.cell), self.terrain_origin, st.env_terrain,
                    float(c.dt), c.contact_stiffness, c.contact_damping_ratio, c.slip_velocity, c.terrain_friction,
                    c.friction_stiffness, c.friction_damping, st.link_pos, st.link_rot, st.link_vel],
            outputs=[st.contact_spring, st.contact_anchored, st.contact_force, st.contact_point,
                     st.contact_gain, st.contact_depth],
            device=self.device,
        )

    def dynamics(self, dt: float):
        c, st = self.config, self.state
        wp.launch(
            step_articulations, dim=self.num_envs,
            inputs=[self._articulation, wp.vec3(*c.gravity), float(dt), c.limit_stiffness, c.limit_damping, int(c.implicit_joints),
                    int(INTEGRATORS[c.integrator]), int(c.conserve_momentum), st.env_fixed_base,
                    st.actions, st.contact_force, st.contact_point, st.contact_gain,
                    st.root_pos, st.root_rot, st.root_vel, st.joint_q, st.joint_qd, st.env_status,
                    self.scratch, *self._stages],
            outputs=[st.link_pos, st.link_rot, st.link_vel],
            device=self.device,
        )

    def step(self):
        """Advance every env by one control step, holding ``state.actions`` for all substeps."""
        dt = self.config.dt
        for _ in range(self.config.substeps):
            self.contacts()
            self.dynamics(dt)
