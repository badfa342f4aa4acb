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
    # A Heightfield object works the same way.
    from nlimb.engine.terrain import make_terrain

    viewer.write_html(design, tmp_path / "gaps.html", terrain=make_terrain("gaps"))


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
