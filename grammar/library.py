"""Part and joint libraries: the terminal symbols of a grammar, with their physics.

A library file (TOML) has three kinds of tables:

- ``[joint_class.NAME]``: shared drive and passive values (``damping`` N m s/rad, ``armature``
  kg m^2, ``stiffness`` N m/rad, ``gear`` N m, ``velocity_limit`` deg/s);
- ``[joint.NAME]``: ``class`` plus ``hinges = [{axis = [x, y, z], limits = [lo, hi]}]`` in
  degrees; any class field may be overridden on the joint;
- ``[part.NAME]``: ``density`` kg/m^3, ``friction`` (Coulomb coefficient), ``geoms`` (capsules
  ``{from, to, radius}`` in metres, in the part frame) and ``mounts`` (``{pos, rpy}``: where
  children attach, rpy in degrees).

Values are converted to SI on load: angles to radians, velocity limits to rad/s.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import GrammarError

JOINT_FIELDS = ("damping", "armature", "stiffness", "gear", "velocity_limit")


@dataclass(frozen=True)
class Capsule:
    """A capsule: a cylinder from ``start`` to ``end`` [m] capped by hemispheres of ``radius`` [m]."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    radius: float

    @property
    def length(self) -> float:
        """Cylinder length [m], caps excluded."""
        return float(np.linalg.norm(np.subtract(self.end, self.start)))


@dataclass(frozen=True)
class Mount:
    """An attachment frame on a part: position [m] and orientation quaternion (x, y, z, w)."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Part:
    """A terminal node symbol: one rigid body made of capsules of one density."""

    name: str
    geoms: tuple[Capsule, ...]
    density: float
    friction: float
    mounts: dict[str, Mount] = field(default_factory=dict)

    def mass_properties(self) -> tuple[float, np.ndarray, np.ndarray]:
        """Mass [kg], centre of mass [m] and inertia about the COM [kg m^2], in the part frame.

        Each capsule counts whole, caps included; overlaps between capsules are not removed.
        Computed once per part (parts are immutable); callers get copies.
        """
        cached = self.__dict__.get("_mass_properties")
        if cached is None:
            cached = self._compute_mass_properties()
            object.__setattr__(self, "_mass_properties", cached)
        mass, com, inertia = cached
        return mass, com.copy(), inertia.copy()

    def _compute_mass_properties(self) -> tuple[float, np.ndarray, np.ndarray]:
        masses, coms, inertias = zip(*(capsule_mass_properties(g, self.density) for g in self.geoms))
        mass = float(sum(masses))
        com = sum(m * c for m, c in zip(masses, coms)) / mass
        inertia = np.zeros((3, 3))
        for m, c, i in zip(masses, coms, inertias):
            d = c - com
            inertia += i + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
        return mass, com, inertia


@dataclass(frozen=True)
class Hinge:
    """One revolute degree of freedom: unit ``axis`` and limits [rad]."""

    axis: tuple[float, float, float]
    lower: float
    upper: float


@dataclass(frozen=True)
class Joint:
    """A terminal edge symbol: hinges in series at a mount, sharing drive and passive values.

    ``gear`` [N m] is the torque at |action| = 1 and the effort limit; ``damping`` [N m s/rad],
    ``stiffness`` [N m/rad] (a spring to q = 0), ``armature`` [kg m^2], ``velocity_limit`` [rad/s].
    """

    name: str
    hinges: tuple[Hinge, ...]
    damping: float
    armature: float
    stiffness: float
    gear: float
    velocity_limit: float


@dataclass(frozen=True)
class Library:
    name: str
    parts: dict[str, Part]
    joints: dict[str, Joint]
    path: str | None = None


def capsule_mass_properties(capsule: Capsule, density: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass [kg], COM [m] and inertia about the COM [kg m^2] of a solid capsule, caps included."""
    r, h = capsule.radius, capsule.length
    m_cyl = density * math.pi * r * r * h
    m_caps = density * 4.0 / 3.0 * math.pi * r**3
    axial = m_cyl * r * r / 2.0 + m_caps * 2.0 * r * r / 5.0
    # Hemispheres: own inertia plus the shift of each cap's centroid (3r/8 beyond the cylinder end).
    perp = m_cyl * (h * h / 12.0 + r * r / 4.0) + m_caps * (2.0 * r * r / 5.0 + h * h / 4.0 + 3.0 * h * r / 8.0)
    a = np.asarray(capsule.end, float) - np.asarray(capsule.start, float)
    u = a / np.linalg.norm(a)
    inertia = perp * np.eye(3) + (axial - perp) * np.outer(u, u)
    com = (np.asarray(capsule.start, float) + np.asarray(capsule.end, float)) / 2.0
    return m_cyl + m_caps, com, inertia


def rpy_to_quat(rpy_deg) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
    r, p, y = (math.radians(v) / 2.0 for v in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


class _Reader:
    """Reads typed fields out of parsed TOML, raising GrammarError that names file, item and field."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, message: str, where: str | None = None, field: str | None = None):
        raise GrammarError(message, file=self.file, where=where, field=field)

    def table(self, data, key: str, where: str | None = None, required: bool = True) -> dict:
        value = data.get(key)
        if value is None:
            if required:
                self.fail("missing table", where, key)
            return {}
        if not isinstance(value, dict):
            self.fail("must be a table", where, key)
        return value

    def number(self, data: dict, key: str, where: str, *, default=None, positive=False, nonnegative=False) -> float:
        value = data.get(key, default)
        if value is None:
            self.fail("missing value", where, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(f"must be a finite number, got {value!r}", where, key)
        if positive and value <= 0:
            self.fail(f"must be positive, got {value}", where, key)
        if nonnegative and value < 0:
            self.fail(f"must not be negative, got {value}", where, key)
        return float(value)

    def vec(self, data: dict, key: str, where: str, n: int = 3, default=None) -> tuple[float, ...]:
        value = data.get(key, default)
        if value is None:
            self.fail("missing value", where, key)
        if (
            not isinstance(value, (list, tuple))
            or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        ):
            self.fail(f"must be a list of {n} finite numbers, got {value!r}", where, key)
        return tuple(float(v) for v in value)

    def string(self, data: dict, key: str, where: str, default=None) -> str:
        value = data.get(key, default)
        if value is None:
            self.fail("missing value", where, key)
        if not isinstance(value, str) or not value:
            self.fail(f"must be a non-empty string, got {value!r}", where, key)
        return value

    def unknown_keys(self, data: dict, allowed, where: str):
        extra = sorted(set(data) - set(allowed))
        if extra:
            self.fail(f"unknown field(s) {', '.join(extra)}; expected some of {', '.join(sorted(allowed))}", where)


def read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise GrammarError("file not found", file=str(path)) from None
    except tomllib.TOMLDecodeError as e:
        raise GrammarError(f"not valid TOML: {e}", file=str(path)) from None
    except UnicodeDecodeError as e:  # TOML is UTF-8; tomllib decodes before it parses
        raise GrammarError(f"not UTF-8 text (byte {e.start}): TOML files must be UTF-8", file=str(path)) from None
    except OSError as e:
        raise GrammarError(f"cannot read: {e.strerror}", file=str(path)) from None


def load_library(path: str | Path) -> Library:
    """Load and validate a part library file."""
    path = Path(path)
    data = read_toml(path)
    rd = _Reader(str(path))
    rd.unknown_keys(data, ("library", "joint_class", "joint", "part"), "top level")
    name = rd.string(rd.table(data, "library"), "name", "[library]")

    classes = {}
    for cname, c in rd.table(data, "joint_class", required=False).items():
        where = f"joint_class '{cname}'"
        if not isinstance(c, dict):
            rd.fail("must be a table", where)
        rd.unknown_keys(c, JOINT_FIELDS, where)
        classes[cname] = c

    joints = {}
    for jname, j in rd.table(data, "joint", required=False).items():
        where = f"joint '{jname}'"
        if not isinstance(j, dict):
            rd.fail("must be a table", where)
        rd.unknown_keys(j, ("class", "hinges") + JOINT_FIELDS, where)
        base = {}
        if "class" in j:
            cname = rd.string(j, "class", where)
            if cname not in classes:
                rd.fail(f"unknown joint class '{cname}' (known: {', '.join(sorted(classes)) or 'none'})", where, "class")
            base = classes[cname]
        values = {**base, **{k: j[k] for k in JOINT_FIELDS if k in j}}
        hinges_raw = j.get("hinges")
        if not isinstance(hinges_raw, list) or not hinges_raw:
            rd.fail("must be a non-empty list of {axis, limits} tables", where, "hinges")
        hinges = []
        for k, h in enumerate(hinges_raw):
            hwhere = f"{where} hinge {k}"
            if not isinstance(h, dict):
                rd.fail("must be a table", hwhere)
            rd.unknown_keys(h, ("axis", "limits"), hwhere)
            axis = np.array(rd.vec(h, "axis", hwhere))
            if np.linalg.norm(axis) < 1e-9:
                rd.fail("must not be zero", hwhere, "axis")
            lo, hi = rd.vec(h, "limits", hwhere, n=2)
            if lo > hi:
                rd.fail(f"lower limit {lo} is above the upper limit {hi}", hwhere, "limits")
            axis = axis / np.linalg.norm(axis)
            hinges.append(Hinge(tuple(float(a) for a in axis), math.radians(lo), math.radians(hi)))
        joints[jname] = Joint(
            name=jname,
            hinges=tuple(hinges),
            damping=rd.number(values, "damping", where, default=0.0, nonnegative=True),
            armature=rd.number(values, "armature", where, default=0.0, nonnegative=True),
            stiffness=rd.number(values, "stiffness", where, default=0.0, nonnegative=True),
            gear=rd.number(values, "gear", where, positive=True),
            velocity_limit=math.radians(rd.number(values, "velocity_limit", where, default=360.0, positive=True)),
        )

    parts = {}
    for pname, p in rd.table(data, "part", required=False).items():
        where = f"part '{pname}'"
        if not isinstance(p, dict):
            rd.fail("must be a table", where)
        rd.unknown_keys(p, ("density", "friction", "geoms", "mounts"), where)
        density = rd.number(p, "density", where, positive=True)
        friction = rd.number(p, "friction", where, default=1.0, nonnegative=True)
        geoms_raw = p.get("geoms")
        if not isinstance(geoms_raw, list) or not geoms_raw:
            rd.fail("must be a non-empty list of {from, to, radius} tables", where, "geoms")
        geoms = []
        for k, g in enumerate(geoms_raw):
            gwhere = f"{where} geom {k}"
            if not isinstance(g, dict):
                rd.fail("must be a table", gwhere)
            rd.unknown_keys(g, ("from", "to", "radius"), gwhere)
            cap = Capsule(rd.vec(g, "from", gwhere), rd.vec(g, "to", gwhere), rd.number(g, "radius", gwhere, positive=True))
            if cap.length <= 0:
                rd.fail("capsule length must be positive ('from' and 'to' coincide)", gwhere, "to")
            geoms.append(cap)
        mounts = {}
        for mname, m in rd.table(p, "mounts", where, required=False).items():
            mwhere = f"{where} mount '{mname}'"
            if not isinstance(m, dict):
                rd.fail("must be a table", mwhere)
            rd.unknown_keys(m, ("pos", "rpy"), mwhere)
            mounts[mname] = Mount(rd.vec(m, "pos", mwhere), rpy_to_quat(rd.vec(m, "rpy", mwhere, default=(0, 0, 0))))
        parts[pname] = Part(pname, tuple(geoms), density, friction, mounts)

    clash = sorted(set(parts) & set(joints))
    if clash:
        rd.fail(f"names used for both a part and a joint: {', '.join(clash)}")
    if not parts:
        rd.fail("defines no parts", "[part]")
    return Library(name=name, parts=parts, joints=joints, path=str(path))
