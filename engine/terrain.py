"""Terrain heightfields: the reference's Flat, Gaps and Walls, and user-supplied grids.

Everything here is numpy; the engine uploads :attr:`TerrainBank.heights` to Warp.

Conventions (SI units: metres):

- ``heights[i, j]`` is the terrain height [m] at world ``(x0 + i*cell, y0 + j*cell)``, where
  ``(x0, y0)`` is :attr:`Heightfield.origin`. Axis 0 (``i``) is x, the direction of travel;
  axis 1 (``j``) is y, across the width.
- Between samples the surface is interpolated (bilinear for sensing, two triangles per cell
  for contact, see :mod:`nlimb.kernels.heightfield`); outside the grid the edge value
  extends, so a robot that walks off the end sees flat ground at the edge height.
- Generated terrains vary along x only. Flat's field is 50 m x 8 m (x in [-2, 48] m, y in
  [-4, 4] m); Gaps' and Walls' are 54 m long, the reference's 4 m start and 50 m of features.
  The robot spawns at :attr:`Heightfield.spawn_xy` = (0, 0), the middle of the 4 m flat start
  region. Every feature, the first included, follows a flat stretch drawn from its
  ``spacing_*`` range, and the features' sizes ramp up from zero, as the reference
  implementation lays them out: so robots learn to walk before the first real obstacle.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "TerrainError",
    "Heightfield",
    "TerrainBank",
    "TerrainParams",
    "FlatParams",
    "GapsParams",
    "WallsParams",
    "TERRAIN_KINDS",
    "flat_terrain",
    "gaps_terrain",
    "walls_terrain",
    "heightfield_from_array",
    "load_heightfield",
    "make_terrain",
    "make_bank",
    "height_at_np",
    "MAX_HEIGHTFIELD_SIDE",
]

DEFAULT_CELL = 0.1  # [m], the reference's heightfield resolution
# Largest grid along either axis [samples]. The engine keeps every terrain of the bank on the
# device and the viewer embeds it, so an 8000 x 8000 image (16 GB of host memory in all) is
# refused before it is decoded; 4096 x 4096 at 0.1 m is 410 m square.
MAX_HEIGHTFIELD_SIDE = 4096
IMAGE_SUFFIXES = (".png", ".pgm", ".bmp", ".tif", ".tiff")
ARRAY_SUFFIXES = (".npy",)


class TerrainError(ValueError):
    """Bad terrain input: unknown kind, unreadable or invalid heightfield, bad parameters."""


@dataclass(eq=False)
class Heightfield:
    """One terrain: a regular grid of heights.

    Attributes:
        heights: float32 (nx, ny) heights [m]; ``heights[i, j]`` is at
            ``(origin[0] + i*cell, origin[1] + j*cell)``.
        cell: grid spacing [m], the same along x and y.
        origin: world (x, y) [m] of sample (0, 0).
        spawn_xy: world (x, y) [m] where the robot's root starts.
        name: a label for logs ("gaps", a file name, ...).
    """

    heights: np.ndarray
    cell: float = DEFAULT_CELL
    origin: tuple[float, float] = (0.0, 0.0)
    spawn_xy: tuple[float, float] = (0.0, 0.0)
    name: str = "heightfield"

    def __post_init__(self):
        self.heights = _check_heights(self.heights, self.name)
        self.cell = _check_cell(self.cell, self.name)
        self.origin = _check_xy(self.origin, "origin", self.name)
        self.spawn_xy = _check_xy(self.spawn_xy, "spawn_xy", self.name)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def extent(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((x_min, x_max), (y_min, y_max)) [m] covered by the samples."""
        nx, ny = self.heights.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.cell), (y0, y0 + (ny - 1) * self.cell)

    def height_at(self, x, y):
        """Bilinear height [m] at world (x, y) [m], edge-extended outside the grid."""
        return height_at_np(self.heights[None], 0, self.cell, self.origin, x, y)


@dataclass(eq=False)
class TerrainBank:
    """N terrains of one kind, stacked for the engine.

    Attributes:
        heights: float32 (N, nx, ny) [m]; ``heights[k]`` is terrain k, indexed as in
            :class:`Heightfield`.
        cell: grid spacing [m], shared by all terrains.
        origin: world (x, y) [m] of sample (0, 0), shared.
        spawn_xy: world (x, y) [m] of the robot's start, shared.
        kind: what made it ("flat", "gaps", "walls" or a file path).
        generated: True only where :func:`make_bank` built it with a generator: its ground is
            z = 0 with features above or below, the layout the reference's fall rule assumes
            (``RewardConfig.termination_ground`` "auto"). A bank built any other way, even of
            kind "walls", is not.
    """

    heights: np.ndarray
    cell: float = DEFAULT_CELL
    origin: tuple[float, float] = (0.0, 0.0)
    spawn_xy: tuple[float, float] = (0.0, 0.0)
    kind: str = "flat"
    generated: bool = False

    def __post_init__(self):
        h = np.ascontiguousarray(self.heights, dtype=np.float32)
        if h.ndim != 3 or h.shape[0] < 1:
            raise TerrainError(f"terrain bank: heights must be (N, nx, ny), got shape {h.shape}")
        for k in range(h.shape[0]):
            _check_heights(h[k], f"terrain bank ({self.kind}) entry {k}")
        self.heights = h
        self.cell = _check_cell(self.cell, "terrain bank")
        self.origin = _check_xy(self.origin, "origin", "terrain bank")
        self.spawn_xy = _check_xy(self.spawn_xy, "spawn_xy", "terrain bank")

    @property
    def count(self) -> int:
        return int(self.heights.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape[1:]

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, k: int) -> Heightfield:
        return Heightfield(self.heights[k], self.cell, self.origin, self.spawn_xy, f"{self.kind}[{k}]")

    def height_at(self, k, x, y):
        """Bilinear height [m] of terrain k at world (x, y) [m]; k, x, y broadcast."""
        return height_at_np(self.heights, k, self.cell, self.origin, x, y)

    @classmethod
    def from_heightfields(cls, fields: list[Heightfield], kind: str | None = None, generated: bool = False) -> TerrainBank:
        """Stack terrains that share shape, cell, origin and spawn point."""
        if not fields:
            raise TerrainError("terrain bank: no terrains given")
        first = fields[0]
        for f in fields[1:]:
            if f.shape != first.shape or f.cell != first.cell or f.origin != first.origin:
                raise TerrainError(
                    f"terrain bank: '{f.name}' has shape {f.shape}, cell {f.cell}, origin {f.origin}; "
                    f"expected {first.shape}, {first.cell}, {first.origin} like '{first.name}'"
                )
            if f.spawn_xy != first.spawn_xy:
                raise TerrainError(f"terrain bank: '{f.name}' spawns at {f.spawn_xy}, expected {first.spawn_xy}")
        heights = np.stack([f.heights for f in fields]).astype(np.float32)
        return cls(heights, first.cell, first.origin, first.spawn_xy, kind or first.name, generated)


# ---------------------------------------------------------------------------------------------
# Generated terrains


@dataclass
class TerrainParams:
    """Grid shared by the generated terrains.

    Attributes:
        length: extent along x [m], starting ``start_length/2`` behind the spawn point.
        width: extent along y [m], centred on y = 0.
        cell: grid spacing [m].
        start_length: flat region [m] centred on the spawn point (x = 0).
    """

    length: float = 50.0
    width: float = 8.0
    cell: float = DEFAULT_CELL
    start_length: float = 4.0

    def validate(self, kind: str):
        for name in ("length", "width", "cell"):
            _positive(getattr(self, name), name, kind)
        _nonnegative(self.start_length, "start_length", kind)
        if self.start_length / 2 >= self.length - self.start_length / 2:
            raise TerrainError(
                f"{kind} terrain: length {self.length} m leaves no room after the {self.start_length} m start"
            )
        if self.width < self.cell or self.length < self.cell:
            raise TerrainError(f"{kind} terrain: length and width must be at least one cell ({self.cell} m)")
        # Before the grid is allocated; as floats, so that 1e300 m gives a message, not an OverflowError.
        _check_side_lengths(self.length / self.cell + 1, self.width / self.cell + 1, f"{kind} terrain")


@dataclass
class FlatParams(TerrainParams):
    """Flat: the plane z = 0."""


@dataclass
class GapsParams(TerrainParams):
    """Gaps: trenches across the full width.

    Gap k's width [m] (k = 0, 1, ...) is uniform in [width_min * r_k, width_max * r_k],
    r_k = min(1, k / ramp): gap 0 has no width, and the widths reach their full range at gap
    ``ramp``. Before every gap lies flat ground [m] uniform in [spacing_min, spacing_max],
    measured from the start region's end or the last gap's far edge.
    """

    length: float = 54.0
    width_min: float = 0.25
    width_max: float = 1.0
    spacing_min: float = 1.0
    spacing_max: float = 3.0
    depth: float = 3.0
    ramp: int = 5

    def validate(self, kind: str):
        super().validate(kind)
        _range(self.width_min, self.width_max, "width", kind)
        _range(self.spacing_min, self.spacing_max, "spacing", kind)
        _positive(self.depth, "depth", kind)
        _ramp(self.ramp, kind)


@dataclass
class WallsParams(TerrainParams):
    """Walls: blocks ``thickness`` [m] thick across the full width.

    Wall k's height [m] (k = 0, 1, ...) is uniform in [height_min * r_k, height_max * r_k],
    r_k = min(1, k / ramp): wall 0 has no height, and the heights reach their full range at
    wall ``ramp``. Before every wall lies flat ground [m] uniform in [spacing_min, spacing_max].
    """

    length: float = 54.0
    height_min: float = 0.5
    height_max: float = 1.0
    thickness: float = 0.5
    spacing_min: float = 2.0
    spacing_max: float = 3.0
    ramp: int = 10

    def validate(self, kind: str):
        super().validate(kind)
        _range(self.height_min, self.height_max, "height", kind)
        _range(self.spacing_min, self.spacing_max, "spacing", kind)
        _positive(self.thickness, "thickness", kind)
        _ramp(self.ramp, kind)


def _grid(p: TerrainParams):
    nx = int(round(p.length / p.cell)) + 1
    ny = int(round(p.width / p.cell)) + 1
    x0 = -p.start_length / 2
    y0 = -(ny - 1) * p.cell / 2
    xs = x0 + np.arange(nx) * p.cell
    return nx, ny, (float(x0), float(y0)), xs


def _features(rng, p, lo, hi, size_fn):
    """Lay features along x past the start region: [(x_start, x_end, size)]. Each follows flat
    ground uniform in [lo, hi] m, drawn before its size, as the reference draws them; a feature
    of no extent (the first gap) still counts for the ramp."""
    _, _, _, xs = _grid(p)
    x_end = xs[-1]
    x = p.start_length / 2
    out = []
    k = 0
    while True:
        x += rng.uniform(lo, hi)
        size, extent = size_fn(rng, k)
        if x + extent > x_end:
            break
        out.append((x, x + extent, size))
        x += extent
        k += 1
    return out


def _ramp_scale(k, ramp):
    """The reference's ramp: feature k's size range is its full range times min(1, k / ramp)."""
    return min(1.0, k / ramp)


def flat_terrain(params: FlatParams | None = None, seed=0) -> Heightfield:
    """The plane z = 0 [m]. ``seed`` is accepted for a uniform interface and unused."""
    p = params or FlatParams()
    p.validate("flat")
    nx, ny, origin, _ = _grid(p)
    return Heightfield(np.zeros((nx, ny), np.float32), p.cell, origin, (0.0, 0.0), "flat")


def gaps_terrain(params: GapsParams | None = None, seed=0) -> Heightfield:
    """Ground at z = 0 [m] cut by gaps ``depth`` deep; seeded by ``numpy.random.default_rng(seed)``.

    A sample is in a gap when ``x_start <= x < x_start + width``; the surface between samples
    then drops over one cell, so each gap edge is a 1-cell ramp.
    """
    p = params or GapsParams()
    p.validate("gaps")
    rng = np.random.default_rng(seed)
    nx, ny, origin, xs = _grid(p)

    def size(rng, k):
        r = _ramp_scale(k, p.ramp)
        w = rng.uniform(p.width_min * r, p.width_max * r)
        return w, w

    profile = np.zeros(nx, np.float64)
    for a, b, _ in _features(rng, p, p.spacing_min, p.spacing_max, size):
        profile[(xs >= a) & (xs < b)] = -p.depth
    return _from_profile(profile, ny, p.cell, origin, "gaps")


def walls_terrain(params: WallsParams | None = None, seed=0) -> Heightfield:
    """Ground at z = 0 [m] with walls ``thickness`` thick; seeded by ``numpy.random.default_rng(seed)``.

    A sample is on a wall when ``x_start <= x < x_start + thickness``.
    """
    p = params or WallsParams()
    p.validate("walls")
    rng = np.random.default_rng(seed)
    nx, ny, origin, xs = _grid(p)

    def size(rng, k):
        r = _ramp_scale(k, p.ramp)
        return rng.uniform(p.height_min * r, p.height_max * r), p.thickness

    profile = np.zeros(nx, np.float64)
    for a, b, h in _features(rng, p, p.spacing_min, p.spacing_max, size):
        profile[(xs >= a) & (xs < b)] = h
    return _from_profile(profile, ny, p.cell, origin, "walls")


def _from_profile(profile, ny, cell, origin, name):
    heights = np.repeat(profile.astype(np.float32)[:, None], ny, axis=1)
    return Heightfield(heights, cell, origin, (0.0, 0.0), name)


_GENERATORS = {
    "flat": (flat_terrain, FlatParams),
    "gaps": (gaps_terrain, GapsParams),
    "walls": (walls_terrain, WallsParams),
}
TERRAIN_KINDS = tuple(_GENERATORS)


# ---------------------------------------------------------------------------------------------
# User heightfields


def heightfield_from_array(
    array,
    cell: float = DEFAULT_CELL,
    height_scale: float = 1.0,
    origin: tuple[float, float] | None = None,
    spawn_xy: tuple[float, float] = (0.0, 0.0),
    name: str = "array",
) -> Heightfield:
    """A heightfield from a 2-D array indexed ``[i (x), j (y)]``.

    Args:
        array: (nx, ny) heights, multiplied by ``height_scale`` to give metres.
        cell: grid spacing [m].
        height_scale: factor [m per unit] applied to the values.
        origin: world (x, y) [m] of sample (0, 0); default puts the spawn point (0, 0) 2 m in
            from the x = 0 edge (as for generated terrains) and centres y.
        spawn_xy: world (x, y) [m] of the robot's start.
        name: used in error messages.
    """
    a = np.asarray(array)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TerrainError(f"{name}: heights must be numeric, got dtype {a.dtype}")
    if np.iscomplexobj(a):
        raise TerrainError(f"{name}: heights must be real, got dtype {a.dtype}")
    if a.ndim != 2:
        raise TerrainError(f"{name}: heights must be a 2-D array, got shape {a.shape}")
    scale = _finite(height_scale, "height_scale", name)
    cell = _check_cell(cell, name)
    with np.errstate(over="ignore", invalid="ignore"):  # non-finite results are reported by Heightfield
        heights = a.astype(np.float64) * scale
    if origin is None:
        origin = (-2.0, -(a.shape[1] - 1) * cell / 2)
    return Heightfield(heights, cell, origin, spawn_xy, name)


def load_heightfield(
    path,
    cell: float = DEFAULT_CELL,
    height_scale: float = 1.0,
    origin: tuple[float, float] | None = None,
    spawn_xy: tuple[float, float] = (0.0, 0.0),
) -> Heightfield:
    """A heightfield from a ``.npy`` array or a greyscale image.

    A ``.npy`` holds (nx, ny) heights, scaled by ``height_scale`` [m per unit]. An image is read
    as a top-down map: columns run along +x, rows from the top of the image down run along -y;
    pixel values are normalised to [0, 1] (8-bit /255, 16-bit /65535; colour is converted to
    grey) and multiplied by ``height_scale`` [m]. Other arguments as in
    :func:`heightfield_from_array`.
    """
    p = Path(path)
    name = str(p)
    suffix = p.suffix.lower()
    if suffix not in ARRAY_SUFFIXES + IMAGE_SUFFIXES:
        raise TerrainError(f"{name}: unsupported heightfield file type '{suffix}' (use .npy or .png)")
    if not p.is_file():
        raise TerrainError(f"{name}: heightfield file not found")
    if suffix in ARRAY_SUFFIXES:
        try:
            # Memory-mapped first: the header alone says whether the grid is too large to load.
            a = np.load(p, allow_pickle=False, mmap_mode="r")
            if isinstance(a, np.ndarray) and a.ndim == 2:
                _check_side_lengths(*a.shape, name)
            a = np.array(a)
        except TerrainError:
            raise
        except Exception as e:  # numpy raises several types for corrupt files
            raise TerrainError(f"{name}: cannot read as a .npy array ({e})") from None
        if not isinstance(a, np.ndarray):
            raise TerrainError(f"{name}: expected one array, got {type(a).__name__}")
    else:
        a = _read_image(p)
    return heightfield_from_array(a, cell, height_scale, origin, spawn_xy, name)


def _read_image(p: Path) -> np.ndarray:
    try:
        from PIL import Image

        with Image.open(p) as img:
            _check_side_lengths(*img.size, str(p))  # before decoding: the header has the size
            img.load()
            if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                px = np.asarray(img, dtype=np.float64) / 65535.0
            elif img.mode == "F":
                px = np.asarray(img, dtype=np.float64)
            else:
                px = np.asarray(img.convert("L"), dtype=np.float64) / 255.0
    except TerrainError:
        raise
    except Exception as e:
        raise TerrainError(f"{p}: cannot read as an image ({e})") from None
    # rows top->bottom are +y -> -y; columns are +x
    return px[::-1, :].T.copy()


# ---------------------------------------------------------------------------------------------
# Entry points by name


def make_terrain(kind, seed=0, **params) -> Heightfield:
    """One terrain by name.

    Args:
        kind: "flat", "gaps", "walls", or a path to a .npy / image heightfield.
        seed: anything ``numpy.random.default_rng`` accepts.
        **params: fields of :class:`FlatParams` / :class:`GapsParams` / :class:`WallsParams`,
            or for files the keyword arguments of :func:`load_heightfield`.

    Raises:
        TerrainError: unknown kind or parameter, bad values, unreadable file.
    """
    key = _kind_key(kind)
    if key in _GENERATORS:
        gen, cls = _GENERATORS[key]
        return gen(_make_params(cls, key, params), seed)
    allowed = ("cell", "height_scale", "origin", "spawn_xy")
    bad = sorted(set(params) - set(allowed))
    if bad:
        raise TerrainError(f"{kind}: unknown heightfield parameter(s) {', '.join(bad)}; known: {', '.join(allowed)}")
    return load_heightfield(kind, **params)


def make_bank(kind, count: int, seed=0, **params) -> TerrainBank:
    """``count`` terrains of one kind; terrain m uses ``numpy.random.default_rng([seed, m])``.

    A file heightfield is repeated ``count`` times. Arguments as in :func:`make_terrain`.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise TerrainError(f"terrain bank: count must be a positive integer, got {count!r}")
    key = _kind_key(kind)
    if key in _GENERATORS:
        if seed is None:
            seed = np.random.SeedSequence().entropy
        base = list(seed) if isinstance(seed, (list, tuple)) else [seed]
        fields = [make_terrain(key, [*base, m], **params) for m in range(int(count))]
    else:
        fields = [make_terrain(kind, seed, **params)] * int(count)
    generated = key in _GENERATORS
    return TerrainBank.from_heightfields(fields, kind=key if generated else str(kind), generated=generated)


def _kind_key(kind) -> str:
    if isinstance(kind, os.PathLike):
        return os.fspath(kind)
    if not isinstance(kind, str):
        raise TerrainError(f"terrain kind must be a string or path, got {type(kind).__name__}")
    key = kind.strip().lower()
    if key in _GENERATORS:
        return key
    if Path(kind).suffix.lower() in ARRAY_SUFFIXES + IMAGE_SUFFIXES:
        return kind
    raise TerrainError(
        f"unknown terrain '{kind}': expected one of {', '.join(TERRAIN_KINDS)}, "
        "or a path to a .npy or .png heightfield"
    )


def _make_params(cls, kind, params):
    names = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(params) - set(names))
    if bad:
        raise TerrainError(f"{kind} terrain: unknown parameter(s) {', '.join(bad)}; known: {', '.join(names)}")
    try:
        return cls(**params)
    except TypeError as e:
        raise TerrainError(f"{kind} terrain: {e}") from None


# ---------------------------------------------------------------------------------------------
# Reference sampling (numpy twin of nlimb.kernels.heightfield.height_at)


def height_at_np(bank_heights, k, cell, origin, x, y):
    """Bilinear height [m] of terrain ``k`` at world (x, y) [m], edge-extended outside the grid.

    ``bank_heights`` is (N, nx, ny) with nx, ny >= 2; ``k``, ``x``, ``y`` broadcast. Returns float64.
    """
    h = np.asarray(bank_heights, dtype=np.float64)
    nx, ny = h.shape[1:]
    x, y, k = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(k))
    u = np.clip((x - origin[0]) / cell, 0.0, nx - 1)
    v = np.clip((y - origin[1]) / cell, 0.0, ny - 1)
    i = np.minimum(np.floor(u).astype(np.int64), nx - 2)
    j = np.minimum(np.floor(v).astype(np.int64), ny - 2)
    fu = u - i
    fv = v - j
    h00 = h[k, i, j]
    h10 = h[k, i + 1, j]
    h01 = h[k, i, j + 1]
    h11 = h[k, i + 1, j + 1]
    return (1 - fu) * (1 - fv) * h00 + fu * (1 - fv) * h10 + (1 - fu) * fv * h01 + fu * fv * h11


# ---------------------------------------------------------------------------------------------
# Validation


def _check_side_lengths(nx, ny, name):
    if max(nx, ny) > MAX_HEIGHTFIELD_SIDE:
        raise TerrainError(f"{name}: heightfield of {nx:.6g}x{ny:.6g} samples is larger than the limit of "
                           f"{MAX_HEIGHTFIELD_SIDE}x{MAX_HEIGHTFIELD_SIDE}; downsample it or use a coarser cell")


def _check_heights(h, name):
    a = np.asarray(h)
    if a.ndim != 2:
        raise TerrainError(f"{name}: heights must be a 2-D array, got shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise TerrainError(f"{name}: heights must be at least 2x2 samples, got {a.shape[0]}x{a.shape[1]}")
    _check_side_lengths(*a.shape, name)
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # reported below as non-finite
            a = np.ascontiguousarray(a, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise TerrainError(f"{name}: heights must be numeric ({e})") from None
    if not np.all(np.isfinite(a)):
        bad = tuple(int(t) for t in np.argwhere(~np.isfinite(a))[0])
        raise TerrainError(f"{name}: heights must be finite (non-finite or float32 overflow at index {bad})")
    return a


def _finite(v, what, name):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise TerrainError(f"{name}: {what} must be a number, got {v!r}") from None
    if not np.isfinite(f):
        raise TerrainError(f"{name}: {what} must be finite, got {v!r}")
    return f


def _check_cell(cell, name):
    c = _finite(cell, "cell", name)
    if c <= 0:
        raise TerrainError(f"{name}: cell must be positive, got {cell!r}")
    return c


def _check_xy(xy, what, name):
    try:
        a, b = xy
    except (TypeError, ValueError):
        raise TerrainError(f"{name}: {what} must be an (x, y) pair, got {xy!r}") from None
    return (_finite(a, what, name), _finite(b, what, name))


def _positive(v, what, kind):
    if _finite(v, what, f"{kind} terrain") <= 0:
        raise TerrainError(f"{kind} terrain: {what} must be positive, got {v!r}")


def _nonnegative(v, what, kind):
    if _finite(v, what, f"{kind} terrain") < 0:
        raise TerrainError(f"{kind} terrain: {what} must be non-negative, got {v!r}")


def _range(lo, hi, what, kind):
    _positive(lo, f"{what}_min", kind)
    _positive(hi, f"{what}_max", kind)
    if lo > hi:
        raise TerrainError(f"{kind} terrain: {what}_min {lo} is larger than {what}_max {hi}")


def _ramp(n, kind):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise TerrainError(f"{kind} terrain: ramp must be a positive integer, got {n!r}")
