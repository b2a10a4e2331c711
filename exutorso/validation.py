"""Input checks shared by the case parser, the model builder and the study runner.

* :func:`closest` suggests the valid key nearest a misspelt one (``difflib``).
* :func:`estimate_memory_mib` / :func:`check_memory`: the peak memory of a run from its
  tet count, fitted to the benchmarks (``benchmarks/results/latest.json``: 805, 1359 and
  2306 MiB peak RSS at 18.9k, 49.5k and 104k tets: 470 MiB + 18 kB per tet), with a
  factor 1.5 for the sensitivity solves; a mesh that will not fit in the memory
  available is refused before meshing.
* :func:`self_intersections`: the faces of a triangle surface that cross each other, the
  one test of the skin check, the carved mesher's bone surfaces and the brace-mesh check.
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


def self_intersections(vertices, faces, limit: int | None = 5) -> list[tuple[int, int]]:
    """Pairs of faces ``(i, j)``, ``i < j``, of the triangle surface ``(vertices, faces)`` that
    cross each other (an edge of one passes through the inside of the other), sorted, at most
    ``limit`` (``None``: all); empty for a surface without self-intersections. Vertices
    closer than 1e-9 of the surface's size count as one (a shell of parts that meet, e.g.
    two halves at a hinge line, or a surface read from STL), an edge is not tested against
    the triangles it shares a vertex with, and only crossings inside a triangle count, not on
    its edges or at an edge's ends: parts that touch (a vertex of one on an edge of the
    other) do not cross, and neither are an edge exactly through an edge and coplanar
    overlaps detected (configurations of measure zero). The candidates are
    found with an R-tree of the triangles' bounding boxes, queried with every edge's box; the
    segment-triangle test is :func:`segments_cross`. Used by the skin check, the carved
    mesher's bone surfaces and the brace-mesh check."""
    from rtree import index

    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    if len(F) == 0:
        return []
    scale = float(np.ptp(V, axis=0).max()) or 1.0
    # coincident vertices are one (a shell of parts that meet, e.g. two halves at a hinge line)
    _, first, weld = np.unique(np.round(V / (1e-9 * scale)), axis=0, return_index=True, return_inverse=True)
    F = np.asarray(first[weld.ravel()][F], np.int64)
    T = V[F]
    lo, hi = T.min(axis=1), T.max(axis=1)
    eps = 1e-12 * scale
    prop = index.Property()
    prop.dimension = 3
    tree = index.Index(((i, (*lo[i] - eps, *hi[i] + eps), None) for i in range(len(F))), properties=prop)
    E = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    a, b = V[E[:, 0]], V[E[:, 1]]
    ids, counts = tree.intersection_v(np.minimum(a, b), np.maximum(a, b))
    edge = np.repeat(np.arange(len(E)), np.asarray(counts, np.int64))
    tri = np.asarray(ids, np.int64)
    shared = np.any(F[tri] == E[edge, 0][:, None], axis=1) | np.any(F[tri] == E[edge, 1][:, None], axis=1)
    edge, tri = edge[~shared], tri[~shared]
    if not len(tri):
        return []
    p0 = V[E[edge, 0]]
    hit = segments_cross(p0, V[E[edge, 1]] - p0, T[tri, 0], T[tri, 1], T[tri, 2], eps=1e-14, inside=1e-9)
    # the triangle of each crossing edge that owns it: report triangle pairs
    owner = {tuple(sorted(k)): i for i, f in enumerate(F) for k in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    pairs = sorted({tuple(sorted((owner[tuple(E[e])], int(t)))) for e, t in zip(edge[hit], tri[hit])})
    return [(int(x), int(y)) for x, y in pairs[:limit]]
