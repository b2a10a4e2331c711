"""Tests of the Tet4 total-Lagrangian element set :class:`exutorso.mechanics.tissue.TetElements`."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import Delaunay

from exutorso.mechanics.tissue import InvertedElementError, TetElements
from exutorso_plugins.materials.neo_hookean import NeoHookean
from exutorso_plugins.materials.stvk import StVenantKirchhoff

MATERIALS = [NeoHookean, StVenantKirchhoff]
MU = 30e3 / (2 * 1.4)  # docs/theory.md, "Soft tissue": E = 30 kPa, nu = 0.4 [Pa]
LAM = 30e3 * 0.4 / (1.4 * 0.2)
L = 0.1  # cube edge [m]

# Kuhn (Freudenthal) split of a hexahedron with corners numbered
# 0:(0,0,0) 1:(1,0,0) 2:(1,1,0) 3:(0,1,0) 4:(0,0,1) 5:(1,0,1) 6:(1,1,1) 7:(0,1,1)
KUHN = [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]]


def cube_mesh(m: int = 3, jitter: float = 0.15, seed: int = 0):
    """``m^3`` cells of a cube of edge ``L``, 6 tets each; interior nodes jittered by
    ``jitter`` cell sizes (the boundary stays flat, so the volume is exactly ``L^3``)."""
    g = np.linspace(0.0, L, m + 1)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    interior = np.all((X > 1e-12) & (X < L - 1e-12), axis=1)
    rng = np.random.default_rng(seed)
    X[interior] += jitter * (L / m) * rng.uniform(-1, 1, size=(interior.sum(), 3))
    idx = np.arange((m + 1) ** 3).reshape(m + 1, m + 1, m + 1)
    corners = np.stack(
        [
            idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
            idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:],
        ],
        -1,
    ).reshape(-1, 8)
    return X, corners[:, KUHN].reshape(-1, 4)


def delaunay_mesh(m: int = 3, seed: int = 1):
    """Delaunay tetrahedralisation of a randomly jittered ``(m+1)^3`` grid of points in a
    box of edge ``L`` (jittered so that no four points are co-spherical; a grid avoids
    the slivers of a Delaunay of uniform random points)."""
    g = np.linspace(0.0, L, m + 1)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    X += 0.2 * (L / m) * np.random.default_rng(seed).uniform(-1, 1, size=X.shape)
    tets = Delaunay(X).simplices
    # drop the flat slivers Qhull leaves on the hull: volume / (longest edge)^3 >= 0.02
    # (a regular tet has 0.118); the tests need a valid mesh, not a convex one
    vol = np.abs(np.linalg.det(X[tets[:, 1:]] - X[tets[:, :1]])) / 6.0
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    lmax = np.max([np.linalg.norm(X[tets[:, i]] - X[tets[:, j]], axis=1) for i, j in pairs], axis=0)
    return X, tets[vol / lmax**3 >= 0.02]


MESHES = {"cube": cube_mesh, "delaunay": delaunay_mesh}


def deformed(X: np.ndarray, seed: int = 2, amp: float = 0.08) -> np.ndarray:
    """A smooth, inhomogeneous, finite deformation of ``X`` plus a small random part."""
    rng = np.random.default_rng(seed)
    k = 2 * np.pi / L
    u = amp * L * np.stack(
        [np.sin(k * X[:, 1]), np.cos(k * X[:, 2]) * X[:, 0] / L, np.sin(k * X[:, 0] + 1.0)], axis=1
    )
    x = X @ np.diag([1.1, 0.9, 1.05]).T + u + 0.003 * L * rng.standard_normal(X.shape)
    return x


def rotation(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.fixture(params=[(m, k) for m in MATERIALS for k in MESHES], ids=lambda p: f"{p[0].name}-{p[1]}")
def case(request):
    cls, mesh = request.param
    X, tets = MESHES[mesh]()
    te = TetElements(X, tets, cls())
    x = deformed(te.X)
    J = np.linalg.det(te.deformation_gradient(x))
    assert J.min() > 0.2, "test deformation must keep every element valid"
    return te, x


# ------------------------------------------------------------------ derivatives
def test_forces_are_gradient_of_energy(case):
    te, x = case
    f = te.forces(x, MU, LAM)
    h = 1e-6 * L
    f_fd = np.empty_like(x)
    for a in range(te.n_nodes):
        for i in range(3):
            xp, xm = x.copy(), x.copy()
            xp[a, i] += h
            xm[a, i] -= h
            f_fd[a, i] = (te.energy(xp, MU, LAM) - te.energy(xm, MU, LAM)) / (2 * h)
    np.testing.assert_allclose(f_fd, f, rtol=0, atol=1e-7 * np.abs(f).max())


def test_energy_taylor_remainder(case):
    te, x = case
    rng = np.random.default_rng(3)
    d = rng.standard_normal(x.shape) * (1e-2 * L)
    E0 = te.energy(x, MU, LAM)
    dE = np.sum(te.forces(x, MU, LAM) * d)
    hs = 0.5 ** np.arange(6)
    r = np.array([abs(te.energy(x + h * d, MU, LAM) - E0 - h * dE) for h in hs])
    np.testing.assert_allclose(np.log2(r[:-1] / r[1:]), 2.0, atol=0.1)


def test_stiffness_is_derivative_of_forces_and_symmetric(case):
    te, x = case
    K = te.stiffness(x, MU, LAM)
    n = 3 * te.n_nodes
    assert K.shape == (n, n)
    Kd = K.toarray()
    h = 1e-6 * L
    K_fd = np.empty((n, n))
    for c in range(n):
        xp, xm = x.copy(), x.copy()
        xp.reshape(-1)[c] += h
        xm.reshape(-1)[c] -= h
        K_fd[:, c] = (te.forces(xp, MU, LAM) - te.forces(xm, MU, LAM)).reshape(-1) / (2 * h)
    np.testing.assert_allclose(K_fd, Kd, rtol=0, atol=1e-6 * np.abs(Kd).max())
    assert np.array_equal(Kd, Kd.T)  # exactly symmetric by construction (documented)


def test_stiffness_scatter_matches_dense_assembly(case):
    """The cached CSR pattern + scatter map give the same matrix as a naive dense add."""
    te, x = case
    Ke = te.element_stiffness(x, MU, LAM)
    dense = np.zeros((3 * te.n_nodes, 3 * te.n_nodes))
    np.add.at(dense, (te.dofs[:, :, None], te.dofs[:, None, :]), Ke)
    K = te.stiffness(x, MU, LAM)
    K.check_format(full_check=True)
    # the flag set by stiffness() is true: scipy recomputes it for a fresh matrix
    assert sp.csr_matrix((K.data, K.indices, K.indptr), shape=K.shape).has_sorted_indices
    np.testing.assert_allclose(K.toarray(), dense, rtol=0, atol=1e-13 * np.abs(dense).max())
    # pattern = node pairs sharing a tet, in 3x3 blocks, nothing else
    pairs = {(int(a), int(b)) for t in te.tets for a in t for b in t}
    assert K.nnz == 9 * len(pairs)


def test_forces_dparams_by_finite_differences(case):
    te, x = case
    dmu, dlam = te.forces_dparams(x, MU, LAM)
    h_mu, h_lam = 1e-3 * MU, 1e-3 * LAM
    fd_mu = (te.forces(x, MU + h_mu, LAM) - te.forces(x, MU - h_mu, LAM)) / (2 * h_mu)
    fd_lam = (te.forces(x, MU, LAM + h_lam) - te.forces(x, MU, LAM - h_lam)) / (2 * h_lam)
    np.testing.assert_allclose(dmu, fd_mu, rtol=0, atol=1e-9 * np.abs(fd_mu).max())
    np.testing.assert_allclose(dlam, fd_lam, rtol=0, atol=1e-9 * np.abs(fd_lam).max())
    assert np.abs(dmu).max() > 0 and np.abs(dlam).max() > 0


# ------------------------------------------------------------------ invariances
def test_rigid_motion_is_free(case):
    te, x = case
    Q = rotation([1.0, -2.0, 0.5], 0.7)
    x_rigid = te.X @ Q.T + np.array([0.3, -0.1, 2.0])
    # force scale of this mesh at unit strain: (mu + lam) * L^2
    scale = (MU + LAM) * L**2
    assert abs(te.energy(x_rigid, MU, LAM)) < 1e-12 * (MU + LAM) * te.volume
    np.testing.assert_allclose(te.forces(x_rigid, MU, LAM), 0.0, atol=1e-12 * scale)
    np.testing.assert_allclose(te.principal_stretches(x_rigid), 1.0, rtol=0, atol=1e-12)


def test_internal_forces_balance(case):
    """Translation invariance: sum f = 0; rotation invariance: sum x x f = 0."""
    te, x = case
    f = te.forces(x, MU, LAM)
    scale = np.abs(f).max()
    assert scale > 1e-3 * (MU + LAM) * L**2 * 0.01  # the deformation really loads the mesh
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-12 * scale * te.n_nodes)
    np.testing.assert_allclose(np.cross(x, f).sum(axis=0), 0.0, atol=1e-12 * scale * L * te.n_nodes)


# ------------------------------------------------------------------ analytic cases
@pytest.mark.parametrize("cls", MATERIALS, ids=[m.name for m in MATERIALS])
def test_homogeneous_deformation_energy(cls):
    X, tets = cube_mesh()
    te = TetElements(X, tets, cls())
    assert te.volume == pytest.approx(L**3, rel=1e-13)
    F0 = np.array([[1.2, 0.1, 0.0], [-0.05, 0.9, 0.2], [0.1, 0.0, 1.1]])
    x = te.X @ F0.T + np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(te.deformation_gradient(x), np.broadcast_to(F0, (te.n_tets, 3, 3)), atol=1e-13)
    psi = cls().energy_density(F0, MU, LAM)
    assert te.energy(x, MU, LAM) == pytest.approx(psi * L**3, rel=1e-12)
    # interior nodes of a homogeneous state are in equilibrium (patch test)
    interior = np.all((te.X > 1e-12) & (te.X < L - 1e-12), axis=1)
    f = te.forces(x, MU, LAM)
    np.testing.assert_allclose(f[interior], 0.0, atol=1e-11 * np.abs(f).max())


def test_principal_stretches_of_homogeneous_stretch():
    X, tets = cube_mesh()
    te = TetElements(X, tets, NeoHookean())
    Q = rotation([0.3, 1.0, -0.4], 1.1)
    x = te.X @ (Q @ np.diag([1.3, 0.8, 1.1])).T
    lam = te.principal_stretches(x)
    assert lam.shape == (te.n_tets, 3)
    np.testing.assert_allclose(lam, np.broadcast_to([0.8, 1.1, 1.3], lam.shape), rtol=0, atol=1e-13)


# ------------------------------------------------------------------ geometry and validation
def test_rest_volumes_and_shape_gradients():
    X, tets = delaunay_mesh()
    te = TetElements(X, tets, NeoHookean())
    v_ref = np.abs(np.linalg.det(X[tets[:, 1:]] - X[tets[:, :1]])) / 6.0
    np.testing.assert_allclose(te.rest_volumes, v_ref, rtol=1e-12)
    assert np.all(te.rest_volumes > 0)
    np.testing.assert_allclose(te.grad_N.sum(axis=1), 0.0, atol=1e-12 / L)  # partition of unity
    # F of the identity map is I
    np.testing.assert_allclose(te.deformation_gradient(te.X), np.broadcast_to(np.eye(3), (te.n_tets, 3, 3)), atol=1e-12)


def test_negatively_oriented_tets_are_flipped_and_recorded():
    X, tets = cube_mesh()
    ref = TetElements(X, tets, NeoHookean())
    # whatever the input orientation, the connectivity used is positively oriented
    assert np.all(np.linalg.det(X[ref.tets[:, 1:]] - X[ref.tets[:, :1]]) > 0)
    swapped = ref.tets.copy()
    bad = np.array([3, 17, 40])
    swapped[bad] = swapped[bad][:, [1, 0, 2, 3]]
    te = TetElements(X, swapped, NeoHookean())
    np.testing.assert_array_equal(te.flipped, bad)
    np.testing.assert_allclose(te.rest_volumes, ref.rest_volumes, rtol=1e-14)
    x = deformed(X)
    assert te.energy(x, MU, LAM) == pytest.approx(ref.energy(x, MU, LAM), rel=1e-13)
    np.testing.assert_allclose(te.forces(x, MU, LAM), ref.forces(x, MU, LAM), atol=1e-12)
    with pytest.raises(ValueError, match=r"tet 3 .*inverted.*3 inverted tet\(s\): \[3, 17, 40\]"):
        TetElements(X, swapped, NeoHookean(), orient="raise")


def test_degenerate_tet_raises_with_index():
    X, tets = cube_mesh()
    X = np.vstack([X, X[tets[5, :3]].mean(axis=0)])  # a node in the plane of a face of tet 5
    tets = tets.copy()
    tets[5, 3] = X.shape[0] - 1
    with pytest.raises(ValueError, match=r"tet 5 .*degenerate"):
        TetElements(X, tets, NeoHookean())


def test_bad_connectivity_raises():
    X, tets = cube_mesh()
    tets = tets.copy()
    tets[7, 2] = X.shape[0]
    with pytest.raises(ValueError, match=r"tet 7 has node index out of range"):
        TetElements(X, tets, NeoHookean())
    with pytest.raises(ValueError, match=r"shape \(n_tets, 4\)"):
        TetElements(X, tets[:, :3], NeoHookean())


@pytest.mark.parametrize("method", ["energy", "forces", "stiffness", "forces_dparams"])
def test_inverted_deformed_element_raises_with_index(method):
    X, tets = cube_mesh()
    te = TetElements(X, tets, NeoHookean())
    e = 11
    a, b, c, d = te.tets[e]
    x = te.X.copy()
    # push node d through the face (a, b, c) of tet e, far enough to invert it
    n = np.cross(x[b] - x[a], x[c] - x[a])
    n /= np.linalg.norm(n)
    x[d] -= 2.0 * np.dot(x[d] - x[a], n) * n
    J = np.linalg.det(te.deformation_gradient(x))
    assert J[e] < 0
    bad = np.flatnonzero(J <= 0)
    with pytest.raises(InvertedElementError, match=rf"{bad.size} of {te.n_tets} tet\(s\).*\b{e}\b") as info:
        getattr(te, method)(x, MU, LAM)
    np.testing.assert_array_equal(info.value.elements, bad)
    assert info.value.min_J == pytest.approx(J.min())
    assert isinstance(info.value, ValueError)
