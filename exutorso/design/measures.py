"""The design measures (see :mod:`exutorso.design`): the spinal angles, the brace's total
force and its pressure aggregate, with their derivatives in the coordinates; and the design
summary of a run (``result.json``'s ``design``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..geometry.subject import VERTEBRAE
from ..mechanics.brace import cs_atan2
from ..mechanics.rotations import rxyz
from ..mechanics.skin_pressure import DEFAULT_PATCH_AREA_CM2, patch_of
from ..solvers.equilibrium import rest_state, spine_angles
from ..solvers.fitting import solved_history  # noqa: F401  (design's name for it)
from .table import DEFAULTS, SPINE_MEASURES, spec_of


def spine_reference(model, spec: dict[str, Any] | None = None) -> dict[str, Any]:
    """The rest state's main curve (end vertebrae by the largest Cobb angle), apical vertebra
    and signs, which fix the spinal measures; which Cobb measure (``spec["cobb"]``)."""
    rest = rest_state(model)
    a0 = spine_angles(model, rest.rotation)
    spec = spec or DEFAULTS
    ref = {"upper_end": a0["upper_end"], "lower_end": a0["lower_end"], "apex": a0["apical_vertebra"],
           "cobb": spec["cobb"], "cobb_rho": spec["cobb_rho_per_deg"],
           "sign": {k: 1.0 for k in SPINE_MEASURES}}
    v = spine_values(model, np.zeros((model.n_bones, 3)), {**ref, "cobb": "fixed_ends"})
    ref["sign"] = {k: (1.0 if v[k] >= 0 else -1.0) for k in SPINE_MEASURES}
    v = spine_values(model, np.zeros((model.n_bones, 3)), ref)
    ref["rest"] = {k: abs(float(np.real(v[k]))) for k in (*SPINE_MEASURES, "cobb_fixed_ends")}
    return ref


def spine_values(model, angles, ref) -> dict[str, Any]:
    """Spinal measures [deg] at bone angles ``(n_bones, 3)`` (complex-step safe)."""
    R = rxyz(angles[model.vertebrae])
    sup = np.einsum("nij,nj->ni", R, model.endplate_sup)
    inf = np.einsum("nij,nj->ni", R, model.endplate_inf)
    i0, i1 = VERTEBRAE.index(ref["upper_end"]), VERTEBRAE.index(ref["lower_end"])
    deg = 180.0 / np.pi

    def tilt(n):  # frontal tilt of a cranial normal (features.frontal_tilt)
        return cs_atan2(n[0], n[1])

    def sag(n):  # features.sagittal_angle's angle
        return cs_atan2(n[2], n[1])

    frames = R @ model.vertebra_frames
    a = frames[VERTEBRAE.index(ref["apex"]), :, 2]
    s = ref["sign"]
    fixed = s["cobb"] * deg * (tilt(sup[i0]) - tilt(inf[i1]))
    if ref.get("cobb", "soft_max") == "soft_max":
        # KS soft maximum over every pair (upper i above lower j) of the frontal angle between the
        # superior endplate of i and the inferior endplate of j (smooth |.|): the Cobb angle of
        # features.cobb_angle, whose end vertebrae are picked by a max, made differentiable
        ts = tilt(sup.T)
        ti = tilt(inf.T)
        iu, ju = np.triu_indices(len(VERTEBRAE), k=1)
        d = deg * (ts[iu] - ti[ju])
        d = np.sqrt(d * d + 1e-6)
        rho = ref["cobb_rho"]
        mx = float(np.max(np.real(d)))
        cobb = mx + np.log(np.sum(np.exp(rho * (d - mx)))) / rho
    else:
        cobb = fixed
    return {
        "cobb": cobb,
        "cobb_fixed_ends": fixed,
        "apical_rotation": s["apical_rotation"] * deg * cs_atan2(a[0], a[2]),
        "kyphosis": s["kyphosis"] * deg * (sag(sup[VERTEBRAE.index("T4")]) - sag(inf[VERTEBRAE.index("T12")])),
        "lordosis": s["lordosis"] * deg * (sag(sup[VERTEBRAE.index("L1")]) - sag(inf[VERTEBRAE.index("L5")])),
    }


def spine_gradients(model, angles, ref, names, ndof: int) -> dict[str, np.ndarray]:
    """``(ndof,)`` the derivative of each spinal measure in ``names`` by the coordinates
    (bone ``b``'s angles at ``6 b + 3 ...``), by the complex step on each vertebra's angles."""
    h = 1e-30
    out = {k: np.zeros(ndof) for k in names}
    for b in model.vertebrae:
        for a in range(3):
            angc = angles.astype(complex)
            angc[b, a] += 1j * h
            sc = spine_values(model, angc, ref)
            for k in names:
                out[k][6 * b + 3 + a] = np.imag(sc[k]) / h
    return out


def ks(p: np.ndarray, rho: float) -> tuple[float, np.ndarray]:
    """Kreisselmeier-Steinhauser aggregate of ``p`` and its gradient (softmax weights)."""
    p = np.asarray(p, float)
    if len(p) == 0:
        return 0.0, p
    m = float(p.max())
    w = np.exp(rho * (p - m))
    sw = float(w.sum())
    return m + math.log(sw) / rho, w / sw


def _pair_pressure(C, loc):
    """``(P,)`` contact pressure [Pa] of each pair at local coordinates ``loc (P, 9)`` (node
    position, brace-half coordinates; complex-step safe)."""
    from ..mechanics.contact import penalty

    x, qb = loc[:, :3], loc[:, 3:]
    p = C.c0[C.pair_half] + qb[:, :3]
    A = rxyz(qb[:, 3:])
    y = np.einsum("nji,nj->ni", A, x - p) + C.c0[C.pair_half]
    psi, g = C.level_set(y, 1.0)
    _, dPn = penalty(psi, C.k_n, C.eps)
    return dPn * np.sqrt(np.sum(g * g, axis=1))


def load_values(model, asm, q, rho: float, gradients: bool = True,
                patch_cm2: float = DEFAULT_PATCH_AREA_CM2) -> dict[str, Any]:
    """``total_force`` [N], ``pressure_ks`` and ``peak_pressure`` [kPa] (over the nodes or
    contact pairs), ``patch_pressure_ks`` and ``patch_pressure`` [kPa] (the KS aggregate and
    the largest of the skin patch means, patches of ``patch_cm2``;
    :mod:`exutorso.mechanics.skin_pressure`) of the brace at ``q``, with ``dm/dq`` ``(ndof,)``
    of each (zero for the dead loads of the pads and for the raw maxima; None without
    ``gradients``)."""
    L, C = model.loads, model.contact
    pp = patch_of(model.tissue.mesh, patch_cm2)
    if C is None:
        sk_ids, area = _skin(model)
        nf = L.node_force[sk_ids]
        p = np.linalg.norm(nf, axis=1) / area * 1e-3
        k, _ = ks(p, rho)
        m = pp.means(sk_ids, p)
        z = np.zeros(asm.ndof)
        return {"total_force": (float(L.total()), z), "pressure_ks": (k, z), "peak_pressure": (float(p.max()), z),
                "patch_pressure_ks": (ks(m, rho)[0], z), "patch_pressure": (float(m.max()), z)}
    loc = asm._pair_local(q)
    pres = _pair_pressure(C, loc)
    pk = pres * 1e-3
    k, w = ks(pk, rho)
    M = pp.pair_matrix(C.pair_node)
    m = M @ pk
    km, wm = ks(m, rho)
    if not gradients:
        return {"total_force": (float(np.sum(C.pair_area * pres)), None), "pressure_ks": (k, None),
                "peak_pressure": (float(pk.max(initial=0.0)), None), "patch_pressure_ks": (km, None),
                "patch_pressure": (float(m.max(initial=0.0)), None)}
    wp = M.T @ wm  # d(patch KS)/d(pair pressure [kPa]): the patch means are linear in them
    on = np.flatnonzero(pres > 0)
    dN = np.zeros((len(loc), 9))
    dK = np.zeros((len(loc), 9))
    dP = np.zeros((len(loc), 9))
    h = 1e-30
    lc = loc[on].astype(complex)
    sub = _PairSubset(C, on)
    for c in range(9):
        li = lc.copy()
        li[:, c] += 1j * h
        d = _pair_pressure(sub, li).imag / h
        dN[on, c] = C.pair_area[on] * d
        dK[on, c] = w[on] * d * 1e-3
        dP[on, c] = wp[on] * d * 1e-3
    gN = np.bincount(asm.c_dofs.ravel(), weights=dN.ravel(), minlength=asm.ndof)
    gK = np.bincount(asm.c_dofs.ravel(), weights=dK.ravel(), minlength=asm.ndof)
    gP = np.bincount(asm.c_dofs.ravel(), weights=dP.ravel(), minlength=asm.ndof)
    return {"total_force": (float(np.sum(C.pair_area * pres)), gN), "pressure_ks": (k, gK),
            "peak_pressure": (float(pk.max(initial=0.0)), np.zeros(asm.ndof)),
            "patch_pressure_ks": (km, gP), "patch_pressure": (float(m.max(initial=0.0)), np.zeros(asm.ndof))}


class _PairSubset:
    """The pairs ``idx`` of a contact (what :func:`_pair_pressure` reads)."""

    def __init__(self, C, idx):
        self.c0, self.k_n, self.eps = C.c0, C.k_n, C.eps
        self.pair_half = C.pair_half[idx]
        self._C, self._idx = C, idx

    def level_set(self, y, s):
        return self._C.level_set(y, s, self._idx)


_SKIN_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _skin(model):
    key = id(model.tissue.mesh)
    if key not in _SKIN_CACHE:
        from ..geometry.mesh import skin_nodes_and_normals

        ids, _, areas = skin_nodes_and_normals(model.tissue.mesh)
        _SKIN_CACHE.clear()
        _SKIN_CACHE[key] = (ids, areas)
    return _SKIN_CACHE[key]


def derived(values: dict[str, float], ref: dict[str, Any], spec: dict[str, Any]) -> dict[str, float]:
    """``score`` and ``sagittal`` from the spinal measures (and their partial derivatives
    ``d/d(measure)`` under ``"_d_score"``, ``"_d_sagittal"``)."""
    r = ref["rest"]
    w = spec["weights"]
    s = spec["sagittal_scale_deg"]
    dk, dl = values["kyphosis"] - r["kyphosis"], values["lordosis"] - r["lordosis"]
    score = (w["cobb"] * values["cobb"] / r["cobb"] + w["apical_rotation"] * values["apical_rotation"]
             / max(r["apical_rotation"], 1e-9) + w["kyphosis"] * (dk / s) ** 2 + w["lordosis"] * (dl / s) ** 2)
    d_score = {"cobb": w["cobb"] / r["cobb"], "apical_rotation": w["apical_rotation"] / max(r["apical_rotation"], 1e-9),
               "kyphosis": 2 * w["kyphosis"] * dk / s**2, "lordosis": 2 * w["lordosis"] * dl / s**2}
    return {"score": score, "sagittal": dk**2 + dl**2, "_d_score": d_score,
            "_d_sagittal": {"cobb": 0.0, "apical_rotation": 0.0, "kyphosis": 2 * dk, "lordosis": 2 * dl}}


def design_summary(model, eq) -> dict[str, Any]:
    """The design measures of a run whose case has a ``[design]`` table (``result.json``'s
    ``design``): objective and every measure, with the same definitions as the optimiser."""
    case = model.case
    spec = spec_of(case)
    ref = spine_reference(model, spec)
    nb = model.n_bones
    ang = np.asarray(eq.q[: 6 * nb]).reshape(nb, 6)[:, 3:]
    vals = {k: float(np.real(v)) for k, v in spine_values(model, ang, ref).items()}
    asm = eq.engine["system"].asm
    C = model.contact
    if C is not None:
        C.set_history(eq.engine["contact_history"])
    vals.update({k: v[0] for k, v in load_values(model, asm, eq.q, spec["ks_rho_per_kPa"], False,
                                                  spec["pressure_patch_cm2"]).items()})
    der = derived(vals, ref, spec)
    vals["score"], vals["sagittal"] = der["score"], der["sagittal"]
    return {"objective": spec["objective"], "objective_value": vals[spec["objective"]], "measures": vals,
            "rest": ref["rest"], "end_vertebrae": [ref["upper_end"], ref["lower_end"]], "apical_vertebra": ref["apex"],
            "budget_N": spec["budget_N"], "pressure_limit_kPa": spec["pressure_limit_kPa"],
            "pressure_patch_cm2": spec["pressure_patch_cm2"]}
