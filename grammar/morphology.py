"""The design compiler: a complete graph becomes a morphology of rigid bodies, capsules and hinges.

Conventions (SI units; quaternions are (x, y, z, w)):

- Bodies are in depth-first order; ``body_parent[0] == -1`` is the root (a floating base).
  A mirrored edge yields the original subtree, then its mirror image.
- A body's frame is its parent mount's frame at q = 0: ``body_joint_pos``/``body_joint_quat``
  place it in the parent body's frame. Geoms, COM and inertia are in the body's own frame.
- A joint is one or more hinges in series at the mount. ``dof_axis`` of a body's k-th hinge is
  in the frame left by hinges 0..k-1 (the body frame for k = 0); at rest every hinge is 0, so the
  child's frame is R_mount * R(a0, q0) * R(a1, q1) * ...
- Mirroring reflects a subtree in its parent's x-z plane (y -> -y). Frames stay right-handed:
  positions map by M = diag(1, -1, 1), rotations by M R M, and hinge axes (axial vectors) by -M a,
  so equal joint angles on both sides give mirror-image poses.
- ``rest_root_height`` [m] puts the rest pose's lowest point ``REST_CLEARANCE`` above z = 0.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, fields

import numpy as np

from .errors import GrammarError

MIRROR = np.diag([1.0, -1.0, 1.0])
REST_CLEARANCE = 0.01  # m


# ---- quaternion helpers (numpy, (x, y, z, w)) --------------------------------------------
def quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(m) -> np.ndarray:
    m = np.asarray(m, float)
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q) * (1 if q[3] >= 0 else -1)


def rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation matrix taking unit vector u onto unit vector v."""
    c = float(np.dot(u, v))
    if c < -1.0 + 1e-12:  # opposite: half a turn about any axis perpendicular to u
        perp = np.eye(3)[int(np.argmin(np.abs(u)))]
        k = np.cross(u, perp)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    w = np.cross(u, v)
    wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return np.eye(3) + wx + wx @ wx / (1.0 + c)


@dataclass
class Morphology:
    """A compiled robot. Arrays are indexed by body (B), geom (G) or hinge DOF (D)."""

    body_part: list[str]
    body_parent: np.ndarray  # (B,) int
    body_mount: list[str]  # mount on the parent ('' for the root)
    body_joint: list[str]  # library joint to the parent ('' for the root)
    body_mirrored: np.ndarray  # (B,) bool: the edge to the parent is a mirror copy
    body_joint_pos: np.ndarray  # (B, 3) in the parent frame
    body_joint_quat: np.ndarray  # (B, 4) in the parent frame
    body_mass: np.ndarray  # (B,) kg
    body_com: np.ndarray  # (B, 3) m, body frame
    body_inertia: np.ndarray  # (B, 3, 3) kg m^2 about the COM, body frame
    geom_body: np.ndarray  # (G,) int
    geom_from: np.ndarray  # (G, 3) m, body frame
    geom_to: np.ndarray  # (G, 3)
    geom_radius: np.ndarray  # (G,) m
    geom_density: np.ndarray  # (G,) kg/m^3
    geom_friction: np.ndarray  # (G,)
    dof_body: np.ndarray  # (D,) int
    dof_axis: np.ndarray  # (D, 3) unit
    dof_lower: np.ndarray  # (D,) rad
    dof_upper: np.ndarray  # (D,) rad
    dof_gear: np.ndarray  # (D,) N m
    dof_damping: np.ndarray  # (D,) N m s/rad
    dof_armature: np.ndarray  # (D,) kg m^2
    dof_stiffness: np.ndarray  # (D,) N m/rad
    dof_velocity_limit: np.ndarray  # (D,) rad/s
    rest_root_height: float  # m

    @property
    def num_bodies(self) -> int:
        return len(self.body_part)

    @property
    def num_joints(self) -> int:
        return self.num_bodies - 1

    @property
    def num_dofs(self) -> int:
        return len(self.dof_body)

    @property
    def num_geoms(self) -> int:
        return len(self.geom_body)

    @property
    def total_mass(self) -> float:
        return float(self.body_mass.sum())

    def body_dofs(self, b: int) -> np.ndarray:
        return np.flatnonzero(self.dof_body == b)

    def rest_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Body positions (B, 3) and rotation matrices (B, 3, 3) in the root frame, all hinges at 0."""
        pos = np.zeros((self.num_bodies, 3))
        rot = np.zeros((self.num_bodies, 3, 3))
        for b in range(self.num_bodies):
            p = self.body_parent[b]
            local = quat_to_matrix(self.body_joint_quat[b])
            if p < 0:
                pos[b], rot[b] = self.body_joint_pos[b], local
            else:
                pos[b] = pos[p] + rot[p] @ self.body_joint_pos[b]
                rot[b] = rot[p] @ local
        return pos, rot

    def derived_rest_root_height(self) -> float:
        """The root height [m] that puts the rest pose's lowest capsule point ``REST_CLEARANCE``
        above z = 0: what ``rest_root_height`` must hold (it is not part of the id)."""
        pos, rot = self.rest_transforms()
        ends = np.stack([self.geom_from, self.geom_to], axis=1)  # (G, 2, 3) in body frames
        world_z = pos[self.geom_body, None, 2] + np.einsum("gk,gek->ge", rot[self.geom_body, 2], ends)
        return float(REST_CLEARANCE - np.min(world_z.min(axis=1) - self.geom_radius))

    def canonical_string(self) -> str:
        """The robot as a string independent of derivation order and of child order.

        Names alone are not enough: two libraries may reuse a part name with other dimensions,
        so each body and joint also carries a digest of its physical values.
        """
        kids = [[] for _ in range(self.num_bodies)]
        for b in range(1, self.num_bodies):
            kids[self.body_parent[b]].append(b)
        geoms = [np.flatnonzero(self.geom_body == b) for b in range(self.num_bodies)]

        digest = _value_digest

        def body_digest(b):
            g = geoms[b]
            return digest(self.body_mass[b], self.body_com[b], self.body_inertia[b], self.geom_from[g], self.geom_to[g],
                          self.geom_radius[g], self.geom_density[g], self.geom_friction[g])

        def joint_digest(b):
            d = self.body_dofs(b)
            return digest(self.body_joint_pos[b], self.body_joint_quat[b], self.dof_axis[d], self.dof_lower[d],
                          self.dof_upper[d], self.dof_gear[d], self.dof_damping[d], self.dof_armature[d],
                          self.dof_stiffness[d], self.dof_velocity_limit[d])

        def canon(b):
            edges = sorted(
                f"{self.body_mount[c]}{'~' if self.body_mirrored[c] else ''}:{self.body_joint[c]}[{joint_digest(c)}]>{canon(c)}"
                for c in kids[b]
            )
            return f"{self.body_part[b]}[{body_digest(b)}]({','.join(edges)})"

        return canon(0)

    def canonical_id(self) -> str:
        return hashlib.sha256(self.canonical_string().encode()).hexdigest()[:16]

    # ---- serialisation --------------------------------------------------------------------
    def __getstate__(self) -> dict:
        # Worker processes return thousands of these at a resample: one buffer per dtype
        # unpickles in a third of the time of two dozen small arrays (docs/PERFORMANCE.md).
        arrays = {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)}
        names: dict[str, list[str]] = {}
        for k, v in arrays.items():
            names.setdefault(v.dtype.str, []).append(k)
        return {
            "other": {k: v for k, v in self.__dict__.items() if k not in arrays},
            "names": names,
            "shapes": {k: v.shape for k, v in arrays.items()},
            "buffers": {dt: np.concatenate([arrays[k].ravel() for k in ks]) for dt, ks in names.items()},
        }

    def __setstate__(self, state: dict) -> None:
        if "buffers" not in state:  # pickled before the buffers: the plain field dict
            self.__dict__.update(state)
            return
        fields_ = dict(state["other"])
        for dt, ks in state["names"].items():
            buffer, start = state["buffers"][dt], 0
            for k in ks:
                shape = state["shapes"][k]
                end = start + math.prod(shape)
                fields_[k] = buffer[start:end].reshape(shape)
                start = end
        self.__dict__.update(fields_)

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_dict(cls, data: dict, source: str = "design") -> "Morphology":
        if not isinstance(data, dict):
            raise GrammarError("'morphology' must be an object", file=source)
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in data]
        if missing:
            raise GrammarError(f"morphology is missing {', '.join(missing)}", file=source)
        kw = {}
        # Per-row shape of each array field; the first axis counts bodies, geoms or dofs.
        row_shapes = {"body_joint_pos": (3,), "body_joint_quat": (4,), "body_com": (3,), "body_inertia": (3, 3),
                      "geom_from": (3,), "geom_to": (3,), "dof_axis": (3,)}
        for n in names:
            v = data[n]
            if n in ("body_part", "body_mount", "body_joint"):
                if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
                    raise GrammarError("must be a list of strings", file=source, field=f"morphology.{n}")
                kw[n] = list(v)
            elif n == "rest_root_height":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise GrammarError("must be a number", file=source, field=f"morphology.{n}")
                kw[n] = float(v)
            else:
                # Check the JSON value's kind before converting: a dtype cast would silently turn
                # 1.5 into a body index 1, and a lone number into a 0-d array that breaks len().
                dtype, kinds, what = (
                    (int, "iu", "integers") if n in ("body_parent", "geom_body", "dof_body")
                    else (bool, "b", "booleans") if n == "body_mirrored"
                    else (float, "iuf", "numbers")
                )
                row = row_shapes.get(n, ())
                try:
                    arr = np.asarray(v)
                except ValueError:  # ragged nested lists
                    arr = None
                if arr is None or (arr.size and arr.dtype.kind not in kinds):
                    raise GrammarError(f"must be an array of {what}", file=source, field=f"morphology.{n}")
                arr = arr.astype(dtype).reshape((0,) + row) if not arr.size else arr.astype(dtype)
                if arr.ndim != 1 + len(row) or arr.shape[1:] != row:
                    shape = ", ".join(["N"] + [str(k) for k in row])
                    raise GrammarError(f"must have shape ({shape})", file=source, field=f"morphology.{n}")
                if dtype is float and not np.all(np.isfinite(arr)):
                    raise GrammarError("has non-finite values", file=source, field=f"morphology.{n}")
                kw[n] = arr
        m = cls(**kw)
        m.check(source)
        derived = m.derived_rest_root_height()
        if not math.isclose(m.rest_root_height, derived, rel_tol=1e-9, abs_tol=1e-9):
            raise GrammarError(f"is {m.rest_root_height!r} m, but the bodies and capsules put the lowest point "
                               f"{REST_CLEARANCE} m above the ground at {derived!r} m; the file was edited or is corrupt",
                               file=source, field="morphology.rest_root_height")
        return m

    def check(self, source: str = "design"):
        """Consistency and physical validity; raises GrammarError naming the field."""

        def bad(msg, field):
            raise GrammarError(msg, file=source, field=f"morphology.{field}")

        B, G, D = self.num_bodies, self.num_geoms, self.num_dofs
        if B < 1:
            bad("needs at least one body", "body_part")
        if G < 1:
            bad("needs at least one capsule", "geom_body")
        for n in ("body_parent", "body_mount", "body_joint", "body_mirrored", "body_joint_pos", "body_joint_quat", "body_mass", "body_com"):
            if len(getattr(self, n)) != B:
                bad(f"has {len(getattr(self, n))} entries for {B} bodies", n)
        if self.body_inertia.shape != (B, 3, 3):
            bad(f"must have shape ({B}, 3, 3)", "body_inertia")
        for n in ("geom_from", "geom_to", "geom_radius", "geom_density", "geom_friction"):
            if len(getattr(self, n)) != G:
                bad(f"has {len(getattr(self, n))} entries for {G} geoms", n)
        for n in ("dof_axis", "dof_lower", "dof_upper", "dof_gear", "dof_damping", "dof_armature", "dof_stiffness", "dof_velocity_limit"):
            if len(getattr(self, n)) != D:
                bad(f"has {len(getattr(self, n))} entries for {D} dofs", n)
        if self.body_parent[0] != -1 or any(not (0 <= self.body_parent[b] < b) for b in range(1, B)):
            bad("must be -1 for the root and point to an earlier body otherwise", "body_parent")
        if G and (self.geom_body.min() < 0 or self.geom_body.max() >= B):
            bad("refers to a body that does not exist", "geom_body")
        if D and (self.dof_body.min() < 1 or self.dof_body.max() >= B or np.any(np.diff(self.dof_body) < 0)):
            bad("must refer to non-root bodies, in body order", "dof_body")
        for n in ("body_mass", "geom_radius", "geom_density", "dof_gear", "dof_velocity_limit"):
            if np.any(getattr(self, n) <= 0):
                bad("must be positive", n)
        for n in ("geom_friction", "dof_damping", "dof_armature", "dof_stiffness"):
            if np.any(getattr(self, n) < 0):
                bad("must not be negative", n)
        if np.any(self.dof_lower > self.dof_upper):
            bad("a lower limit is above its upper limit", "dof_lower")
        if D and np.any(np.abs(np.linalg.norm(self.dof_axis, axis=1) - 1) > 1e-6):
            bad("axes must be unit vectors", "dof_axis")


_DIGESTS: dict[bytes, str] = {}  # values -> digest: a library's parts repeat in every design
_MAX_DIGESTS = 1 << 16


def _value_digest(*arrays) -> str:
    """8 hex digits of the values of ``arrays``, flattened, at 6 significant digits."""
    values = np.concatenate([np.ravel(np.asarray(a, dtype=np.float64)) for a in arrays])
    key = values.tobytes()
    found = _DIGESTS.get(key)
    if found is None:
        # %.6g absorbs last-bit differences; + 0.0 folds -0.0 into 0.0.
        text = ",".join("%.6g" % (x + 0.0) for x in values.tolist())
        found = hashlib.sha256(text.encode()).hexdigest()[:8]
        if len(_DIGESTS) < _MAX_DIGESTS:
            _DIGESTS[key] = found
    return found


def compile_tree(root, library) -> Morphology:
    """Compile the terminal tree of a complete partial design (see :mod:`.derivation`)."""
    bodies, geoms, dofs = [], [], []

    def add(elem, parent, mount, joint_name, edge_mirror, parity, pos, quat):
        part = library.parts[elem.symbol]
        b = len(bodies)
        Mp = MIRROR if parity else np.eye(3)
        mass, com, inertia = part.mass_properties()
        bodies.append(
            dict(part=part.name, parent=parent, mount=mount, joint=joint_name, mirrored=edge_mirror,
                 pos=pos, quat=quat, mass=mass, com=Mp @ com, inertia=Mp @ inertia @ Mp)
        )
        for g in part.geoms:
            geoms.append((b, Mp @ np.asarray(g.start), Mp @ np.asarray(g.end), g.radius, part.density, part.friction))
        for edge in elem.children:
            for mirror in ((False, True) if edge.mirror else (False,)):
                child_parity = parity ^ mirror
                Mc = MIRROR if child_parity else np.eye(3)
                m = part.mounts[edge.mount]
                cpos = Mc @ np.asarray(m.pos)
                cquat = matrix_to_quat(Mc @ quat_to_matrix(m.quat) @ Mc)
                joint = library.joints[edge.symbol]
                child_b = len(bodies)
                add(edge.child, b, edge.mount, joint.name, mirror, child_parity, cpos, cquat)
                # Axial vectors reflect as -M a, so both sides move mirror-symmetrically.
                for h in joint.hinges:
                    axis = -Mc @ np.asarray(h.axis) if child_parity else np.asarray(h.axis)
                    dofs.append((child_b, axis, h.lower, h.upper, joint.gear, joint.damping, joint.armature,
                                 joint.stiffness, joint.velocity_limit))

    add(root, -1, "", "", False, False, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    dofs.sort(key=lambda d: d[0])  # stable: keeps hinge order within a body
    def arr(seq, dtype=float):
        return np.array(seq, dtype=dtype)
    morph = Morphology(
        body_part=[b["part"] for b in bodies],
        body_parent=arr([b["parent"] for b in bodies], int),
        body_mount=[b["mount"] for b in bodies],
        body_joint=[b["joint"] for b in bodies],
        body_mirrored=arr([b["mirrored"] for b in bodies], bool),
        body_joint_pos=arr([b["pos"] for b in bodies]).reshape(-1, 3),
        body_joint_quat=arr([b["quat"] for b in bodies]).reshape(-1, 4),
        body_mass=arr([b["mass"] for b in bodies]),
        body_com=arr([b["com"] for b in bodies]).reshape(-1, 3),
        body_inertia=arr([b["inertia"] for b in bodies]).reshape(-1, 3, 3),
        geom_body=arr([g[0] for g in geoms], int),
        geom_from=arr([g[1] for g in geoms]).reshape(-1, 3),
        geom_to=arr([g[2] for g in geoms]).reshape(-1, 3),
        geom_radius=arr([g[3] for g in geoms]),
        geom_density=arr([g[4] for g in geoms]),
        geom_friction=arr([g[5] for g in geoms]),
        dof_body=arr([d[0] for d in dofs], int),
        dof_axis=arr([d[1] for d in dofs]).reshape(-1, 3),
        dof_lower=arr([d[2] for d in dofs]),
        dof_upper=arr([d[3] for d in dofs]),
        dof_gear=arr([d[4] for d in dofs]),
        dof_damping=arr([d[5] for d in dofs]),
        dof_armature=arr([d[6] for d in dofs]),
        dof_stiffness=arr([d[7] for d in dofs]),
        dof_velocity_limit=arr([d[8] for d in dofs]),
        rest_root_height=0.0,
    )
    morph.rest_root_height = morph.derived_rest_root_height()
    return morph
