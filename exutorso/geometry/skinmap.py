"""Anatomical coordinates on the skin, for placing pads and carrying force fields.

Each skin node gets ``(level, angle)``:

* ``level``: its height as a fractional vertebral level, interpolated between the
  centres of mass of T1 (level 1) ... L5 (level 17) (extrapolated linearly beyond);
* ``angle``: its direction around the trunk in the transverse plane, measured about the
  centroid of the skin nodes at that height, in radians from the subject's left (+X)
  towards anterior (+Z): 0 = left, pi/2 = anterior, pi = right, -pi/2 = posterior.

Two subjects' skins correspond where these coordinates agree, which is the
correspondence map used to transfer a brace force field from one subject to another
(docs/theory.md, "Loads and supports").
"""

from __future__ import annotations

import numpy as np

from .subject import VERTEBRAE


def vertebra_heights(bone_names: list[str], com: np.ndarray) -> np.ndarray:
    """``(17,)`` heights (Y) of the centres of mass of T1..L5 [m]."""
    return np.array([com[bone_names.index(v), 1] for v in VERTEBRAE])


def fractional_level(y: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Vertebral level (1 = T1 ... 17 = L5) of heights ``y``; linear beyond the ends."""
    lv = np.arange(1, len(heights) + 1, dtype=float)
    order = np.argsort(heights)
    h, l = heights[order], lv[order]
    out = np.interp(y, h, l)
    lo, hi = y < h[0], y > h[-1]
    out[lo] = l[0] + (y[lo] - h[0]) * (l[1] - l[0]) / (h[1] - h[0])
    out[hi] = l[-1] + (y[hi] - h[-1]) * (l[-1] - l[-2]) / (h[-1] - h[-2])
    return out


def level_height(level: float, heights: np.ndarray) -> float:
    """Height of a (fractional) vertebral level [m]."""
    lv = np.arange(1, len(heights) + 1, dtype=float)
    return float(np.interp(level, lv, heights))


def ring_centres(points: np.ndarray, n_bins: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Centroid ``(x, z)`` of the skin nodes per height bin, smoothed; returns (bin heights, centres)."""
    y = points[:, 1]
    edges = np.linspace(y.min(), y.max(), n_bins + 1)
    mids, cents = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (y >= a) & (y <= b)
        if sel.sum() >= 3:
            mids.append(0.5 * (a + b))
            cents.append(points[sel][:, [0, 2]].mean(axis=0))
    return np.array(mids), np.array(cents)


def skin_coordinates(points: np.ndarray, bone_names: list[str], com: np.ndarray,
                     skin_points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(level, angle)`` of points ``(n, 3)`` on a skin (see the module docstring).

    ``skin_points``: all the skin's points, whose ring centroids define the angle; by
    default ``points`` itself (then it must be the whole skin, not a patch of it).
    """
    heights = vertebra_heights(bone_names, com)
    level = fractional_level(points[:, 1], heights)
    my, mc = ring_centres(points if skin_points is None else skin_points)
    cx = np.interp(points[:, 1], my, mc[:, 0])
    cz = np.interp(points[:, 1], my, mc[:, 1])
    angle = np.arctan2(points[:, 2] - cz, points[:, 0] - cx)
    return level, angle


def mean_level_spacing(bone_names: list[str], com: np.ndarray) -> float:
    """Mean height of one vertebral level [m]."""
    h = vertebra_heights(bone_names, com)
    return float(abs(h[0] - h[-1]) / (len(h) - 1))


#: the cranial axis (+Y)
CRANIAL = np.array([0.0, 1.0, 0.0])


def skin_frames(normals: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` orthonormal frames ``[n, t1, t2]`` (rows) of skin points from their outward
    normals: ``t1`` the cranial axis projected on the tangent plane, ``t2 = n x t1``."""
    n = np.asarray(normals, dtype=float)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    t1 = CRANIAL - (n @ CRANIAL)[:, None] * n
    norm = np.linalg.norm(t1, axis=1, keepdims=True)
    if np.any(norm < 1e-6):
        raise ValueError(f"{int(np.sum(norm < 1e-6))} skin points have a normal along the cranial axis (a "
                         "horizontal skin patch, such as the torso's end caps): no cranial tangent there")
    t1 /= norm
    return np.stack([n, t1, np.cross(n, t1)], axis=1)
