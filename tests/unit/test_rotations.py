import numpy as np
import pytest

from exutorso.mechanics.rotations import expm_so3, jr_inv, log_so3, rxyz, rxyz_G, skew, vee


def test_log_inverts_exp(rng):
    th = rng.normal(size=(200, 3))
    th *= rng.uniform(1e-9, 3.1, size=(200, 1)) / np.linalg.norm(th, axis=1, keepdims=True)
    assert np.allclose(log_so3(expm_so3(th)), th, atol=1e-10, rtol=1e-9)


def test_log_refuses_half_turns():
    with pytest.raises(ValueError, match="180 deg"):
        log_so3(expm_so3(np.array([0.0, 0.0, np.pi])))


def test_skew_vee(rng):
    a, b = rng.normal(size=(2, 3))
    assert np.allclose(skew(a) @ b, np.cross(a, b))
    assert np.allclose(vee(skew(a)), a)


def test_rxyz_and_G(rng):
    ang = rng.normal(size=3) * 0.4
    A = rxyz(ang)
    assert np.allclose(A @ A.T, np.eye(3)) and np.isclose(np.linalg.det(A), 1.0)
    # omega = G dangles, from dA A^T
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        dA = (rxyz(ang + e) - rxyz(ang - e)) / (2 * h)
        assert np.allclose(vee(dA @ A.T), rxyz_G(ang)[:, i], atol=1e-9)


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 0.3, 1.2, 2.0, 2.9])
def test_jr_inv_is_the_log_derivative(rng, scale):
    """d theta = Jr^-1(theta) d psi for R -> R exp(skew(d psi))."""
    th = rng.normal(size=3)
    th *= scale / np.linalg.norm(th)
    R = expm_so3(th)
    h = 1e-7
    D = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        D[:, i] = (log_so3(R @ expm_so3(e)) - log_so3(R @ expm_so3(-e))) / (2 * h)
    assert np.allclose(jr_inv(th), D, atol=1e-7)


def test_complex_step_matches_finite_differences(rng):
    """The functions are complex-analytic, so the complex step gives their derivative."""
    ang = rng.normal(size=3) * 0.3
    R0 = rxyz(rng.normal(size=3))
    f = lambda a: log_so3(R0.T @ rxyz(a) @ R0)  # noqa: E731
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1.0
        cs = f(ang + 1j * 1e-30 * e).imag / 1e-30
        fd = (f(ang + 1e-6 * e) - f(ang - 1e-6 * e)) / 2e-6
        assert np.allclose(cs, fd, atol=1e-8)
