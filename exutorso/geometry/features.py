"""Feature points (OBB corners of the vertebrae and pelvis) and spinal angles.

The feature vector ``z`` stacks the 8 corners of an oriented bounding box around each of
T1-L5 and the pelvis, moved rigidly with its bone (docs/theory.md, "Sensitivities"): ``(144, 3)``
for the 18 boxes. The Cobb angle is measured on endplate normals projected on the
frontal plane; it is reported, not used as a feature (it is not differentiable).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FEATURE_BONES = tuple([f"T{i}" for i in range(1, 13)] + [f"L{i}" for i in range(1, 6)] + ["pelvis"])


@dataclass
class FeatureLayout:
    """Which bone each corner belongs to.

    bone_index : (n_corners,) index into the model's bones
    bone_name  : (n_corners,) names
    local      : (n_corners, 3) corner relative to the bone's centre of mass at rest [m]
    """

    bone_index: np.ndarray
    bone_name: np.ndarray
    local: np.ndarray

    @property
    def n_corners(self) -> int:
        return len(self.bone_index)


def obb_corners(vertices: np.ndarray) -> np.ndarray:
    """``(8, 3)`` corners of the minimum-volume oriented bounding box of a point set [m]."""
    import trimesh

    box = trimesh.PointCloud(np.asarray(vertices, dtype=float)).bounding_box_oriented
    return np.asarray(box.vertices, dtype=float)


def frontal_tilt(n: np.ndarray) -> np.ndarray:
    """Signed tilt of cranial normals ``(..., 3)`` in the frontal (X-Y) plane [rad].

    Positive when the normal leans towards +X (the subject's left).
    """
    n = np.asarray(n, dtype=float)
    return np.arctan2(n[..., 0], n[..., 1])


def cobb_angle(superior: np.ndarray, inferior: np.ndarray, names: list[str] | tuple[str, ...]) -> tuple[float, str, str]:
    """Frontal-plane Cobb angle: the largest angle between the superior endplate of one
    vertebra and the inferior endplate of a vertebra below it.

    superior, inferior : (n, 3) cranial endplate normals, ordered from cranial to caudal
    names              : (n,) vertebra names in the same order
    Returns (angle [deg], upper end vertebra, lower end vertebra).
    """
    superior = np.asarray(superior, dtype=float)
    inferior = np.asarray(inferior, dtype=float)
    n = len(names)
    if superior.shape != (n, 3) or inferior.shape != (n, 3):
        raise ValueError(f"cobb_angle: expected ({n}, 3) normals, got {superior.shape} and {inferior.shape}")
    if n < 2:
        raise ValueError("cobb_angle: needs at least two vertebrae")
    ts = frontal_tilt(superior)
    ti = frontal_tilt(inferior)
    diff = np.abs(ts[:, None] - ti[None, :])
    diff = np.triu(diff, k=1)  # upper vertebra i strictly above lower vertebra j
    i, j = np.unravel_index(np.argmax(diff), diff.shape)
    return float(np.degrees(diff[i, j])), names[i], names[j]


def sagittal_angle(superior_upper: np.ndarray, inferior_lower: np.ndarray) -> float:
    """Angle between two cranial endplate normals projected on the sagittal (Y-Z) plane [deg]."""
    a = np.arctan2(superior_upper[2], superior_upper[1])
    b = np.arctan2(inferior_lower[2], inferior_lower[1])
    return float(np.degrees(abs(a - b)))


def axial_rotation(frame: np.ndarray) -> float:
    """Axial rotation of a vertebra frame (columns lateral, axial, anterior) about the
    vertical: the angle of its anterior axis projected on the transverse (X-Z) plane,
    measured from +Z, positive towards +X [deg] (a Stokes-type projected angle)."""
    a = frame[:, 2]
    return float(np.degrees(np.arctan2(a[0], a[2])))
