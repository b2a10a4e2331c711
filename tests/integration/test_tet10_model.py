"""The quadratic tissue element in the torso model (``tissue.element = "tet10"``): the
quadratic mesh (mid-edge nodes, bone attachment, skin areas), the fixed-pattern free
tangent against the assembly's Hessian, and the Exudyn equilibrium checked by the
independent reference backend (its residual and Newton correction at that equilibrium)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import trimesh

import exutorso as et
from exutorso.mechanics.assembly import FreeTangent, RxyzAssembly
from exutorso.geometry.mesh import skin_nodes_and_normals
from exutorso.mechanics.tissue import TET10_EDGES, Tet10Elements
from exutorso_plugins.engines.reference import ReferenceSystem

CASE = Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml"
COARSE = ["tissue.n_tets=2000", "sensitivity.enabled=false", "tissue.element=tet10"]


@pytest.fixture(scope="module")
def model():
    return et.build(et.load_case(CASE, overrides=COARSE))


@pytest.fixture(scope="module")
def straight_model():
    return et.build(et.load_case(CASE, overrides=COARSE + ["tissue.curved=false"]))


def _check_attachment_and_skin(model):
    tis = model.tissue
    m = tis.mesh
    assert isinstance(tis.elements, Tet10Elements) and m.tets.shape[1] == 10
    corners = m.tets[:, :4]
    n_corner = corners.max() + 1
    mids = m.tets[:, 4:]
    assert mids.min() >= n_corner and len(m.nodes) == mids.max() + 1
    a, b = corners[:, TET10_EDGES[:, 0]], corners[:, TET10_EDGES[:, 1]]
    # a mid-edge node moves with a bone exactly when both ends are on that bone
    expect = np.where((m.bone[a] == m.bone[b]) & (m.bone[a] >= 0), m.bone[a], -1)
    np.testing.assert_array_equal(m.bone[mids], expect)
    assert np.any(expect >= 0) and np.any((m.bone[a] >= 0) & (m.bone[b] >= 0) & (m.bone[a] != m.bone[b]))
    att = np.zeros(len(m.nodes), bool)
    att[tis.attached] = True
    np.testing.assert_array_equal(att, m.bone >= 0)
    np.testing.assert_allclose(tis.attached_local, m.nodes[tis.attached] - model.com[tis.attached_bone], atol=1e-15)
    # skin: 6-node faces lumped as their 4 linear sub-triangles, a third of each to its nodes
    f = m.skin_faces
    assert f.shape[1] == 6
    ids, normals, areas = skin_nodes_and_normals(m)
    x = m.nodes
    lumped = np.zeros(len(x))
    for tri in ([0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]):
        at = 0.5 * np.linalg.norm(np.cross(x[f[:, tri[1]]] - x[f[:, tri[0]]], x[f[:, tri[2]]] - x[f[:, tri[0]]]), axis=1)
        for k in tri:
            np.add.at(lumped, f[:, k], at / 3.0)
    np.testing.assert_allclose(areas, lumped[ids], rtol=1e-12)
    assert np.all(areas > 0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    # the pads load corner and mid-edge skin nodes
    nf = np.linalg.norm(model.loads.node_force, axis=1)
    assert nf[:n_corner].max() > 0 and nf[n_corner:].max() > 0
    return m, a, b, ids, areas


def test_straight_quadratic_mesh_nodes_attachment_and_skin(straight_model):
    m, a, b, ids, areas = _check_attachment_and_skin(straight_model)
    np.testing.assert_allclose(m.nodes[m.tets[:, 4:]], 0.5 * (m.nodes[a] + m.nodes[b]), rtol=0, atol=1e-15)
    assert m.quality["curved"] is False and m.quality["curved_moved"] == 0
    # straight-sided faces: 1/12 of each face to each corner, 1/4 to each mid-edge node
    f, x = m.skin_faces, m.nodes
    a_face = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    lumped = np.zeros(len(x))
    for k, wk in enumerate([1, 1, 1, 3, 3, 3]):
        np.add.at(lumped, f[:, k], wk / 12.0 * a_face)
    np.testing.assert_allclose(areas, lumped[ids], rtol=1e-12)
    np.testing.assert_allclose(straight_model.tissue.elements.scaled_jacobian, 1.0, atol=1e-9)


def test_curved_quadratic_mesh_puts_the_skin_nodes_on_the_skin(model, straight_model):
    """The default tet10 mesh is isoparametric: its mid-edge skin nodes lie on the skin
    (within the closest-point tolerance) where the Jacobian floor let them move all the
    way; interior mid-edge nodes stay at the midpoints; the corner mesh is the same."""
    m, a, b, ids, areas = _check_attachment_and_skin(model)
    s = straight_model.tissue.mesh
    n_corner = m.tets[:, :4].max() + 1
    np.testing.assert_array_equal(m.tets, s.tets)
    np.testing.assert_array_equal(m.nodes[:n_corner], s.nodes[:n_corner])
    q = m.quality
    assert q["curved"] is True and q["curved_moved"] > 0 and q["curved_unsnapped"] < 0.25 * q["curved_moved"]
    assert q["curved_min_scaled_jacobian"] >= 0.5
    skin_mid = np.unique(m.skin_faces[:, 3:])
    _, dist_s, _ = trimesh.proximity.closest_point(model.tissue.skin, s.nodes[skin_mid])
    _, dist_c, _ = trimesh.proximity.closest_point(model.tissue.skin, m.nodes[skin_mid])
    assert dist_s.max() > 5e-3                                       # the chords sag by mm at this size
    assert np.sum(dist_c < 1e-9) >= q["curved_moved"] - q["curved_unsnapped"]
    assert np.all(dist_c <= dist_s + 1e-12)                          # part-way nodes are nearer the skin
    # only mid-edge skin nodes moved
    moved = np.flatnonzero(np.linalg.norm(m.nodes - s.nodes, axis=1) > 0)
    assert len(moved) == q["curved_moved"] and np.all(np.isin(moved, skin_mid))
    # the curved elements' volume is the straight one's plus the sagitta's
    el = model.tissue.elements
    assert el.scaled_jacobian.min() >= 0.5 and np.any(el.scaled_jacobian < 0.999)
    assert el.volume > straight_model.tissue.elements.volume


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
    from exutorso.solvers import diagnosis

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
