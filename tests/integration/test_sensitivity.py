"""Implicit sensitivities: against finite differences of the full solve, the tolerance
formulas on matrices with a known SVD, structural zeros."""

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso import registry
from exutorso.analytic import chain_model, random_frame
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.solvers.equilibrium import SolveSettings, feature_points
from exutorso.geometry.features import FeatureLayout
from exutorso.solvers.linearization import dgradient_dparams, feature_jacobian, rxyz_linearization
from exutorso.mechanics.params import parameterisation
from exutorso.analysis.sensitivity import sensitivity_matrix, sensitivity_tolerance, tolerances, uniform_tolerance

CASES = Path(__file__).resolve().parents[2] / "cases"
COARSE = ["tissue.n_tets=2000", "sensitivity.enabled=false", "solve.rel_tol=1e-10", "solve.abs_tol=1e-10"]


@pytest.fixture(scope="module")
def coarse():
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=COARSE)
    model = et.build(case)
    eq = et.solve(model)
    assert eq.converged
    return model, eq


def test_parameter_derivative_is_fd_of_the_gradient(coarse):
    model, eq = coarse
    par = parameterisation(model.joints.names, model.joints.types, "grouped")
    asm = RxyzAssembly(model)
    G = dgradient_dparams(model, asm, eq.q, par)
    h = 1e-6
    for name in ("kv_gamma", "kr_x", "ks_beta", "mu", "lambda"):
        p = par.names.index(name)
        gp = RxyzAssembly(model.with_params({name: 1 + h})).gradient(eq.q)
        gm = RxyzAssembly(model.with_params({name: 1 - h})).gradient(eq.q)
        fd = (gp - gm) / (2 * h)
        assert np.abs(fd - G[:, p]).max() <= 1e-7 * np.abs(G[:, p]).max()


def test_feature_jacobian_is_fd(coarse, rng):
    model, eq = coarse
    asm = RxyzAssembly(model)
    Z = feature_jacobian(model, asm, eq.q)
    v = rng.normal(size=asm.ndof) * 1e-2
    h = 1e-6

    def z(q):
        p, A = asm.bone_pose(q)
        return feature_points(model, p, A).ravel()

    fd = (z(eq.q + h * v) - z(eq.q - h * v)) / (2 * h)
    assert np.abs(fd - Z @ v).max() < 1e-8


def test_implicit_S_matches_fd_of_the_full_solve(coarse):
    """Central FD of complete nonlinear re-solves, with the error bound from the solver residuals."""
    model, eq = coarse
    res = et.sensitivities(model, eq, params=["kv_gamma", "kv_beta", "kr_alpha", "ks_z", "mu", "lambda"],
                             check_fd=True)
    fd = res["fd_check"]
    assert fd["passed"], fd
    for name, r in fd["params"].items():
        assert r["max_abs_error"] <= r["bound"]
        # and the bound itself is tight: far below the size of the sensitivity
        assert r["bound"] < 1e-3 * r["max_abs_S"], (name, r)


def test_validation_small_and_large_steps(coarse):
    """Fig. 4: the linear prediction is good at 1 % and within 10 % at 10 %."""
    model, eq = coarse
    res = et.sensitivities(model, eq, params=["kv_gamma", "mu", "kv_x"], validate=True)
    errs = {(r["param"], r["step"]): r["max_rel_error"] for r in res["validation"]}
    for (name, step), e in errs.items():
        assert e < (0.01 if step == 0.01 else 0.1), (name, step, e)
        if step == 0.1:
            assert e > errs[(name, 0.01)]  # nonlinearity grows with the step


def _known_svd(rng, n_rows, sig):
    U, _ = np.linalg.qr(rng.normal(size=(n_rows, len(sig))))
    V = random_frame(rng) if len(sig) == 3 else np.linalg.qr(rng.normal(size=(len(sig), len(sig))))[0]
    return U @ np.diag(sig) @ V.T, V


def test_tolerance_formulas_on_a_known_svd(rng):
    sig = np.array([4.0, 1.0, 0.25, 0.01])
    S, V = _known_svd(rng, 12, sig)
    E, N = 0.005, 4
    assert np.isclose(uniform_tolerance(S, E), E / (np.sqrt(N) * sig[0]))
    expected = E / (N * np.sqrt(sig.sum()) * np.max(np.sqrt(sig)[None, :] * np.abs(V), axis=1))
    assert np.allclose(sensitivity_tolerance(S, E), expected)
    # the bound holds: any dxi within the sensitivity-based box keeps |S dxi| < E
    box = sensitivity_tolerance(S, E)
    for _ in range(200):
        dxi = box * rng.choice([-1.0, 1.0], size=N)
        assert np.linalg.norm(S @ dxi) < E
    assert np.linalg.norm(S @ (uniform_tolerance(S, E) * np.ones(N))) <= E * (1 + 1e-12)


def test_per_corner_and_rms_agree_on_one_corner(rng):
    S, _ = _known_svd(rng, 3, np.array([3.0, 0.5, 0.1]))
    u1, t1 = tolerances(S, 0.005, "max")
    u2, t2 = tolerances(S, 0.005, "rmse")
    assert np.isclose(u1, u2) and np.allclose(t1, t2)
    with pytest.raises(ValueError, match="mode"):
        tolerances(S, 0.005, "mean")


def test_per_corner_keeps_the_tightest(rng):
    A, _ = _known_svd(rng, 3, np.array([1.0, 0.5, 0.1]))
    S = np.vstack([A, 10 * A])
    u, t = tolerances(S, 0.005, "max")
    u10, t10 = tolerances(10 * A, 0.005, "max")
    assert np.isclose(u, u10) and np.allclose(t, t10)


def test_absent_parameter_has_an_exactly_zero_column(rng):
    """A chain of 'thoracic' joints has no rib joints: the kr_* and ks_* columns are exactly zero."""
    n = 4
    coms = np.cumsum(rng.normal(size=(n, 3)) * 0.01 + [0, 0.03, 0], axis=0)
    m = chain_model(coms, 0.5 * (coms[1:] + coms[:-1]), [random_frame(rng) for _ in range(n - 1)],
                    np.tile([2e5, 1e6, 3e5, 150, 120, 90], (n - 1, 1)), registry.create("joint_law", "linear_axis_angle"),
                    load_points=coms[-1:], load_forces=[[5.0, 1.0, -2.0]])
    m.features = FeatureLayout(bone_index=np.repeat(np.arange(n), 2), bone_name=np.repeat([f"B{i}" for i in range(n)], 2),
                               local=rng.normal(size=(2 * n, 3)) * 0.01)
    eq = registry.create("engine", "exudyn").solve(m, SolveSettings())
    par = parameterisation(m.joints.names, m.joints.types, "grouped",
                           [p for p in parameterisation(m.joints.names, m.joints.types).names if p not in ("mu", "lambda")])
    S = sensitivity_matrix(rxyz_linearization(m, eq.q, par), par).S
    for p, name in enumerate(par.names):
        if name.startswith(("kr_", "ks_")):
            assert np.all(S[:, p] == 0.0)
        else:
            assert np.any(S[:, p] != 0.0)


def test_ungrouped_sums_to_grouped(coarse):
    """The same code serves per-joint ratios: the grouped column is the sum of its members."""
    model, eq = coarse
    g = parameterisation(model.joints.names, model.joints.types, "grouped", ["kv_gamma", "mu"])
    names = [f"k.{j}.gamma" for j, t in zip(model.joints.names, model.joints.types) if t in ("thoracic", "lumbar")]
    u = parameterisation(model.joints.names, model.joints.types, "ungrouped", names + ["mu"])
    Sg = sensitivity_matrix(rxyz_linearization(model, eq.q, g), g).S
    Su = sensitivity_matrix(rxyz_linearization(model, eq.q, u), u).S
    assert np.allclose(Su[:, :-1].sum(axis=1), Sg[:, 0], rtol=1e-9, atol=1e-14)
    assert np.allclose(Su[:, -1], Sg[:, 1])
    assert len(parameterisation(model.joints.names, model.joints.types, "ungrouped").names) == 368
