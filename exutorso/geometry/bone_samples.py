"""Bone surface samples: the nodes of the tissue mesh that move with the bones.

Bone samples (:func:`sample_bones`)
    Dense random surface sample of each bone (seeded), thinned to a Poisson-disk set of
    radius ``0.78*spacing`` (greedy maximal independent set in random priority order,
    which gives a mean neighbour distance of about ``spacing``); small bones get at least
    ``min_per_bone`` samples by farthest-point sampling. Samples closer than
    ``min_sep*spacing`` to a sample of another bone are dropped (the sample of the bone
    with more samples goes), so no tiny tissue element joins nearly touching bones.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from .surface import _dense_surface_sample, _farthest_points, _poisson_select

log = logging.getLogger(__name__)

_POISSON_FACTOR = 0.78  # Poisson-disk radius / target spacing (maximal 2-D packing -> mean edge ~ h)


def sample_bones(
    subject,
    spacing: float,
    *,
    seed: int = 0,
    min_per_bone: int = 6,
    min_sep: float = 0.3,
    report: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of every bone at about ``spacing`` [m].

    Returns ``points (k, 3) [m]`` and ``bone_index (k,) int`` (index into ``subject.bones``).
    Every bone keeps at least ``min(min_per_bone, ...)`` samples; samples closer than
    ``min_sep * spacing`` to a sample of another bone are dropped. If ``report`` is a dict it
    receives ``n_dropped`` (cross-bone conflicts) and ``per_bone`` (name -> count).
    """
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"sample_bones: spacing must be a positive length in metres, got {spacing!r}")
    rng = np.random.default_rng(seed)
    P, I, D = [], [], []
    for bi, b in enumerate(subject.bones):
        mesh = b.mesh
        if len(mesh.faces) == 0 or mesh.area <= 0:
            raise ValueError(f"sample_bones: bone {b.name!r} has an empty mesh")
        h_dense = spacing / 5
        dense = _dense_surface_sample(mesh, h_dense, seed=int(rng.integers(2**31)))
        dense = np.vstack([dense, np.asarray(mesh.vertices, dtype=float)])
        keep = _poisson_select(dense, _POISSON_FACTOR * spacing, rng.random(len(dense)))
        if len(keep) < min_per_bone:
            keep = _farthest_points(dense, min_per_bone)
        P.append(dense[keep])
        I.append(np.full(len(keep), bi, dtype=np.int64))
        D.append(dense)
    pts, idx = np.vstack(P), np.concatenate(I)
    # cross-bone conflicts: keep the sample of the bone with fewer samples
    count = np.bincount(idx, minlength=len(subject.bones))
    pairs = cKDTree(pts).query_pairs(min_sep * spacing, output_type="ndarray")
    pairs = pairs[idx[pairs[:, 0]] != idx[pairs[:, 1]]]
    drop = np.zeros(len(pts), dtype=bool)
    if len(pairs):
        # deterministic greedy: process conflicts, dropping the sample of the larger bone
        key = count[idx]
        for a, b in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]:
            if drop[a] or drop[b]:
                continue
            loser = a if (key[a], a) > (key[b], b) else b
            drop[loser] = True
    pts, idx = pts[~drop], idx[~drop]
    # top up bones that fell below min_per_bone: farthest-point additions from their dense sample,
    # away from the other bones' samples
    cnt = np.bincount(idx, minlength=len(subject.bones))
    for k in np.flatnonzero(cnt < min_per_bone):
        others = pts[idx != k]
        cand = D[k]
        if len(others):
            cand = cand[cKDTree(others).query(cand)[0] >= min_sep * spacing]
        if len(cand) == 0:
            continue
        own = pts[idx == k]
        d = cKDTree(own).query(cand)[0] if len(own) else np.full(len(cand), np.inf)
        add = []
        for _ in range(min_per_bone - cnt[k]):
            j = int(np.argmax(d))
            if d[j] <= 0:
                break
            add.append(j)
            d = np.minimum(d, np.linalg.norm(cand - cand[j], axis=1))
        if add:
            pts = np.vstack([pts, cand[add]])
            idx = np.concatenate([idx, np.full(len(add), k, dtype=np.int64)])
    order = np.argsort(idx, kind="stable")
    pts, idx = pts[order], idx[order]
    per_bone = {b.name: int(n) for b, n in zip(subject.bones, np.bincount(idx, minlength=len(subject.bones)))}
    empty = [n for n, c in per_bone.items() if c == 0]
    if empty:
        raise ValueError(f"sample_bones: bones {empty} lost all samples to nearby bones; use a smaller spacing")
    if drop.any():
        log.info("sample_bones: dropped %d samples closer than %.4f m to another bone", drop.sum(), min_sep * spacing)
    if report is not None:
        report.update(n_dropped=int(drop.sum()), per_bone=per_bone)
    return pts, idx
