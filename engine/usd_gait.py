"""A design's gait as an animated USD stage: the physics asset of :mod:`nlimb.engine.usd`, each
body's transform time-sampled from a trajectory, a ground plane, and display colours, so that
usdview or Blender plays it.

Time codes are control steps: ``timeCodesPerSecond`` is the playback rate [frames/s]; frame t
holds the body poses of the trajectory's step ``t * stride``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..files import write_atomic
from .media import part_rgb
from .usd import ROBOT_PATH, build_stage

__all__ = ["write_gait_usd", "GROUND_PATH"]

GROUND_PATH = "/World/Ground"
GROUND_MARGIN = 2.0  # m of ground around the whole path


def write_gait_usd(design, trajectory, path: str | os.PathLike, *, control_dt: float, max_frames: int = 600) -> Path:
    """Write the trajectory (T, B, 7) of body world poses (position [m], quaternion x, y, z, w)
    as an animated ``.usda``, atomically; at most ``max_frames`` time samples, played in real
    time. Returns the path."""
    from pxr import Gf, UsdGeom, Vt  # usd-core: optional, heavy

    m = design if hasattr(design, "num_bodies") else design.morphology
    traj = np.asarray(trajectory, float)
    if traj.ndim != 3 or traj.shape[1:] != (m.num_bodies, 7) or len(traj) == 0:
        raise ValueError(f"trajectory must have shape (T, {m.num_bodies}, 7) with T >= 1, got {traj.shape}")
    path = Path(path)
    if path.suffix.lower() != ".usda":
        raise ValueError(f"an animated gait is written as text USD: the path must end in .usda, not {path.suffix!r}")
    stride = max(1, math.ceil(len(traj) / max_frames))
    frames = traj[::stride]
    stage = build_stage(design)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(len(frames) - 1)
    stage.SetTimeCodesPerSecond(1.0 / (stride * control_dt))
    stage.SetFramesPerSecond(1.0 / (stride * control_dt))

    bodies = {}
    for prim in stage.GetPrimAtPath(ROBOT_PATH).GetChildren():
        index = prim.GetAttribute("nlimb:bodyIndex")
        if index and index.HasValue():
            bodies[int(index.Get())] = prim
    for b, prim in bodies.items():
        translate, orient = UsdGeom.Xformable(prim).GetOrderedXformOps()[:2]
        for t, pose in enumerate(frames[:, b]):
            translate.Set(Gf.Vec3d(*pose[:3]), t)
            x, y, z, w = pose[3:] / np.linalg.norm(pose[3:])
            orient.Set(Gf.Quatd(w, x, y, z), t)
        rgb = Gf.Vec3f(*(c / 255 for c in part_rgb(m.body_part[b])))
        for child in prim.GetChildren():
            if child.IsA(UsdGeom.Gprim):
                UsdGeom.Gprim(child).CreateDisplayColorAttr(Vt.Vec3fArray([rgb]))

    lo = frames[:, :, :2].min(axis=(0, 1)) - GROUND_MARGIN
    hi = frames[:, :, :2].max(axis=(0, 1)) + GROUND_MARGIN
    ground = UsdGeom.Mesh.Define(stage, GROUND_PATH)
    ground.CreatePointsAttr([Gf.Vec3f(lo[0], lo[1], 0), Gf.Vec3f(hi[0], lo[1], 0), Gf.Vec3f(hi[0], hi[1], 0),
                             Gf.Vec3f(lo[0], hi[1], 0)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    ground.CreateExtentAttr([Gf.Vec3f(lo[0], lo[1], 0), Gf.Vec3f(hi[0], hi[1], 0)])
    ground.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.72, 0.72, 0.69)]))
    write_atomic(path, stage.GetRootLayer().ExportToString())
    return path
