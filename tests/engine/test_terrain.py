"""Terrain generation, user heightfields, banks and the numpy sampling reference."""

import numpy as np
import pytest

from nlimb.engine import terrain as T
from nlimb.engine.terrain import TerrainError


def _runs(profile):
    """[(value, start_index, length)] runs of equal values along x."""
    out = []
    start = 0
    for i in range(1, len(profile) + 1):
        if i == len(profile) or profile[i] != profile[start]:
            out.append((float(profile[start]), start, i - start))
            start = i
    return out


def _xs(hf):
    return hf.origin[0] + np.arange(hf.shape[0]) * hf.cell


# --- generated terrains -----------------------------------------------------------------------


def test_flat_defaults():
    hf = T.make_terrain("flat")
    assert hf.heights.dtype == np.float32
    assert hf.shape == (501, 81)
    assert hf.cell == pytest.approx(0.1)
    assert hf.origin == pytest.approx((-2.0, -4.0))
    assert hf.spawn_xy == (0.0, 0.0)
    (xa, xb), (ya, yb) = hf.extent
    assert (xa, xb, ya, yb) == pytest.approx((-2.0, 48.0, -4.0, 4.0))
    assert not hf.heights.any()


@pytest.mark.parametrize("kind", ["gaps", "walls"])
def test_seeded_full_width_and_flat_start(kind):
    a = T.make_terrain(kind, seed=3)
    b = T.make_terrain(kind, seed=3)
    c = T.make_terrain(kind, seed=4)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert not np.array_equal(a.heights, c.heights)
    # the reference's 4 m start and 50 m of features
    assert a.shape == (541, 81)
    assert a.extent[0] == pytest.approx((-2.0, 52.0))
    # features span the full width: every column identical
    assert np.all(a.heights == a.heights[:, :1])
    # flat start: 4 m centred on the spawn point, then at least one spacing before any feature,
    # and the ramp's first feature has no size, so two spacings before the first real one
    min_spacing = {"gaps": 1.0, "walls": 2.0}[kind]
    xs = _xs(a)
    assert np.all(a.heights[xs < 2.0 + 2 * min_spacing - 1e-6] == 0.0)
    assert a.height_at(*a.spawn_xy) == 0.0
    for seed in range(20):  # the first real feature is somewhere, and not beyond three spacings
        hf = T.make_terrain(kind, seed=seed)
        first = _xs(hf)[np.flatnonzero(hf.heights[:, 0])[0]]
        assert 2.0 + 2 * min_spacing - 0.1 < first < 2.0 + 3 * {"gaps": 3.0, "walls": 3.5}[kind] + 1.0


def _gaps_and_flats(profile, cell):
    runs = _runs(profile)
    gaps = [n * cell for v, _, n in runs if v != 0.0]
    flats = [n * cell for v, _, n in runs[1:-1] if v == 0.0]  # between features
    return runs, gaps, flats


def test_gaps_geometry():
    cell = 0.1
    early, late = [], []
    for seed in range(40):
        hf = T.make_terrain("gaps", seed=seed)
        profile = hf.heights[:, 0]
        assert set(np.unique(profile)) <= {0.0, -3.0}
        _, gaps, flats = _gaps_and_flats(profile, cell)
        assert len(gaps) >= 10
        for w in gaps:
            assert w <= 1.0 + cell + 1e-6
        for s in flats:  # a zero-width gap leaves two spacings back to back
            assert 1.0 - cell - 1e-6 <= s <= 2 * 3.0 + cell + 1e-6
        early.append(gaps[0])
        late.extend(gaps[6:])
    # the ramp from zero: the first gaps are narrow (gap 1's widths are at most 0.2 m), later
    # ones span the whole range
    assert np.mean(early) < 0.25
    assert np.mean(late) > 0.5
    assert min(late) >= 0.25 - cell - 1e-6
    assert max(late) > 0.9


def test_gaps_layout_replays_its_draws():
    """Gap k's width range is [0.25, 1.0] m times min(1, k / 5), and every gap, the first
    included, follows 1-3 m of flat ground, drawn before its width (the reference's order; it
    draws whole rows, this generator metres): the generator's own draws, replayed."""
    p = T.GapsParams()
    for seed in range(10):
        rng = np.random.default_rng(seed)
        x, k, laid = 2.0, 0, []
        while True:
            x += rng.uniform(1.0, 3.0)
            r = min(1.0, k / 5)
            w = rng.uniform(0.25 * r, 1.0 * r)
            if x + w > 52.0:
                break
            laid.append((x, w))
            x += w
            k += 1
        hf = T.gaps_terrain(p, seed=seed)
        xs = _xs(hf)
        expected = np.zeros(len(xs))
        for a, w in laid:
            expected[(xs >= a) & (xs < a + w)] = -3.0
        np.testing.assert_array_equal(hf.heights[:, 0], expected.astype(np.float32))
        assert laid[0][1] == 0.0


def test_walls_geometry():
    cell = 0.1
    early = []
    for seed in range(20):
        hf = T.make_terrain("walls", seed=seed)
        profile = hf.heights[:, 0]
        runs = _runs(profile)
        walls = [(v, n * cell) for v, _, n in runs if v != 0.0]
        flats = [n * cell for v, _, n in runs[1:-1] if v == 0.0]
        assert len(walls) >= 12
        for s in flats:  # wall 0 has no height: its 0.5 m joins two spacings
            assert 2.0 - cell - 1e-6 <= s <= 2 * 3.0 + 0.5 + cell + 1e-6
        for k, (h, t) in enumerate(walls):
            # wall 0 has no height, so the k-th wall seen is wall k + 1 of the ramp
            hi = 1.0 * min(1.0, (k + 1) / 10)
            assert 0.0 < h <= hi + 1e-6
            assert abs(t - 0.5) <= cell + 1e-6
        early.append(walls[0][0])
        assert max(h for h, _ in walls[10:]) > 0.6
    assert max(early) <= 0.1 + 1e-6
    assert np.mean(early) > 0.0


def test_generator_params():
    hf = T.make_terrain("walls", seed=0, length=20.0, width=4.0, cell=0.05, height_min=0.2, height_max=0.3)
    assert hf.shape == (401, 81)
    assert hf.origin == pytest.approx((-2.0, -2.0))
    assert hf.heights.max() <= 0.3 + 1e-6
    hf = T.make_terrain("gaps", seed=0, depth=1.5, start_length=6.0)
    assert hf.heights.min() == pytest.approx(-1.5)
    assert np.all(hf.heights[_xs(hf) < 3.0 + 1.0 - 1e-6] == 0.0)


@pytest.mark.parametrize(
    "kind,params,fragment",
    [
        ("gaps", {"width_min": 1.0, "width_max": 0.5}, "width_min"),
        ("gaps", {"depth": -1.0}, "depth"),
        ("gaps", {"ramp": 0}, "ramp"),
        ("walls", {"thickness": float("nan")}, "thickness"),
        ("walls", {"spacing_min": 0.0}, "spacing_min"),
        ("flat", {"cell": 0.0}, "cell"),
        ("flat", {"length": 3.0}, "length"),
        ("walls", {"hieght_max": 1.0}, "hieght_max"),
        ("flat", {"width": "wide"}, "width"),
    ],
)
def test_bad_generator_params(kind, params, fragment):
    with pytest.raises(TerrainError, match=fragment):
        T.make_terrain(kind, **params)


def test_unknown_kind_lists_known():
    with pytest.raises(TerrainError) as e:
        T.make_terrain("hills")
    msg = str(e.value)
    for word in ("hills", "flat", "gaps", "walls", ".npy", ".png"):
        assert word in msg
    assert issubclass(TerrainError, ValueError)
    with pytest.raises(TerrainError, match="unknown terrain"):
        T.make_bank("stairs", 2)
    with pytest.raises(TerrainError):
        T.make_terrain(3)


def test_kind_case_insensitive():
    np.testing.assert_array_equal(T.make_terrain("Gaps", 1).heights, T.make_terrain("gaps", 1).heights)


# --- banks ------------------------------------------------------------------------------------


def test_bank():
    bank = T.make_bank("gaps", 4, seed=7)
    assert bank.count == len(bank) == 4
    assert bank.heights.shape == (4, 541, 81) and bank.heights.dtype == np.float32
    assert bank.heights.flags.c_contiguous
    assert bank.origin == pytest.approx((-2.0, -4.0)) and bank.cell == pytest.approx(0.1)
    assert bank.kind == "gaps"
    for m in range(4):
        np.testing.assert_array_equal(bank.heights[m], T.make_terrain("gaps", [7, m]).heights)
    assert not np.array_equal(bank.heights[0], bank.heights[1])
    np.testing.assert_array_equal(bank[2].heights, bank.heights[2])
    np.testing.assert_array_equal(T.make_bank("gaps", 4, seed=7).heights, bank.heights)
    assert T.make_bank("flat", 2).heights.shape == (2, 501, 81)


def test_bank_bad_count_and_mismatch():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(TerrainError, match="count"):
            T.make_bank("flat", bad)
    a = T.make_terrain("flat")
    b = T.make_terrain("flat", width=4.0)
    with pytest.raises(TerrainError, match="shape"):
        T.TerrainBank.from_heightfields([a, b])
    with pytest.raises(TerrainError, match="no terrains"):
        T.TerrainBank.from_heightfields([])


def test_bank_from_file(tmp_path):
    path = tmp_path / "field.npy"
    np.save(path, np.arange(12.0).reshape(4, 3))
    bank = T.make_bank(str(path), 3, cell=0.2, height_scale=0.5)
    assert bank.heights.shape == (3, 4, 3)
    np.testing.assert_allclose(bank.heights[1], 0.5 * np.arange(12.0).reshape(4, 3))
    assert bank.cell == pytest.approx(0.2)
    assert bank.origin == pytest.approx((-2.0, -0.2))


# --- user heightfields ------------------------------------------------------------------------


def test_from_array():
    a = np.random.default_rng(0).normal(size=(6, 5))
    hf = T.heightfield_from_array(a, cell=0.25, height_scale=2.0, origin=(1.0, 2.0), spawn_xy=(1.5, 2.5))
    assert hf.heights.dtype == np.float32
    np.testing.assert_allclose(hf.heights, 2.0 * a, rtol=1e-6)
    assert hf.origin == (1.0, 2.0) and hf.spawn_xy == (1.5, 2.5) and hf.cell == 0.25
    assert T.heightfield_from_array(np.zeros((3, 3), bool)).heights.dtype == np.float32


@pytest.mark.parametrize(
    "array,fragment",
    [
        (np.zeros(5), "2-D"),
        (np.zeros((2, 2, 2)), "2-D"),
        (np.zeros((1, 5)), "2x2"),
        (np.zeros((5, 1)), "2x2"),
        (np.array([[0.0, np.nan], [0.0, 0.0]]), "finite"),
        (np.array([[0.0, np.inf], [0.0, 0.0]]), "finite"),
        (np.array([[1e39, 0.0], [0.0, 0.0]]), "finite"),
        (np.array([["a", "b"], ["c", "d"]]), "numeric"),
        (np.zeros((2, 2), complex), "real"),
    ],
)
def test_from_array_invalid(array, fragment):
    with pytest.raises(TerrainError, match=fragment):
        T.heightfield_from_array(array, name="mine")


@pytest.mark.parametrize("cell", [0.0, -0.1, float("nan"), float("inf"), "x"])
def test_bad_cell(cell):
    with pytest.raises(TerrainError, match="cell"):
        T.heightfield_from_array(np.zeros((3, 3)), cell=cell)


def test_npy_file(tmp_path):
    a = np.random.default_rng(1).uniform(size=(7, 4)).astype(np.float32)
    path = tmp_path / "h.npy"
    np.save(path, a)
    hf = T.make_terrain(str(path), cell=0.05, height_scale=3.0)
    np.testing.assert_allclose(hf.heights, 3.0 * a, rtol=1e-6)
    assert hf.cell == 0.05
    hf = T.load_heightfield(path)  # pathlib works too
    np.testing.assert_array_equal(hf.heights, a)


def test_png_orientation_and_scale(tmp_path):
    from PIL import Image

    # image rows (top->bottom) = +y -> -y, columns = +x
    img = np.zeros((3, 5), np.uint8)
    img[0, 4] = 255  # top right pixel: max x, max y
    img[2, 1] = 51  # bottom row: y index 0
    path = tmp_path / "h.png"
    Image.fromarray(img).save(path)
    hf = T.make_terrain(str(path), height_scale=2.0)
    assert hf.shape == (5, 3)
    assert hf.heights[4, 2] == pytest.approx(2.0)
    assert hf.heights[1, 0] == pytest.approx(2.0 * 51 / 255)
    assert np.count_nonzero(hf.heights) == 2

    img16 = np.full((2, 2), 65535, np.uint16)
    img16[1, 0] = 0
    p16 = tmp_path / "h16.png"
    Image.fromarray(img16).save(p16)
    hf = T.load_heightfield(p16, height_scale=1.5)
    np.testing.assert_allclose(hf.heights, [[0.0, 1.5], [1.5, 1.5]], rtol=1e-6)

    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., :] = 255
    prgb = tmp_path / "rgb.png"
    Image.fromarray(rgb).save(prgb)
    np.testing.assert_allclose(T.load_heightfield(prgb).heights, 1.0, rtol=1e-6)


def test_bad_files(tmp_path):
    missing = tmp_path / "nope.npy"
    with pytest.raises(TerrainError, match="nope.npy.*not found"):
        T.make_terrain(str(missing))
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"not an array")
    with pytest.raises(TerrainError, match="junk.npy.*cannot read"):
        T.make_terrain(str(junk))
    junk_png = tmp_path / "junk.png"
    junk_png.write_bytes(b"\x89PNG garbage")
    with pytest.raises(TerrainError, match="junk.png.*cannot read"):
        T.make_terrain(str(junk_png))
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(TerrainError, match="obj.npy"):
        T.make_terrain(str(obj))
    flat1d = tmp_path / "line.npy"
    np.save(flat1d, np.zeros(10))
    with pytest.raises(TerrainError, match="line.npy.*2-D"):
        T.make_terrain(str(flat1d))
    nan = tmp_path / "nan.npy"
    np.save(nan, np.full((3, 3), np.nan))
    with pytest.raises(TerrainError, match="nan.npy.*finite"):
        T.make_terrain(str(nan))
    with pytest.raises(TerrainError, match="unsupported"):
        T.load_heightfield(tmp_path / "h.txt")
    np.save(tmp_path / "ok.npy", np.zeros((3, 3)))
    with pytest.raises(TerrainError, match="height_scal"):
        T.make_terrain(str(tmp_path / "ok.npy"), height_scal=2.0)
    with pytest.raises(TerrainError, match="height_scale"):
        T.make_terrain(str(tmp_path / "ok.npy"), height_scale=float("nan"))


# --- numpy sampling reference -----------------------------------------------------------------


def test_height_at_np_samples_and_bilinear():
    rng = np.random.default_rng(2)
    h = rng.normal(size=(2, 5, 4))
    cell, origin = 0.1, (0.3, -0.2)
    i, j = np.meshgrid(np.arange(5), np.arange(4), indexing="ij")
    x = origin[0] + i * cell
    y = origin[1] + j * cell
    np.testing.assert_allclose(T.height_at_np(h, 1, cell, origin, x, y), h[1], atol=1e-12)
    # cell centre = mean of its corners
    mid = T.height_at_np(h, 0, cell, origin, origin[0] + 1.5 * cell, origin[1] + 2.5 * cell)
    assert mid == pytest.approx(h[0, 1:3, 2:4].mean())


def test_height_at_np_bilinear_function_exact_and_edges():
    # f = a + b x + c y + d x y is reproduced exactly by bilinear interpolation
    cell, origin = 0.2, (-1.0, 0.5)
    nx, ny = 6, 5
    xs = origin[0] + np.arange(nx) * cell
    ys = origin[1] + np.arange(ny) * cell

    def f(x, y):
        return 0.3 + 0.7 * x - 0.4 * y + 1.1 * x * y

    h = f(xs[:, None], ys[None, :])[None]
    rng = np.random.default_rng(3)
    x = rng.uniform(xs[0], xs[-1], 200)
    y = rng.uniform(ys[0], ys[-1], 200)
    np.testing.assert_allclose(T.height_at_np(h, 0, cell, origin, x, y), f(x, y), atol=1e-12)
    # outside: the edge value extends (clamp the query onto the grid)
    x = rng.uniform(xs[0] - 2, xs[-1] + 2, 200)
    y = rng.uniform(ys[0] - 2, ys[-1] + 2, 200)
    expect = f(np.clip(x, xs[0], xs[-1]), np.clip(y, ys[0], ys[-1]))
    np.testing.assert_allclose(T.height_at_np(h, 0, cell, origin, x, y), expect, atol=1e-12)


def test_height_at_np_per_point_terrain_index():
    h = np.stack([np.zeros((3, 3)), np.ones((3, 3))])
    out = T.height_at_np(h, np.array([0, 1, 1]), 0.1, (0.0, 0.0), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(out, [0.0, 1.0, 1.0])


# --- size limit -------------------------------------------------------------------------------
def test_oversized_image_is_refused_before_decoding(tmp_path, monkeypatch):
    from PIL import Image

    path = tmp_path / "huge.png"
    Image.new("L", (8000, 8000)).save(path)  # a few KB compressed, 16 GB of float64 heights decoded
    monkeypatch.setattr(Image.Image, "load", lambda self: pytest.fail("the image was decoded"))
    with pytest.raises(TerrainError, match="8000x8000 samples is larger than the limit of 4096x4096"):
        T.make_terrain(str(path))


def test_oversized_npy_is_refused_before_loading(tmp_path):
    path = tmp_path / "long.npy"
    np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(T.MAX_HEIGHTFIELD_SIDE + 1, 2)).flush()
    with pytest.raises(TerrainError, match="4097x2 samples"):
        T.make_terrain(str(path))
    np.save(path, np.zeros((T.MAX_HEIGHTFIELD_SIDE, 2), np.float32))  # the limit itself is fine
    assert T.make_terrain(str(path)).shape == (T.MAX_HEIGHTFIELD_SIDE, 2)


@pytest.mark.parametrize("params", [dict(length=1000.0), dict(cell=1e-300), dict(width=1e300)])
def test_oversized_generated_grid_is_refused_before_allocation(params):
    with pytest.raises(TerrainError, match="is larger than the limit of 4096x4096"):
        T.make_terrain("gaps", **params)


def test_oversized_array_is_refused():
    with pytest.raises(TerrainError, match="is larger than the limit"):
        T.heightfield_from_array(np.zeros((2, T.MAX_HEIGHTFIELD_SIDE + 1)))
