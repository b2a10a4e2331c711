"""Implicit sensitivities of the feature points and the paper's analyses.

* :func:`sensitivity_matrix`: ``S = dz/dxi = -Z K^-1 G`` (docs/theory.md, "Sensitivities") with one
  sparse factorisation of ``K`` for all parameters; ``S`` is ``(3 n_corners, p)``,
  row ``3 i + a`` = corner ``i``, axis ``a``, in metres per unit ratio.
* :func:`fd_check`: central finite differences of the full nonlinear solve, per
  parameter, with an error bound derived from the residuals the solver left.
* :func:`validate`: the paper's Fig. 4 (1 % and 10 % changes, per-vertebra RMS error
  normalised by the largest per-vertebra RMS displacement under the brace).
* :func:`analyse`: column norms, per-vertebra RMS of each column (Fig. 5), SVD with the
  first singular vectors scaled by ``sigma / sqrt(n_corners)`` (Fig. 6), and the
  uniform (eq. 12) and sensitivity-based (eq. 13) tolerances for a bound applied per
  corner or as an RMS over all corners (docs/theory.md, "Sensitivities").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..solvers.linearization import Linearization
from ..mechanics.params import Parameterisation
from ..report import progress


@dataclass
class Sensitivity:
    """S and how it was obtained.

    S       : (3 n_corners, p) [m per unit ratio]
    dx      : (n_free, p) ``dx/dxi`` on the free coordinates
    params  : (p,) names
    timings : seconds (factorisation, solves, assembly)
    info    : how ``K^-1 G`` was solved: ``method`` ("pcg" or "direct"), ``pcg_iterations``,
              ``preconditioner`` or ``solver``
    """

    S: np.ndarray
    dx: np.ndarray
    params: list[str]
    lin: Linearization
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


def factorize(K):
    """Factorisation of the symmetric tangent ``K`` ``(n_free, n_free)``: an object with
    ``.solve(b)`` (``b`` ``(n_free,)`` or ``(n_free, p)``) and ``.info`` (which solver ran,
    which were unavailable); :func:`exutorso.solvers.linalg.factorize` with ``"auto"``."""
    from ..solvers.linalg import factorize as _factorize

    return _factorize(K, "auto")


#: ``sensitivity.linear_solver`` values: ``"auto"`` (PCG with the equilibrium's last
#: factorisation when there is one, else a direct solve), ``"pcg"`` (the same; an error
#: without a held factorisation), ``"direct"`` (a fresh double-precision factorisation).
LINEAR_SOLVERS: tuple[str, ...] = ("auto", "pcg", "direct")

#: Default relative residual of each PCG column (``sensitivity.pcg_rel_tol``). At 1e-10
#: the columns of ``S`` agree with the direct solve to ~1e-11 relative (measured on the
#: scoliosis case: 3-4 iterations with the Newton loop's single-precision factor), far
#: below the finite-difference check's truncation error (~rel_step^2 = 1e-6) and the
#: 1e-6 of the engine comparison.
PCG_REL_TOL = 1e-10

#: PCG with the held (older) factorisation goes on only while its first two iterations
#: predict at most this many; otherwise the tangent itself is factorised in its place
#: (numerical phase only, the ordering reused) and PCG goes on from the iterates. A factor
#: of an early Newton iterate may need 20+ iterations (measured at 5k tets), one of the
#: equilibrium tangent 2-4; one such factorisation costs about 2-4 iterations (20
#: right-hand sides each) from 5k to 100k tets.
PCG_HELD_ITERATIONS = 6

#: Iterations per column with the refreshed factorisation before the columns still
#: unconverged are solved directly.
PCG_MAX_ITERATIONS = 40


def sensitivity_matrix(lin: Linearization, par: Parameterisation, precondition=None, method: str = "auto",
                       rel_tol: float = PCG_REL_TOL, max_iterations: int = PCG_MAX_ITERATIONS) -> Sensitivity:
    """``S = -Z K^-1 G`` for all parameters at once.

    precondition : ``None`` or a factorisation of a tangent near ``lin.K`` (an object with
                   ``.n`` and ``.solve(B)`` for ``B`` ``(n, p)``: the equilibrium's
                   ``engine['preconditioner']``, the Newton loop's last factor, typically in
                   single precision)
    method       : ``"auto"``: with a usable ``precondition`` (same size as ``K``), the right-hand
                   sides ``-G`` by block PCG (:func:`exutorso.solvers.krylov.pcg_block`) to
                   ``|K dx + G| <= rel_tol |G|`` per column; columns that do not converge in
                   ``max_iterations`` are solved with a fresh factorisation. Without one: one
                   double-precision factorisation of ``K`` and ``p`` solves. ``"pcg"``: PCG
                   required (``ValueError`` without a usable preconditioner); ``"direct"``: the
                   factorisation always.
    ``timings`` holds the phases, ``info`` what ran (``method``, ``pcg_iterations``)."""
    from ..solvers import krylov, linalg

    if method not in LINEAR_SOLVERS:
        raise ValueError(f"sensitivity.linear_solver = {method!r}; valid: " + ", ".join(repr(m) for m in LINEAR_SOLVERS))
    G = np.asarray(lin.G)
    n = lin.K.shape[0]
    usable = precondition is not None and getattr(precondition, "n", None) == n
    if method == "pcg" and not usable:
        why = "no factorisation held by the equilibrium" if precondition is None else (
            f"the held factorisation is {precondition.n} x {precondition.n}, the tangent {n} x {n}")
        raise ValueError(f"sensitivity.linear_solver = 'pcg': {why} (the Exudyn engine's fast Newton "
                         "keeps its last one; use 'auto' or 'direct')")
    tm: dict = {}
    info: dict = {}
    t0 = time.perf_counter()
    if not linalg.is_symmetric(lin.K):
        # the consistent tangent of Coulomb friction (a brace held in contact): not symmetric,
        # so neither PCG nor the symmetric factorisations apply; SuperLU on all columns
        dx = -linalg.solve_unsymmetric(lin.K, G)
        t2 = time.perf_counter()
        tm.update(solve_s=t2 - t0)
        info.update(method="direct (unsymmetric)", solver="superlu")
    elif usable and method != "direct":
        B = -G
        limit = PCG_HELD_ITERATIONS if hasattr(precondition, "refactorize") else None
        dx, ok, its = krylov.pcg_block(lin.K, B, precondition.solve, rel_tol, max_iterations, predict_limit=limit)
        info.update(method="pcg", pcg_iterations=int(its), pcg_rel_tol=float(rel_tol),
                    preconditioner=f"{precondition.info.get('solver')} ({precondition.info.get('precision')})")
        if not ok.all() and hasattr(precondition, "refactorize"):
            # the held factor is too far from K: factorise K in its place and go on from the
            # current iterates (the remaining residual to the same absolute tolerance)
            t1 = time.perf_counter()
            precondition.refactorize(lin.K)
            tm["refactorize_s"] = time.perf_counter() - t1
            bad = np.flatnonzero(~ok)
            R = B[:, bad] - lin.K @ dx[:, bad]
            eta = rel_tol * np.linalg.norm(B[:, bad], axis=0) / np.maximum(np.linalg.norm(R, axis=0), 1e-300)
            d2, ok2, its2 = krylov.pcg_block(lin.K, R, precondition.solve, np.minimum(eta, 1.0), max_iterations)
            dx[:, bad] += d2
            ok[bad] = ok2
            info.update(refactorized=True, pcg_iterations_after=int(its2),
                        pcg_iterations=int(its + its2))
        t1 = time.perf_counter()
        tm["pcg_s"] = t1 - t0
        if not ok.all():  # the rest directly
            lu = factorize(lin.K)
            bad = np.flatnonzero(~ok)
            dx[:, bad] = -lu.solve(G[:, bad])
            tm["factorize_and_solve_s"] = time.perf_counter() - t1
            info.update(method="pcg+direct", direct_columns=[par.names[i] for i in bad], solver=lu.solver)
            lu.release()
        t2 = time.perf_counter()
        tm["solve_s"] = t2 - t0
    else:
        lu = factorize(lin.K)
        t1 = time.perf_counter()
        dx = -lu.solve(G)
        t2 = time.perf_counter()
        tm.update(factorize_s=t1 - t0, solve_s=t2 - t1)
        info.update(method="direct", solver=lu.solver)
        lu.release()
    S = lin.Z @ dx
    t3 = time.perf_counter()
    tm["features_s"] = t3 - t2
    return Sensitivity(S=np.asarray(S), dx=dx, params=list(par.names), lin=lin, timings=tm, info=info)


# ----------------------------------------------------------------- tolerances
def uniform_tolerance(S: np.ndarray, E: float) -> float:
    """Eq. 12: ``|dxi_k| < E / (sqrt(N) sigma_max)`` for all k."""
    N = S.shape[1]
    smax = np.linalg.svd(S, compute_uv=False)[0]
    return float(np.inf if smax == 0 else E / (np.sqrt(N) * smax))


def sensitivity_tolerance(S: np.ndarray, E: float) -> np.ndarray:
    """Eq. 13: ``|dxi_k| < E / (N sqrt(sum_i sigma_i) max_j(sqrt(sigma_j) |v_kj|))``, ``(N,)``."""
    N = S.shape[1]
    _, sig, Vt = np.linalg.svd(S, full_matrices=False)
    V = Vt.T  # (N, r)
    denom = N * np.sqrt(sig.sum()) * np.max(np.sqrt(sig)[None, :] * np.abs(V), axis=1)
    with np.errstate(divide="ignore"):
        return np.where(denom > 0, E / denom, np.inf)


def tolerances(S: np.ndarray, bound: float = 5e-3, mode: str = "max") -> tuple[float, np.ndarray]:
    """(uniform, per-parameter) tolerances on the ratios for a feature bound [m].

    mode 'max': the bound holds at every corner: each 3 x N corner block with E = bound,
    the tightest over corners kept. mode 'rmse': the RMS over corners is bounded:
    the full S with E = sqrt(n_corners) * bound.
    """
    nc = S.shape[0] // 3
    if mode == "rmse":
        return uniform_tolerance(S, np.sqrt(nc) * bound), sensitivity_tolerance(S, np.sqrt(nc) * bound)
    if mode != "max":
        raise ValueError(f"tolerance mode {mode!r}; valid: 'max', 'rmse'")
    u, t = np.inf, np.full(S.shape[1], np.inf)
    for i in range(nc):
        blk = S[3 * i : 3 * i + 3]
        if not np.any(blk):
            continue
        u = min(u, uniform_tolerance(blk, bound))
        t = np.minimum(t, sensitivity_tolerance(blk, bound))
    return u, t


# ------------------------------------------------------------------- analysis
def per_bone_rms(S: np.ndarray, bone_names: np.ndarray) -> tuple[list[str], np.ndarray]:
    """(bones, ``(n_bones, p)``): RMS over each bone's corners of the displacement of each
    column (a 100 % change of the parameter, Fig. 5)."""
    disp2 = (S.reshape(-1, 3, S.shape[1]) ** 2).sum(axis=1)  # (nc, p)
    bones = list(dict.fromkeys(bone_names))
    out = np.array([np.sqrt(disp2[bone_names == b].mean(axis=0)) for b in bones])
    return bones, out


def analyse(S: np.ndarray, params: list[str], bone_names: np.ndarray, bound: float = 5e-3,
            n_modes: int = 4) -> dict[str, Any]:
    """Ranking, SVD and tolerances of a sensitivity matrix."""
    nc = S.shape[0] // 3
    norms = np.linalg.norm(S, axis=0)
    order = np.argsort(-norms)
    bones, rms = per_bone_rms(S, bone_names)
    U, sig, Vt = np.linalg.svd(S, full_matrices=False)
    k = min(n_modes, len(sig))
    modes = Vt[:k].T * (sig[:k] / np.sqrt(nc))  # (p, k) RMS displacement per corner [m]
    u_max, t_max = tolerances(S, bound, "max")
    u_rms, t_rms = tolerances(S, bound, "rmse")
    return {
        "column_norm_m": dict(zip(params, norms)),
        "ranking": [params[i] for i in order],
        "per_bone_rms_m": {"bones": bones, "values": rms},
        "singular_values": sig,
        "V": Vt.T,
        "modes_scaled_m": modes,
        "tolerance": {
            "bound_m": bound,
            "uniform_max": u_max,
            "uniform_rmse": u_rms,
            "max": dict(zip(params, t_max)),
            "rmse": dict(zip(params, t_rms)),
        },
    }


# --------------------------------------------------------- checks by re-solving
def _solve_z(model, params: dict[str, float], solve, settings):
    from ..solvers.equilibrium import feature_points

    m = model.with_params(params)
    eq = solve(m, settings)
    if not eq.converged:
        from ..solvers.diagnosis import NoEquilibrium

        raise NoEquilibrium(f"re-solve with {params} (finite-difference check / validation) did not converge "
                            f"(residual {eq.residual_norm:.3e}, {eq.engine.get('reason', '')}: "
                            f"{eq.engine.get('message', '')}); a smaller sensitivity.fd_rel_step or "
                            "validation_steps may stay on the equilibrium branch")
    return m, eq, feature_points(m, eq.position, eq.rotation)


def fd_check(model, sens: Sensitivity, solve, settings, linearize, par: Parameterisation,
             rel_step: float = 1e-3, which: list[str] | None = None) -> dict[str, Any]:
    """Central finite differences of the full nonlinear solve, parameter by parameter.

    For each parameter the model is re-solved at ``xi +- h`` and ``xi +- 2h``
    (``h = rel_step * xi``), giving the central quotients ``D(h)`` and ``D(2h)``.
    The error bound of ``D(h)`` has two parts, both measured, none assumed:

    * solver error: each re-solve stops with a residual ``r``; its solution error is
      ``dx = K^-1 r`` (with the factorised tangent of that re-solve, from ``linearize``)
      and its feature error ``|Z dx|``; ``D(h)`` inherits ``(e+ + e-) / (2h)``;
    * truncation error ``O(h^2)``: estimated by Richardson as ``|D(2h) - D(h)| / 3``,
      itself uncertain by the solver error of both quotients.

    A parameter passes when ``max |D(h) - S|`` is within twice that bound. The report
    also gives the Richardson-extrapolated quotient's error (fourth order).
    """
    from ..solvers.linearization import current_ratios

    xi0 = current_ratios(model, par)
    names = par.names if which is None else which
    out: dict[str, Any] = {"rel_step": rel_step, "params": {}, "passed": True}
    t0 = time.perf_counter()
    for name in progress.iterate(names, "finite-difference check", unit="param"):
        p = par.names.index(name)
        h = rel_step * xi0[p]
        z, e = {}, {}
        for k in (1, -1, 2, -2):
            m, eq, zk = _solve_z(model, {name: xi0[p] + k * h}, solve, settings)
            lin = linearize(m, eq, par)
            dxe = factorize(lin.K).solve(_residual_free(m, eq, lin))
            z[k], e[k] = zk.ravel(), float(np.abs(lin.Z @ dxe).max())
        d1 = (z[1] - z[-1]) / (2 * h)
        d2 = (z[2] - z[-2]) / (4 * h)
        e1 = (e[1] + e[-1]) / (2 * h)
        e2 = (e[2] + e[-2]) / (4 * h)
        trunc = float(np.abs(d2 - d1).max()) / 3
        col = sens.S[:, p]
        err = float(np.abs(d1 - col).max())
        bound = float(2 * (trunc + e1 + (e1 + e2) / 3) + 1e-15)
        ok = err <= bound
        out["params"][name] = {"max_abs_error": err, "bound": bound, "truncation_estimate": trunc,
                               "solver_error": e1, "richardson_error": float(np.abs(d1 + (d1 - d2) / 3 - col).max()),
                               "max_abs_S": float(np.abs(col).max()), "passed": bool(ok)}
        out["passed"] = out["passed"] and bool(ok)
    out["time_s"] = time.perf_counter() - t0
    return out


def _residual_free(model, eq, lin: Linearization) -> np.ndarray:
    """Gradient of the potential at the solution, on the free coordinates (the residual)."""
    g = eq.engine.get("gradient")
    if g is None:
        from ..mechanics.assembly import RxyzAssembly

        g = RxyzAssembly(model).gradient(eq.q)
    return np.asarray(g)[lin.free]


def validate(model, eq0, sens: Sensitivity, solve, settings, steps=(0.01, 0.1)) -> list[dict[str, Any]]:
    """Fig. 4: relative error of the linear prediction for each parameter and step.

    Error per vertebra: RMS over its corners of ``|dz_true - S dxi|``, normalised by the
    largest per-vertebra RMS displacement under the brace. Each row:
    ``{'param', 'step', 'max_rel_error', 'per_vertebra': {vertebra: relative error}}``.
    """
    from ..solvers.equilibrium import feature_points, rest_state

    rest = rest_state(model)
    z_rest = feature_points(model, rest.position, rest.rotation)
    z0 = feature_points(model, eq0.position, eq0.rotation)
    bones = model.features.bone_name
    vert = np.array([b != "pelvis" for b in bones])
    brace = np.linalg.norm(z0 - z_rest, axis=1)
    norm = max(np.sqrt(np.mean(brace[bones == b] ** 2)) for b in dict.fromkeys(bones[vert]))
    rows = []
    par_names = sens.params
    given = model.case.data["params"] if model.case is not None else {}
    for p, name in enumerate(progress.iterate(par_names, "validation (Fig. 4)", unit="param")):
        xi = float(given.get(name, 1.0))
        for step in steps:
            _, _, z = _solve_z(model, {name: xi * (1 + step)}, solve, settings)
            pred = z0 + (sens.S[:, p] * xi * step).reshape(-1, 3)
            e = np.linalg.norm(z - pred, axis=1)
            names = list(dict.fromkeys(bones[vert]))
            per = [np.sqrt(np.mean(e[bones == b] ** 2)) for b in names]
            rows.append({"param": name, "step": step, "max_rel_error": float(max(per) / norm),
                         "per_vertebra": {str(b): float(v / norm) for b, v in zip(names, per)}})
    return rows
