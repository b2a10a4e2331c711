"""The quadratic tissue element in the torso model (``tissue.element = "tet10"``): the
quadratic mesh (mid-edge nodes, bone attachment, skin areas), the fixed-pattern free
tangent against the assembly's Hessian, and the Exudyn equilibrium checked by the
independent reference backend (its residual and Newton correction at that equilibrium)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import exutorso as et
from exutorso.mechanics.assembly import FreeTangent, RxyzAssembly
from exutorso.geometry.mesh import skin_nodes_and_normals
from exutorso.mechanics.tissue import TET10_EDGES, Tet10Elements
from plugins.engines.reference import ReferenceSystem

CASE = Path(__file__).resolve().parents[1] / "cases" / "scoliosis_pads.toml"
COARSE = ["tissue.n_tets=2000", "sensitivity.enabled=false", "tissue.element=tet10"]


@pytest.fixture(scope="module")
def model():
    return et.build(et.load_case(CASE, overrides=COARSE))


def test_quadratic_mesh_nodes_attachment_and_skin(model):
    tis = model.tissue
    m = tis.mesh
    assert isinstance(tis.elements, Tet10Elements) and m.tets.shape[1] == 10
    corners = m.tets[:, :4]
    n_corner = corners.max() + 1
    mids = m.tets[:, 4:]
    assert mids.min() >= n_corner and len(m.nodes) == mids.max() + 1
    a, b = corners[:, TET10_EDGES[:, 0]], corners[:, TET10_EDGES[:, 1]]
    np.testing.assert_allclose(m.nodes[mids], 0.5 * (m.nodes[a] + m.nodes[b]), rtol=0, atol=1e-15)
    # a mid-edge node moves with a bone exactly when both ends are on that bone
    expect = np.where((m.bone[a] == m.bone[b]) & (m.bone[a] >= 0), m.bone[a], -1)
    np.testing.assert_array_equal(m.bone[mids], expect)
    assert np.any(expect >= 0) and np.any((m.bone[a] >= 0) & (m.bone[b] >= 0) & (m.bone[a] != m.bone[b]))
    att = np.zeros(len(m.nodes), bool)
    att[tis.attached] = True
    np.testing.assert_array_equal(att, m.bone >= 0)
    np.testing.assert_allclose(tis.attached_local, m.nodes[tis.attached] - model.com[tis.attached_bone], atol=1e-15)
    # skin: 6-node faces lumped as 4 linear sub-triangles (corner 1/12, mid-edge 1/4 of each face)
    f = m.skin_faces
    assert f.shape[1] == 6
    ids, normals, areas = skin_nodes_and_normals(m)
    x = m.nodes
    total = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1).sum()
    assert areas.sum() == pytest.approx(total, rel=1e-12)
    assert np.all(areas > 0)
    a_face = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    lumped = np.zeros(len(x))
    for k, wk in enumerate([1, 1, 1, 3, 3, 3]):
        np.add.at(lumped, f[:, k], wk / 12.0 * a_face)
    np.testing.assert_allclose(areas, lumped[ids], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    # the pads load corner and mid-edge skin nodes
    nf = np.linalg.norm(model.loads.node_force, axis=1)
    assert nf[:n_corner].max() > 0 and nf[n_corner:].max() > 0


def test_free_tangent_equals_restricted_hessian_tet10(model, rng):
    asm = RxyzAssembly(model)
    ft = FreeTangent(asm)
    free = ft.free
    q = np.zeros(asm.ndof)
    q[: asm.nbd] = 2e-4 * rng.standard_normal(asm.nbd)
    X = model.tissue.mesh.nodes[model.tissue.free]
    q[asm.nbd :] = (5e-4 * np.sin(5.0 * X[:, [1, 2, 0]])).ravel()
    for t in (0.0, 1.0):
        K_ref = asm.hessian(q, t)[free][:, free].tocsr()
        K = ft(q, t)
        assert K.shape == K_ref.shape
        assert abs(K - K_ref).max() <= 1e-14 * abs(K_ref).max()
    assert abs(K - K.T).max() <= 1e-14 * abs(K).max()


def test_exudyn_equilibrium_is_the_reference_equilibrium(model):
    """At the Exudyn solution the reference backend's own residual is at solver tolerance
    and its Newton correction moves no coordinate by more than 1e-9 m (rad)."""
    eq = et.solve(model, backend="exudyn")
    assert eq.converged
    sysm = ReferenceSystem(model)
    s = sysm.state_from(eq.position, eq.rotation, eq.nodes)
    g = sysm.gradient(s, 1.0)[sysm.free]
    K = sysm.tangent_free(s, 1.0)
    step = spla.splu(K.tocsc()).solve(-g)
    assert np.abs(step).max() <= 1e-9
    disp = np.linalg.norm(eq.position - model.com, axis=1).max()
    assert disp > 1e-3          # a real deformation, not the rest state
    # and the gradient is small against the load it balances
    assert np.linalg.norm(g) <= 1e-6 * model.loads.magnitude_sum()


def test_bad_element_name_is_a_case_error():
    with pytest.raises(et.CaseError, match="tissue.element = 'tet20'.*'tet4'.*'tet10'"):
        et.load_case(CASE, overrides=["tissue.element=tet20"])


def test_failure_diagnosis_reads_quadratic_elements(model, rng):
    """The diagnosis of a failed solve (material stability, smallest det F) takes the
    element's worst quadrature point of a 10-node tet."""
    from exutorso.solve import diagnosis

    el = model.tissue.elements
    x = el.X + 2e-4 * rng.standard_normal(el.X.shape)
    F = el.deformation_gradient(x)                                   # (m, 4, 3, 3)
    st = diagnosis.element_stability(model, x, k=3)
    w = diagnosis.ellipticity(model.tissue.material, F.reshape(-1, 3, 3), model.mu, model.lam).reshape(-1, 4)
    w0 = diagnosis.ellipticity(model.tissue.material, np.eye(3)[None], model.mu, model.lam)[0]
    e = int(np.argmin(w.min(axis=1)))
    assert st["elements"][0]["element"] == e
    assert st["ratio"] == pytest.approx(w[e].min() / w0, rel=1e-12)
    lam = np.linalg.svd(F[e, np.argmin(w[e])], compute_uv=False)
    assert st["elements"][0]["min_stretch"] == pytest.approx(lam.min(), rel=1e-12)
    worst = diagnosis.worst_elements(model, x, k=2)
    J = np.linalg.det(F).min(axis=1)
    assert [d["element"] for d in worst] == list(np.argsort(J)[:2])
    assert worst[0]["J"] == pytest.approx(J.min(), rel=1e-12)
