"""The observation contract between the engine and the learner, in one place.

The engine hands the learner a dict of torch tensors per control step, padded per env to the
grammar's maxima (B bodies, G geoms, D dofs; E envs):

============  ===========  ==================================================================
key           shape        contents
============  ===========  ==================================================================
body          (E, B, 17)   mass, 1/mass, COM rel. root (world axes, 3), world inertia about
                           COM (xx, yy, zz, xy, xz, yz), lin. vel. world (3), ang. vel. (3)
geom          (E, G, 9)    capsule end points rel. root (3 + 3), radius, density, friction
dof           (E, D, 12)   q, qdot, world axis (3), lower, upper, gear, armature, stiffness,
                           damping, q scaled to [-1, 1] by its limits
global        (E, 14)      root height, root quat (xyzw), root lin./ang. vel. in root frame
                           (3 + 3), unit direction to target in root frame (3)
terrain       (E, 140)     14 x 10 heights relative to the root
geom_body     (E, G) int   body index of each geom, -1 for padding
dof_body      (E, D) int   body index of each dof, -1 for padding
body_parent   (E, B) int   parent body index, -1 for the root and for padding
body_mask     (E, B) bool  real bodies (depth-first order, root at index 0)
geom_mask     (E, G) bool  real geoms
dof_mask      (E, D) bool  real dofs
============  ===========  ==================================================================

Actions are (E, D) in [-1, 1]; padded entries are ignored by the engine.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Mapping

import torch

# Feature widths of the contract above. The engine may change them; everything in learn/
# reads them from an ObsSpec, so these constants are only defaults.
BODY_DIM = 17
GEOM_DIM = 9
DOF_DIM = 12
GLOBAL_DIM = 14
TERRAIN_DIM = 140

# Size of the learned positional-encoding tables. The hexapod grammar's largest design has
# 15 bodies and 30 dofs; one spare slot each.
MAX_BODIES = 16
MAX_DOFS = 32

# Float features, normalised by the running normaliser.
FEATURE_KEYS: tuple[str, ...] = ("body", "geom", "dof", "global", "terrain")
# Per-entity features and the mask that says which entries are real.
ENTITY_MASKS: Mapping[str, str] = {"body": "body_mask", "geom": "geom_mask", "dof": "dof_mask"}
# Design structure: static per design, never normalised.
INDEX_KEYS: tuple[str, ...] = ("geom_body", "dof_body", "body_parent")
MASK_KEYS: tuple[str, ...] = ("body_mask", "geom_mask", "dof_mask")
STRUCTURE_KEYS: tuple[str, ...] = INDEX_KEYS + MASK_KEYS
OBS_KEYS: tuple[str, ...] = FEATURE_KEYS + STRUCTURE_KEYS

Obs = dict[str, torch.Tensor]


@dataclass(frozen=True)
class ObsSpec:
    """Feature widths of the observation dict, and the largest design the model must handle.

    ``max_bodies`` sizes the positional-encoding tables (B must not exceed it); ``max_dofs``
    sizes the per-dof-slot log-std when that mode is used (D must not exceed it).
    """

    body_dim: int = BODY_DIM
    geom_dim: int = GEOM_DIM
    dof_dim: int = DOF_DIM
    global_dim: int = GLOBAL_DIM
    terrain_dim: int = TERRAIN_DIM
    max_bodies: int = MAX_BODIES
    max_dofs: int = MAX_DOFS

    def feature_dims(self) -> dict[str, int]:
        """Width of the last axis of every float feature, by key."""
        return {
            "body": self.body_dim,
            "geom": self.geom_dim,
            "dof": self.dof_dim,
            "global": self.global_dim,
            "terrain": self.terrain_dim,
        }

    def to_dict(self) -> dict[str, int]:
        return asdict(self)

    def validate(self, obs: Mapping[str, torch.Tensor]) -> None:
        """Raise ValueError if ``obs`` breaks the contract. Checks shapes and dtypes only
        (metadata), so it never synchronises with the device."""
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise ValueError(f"observation is missing keys {missing}")
        E, B = obs["body_mask"].shape
        G = obs["geom_mask"].shape[1]
        D = obs["dof_mask"].shape[1]
        want = {
            "body": (E, B, self.body_dim),
            "geom": (E, G, self.geom_dim),
            "dof": (E, D, self.dof_dim),
            "global": (E, self.global_dim),
            "terrain": (E, self.terrain_dim),
            "geom_body": (E, G),
            "dof_body": (E, D),
            "body_parent": (E, B),
            "geom_mask": (E, G),
            "dof_mask": (E, D),
        }
        for k, shape in want.items():
            if tuple(obs[k].shape) != shape:
                raise ValueError(f"obs[{k!r}] has shape {tuple(obs[k].shape)}, expected {shape}")
        for k in FEATURE_KEYS:
            if not obs[k].is_floating_point():
                raise ValueError(f"obs[{k!r}] must be floating point, got {obs[k].dtype}")
        for k in MASK_KEYS:
            if obs[k].dtype != torch.bool:
                raise ValueError(f"obs[{k!r}] must be bool, got {obs[k].dtype}")
        for k in INDEX_KEYS:
            if obs[k].is_floating_point() or obs[k].dtype == torch.bool:
                raise ValueError(f"obs[{k!r}] must be an integer tensor, got {obs[k].dtype}")
        if B > self.max_bodies:
            raise ValueError(f"{B} body slots exceed ObsSpec.max_bodies={self.max_bodies}")
