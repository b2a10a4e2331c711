"""Rest geometry of a subject: bones, their meshes and anatomical landmarks.

A :class:`Subject` is what a subject source plugin (synthetic generator, user meshes)
produces and what the model builder consumes. Everything is in the subject's global
frame (X left, Y cranial, Z anterior) in metres, at rest. Bones are rigid; in the model
every bone's rest rotation is the identity, so local and global directions agree at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

VERTEBRAE = tuple([f"T{i}" for i in range(1, 13)] + [f"L{i}" for i in range(1, 6)])
SIDES = ("L", "R")  # subject's left (+X) and right (-X)
RIBS = tuple(f"rib_{s}{i}" for s in SIDES for i in range(1, 13))
BONE_KINDS = ("vertebra", "pelvis", "sternum", "rib")


@dataclass
class Bone:
    """One rigid bone.

    name : 'T1'..'T12', 'L1'..'L5', 'pelvis', 'sternum' (with costal cartilages),
           'rib_L1'..'rib_L12', 'rib_R1'..'rib_R12'
    kind : one of BONE_KINDS
    mesh : closed surface at rest [m]
    com  : (3,) centre of mass at rest [m] (homogeneous density)
    """

    name: str
    kind: str
    mesh: trimesh.Trimesh
    com: np.ndarray


@dataclass
class Subject:
    """A subject at rest.

    bones      : every bone; vertebrae T1..L5, 'pelvis', 'sternum' and 24 ribs
    endplates  : vertebra name -> (superior normal (3,), inferior normal (3,)), unit vectors
                 pointing cranially, at rest
    frames     : vertebra name -> (3, 3) anatomical frame at rest, columns
                 (lateral, axial, anterior); used for axial rotation
    rib_heads  : rib name -> vertebra it articulates with
    skin       : closed torso skin surface at rest, or None
    meta       : generator parameters and derived numbers (target Cobb, ...), JSON-able
    """

    name: str
    bones: list[Bone]
    endplates: dict[str, tuple[np.ndarray, np.ndarray]]
    frames: dict[str, np.ndarray]
    rib_heads: dict[str, str]
    skin: trimesh.Trimesh | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def bone(self, name: str) -> Bone:
        for b in self.bones:
            if b.name == name:
                return b
        raise KeyError(f"subject {self.name!r} has no bone {name!r}; bones: {[b.name for b in self.bones]}")

    @property
    def names(self) -> list[str]:
        return [b.name for b in self.bones]
