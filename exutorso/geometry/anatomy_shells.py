"""The closed mesh primitives the synthetic skeleton (:mod:`exutorso.geometry.anatomy`) is
built of, and the small vector helpers of its construction.

Meshes: every bone is a set of disjoint closed shells (convex hulls, elliptic cylinders,
boxes, swept tubes with capped ends), concatenated; they are watertight with outward
normals, so ``mesh.volume``/``mesh.center_mass`` are the true volume and homogeneous
centre of mass.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

_EX, _EY, _EZ = np.eye(3)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _smooth_cum(v: np.ndarray) -> np.ndarray:
    """Integral of a (1 - cos) bump, normalised: 0 at v<=0, 1 at v>=1, smooth."""
    v = np.clip(v, 0.0, 1.0)
    return v - np.sin(2 * np.pi * v) / (2 * np.pi)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _normal(psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit vector with frontal tilt psi (atan2(x, y)) and sagittal tilt theta (atan2(z, y))."""
    return _unit(np.stack([np.tan(psi), np.ones_like(psi), np.tan(theta)], axis=-1))


def _frames(axial: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(n, 3, 3) frames, columns (lateral, axial, anterior), rotated by phi about axial."""
    ant0 = _unit(_EZ - (axial @ _EZ)[:, None] * axial)
    lat0 = np.cross(axial, ant0)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    ant = c * ant0 + s * lat0
    lat = c * lat0 - s * ant0
    return np.stack([lat, axial, ant], axis=-1)


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    m = trimesh.convex.convex_hull(np.asarray(points, dtype=float))
    if not m.is_watertight:  # pragma: no cover - qhull always closes
        raise RuntimeError("convex hull is not closed")
    return m


def _box(center, axes, half) -> trimesh.Trimesh:
    """Box with orthonormal axes (3 columns) and half extents."""
    axes = np.asarray(axes, float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    pts = np.asarray(center, float) + (corners * np.asarray(half, float)) @ axes.T
    return _hull(pts)


def _elliptic_body(a: float, b: float, h: float, ws: float, wi: float, n: int = 28) -> trimesh.Trimesh:
    """Elliptic cylinder (semi-axes a along x, b along z) with endplates y = +-h/2 - x tan(w)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, z = a * np.cos(t), b * np.sin(t)
    top = np.stack([x, h / 2 - x * math.tan(ws), z], 1)
    bot = np.stack([x, -h / 2 - x * math.tan(wi), z], 1)
    return _hull(np.vstack([top, bot]))


def _tube(path: np.ndarray, half_w: float, half_h: float, n: int = 12) -> trimesh.Trimesh:
    """Tube with elliptic section swept along ``path`` (m, 3), capped at both ends.

    half_w is the semi-axis in the horizontal normal direction, half_h the one closest
    to vertical.
    """
    path = np.asarray(path, float)
    m = len(path)
    tan = np.gradient(path, axis=0)
    tan = _unit(tan)
    nrm = np.cross(_EY, tan)
    bad = np.linalg.norm(nrm, axis=1) < 1e-6
    nrm[bad] = np.cross(_EX, tan[bad])
    nrm = _unit(nrm)
    bin_ = np.cross(tan, nrm)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = (half_w * np.cos(a))[None, :, None] * nrm[:, None, :] + (half_h * np.sin(a))[None, :, None] * bin_[:, None, :]
    verts = (path[:, None, :] + ring).reshape(-1, 3)
    faces = []
    for i in range(m - 1):
        for j in range(n):
            p, q = i * n + j, i * n + (j + 1) % n
            faces.append([p, q, q + n])
            faces.append([p, q + n, p + n])
    c0, c1 = m * n, m * n + 1
    verts = np.vstack([verts, path[0], path[-1]])
    for j in range(n):
        faces.append([c0, (j + 1) % n, j])
        faces.append([c1, (m - 1) * n + j, (m - 1) * n + (j + 1) % n])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _concat(shells: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    mesh = trimesh.util.concatenate(shells)
    mesh.merge_vertices()
    return mesh


def _resample(path: np.ndarray, arc: np.ndarray, step: float) -> np.ndarray:
    """Points along a polyline at about ``step`` spacing (keeps both ends)."""
    L = arc[-1] - arc[0]
    m = max(int(math.ceil(L / step)), 2) + 1
    t = np.linspace(arc[0], arc[-1], m)
    return np.stack([np.interp(t, arc, path[:, j]) for j in range(3)], 1)
