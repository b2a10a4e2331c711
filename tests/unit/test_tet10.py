"""Tests of the quadratic tetrahedra :class:`exutorso.mechanics.tissue.Tet10Elements`: shape
functions, energy / force / stiffness by finite differences and a Taylor test, the patch
test (a homogeneous deformation is reproduced exactly), and that a tet10 block is stiffer
than its tet4 parent mesh in bending and converges to the same answer (a coarse cantilever)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from exutorso.mechanics.tissue import TET10_QUAD_POINTS, Tet10Elements, TetElements, tet10_connectivity, tet10_shape
from exutorso_plugins.materials.neo_hookean import NeoHookean
from exutorso_plugins.materials.stvk import StVenantKirchhoff
from tests.unit.test_tissue import LAM, MU, cube_mesh

MATERIALS = [NeoHookean, StVenantKirchhoff]


def tet10_mesh(m=2, jitter=0.15, seed=0):
    X4, t4 = cube_mesh(m, jitter, seed)
    t10, edges = tet10_connectivity(t4, len(X4))
    X = np.concatenate([X4, 0.5 * (X4[edges[:, 0]] + X4[edges[:, 1]])])
    return X, t10, X4, t4


def curved_tet10_mesh(m=2, jitter=0.15, seed=0, bend=0.06):
    """:func:`tet10_mesh` with its interior mid-edge nodes moved off the edges by up to
    ``bend`` x the edge length (curved, isoparametric elements; the cube's faces stay
    flat, so the mesh's volume is still the cube's)."""
    X, t10, X4, t4 = tet10_mesh(m, jitter, seed)
    rng = np.random.default_rng(seed + 1)
    n4 = len(X4)
    _, edges = tet10_connectivity(t4, n4)
    length = np.linalg.norm(X4[edges[:, 1]] - X4[edges[:, 0]], axis=1)
    L = X4.max()
    inner = np.all((X[n4:] > 1e-9) & (X[n4:] < L - 1e-9), axis=1)
    X = X.copy()
    X[n4:][inner] += bend * length[inner, None] * rng.uniform(-1, 1, (int(inner.sum()), 3))
    return X, t10, X4, t4


def deformed(X, rng, scale=0.03):
    """A smooth nonlinear deformation plus noise (keeps every element positive)."""
    x = X.copy()
    x[:, 0] += 0.2 * X[:, 0] * X[:, 1] + 0.1 * X[:, 2] ** 2
    x[:, 1] += 0.05 * X[:, 2] - 0.1 * X[:, 0] ** 2
    x += scale * 0.01 * rng.standard_normal(X.shape)
    return x


def test_shape_functions_partition_of_unity_and_nodal_values():
    L = np.vstack([np.eye(4), 0.5 * (np.eye(4)[[0, 1, 0, 0, 1, 2]] + np.eye(4)[[1, 2, 2, 3, 3, 3]]), TET10_QUAD_POINTS])
    N, dN = tet10_shape(L)
    assert np.allclose(N.sum(1), 1.0, atol=1e-14)
    assert np.allclose(N[:10], np.eye(10), atol=1e-14)           # Kronecker property at the 10 nodes
    # d/dL of sum N along any tangent direction of the simplex (sum dL = 0) vanishes
    assert np.allclose((dN.sum(1) @ np.array([1, -1, 0, 0.0])), 0.0, atol=1e-13)


def test_connectivity_shares_edges():
    X, t10, X4, t4 = tet10_mesh(2)
    n_edges = len(X) - len(X4)
    # Euler for a tet mesh of a ball: V - E + F - T = 1
    faces = np.unique(np.sort(t4[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), 1), axis=0)
    assert len(X4) - n_edges + len(faces) - len(t4) == 1
    assert t10.shape == (len(t4), 10) and np.all(t10[:, 4:] >= len(X4))


@pytest.mark.parametrize("mat", MATERIALS)
def test_patch_test_homogeneous_deformation_exact(mat):
    """x = A X + b: every quadrature point has F = A, interior nodal forces vanish, the
    energy is V Psi(A), and the boundary forces equal the traction of P(A)."""
    X, t10, _, _ = tet10_mesh(3, jitter=0.2)
    el = Tet10Elements(X, t10, mat())
    assert el.volume == pytest.approx(0.1**3, rel=1e-13)
    assert np.allclose(el.scaled_jacobian, 1.0, atol=1e-12)
    A = np.array([[1.05, 0.08, -0.02], [0.03, 0.97, 0.05], [-0.04, 0.02, 1.02]])
    x = X @ A.T + np.array([0.01, -0.02, 0.03])
    F = el.deformation_gradient(x)
    assert np.allclose(F, A, atol=1e-13)
    material = mat()
    assert el.energy(x, MU, LAM) == pytest.approx(el.volume * float(material.energy_density(A, MU, LAM)), rel=1e-12)
    f = el.forces(x, MU, LAM)
    L = 0.1
    interior = np.all((X > 1e-9) & (X < L - 1e-9), axis=1)
    scale = np.abs(material.stress(A, MU, LAM)).max() * L**2
    assert np.abs(f[interior]).max() <= 1e-11 * scale
    # the resultant on the face x = L is the traction P(A) N integrated: P[:, 0] * L^2
    face = np.abs(X[:, 0] - L) < 1e-12
    assert np.allclose(f[face].sum(0), material.stress(A, MU, LAM)[:, 0] * L**2, rtol=1e-10, atol=1e-12 * scale)
    assert np.allclose(f.sum(0), 0.0, atol=1e-11 * scale)


@pytest.mark.parametrize("curved", [False, True])
@pytest.mark.parametrize("mat", MATERIALS)
def test_energy_force_stiffness_finite_differences(mat, rng, curved):
    X, t10, _, _ = (curved_tet10_mesh if curved else tet10_mesh)(2)
    el = Tet10Elements(X, t10, mat())
    x = deformed(X, rng)
    f = el.forces(x, MU, LAM)
    K = el.stiffness(x, MU, LAM)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    h = 1e-7
    for k in rng.choice(x.size, 12, replace=False):
        e = np.zeros(x.size)
        e[k] = h
        e = e.reshape(x.shape)
        dE = (el.energy(x + e, MU, LAM) - el.energy(x - e, MU, LAM)) / (2 * h)
        assert dE == pytest.approx(f.ravel()[k], rel=1e-6, abs=1e-9 * np.abs(f).max())
        df = (el.forces(x + e, MU, LAM) - el.forces(x - e, MU, LAM)).ravel() / (2 * h)
        col = K[:, k].toarray().ravel()
        assert np.abs(df - col).max() <= 1e-6 * np.abs(col).max()


@pytest.mark.parametrize("mat", MATERIALS)
def test_taylor_remainders(mat, rng):
    """E(x + s d) - E - s f.d - s^2/2 d.K.d = O(s^3), f(x + s d) - f - s K d = O(s^2)."""
    X, t10, _, _ = tet10_mesh(2)
    el = Tet10Elements(X, t10, mat())
    x = deformed(X, rng)
    d = 1e-3 * rng.standard_normal(x.shape)
    E0, f0, K0 = el.energy(x, MU, LAM), el.forces(x, MU, LAM).ravel(), el.stiffness(x, MU, LAM)
    s = np.array([1.0, 0.5, 0.25, 0.125])
    r1 = [abs(el.energy(x + si * d, MU, LAM) - E0 - si * f0 @ d.ravel() - 0.5 * si**2 * d.ravel() @ (K0 @ d.ravel()))
          for si in s]
    r2 = [np.linalg.norm(el.forces(x + si * d, MU, LAM).ravel() - f0 - si * (K0 @ d.ravel())) for si in s]
    assert np.all(np.diff(np.log2(r1)) < -2.8)          # slope 3
    assert np.all(np.diff(np.log2(r2)) < -1.9)          # slope 2


def test_parameter_derivatives(rng):
    X, t10, _, _ = tet10_mesh(2)
    el = Tet10Elements(X, t10, NeoHookean())
    x = deformed(X, rng)
    fm, fl = el.forces_dparams(x, MU, LAM)
    h = 1e-3 * MU
    assert np.allclose(fm, (el.forces(x, MU + h, LAM) - el.forces(x, MU - h, LAM)) / (2 * h), rtol=1e-7, atol=1e-12)
    assert np.allclose(fl, (el.forces(x, MU, LAM + h) - el.forces(x, MU, LAM - h)) / (2 * h), rtol=1e-7, atol=1e-12)


def test_linear_stiffness_has_six_rigid_modes_and_contains_tet4():
    """At rest the stiffness has exactly the 6 rigid-body modes in its kernel, and a
    displacement linear in X (which both elements represent exactly) costs the same energy."""
    X, t10, X4, t4 = tet10_mesh(2)
    el = Tet10Elements(X, t10, NeoHookean())
    K = el.stiffness(X, MU, LAM).toarray()
    w = np.linalg.eigvalsh(K)
    assert np.sum(np.abs(w) < 1e-8 * w.max()) == 6
    lin = TetElements(X4, t4, NeoHookean())
    G = np.array([[0.01, 0.02, 0.0], [0.0, -0.01, 0.03], [0.02, 0.0, 0.01]])
    u10, u4 = (X @ G.T).ravel(), (X4 @ G.T).ravel()
    K4 = lin.stiffness(X4, MU, LAM)
    assert u10 @ K @ u10 == pytest.approx(u4 @ (K4 @ u4), rel=1e-12)


def test_cantilever_quadratic_converges_faster_than_linear():
    """A block 1 x 0.25 x 0.25 clamped at x = 0 under a shear load at x = 1 (small load,
    linear regime): the tet10 tip deflection on a 8x2x2 grid is within 3 % of the tet10
    answer on the 16x4x4 grid, the tet4 one on the 8x2x2 grid is far (shear locking)."""
    def block(nx, ny, nz):
        gx, gy, gz = np.linspace(0, 1, nx + 1), np.linspace(0, 0.25, ny + 1), np.linspace(0, 0.25, nz + 1)
        X = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), -1).reshape(-1, 3)
        idx = np.arange(len(X)).reshape(nx + 1, ny + 1, nz + 1)
        c = np.stack([idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
                      idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:]], -1).reshape(-1, 8)
        from tests.unit.test_tissue import KUHN
        return X, c[:, KUHN].reshape(-1, 4)

    def tip(X, tets, quadratic):
        if quadratic:
            t10, edges = tet10_connectivity(tets, len(X))
            X = np.concatenate([X, 0.5 * (X[edges[:, 0]] + X[edges[:, 1]])])
            el = Tet10Elements(X, t10, NeoHookean())
        else:
            el = TetElements(X, tets, NeoHookean())
        K = el.stiffness(X, MU, LAM).tocsr()
        fixed = np.flatnonzero(X[:, 0] < 1e-12)
        end = np.flatnonzero(X[:, 0] > 1 - 1e-12)
        fext = np.zeros(X.shape)
        # a total shear force of 1 N spread equally over the end-face nodes of either mesh; the
        # bending deflection is set by the resultant (the mean over the face is compared)
        fext[end, 1] = 1.0 / len(end)
        free = np.setdiff1d(np.arange(X.size), (3 * fixed[:, None] + np.arange(3)).ravel())
        u = np.zeros(X.size)
        u[free] = spla.spsolve(K[free][:, free].tocsc(), fext.ravel()[free])
        return u.reshape(X.shape)[end, 1].mean()

    X, t = block(8, 2, 2)
    Xf, tf = block(16, 4, 4)
    ref = tip(Xf, tf, True)
    q = tip(X, t, True)
    lin = tip(X, t, False)
    assert abs(q / ref - 1) < 0.03
    assert lin / ref < 0.8      # the linear tet is far too stiff in bending on this grid


def test_closed_form_stiffness_equals_tangent_contraction(rng):
    """Neo-Hookean's closed-form element stiffness, summed over the quadrature points by the
    material or called per point, and the generic contraction of its ``tangent`` give the
    same tet10 element matrices."""
    X, t10, _, _ = tet10_mesh(2)
    nh = NeoHookean()
    assert nh.element_stiffness_quadrature

    class TangentOnly:                      # the same material without the closed form
        name, version, options = "nh_tangent_only", "0", {}
        energy_density, stress, tangent, stress_dparams = nh.energy_density, nh.stress, nh.tangent, nh.stress_dparams

    class PerPoint(TangentOnly):            # the closed form, one quadrature point at a time
        name = "nh_per_point"

        def element_stiffness(self, F, grad_N, volumes, mu, lam):
            assert F.ndim == 3
            return nh.element_stiffness(F, grad_N, volumes, mu, lam)

    x = deformed(X, rng)
    a = Tet10Elements(X, t10, nh).element_stiffness(x, MU, LAM)
    b = Tet10Elements(X, t10, TangentOnly()).element_stiffness(x, MU, LAM)
    c = Tet10Elements(X, t10, PerPoint()).element_stiffness(x, MU, LAM)
    assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()
    assert np.abs(c - b).max() <= 1e-12 * np.abs(b).max()
    with pytest.raises(ValueError, match="quadrature axis"):
        nh.element_stiffness(np.tile(np.eye(3), (2, 4, 1, 1)), np.ones((2, 4, 10, 3)), np.ones((2, 3)), MU, LAM)


def test_curved_patch_test_error_is_the_quadratures():
    """Curved (isoparametric) elements: a homogeneous deformation still gives F = A at every
    Gauss point, but the 4-point rule (degree 2) integrates det J (cubic for a curved
    element) and the nodal force integrand inexactly, so the volume and the interior
    forces are off by the quadrature error: the volume as the cube of the bend, the forces
    as its square (measured: 1.4e-4 of the stress x area at 6 % of the edge, 9e-6 at
    1.5 %). A wrong
    Jacobian or gradient would leave an O(bend) or O(1) error."""
    A = np.array([[1.05, 0.08, -0.02], [0.03, 0.97, 0.05], [-0.04, 0.02, 1.02]])
    mat = NeoHookean()
    scale = np.abs(mat.stress(A, MU, LAM)).max() * 0.1**2
    vol, res = [], []
    for bend in (0.04, 0.02, 0.01):
        X, t10, _, _ = curved_tet10_mesh(3, jitter=0.2, bend=bend)
        el = Tet10Elements(X, t10, mat)
        x = X @ A.T + np.array([0.01, -0.02, 0.03])
        assert np.allclose(el.deformation_gradient(x), A, atol=1e-13)
        interior = np.all((X > 1e-9) & (X < 0.1 - 1e-9), axis=1)
        f = el.forces(x, MU, LAM)
        assert np.allclose(f.sum(0), 0.0, atol=1e-11 * scale)              # the element forces balance
        vol.append(abs(el.volume / 0.1**3 - 1.0))
        res.append(np.abs(f[interior]).max() / scale)
    r_vol = np.array(vol[:-1]) / np.array(vol[1:])
    r_res = np.array(res[:-1]) / np.array(res[1:])
    assert np.all((r_vol > 7.0) & (r_vol < 9.0)), r_vol      # the cubic part of det J only: O(bend^3)
    assert np.all((r_res > 3.5) & (r_res < 4.5)), r_res      # O(bend^2): 4 per halving
    assert res[-1] < 1e-5


def test_curved_element_gradients_and_refusal():
    """A curved element's shape-function gradients reproduce the gradient of a linear field
    exactly at every Gauss point (isoparametric completeness); an element whose mid-edge
    node is pushed past the opposite corner is refused with its index."""
    X, t10, _, _ = curved_tet10_mesh(2)
    el = Tet10Elements(X, t10, NeoHookean())
    a = np.array([0.3, -1.2, 0.7])
    g = np.einsum("mqaJ,ma->mqJ", el.grad_N, (X @ a)[t10])                   # gradient of a linear field
    assert np.allclose(g, a, atol=1e-12)
    assert np.all(el.quad_volumes > 0)
    bad = X.copy()
    e = 3
    c = X[t10[e, :4]]
    bad[t10[e, 4]] = c[3] + 1.5 * (c[3] - 0.5 * (c[0] + c[1]))               # mid-node of edge 0-1 beyond corner 3
    with pytest.raises(ValueError, match=r"tet \d+ .*non-positive Jacobian"):
        Tet10Elements(bad, t10, NeoHookean())
