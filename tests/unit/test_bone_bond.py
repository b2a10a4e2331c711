"""The tissue's bond to the bones (exutorso.geometry.bone_samples.bond_cavity_nodes).

Physics: a rigid sphere (radius a) bonded inside an elastic spherical shell whose outer
surface (radius b) is held, translated by U. Linear elasticity gives the force
F = 16 pi mu (1 - nu) a1 / (3 - 4 nu) U, where a1 is the Kelvin (1/r) coefficient of the
displacement u = A(r) U + B(r) (U . e_r) e_r with

    A = a0 + a1 / r + a2 r^2 + a3 / r^3,   B = a1 / ((3 - 4 nu) r) + a2 (4 - 6 nu) / (2 nu - 3) r^2 - 3 a3 / r^3

(the three non-trivial solutions of Navier's equation of this form, each checked here by
finite differences) and the four conditions A(a) = 1, B(a) = 0, A(b) = B(b) = 0. For
b -> infinity this is the classical 24 pi mu a (1 - nu) / (5 - 6 nu).

The tissue meshes of the sphere keep the bone samples of the coarsest mesh while the fill
is refined. Bonded at the samples only, the inclusion's stiffness falls with every
refinement (a set of points carries no force in the limit); bonded over the cavity it
converges to the closed form.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import trimesh

from exutorso import registry
from exutorso.geometry import mesh as M
from exutorso.geometry.bone_samples import _cavity_faces
from exutorso.geometry.subject import Bone
from exutorso.mechanics.tissue import TetElements
from exutorso.model import lame

A_IN, B_OUT, E, NU = 0.03, 0.1, 30e3, 0.4


def _coefficients(a, b, nu):
    k1, k2 = 1.0 / (3 - 4 * nu), (4 - 6 * nu) / (2 * nu - 3)

    def rows(r):
        return [1.0, 1 / r, r * r, r**-3], [0.0, k1 / r, k2 * r * r, -3 / r**3]

    (Aa, Ba), (Ab, Bb) = rows(a), rows(b)
    return np.linalg.solve(np.array([Aa, Ba, Ab, Bb]), [1.0, 0.0, 0.0, 0.0]), k1, k2


def _displacement(x, a, b, nu):
    """u(x) [per unit U = e_x] of the closed form."""
    (a0, a1, a2, a3), k1, k2 = _coefficients(a, b, nu)
    r = np.linalg.norm(x, axis=-1, keepdims=True)
    A = a0 + a1 / r + a2 * r**2 + a3 / r**3
    B = k1 * a1 / r + k2 * a2 * r**2 - 3 * a3 / r**3
    return A * np.array([1.0, 0, 0]) + B * (x[..., :1] / r) * x / r


def inclusion_stiffness(a, b, nu, mu):
    """Force per unit translation of the bonded rigid sphere [N/m]."""
    (_, a1, _, _), _, _ = _coefficients(a, b, nu)
    return 16 * np.pi * mu * (1 - nu) * a1 / (3 - 4 * nu)


def test_closed_form_solves_navier_and_meets_the_conditions():
    mu, lam = lame(E, NU)
    rng = np.random.default_rng(3)
    h = 1e-4
    for x in rng.uniform(-1, 1, size=(5, 3)):
        x = x / np.linalg.norm(x) * rng.uniform(0.04, 0.09)
        # second derivatives of u by central differences
        H = np.zeros((3, 3, 3))  # H[i, j, k] = d2 u_i / dx_j dx_k
        I = np.eye(3)
        for j in range(3):
            for k in range(3):
                H[:, j, k] = (_displacement(x + h * I[j] + h * I[k], A_IN, B_OUT, NU)
                              - _displacement(x + h * I[j] - h * I[k], A_IN, B_OUT, NU)
                              - _displacement(x - h * I[j] + h * I[k], A_IN, B_OUT, NU)
                              + _displacement(x - h * I[j] - h * I[k], A_IN, B_OUT, NU)) / (4 * h * h)
        lap = np.trace(H, axis1=1, axis2=2)
        grad_div = np.einsum("iik->k", H)
        navier = mu * lap + (lam + mu) * grad_div
        assert np.abs(navier).max() < 1e-4 * mu * np.abs(lap).max()  # central-difference truncation: 2e-5
    e = rng.normal(size=(20, 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    assert np.allclose(_displacement(A_IN * e, A_IN, B_OUT, NU), [1.0, 0, 0], atol=1e-12)
    assert np.allclose(_displacement(B_OUT * e, A_IN, B_OUT, NU), 0.0, atol=1e-12)
    # far outer boundary: the classical full-space value
    mu = lame(E, NU)[0]
    assert inclusion_stiffness(A_IN, 1e4, NU, mu) == pytest.approx(24 * np.pi * mu * A_IN * (1 - NU) / (5 - 6 * NU),
                                                                   rel=1e-5)


def _translate_inclusion(tm, mu, lam):
    """Reaction [N] on the bonded nodes, translated by 1 m along x with the skin held (linear)."""
    el = TetElements(tm.nodes, tm.tets, registry.create("material", "neo_hookean"))
    K = el.stiffness(tm.nodes, mu, lam).tocsr()
    held = np.zeros(len(tm.nodes), dtype=bool)
    held[np.unique(tm.skin_faces)] = True
    att = tm.bone >= 0
    u = np.zeros((len(tm.nodes), 3))
    u[att, 0] = 1.0
    free = np.flatnonzero(~held & ~att)
    d = (3 * free[:, None] + np.arange(3)).ravel()
    u.reshape(-1)[d] = spla.spsolve(K[d][:, d].tocsc(), -(K @ u.ravel())[d])
    return (K @ u.ravel()).reshape(-1, 3)[att, 0].sum()


@pytest.fixture(scope="module")
def sphere_meshes():
    skin = trimesh.creation.icosphere(subdivisions=4, radius=B_OUT)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=A_IN)
    subject = type("OneBone", (), {"bones": [Bone("ball", "vertebra", ball, np.zeros(3))]})()
    bp, bi = M.sample_bones(subject, 0.03)  # the coarsest mesh's samples, kept for all
    return ball, [M.tetrahedralize(skin, bp, bi, target_edge=h, bone_meshes=[ball]) for h in (0.03, 0.021, 0.015)]


def test_cavity_bond_converges_to_the_bonded_inclusion_and_samples_do_not(sphere_meshes):
    ball, meshes = sphere_meshes
    mu, lam = lame(E, NU)
    k_exact = inclusion_stiffness(A_IN, B_OUT, NU, mu)
    k_samples = np.array([_translate_inclusion(m, mu, lam) for m in meshes]) / k_exact
    k_cavity = np.array([_translate_inclusion(M.bond_cavity_nodes(m, [ball]), mu, lam) for m in meshes]) / k_exact
    # measured: samples 1.126, 0.918, 0.775; cavity 1.382, 1.256, 1.079 (linear tets, stiff from above)
    assert np.all(np.diff(k_samples) < -0.1) and k_samples[-1] < 0.85
    err = np.abs(k_cavity - 1.0)
    assert np.all(np.diff(err) < 0) and err[-1] < 0.1


def test_cavity_bond_attaches_and_snaps_every_cavity_node(sphere_meshes):
    from scipy.spatial import cKDTree

    ball, meshes = sphere_meshes
    tm = meshes[-1]
    bonded = M.bond_cavity_nodes(tm, [ball])
    fixed = M.bond_cavity_nodes(tm, [ball], snap=False)   # the same bond, nothing moved
    q = bonded.quality
    assert np.array_equal(fixed.tets, bonded.tets) and np.array_equal(fixed.bone, bonded.bone)
    # the rigid tets (four nodes on one bone) are left out, nothing else
    b4 = bonded.bone[bonded.tets]
    assert not ((b4[:, 0] >= 0) & (b4 == b4[:, :1]).all(axis=1)).any()
    assert len(bonded.tets) == len(tm.tets) - q["bond_rigid_tets"] and q["bond_rigid_tets"] > 0
    assert len(bonded.skin_faces) == len(tm.skin_faces)
    # old -> new node numbers: the unmoved mesh's nodes are old nodes
    d, old = cKDTree(tm.nodes).query(fixed.nodes)
    assert np.all(d == 0)
    assert np.array_equal(tm.bone[old][tm.bone[old] >= 0], bonded.bone[tm.bone[old] >= 0])  # samples keep their bone
    assert np.allclose(bonded.nodes[np.unique(bonded.skin_faces)], tm.nodes[old[np.unique(bonded.skin_faces)]],
                       atol=0)
    was_free = (tm.bone[old] < 0) & (bonded.bone >= 0)
    assert 10 < was_free.sum() <= q["bond_nodes"]
    assert np.array_equal(bonded.nodes[~was_free], tm.nodes[old[~was_free]])     # only they moved
    ok = bonded.sample_node >= 0
    assert np.array_equal(old[bonded.sample_node[ok]], tm.sample_node[ok])
    # every corner of a cavity face is on a bone now
    cav = _cavity_faces(bonded.tets, bonded.skin_faces, len(bonded.nodes))
    assert np.all(bonded.bone[cav] >= 0) and q["bond_cavity_area_bonded"] == 1.0
    # moved onto the bone surface (all the way, except bond_unsnapped of them), never inverting a tet
    _, dist, _ = trimesh.proximity.closest_point(ball, bonded.nodes[was_free])
    assert np.sum(dist < 1e-9) >= was_free.sum() - q["bond_unsnapped"]
    assert q["bond_unsnapped"] < 0.25 * q["bond_nodes"]
    assert q["n_inverted"] == 0 and q["min_radius_ratio"] >= tm.quality["min_radius_ratio"]  # never worse
    assert 0 < q["bond_max_distance_m"] < 0.03


def test_bond_refuses_quadratic_meshes_and_too_few_bones(sphere_meshes):
    ball, meshes = sphere_meshes
    with pytest.raises(ValueError, match="linear"):
        M.bond_cavity_nodes(M.quadratic_mesh(meshes[0]), [ball])
    with pytest.raises(ValueError, match="bone meshes"):
        M.bond_cavity_nodes(meshes[0], [])


def test_bone_bond_is_a_checked_case_option():
    from exutorso.case import CaseError, load_case

    assert load_case("cases/scoliosis.toml").data["tissue"]["bone_bond"] == "cavity"
    with pytest.raises(CaseError, match="tissue.bone_bond = 'glue'; valid: 'cavity'"):
        load_case("cases/scoliosis.toml", ["tissue.bone_bond=glue"])
    with pytest.raises(CaseError, match="'samples' .* is removed: .* Use 'cavity'"):
        load_case("cases/scoliosis.toml", ["tissue.bone_bond=samples"])
