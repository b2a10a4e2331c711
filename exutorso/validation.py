"""Input checks shared by the case parser, the model builder and the study runner.

* :func:`closest` suggests the valid key nearest a misspelt one (``difflib``).
* :func:`estimate_memory_mib` / :func:`check_memory`: the peak memory of a run from its
  tet count, fitted to the benchmarks (``benchmarks/results/latest.json``: 805, 1359 and
  2306 MiB peak RSS at 18.9k, 49.5k and 104k tets: 470 MiB + 18 kB per tet), with a
  factor 1.5 for the sensitivity solves; a mesh that will not fit in the memory
  available is refused before meshing.
"""

from __future__ import annotations

import difflib

import numpy as np
import os
from typing import Iterable

#: Peak-memory model of a run [MiB] = BASE + PER_TET * n_tets (see the module docstring).
MEMORY_BASE_MIB = 470.0
MEMORY_PER_TET_MIB = 0.0177
MEMORY_SAFETY = 1.5


def closest(key: str, valid: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the valid key closest to ``key``, or ``""``."""
    m = difflib.get_close_matches(str(key), [str(v) for v in valid], n=1, cutoff=0.6)
    return f" (did you mean {m[0]!r}?)" if m else ""


def estimate_memory_mib(n_tets: int) -> float:
    """Estimated peak memory [MiB] of a run with ``n_tets`` tetrahedra."""
    return MEMORY_SAFETY * (MEMORY_BASE_MIB + MEMORY_PER_TET_MIB * n_tets)


def available_memory_mib() -> float:
    """Memory available to a new process [MiB] (``MemAvailable``; the physical memory
    if /proc/meminfo cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20


def check_memory(n_tets: int, where: str, available_mib: float | None = None) -> None:
    """Refuse a mesh whose estimated peak memory exceeds the memory available."""
    need = estimate_memory_mib(n_tets)
    have = available_memory_mib() if available_mib is None else available_mib
    if need > have:
        fit = max(0, int((have / MEMORY_SAFETY - MEMORY_BASE_MIB) / MEMORY_PER_TET_MIB))
        raise ValueError(f"{where}: tissue.n_tets = {n_tets} needs about {need / 1024:.1f} GiB "
                         f"(estimated), but only {have / 1024:.1f} GiB are available; at most about "
                         f"{fit} tets fit (the default is 20000)")


def segments_cross(o, d, v0, v1, v2, eps=1e-9, inside: float = 0.0):
    """Möller-Trumbore for segments ``o + t d``, ``0 < t < 1``, against triangles (all ``(n, 3)``);
    ``inside > 0``: only crossings at least that far inside the triangle (barycentric), not on
    its edges."""
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(d, axis=1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    sv = o - v0
    u = np.einsum("ij,ij->i", sv, p) * inv
    q = np.cross(sv, e1)
    v = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    if inside > 0:
        return ok & (u > inside) & (v > inside) & (u + v < 1 - inside) & (t > 1e-9) & (t < 1 - 1e-9)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9) & (t < 1 - 1e-9)




def _sphere_pairs(c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``(m, 2)`` index pairs ``i < j`` of the spheres (centres ``c``, radii ``r``) that may
    overlap: a superset of ``|c_i - c_j| <= r_i + r_j`` in which every pair is within
    ``2 r_small`` or involves a large sphere. The faces up to four times the median radius
    are paired by one k-d tree query at twice that radius; each larger face is paired with
    every face within its own radius plus the largest. (One query at twice the largest
    radius, as before, paired every face with every other on a surface with a few large
    faces, such as the flat cap of a cylinder: at 35k faces that took 24 GB.)"""
    from scipy.spatial import cKDTree

    n = len(c)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    r_small = 4.0 * float(np.median(r))
    small = np.flatnonzero(r <= r_small)
    big = np.flatnonzero(r > r_small)
    out = []
    if len(small) >= 2:
        ps = cKDTree(c[small]).query_pairs(2.0 * r_small, output_type="ndarray")
        out.append(small[ps])
    if len(big):
        tree = cKDTree(c)
        r_max = float(r.max())
        for b, near in zip(big, tree.query_ball_point(c[big], r[big] + r_max)):
            near = np.asarray(near, dtype=np.int64)
            near = near[near != b]
            out.append(np.stack([np.minimum(near, b), np.maximum(near, b)], axis=1))
    pairs = np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)
    return np.unique(pairs.astype(np.int64), axis=0) if len(pairs) else pairs.reshape(0, 2).astype(np.int64)


def self_intersections(vertices, faces, limit: int = 5) -> list[tuple[int, int]]:
    """Pairs of faces ``(i, j)`` of a triangle surface that cross each other (an edge of
    one passes through the other), at most ``limit``; empty for a surface without
    self-intersections. Candidate pairs are the faces whose bounding spheres overlap
    (:func:`_sphere_pairs`); faces sharing a vertex are not tested (coplanar overlaps
    are not detected)."""
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=int)
    T = V[F]                                                    # (n, 3, 3)
    c = T.mean(axis=1)
    r = np.linalg.norm(T - c[:, None], axis=2).max(axis=1)
    pairs = _sphere_pairs(c, r)
    if len(pairs) == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(c[i] - c[j], axis=1) <= r[i] + r[j]
    share = (F[i][:, :, None] == F[j][:, None, :]).any(axis=(1, 2))
    i, j = i[near & ~share], j[near & ~share]
    hit = np.zeros(len(i), dtype=bool)
    for a, b in ((i, j), (j, i)):
        for k in range(3):
            o, d = T[a, k], T[a, (k + 1) % 3] - T[a, k]
            hit |= segments_cross(o, d, T[b, 0], T[b, 1], T[b, 2])
    return [(int(x), int(y)) for x, y in zip(i[hit][:limit], j[hit][:limit])]
