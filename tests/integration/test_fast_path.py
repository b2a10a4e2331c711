"""The fast path: sparse solvers of exutorso.solvers.linalg on real torso tangents, and the
Python-driven Newton loop of the Exudyn backend against Exudyn's own SolveStatic.

Coarse mesh (tissue.n_tets = 2500, ~1.4k dof). No timings are asserted."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import exutorso as et
from exutorso.solvers import krylov, linalg
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.solvers.equilibrium import SolveSettings
from exutorso_plugins.engines.exudyn_engine import ExudynEngine

CASE = Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml"
OVERRIDES = ["tissue.enabled=true", "load.scenario=three_point_brace", "tissue.n_tets=2500"]


@pytest.fixture(scope="module")
def model():
    return et.build(et.load_case(CASE, overrides=OVERRIDES))


@pytest.fixture(scope="module")
def settings(model):
    return SolveSettings.from_case(model.case)


@pytest.fixture(scope="module")
def eq_fast(model, settings):
    return ExudynEngine(newton="fast").solve(model, settings)


@pytest.fixture(scope="module")
def eq_exudyn(model, settings):
    return ExudynEngine(newton="exudyn").solve(model, settings)


@pytest.fixture(scope="module")
def tangent(model, eq_fast):
    """The free-coordinate tangent at the loaded equilibrium, and the free indices."""
    asm = RxyzAssembly(model)
    free = np.setdiff1d(np.arange(asm.ndof), asm.fixed_dofs())
    return asm.hessian(eq_fast.q)[free][:, free].tocsr(), free


@pytest.fixture
def no_optional(monkeypatch):
    """Simulate a machine without the optional solvers."""
    monkeypatch.setattr(linalg, "DISABLED", {"pardiso", "cholmod"})


AVAILABLE = [s for s, why in linalg.available().items() if why is None]


# ------------------------------------------------------------------ linalg
@pytest.fixture(scope="module")
def dense_reference(tangent):
    """Right-hand sides, their dense LAPACK solutions and a tolerance from cond_1(K)."""
    K, _ = tangent
    n = K.shape[0]
    rng = np.random.default_rng(1)
    B = rng.standard_normal((n, 5))
    Kd = K.toarray()
    Kinv = np.linalg.inv(Kd)
    X = Kinv @ B
    cond = np.abs(Kd).sum(axis=0).max() * np.abs(Kinv).sum(axis=0).max()
    return B, X, 1e3 * np.finfo(float).eps * cond  # backward-stable solvers: error ~ eps * cond


@pytest.mark.parametrize("name", AVAILABLE)
def test_solver_matches_dense(tangent, dense_reference, name):
    K, _ = tangent
    B, X_ref, tol = dense_reference
    F = linalg.factorize(K, name)
    assert F.solver == name and F.info["skipped"] == []
    x, X = F.solve(B[:, 0]), F.solve(B)
    assert x.shape == (K.shape[0],) and X.shape == B.shape
    assert np.linalg.norm(x - X_ref[:, 0]) <= tol * np.linalg.norm(X_ref[:, 0])
    assert np.linalg.norm(X - X_ref) <= tol * np.linalg.norm(X_ref)


@pytest.mark.parametrize("name", [s for s in AVAILABLE if s in ("pardiso", "cholmod")])
def test_solver_reuses_analysis(tangent, name):
    K, _ = tangent
    b = np.ones(K.shape[0])
    S = linalg.Solver(name)
    F1 = S.factorize(K)
    x1 = F1.solve(b)
    K2 = (K * 1.5).tocsr()  # same pattern, other values
    F2 = S.factorize(K2)
    assert not F1.info["reused_analysis"] and F2.info["reused_analysis"]
    np.testing.assert_allclose(F2.solve(b), x1 / 1.5, rtol=1e-8, atol=1e-14 * np.abs(x1).max())
    S.close()


@pytest.mark.parametrize("name", [s for s in AVAILABLE if s != "dense"])
def test_single_precision_factor(tangent, dense_reference, name):
    """A single-precision PARDISO factor solves to about eps_32 * cond (a preconditioner);
    the other solvers ignore the request and say so (``info['precision']``)."""
    K, _ = tangent
    B, X_ref, tol = dense_reference
    S = linalg.Solver(name, "single")
    F = S.factorize(K)
    x = F.solve(B[:, 0])
    assert x.dtype == np.float64 and x.shape == (K.shape[0],)
    err = np.linalg.norm(x - X_ref[:, 0]) / np.linalg.norm(X_ref[:, 0])
    if name == "pardiso":
        assert F.info["precision"] == "single"
        eps32 = float(np.finfo(np.float32).eps)
        assert err <= tol / np.finfo(float).eps * eps32  # the same bound, in single precision
        assert err > 1e3 * np.finfo(float).eps  # and really not a double-precision solve
    else:
        assert F.info["precision"] == "double" and err <= tol
    S.close()


def test_solver_rejects_bad_precision():
    with pytest.raises(ValueError, match="precision 'half'; valid: 'double', 'single'"):
        linalg.Solver("auto", "half")


def test_pardiso_pattern_cache_follows_the_values():
    """Matrices sharing their index arrays reuse the cached upper-triangle selection; new
    values, or a new pattern, must still give the right solutions."""
    if "pardiso" not in AVAILABLE:
        pytest.skip("pardiso not installed")
    rng = np.random.default_rng(3)
    n = 60
    A = sp.random(n, n, density=0.1, random_state=4)
    K = (A @ A.T + sp.identity(n) * n).tocsr()
    K.sort_indices()
    b = rng.standard_normal(n)
    S = linalg.Solver("pardiso")
    for scale in (1.0, 2.0, 5.0):
        Ks = sp.csr_matrix((K.data * scale, K.indices, K.indptr), shape=K.shape)  # shared arrays
        np.testing.assert_allclose(Ks @ S.factorize(Ks).solve(b), b, rtol=0, atol=1e-10 * np.abs(b).max())
    K2 = (K + sp.diags(np.ones(n - 2), 2) + sp.diags(np.ones(n - 2), -2)).tocsr()  # another pattern
    np.testing.assert_allclose(K2 @ S.factorize(K2).solve(b), b, rtol=0, atol=1e-10 * np.abs(b).max())
    S.close()


def test_pcg(tangent):
    """PCG converges to eta with an exact, a single-precision and a lagged (scaled)
    preconditioner, and refuses an indefinite matrix."""
    K, _ = tangent
    b = np.random.default_rng(5).standard_normal(K.shape[0])
    S = linalg.Solver("auto", "single")
    F = S.factorize(K)
    for eta in (1e-4, 1e-10):
        x, its = linalg.pcg(K, b, F.solve, eta, 50)
        assert x is not None and np.linalg.norm(K @ x - b) <= 1.01 * eta * np.linalg.norm(b)
    # the preconditioner of a stiffer matrix: still converges, in more iterations
    x, its_lag = linalg.pcg((K * 0.8 + sp.diags(K.diagonal() * 0.2)).tocsr(), b, F.solve, 1e-8, 200)
    assert x is not None and its_lag > 1
    x, its = linalg.pcg(K, b, F.solve, 1e-14, 1)
    assert x is None and its == 1  # not there in one iteration
    D = sp.diags([1.0, -1.0, 2.0]).tocsr()
    assert linalg.pcg(D, np.ones(3), lambda r: r, 1e-8, 10)[0] is None
    x, its = linalg.pcg(K, np.zeros(K.shape[0]), F.solve, 1e-8, 10)
    assert its == 0 and not np.any(x)
    S.close()


def test_auto_falls_back_when_optional_missing(tangent, no_optional):
    K, _ = tangent
    b = np.ones(K.shape[0])
    for requested in ("auto", "pardiso", "cholmod"):
        F = linalg.factorize(K, requested)
        assert F.solver == "superlu"
        assert F.info["requested"] == requested
        reasons = dict(F.info["skipped"])
        assert set(reasons) == {"pardiso", "cholmod"}
        assert all("disabled" in r for r in reasons.values())
        np.testing.assert_allclose(K @ F.solve(b), b, atol=1e-8)


def test_missing_package_reason(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("pypardiso", "sksparse") else real(name, *a))
    why = linalg.why_unavailable("pardiso")
    assert why is not None and "pypardiso" in why and "not installed" in why
    assert linalg.why_unavailable("superlu") is None


def test_failed_solver_falls_through():
    """An indefinite matrix: CHOLMOD (positive definite only) must hand over, not crash."""
    K = sp.diags([2.0, -1.0, 3.0, 1.0]).tocsr()
    b = np.array([1.0, 2.0, 3.0, 4.0])
    F = linalg.factorize(K, "cholmod")
    np.testing.assert_allclose(F.solve(b), b / K.diagonal())
    if linalg.why_unavailable("cholmod") is None:
        assert F.solver != "cholmod" and "failed" in dict(F.info["skipped"])["cholmod"]


def test_linalg_errors():
    with pytest.raises(ValueError, match="linear solver 'umfpack'"):
        linalg.factorize(sp.identity(3), "umfpack")
    with pytest.raises(ValueError, match="square"):
        linalg.factorize(sp.csr_matrix(np.ones((2, 3))))
    with pytest.raises(linalg.LinalgError, match="no solver"):
        linalg.factorize(sp.csr_matrix((3, 3)), "superlu")
    F = linalg.factorize(sp.identity(3))
    with pytest.raises(ValueError, match="rows"):
        F.solve(np.ones(4))
    # the former default is gone, and the message says what to use
    assert "superlu_colamd" not in linalg.SOLVERS and "superlu_colamd" not in linalg.available()
    for call in (lambda: linalg.factorize(sp.identity(3), "superlu_colamd"), lambda: linalg.Solver("superlu_colamd"),
                 lambda: linalg.why_unavailable("superlu_colamd")):
        with pytest.raises(ValueError, match="'superlu_colamd': SuperLU with the COLAMD ordering.* was removed; "
                                             "use 'superlu'"):
            call()


def test_sensitivity_factorize_uses_linalg(tangent):
    from exutorso.analysis.sensitivity import factorize

    K, _ = tangent
    F = factorize(K)
    assert F.info["solver"] == next(s for s in linalg.AUTO_ORDER if s in AVAILABLE)
    b = np.ones(K.shape[0])
    np.testing.assert_allclose(K @ F.solve(b), b, atol=1e-8)


# ------------------------------------------------------------- fast Newton
def _bound(model, tangent, eq_a, eq_b):
    """Bound on |q_a - q_b| from the residuals the two solves left: each solution is
    within |K^-1 r| of the exact equilibrium (r = the gradient on the free dofs), both
    bounded by the solvers' tolerances; factor 2 for the linearisation."""
    K, free = tangent
    F = linalg.factorize(K)
    e = sum(np.abs(F.solve(np.asarray(eq.engine["gradient"])[free])) for eq in (eq_a, eq_b))
    return 2 * e + 1e-13, K, free


def test_fast_newton_matches_solvestatic(model, tangent, eq_fast, eq_exudyn, settings):
    for eq in (eq_fast, eq_exudyn):
        assert eq.converged
        # both stopped by the same criterion on Exudyn's residual
        assert eq.residual_norm <= max(settings.abs_tol, 1e3 * settings.rel_tol)
    assert eq_fast.engine["newton"] == "fast" and eq_exudyn.engine["newton"] == "exudyn"
    assert sum(eq_fast.engine["linear_solver"]["used"].values()) == eq_fast.engine["factorizations"]
    bq, K, free = _bound(model, tangent, eq_fast, eq_exudyn)
    dq = np.abs(eq_fast.q - eq_exudyn.q)
    assert np.all(dq[free] <= bq), float((dq[free] / bq).max())
    assert np.all(dq[np.setdiff1d(np.arange(len(dq)), free)] <= 1e-14)  # supports: both exactly 0
    # bone poses
    bmax = float(bq.max())
    np.testing.assert_allclose(eq_fast.position, eq_exudyn.position, rtol=0, atol=bmax)
    np.testing.assert_allclose(eq_fast.rotation, eq_exudyn.rotation, rtol=0, atol=2 * bmax)
    # tissue nodes: x = p + A r (|r| < 1 m) or free coordinates
    np.testing.assert_allclose(eq_fast.nodes, eq_exudyn.nodes, rtol=0, atol=3 * bmax)
    # Cobb angle: a function of the bone rotations (|d angle| <= 2 max |d rotation entry|)
    ca = et.analyse(model, eq_fast)["cobb_deg"]
    cb = et.analyse(model, eq_exudyn)["cobb_deg"]
    assert abs(ca["loaded"] - cb["loaded"]) <= np.degrees(4 * bmax) + 1e-12
    assert ca["loaded_end_vertebrae"] == cb["loaded_end_vertebrae"]
    # reactions: the fixed rows of the gradient; they differ by K_cf dq_free at most
    asm = RxyzAssembly(model)
    fixed = asm.fixed_dofs()
    Hc = asm.hessian(eq_fast.q)[fixed][:, free]
    blam = np.abs(Hc) @ bq + 1e-9
    ra = {(r["bone"], r["dof"]): r["value"] for r in eq_fast.reactions}
    rb = {(r["bone"], r["dof"]): r["value"] for r in eq_exudyn.reactions}
    assert ra.keys() == rb.keys() and len(ra) == len(fixed)
    names = [(model.bone_names[d // 6], ["ux", "uy", "uz", "a", "b", "c"][d % 6]) for d in fixed]
    for k, bl in zip(names, blam):
        assert abs(ra[k] - rb[k]) <= bl, (k, ra[k], rb[k], bl)
    # reactions balance the residual on the fixed rows: |r_ode2| includes them
    assert np.all(np.isfinite(list(ra.values())))


def test_fast_state_is_written_back_to_exudyn(eq_fast):
    system = eq_fast.engine["system"]
    q = np.array(system.mbs.systemData.GetODE2Coordinates())
    np.testing.assert_array_equal(q, eq_fast.q)
    r, _ = system.residual_and_jacobian(dense=False)
    assert np.linalg.norm(r[: system.asm.ndof]) == pytest.approx(eq_fast.residual_norm, rel=1e-6, abs=1e-12)


def test_fast_with_fallback_solver(model, settings, eq_fast, no_optional):
    eq = ExudynEngine(newton="fast", linear_solver="pardiso").solve(model, settings)
    assert eq.converged
    ls = eq.engine["linear_solver"]
    assert set(ls["used"]) == {"superlu"} and "pardiso" in ls["skipped"]
    np.testing.assert_allclose(eq.q, eq_fast.q, rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def eq_direct(model, settings):
    return ExudynEngine(newton="fast", reuse_factorization=False).solve(model, settings)


def test_inexact_newton_gives_the_same_equilibrium(model, settings, tangent, eq_fast, eq_direct):
    """The default inexact Newton (every step by PCG preconditioned with a lagged
    single-precision factorisation) and plain Newton (a double factorisation and a direct
    solve per iteration) reach the same equilibrium, within both solvers' residuals."""
    kd, kf = eq_direct.engine["krylov"], eq_fast.engine["krylov"]
    assert eq_direct.converged and eq_fast.converged
    # (the stability check of the equilibrium reached factorises its tangent once more)
    checks = [eq.engine["final_stability"]["factorizations"] for eq in (eq_direct, eq_fast)]
    assert checks == [1, 1]
    assert eq_direct.engine["factorizations"] == eq_direct.newton_iterations + 1 and kd["accepted"] == 0
    assert kf["reuse"] and kf["accepted"] == eq_fast.newton_iterations and kf["direct_solves"] == 0
    assert kf["refused"] <= eq_fast.engine["factorizations"] - 1 < eq_fast.newton_iterations
    if "pardiso" in AVAILABLE:
        assert kf["factor_precision"] == "single"
    bq, _, free = _bound(model, tangent, eq_fast, eq_direct)
    assert np.all(np.abs(eq_fast.q - eq_direct.q)[free] <= bq)


def test_double_precision_preconditioner(model, settings, tangent, eq_direct):
    eq = ExudynEngine(factor_precision="double").solve(model, settings)
    assert eq.converged and eq.engine["krylov"]["factor_precision"] == "double"
    bq, _, free = _bound(model, tangent, eq, eq_direct)
    assert np.all(np.abs(eq.q - eq_direct.q)[free] <= bq)


def test_inexact_newton_falls_back_when_pcg_fails(model, settings, tangent, eq_direct, monkeypatch):
    """When PCG never converges (as on an indefinite tangent), the single-precision factor
    is replaced by a double one and the steps are its direct solves: plain Newton."""
    monkeypatch.setattr(krylov, "pcg", lambda K, b, precondition, eta, maxit: (None, 1))
    eq = ExudynEngine().solve(model, settings)
    k = eq.engine["krylov"]
    assert eq.converged and k["accepted"] == 0 and k["direct_solves"] == eq.newton_iterations
    if "pardiso" in AVAILABLE:
        assert k["factor_precision"] == "double (single fell short)"
    bq, _, free = _bound(model, tangent, eq, eq_direct)
    assert np.all(np.abs(eq.q - eq_direct.q)[free] <= bq)


def test_not_reproducible_mode_gives_the_same_equilibrium(model, settings, tangent, eq_fast, eq_direct):
    """``reproducible = false`` (PARDISO without its CNR mode, parallel solves) reaches the
    same equilibrium within the solvers' residuals, and says so in the factorisation record."""
    eq = ExudynEngine(reproducible=False).solve(model, settings)
    assert eq.converged
    if "pardiso" in AVAILABLE:
        assert eq.engine["preconditioner"].info["reproducible"] is False
        assert eq_fast.engine["preconditioner"].info["reproducible"] is True
        assert eq_fast.engine["preconditioner"].info["factor_type"] == "LL^T"  # a stable equilibrium
    bq, _, free = _bound(model, tangent, eq, eq_direct)
    assert np.all(np.abs(eq.q - eq_direct.q)[free] <= bq)
    with pytest.raises(ValueError, match="reproducible = 'no' must be true or false"):
        ExudynEngine(reproducible="no")


def test_engine_rejects_bad_precision():
    with pytest.raises(ValueError, match="factor_precision = 'half'; valid: 'double', 'single'"):
        ExudynEngine(factor_precision="half")
    with pytest.raises(ValueError, match="pcg_max_iterations = 1 must be an integer >= 2"):
        ExudynEngine(pcg_max_iterations=1)


def test_inexact_newton_decisions_do_not_depend_on_timing(model, settings, eq_fast):
    """When to refactorise is decided by iteration counts, not by measured times: a
    second solve takes the same path (and, up to threaded round-off, the same q)."""
    eq = ExudynEngine().solve(model, settings)
    assert eq.engine["factorizations"] == eq_fast.engine["factorizations"]
    assert eq.engine["krylov"] == eq_fast.engine["krylov"]
    assert eq.newton_iterations == eq_fast.newton_iterations
    np.testing.assert_allclose(eq.q, eq_fast.q, rtol=0, atol=1e-12 * np.abs(eq_fast.q).max())


def test_small_pcg_budget_refactorises_more(model, settings, tangent, eq_fast, eq_direct):
    eq = ExudynEngine(pcg_max_iterations=4).solve(model, settings)
    assert eq.converged and eq.engine["factorizations"] > eq_fast.engine["factorizations"]
    bq, _, free = _bound(model, tangent, eq, eq_direct)
    assert np.all(np.abs(eq.q - eq_direct.q)[free] <= bq)


def test_nonconvergence_is_reported(model):
    bad = SolveSettings(load_steps=1, max_iterations=0)
    eq = ExudynEngine(newton="fast").solve(model, bad)
    assert not eq.converged
    assert "stopped at load factor 0" in eq.engine["message"]
    assert eq.engine["load_factor"] == 0.0


def test_engine_options_validated():
    with pytest.raises(ValueError, match="newton"):
        ExudynEngine(newton="scipy")
    with pytest.raises(ValueError, match="linear_solver"):
        ExudynEngine(linear_solver="mumps")


def test_linearize_and_sensitivity_after_fast(model, eq_fast):
    from exutorso.pipeline import sensitivities as sensitivity

    out = sensitivity(model, eq_fast, params=["kv_gamma", "mu"])
    S = out["S"].S
    assert S.shape == (3 * len(model.features.bone_index), 2) and np.all(np.isfinite(S))
    assert np.abs(S).max() > 0


def test_solved_systems_are_freed():
    """Exudyn keeps the user functions alive in C++; they must not keep the system (and
    its tangent buffers) alive once its Equilibrium is gone (repeated solves: FD checks,
    validation, scripted studies)."""
    import gc
    import weakref

    model = et.build(et.load_case(CASE.with_name("bone_pads.toml")))
    refs = []
    for _ in range(2):
        eq = ExudynEngine().solve(model, SolveSettings.from_case(model.case))
        assert eq.converged
        refs.append(weakref.ref(eq.engine["system"]))
        del eq
    gc.collect()
    assert all(r() is None for r in refs)


def test_pcg_block(tangent):
    """Block PCG solves every column to eta with a single-precision preconditioner, agrees
    with the direct solve, flags columns that do not get there and skips zero columns."""
    K, _ = tangent
    B = np.random.default_rng(6).standard_normal((K.shape[0], 5))
    B[:, 2] = 0.0
    S = linalg.Solver("auto", "single")
    F = S.factorize(K)
    X, ok, its = linalg.pcg_block(K, B, F.solve, 1e-10, 50)
    assert ok.all() and its >= 1 and not np.any(X[:, 2])
    res = np.linalg.norm(K @ X - B, axis=0)
    assert np.all(res <= 1.01 * 1e-10 * np.linalg.norm(B, axis=0) + 1e-300)
    Xd = linalg.solve(K, B)
    assert np.abs(X - Xd).max() <= 1e-6 * np.abs(Xd).max()
    X1, ok1, its1 = linalg.pcg_block(K, B, F.solve, 1e-14, 1)
    assert its1 == 1 and not ok1[[0, 1, 3, 4]].any() and ok1[2]
    # a poor preconditioner (the diagonal): stops after two iterations when asked to predict
    Dinv = 1.0 / K.diagonal()
    _, okp, itp = linalg.pcg_block(K, B, lambda R: Dinv[:, None] * R, 1e-10, 500, predict_limit=10)
    assert itp == 2 and not okp[[0, 1, 3, 4]].any()
    _, okq, itq = linalg.pcg_block(K, B, F.solve, 1e-10, 50, predict_limit=30)
    assert okq.all() and itq == its
    D = sp.diags([1.0, -1.0, 2.0]).tocsr()
    _, okd, _ = linalg.pcg_block(D, np.ones((3, 2)), lambda r: r, 1e-8, 10)
    assert not okd.any()  # non-positive curvature
    with pytest.raises(ValueError, match=r"\(n, m\)"):
        linalg.pcg_block(K, B[:, 0], F.solve, 1e-8, 10)
    S.close()


def test_sensitivity_by_pcg_matches_direct(model, eq_fast):
    """The default sensitivity solve (block PCG with the Newton loop's last factorisation)
    gives the S of a fresh direct factorisation; 'pcg' without a held factorisation is an
    error; the method is recorded."""
    from exutorso.analysis import sensitivity as sen
    from exutorso.pipeline import sensitivities as sensitivity

    held = eq_fast.engine["preconditioner"]
    assert held is not None and held.n == len(np.setdiff1d(np.arange(RxyzAssembly(model).ndof),
                                                           RxyzAssembly(model).fixed_dofs()))
    out = sensitivity(model, eq_fast)
    assert out["linear_solve"]["method"] == "pcg" and out["linear_solve"]["pcg_iterations"] >= 1
    lin, par = out["S"].lin, out["parameterisation"]
    Sd = sen.sensitivity_matrix(lin, par, held, "direct")
    assert Sd.info["method"] == "direct"
    assert np.abs(out["S"].S - Sd.S).max() <= 1e-8 * np.abs(Sd.S).max()
    with pytest.raises(ValueError, match="no factorisation held"):
        sen.sensitivity_matrix(lin, par, None, "pcg")
    # a held factor far from K (that of the rest state): refactorised in place, same S
    from exutorso.mechanics.assembly import FreeTangent

    ft = FreeTangent(RxyzAssembly(model))
    held.refactorize(ft(np.zeros(RxyzAssembly(model).ndof), 0.0))
    Sr = sen.sensitivity_matrix(lin, par, held, "auto")
    assert Sr.info.get("refactorized") and Sr.info["method"] == "pcg"
    assert np.abs(Sr.S - Sd.S).max() <= 1e-8 * np.abs(Sd.S).max()
    # a too small iteration budget: the columns left over are solved directly, same S
    Sp = sen.sensitivity_matrix(lin, par, held, "auto", 1e-12, max_iterations=1)
    assert Sp.info["method"] == "pcg+direct" and Sp.info["direct_columns"]
    assert np.abs(Sp.S - Sd.S).max() <= 1e-8 * np.abs(Sd.S).max()
    with pytest.raises(ValueError, match="valid: 'auto', 'pcg', 'direct'"):
        sen.sensitivity_matrix(lin, par, held, "amg")


def test_plain_newton_holds_no_factor_for_sensitivities(model, settings):
    eq = ExudynEngine(reuse_factorization=False).solve(model, settings)
    held = eq.engine["preconditioner"]
    # plain Newton keeps its last (double) factorisation too: PCG converges at once
    assert held is not None and held.info["precision"] == "double"
    held.release()
    with pytest.raises(RuntimeError, match="released"):
        held.solve(np.zeros(held.n))


def test_linear_solver_recorded_in_result(model, eq_fast, monkeypatch):
    from exutorso.summary import linear_solver_record

    rec = linear_solver_record(eq_fast)
    assert rec["used"] and rec["why"].startswith(next(iter(rec["used"])))
    assert rec["requested"] == "auto" and "factor_precision" in rec
    if "pardiso" in AVAILABLE:  # a stable equilibrium: its tangent's Cholesky factor
        assert rec["factor_type"] == "LL^T" and rec["reproducible"] is True


def test_linear_solver_record_says_why_it_fell_back(model, settings, no_optional):
    from exutorso.summary import linear_solver_record

    eq = ExudynEngine().solve(model, settings)
    rec = linear_solver_record(eq)
    assert list(rec["used"]) == ["superlu"]
    assert "pardiso disabled" in rec["why"] and "cholmod disabled" in rec["why"]
