"""The most a brace can correct (exutorso.design.bound): the Cobb angle's derivative by skin
forces against differences of full solves, and the optimal field's constraints."""

import numpy as np
import pytest

import exutorso as et
from exutorso.design import bound
from exutorso.design.measures import spine_reference
from exutorso.mechanics.skin_pressure import patch_of

COARSE = ["tissue.n_tets=2500", "sensitivity.enabled=false", "output.report=false"]


@pytest.fixture(scope="module")
def setup():
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE)
    m_c = et.build(case)
    nodes, region = bound.admissible_nodes(m_c)
    ref = spine_reference(m_c)
    m0, eq0 = bound.solve(bound.case_with_load(case, "none", {}))
    vals0, a0 = bound.cobb_adjoint(m0, eq0, ref)
    X = np.asarray(m_c.tissue.mesh.nodes, float)
    sk = m_c.load_context.skin
    area = np.asarray(sk.areas, float)[np.searchsorted(sk.node_ids, nodes)]
    M = patch_of(m_c.tissue.mesh).pair_matrix(nodes)
    return case, m_c, nodes, ref, vals0, a0, X, area, M, bound.node_frames(m_c, nodes)


def test_the_optimal_field_keeps_every_constraint(setup):
    case, m_c, nodes, ref, vals0, a0, X, area, M, frames = setup
    mu, budget, p_max = 0.5, 250.0, 20e3
    lp = bound.bound_lp(a0, nodes, frames, X, area, M, budget, p_max, mu, "inner")
    f, F = lp["f"], lp["F"]
    assert f.min() >= -1e-9 and f.sum() == pytest.approx(budget, rel=1e-9)  # the budget binds
    assert (M @ (f / area)).max() <= p_max * (1 + 1e-9)
    tang = F + f[:, None] * frames[:, 0]  # the friction part, in the tangent plane
    assert np.abs(np.einsum("ij,ij->i", tang, frames[:, 0])).max() < 1e-9
    assert np.all(np.linalg.norm(tang, axis=1) <= mu * f + 1e-9)  # inside the Coulomb cone
    c = X[nodes] - X[nodes].mean(axis=0)
    assert np.abs(F.sum(axis=0)).max() < 1e-6 * budget  # the brace is a free body
    assert np.abs(np.cross(c, F).sum(axis=0)).max() < 1e-6 * budget
    outer = bound.bound_lp(a0, nodes, frames, X, area, M, budget, p_max, mu, "outer")
    frictionless = bound.bound_lp(a0, nodes, frames, X, area, M, budget, p_max, 0.0, "inner")
    assert outer["dcobb"] <= lp["dcobb"] <= frictionless["dcobb"] < 0  # a larger cone lowers it more
    assert lp["dcobb"] == pytest.approx(float(np.sum(a0[nodes] * F)), rel=1e-9)
    # the sagittal tolerances as linear limits: kyphosis within 0.5 deg of rest, linearised
    m0, eq0 = bound.solve(bound.case_with_load(case, "none", {}))
    _, g = bound.spine_adjoint(m0, eq0, ref, ("cobb", "kyphosis"))
    assert g["cobb"] == pytest.approx(a0, rel=1e-12, abs=1e-15)
    free_kyph = float(np.sum(g["kyphosis"][nodes] * F))
    held = bound.bound_lp(a0, nodes, frames, X, area, M, budget, p_max, mu, "inner", [(g["kyphosis"], -0.5, 0.5)])
    assert abs(free_kyph) > 0.5  # the limit binds
    assert abs(float(np.sum(g["kyphosis"][nodes] * held["F"]))) <= 0.5 + 1e-9
    assert lp["dcobb"] < held["dcobb"] < 0
    half = free_kyph / 2  # a one-sided limit (as the apical rotation's): towards rest, half way
    lim = (g["kyphosis"], -np.inf, half) if half > 0 else (g["kyphosis"], half, np.inf)
    one_sided = bound.bound_lp(a0, nodes, frames, X, area, M, budget, p_max, mu, "inner", [lim])
    k1 = float(np.sum(g["kyphosis"][nodes] * one_sided["F"]))
    assert (k1 <= half + 1e-9) if half > 0 else (k1 >= half - 1e-9)
    assert lp["dcobb"] < one_sided["dcobb"] < 0


def test_cobb_derivative_by_skin_forces_matches_differences_of_full_solves(setup, tmp_path):
    """``a . F`` (the adjoint at rest) against central differences of the full solve under
    the field ``+-h F`` (force_file, its scale), for the optimal field of the programme."""
    case, m_c, nodes, ref, vals0, a0, X, area, M, frames = setup
    lp = bound.bound_lp(a0, nodes, frames, X, area, M, 250.0, 30e3, 0.0, "inner")
    path = tmp_path / "field.npz"
    np.savez(path, points=X[nodes], forces=lp["F"])
    h = 1e-3
    cobb = []
    for s in (h, -h):
        m, eq = bound.solve(bound.case_with_load(case, "force_file", {"path": str(path), "units": "m",
                                                                      "max_distance_m": 1e-6, "scale": s}))
        cobb.append(bound.cobb_adjoint(m, eq, ref)[0]["cobb"])
    fd = (cobb[0] - cobb[1]) / (2 * h)
    assert fd == pytest.approx(lp["dcobb"], rel=1e-4)
    assert fd < -1.0  # 250 N of the best field moves the Cobb angle by degrees


def test_the_bound_corrects_more_than_the_default_brace_and_is_refused_without_one(tmp_path):
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE)
    rep = bound.brace_bound(case, tmp_path, friction=0.0, iterations=1, log=lambda s: None)
    row = rep["bound"][0]
    assert row["total_normal_N"] == pytest.approx(250.0) and row["patch_pressure_kPa"] <= 30.0 + 1e-6
    assert row["loaded_cobb"] < rep["contact_brace"]["loaded_cobb"] - 3.0
    assert row["predicted"] == pytest.approx(row["bound_linear"], abs=1e-9)  # frictionless: inner = outer
    assert (tmp_path / "field_0.npz").is_file()
    with pytest.raises(et.CaseError, match="needs a contact_brace case"):
        bound.brace_bound(et.load_case("cases/scoliosis_pads.toml", overrides=COARSE), tmp_path)
