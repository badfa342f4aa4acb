"""Batched simulation of different robots side by side on shared terrain.

A :class:`Simulator` owns the packed model, the reduced-coordinate state of every env and the
terrain bank, and advances all envs by one control step: ``substeps`` times contacts then
articulated dynamics. It knows nothing of rewards or learning (see :mod:`.env`).

State (SI units), per env ``e``:

- ``root_pos[e]`` [m], ``root_rot[e]`` (quaternion x, y, z, w: root axes to world), and
  ``root_vel[e]``: the root's twist in root coordinates, (omega [rad/s], v [m/s]) with v the
  velocity of the root origin;
- ``joint_q[l, e]`` [rad] and ``joint_qd[l, e]`` [rad/s] for hinge link l >= 1 (dof l - 1);
- ``link_pos/link_rot/link_vel[l, e]``: world poses and world twists from forward kinematics;
- ``contact_spring[s, e]`` [m] and ``contact_anchored[s, e]``: each sphere's friction spring
  elongation (world) and whether it is in use (state, kept across substeps);
- per substep, from the contact kernel: ``contact_force[s, e]`` [N] (explicit part, world),
  ``contact_point[s, e]`` [m], ``contact_gain[s, e]`` [N s/m] (the implicit part's gain, see
  kernels/contact.py) and ``contact_depth[s, e]`` [m].
"""

from __future__ import annotations

import os
from dataclasses import dataclass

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
        self.terrain_heights = wp.array(terrain.heights, dtype=float, device=dev)
        self.terrain_origin = wp.vec2(*terrain.origin)
        self.env_terrain = zeros(E, wp.int32)
        self.env_fixed_base = zeros(E, wp.int32)
        # state
        self.root_pos = zeros(E, wp.vec3)
        self.root_rot = wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (E, 1)), dtype=wp.quat, device=dev)
        self.root_vel = zeros(E, wp.spatial_vector)
        self.joint_q = zeros((L, E), float)
        self.joint_qd = zeros((L, E), float)
        self.env_status = zeros(E, wp.int32)
        self.actions = zeros((E, max(sizes.dofs, 1)), float)
        self.link_pos = zeros((L, E), wp.vec3)
        self.link_rot = zeros((L, E), wp.quat)
        self.link_vel = zeros((L, E), wp.spatial_vector)
        self.contact_force = zeros((S, E), wp.vec3)
        self.contact_point = zeros((S, E), wp.vec3)
        self.contact_depth = zeros((S, E), float)
        self.contact_gain = zeros((S, E), wp.mat33)
        self.contact_spring = zeros((S, E), wp.vec3)  # stick-slip friction springs' elongation [m] (state)
        self.contact_anchored = zeros((S, E), wp.int32)  # whether each spring is in use (state)
        self._scratch = dict(
            R=zeros((L, E), wp.mat33), Rw=zeros((L, E), wp.mat33), xw=zeros((L, E), wp.vec3),
            v=zeros((L, E), wp.spatial_vector), c=zeros((L, E), wp.spatial_vector), IA=zeros((L, E), wp.spatial_matrix),
            pA=zeros((L, E), wp.spatial_vector), U=zeros((L, E), wp.spatial_vector), D=zeros((L, E), float),
            u=zeros((L, E), float), a=zeros((L, E), wp.spatial_vector), qdd=zeros((L, E), float),
        )
        self._articulation = dynamics.ArticulationModel()
        for name in dynamics.ArticulationModel.vars:
            setattr(self._articulation, name, getattr(self.model, name))
        self._aba_scratch = dynamics.AbaScratch()
        for name in dynamics.AbaScratch.vars:
            setattr(self._aba_scratch, name, self._scratch[name])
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
        m = self.model
        wp.launch(
            forward_kinematics, dim=self.num_envs,
            inputs=[m.link_parent, m.link_joint_pos, m.link_joint_rot, m.link_axis, m.env_num_links,
                    self.root_pos, self.root_rot, self.root_vel, self.joint_q, self.joint_qd,
                    self._scratch["v"], self._scratch["Rw"]],
            outputs=[self.link_pos, self.link_rot, self.link_vel],
            device=self.device,
        )

    # ---- stepping -------------------------------------------------------------------------
    def contacts(self):
        m, c = self.model, self.config
        wp.launch(
            terrain_contacts, dim=(self.sizes.spheres, self.num_envs),
            inputs=[m.sphere_link, m.sphere_from, m.sphere_to, m.sphere_radius, m.sphere_friction, m.sphere_mass, m.env_num_spheres,
                    self.terrain_heights, float(self.terrain.cell), self.terrain_origin, self.env_terrain,
                    float(c.dt), c.contact_stiffness, c.contact_damping_ratio, c.slip_velocity, c.terrain_friction,
                    c.friction_stiffness, c.friction_damping, self.link_pos, self.link_rot, self.link_vel],
            outputs=[self.contact_spring, self.contact_anchored, self.contact_force, self.contact_point,
                     self.contact_gain, self.contact_depth],
            device=self.device,
        )

    def dynamics(self, dt: float):
        c = self.config
        wp.launch(
            step_articulations, dim=self.num_envs,
            inputs=[self._articulation, wp.vec3(*c.gravity), float(dt), c.limit_stiffness, c.limit_damping, int(c.implicit_joints),
                    int(INTEGRATORS[c.integrator]), int(c.conserve_momentum), self.env_fixed_base,
                    self.actions, self.contact_force, self.contact_point, self.contact_gain,
                    self.root_pos, self.root_rot, self.root_vel, self.joint_q, self.joint_qd, self.env_status,
                    self._aba_scratch, *self._stages],
            outputs=[self.link_pos, self.link_rot, self.link_vel],
            device=self.device,
        )

    def step(self):
        """Advance every env by one control step, holding ``self.actions`` for all substeps."""
        dt = self.config.dt
        for _ in range(self.config.substeps):
            self.contacts()
            self.dynamics(dt)
