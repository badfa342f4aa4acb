"""The packed model: every env's design in arrays padded to the grammar's largest design.

Designs become *links*: link 0 is the floating root body, and every hinge is one link (a body
whose joint has k hinges is k links in series at its mount, the first k-1 massless; the body's
mass sits on its last link). Capsules become contact spheres along their axes.

Kernel arrays are slot-major, ``[slot, env]``, so a warp of threads (consecutive envs) reads
consecutive addresses; the learner's structure arrays are env-major, ``[env, slot]``.
:meth:`PackedModel.set_designs` writes the rows of the given envs in place: designs are
uploaded once into a device design table and gathered from there, so no other env's data
moves and nothing is rebuilt or recompiled.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np
import warp as wp

from ..grammar import Design, Grammar, Morphology, Sizes
from ..kernels.contact import ContactSpheres
from ..kernels.dynamics import ArticulationModel
from ..kernels.scatter import gather_env_columns, gather_env_values, scatter_env_rows, scatter_env_values
from ..workers import HostPool

#: Contact spheres along a capsule are at most this many radii apart.
DEFAULT_SPHERE_SPACING = 2.0


def capsule_sphere_count(length: float, radius: float, spacing: float = DEFAULT_SPHERE_SPACING) -> int:
    """Spheres that cover a capsule of cylinder ``length`` [m]: both ends plus evenly spaced ones."""
    return max(2, math.ceil(length / (spacing * radius) - 1e-9) + 1)


@dataclass(frozen=True)
class PaddedSizes:
    """Slot counts every env is padded to."""

    links: int
    bodies: int
    dofs: int
    geoms: int
    spheres: int

    @classmethod
    def for_grammar(cls, grammar: Grammar, sphere_spacing: float = DEFAULT_SPHERE_SPACING) -> "PaddedSizes":
        s: Sizes = grammar.max_sizes
        spheres = grammar.extreme_total(
            lambda p: sum(capsule_sphere_count(g.length, g.radius, sphere_spacing) for g in p.geoms), lambda j: 0
        )
        return cls(links=s.dofs + 1, bodies=s.bodies, dofs=s.dofs, geoms=s.geoms, spheres=spheres)

    @classmethod
    def for_designs(cls, designs, sphere_spacing: float = DEFAULT_SPHERE_SPACING) -> "PaddedSizes":
        packed = [pack_design(d.morphology if isinstance(d, Design) else d, None, sphere_spacing) for d in designs]
        return cls(
            links=max(p.num_links for p in packed), bodies=max(p.num_bodies for p in packed),
            dofs=max(p.num_links - 1 for p in packed), geoms=max(p.num_geoms for p in packed),
            spheres=max(p.num_spheres for p in packed),
        )


def _slot(kind: str, dtype, shape: tuple = (), pad=0.0):
    """A slot-major model field, ``[slot, env]``: ``shape`` is the numpy shape of one slot's
    value, ``pad`` fills the slots a design does not use."""
    return field(default=None, metadata=dict(layout="slot", kind=kind, dtype=dtype, shape=shape, pad=pad))


def _per_env(dtype):
    """A model field of one value per env, ``[env]``."""
    return field(default=None, metadata=dict(layout="env", dtype=dtype))


def _structure(kind: str, dtype, pad):
    """An env-major field of the learner's structure arrays, ``[env, slot]``."""
    return field(default=None, metadata=dict(layout="structure", kind=kind, dtype=dtype, pad=pad))


@dataclass(eq=False)  # compared and hashed by identity, like the arrays it holds
class Model:
    """Every env's design, as Warp arrays padded to :class:`PaddedSizes` (SI units).

    ``L``, ``B``, ``G``, ``S`` and ``D`` are the padded link, body, geom, sphere and dof slot
    counts and ``E`` the number of envs. Link ``l >= 1`` is hinge dof ``l - 1``, so the
    ``dof_*`` fields are per link (link 0, the root, has zeros). Slots past a design's own
    counts hold the padding (``-1`` for indices, else zero).
    """

    # Links, [L, E]
    link_parent: wp.array = _slot("links", wp.int32, pad=-1)
    """Parent link index, [L, E] int32 (-1 for the root)."""
    link_joint_pos: wp.array = _slot("links", wp.vec3, (3,))
    """Hinge position in the parent link's frame, [L, E] vec3 [m]."""
    link_joint_rot: wp.array = _slot("links", wp.quat, (4,))
    """Rest rotation of the link's frame in its parent's, [L, E] quat (x, y, z, w)."""
    link_axis: wp.array = _slot("links", wp.vec3, (3,))
    """Hinge axis in the link's frame, unit, [L, E] vec3 (zero for the root)."""
    link_mass: wp.array = _slot("links", wp.float32)
    """Mass, [L, E] float [kg] (zero for the massless links of a multi-hinge joint)."""
    link_com: wp.array = _slot("links", wp.vec3, (3,))
    """Centre of mass in the link's frame, [L, E] vec3 [m]."""
    link_inertia: wp.array = _slot("links", wp.mat33, (3, 3))
    """Inertia about the centre of mass in the link's frame, [L, E] mat33 [kg m^2]."""
    link_body: wp.array = _slot("links", wp.int32, pad=-1)
    """Design body the link belongs to, [L, E] int32."""
    dof_lower: wp.array = _slot("links", wp.float32)
    """Lower joint limit, [L, E] float [rad]."""
    dof_upper: wp.array = _slot("links", wp.float32)
    """Upper joint limit, [L, E] float [rad]."""
    dof_gear: wp.array = _slot("links", wp.float32)
    """Torque at action 1, [L, E] float [N m]."""
    dof_damping: wp.array = _slot("links", wp.float32)
    """Joint damping, [L, E] float [N m s/rad]."""
    dof_armature: wp.array = _slot("links", wp.float32)
    """Rotor inertia added on the joint's diagonal, [L, E] float [kg m^2]."""
    dof_stiffness: wp.array = _slot("links", wp.float32)
    """Joint spring towards q = 0, [L, E] float [N m/rad]."""
    dof_velocity_limit: wp.array = _slot("links", wp.float32)
    """Speed at or past which the drive gives no torque in the direction of motion, [L, E] float [rad/s]."""
    # Bodies, [B, E]
    body_link: wp.array = _slot("bodies", wp.int32, pad=-1)
    """Link carrying the body's mass (its last hinge's link; 0 for the root), [B, E] int32."""
    # Capsule geoms, [G, E]
    geom_link: wp.array = _slot("geoms", wp.int32, pad=-1)
    """Link the capsule is fixed to, [G, E] int32."""
    geom_from: wp.array = _slot("geoms", wp.vec3, (3,))
    """First end of the capsule's segment in the link's frame, [G, E] vec3 [m]."""
    geom_to: wp.array = _slot("geoms", wp.vec3, (3,))
    """Second end of the capsule's segment in the link's frame, [G, E] vec3 [m]."""
    geom_radius: wp.array = _slot("geoms", wp.float32)
    """Capsule radius, [G, E] float [m]."""
    geom_density: wp.array = _slot("geoms", wp.float32)
    """Capsule density, [G, E] float [kg/m^3]."""
    geom_friction: wp.array = _slot("geoms", wp.float32)
    """Coulomb friction coefficient, [G, E] float."""
    # Contact spheres along the capsules, [S, E]
    sphere_link: wp.array = _slot("spheres", wp.int32, pad=-1)
    """Link the sphere is fixed to, [S, E] int32."""
    sphere_pos: wp.array = _slot("spheres", wp.vec3, (3,))
    """Sphere centre in the link's frame, [S, E] vec3 [m]."""
    sphere_from: wp.array = _slot("spheres", wp.vec3, (3,))
    """Start of the piece of the capsule's segment the sphere covers, link frame, [S, E] vec3 [m]:
    halfway to its neighbours, so the pieces tile the segment and contact is exact between spheres."""
    sphere_to: wp.array = _slot("spheres", wp.vec3, (3,))
    """End of that piece, link frame, [S, E] vec3 [m]."""
    sphere_radius: wp.array = _slot("spheres", wp.float32)
    """Sphere (capsule) radius, [S, E] float [m]."""
    sphere_friction: wp.array = _slot("spheres", wp.float32)
    """Coulomb friction coefficient of the sphere's capsule, [S, E] float."""
    sphere_mass: wp.array = _slot("spheres", wp.float32)
    """The link's mass over its spheres, [S, E] float [kg]: the mass the contact damping is critical for."""
    # Per env, [E]
    env_num_links: wp.array = _per_env(wp.int32)
    """Links the env's design uses, [E] int32."""
    env_num_bodies: wp.array = _per_env(wp.int32)
    """Bodies of the env's design, [E] int32."""
    env_num_dofs: wp.array = _per_env(wp.int32)
    """Hinge dofs of the env's design, [E] int32."""
    env_num_geoms: wp.array = _per_env(wp.int32)
    """Capsules of the env's design, [E] int32."""
    env_num_spheres: wp.array = _per_env(wp.int32)
    """Contact spheres of the env's design, [E] int32."""
    env_rest_height: wp.array = _per_env(wp.float32)
    """Root height above the ground at which the design stands at rest, [E] float [m]."""
    env_total_mass: wp.array = _per_env(wp.float32)
    """Design mass, [E] float [kg]."""
    # The learner's view of each design's structure, env-major, [E, slot]
    body_parent: wp.array = _structure("bodies", wp.int32, -1)
    """Parent body, [E, B] int32 (-1 for the root and padding)."""
    geom_body: wp.array = _structure("geoms", wp.int32, -1)
    """Body each capsule belongs to, [E, G] int32."""
    dof_body: wp.array = _structure("dofs", wp.int32, -1)
    """Body each dof moves, [E, D] int32."""
    body_mask: wp.array = _structure("bodies", wp.bool, False)
    """Which body slots the design uses, [E, B] bool."""
    geom_mask: wp.array = _structure("geoms", wp.bool, False)
    """Which geom slots the design uses, [E, G] bool."""
    dof_mask: wp.array = _structure("dofs", wp.bool, False)
    """Which dof slots the design uses, [E, D] bool."""


def _model_fields(layout: str) -> dict:
    return {f.name: f.metadata for f in fields(Model) if f.metadata["layout"] == layout}


# Tables of the Model's fields by layout, from their metadata.
#: slot-major fields: name -> (warp dtype, numpy per-slot shape, padding value)
SLOT_FIELDS = {k: (m["dtype"], m["shape"], m["pad"]) for k, m in _model_fields("slot").items()}
#: slot-major fields: name -> slot kind ("links", "bodies", "geoms" or "spheres")
SLOT_KIND = {k: m["kind"] for k, m in _model_fields("slot").items()}
#: per-env fields: name -> warp dtype
ENV_FIELDS = {k: m["dtype"] for k, m in _model_fields("env").items()}
#: env-major structure fields: name -> (warp dtype, slot kind, padding value)
STRUCTURE_FIELDS = {k: (m["dtype"], m["kind"], m["pad"]) for k, m in _model_fields("structure").items()}
LINK_FIELDS = {k: v for k, v in SLOT_FIELDS.items() if SLOT_KIND[k] == "links"}
SPHERE_FIELDS = {k: v for k, v in SLOT_FIELDS.items() if SLOT_KIND[k] == "spheres"}


@dataclass
class PackedDesign:
    """One design as unpadded per-slot numpy arrays (see the module docstring)."""

    arrays: dict[str, np.ndarray]
    num_links: int
    num_bodies: int
    num_geoms: int
    num_spheres: int
    rest_height: float
    total_mass: float


def pack_design(m: Morphology, sizes: PaddedSizes | None = None, sphere_spacing: float = DEFAULT_SPHERE_SPACING) -> PackedDesign:
    """Turn a morphology into link, body, geom and sphere rows (padded when ``sizes`` is given)."""
    B = m.num_bodies
    body_link = np.zeros(B, np.int32)
    link_rows = {k: [] for k in LINK_FIELDS}

    def add_link(parent, pos, quat, axis, body, mass, com, inertia, dof):
        link_rows["link_parent"].append(parent)
        link_rows["link_joint_pos"].append(pos)
        link_rows["link_joint_rot"].append(quat)
        link_rows["link_axis"].append(axis)
        link_rows["link_body"].append(body)
        link_rows["link_mass"].append(mass)
        link_rows["link_com"].append(com)
        link_rows["link_inertia"].append(inertia)
        for name in ("lower", "upper", "gear", "damping", "armature", "stiffness", "velocity_limit"):
            link_rows[f"dof_{name}"].append(0.0 if dof is None else getattr(m, f"dof_{name}")[dof])
        return len(link_rows["link_parent"]) - 1

    identity = np.array([0.0, 0.0, 0.0, 1.0])
    body_link[0] = add_link(-1, np.zeros(3), identity, np.zeros(3), 0, m.body_mass[0], m.body_com[0], m.body_inertia[0], None)
    for b in range(1, B):
        dofs = m.body_dofs(b)
        parent = body_link[m.body_parent[b]]
        for k, d in enumerate(dofs):
            last = k == len(dofs) - 1
            parent = add_link(
                parent,
                m.body_joint_pos[b] if k == 0 else np.zeros(3),
                m.body_joint_quat[b] if k == 0 else identity,
                m.dof_axis[d],
                b,
                m.body_mass[b] if last else 0.0,
                m.body_com[b] if last else np.zeros(3),
                m.body_inertia[b] if last else np.zeros((3, 3)),
                d,
            )
        body_link[b] = parent

    geom_link = body_link[m.geom_body]
    sphere_rows = {k: [] for k in SPHERE_FIELDS}
    for g in range(m.num_geoms):
        a, b_, r = m.geom_from[g], m.geom_to[g], m.geom_radius[g]
        count = capsule_sphere_count(float(np.linalg.norm(b_ - a)), r, sphere_spacing)
        ts = np.linspace(0.0, 1.0, count)
        half = 0.5 / (count - 1)
        for t in ts:
            sphere_rows["sphere_link"].append(geom_link[g])
            sphere_rows["sphere_pos"].append(a + t * (b_ - a))
            sphere_rows["sphere_from"].append(a + max(t - half, 0.0) * (b_ - a))
            sphere_rows["sphere_to"].append(a + min(t + half, 1.0) * (b_ - a))
            sphere_rows["sphere_radius"].append(r)
            sphere_rows["sphere_friction"].append(m.geom_friction[g])

    # Each sphere's share of its link's mass: the mass its contact damping is critical for.
    links = np.asarray(sphere_rows["sphere_link"], dtype=int)
    per_link = np.bincount(links, minlength=len(link_rows["link_mass"]))
    sphere_rows["sphere_mass"] = np.asarray(link_rows["link_mass"], dtype=float)[links] / np.maximum(per_link[links], 1)

    arrays = {k: np.asarray(v) for k, v in link_rows.items()}
    arrays["body_link"] = body_link
    arrays.update(geom_link=geom_link, geom_from=m.geom_from, geom_to=m.geom_to, geom_radius=m.geom_radius,
                  geom_density=m.geom_density, geom_friction=m.geom_friction)
    arrays.update({k: np.asarray(v) for k, v in sphere_rows.items()})
    arrays.update(body_parent=m.body_parent, geom_body=m.geom_body, dof_body=m.dof_body,
                  body_mask=np.ones(B, bool), geom_mask=np.ones(m.num_geoms, bool), dof_mask=np.ones(m.num_dofs, bool))
    packed = PackedDesign(arrays, len(link_rows["link_parent"]), B, m.num_geoms, len(sphere_rows["sphere_link"]),
                          m.rest_root_height, m.total_mass)
    if sizes is not None:
        packed.arrays = _pad(packed, sizes)
    return packed


@dataclass
class PackedRows:
    """Designs packed and padded, stacked field by field: ``arrays[name]`` is (n, slots, ...)
    and ``per_design[name]`` (n,), in the order of ``ids``.

    Worker processes return these rather than a list of :class:`PackedDesign`: one pickle of
    a few dozen arrays instead of a few dozen small arrays per design, which at 8192 designs
    took longer in the main process than packing them there (docs/PERFORMANCE.md).
    """

    ids: list[str]
    arrays: dict[str, np.ndarray]
    per_design: dict[str, np.ndarray]
    packer: "DesignPacker | None" = None  # what made them: rows fit only a model of its sizes

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def stack(cls, ids: list[str], packed: list[PackedDesign], packer: "DesignPacker | None" = None) -> "PackedRows":
        if not packed:
            return cls([], {}, {}, packer)
        names = list(SLOT_FIELDS) + list(STRUCTURE_FIELDS)
        per_design = {
            "env_num_links": [p.num_links for p in packed], "env_num_bodies": [p.num_bodies for p in packed],
            "env_num_dofs": [p.num_links - 1 for p in packed], "env_num_geoms": [p.num_geoms for p in packed],
            "env_num_spheres": [p.num_spheres for p in packed], "env_rest_height": [p.rest_height for p in packed],
            "env_total_mass": [p.total_mass for p in packed],
        }
        return cls(list(ids), {n: np.stack([p.arrays[n] for p in packed]) for n in names},
                   {n: np.asarray(v) for n, v in per_design.items()}, packer)

    @classmethod
    def concat(cls, parts: list["PackedRows"]) -> "PackedRows":
        parts = [p for p in parts if len(p)]
        if len({p.packer for p in parts}) > 1:
            raise ValueError("cannot concatenate rows packed for different models")
        if len(parts) <= 1:
            return parts[0] if parts else cls([], {}, {})
        return cls([i for p in parts for i in p.ids],
                   {n: np.concatenate([p.arrays[n] for p in parts]) for n in parts[0].arrays},
                   {n: np.concatenate([p.per_design[n] for p in parts]) for n in parts[0].per_design},
                   parts[0].packer)

    def take(self, index) -> "PackedRows":
        index = np.asarray(index, dtype=np.int64)
        if len(index) == len(self) and np.array_equal(index, np.arange(len(self))):
            return self  # all of them, in order (a resample's usual case): no copy
        return PackedRows([self.ids[i] for i in index.tolist()], {n: a[index] for n, a in self.arrays.items()},
                          {n: a[index] for n, a in self.per_design.items()}, self.packer)


@dataclass(frozen=True)
class DesignPacker:
    """Packs designs for a model of ``sizes`` (a picklable callable, for
    :class:`nlimb.workers.HostPool` workers, which may run it right after building them)."""

    sizes: PaddedSizes
    sphere_spacing: float = DEFAULT_SPHERE_SPACING

    def __call__(self, designs: list[Design]) -> PackedRows:
        return PackedRows.stack([d.id for d in designs],
                                [pack_design(d.morphology, self.sizes, self.sphere_spacing) for d in designs], self)


def _pad(p: PackedDesign, sizes: PaddedSizes) -> dict[str, np.ndarray]:
    count = {"links": sizes.links, "bodies": sizes.bodies, "geoms": sizes.geoms, "spheres": sizes.spheres, "dofs": sizes.dofs}
    out = {}
    for name, arr in p.arrays.items():
        if name in SLOT_FIELDS:
            dtype, shape, fill = SLOT_FIELDS[name]
            n = count[SLOT_KIND[name]]
        else:
            dtype, kind, fill = STRUCTURE_FIELDS[name]
            shape, n = (), count[kind]
        if len(arr) > n:
            raise ValueError(f"design does not fit the padded model: {len(arr)} > {n} {name} slots")
        np_dtype = np.int32 if dtype == wp.int32 else bool if dtype == wp.bool else np.float32
        padded = np.full((n,) + shape, fill, np_dtype)
        padded[: len(arr)] = np.asarray(arr).reshape((len(arr),) + shape)
        out[name] = padded
    return out


class PackedModel(Model):
    """The :class:`Model` of ``num_envs`` envs on one device, padded to ``sizes``, with the
    design table its rows are gathered from.

    Packed designs live in a device-resident design table of ``table_size`` rows, indexed by
    design id (least recently used rows are recycled). :meth:`set_designs` uploads only the
    designs the table lacks, then gathers table rows into the envs' slots on the device.
    """

    def __init__(self, sizes: PaddedSizes, num_envs: int, device=None, *, sphere_spacing: float = DEFAULT_SPHERE_SPACING,
                 table_size: int | None = None, host_pool: HostPool | None = None):
        self.sizes = sizes
        self.num_envs = num_envs
        self.device = wp.get_device(device)
        self.sphere_spacing = sphere_spacing
        self.table_size = int(table_size or min(max(2 * num_envs, 1024), 65536))
        self._slot_of: OrderedDict[str, int] = OrderedDict()  # design id -> table row, LRU order
        self._free = list(range(self.table_size - 1, -1, -1))
        self._count = {"links": sizes.links, "bodies": sizes.bodies, "geoms": sizes.geoms, "spheres": sizes.spheres,
                       "dofs": sizes.dofs}
        dev, C = self.device, self.table_size
        self._table: dict[str, wp.array] = {}
        for name, (dtype, _, _) in SLOT_FIELDS.items():
            n = self._count[SLOT_KIND[name]]
            setattr(self, name, wp.zeros((n, num_envs), dtype=dtype, device=dev))
            self._table[name] = wp.zeros((C, n), dtype=dtype, device=dev)
        for name, dtype in ENV_FIELDS.items():
            setattr(self, name, wp.zeros(num_envs, dtype=dtype, device=dev))
            self._table[name] = wp.zeros(C, dtype=dtype, device=dev)
        for name, (dtype, kind, _) in STRUCTURE_FIELDS.items():
            setattr(self, name, wp.zeros((num_envs, self._count[kind]), dtype=dtype, device=dev))
            self._table[name] = wp.zeros((C, self._count[kind]), dtype=dtype, device=dev)
        #: The fields the dynamics kernel reads, as one Warp struct (the same arrays).
        self.articulation = ArticulationModel()
        for name in ArticulationModel.vars:
            setattr(self.articulation, name, getattr(self, name))
        #: The fields the contact kernels read, as one Warp struct (the same arrays).
        self.contact_spheres = ContactSpheres()
        for name in ContactSpheres.vars:
            setattr(self.contact_spheres, name, getattr(self, name))
        self.designs: list[Design | None] = [None] * num_envs
        self.host_pool = host_pool or HostPool(0)  # packs designs off the main process where given workers
        self.packer = DesignPacker(sizes, sphere_spacing)
        # set_designs' index buffers and its gathers, recorded once: replaying a recorded launch
        # skips Warp's argument packing, most of a swap's host time with ~40 launches.
        self._swap_ids = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        self._swap_slots = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        # (Fields with no slots, e.g. dofs of a grammar of rigid bodies, have nothing to gather.)
        self._gathers = [self._record_gather(name, table) for name, table in self._table.items() if table.size]

    def _record_gather(self, name: str, table: wp.array) -> tuple[wp.Launch, int | None]:
        """A recorded gather of table rows into the envs' slots, and its column count."""
        dst = getattr(self, name)
        if name in ENV_FIELDS:
            kernel, dim, columns = gather_env_values, (self.num_envs,), None
        else:
            kernel, columns = gather_env_columns, table.shape[1]
            dim = (columns, self.num_envs)
            if name in STRUCTURE_FIELDS:
                dst = dst.transpose()  # env-major: its transposed view has the envs as columns
        launch = wp.launch(kernel, dim=dim, inputs=[table, self._swap_slots, self._swap_ids, dst],
                           device=self.device, record_cmd=True)
        return launch, columns

    @property
    def arrays(self) -> dict[str, wp.array]:
        """The :class:`Model` fields by name, in declaration order."""
        return {f.name: getattr(self, f.name) for f in fields(Model)}

    def _table_slots(self, designs: list[Design], packed: Sequence[PackedRows] = ()) -> np.ndarray:
        """Table rows holding ``designs``, uploading the ones not there yet (their rows taken
        from ``packed``, PackedRows, where it has them, else packed here)."""
        wanted = {d.id: d for d in designs}
        packed = [rows for rows in packed if len(rows)]
        if any(rows.packer != self.packer for rows in packed):  # checked before anything is evicted
            raise ValueError(f"rows packed for another model were given; this one packs with {self.packer}")
        if len(wanted) > self.table_size:
            raise ValueError(f"{len(wanted)} distinct designs in one call exceed the design table ({self.table_size} rows)")
        for design_id in wanted:
            if design_id in self._slot_of:
                self._slot_of.move_to_end(design_id)
        missing = [d for i, d in wanted.items() if i not in self._slot_of]
        if missing:
            while len(self._free) < len(missing):
                victim = next(i for i in self._slot_of if i not in wanted)
                self._free.append(self._slot_of.pop(victim))
            given = PackedRows.concat(packed)
            row_of = {i: r for r, i in enumerate(given.ids)}
            have = [row_of[d.id] for d in missing if d.id in row_of]
            rest = [d for d in missing if d.id not in row_of]
            packed_here = self.host_pool.map_batches(self.packer, rest) if rest else []
            rows = PackedRows.concat([given.take(have), *packed_here])
            slots = self._free[::-1][: len(rows)]  # the rows pop() hands out next
            self._upload(rows, np.asarray(slots, np.int32))  # first: a refused upload claims no slots
            for design_id in rows.ids:
                self._slot_of[design_id] = self._free.pop()
        return np.fromiter((self._slot_of[d.id] for d in designs), np.int32, len(designs))

    def _upload(self, rows: PackedRows, slots: np.ndarray):
        dev, n = self.device, len(rows)
        ids = wp.array(slots, dtype=wp.int32, device=dev)
        for name in list(SLOT_FIELDS) + list(STRUCTURE_FIELDS):
            table = self._table[name]
            src = wp.array(rows.arrays[name], dtype=table.dtype, device=dev)
            wp.launch(scatter_env_rows, dim=(table.shape[1], n), inputs=[ids, src, table], device=dev)
        for name, values in rows.per_design.items():
            table = self._table[name]
            src = wp.array(values, dtype=table.dtype, device=dev)
            wp.launch(scatter_env_values, dim=n, inputs=[ids, src, table], device=dev)

    def set_designs(self, env_ids, designs, packed: Sequence[PackedRows] = ()) -> wp.array:
        """Write ``designs[i]`` into env ``env_ids[i]``, in place, on the device. Returns the
        env ids as a device array, valid until the next call. ``packed``: PackedRows of
        :attr:`packer` made beforehand (e.g. by the workers that built the designs)."""
        env_ids = np.asarray(env_ids, dtype=np.int32).reshape(-1)
        designs = list(designs)
        if len(designs) != len(env_ids):
            raise ValueError(f"{len(env_ids)} env ids but {len(designs)} designs")
        if len(env_ids) == 0:
            return self._swap_ids[:0]
        if env_ids.min() < 0 or env_ids.max() >= self.num_envs:
            raise IndexError(f"env ids must be in 0..{self.num_envs - 1}")
        if len(np.unique(env_ids)) != len(env_ids):
            raise ValueError("env ids must be unique")
        n = len(env_ids)
        # The first n entries of the index buffers; the gathers run over those only.
        self._swap_slots[:n].assign(self._table_slots(designs, packed))
        self._swap_ids[:n].assign(env_ids)
        for launch, columns in self._gathers:
            launch.set_dim(n if columns is None else (columns, n))
            launch.launch()
        for i, d in zip(env_ids.tolist(), designs):
            self.designs[i] = d
        return self._swap_ids[:n]
