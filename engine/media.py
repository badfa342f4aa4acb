"""Pictures and clips of designs, drawn headless on the CPU with Pillow (no display, no GPU).

A small orthographic renderer: each capsule projects to a stadium (a thick line with round
ends) of its radius, drawn far to near over the ground, with its shadow on the ground below.
The camera looks at the robot's root from behind its left side and above, and follows it.

- :func:`render_frame`: one picture of body poses (B, 7), position [m] + quaternion (x, y, z, w).
- :func:`write_gait_gif`: a trajectory (T, B, 7) as an animated GIF, captioned.
- :func:`write_design_grid`: a picture grid of designs at rest, one caption each.

Units are SI (m, s); the world is Z-up.
"""

from __future__ import annotations

import io
import math
import os
import zlib
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..files import write_atomic
from ..grammar.morphology import Morphology, matrix_to_quat, quat_to_matrix

__all__ = ["render_frame", "write_gait_gif", "write_design_grid", "rest_poses", "terrain_parts", "part_rgb"]

# One colour per body kind (part), the viewer's; unknown parts get a stable colour from their name.
PART_COLORS = {
    "big_body_link": 0x2E5C8A,
    "small_body_link": 0x5B8FC7,
    "big_limb_link": 0xC8642B,
    "small_limb_link": 0xEBA150,
}
FALLBACK_COLORS = (0x6A9A48, 0x9C5BB5, 0xC2464B, 0x3C9D9B, 0x8C7A3E, 0x5F6B7A)
SKY = (226, 232, 240)
GROUND_TILE = 0.5  # m: the checkerboard that shows the robot moving under a following camera
GROUND_SAMPLE = 0.1  # m: uneven ground is drawn as quads of this size (heightfields resampled)
GAP_DEPTH_SHOWN = 0.3  # m: ground deeper than this below z = 0 is drawn at this depth
# Camera: looking along this direction (from behind the robot's left side, and above).
VIEW_DIR = np.array([0.55, 0.8, -0.45])


def part_color(part: str) -> int:
    """The 0xRRGGBB colour of a body kind."""
    if part in PART_COLORS:
        return PART_COLORS[part]
    return FALLBACK_COLORS[zlib.crc32(part.encode()) % len(FALLBACK_COLORS)]


def part_rgb(part: str) -> tuple[int, int, int]:
    c = part_color(part)
    return (c >> 16) & 255, (c >> 8) & 255, c & 255


def rest_poses(m: Morphology) -> np.ndarray:
    """(B, 7) body world poses at rest, the root at its rest height."""
    pos, rot = m.rest_transforms()
    pos = pos + np.array([0.0, 0.0, m.rest_root_height])
    return np.array([[*pos[b], *matrix_to_quat(rot[b])] for b in range(m.num_bodies)])


def terrain_parts(terrain):
    """``(heights (nx, ny) [m], cell [m], origin (x, y) [m])`` of a Heightfield or such a tuple."""
    if hasattr(terrain, "heights"):
        return np.asarray(terrain.heights, float), float(terrain.cell), tuple(map(float, terrain.origin))
    heights, cell, origin = terrain
    return np.asarray(heights, float), float(cell), tuple(map(float, origin))


def _morphology(design) -> Morphology:
    return design if isinstance(design, Morphology) else design.morphology


class _Camera:
    """Orthographic projection centred on ``target`` [m], ``scale`` px/m, image ``size`` px."""

    def __init__(self, target, scale: float, size: tuple[int, int]):
        f = VIEW_DIR / np.linalg.norm(VIEW_DIR)
        right = np.cross(f, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        self.forward, self.right, self.up = f, right, np.cross(right, f)
        self.target, self.scale, self.size = np.asarray(target, float), float(scale), size

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (..., 2) and depth (...) [m] of world points (..., 3)."""
        d = np.asarray(p, float) - self.target
        x = self.size[0] / 2 + self.scale * (d @ self.right)
        y = self.size[1] / 2 - self.scale * (d @ self.up)
        return np.stack([x, y], axis=-1), d @ self.forward

    def ground_window(self, z: float = 0.0) -> tuple[float, float, float, float]:
        """World (x0, x1, y0, y1) [m] of the ground at height ``z`` that shows in the image."""
        w, h = self.size[0] / 2 / self.scale, self.size[1] / 2 / self.scale
        corners = [self.target + a * w * self.right + b * h * self.up for a in (-1, 1) for b in (-1, 1)]
        # Each image corner's ray along the view direction, down to the ground plane.
        hits = np.array([c + (z - c[2]) / self.forward[2] * self.forward for c in corners])
        return hits[:, 0].min(), hits[:, 0].max(), hits[:, 1].min(), hits[:, 1].max()


def _ground_height(terrain, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if terrain is None:
        return np.zeros(np.broadcast(x, y).shape)
    heights, cell, (ox, oy) = terrain
    i = np.clip(np.rint((x - ox) / cell).astype(int), 0, heights.shape[0] - 1)
    j = np.clip(np.rint((y - oy) / cell).astype(int), 0, heights.shape[1] - 1)
    return heights[i, j]


class _GroundTexture:
    """The ground seen from above over a window of the world: a checkerboard, lower ground
    darker (so gaps show as dark trenches), ``k`` px/m, pixel (0, 0) at world (x0, y1)."""

    def __init__(self, window, terrain, k: float):
        x0, x1, y0, y1 = window
        self.k = k = min(k, 4096 / max(x1 - x0, y1 - y0, 1e-3))  # bounded size whatever the path
        self.x0, self.y1 = x0, y1
        cols, rows = max(2, int(math.ceil((x1 - x0) * k))), max(2, int(math.ceil((y1 - y0) * k)))
        x = x0 + (np.arange(cols) + 0.5) / k
        y = y1 - (np.arange(rows) + 0.5) / k
        gx, gy = np.meshgrid(x, y)  # (rows, cols)
        gz = _ground_height(terrain, gx, gy)
        checker = ((np.floor(gx / GROUND_TILE) + np.floor(gy / GROUND_TILE)) % 2).astype(bool)
        shade = np.clip(1.0 + 1.2 * np.maximum(gz, -GAP_DEPTH_SHOWN), 0.3, 1.15)
        grey = np.minimum(255, np.where(checker, 196.0, 172.0) * shade)
        self.image = Image.fromarray(np.stack([grey, grey, grey * 0.95], -1).astype(np.uint8), "RGB")

    def draw(self, image: Image.Image, cam: _Camera) -> None:
        """Paste the ground (the plane z = 0) into ``image`` as ``cam`` sees it."""
        # Image pixel (X, Y) -> its ray's hit on z = 0 -> texture pixel: an affine map.
        W, H = cam.size
        f, r, u, t = cam.forward, cam.right, cam.up, cam.target

        def world(X, Y):
            a, b = (X - W / 2) / cam.scale, -(Y - H / 2) / cam.scale
            p = t + a * r + b * u
            return p - p[2] / f[2] * f

        o, ex, ey = world(0, 0), world(1, 0) - world(0, 0), world(0, 1) - world(0, 0)
        k = self.k
        coeffs = (k * ex[0], k * ey[0], k * (o[0] - self.x0), -k * ex[1], -k * ey[1], k * (self.y1 - o[1]))
        ground = self.image.transform(image.size, Image.Transform.AFFINE, coeffs, Image.Resampling.NEAREST,
                                      fillcolor=SKY)
        image.paste(ground)


def _capsules(m: Morphology, poses: np.ndarray):
    """World endpoints (G, 2, 3) and radii (G,) of the design's capsules at body ``poses``."""
    rot = np.array([quat_to_matrix(q) for q in poses[:, 3:]])
    b = m.geom_body
    a = poses[b, :3] + np.einsum("gij,gj->gi", rot[b], m.geom_from)
    c = poses[b, :3] + np.einsum("gij,gj->gi", rot[b], m.geom_to)
    return np.stack([a, c], axis=1), np.asarray(m.geom_radius, float)


def _stadium(draw, ends: np.ndarray, radius_px: float, fill) -> None:
    (ax, ay), (cx, cy) = ends
    r = max(radius_px, 0.5)
    draw.line([(ax, ay), (cx, cy)], fill=fill, width=max(1, int(round(2 * r))))
    for x, y in ((ax, ay), (cx, cy)):
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill)


def _draw_robot(draw, cam: _Camera, m: Morphology, poses: np.ndarray, terrain) -> None:
    ends, radius = _capsules(m, poses)
    # Shadows first: every capsule flattened onto the ground below it.
    shadow = ends.copy()
    shadow[..., 2] = _ground_height(terrain, ends[..., 0], ends[..., 1]) + 1e-3
    for g in range(len(radius)):
        _stadium(draw, cam.project(shadow[g])[0], radius[g] * cam.scale, (120, 120, 116))
    px, depth = cam.project(ends)
    for g in np.argsort(-depth.mean(-1)):
        rgb = np.array(part_rgb(m.body_part[m.geom_body[g]]), float)
        r = radius[g] * cam.scale
        _stadium(draw, px[g], r + 1.0, tuple((rgb * 0.45).astype(int)))  # outline: parts stay apart
        _stadium(draw, px[g], r, tuple(rgb.astype(int)))
        # A highlight along the capsule's top edge gives it some roundness.
        _stadium(draw, px[g] - [0.0, 0.35 * r], 0.35 * r, tuple(np.minimum(255, rgb * 1.25 + 30).astype(int)))


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def _caption(draw, lines: list[str], size: int) -> None:
    font = _font(size)
    pad = 4
    boxes = [draw.textbbox((0, 0), line, font=font) for line in lines]
    width = max(b[2] for b in boxes) + 2 * pad
    height = sum(b[3] - b[1] + 3 for b in boxes) + 2 * pad
    draw.rectangle([0, 0, width, height], fill=(255, 255, 255))
    y = pad
    for line, b in zip(lines, boxes):
        draw.text((pad, y - b[1]), line, fill=(20, 20, 20), font=font)
        y += b[3] - b[1] + 3


def _view_scale(m: Morphology, size: tuple[int, int]) -> float:
    """px/m so that the design at rest fills about half the image."""
    ends, radius = _capsules(m, rest_poses(m))
    extent = float(np.ptp(ends.reshape(-1, 3), axis=0).max() + 2 * radius.max())
    return 0.5 * min(size) / max(extent, 0.2)


def _ground_for(cam: _Camera, terrain, extra=None) -> _GroundTexture:
    """The ground under everything ``cam`` sees, widened to the window ``extra`` if given."""
    x0, x1, y0, y1 = cam.ground_window()
    if extra is not None:
        x0, x1, y0, y1 = min(x0, extra[0]), max(x1, extra[1]), min(y0, extra[2]), max(y1, extra[3])
    return _GroundTexture((x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5), terrain, cam.scale / 2)


def render_frame(design, poses=None, *, size=(400, 300), terrain=None, caption=(), target=None,
                 scale=None, ground=None) -> Image.Image:
    """One RGB picture of the design at body ``poses`` (B, 7), or at rest.

    Args:
        terrain: ground heights (a Heightfield or ``(heights, cell, origin)``); flat z = 0 when None.
        caption: text lines drawn in the top-left corner.
        target: world point [m] at the image centre (default: the bodies' centroid).
        scale: px/m (default: the design at rest fills about half the image).
        ground: a prepared ground texture (clips reuse one for every frame).
    """
    m = _morphology(design)
    poses = rest_poses(m) if poses is None else np.asarray(poses, float)
    heights = None if terrain is None else terrain_parts(terrain)
    cam = _Camera(poses[:, :3].mean(0) if target is None else target, scale or _view_scale(m, size), size)
    image = Image.new("RGB", size, SKY)
    (ground or _ground_for(cam, heights)).draw(image, cam)
    draw = ImageDraw.Draw(image)
    _draw_robot(draw, cam, m, poses, heights)
    if caption:
        _caption(draw, list(caption), max(10, size[1] // 22))
    return image


def write_gait_gif(design, trajectory, path: str | os.PathLike, *, control_dt: float, caption=(), terrain=None,
                   size=(400, 300), max_frames: int = 150) -> Path:
    """Write the trajectory (T, B, 7) as a looping GIF that plays in real time, atomically.

    The camera follows the bodies' centroid horizontally (its height stays that of the start,
    so falls show); at most ``max_frames`` frames, evenly spaced. Each frame adds the time [s] and the
    root's forward travel [m] to ``caption``.
    """
    m = _morphology(design)
    traj = np.asarray(trajectory, float)
    if traj.ndim != 3 or traj.shape[1:] != (m.num_bodies, 7) or len(traj) == 0:
        raise ValueError(f"trajectory must have shape (T, {m.num_bodies}, 7) with T >= 1, got {traj.shape}")
    stride = max(1, math.ceil(len(traj) / max_frames))
    scale = _view_scale(m, size)
    centre = traj[:, :, :3].mean(axis=1)  # (T, 3)
    z = centre[0, 2]
    heights = None if terrain is None else terrain_parts(terrain)
    first = _Camera((*centre[0, :2], z), scale, size).ground_window()
    last = _Camera((*centre[-1, :2], z), scale, size).ground_window()
    path_window = (min(first[0], last[0], traj[:, 0, 0].min() - 1), max(first[1], last[1], traj[:, 0, 0].max() + 1),
                   min(first[2], last[2], traj[:, 0, 1].min() - 1), max(first[3], last[3], traj[:, 0, 1].max() + 1))
    ground = _ground_for(_Camera((*centre[0, :2], z), scale, size), heights, path_window)
    frames = []
    for t in range(0, len(traj), stride):
        root = traj[t, 0, :3]
        lines = [*caption, f"t {t * control_dt:5.2f} s   x {root[0] - traj[0, 0, 0]:+.2f} m"]
        frames.append(render_frame(m, traj[t], size=size, terrain=terrain, caption=lines,
                                   target=(*centre[t, :2], z), scale=scale, ground=ground))
    buf = io.BytesIO()
    # One palette for every frame: fast, and no colour flicker between frames.
    palette = frames[0].quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                   duration=max(20, int(round(1000 * stride * control_dt))))
    path = Path(path)
    write_atomic(path, buf.getvalue())
    return path


def write_design_grid(designs, captions, path: str | os.PathLike, *, columns: int = 3, tile=(300, 220)) -> Path:
    """Write a PNG grid of the designs at rest, each tile with its caption lines, atomically."""
    designs = list(designs)
    if not designs:
        raise ValueError("no designs to draw")
    rows = -(-len(designs) // columns)
    cols = min(columns, len(designs))
    sheet = Image.new("RGB", (cols * tile[0], rows * tile[1]), (255, 255, 255))
    for k, (design, lines) in enumerate(zip(designs, captions)):
        picture = render_frame(design, size=tile, caption=lines)
        sheet.paste(picture, ((k % cols) * tile[0], (k // cols) * tile[1]))
    draw = ImageDraw.Draw(sheet)
    for c in range(1, cols):
        draw.line([(c * tile[0], 0), (c * tile[0], sheet.height)], fill=(255, 255, 255), width=2)
    for r in range(1, rows):
        draw.line([(0, r * tile[1]), (sheet.width, r * tile[1])], fill=(255, 255, 255), width=2)
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    path = Path(path)
    write_atomic(path, buf.getvalue())
    return path
