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


def box_pairs(lo_a, hi_a, lo_b, hi_b, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The pairs ``(i, j)`` of an axis-aligned box ``i`` of set A (corners ``lo_a``, ``hi_a``,
    ``(n, 3)``) and a box ``j`` of set B that overlap (closed boxes, grown by ``eps``), each
    pair once, sorted by ``i`` then ``j``. A uniform grid of cells the size of the median
    box of B: every box is listed in each cell it touches, the lists of a cell are joined, their
    boxes compared, and a pair kept in the one cell of its overlap's lower corner.
    Vectorised: the self-intersection test of a surface of 82k triangles takes 0.8 s with
    it, 1.5 s with an R-tree of the triangles (docs/theory.md, "User meshes")."""
    lo_a, hi_a = np.asarray(lo_a, float) - eps, np.asarray(hi_a, float) + eps
    lo_b, hi_b = np.asarray(lo_b, float) - eps, np.asarray(hi_b, float) + eps
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not len(lo_a) or not len(lo_b):
        return empty
    origin = np.minimum(lo_a.min(axis=0), lo_b.min(axis=0))
    span = np.maximum(np.maximum(hi_a.max(axis=0), hi_b.max(axis=0)) - origin, 1e-300)
    ext = (hi_b - lo_b).max(axis=1)
    cell = max(float(np.median(ext)), float(span.max()) * 2.0 ** -20)
    dims = np.minimum(np.floor(span / cell).astype(np.int64) + 1, 1 << 20)

    def index(lo):
        return np.clip(np.floor((lo - origin) / cell).astype(np.int64), 0, dims - 1)

    def flat(ijk):
        return (ijk[..., 0] * dims[1] + ijk[..., 1]) * dims[2] + ijk[..., 2]

    def cells(lo, hi):
        i0, i1 = index(lo), index(hi)
        w = i1 - i0 + 1
        cnt = w.prod(axis=1)
        box = np.repeat(np.arange(len(lo)), cnt)
        k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        wx, wy = w[box, 0], w[box, 1]
        ijk = i0[box] + np.stack([k % wx, (k // wx) % wy, k // (wx * wy)], axis=1)
        return box, flat(ijk)

    ba, ca = cells(lo_a, hi_a)
    bb, cb = cells(lo_b, hi_b)
    order = np.argsort(cb, kind="stable")
    bb, cb = bb[order], cb[order]
    start = np.searchsorted(cb, ca, side="left")
    count = np.searchsorted(cb, ca, side="right") - start
    i = np.repeat(ba, count)
    c = np.repeat(ca, count)
    off = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    j = bb[np.repeat(start, count) + off]
    for ax in range(3):  # the boxes overlap along each axis (one axis at a time: fewer rows each)
        la, ha, lb, hb = (np.ascontiguousarray(x[:, ax]) for x in (lo_a, hi_a, lo_b, hi_b))
        keep = (la[i] <= hb[j]) & (lb[j] <= ha[i])
        i, j, c = i[keep], j[keep], c[keep]
    # each overlapping pair once: in the cell of its overlap's lower corner, which both boxes touch
    once = flat(index(np.maximum(lo_a[i], lo_b[j]))) == c
    i, j = i[once], j[once]
    order = np.lexsort((j, i))
    return i[order], j[order]


def _welded(V: np.ndarray, F: np.ndarray, scale: float) -> np.ndarray:
    """``F`` with vertices closer than 1e-9 of ``scale`` made one (a shell of parts that
    meet, e.g. two halves at a hinge line, or a surface read from STL)."""
    _, first, weld = np.unique(np.round(V / (1e-9 * scale)), axis=0, return_index=True, return_inverse=True)
    return np.asarray(first[weld.ravel()][F], np.int64)


def _edges(F: np.ndarray) -> np.ndarray:
    return np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)


def _edge_owner(F: np.ndarray, E: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """The last face of ``F`` that has the (sorted) edge ``E[edge]``, for each entry of ``edge``."""
    n = int(F.max()) + 1 if len(F) else 1
    fe = np.sort(np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1), axis=2).reshape(-1, 2)
    keys = fe[:, 0] * n + fe[:, 1]
    order = np.argsort(keys, kind="stable")
    want = E[edge, 0] * n + E[edge, 1]
    return order[np.searchsorted(keys[order], want, side="right") - 1] // 3


def self_intersections(vertices, faces, limit: int | None = 5) -> list[tuple[int, int]]:
    """Pairs of faces ``(i, j)``, ``i < j``, of the triangle surface ``(vertices, faces)`` that
    cross each other (an edge of one passes through the inside of the other), sorted, at most
    ``limit`` (``None``: all); empty for a surface without self-intersections. Vertices
    closer than 1e-9 of the surface's size count as one (a shell of parts that meet, e.g.
    two halves at a hinge line, or a surface read from STL), an edge is not tested against
    the triangles it shares a vertex with, and only crossings inside a triangle count, not on
    its edges or at an edge's ends: parts that touch (a vertex of one on an edge of the
    other) do not cross, and neither are an edge exactly through an edge and coplanar
    overlaps detected (configurations of measure zero). The candidates are the edges and
    triangles whose bounding boxes overlap (:func:`box_pairs`); the segment-triangle test is
    :func:`segments_cross`. Used by the skin check, the user-mesh checks, the carved
    mesher's bone surfaces and the brace-mesh check."""
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(F) == 0:
        return []
    scale = float(np.ptp(V, axis=0).max()) or 1.0
    F = _welded(V, F, scale)
    T = V[F]
    eps = 1e-12 * scale
    E = _edges(F)
    a, b = V[E[:, 0]], V[E[:, 1]]
    edge, tri = box_pairs(np.minimum(a, b), np.maximum(a, b), T.min(axis=1), T.max(axis=1), eps)
    shared = np.any(F[tri] == E[edge, 0][:, None], axis=1) | np.any(F[tri] == E[edge, 1][:, None], axis=1)
    edge, tri = edge[~shared], tri[~shared]
    if not len(tri):
        return []
    p0 = V[E[edge, 0]]
    hit = segments_cross(p0, V[E[edge, 1]] - p0, T[tri, 0], T[tri, 1], T[tri, 2], eps=1e-14, inside=1e-9)
    # the triangle of each crossing edge that owns it: report triangle pairs
    own = _edge_owner(F, E, edge[hit])
    pairs = np.unique(np.sort(np.stack([own, tri[hit]], axis=1), axis=1), axis=0)
    return [(int(x), int(y)) for x, y in pairs[:limit]]


def surfaces_cross(va, fa, vb, fb, limit: int | None = 5) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of a face ``i`` of surface A ``(va, fa)`` and a face ``j`` of surface B
    that cross (an edge of one passes through the inside of the other; the rules of
    :func:`self_intersections`, for two surfaces that share no vertex), sorted, at most
    ``limit``; empty when they do not cross. The check that a user's bone lies inside the
    skin without crossing it."""
    VA, VB = np.asarray(va, float), np.asarray(vb, float)
    FA, FB = np.asarray(fa, np.int64).reshape(-1, 3), np.asarray(fb, np.int64).reshape(-1, 3)
    if not len(FA) or not len(FB):
        return []
    scale = float(np.ptp(np.vstack([VA, VB]), axis=0).max()) or 1.0
    eps = 1e-12 * scale
    found = []
    for (V1, F1), (V2, F2), swap in (((VA, FA), (VB, FB), False), ((VB, FB), (VA, FA), True)):
        E = _edges(F1)
        a, b = V1[E[:, 0]], V1[E[:, 1]]
        T = V2[F2]
        edge, tri = box_pairs(np.minimum(a, b), np.maximum(a, b), T.min(axis=1), T.max(axis=1), eps)
        if not len(tri):
            continue
        hit = segments_cross(a[edge], b[edge] - a[edge], T[tri, 0], T[tri, 1], T[tri, 2], eps=1e-14, inside=1e-9)
        own = _edge_owner(F1, E, edge[hit])
        found.append(np.stack([tri[hit], own], axis=1) if swap else np.stack([own, tri[hit]], axis=1))
    if not found:
        return []
    pairs = np.unique(np.concatenate(found), axis=0)
    return [(int(x), int(y)) for x, y in pairs[:limit]]
