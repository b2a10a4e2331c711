"""The shipped case (coarse mesh) through both engine backends: Exudyn and the
independent reference Newton (own rotation parameterisation, assembly and solver).

Tolerances are derived from both solvers' final residuals: with the residual ``r`` of a
solve, its solution error is ``|K^-1 r|``; the two solutions then differ by at most the
sum of the two errors (computed here with the factorised tangent), and every derived
quantity (features, Cobb, node positions) inherits it through its Jacobian.
"""

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.solvers.equilibrium import feature_points
from exutorso.solvers.linearization import rxyz_linearization
from exutorso.mechanics.params import parameterisation
from exutorso.analysis.sensitivity import factorize, sensitivity_matrix

CASES = Path(__file__).resolve().parents[2] / "cases"


@pytest.fixture(scope="module")
def both():
    case = et.load_case(CASES / "scoliosis_pads.toml",
                        overrides=["tissue.n_tets=2000", "sensitivity.enabled=false", "solve.abs_tol=1e-10"])
    model = et.build(case)
    ex = et.solve(model, backend="exudyn")
    ref = et.solve(model, backend="reference")
    assert ex.converged and ref.converged
    par = parameterisation(model.joints.names, model.joints.types)
    lin = rxyz_linearization(model, ex.q, par)
    lu = factorize(lin.K)
    err = {}
    for name, eq in (("exudyn", ex), ("reference", ref)):
        # residual of each solution measured by the same (Exudyn-side) assembly: the Exudyn
        # solution's q is its own; the reference poses are mapped through their rotation matrices
        err[name] = float(np.abs(lu.solve(np.asarray(eq.engine["gradient"])[lin.free])).max())
    return model, ex, ref, par, lin, err


def test_bone_poses_and_tissue_nodes_agree(both):
    model, ex, ref, _, _, err = both
    tol = 3 * (err["exudyn"] + err["reference"]) + 1e-12
    assert np.abs(ex.position - ref.position).max() <= tol
    assert np.abs(ex.nodes - ref.nodes).max() <= 2 * tol  # attached nodes: (1 + lever arm < 0.5 m) x pose error
    assert np.abs(ex.rotation - ref.rotation).max() <= 2 * tol  # |dR| <= sqrt(2) |d angle|
    # and the solutions are far from trivial
    assert np.abs(ex.position - model.com).max() > 1e-3


def test_features_and_cobb_agree(both):
    model, ex, ref, _, lin, err = both
    z1 = feature_points(model, ex.position, ex.rotation)
    z2 = feature_points(model, ref.position, ref.rotation)
    tol = 10 * (err["exudyn"] + err["reference"]) + 1e-12
    assert np.abs(z1 - z2).max() <= tol
    c1 = et.analyse(model, ex)["cobb_deg"]["loaded"]
    c2 = et.analyse(model, ref)["cobb_deg"]["loaded"]
    assert abs(c1 - c2) < 1e-6


def test_translation_reactions_agree(both):
    model, ex, ref, _, _, _ = both
    rx = {(r["bone"], r["dof"]): r["value"] for r in ex.reactions}
    rr = {(r["bone"], r["dof"]): r["value"] for r in ref.reactions}
    for key in rx:
        if key[1] in ("ux", "uy", "uz"):
            assert abs(rx[key] - rr[key]) < 1e-6 * max(1.0, abs(rx[key])), key
    # the supports carry what the brace does not balance: the support forces and the
    # applied forces add up to zero on every axis (internal forces cancel)
    for r in (rx, rr):
        total = np.zeros(3)
        for (bone, dof), v in r.items():
            if dof in ("ux", "uy", "uz"):
                total["xyz".index(dof[1])] += v
        assert np.abs(total + model.loads.total_force()).max() < 1e-6


def test_sensitivity_matrices_agree(both):
    model, ex, ref, par, lin, _ = both
    S1 = sensitivity_matrix(lin, par).S
    engine = et.pipeline.engine_of(model, "reference")
    S2 = sensitivity_matrix(engine.linearize(model, ref, par), par).S
    assert np.abs(S1 - S2).max() < 1e-6 * np.abs(S1).max()


def test_api_sensitivities_follow_the_backend_of_the_equilibrium(both):
    """``et.sensitivities`` linearises with the backend that solved ``eq`` (the
    coordinates are that backend's), and refuses another one."""
    model, ex, ref, _, _, _ = both
    S1 = et.sensitivities(model, ex, mode="grouped", check_fd=False, validate=False)["S"].S
    S2 = et.sensitivities(model, ref, mode="grouped", check_fd=False, validate=False)["S"].S
    assert np.abs(S1 - S2).max() < 1e-6 * np.abs(S1).max()
    with pytest.raises(ValueError, match="computed by the 'reference' backend"):
        et.sensitivities(model, ref, check_fd=False, validate=False, backend="exudyn")
