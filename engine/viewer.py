"""View designs in meshcat: live in a meshcat server, or as a self-contained HTML file.

Units are SI (m); quaternions are (x, y, z, w); the scene is Z-up like meshcat's.

Scene layout (meshcat paths)::

    /meshcat/robot/b03_big_limb_link          one node per body (named like the USD prims),
        geom_05/cylinder, cap_from, cap_to    posed in the world; each capsule is a cylinder
                                              plus two spheres, fixed in its body's frame
    /meshcat/ground                           a flat plane, or a terrain heightfield mesh (the
                                              path's surroundings, at most 256 samples a side)

A trajectory (T, B, 7) of body world poses becomes one meshcat animation (a position and a
quaternion track per body) that plays in the browser with meshcat's own controls.

:func:`write_html` needs no server: meshcat's :meth:`~meshcat.Visualizer.static_html` asks its
window for the scene, and here the window is an in-process recorder that keeps the scene tree
exactly as meshcat's server does and renders the same page (meshcat's JavaScript inlined, every
drawing command a ``data:`` URL), so the file works offline.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path

import meshcat
import meshcat.animation as ma
import meshcat.geometry as mg
import numpy as np
import umsgpack
from meshcat.servers.tree import SceneTree, find_node, walk

from ..files import write_atomic
from ..grammar.morphology import Morphology, quat_to_matrix, rotation_between
from .media import part_color, rest_poses, terrain_parts

__all__ = [
    "show", "write_html", "offline_visualizer", "draw_design", "draw_ground", "close", "body_node", "part_color",
]

GROUND_COLOR = 0xB8B8B0
GROUND_MARGIN = 30.0  # m of flat ground around everything drawn: past the far edge of any view
TERRAIN_MARGIN = 3.0  # m of a heightfield kept around the path (the rest is cropped)
MAX_TERRAIN_SAMPLES = 256  # per side of the embedded heightfield grid (a larger one is subsampled)
# A cap sphere as large as its cylinder meets it along a band of nearly coincident surfaces, which
# z-fight; slightly smaller, it stays inside the faceted cylinder there and shows only at the end.
# Capsules meeting at a joint put caps of one radius at one point: each further cap there is
# slightly smaller, so one always hides the others.
CAP_SHRINK = 0.97
CAP_STEP = 0.012
_CAPSULE_SEGMENTS = 24  # cylinder facets: meshcat's 50 make large animations heavy to render


def body_node(morphology: Morphology, b: int) -> str:
    """The meshcat path of body b under the visualizer root."""
    return f"robot/b{b:02d}_{morphology.body_part[b]}"


def _morphology(design) -> Morphology:
    return design if isinstance(design, Morphology) else design.morphology


def _matrix(pos, rot) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, pos
    return out


def _check_trajectory(m: Morphology, trajectory) -> np.ndarray:
    traj = np.asarray(trajectory, dtype=float)
    if traj.ndim != 3 or traj.shape[1:] != (m.num_bodies, 7) or len(traj) == 0:
        raise ValueError(f"trajectory must have shape (T, {m.num_bodies}, 7) with T >= 1, got {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("trajectory has non-finite values")
    norms = np.linalg.norm(traj[..., 3:], axis=-1, keepdims=True)
    if np.any(norms < 1e-9):
        raise ValueError("trajectory has zero quaternions")
    traj[..., 3:] /= norms
    return traj


# ---- drawing ---------------------------------------------------------------------------------
def draw_design(vis, design, poses=None):
    """Draw the design's capsules under ``vis["robot"]``, bodies at ``poses`` (B, 7) or at rest."""
    m = _morphology(design)
    poses = rest_poses(m) if poses is None else np.asarray(poses, float)
    y_axis = np.array([0.0, 1.0, 0.0])
    rest_pos, rest_rot = m.rest_transforms()
    at_point: dict[tuple, int] = {}  # caps so far at each rest-pose point
    for b in range(m.num_bodies):
        node = vis[body_node(m, b)]
        material = mg.MeshLambertMaterial(color=part_color(m.body_part[b]))
        for g in np.flatnonzero(m.geom_body == b):
            a, c, r = m.geom_from[g], m.geom_to[g], float(m.geom_radius[g])
            geom = node[f"geom_{g:02d}"]
            length = float(np.linalg.norm(c - a))
            if length > 1e-9:
                cylinder = mg.Cylinder(length, r)
                cylinder.radialSegments = _CAPSULE_SEGMENTS
                geom["cylinder"].set_object(cylinder, material)
                # three.js cylinders run along their local y axis
                geom["cylinder"].set_transform(_matrix(0.5 * (a + c), rotation_between(y_axis, (c - a) / length)))
            for name, end in (("cap_from", a), ("cap_to", c)):
                point = tuple(np.round(rest_pos[b] + rest_rot[b] @ end, 6))
                k = at_point[point] = at_point.get(point, -1) + 1
                scale = (CAP_SHRINK if length > 1e-9 else 1.0) - CAP_STEP * k
                geom[name].set_object(mg.Sphere(scale * r), material)
                geom[name].set_transform(_matrix(end, np.eye(3)))
        node.set_transform(_matrix(poses[b, :3], quat_to_matrix(poses[b, 3:])))


def _embedded_terrain(heights: np.ndarray, cell: float, origin, around):
    """The part of a heightfield within TERRAIN_MARGIN of the points ``around`` (N, 3), at most
    MAX_TERRAIN_SAMPLES a side (every k-th sample): ``(heights, cell, origin)``."""
    ox, oy = origin
    if around is not None:
        pts = np.asarray(around, float).reshape(-1, 3)
        lo = np.floor((pts[:, :2].min(0) - TERRAIN_MARGIN - (ox, oy)) / cell).astype(int)
        hi = np.ceil((pts[:, :2].max(0) + TERRAIN_MARGIN - (ox, oy)) / cell).astype(int) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, heights.shape)
        if np.all(hi - lo >= 2):
            heights = heights[lo[0]:hi[0], lo[1]:hi[1]]
            ox, oy = ox + lo[0] * cell, oy + lo[1] * cell
    step = max(1, -(-max(heights.shape) // MAX_TERRAIN_SAMPLES))
    return heights[::step, ::step], cell * step, (ox, oy)


def draw_ground(vis, terrain=None, *, around=None):
    """Draw the ground under ``vis["ground"]``.

    Args:
        terrain: ``None`` for a flat plane at z = 0, or a heightfield as ``(heights, cell,
            origin)`` or a :class:`nlimb.engine.terrain.Heightfield`: ``heights[i, j]`` [m] at
            world ``(origin[0] + i*cell, origin[1] + j*cell)``, meshed like the contact surface
            (each cell split along its (i, j)-(i+1, j+1) diagonal).
        around: (N, 3) world points [m] the ground must cover: a flat plane covers them with
            GROUND_MARGIN to spare; a heightfield is cropped to TERRAIN_MARGIN around them.

    A heightfield of one height is drawn as a flat plane at that height; others are embedded
    with at most MAX_TERRAIN_SAMPLES samples a side, so the page stays small whatever the grid.
    """
    material = mg.MeshLambertMaterial(color=GROUND_COLOR)
    level = 0.0
    if terrain is not None:
        heights, cell, origin = terrain_parts(terrain)
        if heights.ndim == 2 and heights.size and np.ptp(heights) == 0:
            terrain, level = None, float(heights.flat[0])
    if terrain is None:
        pts = np.zeros((1, 3)) if around is None else np.asarray(around, float).reshape(-1, 3)
        (x0, y0), (x1, y1) = pts[:, :2].min(0) - GROUND_MARGIN, pts[:, :2].max(0) + GROUND_MARGIN
        # just below z = 0, so meshcat's grid stays visible on it instead of z-fighting
        z = level - 1e-3
        vertices = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
        faces = np.array([[0, 1, 2], [0, 2, 3]])
    else:
        if heights.ndim != 2 or min(heights.shape) < 2:
            raise ValueError(f"terrain heights must be a 2-D grid of at least 2 x 2 samples, got {heights.shape}")
        heights, cell, (ox, oy) = _embedded_terrain(heights, cell, origin, around)
        nx, ny = heights.shape
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        vertices = np.stack([ox + i * cell, oy + j * cell, heights], axis=-1).reshape(-1, 3)
        idx = (i[:-1, :-1] * ny + j[:-1, :-1]).ravel()  # sample (i, j) of each cell
        faces = np.concatenate(
            [
                np.stack([idx, idx + ny, idx + ny + 1], axis=1),  # (i,j), (i+1,j), (i+1,j+1)
                np.stack([idx, idx + ny + 1, idx + 1], axis=1),  # (i,j), (i+1,j+1), (i,j+1)
            ]
        )
    vis["ground"].set_object(mg.TriangularMeshGeometry(vertices, faces), material)


def _add_animation(vis, m: Morphology, traj: np.ndarray, fps: float, repetitions: int):
    anim = ma.Animation(default_framerate=fps)
    for t in range(len(traj)):
        with anim.at_frame(vis, t) as frame:
            for b in range(m.num_bodies):
                # meshcat's own tracks, set directly: three.js quaternions are (x, y, z, w) too
                frame[body_node(m, b)].set_property("position", "vector3", traj[t, b, :3].tolist())
                frame[body_node(m, b)].set_property("quaternion", "quaternion", traj[t, b, 3:].tolist())
    vis.set_animation(anim, play=True, repetitions=repetitions)


def _draw_all(vis, m: Morphology, trajectory, terrain, fps, repetitions):
    traj = None if trajectory is None else _check_trajectory(m, trajectory)
    poses = rest_poses(m) if traj is None else traj[0]
    draw_ground(vis, terrain, around=poses[:, :3] if traj is None else traj[:, :, :3])
    draw_design(vis, m, poses)
    if traj is not None:
        _add_animation(vis, m, traj, fps, repetitions)


# ---- live viewing ----------------------------------------------------------------------------
def show(design, *, zmq_url=None, open_browser=False, trajectory=None, terrain=None, fps=60, repetitions=1):
    """Draw the design in a meshcat server and return the ``meshcat.Visualizer``.

    With ``zmq_url=None`` meshcat starts its own server subprocess (stop it with :func:`close`);
    otherwise the design is sent to the running server at that address. ``trajectory`` and
    ``terrain`` are as in :func:`write_html`.
    """
    m = _morphology(design)
    vis = meshcat.Visualizer(zmq_url=zmq_url)
    vis["robot"].delete()
    vis["ground"].delete()
    _draw_all(vis, m, trajectory, terrain, fps, repetitions)
    if open_browser:
        vis.open()
    return vis


def close(vis):
    """Stop the meshcat server that :func:`show` started (meshcat 0.3's ``Visualizer.close`` cannot)."""
    window = vis.window
    proc = getattr(window, "server_proc", None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()
    socket = getattr(window, "zmq_socket", None)
    if socket is not None:
        socket.close(linger=0)


# ---- static HTML -----------------------------------------------------------------------------
class _OfflineWindow:
    """A meshcat window with no server: records commands into the scene tree as meshcat's server
    does (``meshcat.servers.zmqserver``) and renders the same static page."""

    def __init__(self):
        self.tree = SceneTree()
        # Page additions (write_html's): meshcat's own page has none of them.
        self.title = "MeshCat"
        self.overlay = ""  # HTML over the 3D pane
        self.script = ""  # JavaScript run after the scene is loaded

    def send(self, command):
        data = command.lower()
        packed = umsgpack.packb(data)  # the bytes the real window sends
        path = [p for p in data["path"].split("/") if p]
        node = find_node(self.tree, path)
        kind = data["type"]
        if kind == "set_object":
            node.object, node.properties = packed, []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        elif kind == "delete":
            if path:
                find_node(self.tree, path[:-1]).pop(path[-1], None)
            else:
                self.tree = SceneTree()
        else:
            raise ValueError(f"meshcat command {kind!r} needs a live server")

    def get_scene(self) -> str:
        commands = []
        for node in walk(self.tree):
            blobs = [node.object, *node.properties, node.transform, node.animation]
            commands.extend(_fetch_command(blob) for blob in blobs if blob is not None)
        page = _STATIC_PAGE.format(mainminjs=_viewer_js(), commands="".join(commands))
        if self.title != "MeshCat":
            page = page.replace("<title>MeshCat</title>", f"<title>{html.escape(self.title)}</title>", 1)
        if self.overlay or self.script:
            extra = self.overlay + (f"<script>{self.script}</script>" if self.script else "")
            page = page.replace('<script id="embedded-json"></script>', extra + '<script id="embedded-json"></script>', 1)
        return page


def _fetch_command(data: bytes) -> str:
    # as meshcat's server: each command is a data: URL the page decodes itself, nothing fetched
    return """
fetch("data:application/octet-binary;base64,{}")
    .then(res => res.arrayBuffer())
    .then(buffer => viewer.handle_command_bytearray(new Uint8Array(buffer)));
    """.format(base64.b64encode(data).decode("utf-8"))


def _viewer_js() -> str:
    return (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text(encoding="utf-8")


# meshcat 0.3.2's static page (meshcat/servers/zmqserver.py, "get_scene"), verbatim.
_STATIC_PAGE = """
                <!DOCTYPE html>
                <html>
                    <head> <meta charset=utf-8> <title>MeshCat</title> </head>
                    <body>
                        <div id="meshcat-pane">
                        </div>
                        <script>
                            {mainminjs}
                        </script>
                        <script>
                            var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
                            {commands}
                        </script>
                         <style>
                            body {{margin: 0; }}
                            #meshcat-pane {{
                                width: 100vw;
                                height: 100vh;
                                overflow: hidden;
                            }}
                        </style>
                        <script id="embedded-json"></script>
                    </body>
                </html>
            """


def offline_visualizer():
    """A ``meshcat.Visualizer`` backed by no server; its ``static_html()`` renders the scene."""
    return meshcat.Visualizer(window=_OfflineWindow())


# The page's camera: it looks at the root body from behind its left side and above, at a
# distance that fits the design, and with a trajectory it follows the root horizontally (the
# user can still orbit and zoom). three.js's world is Y-up: meshcat's Z-up scene is rotated by
# -90 deg about X, and the camera's parents compose to the identity, so the camera and the
# orbit target live in three.js world coordinates.
_CAMERA_SCRIPT = """
(function () {
    var cfg = %s;
    var root = viewer.scene_tree.find(cfg.root).object;
    var last = null;
    function place() {
        root.updateWorldMatrix(true, false);
        var e = root.matrixWorld.elements, x = e[12], y = e[13], z = e[14];
        var cam = viewer.camera.position, target = viewer.controls.target;
        if (last === null) {
            target.set(x, y, z);
            cam.set(x + cfg.offset[0], y + cfg.offset[1], z + cfg.offset[2]);
        } else if (cfg.follow) {
            target.x += x - last[0]; target.z += z - last[2];
            cam.x += x - last[0]; cam.z += z - last[2];
        }
        if (last === null || x !== last[0] || z !== last[2]) {
            viewer.controls.update();
            viewer.set_dirty();
        }
        last = [x, y, z];
        requestAnimationFrame(place);
    }
    place();
})();
"""
_CAPTION_STYLE = ("position:absolute;top:10px;left:10px;z-index:10;padding:6px 10px;border-radius:4px;"
                  "background:rgba(255,255,255,0.85);font:15px/1.4 sans-serif;color:#111;pointer-events:none")
VIEW_OFFSET = np.array([-0.45, -1.0, 0.5])  # camera direction from the root, Z-up world


def write_html(design, path: str | os.PathLike, *, trajectory=None, fps=60, terrain=None, repetitions=1,
               caption=(), title: str | None = None) -> Path:
    """Write a self-contained HTML viewer of the design, atomically; returns the path.

    Args:
        trajectory: optional (T, B, 7) body world poses over time, position [m] then quaternion
            (x, y, z, w), bodies in morphology order; embedded as a meshcat animation, and the
            camera follows the root body.
        fps: animation frame rate [frames/s]: frame t plays at t / fps seconds.
        terrain: ground under the robot (see :func:`draw_ground`); flat when ``None``.
        repetitions: how many times the animation plays.
        caption: text lines shown over the view's top-left corner.
        title: the page title (default: the design id).
    """
    m = _morphology(design)
    vis = offline_visualizer()
    _draw_all(vis, m, trajectory, terrain, fps, repetitions)
    window = vis.window
    design_id = getattr(design, "id", None)
    window.title = title or (f"nlimb design {design_id}" if design_id else "nlimb design")
    if caption:
        window.overlay = (f'<div id="nlimb-caption" style="{_CAPTION_STYLE}">'
                          + "<br>".join(html.escape(line) for line in caption) + "</div>")
    pos, _ = m.rest_transforms()
    size = float(np.ptp(pos, axis=0).max()) + 2 * float(m.geom_radius.max()) if m.num_bodies else 0.5
    x, y, z = VIEW_OFFSET / np.linalg.norm(VIEW_OFFSET) * max(1.0, 2.2 * size)
    config = {"root": ["meshcat", *body_node(m, 0).split("/")], "offset": [x, z, -y],  # Z-up -> three.js Y-up
              "follow": trajectory is not None}
    window.script = _CAMERA_SCRIPT % json.dumps(config)
    path = Path(path)
    write_atomic(path, vis.static_html())
    return path
