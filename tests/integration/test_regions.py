"""Heterogeneous tissue: material regions by anatomy, their forces and tangents, and the
region Lame ratios as sensitivity parameters (against FD of the full solve)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

import exutorso as et
from exutorso.case import CaseError
from exutorso.mechanics.regions import Region, RegionalTetElements
from exutorso.mechanics.tissue import TetElements
from exutorso_plugins.materials.neo_hookean import NeoHookean
from exutorso_plugins.materials.stvk import StVenantKirchhoff

CASES = Path(__file__).resolve().parents[2] / "cases"
MU, LAM = 10.7e3, 42.9e3


class _NoClosedForm(NeoHookean):
    """Neo-Hookean without its closed-form element stiffness (the generic tangent path)."""

    element_stiffness = None


@pytest.fixture(scope="module")
def cube():
    rng = np.random.default_rng(3)
    X = np.vstack([rng.uniform(0, 0.1, (40, 3)), np.array(np.meshgrid(*[[0, 0.1]] * 3)).reshape(3, -1).T])
    tets = Delaunay(X).simplices
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    x = X @ A.T + 2e-5 * rng.normal(size=X.shape)  # a homogeneous stretch, slightly perturbed
    assert np.all(np.linalg.det(TetElements(X, tets, NeoHookean()).deformation_gradient(x)) > 0)
    return X, tets, x


def test_one_region_per_half_equals_homogeneous(cube):
    X, tets, x = cube
    half = np.arange(len(tets)) < len(tets) // 2
    mat = NeoHookean()
    reg = RegionalTetElements(X, tets, mat, [Region("a", np.flatnonzero(half), mat), Region("b", np.flatnonzero(~half), mat)])
    hom = TetElements(X, tets, mat)
    np.testing.assert_allclose(reg.forces(x, MU, LAM), hom.forces(x, MU, LAM), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(reg.energy(x, MU, LAM), hom.energy(x, MU, LAM), rtol=1e-12)
    np.testing.assert_allclose(reg.stiffness(x, MU, LAM).toarray(), hom.stiffness(x, MU, LAM).toarray(), rtol=1e-10,
                               atol=1e-9)
    with pytest.raises(ValueError, match="partition"):
        RegionalTetElements(X, tets, mat, [Region("a", np.flatnonzero(half), mat)])


@pytest.mark.parametrize("mat_b", [StVenantKirchhoff(), _NoClosedForm()])
def test_forces_tangent_and_scale_derivatives(cube, mat_b):
    X, tets, x = cube
    half = np.arange(len(tets)) < len(tets) // 2
    regions = [Region("a", np.flatnonzero(half), NeoHookean(), 2.0, 0.5), Region("b", np.flatnonzero(~half), mat_b, 0.7, 1.3)]
    el = RegionalTetElements(X, tets, NeoHookean(), regions)
    f0 = el.forces(x, MU, LAM)
    K = el.stiffness(x, MU, LAM)
    rng = np.random.default_rng(0)
    v = rng.normal(size=x.shape) * 1e-3
    h = 1e-6
    fd = (el.forces(x + h * v, MU, LAM) - el.forces(x - h * v, MU, LAM)) / (2 * h)
    np.testing.assert_allclose(K @ v.ravel(), fd.ravel(), rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    e = (el.energy(x + h * v, MU, LAM) - el.energy(x - h * v, MU, LAM)) / (2 * h)
    assert e == pytest.approx(float(np.sum(f0 * v)), rel=1e-6)
    for name, which in (("a", "mu"), ("b", "lambda")):
        r = regions[["a", "b"].index(name)]
        s = r.s_mu if which == "mu" else r.s_lam
        hs = 1e-6 * s

        def f_at(sv):
            sc = {name: (sv, r.s_lam) if which == "mu" else (r.s_mu, sv)}
            return el.with_scales(sc).forces(x, MU, LAM)

        fds = (f_at(s + hs) - f_at(s - hs)) / (2 * hs)
        np.testing.assert_allclose(el.forces_dscale(x, MU, LAM, name, which), fds, rtol=1e-6,
                                   atol=1e-8 * np.abs(fds).max())
    dm, _ = el.forces_dparams(x, MU, LAM)
    fdm = (el.forces(x, MU * (1 + 1e-6), LAM) - el.forces(x, MU * (1 - 1e-6), LAM)) / (2e-6 * MU)
    np.testing.assert_allclose(dm, fdm, rtol=1e-6, atol=1e-8 * np.abs(fdm).max())


REGIONS = ["tissue.n_tets=2000", "sensitivity.enabled=false", "load.options.total_N=100.0",
           "tissue.regions.paraspinal.near_spine_m=0.04", "tissue.regions.paraspinal.young_pa=90e3",
           'tissue.regions.abdomen.levels=["L1", "pelvis"]', "tissue.regions.abdomen.young_pa=15e3",
           "tissue.regions.abdomen.material=neo_hookean"]


@pytest.mark.parametrize("backend", ["exudyn", "reference"])
def test_region_ratios_are_fd_of_the_full_solve(backend):
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=REGIONS + [f"solve.backend={backend}"])
    model = et.build(case)
    sizes = model.tissue.elements.region_sizes()
    assert set(sizes) == {"rest", "paraspinal", "abdomen"} and all(v["n_tets"] > 0 for v in sizes.values())
    assert sizes["paraspinal"]["mu_scale"] == pytest.approx(3.0)
    assert sizes["abdomen"]["material"] == "neo_hookean"
    eq = et.solve(model)
    assert eq.converged
    sens = et.sensitivities(model, eq, params=["mu.paraspinal", "lambda.abdomen"], check_fd=True)
    assert sens["fd_check"]["passed"], sens["fd_check"]
    S = sens["S"].S
    assert np.abs(S[:, 0]).max() > 1e-5
    if backend == "exudyn":
        stiff = model.with_params({"mu.paraspinal": 2.0, "lambda.paraspinal": 2.0})
        assert stiff.tissue.elements.region_sizes()["paraspinal"]["mu_scale"] == pytest.approx(6.0)
        d0 = et.analyse(model, eq)["spine"]["max_vertebra_displacement_mm"]
        d1 = et.analyse(stiff, et.solve(stiff))["spine"]["max_vertebra_displacement_mm"]
        assert d1 < d0


@pytest.mark.parametrize("override, match", [
    ("tissue.regions.a.colour=1", "tissue.regions.a.colour"),
    ("tissue.regions.a.young_pa=-1.0", "young_pa"),
    ("tissue.regions.rest.near_spine_m=0.1", "reserved"),
    ("tissue.regions.a.near_spine_m=0.0", "selects the whole tissue"),
    ("tissue.regions.a.material=rubber", "rubber"),
    ("params.mu.nowhere=1.1", "no tissue region 'nowhere'"),
])
def test_region_errors(override, match):
    with pytest.raises(CaseError, match=match):
        et.load_case(CASES / "scoliosis_pads.toml", overrides=["tissue.regions.a.near_spine_m=0.1", override])


def test_region_that_selects_nothing():
    case = et.load_case(CASES / "bone_pads.toml", overrides=["tissue.enabled=true", "tissue.n_tets=2000",
                                                             "tissue.regions.far.near_spine_m=1e-6"])
    with pytest.raises(CaseError, match="far selects no tet"):
        et.build(case)
