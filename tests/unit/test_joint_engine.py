"""A bone on a 6D joint and small chains: the joint law, its derivatives and the
Exudyn backend against closed forms."""

import numpy as np
import pytest

from exutorso import registry
from exutorso.analytic import chain_model, random_frame
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.solvers.equilibrium import SolveSettings

K6 = np.array([2.0e5, 1.2e6, 3.0e5, 150.0, 120.0, 90.0])


def _single(rng, wrench_global, law="linear_axis_angle", R0=None):
    """Bone 1 on a joint to the fixed bone 0; a wrench applied at the joint origin on bone 1
    (a force there, a moment as a couple of two forces)."""
    R0 = random_frame(rng) if R0 is None else R0
    coms = np.array([[0.0, 0.0, 0.0], [0.012, 0.05, -0.02]])
    o = np.array([0.004, 0.025, -0.006])
    F, M = wrench_global[:3], wrench_global[3:]
    pts, frc = [o], [F]
    if np.any(M):
        # couple: +-f at o +- a, with a x f * 2 = M
        a = np.cross(M, rng.normal(size=3))
        a *= 0.01 / np.linalg.norm(a)
        f = np.cross(M, a) / (2 * np.dot(a, a))  # a x f = M / 2 for a perpendicular to M
        pts += [o + a, o - a]
        frc += [f, -f]
    m = chain_model(coms, o[None], R0[None], K6[None], registry.create("joint_law", law),
                    load_points=np.array(pts), load_forces=np.array(frc))
    return m, R0


@pytest.mark.parametrize("direction", range(6))
def test_single_joint_matches_linear_solution(rng, direction):
    """u = K^-1 R0^T [F, M] for a small load, each of the six joint directions, arbitrary frame."""
    eng = registry.create("engine", "exudyn")
    R0 = random_frame(rng)
    w_local = np.zeros(6)
    w_local[direction] = 1e-3 * K6[direction] * (1e-3 if direction < 3 else 1e-1)  # u ~ 1e-6 m, 1e-4 rad
    w_glob = np.concatenate([R0 @ w_local[:3], R0 @ w_local[3:]])
    m2, _ = _single(rng, w_glob, R0=R0)
    eq = eng.solve(m2, SolveSettings())
    assert eq.converged
    u = RxyzAssembly(m2).joint_displacements(eq.q)[0]
    expected = w_local / K6
    scale = np.abs(expected).max()
    # first-order theory: the error is O(|u|^2) relative, i.e. ~1e-4 here
    assert np.abs(u - expected).max() < 2e-3 * scale
    assert abs(u[direction] - expected[direction]) < 1e-3 * scale


def test_force_at_joint_origin_is_exactly_linear(rng):
    """A force at the child's attachment point makes no moment about it: d = Kt^-1 R0^T F exactly."""
    F = np.array([3.0, -40.0, 5.0])
    m, R0 = _single(rng, np.concatenate([F, np.zeros(3)]))
    eq = registry.create("engine", "exudyn").solve(m, SolveSettings())
    u = RxyzAssembly(m).joint_displacements(eq.q)[0]
    assert np.allclose(u[:3], R0.T @ F / K6[:3], rtol=1e-9, atol=1e-15)
    assert np.abs(u[3:]).max() < 1e-12


def test_zero_load_gives_rest_pose(rng):
    m, _ = _single(rng, np.zeros(6))
    eq = registry.create("engine", "exudyn").solve(m, SolveSettings())
    assert eq.converged
    assert np.all(eq.q == 0.0)
    assert np.allclose(eq.position, m.com) and np.allclose(eq.rotation, np.eye(3))


def _chain(rng, n=5, law="linear_axis_angle"):
    coms = np.cumsum(rng.normal(size=(n, 3)) * 0.01 + [0, 0.03, 0], axis=0)
    origins = 0.5 * (coms[1:] + coms[:-1]) + rng.normal(size=(n - 1, 3)) * 0.003
    frames = np.array([random_frame(rng) for _ in range(n - 1)])
    k = K6 * rng.uniform(0.5, 2.0, size=(n - 1, 6))
    return chain_model(coms, origins, frames, k, registry.create("joint_law", law),
                       load_points=coms[-1:] + 0.01, load_forces=np.array([[20.0, 5.0, -10.0]]))


@pytest.mark.parametrize("law", ["linear_axis_angle", "bilinear_asymmetric"])
def test_energy_force_stiffness_taylor(rng, law):
    """Taylor test: E(q + h v) - E - h g.v = O(h^2) without g, O(h^3) with the Hessian term."""
    a = RxyzAssembly(_chain(rng, law=law))
    q = rng.normal(size=a.ndof) * 0.02
    v = rng.normal(size=a.ndof)
    E0, g, H = a.energy(q), a.gradient(q), a.hessian(q)
    hs = 1e-3 * 0.5 ** np.arange(5)
    r1 = [abs(a.energy(q + h * v) - E0 - h * g @ v) for h in hs]
    r2 = [abs(a.energy(q + h * v) - E0 - h * g @ v - 0.5 * h * h * v @ (H @ v)) for h in hs]
    s1 = np.polyfit(np.log(hs), np.log(r1), 1)[0]
    s2 = np.polyfit(np.log(hs), np.log(r2), 1)[0]
    assert 1.9 < s1 < 2.1
    assert s2 > 2.8


def test_stiffness_is_fd_of_force_and_symmetric(rng):
    a = RxyzAssembly(_chain(rng))
    q = rng.normal(size=a.ndof) * 0.05
    H = a.hessian(q).toarray()
    h = 1e-6
    Hfd = np.column_stack([(a.gradient(q + h * e) - a.gradient(q - h * e)) / (2 * h) for e in np.eye(a.ndof)])
    assert np.abs(H - Hfd).max() < 1e-7 * np.abs(H).max()
    assert np.abs(H - H.T).max() < 1e-10 * np.abs(H).max()


def test_force_dk_is_fd_in_stiffness(rng):
    m = _chain(rng)
    a = RxyzAssembly(m)
    q = rng.normal(size=a.ndof) * 0.05
    D = a.joints_force_dk(q)
    j, c = 2, 4
    dk = np.zeros_like(m.k)
    dk[j, c] = 1e-3 * m.k[j, c]
    fd = (a.joints_force(q, m.k + dk) - a.joints_force(q, m.k - dk)) / (2 * dk[j, c])
    assert np.allclose(fd[a.jdofs[j]], D[j, :, c], rtol=1e-7, atol=1e-9 * np.abs(D[j]).max())


def test_exudyn_jacobian_equals_assembly_tangent(rng):
    """The engine's own Newton Jacobian (dense export) equals the exact tangent."""
    m = _chain(rng)
    eng = registry.create("engine", "exudyn")
    eq = eng.solve(m, SolveSettings())
    r, J = eq.engine["system"].residual_and_jacobian()
    a = RxyzAssembly(m)
    n = a.ndof
    assert np.allclose(-J[:n, :n], a.hessian(eq.q).toarray(), rtol=0, atol=1e-9 * np.abs(J).max())
    assert np.allclose(r[:n] + a.gradient(eq.q) - _reaction_part(J, r, n, eq), 0, atol=1e-8)


def _reaction_part(J, r, n, eq):
    lam = np.array(eq.engine["system"].mbs.systemData.GetAECoordinates())
    return J[:n, n:] @ lam


def test_springs_in_series(rng):
    """Three collinear bones on identical axial springs: the tip moves F (1/k1 + 1/k2)."""
    coms = np.array([[0, 0, 0], [0, 0.03, 0], [0, 0.06, 0]], float)
    origins = np.array([[0, 0.015, 0], [0, 0.045, 0]], float)
    frames = np.array([np.eye(3)] * 2)
    k = np.array([K6, 2 * K6])
    F = np.array([0.0, -50.0, 0.0])
    m = chain_model(coms, origins, frames, k, registry.create("joint_law", "linear_axis_angle"),
                    load_points=coms[2:], load_forces=F[None])
    eq = registry.create("engine", "exudyn").solve(m, SolveSettings())
    assert np.isclose(eq.position[2, 1] - 0.06, F[1] * (1 / k[0, 1] + 1 / k[1, 1]), rtol=1e-10)
