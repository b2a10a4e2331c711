"""Why a static solve cannot, or did not, reach equilibrium.

Three checks, each cheap next to the solve it explains:

* :func:`free_rigid_modes` (before the solve): the supports must remove every rigid
  motion of the whole torso. A global rigid motion of the skeleton, at rest and in the
  engines' coordinates (bone displacement ``u_b`` and small rotation vector ``w``), is
  ``u_b = a + w x (c_b - c_0)``, rotation ``w`` for every bone: six generalised vectors
  ``R`` ``(6 n_bones, 6)``. The supports fix coordinates; a rigid motion ``R s`` that
  leaves every fixed coordinate at zero (``s`` in the null space of ``R[fixed]``) costs
  no energy in the joints nor in the tissue (which moves with the bones), so the
  tangent is singular at every load. The null space is named in words ("translation
  along y", "rotation about x through the pelvis").
* :func:`tangent_modes` (after a failed load step): the eigenvalues of the tangent
  nearest zero (shift-invert Lanczos, :func:`scipy.sparse.linalg.eigsh`). A negative one
  means the tangent is indefinite (past a limit point or a bifurcation: the structure
  has lost stability under the load); one small compared with the tangent at rest
  means a limit point is near. The eigenvector names the bones or tissue nodes that
  move most in that mode.
* :func:`worst_elements` (any state): the tets with the smallest ``J = det F``, with
  their centroids, for an inverted (``J <= 0``) or nearly collapsed mesh.

:func:`failure_message` turns an engine's outcome into one readable paragraph.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

AXES = "xyz"


class NoEquilibrium(RuntimeError):
    """A solve that a computation depends on did not reach equilibrium."""
DOF_NAMES = ("ux", "uy", "uz", "rx", "ry", "rz")


def rigid_motions(model) -> np.ndarray:
    """``(6 n_bones, 6)`` the six global rigid motions of the skeleton at rest (columns:
    translation along x, y, z; rotation about x, y, z through the first support's bone,
    or the first bone) in bone coordinates ``[u_b (3), w_b (3)]`` per bone."""
    nb = model.n_bones
    c0 = model.com[model.supports[0].bone] if model.supports else model.com[0]
    R = np.zeros((nb, 6, 6))
    for a in range(3):
        R[:, a, a] = 1.0
        w = np.zeros(3)
        w[a] = 1.0
        R[:, :3, 3 + a] = np.cross(w, model.com - c0)
        R[:, 3 + a, 3 + a] = 1.0
    return R.reshape(6 * nb, 6)


def _fmt_vec(v: np.ndarray) -> str:
    v = np.where(np.abs(v) < 1e-9, 0.0, v)
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


def _describe_motion(s: np.ndarray, c0: np.ndarray) -> str:
    """A rigid motion ``[a, w]`` (translation of ``c0``, rotation vector) in words."""
    a, w = s[:3], s[3:]
    nw = np.linalg.norm(w)
    if nw < 1e-9:
        a = a / np.linalg.norm(a)
        k = int(np.argmax(np.abs(a)))
        return f"translation along {AXES[k]}" if abs(abs(a[k]) - 1) < 1e-9 else f"translation along {_fmt_vec(a)}"
    a, w = a / nw, w / nw
    p = c0 + np.cross(w, a)           # the point of the axis nearest c0: u(p) = (a.w) w
    k = int(np.argmax(np.abs(w)))
    axis = AXES[k] if abs(abs(w[k]) - 1) < 1e-9 else _fmt_vec(w)
    slide = float(a @ w)
    return (f"rotation about the {axis} axis through {_fmt_vec(1e3 * p)} mm"
            + (f" with {1e3 * slide:.3g} mm/rad along it" if abs(slide) > 1e-9 else ""))


def _rref(M: np.ndarray) -> np.ndarray:
    """Reduced row echelon form of the rows of ``M`` (a sparse basis of their span)."""
    M = M.copy()
    r = 0
    for c in range(M.shape[1]):
        if r == len(M):
            break
        i = r + int(np.argmax(np.abs(M[r:, c])))
        if abs(M[i, c]) < 1e-9:
            continue
        M[[r, i]] = M[[i, r]]
        M[r] /= M[r, c]
        for j in range(len(M)):
            if j != r:
                M[j] -= M[j, c] * M[r]
        r += 1
    return M


def free_rigid_modes(model) -> list[str]:
    """The global rigid motions that the supports leave free, in words (empty if none)."""
    fixed = []
    for s in model.supports:
        fixed += [6 * s.bone + a for a in s.translation] + [6 * s.bone + 3 + a for a in s.rotation]
    R = rigid_motions(model)
    c0 = model.com[model.supports[0].bone] if model.supports else model.com[0]
    if fixed:
        _, sv, Vt = np.linalg.svd(R[np.array(fixed)], full_matrices=True)
        rank = int(np.sum(sv > 1e-9 * max(1.0, sv.max())))
        null = Vt[rank:]
    else:
        null = np.eye(6)
    if not len(null):
        return []
    # translations first in the echelon form: a rotation row then has no translation
    # component along the pivots, which names its axis point simply
    return [_describe_motion(v, c0) for v in _rref(null[:, ::-1])[:, ::-1]]


def check_supports(model, where: str = "supports") -> None:
    """Raise ``ValueError`` naming the free rigid mode(s) if the supports leave any."""
    modes = free_rigid_modes(model)
    if modes:
        fixed = {model.bone_names[s.bone]: {"translation": [AXES[a] for a in s.translation],
                                            "rotation": [AXES[a] for a in s.rotation]} for s in model.supports}
        raise ValueError(
            f"{where}: the supports leave {len(modes)} rigid mode(s) of the whole torso free: "
            f"{'; '.join(modes)}. The tangent is singular at every load (no equilibrium is determined). "
            f"Supports given: {fixed or 'none'}; fix enough axes (the default fixes T1 translation x, z and "
            "the pelvis translation x, y, z and rotation y, z)")


def worst_elements(model, nodes: np.ndarray, k: int = 5) -> list[dict[str, Any]]:
    """The ``k`` tets with the smallest ``J = det F`` at node positions ``nodes``
    ``(n_nodes, 3)`` [m]: ``[{'element', 'J', 'centroid_mm'}]``."""
    if model.tissue is None or nodes is None:
        return []
    el = model.tissue.elements
    J = np.linalg.det(el.deformation_gradient(nodes))
    if J.ndim == 2:  # 10-node tets: the smallest J of the element's quadrature points
        J = J.min(axis=1)
    J = np.where(np.isfinite(J), J, -np.inf)
    idx = np.argsort(J)[:k]
    cen = nodes[el.tets[idx]].mean(axis=1)
    return [{"element": int(i), "J": float(J[i]), "centroid_mm": [round(1e3 * float(c), 1) for c in x]}
            for i, x in zip(idx, cen)]


def _directions(n: int = 64) -> np.ndarray:
    """``(n, 3)`` unit vectors spread over a hemisphere (Fibonacci lattice); ``Q(-n) = Q(n)``."""
    k = np.arange(n) + 0.5
    z = k / n
    r = np.sqrt(1 - z**2)
    phi = np.pi * (1 + 5**0.5) * k
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def ellipticity(material, F: np.ndarray, mu: float, lam: float, n_dir: int = 64) -> np.ndarray:
    """``(m,)`` the smallest eigenvalue of the acoustic tensor
    ``Q_ik(N) = A_iJkL N_J N_L`` (``A = dP/dF``) over ``n_dir`` reference directions ``N``,
    for deformation gradients ``F`` ``(m, 3, 3)`` [Pa]. Positive: the material is strongly
    elliptic (rank-one convex) there; zero or negative: it has lost material stability (a
    localised mode exists; St. Venant-Kirchhoff does in compression, Neo-Hookean never)."""
    out = np.empty(len(F))
    N = _directions(n_dir)
    for s0 in range(0, len(F), 2048):
        A = material.tangent(F[s0:s0 + 2048], mu, lam)                 # (b, 3, 3, 3, 3)
        Q = np.einsum("biJkL,nJ,nL->bnik", A, N, N)
        out[s0:s0 + 2048] = np.linalg.eigvalsh(0.5 * (Q + np.swapaxes(Q, 2, 3)))[..., 0].min(axis=1)
    return out


def element_stability(model, nodes: np.ndarray, k: int = 3) -> dict[str, Any]:
    """The tissue elements closest to a material instability at node positions ``nodes``:
    :func:`ellipticity` of each element's deformation against its value at rest (``mu``
    for an isotropic material; for 10-node tets, of the element's worst quadrature point,
    whose stretches are reported). A ratio at or below zero is a material limit point
    (St. Venant-Kirchhoff in compression below a stretch of about 1/sqrt(3)).
    ``{'ratio', 'n_unstable', 'elements': [{'element', 'ratio', 'min_stretch'}]}``."""
    tis = model.tissue
    if tis is None or nodes is None:
        return {}
    el = tis.elements
    F = el.deformation_gradient(np.asarray(nodes, float))
    w0 = ellipticity(tis.material, np.eye(3)[None], model.mu, model.lam)[0]
    if F.ndim == 4:  # 10-node tets: an element is as close to the limit as its worst quadrature point
        m, nq = F.shape[:2]
        r = (ellipticity(tis.material, F.reshape(-1, 3, 3), model.mu, model.lam) / w0).reshape(m, nq)
        worst = np.argmin(r, axis=1)
        ratio, F = r[np.arange(m), worst], F[np.arange(m), worst]
    else:
        ratio = ellipticity(tis.material, F, model.mu, model.lam) / w0
    idx = np.argsort(ratio)[:k]
    lam = np.linalg.svd(F[idx], compute_uv=False)
    return {"ratio": float(ratio[idx[0]]), "n_unstable": int(np.sum(ratio <= 0)),
            "elements": [{"element": int(i), "ratio": float(ratio[i]), "min_stretch": float(lam[j].min()),
                          "max_stretch": float(lam[j].max()), "J": float(np.prod(lam[j]))}
                         for j, i in enumerate(idx)]}


def _mode_description(model, free: np.ndarray, v: np.ndarray, k: int = 4) -> str:
    """Where the mode ``v`` (on the free coordinates) is largest: bones and tissue nodes
    (``""`` for a problem without a model, e.g. a toy problem of the Newton driver)."""
    if model is None:
        return ""
    full = np.zeros(int(free.max()) + 1 if len(free) else 0)
    full[free] = v
    nbd = 6 * model.n_bones
    bone = full[:nbd].reshape(model.n_bones, 6)
    mag = np.linalg.norm(bone, axis=1)
    order = np.argsort(mag)[::-1][:k]
    parts = [f"{model.bone_names[b]} ({DOF_NAMES[int(np.argmax(np.abs(bone[b])))]})" for b in order if mag[b] > 0]
    tis = full[nbd:]
    if tis.size:
        tn = np.linalg.norm(tis.reshape(-1, 3), axis=1)
        share = float(np.sum(tn**2) / max(np.sum(full**2), 1e-300))
        parts.append(f"{100 * share:.0f} % of the mode in the tissue nodes")
    return ", ".join(parts)


def tangent_modes(K: sp.spmatrix, k: int = 1, factorize=None):
    """``((k,), (n, k))`` eigenvalues of the symmetric ``K`` nearest zero, ascending, and
    their vectors; ``None`` if the shift-invert iteration fails. ``factorize(A)`` returns
    an object with ``solve(b)`` (default: :func:`exutorso.solvers.linalg.factorize`); the shift is
    a small negative multiple of the largest diagonal entry, so a singular ``K`` still
    factorises."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    from . import linalg

    K = sp.csr_matrix(K)
    n = K.shape[0]
    if n <= 600:
        w, V = np.linalg.eigh(K.toarray())
        order = np.argsort(np.abs(w))[:k]
        order = order[np.argsort(w[order])]
        return w[order], V[:, order]
    sigma = -1e-8 * (float(abs(K.diagonal()).max()) or 1.0)
    try:
        F = (factorize or linalg.factorize)((K - sigma * sp.identity(n, format="csr")).tocsr())
        op = LinearOperator((n, n), matvec=F.solve, dtype=float)
        w, V = eigsh(K, k=k, sigma=sigma, OPinv=op, which="LM", tol=1e-8, maxiter=500,
                     v0=np.ones(n))
    except Exception:  # noqa: BLE001  (ARPACK / factorisation failures: no diagnosis, not a crash)
        return None
    order = np.argsort(w)
    return w[order], V[:, order]


def lowest_mode(K: sp.spmatrix, factorize=None):
    """``(w, v, n_negative)``: the lowest eigenvalue of the symmetric ``K`` and its vector,
    and the number of negative eigenvalues (``None`` if the factorisation does not tell);
    ``None`` if the iteration fails. The eigenvalue nearest zero (:func:`tangent_modes`)
    is the lowest one only while ``K`` has no negative eigenvalue far from zero, so the
    inertia of an ``L D L^T`` of ``K`` (Sylvester's law, :mod:`exutorso.solvers.linalg`) is
    checked; if it counts negative eigenvalues that the nearest-zero search did not find,
    shift-invert Lanczos is repeated about shifts 10, 100, ... times further below zero
    until one is found."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    from . import linalg

    K = sp.csr_matrix(K)
    n = K.shape[0]
    if n <= 600:
        w, V = np.linalg.eigh(K.toarray())
        return float(w[0]), V[:, 0], int(np.sum(w < 0))
    got = tangent_modes(K, 1, factorize)
    if got is None:
        return None
    w, V = got
    fac = factorize or linalg.factorize
    try:
        inertia = fac(K).info.get("inertia")
    except Exception:  # noqa: BLE001  (singular: the nearest-zero value stands)
        inertia = None
    neg = None if inertia is None else int(inertia["negative"])
    if neg and w[0] > 0:
        scale = max(abs(float(w[0])), 1e-12 * float(abs(K.diagonal()).max()))
        for k in range(1, 13):
            sigma = -scale * 10.0**k
            try:
                F = fac((K - sigma * sp.identity(n, format="csr")).tocsr())
                op = LinearOperator((n, n), matvec=F.solve, dtype=float)
                ws, Vs = eigsh(K, k=1, sigma=sigma, OPinv=op, which="LM", tol=1e-8, maxiter=500, v0=np.ones(n))
            except Exception:  # noqa: BLE001
                continue
            if ws[0] < 0:
                return float(ws[0]), Vs[:, 0], neg
    return float(w[0]), V[:, 0], neg


def stability(model, free: np.ndarray, K: sp.spmatrix, K0: sp.spmatrix | None, factorize=None) -> dict[str, Any]:
    """The tangent's lowest eigenvalue at a state (:func:`lowest_mode`), against the one
    at rest: ``{'lowest_eigenvalue', 'negative_eigenvalues', 'rest_eigenvalue', 'ratio',
    'verdict', 'mode'}``."""
    out: dict[str, Any] = {}
    got = lowest_mode(K, factorize)
    if got is None:
        return {"verdict": "singular", "mode": ""}
    w0, v0, neg = got
    w, V = np.array([w0]), v0[:, None]
    out["lowest_eigenvalue"] = float(w[0])
    if neg is not None:
        out["negative_eigenvalues"] = neg
    ratio = None
    if K0 is not None:
        g0 = tangent_modes(K0, 1, factorize)
        if g0 is not None and g0[0][0] > 0:
            out["rest_eigenvalue"] = float(g0[0][0])
            ratio = float(w[0] / g0[0][0])
            out["ratio"] = ratio
    if w[0] <= 0 or (neg or 0) > 0:
        out["verdict"] = "indefinite"
    elif ratio is not None and ratio < 0.05:
        out["verdict"] = "near_singular"
    else:
        out["verdict"] = "positive_definite"
    out["mode"] = _mode_description(model, free, V[:, 0])
    return out


def classify(reason: str, stab: dict[str, Any], material: dict[str, Any], n_inverted: int = 0,
             predicted: bool = False) -> str:
    """The ``solver.reason`` of a failed load path from the symptom of its last load-step
    attempt (``reason``: ``stagnation``, ``shrinking_steps``, ``iteration_limit``, ...), the
    tangent's stability at the last equilibrium (:func:`stability`), the tissue's material
    stability there (:func:`element_stability`), the number of trial steps of the last
    attempt that inverted elements, and whether the load-path monitor
    (:mod:`exutorso.solvers.loadpath`) stopped the path (``predicted``: its ``limit_point`` or
    ``stagnation`` stands).

    * a path that ends where the tangent lost its definiteness is a limit point, whatever
      symptom the last step showed;
    * a limit point where tissue elements lost material stability is a material limit point;
    * an attempt that kept running into inverted elements (and no predicted limit) is
      element inversion: that is what stops it."""
    soft = ("stagnation", "shrinking_steps", "iteration_limit")
    if reason in soft and stab.get("verdict") in ("indefinite", "near_singular", "singular"):
        reason = "limit_point"
    if not predicted and reason in soft + ("limit_point",) and n_inverted:
        reason = "element_inversion"
    if reason in soft + ("limit_point",) and material.get("ratio", 1.0) < 0.05:
        reason = "material_limit_point"
    return reason


#: ``solver.reason`` codes and what a modeller can do about each.
CAUSES = {
    "inadmissible_start": "the state a load step starts from is refused by the model (a warm start from another "
                          "design's or parameter set's equilibrium): solve from rest instead",
    "limit_point": "the load is beyond what the model can carry: the tangent stiffness at the last "
                   "equilibrium is (nearly) singular or indefinite, a limit point or buckling of the torso "
                   "under this load. Lower the load, spread it over larger pads, or stiffen the tissue",
    "material_limit_point": "tissue elements lose material stability (their acoustic tensor is no longer "
                            "positive definite): St. Venant-Kirchhoff does in strong compression, a "
                            "compressible Neo-Hookean under extreme volume change. Use a Neo-Hookean "
                            "material, lower the load or spread it over larger pads",
    "element_inversion": "tissue elements turn inside out under the load (det F <= 0): the load is too large or "
                         "too concentrated for the mesh. Lower the load, enlarge the pads, or refine the mesh",
    "stagnation": "the Newton iterations stopped reducing the residual, or the load path stopped advancing "
                  "(load steps failing again and again for little gain of load): the load is near a limit "
                  "point, or beyond what the model can carry, or the tangent does not describe the residual "
                  "(an inconsistent user plugin). Lower the load or spread it over larger pads",
    "shrinking_steps": "the line search had to shorten the Newton steps again and again: the tangent is "
                       "far from the residual's slope (near a limit point, or inverting elements)",
    "singular_tangent": "the tangent cannot be factorised: a free rigid mode (check the supports) or a "
                        "mechanism in the joints or tissue",
    "non_finite": "the residual became NaN or infinite: a plugin returned invalid values or the "
                  "deformation blew up",
    "load_step_limit": "too many load-step attempts: the load path is too hard for the step control; "
                       "raise solve.load_steps or lower the load",
    "iteration_limit": "a load step needed more than solve.max_iterations Newton iterations; raise it or "
                       "solve.load_steps",
    "contact_not_settled": "the brace's friction thresholds kept changing (Coulomb's law as successive Tresca "
                           "problems did not reach its fixed point): the brace slides without finding a place; "
                           "lower load.options.friction, add load steps, or check the pads and trim lines",
    "target_force_not_reached": "the strap tension could not be fitted to the target total normal force: the "
                                "brace cannot press that hard with this shape (pads too shallow, too large a "
                                "liner gap) or the put-on failed at some tension; see load.contact.put_on",
}


def failure_message(solver: dict[str, Any]) -> str:
    """One paragraph: what failed, at which load factor, the residual history and the cause."""
    lf = solver.get("load_factor_reached")
    lines = [f"the static solve did not reach equilibrium ({solver.get('reason', 'unknown')}): "
             f"{solver.get('message', '')}"]
    if lf is not None:
        total = solver.get("total_N")
        at = f" ({lf * total:.1f} N of {total:.1f} N)" if total else ""
        lines.append(f"  load factor reached: {lf:.4g}{at}")
    hist = solver.get("history") or []
    if hist:
        last = [h for h in hist if h["load_factor"] == hist[-1]["load_factor"]]
        lines.append("  residual history of the last attempt (load factor "
                     f"{last[-1]['load_factor']:.4g}): "
                     + " ".join(f"{h['residual']:.2e}" for h in last[-12:]))
    path = solver.get("load_path") or {}
    pts = [p for p in path.get("points", []) if p.get("stiffness_ratio") is not None]
    if len(pts) >= 2:
        shown = pts if len(pts) <= 6 else pts[:2] + pts[-4:]
        lines.append("  stiffness along the load (Bergan's parameter, 1 at the start) at load factor: " + ", ".join(
            f"{p['load_factor']:.4g}: {p['stiffness_ratio']:.3g}" for p in shown)
            + (f"; extrapolated to zero at load factor {path['predicted_limit']:.4g}"
               if path.get("predicted_limit") is not None else ""))
    if path.get("failed_attempts"):
        lines.append(f"  load steps that failed: {len(path['failed_attempts'])} (" + ", ".join(
            f"{a['from']:.4g} -> {a['to']:.4g}" for a in path["failed_attempts"][-6:]) + ")")
    stab = solver.get("stability") or {}
    if "lowest_eigenvalue" in stab:
        r = f" = {stab['ratio']:.3g} x its value at rest" if "ratio" in stab else ""
        nn = stab.get("negative_eigenvalues")
        nn = f", {nn} negative eigenvalue(s)" if nn else ""
        lines.append(f"  tangent at the last equilibrium: lowest eigenvalue {stab['lowest_eigenvalue']:.3e}{r} "
                     f"({stab['verdict'].replace('_', ' ')}{nn}); mode: {stab.get('mode', '')}")
    worst = solver.get("worst_elements") or []
    if worst:
        where = ("in the first rejected trial step" if solver.get("reason") == "element_inversion"
                 else "at the last equilibrium")
        lines.append(f"  worst elements (det F) {where}: " + ", ".join(
            f"#{w['element']} J={w['J']:.3g} at {w['centroid_mm']} mm" for w in worst[:3]))
    mat = solver.get("material_stability") or {}
    if mat.get("elements"):
        lines.append(f"  material stability (acoustic tensor / its value at rest): {mat.get('n_unstable', 0)} "
                     "element(s) lost it; least stable: " + ", ".join(
            f"#{w['element']} {w['ratio']:.3g} (stretches {w['min_stretch']:.2f}-{w['max_stretch']:.2f}, "
            f"J={w['J']:.2f})" for w in mat["elements"]))
    cause = CAUSES.get(solver.get("reason", ""))
    if cause:
        lines.append(f"  likely cause: {cause}")
    if solver.get("adaptive_recoveries"):
        lines.append(f"  (adaptive load stepping cut the load step {solver['adaptive_recoveries']} time(s) "
                     "before giving up)")
    return "\n".join(lines)
