"""meshcat viewing: offline static HTML (geometry, animation, terrain) and, where a meshcat
server can start here, live viewing and byte-for-byte agreement with the server's own page."""

import base64
import re

import numpy as np
import pytest

meshcat = pytest.importorskip("meshcat")
umsgpack = pytest.importorskip("umsgpack")

from nlimb.engine import viewer  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402
from nlimb.grammar.morphology import matrix_to_quat  # noqa: E402

COMMAND = re.compile(r'fetch\("data:application/octet-binary;base64,([^"]*)"\)')


@pytest.fixture(scope="module")
def design():
    g = load_grammar("hexapod")
    return next(d for d in (g.sample(seed=s) for s in range(100)) if d.morphology.num_dofs >= 12)


def commands(html):
    return [umsgpack.unpackb(base64.b64decode(b)) for b in COMMAND.findall(html)]


def rest_poses(m):
    pos, rot = m.rest_transforms()
    return np.array([[*pos[b] + [0, 0, m.rest_root_height], *matrix_to_quat(rot[b])] for b in range(m.num_bodies)])


def walking(m, frames=90):
    """Rest pose gliding forward and yawing: (T, B, 7)."""
    rest = rest_poses(m)
    traj = np.repeat(rest[None], frames, 0)
    for t in range(frames):
        yaw = 0.3 * t / frames
        c, s = np.cos(yaw / 2), np.sin(yaw / 2)
        traj[t, :, 0] += 0.01 * t
        x, y, z, w = rest[:, 3:].T
        traj[t, :, 3:] = np.stack([c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z], axis=1)  # q_yaw * q
    return traj


def assert_offline(html):
    """Everything is inline: no script or style sources, links or fetched URLs."""
    assert "<script src" not in html and "<link" not in html and "@import" not in html
    assert 'src="http' not in html and "src='http" not in html
    fetched = re.findall(r"fetch\(\s*[\"']([^\"']*)", html)
    assert fetched and all(u.startswith("data:") for u in fetched)
    # The only absolute URLs left are XML namespace names, which browsers never fetch.
    assert set(re.findall(r"https?://[^\s\"'`)<>]*", html)) <= {"http://www.w3.org/1999/xhtml"}
    assert "MeshCat.Viewer" in html and len(html) > 500_000  # meshcat's JS is inlined


def test_static_html_has_the_robot(design, tmp_path):
    m = design.morphology
    path = viewer.write_html(design, tmp_path / "robot.html")
    html = path.read_text()
    assert_offline(html)
    cmds = commands(html)
    objects = {c["path"]: c for c in cmds if c["type"] == "set_object"}
    for g in range(m.num_geoms):
        node = f"/meshcat/{viewer.body_node(m, int(m.geom_body[g]))}/geom_{g:02d}"
        cyl = objects[f"{node}/cylinder"]["object"]
        assert cyl["geometries"][0]["type"] == "CylinderGeometry"
        assert cyl["geometries"][0]["height"] == pytest.approx(np.linalg.norm(m.geom_to[g] - m.geom_from[g]))
        assert cyl["geometries"][0]["radiusTop"] == pytest.approx(m.geom_radius[g])
        for cap in ("cap_from", "cap_to"):
            assert objects[f"{node}/{cap}"]["object"]["geometries"][0]["type"] == "SphereGeometry"
        assert cyl["materials"][0]["color"] == viewer.part_color(m.body_part[m.geom_body[g]])
    assert "/meshcat/ground" in objects
    assert not any(c["type"] == "set_animation" for c in cmds)
    # Bodies sit at their rest pose.
    transforms = {c["path"]: np.array(c["matrix"]).reshape(4, 4).T for c in cmds if c["type"] == "set_transform"}
    pos, rot = m.rest_transforms()
    for b in range(m.num_bodies):
        tf = transforms[f"/meshcat/{viewer.body_node(m, b)}"]
        np.testing.assert_allclose(tf[:3, 3], pos[b] + [0, 0, m.rest_root_height], atol=1e-9)
        np.testing.assert_allclose(tf[:3, :3], rot[b], atol=1e-9)
    # Colours: one per body kind.
    kinds = {m.body_part[b]: viewer.part_color(m.body_part[b]) for b in range(m.num_bodies)}
    assert len(set(kinds.values())) == len(kinds)


def test_trajectory_becomes_an_animation(design, tmp_path):
    m = design.morphology
    traj = walking(m)
    html = viewer.write_html(design, tmp_path / "gait.html", trajectory=traj, fps=30).read_text()
    assert_offline(html)
    (anim,) = [c for c in commands(html) if c["type"] == "set_animation"]
    assert anim["options"]["play"] is True
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    assert set(clips) == {f"/meshcat/{viewer.body_node(m, b)}" for b in range(m.num_bodies)}
    for b in range(m.num_bodies):
        clip = clips[f"/meshcat/{viewer.body_node(m, b)}"]
        assert clip["fps"] == 30
        tracks = {t["name"]: t for t in clip["tracks"]}
        assert tracks[".position"]["type"] == "vector3" and tracks[".quaternion"]["type"] == "quaternion"
        keys_p, keys_q = tracks[".position"]["keys"], tracks[".quaternion"]["keys"]
        assert [k["time"] for k in keys_p] == list(range(len(traj)))
        np.testing.assert_allclose([k["value"] for k in keys_p], traj[:, b, :3])
        np.testing.assert_allclose([k["value"] for k in keys_q], traj[:, b, 3:], atol=1e-12)


def test_trajectory_is_checked(design, tmp_path):
    m = design.morphology
    with pytest.raises(ValueError, match="shape"):
        viewer.write_html(design, tmp_path / "x.html", trajectory=np.zeros((5, m.num_bodies + 1, 7)))
    bad = walking(m, 3)
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        viewer.write_html(design, tmp_path / "x.html", trajectory=bad)
    assert not (tmp_path / "x.html").exists()


def test_terrain_mesh(design, tmp_path):
    heights = np.zeros((6, 4))
    heights[3:, :] = 0.2  # a step up at x = 0.3 m
    html = viewer.write_html(design, tmp_path / "terrain.html", terrain=(heights, 0.1, (-0.2, -0.15))).read_text()
    (ground,) = [c for c in commands(html) if c["type"] == "set_object" and c["path"] == "/meshcat/ground"]
    data = ground["object"]["geometries"][0]["data"]
    verts = np.frombuffer(data["attributes"]["position"]["array"].data, dtype=np.float32).reshape(-1, 3)
    faces = np.frombuffer(data["index"]["array"].data, dtype=np.uint32).reshape(-1, 3)
    assert len(verts) == 24 and len(faces) == 2 * 5 * 3
    np.testing.assert_allclose(verts[0], [-0.2, -0.15, 0.0], atol=1e-6)
    np.testing.assert_allclose(verts[-1], [-0.2 + 0.5, -0.15 + 0.3, 0.2], atol=1e-6)
    # Upward-facing triangles everywhere (counter-clockwise seen from above).
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)
    # A Heightfield object works the same way: its gaps are in the mesh, at the grid's spacing.
    from nlimb.engine.terrain import make_terrain

    gaps = make_terrain("gaps", start_length=0.0, spacing_min=0.5, spacing_max=0.6, ramp=1)  # gaps within the crop
    verts, _ = ground_mesh(viewer.write_html(design, tmp_path / "gaps.html", terrain=gaps).read_text())
    assert verts[:, 2].min() == pytest.approx(gaps.heights.min()) and verts[:, 2].max() == pytest.approx(0.0)
    assert np.diff(np.unique(verts[:, 0])).min() == pytest.approx(gaps.cell)


def ground_mesh(html):
    (ground,) = [c for c in commands(html) if c["type"] == "set_object" and c["path"] == "/meshcat/ground"]
    data = ground["object"]["geometries"][0]["data"]
    verts = np.frombuffer(data["attributes"]["position"]["array"].data, dtype=np.float32).reshape(-1, 3)
    faces = np.frombuffer(data["index"]["array"].data, dtype=np.uint32).reshape(-1, 3)
    return verts, faces


def test_a_large_heightfield_is_cropped_and_capped(design, tmp_path):
    """An 8000 x 8000 grid made a 3 GB page: the page embeds the path's surroundings, at most
    MAX_TERRAIN_SAMPLES a side, whatever the grid."""
    rng = np.random.default_rng(0)
    heights = rng.uniform(0, 0.05, (3000, 3000))
    traj = walking(design.morphology)  # 0.9 m forward from the origin
    path = viewer.write_html(design, tmp_path / "big.html", trajectory=traj, terrain=(heights, 0.01, (-15.0, -15.0)))
    verts, faces = ground_mesh(path.read_text())
    xs, ys = np.unique(verts[:, 0]), np.unique(verts[:, 1])
    assert len(xs) <= viewer.MAX_TERRAIN_SAMPLES and len(ys) <= viewer.MAX_TERRAIN_SAMPLES
    # It covers the path with TERRAIN_MARGIN to spare, not the whole 30 m grid.
    lo, hi = traj[:, :, :2].reshape(-1, 2).min(0), traj[:, :, :2].reshape(-1, 2).max(0)
    assert xs[0] <= lo[0] - viewer.TERRAIN_MARGIN + 0.2 and xs[-1] >= hi[0] + viewer.TERRAIN_MARGIN - 0.2
    assert xs[-1] - xs[0] < 2 * viewer.TERRAIN_MARGIN + 3
    assert path.stat().st_size < 5_000_000


def test_flat_ground_reaches_past_the_view(design, tmp_path):
    """A flat heightfield (a flat run's) or none: one plane GROUND_MARGIN beyond the path, so
    neither `nlimb export --html` nor a gait page shows its edge in front of the camera."""
    from nlimb.engine.terrain import make_terrain

    traj = walking(design.morphology)
    for terrain in (None, make_terrain("flat")):
        verts, faces = ground_mesh(viewer.write_html(design, tmp_path / "flat.html", trajectory=traj,
                                                     terrain=terrain).read_text())
        assert len(faces) == 2
        assert verts[:, 0].min() <= traj[..., 0].min() - 20 and verts[:, 0].max() >= traj[..., 0].max() + 20


def test_gait_page_names_the_design_and_follows_it(design, tmp_path):
    """The title is the design id, the caption says its return and speed, the camera script
    follows the root body, and cap spheres sit inside their cylinders (no z-fighting)."""
    import json

    m = design.morphology
    caption = ["design " + design.id, "return 12.5   speed 0.300 m/s <walking>"]
    html = viewer.write_html(design, tmp_path / "gait.html", trajectory=walking(m), caption=caption).read_text()
    assert f"<title>nlimb design {design.id}</title>" in html and "<title>MeshCat</title>" not in html
    assert "return 12.5   speed 0.300 m/s &lt;walking&gt;" in html  # escaped
    config = json.loads(re.search(r"var cfg = (\{.*?\});", html).group(1))
    assert config["follow"] is True and config["root"] == ["meshcat", *viewer.body_node(m, 0).split("/")]
    assert np.linalg.norm(config["offset"]) >= 1.0
    static = viewer.write_html(design, tmp_path / "d.html").read_text()
    assert json.loads(re.search(r"var cfg = (\{.*?\});", static).group(1))["follow"] is False
    assert "nlimb-caption" not in static
    objects = {c["path"]: c["object"]["geometries"][0] for c in commands(html) if c["type"] == "set_object"}
    # Caps of capsules that meet at a joint (same point, same radius) must not coincide either.
    pos, rot = m.rest_transforms()
    ends = {}
    for g in range(m.num_geoms):
        b = int(m.geom_body[g])
        node = f"/meshcat/{viewer.body_node(m, b)}/geom_{g:02d}"
        for cap, end in (("cap_from", m.geom_from[g]), ("cap_to", m.geom_to[g])):
            key = tuple(np.round(pos[b] + rot[b] @ end, 6))
            ends.setdefault(key, []).append(objects[f"{node}/{cap}"]["radius"])
    shared = [radii for radii in ends.values() if len(radii) > 1]
    assert shared and all(len(set(radii)) == len(radii) for radii in shared)
    for g in range(m.num_geoms):
        node = f"/meshcat/{viewer.body_node(m, int(m.geom_body[g]))}/geom_{g:02d}"
        if f"{node}/cylinder" in objects:
            assert objects[f"{node}/cap_to"]["radius"] < objects[f"{node}/cylinder"]["radiusTop"] * np.cos(
                np.pi / viewer._CAPSULE_SEGMENTS)


def _start_server_or_skip():
    try:
        return meshcat.Visualizer()
    except Exception as e:  # noqa: BLE001 - any failure to start means "no server here"
        pytest.skip(f"meshcat server cannot start here: {e}")


def test_show_and_server_page_match(design):
    """show() in a live server; the offline page equals the server's own static_html()."""
    probe = _start_server_or_skip()
    viewer.close(probe)

    vis = viewer.show(design, trajectory=walking(design.morphology, 10))
    try:
        assert isinstance(vis, meshcat.Visualizer)
        html = vis.static_html()
        paths = {c["path"] for c in commands(html) if c["type"] == "set_object"}
        assert f"/meshcat/{viewer.body_node(design.morphology, 0)}/geom_00/cylinder" in paths
        assert any(c["type"] == "set_animation" for c in commands(html))

        # Send one scene to both windows: the pages must be identical.
        offline = viewer._OfflineWindow()

        class Tee:
            def send(self, command):
                offline.send(command)
                return vis.window.send(command)

        both = meshcat.Visualizer(window=Tee())
        both.delete()
        viewer._draw_all(both, design.morphology, walking(design.morphology, 5), None, 60, 1)
        assert offline.get_scene() == vis.static_html()
    finally:
        viewer.close(vis)
    assert vis.window.server_proc.poll() is not None


def _children(pid):
    from pathlib import Path

    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
def test_nlimb_view_stops_its_server_on_a_signal(design, tmp_path, signum):
    """`nlimb view`: SIGTERM and SIGINT both end it, and its meshcat server with it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    probe = _start_server_or_skip()
    viewer.close(probe)
    design.save(tmp_path / "d.json")
    proc = subprocess.Popen([sys.executable, "-m", "nlimb.cli", "view", str(tmp_path / "d.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        while not (lines and lines[-1].startswith("press Ctrl-C")):  # meshcat prints its URL too
            lines.append(proc.stdout.readline())
            assert lines[-1], (lines, proc.stderr.read())  # the viewer ended before it was up
        (server,) = _children(proc.pid)
        os.kill(proc.pid, getattr(signal, signum))
        assert proc.wait(timeout=30) == 0
        for _ in range(100):  # the server is reaped by close(); give the kernel a moment
            if not os.path.exists(f"/proc/{server}") or open(f"/proc/{server}/stat").read().split()[2] == "Z":
                break
            time.sleep(0.05)
        assert not os.path.exists(f"/proc/{server}"), f"meshcat server {server} outlived nlimb view"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
