"""Soft tissue inside Exudyn: a block attached to a bone and pulled, against an independent
nodal Newton solve; the coupled tangent by finite differences."""

import numpy as np
import scipy.sparse.linalg as spla

from exutorso import registry
from exutorso.analytic import chain_model
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.solvers.equilibrium import SolveSettings
from exutorso.mechanics.loads import Loads
from exutorso.model import Tissue, lame
from exutorso.mechanics.tissue import TetElements


def _block(n=4, size=0.04, origin=(0.0, 0.0, 0.0)):
    g = np.linspace(0, size, n)
    X = np.array([[x, y, z] for z in g for y in g for x in g]) + origin
    idx = np.arange(n**3).reshape(n, n, n)  # [z, y, x]
    tets = []
    for k in range(n - 1):
        for j in range(n - 1):
            for i in range(n - 1):
                c = [idx[k + a, j + b, i + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                # 6 tets around the main diagonal c0-c7
                for p in ((1, 3), (3, 2), (2, 6), (6, 4), (4, 5), (5, 1)):
                    tets.append([c[0], c[p[0]], c[p[1]], c[7]])
    return X, np.array(tets)


def _model(material="neo_hookean", pull=5.0):
    X, tets = _block()
    mat = registry.create("material", material)
    el = TetElements(X, tets, mat)
    bottom = np.flatnonzero(np.isclose(X[:, 2], 0.0))
    top = np.flatnonzero(np.isclose(X[:, 2], X[:, 2].max()))
    coms = np.array([[0.02, 0.02, -0.01], [0.02, 0.02, -0.05]])
    m = chain_model(coms, [[0.02, 0.02, -0.03]], [np.eye(3)], [[1e5, 1e5, 1e5, 100, 100, 100]],
                    registry.create("joint_law", "linear_axis_angle"))
    mu, lam = lame(30e3, 0.4)
    free = np.setdiff1d(np.arange(len(X)), bottom)
    m.tissue = Tissue(mesh=type("M", (), {"nodes": X, "tets": el.tets})(), elements=el, material=mat, mu_bar=mu,
                      lam_bar=lam, free=free, attached=bottom, attached_bone=np.zeros(len(bottom), int),
                      attached_local=X[bottom] - coms[0])
    m.mu, m.lam = mu, lam
    f = np.zeros((len(X), 3))
    f[top] = np.array([0.3, 0.2, 1.0]) * pull / len(top)
    m.loads = Loads(node_force=f)
    return m, X, el, free, f


def _nodal_newton(X, el, free, f, mu, lam, tol=1e-11):
    """Independent solution: Newton on the nodal coordinates with the attached nodes fixed."""
    x = X.copy()
    dofs = (3 * free[:, None] + np.arange(3)).ravel()
    for _ in range(50):
        r = (el.forces(x, mu, lam) - f).ravel()[dofs]
        if np.linalg.norm(r) < tol:
            break
        K = el.stiffness(x, mu, lam)[dofs][:, dofs]
        dx = spla.spsolve(K.tocsc(), -r)
        x.reshape(-1)[dofs] += dx
    return x


def test_pulled_block_matches_independent_solution():
    for material in ("neo_hookean", "st_venant_kirchhoff"):
        m, X, el, free, f = _model(material)
        eq = registry.create("engine", "exudyn").solve(m, SolveSettings(load_steps=2))
        assert eq.converged
        ref = _nodal_newton(X, el, free, f, m.mu, m.lam)
        stretch = (ref - X)[:, 2].max() / 0.04
        assert stretch > 0.05  # a finite deformation, not a linear check
        assert np.abs(eq.nodes - ref).max() < 1e-9
        assert np.allclose(eq.position, m.com, atol=1e-14)  # the supported bone stays


def test_coupled_tangent_is_fd_and_rigid_attachment_is_exact(rng):
    m, X, el, free, f = _model()
    m.supports = []  # let the bones move: the attached nodes follow them
    a = RxyzAssembly(m)
    q = rng.normal(size=a.ndof) * 2e-3
    H = a.hessian(q)
    v = rng.normal(size=a.ndof)
    h = 1e-7
    fd = (a.gradient(q + h * v) - a.gradient(q - h * v)) / (2 * h)
    assert np.abs(fd - H @ v).max() < 1e-6 * np.abs(fd).max()
    assert abs(H - H.T).max() < 1e-9 * abs(H).max()
    # attached nodes sit exactly at p_b + A_b r
    x = a.tissue_positions(q)
    p, A = a.bone_pose(q)
    b = m.tissue.attached
    assert np.allclose(x[b], p[0] + m.tissue.attached_local @ A[0].T, atol=1e-15)
    # a rigid motion of the bone and the block costs no tissue energy
    q2 = np.zeros(a.ndof)
    q2[:6] = [0.01, -0.02, 0.005, 0.1, -0.05, 0.2]
    a2 = RxyzAssembly(m)
    p2, A2 = a2.bone_pose(q2)
    q2[a.nbd:] = ((p2[0] + (X[free] - m.com[0]) @ A2[0].T) - X[free]).ravel()
    assert abs(a2.tissue_energy(q2)) < 1e-12 and np.abs(a2.tissue_force(q2)).max() < 1e-9
