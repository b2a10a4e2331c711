"""What a sensitivity column is made of, and what the brace field does at each level.

Two diagnostics a modeller needs to understand a ranking (docs/theory.md, "Sensitivities"):

* :func:`column_parts`: each column of ``S`` (the change of the 144 bounding-box corners for
  a 100 % change of one parameter) split, bone by bone, into the box's translation, its
  axial rotation (about the box axis nearest the spine's direction there) and its other
  rotations (lateral and sagittal bending). The corners of a box move rigidly, ``dz_i = dp
  + w x r_i`` with ``r_i`` from the box centre, so the rigid fit is exact and, because
  ``sum r_i = 0`` and a box axis is a principal axis of ``J = sum(|r_i|^2 I - r_i r_i^T)``,
  the three parts are orthogonal: ``|S_j|^2 = sum_b (8 |dp_b|^2 + lambda_b w_a,b^2 +
  w_o,b^T J_b w_o,b)``, to rounding. The relative weight of a parameter is its column norm
  over the largest column norm of the subject (the measure behind the ranking).
* :func:`field_levels`: a skin force field (the brace's fixed field, or pads) per vertebral
  level: each loaded skin node is assigned to the vertebra nearest along the spine's curve
  (the polyline of the vertebral centres at rest, by arc length of the node's projection),
  and each level gets its net force and its moment about the spinal axis (through the
  vertebra's centre, along the curve's tangent there). :func:`without_axial_moment`
  removes each level's axial moment and keeps its resultant (a controlled experiment: the
  same push, no twist).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry.subject import VERTEBRAE


def spine_curve(model) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The vertebrae of the model (cranial to caudal), their centres of mass at rest ``(n, 3)``
    and the unit tangent of the polyline through them ``(n, 3)`` (central differences)."""
    names = [v for v in VERTEBRAE if v in model.bone_names]
    c = np.array([model.com[model.bone_names.index(v)] for v in names], float)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return names, c, t


def column_parts(model, S: np.ndarray, params: list[str], z: np.ndarray) -> dict[str, Any]:
    """The parts of every column of ``S`` ``(3 n_corners, p)`` [m per unit ratio], linearised at
    the corners ``z`` ``(n_corners, 3)`` [m] (the equilibrium's; module docstring): per parameter its ``norm_mm``, ``relative_weight``, ``translation_mm``,
    ``axial_rotation_mm`` and ``bending_mm`` (the norms of the parts, in the corners' metric:
    their squares add up to the norm's), and per bone ``axial_rotation_deg`` and
    ``translation_mm`` (per 100 % change); ``rigid_fit_residual_mm`` (the largest corner
    residual of the rigid fits: zero to rounding)."""
    lay = model.features
    S = np.asarray(S, float)
    names, c_spine, t_spine = spine_curve(model)
    bones = list(dict.fromkeys(lay.bone_name.tolist()))
    p = S.shape[1]
    parts = {k: np.zeros(p) for k in ("translation", "axial", "bending")}
    per_bone: dict[str, dict[str, list[float]]] = {}
    resid = 0.0
    for b in bones:
        idx = np.flatnonzero(lay.bone_name == b)
        zb = np.asarray(z, float)[idx]
        r = zb - zb.mean(axis=0)
        J = np.sum(np.einsum("ij,ij->i", r, r)) * np.eye(3) - r.T @ r
        lam, E = np.linalg.eigh(J)
        # the box axis nearest the spine's direction at this bone (the pelvis: the last vertebra's)
        k = names.index(b) if b in names else len(names) - 1
        a = int(np.argmax(np.abs(E.T @ t_spine[k])))
        t = E[:, a] * np.sign(E[:, a] @ t_spine[k])
        dz = S.reshape(-1, 3, p)[idx]  # (8, 3, p)
        dp = dz.mean(axis=0)  # (3, p)
        rel = dz - dp[None]
        # rel_i = w x r_i, so sum_i r_i x rel_i = J w
        w = np.linalg.solve(J, np.sum(np.cross(r[:, :, None], rel, axis=1), axis=0))  # (3, p)
        fit = dp[None] + np.cross(w[None], r[:, :, None], axis=1)
        resid = max(resid, float(np.abs(fit - dz).max(initial=0.0)))
        wa = t @ w  # (p,)
        wo = w - np.outer(t, wa)
        parts["translation"] += len(idx) * np.sum(dp * dp, axis=0)
        parts["axial"] += lam[a] * wa * wa
        parts["bending"] += np.einsum("ip,ij,jp->p", wo, J, wo)
        per_bone[b] = {"axial_rotation_deg": np.degrees(wa).tolist(), "translation_mm": (1e3 * np.linalg.norm(
            dp, axis=0)).tolist()}
    norms = np.linalg.norm(S, axis=0)
    top = float(norms.max(initial=0.0)) or 1.0
    out = {"params": list(params), "rigid_fit_residual_mm": 1e3 * resid, "per_parameter": {}, "per_bone": {}}
    for j, name in enumerate(params):
        out["per_parameter"][name] = {
            "norm_mm": 1e3 * float(norms[j]), "relative_weight": float(norms[j] / top),
            "translation_mm": 1e3 * float(np.sqrt(parts["translation"][j])),
            "axial_rotation_mm": 1e3 * float(np.sqrt(max(parts["axial"][j], 0.0))),
            "bending_mm": 1e3 * float(np.sqrt(max(parts["bending"][j], 0.0))),
        }
    out["per_bone"] = {b: {k: dict(zip(params, v)) for k, v in d.items()} for b, d in per_bone.items()}
    return out


def _levels(c: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The vertebra (index into the centres ``c`` of :func:`spine_curve`) each point is
    assigned to: the nearest, by arc length along the spine's polyline, to the point's
    projection on it."""
    seg = c[1:] - c[:-1]
    L = np.linalg.norm(seg, axis=1)
    s_v = np.concatenate([[0.0], np.cumsum(L)])
    d = points[:, None, :] - c[None, :-1, :]
    u = np.clip(np.einsum("nsk,sk->ns", d, seg) / (L * L), 0.0, 1.0)
    foot = c[None, :-1] + u[:, :, None] * seg[None]
    dist = np.linalg.norm(points[:, None] - foot, axis=2)
    k = np.argmin(dist, axis=1)
    s = s_v[k] + u[np.arange(len(points)), k] * L[k]
    return np.argmin(np.abs(s[:, None] - s_v[None]), axis=1)


def _loaded_levels(model, node_force: np.ndarray):
    """The spine curve (:func:`spine_curve`) and the loaded skin nodes of a field: their ids,
    rest positions and the level each is assigned to."""
    names, c, t = spine_curve(model)
    ids = np.flatnonzero(np.linalg.norm(np.asarray(node_force, float), axis=1) > 0)
    x = model.tissue.mesh.nodes[ids]
    return names, c, t, ids, x, _levels(c, x)


def field_levels(model, node_force: np.ndarray) -> list[dict[str, Any]]:
    """Per vertebral level (cranial to caudal) of a skin force field ``(n_nodes, 3)`` [N] on
    the tissue mesh at rest: ``vertebra``, ``n_nodes``, ``force_N`` (net, a vector),
    ``axial_moment_Nm`` (about the spinal axis through the vertebra's centre) and
    ``force_magnitude_sum_N``."""
    names, c, t, ids, x, level = _loaded_levels(model, node_force)
    f = np.asarray(node_force, float)[ids]
    out = []
    for k, v in enumerate(names):
        m = level == k
        F = f[m].sum(axis=0)
        M = float(np.sum(np.cross(x[m] - c[k], f[m]) @ t[k])) if m.any() else 0.0
        out.append({"vertebra": v, "n_nodes": int(m.sum()), "force_N": F.tolist(), "axial_moment_Nm": M,
                    "force_magnitude_sum_N": float(np.linalg.norm(f[m], axis=1).sum())})
    return out


def without_axial_moment(model, node_force: np.ndarray) -> np.ndarray:
    """The field with each level's moment about its spinal axis removed and its resultant
    kept: ``f_i - alpha (t x r_i)`` on the level's nodes, ``r_i`` from their centroid
    (so the correction sums to zero), ``alpha`` = the axial moment over ``sum |t x r_i|^2``."""
    names, c, t, ids, x, level = _loaded_levels(model, node_force)
    nf = np.array(node_force, float)
    for k in range(len(names)):
        m = np.flatnonzero(level == k)
        if len(m) < 2:
            continue
        f = nf[ids[m]]
        M = float(np.sum(np.cross(x[m] - c[k], f) @ t[k]))
        r = x[m] - x[m].mean(axis=0)
        tr = np.cross(t[k], r)
        den = float(np.sum(tr * tr))
        if den > 0:
            nf[ids[m]] = f - (M / den) * tr
    return nf
