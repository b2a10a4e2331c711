"""Contract suite for tissue materials (:class:`exutorso.contracts.TissueMaterial`).

Every class in ``MATERIALS`` runs every generic test; add a new material class to the
list and it is tested. Closed-form patch tests need the material's stresses written
out by hand, so they live in ``CLOSED_FORMS`` (material name -> case -> (F, P)).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exutorso.contracts import TissueMaterial
from exutorso_plugins.materials.neo_hookean import NeoHookean
from exutorso_plugins.materials.stvk import StVenantKirchhoff

MATERIALS = [NeoHookean, StVenantKirchhoff]

# docs/theory.md, "Soft tissue" defaults: E = 30 kPa, nu = 0.4
MU = 30e3 / (2 * 1.4)
LAM = 30e3 * 0.4 / (1.4 * 0.2)

ids = [m.name for m in MATERIALS]
material = pytest.fixture(params=MATERIALS, ids=ids)(lambda request: request.param())


def rotation(q) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit, nonzero) quaternion ``q = (w, x, y, z)``."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_F(rng: np.random.Generator, n: int, lo: float = 0.27, hi: float = 1.96) -> np.ndarray:
    """``(n, 3, 3)`` deformation gradients ``R1 diag(s) R2`` with stretches in ``[lo, hi]``
    (the paper's range of principal stretches) and ``det > 0``."""
    s = rng.uniform(lo, hi, size=(n, 3))
    R1 = np.array([rotation(q) for q in rng.standard_normal((n, 4))])
    R2 = np.array([rotation(q) for q in rng.standard_normal((n, 4))])
    return R1 @ (s[:, :, None] * R2)


# ------------------------------------------------------------------ plugin contract
def test_is_a_tissue_material(material):
    assert isinstance(material, TissueMaterial)
    assert isinstance(type(material).name, str) and type(material).name
    assert isinstance(type(material).version, str)
    assert isinstance(type(material).options, dict)


@pytest.mark.parametrize("cls", MATERIALS, ids=ids)
def test_unknown_option_is_an_error(cls):
    with pytest.raises(ValueError, match="unknown option"):
        cls(not_an_option=1.0)


def test_batch_shapes(material):
    rng = np.random.default_rng(1)
    F = random_F(rng, 6, 0.8, 1.2).reshape(2, 3, 3, 3)
    assert material.energy_density(F, MU, LAM).shape == (2, 3)
    assert material.stress(F, MU, LAM).shape == (2, 3, 3, 3)
    assert material.tangent(F, MU, LAM).shape == (2, 3, 3, 3, 3, 3)
    dmu, dlam = material.stress_dparams(F, MU, LAM)
    assert dmu.shape == dlam.shape == (2, 3, 3, 3)
    # a single F, and batch entries evaluated one by one, agree with the batch
    P = material.stress(F, MU, LAM)
    np.testing.assert_allclose(material.stress(F[1, 2], MU, LAM), P[1, 2], rtol=1e-14, atol=0)
    assert np.shape(material.energy_density(F[0, 0], MU, LAM)) == ()


def test_reference_state_is_stress_and_energy_free(material):
    I = np.eye(3)
    assert material.energy_density(I, MU, LAM) == pytest.approx(0.0, abs=1e-12 * MU)
    np.testing.assert_allclose(material.stress(I, MU, LAM), 0.0, atol=1e-12 * MU)


# ------------------------------------------------------------------ objectivity
quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
stretches = st.lists(st.floats(0.27, 1.96), min_size=3, max_size=3)


@pytest.mark.parametrize("cls", MATERIALS, ids=ids)
@settings(max_examples=60, deadline=None, database=None)
@given(q=quaternions, q1=quaternions, q2=quaternions, s=stretches)
def test_objectivity(cls, q, q1, q2, s):
    mat = cls()
    Q = rotation(q)
    F = rotation(q1) @ np.diag(s) @ rotation(q2)
    psi = mat.energy_density(F, MU, LAM)
    P = mat.stress(F, MU, LAM)
    scale = MU + LAM
    assert mat.energy_density(Q @ F, MU, LAM) == pytest.approx(psi, rel=1e-12, abs=1e-12 * scale)
    np.testing.assert_allclose(mat.stress(Q @ F, MU, LAM), Q @ P, rtol=0, atol=1e-11 * scale)


@pytest.mark.parametrize("cls", MATERIALS, ids=ids)
@settings(max_examples=30, deadline=None, database=None)
@given(q=quaternions, s=stretches)
def test_isotropy(cls, q, s):
    """Psi(F Q) = Psi(F) for an isotropic material (both shipped laws are isotropic)."""
    mat = cls()
    F = np.diag(s) + 0.1 * np.triu(np.ones((3, 3)), 1)
    Q = rotation(q)
    assert mat.energy_density(F @ Q, MU, LAM) == pytest.approx(
        mat.energy_density(F, MU, LAM), rel=1e-12, abs=1e-12 * (MU + LAM)
    )


# ------------------------------------------------------------------ patch tests (closed forms)
def _nh_cases(mu, lam):
    l, g, s = 1.3, 0.4, 0.85
    return {
        # F = diag(l, 1, 1): P = diag(mu (l - 1/l) + lam ln(l)/l, lam ln l, lam ln l)
        "uniaxial": (
            np.diag([l, 1.0, 1.0]),
            np.diag([mu * (l - 1 / l) + lam * np.log(l) / l, lam * np.log(l), lam * np.log(l)]),
        ),
        # F = I + g e1 (x) e2, J = 1: P = mu (F - F^-T) = mu g (e1 (x) e2 + e2 (x) e1)
        "simple_shear": (
            np.eye(3) + g * np.outer([1, 0, 0], [0, 1, 0]),
            mu * g * (np.outer([1, 0, 0], [0, 1, 0]) + np.outer([0, 1, 0], [1, 0, 0])),
        ),
        # F = s I: P = (mu (s - 1/s) + 3 lam ln(s)/s) I
        "dilatation": (s * np.eye(3), (mu * (s - 1 / s) + 3 * lam * np.log(s) / s) * np.eye(3)),
    }


def _stvk_cases(mu, lam):
    l, g, s = 1.3, 0.4, 0.85
    e = 0.5 * (l * l - 1)
    es = 0.5 * (s * s - 1)
    return {
        # E = diag(e, 0, 0), e = (l^2-1)/2: P = diag(l (2 mu + lam) e, lam e, lam e)
        "uniaxial": (np.diag([l, 1.0, 1.0]), np.diag([l * (2 * mu + lam) * e, lam * e, lam * e])),
        # E = [[0, g/2, 0], [g/2, g^2/2, 0], 0], tr E = g^2/2, P = F S
        "simple_shear": (
            np.eye(3) + g * np.outer([1, 0, 0], [0, 1, 0]),
            np.array(
                [
                    [lam * g**2 / 2 + mu * g**2, mu * g + g * (mu * g**2 + lam * g**2 / 2), 0.0],
                    [mu * g, mu * g**2 + lam * g**2 / 2, 0.0],
                    [0.0, 0.0, lam * g**2 / 2],
                ]
            ),
        ),
        # F = s I, E = es I, es = (s^2-1)/2: P = s (2 mu + 3 lam) es I
        "dilatation": (s * np.eye(3), s * (2 * mu + 3 * lam) * es * np.eye(3)),
    }


CLOSED_FORMS = {NeoHookean: _nh_cases, StVenantKirchhoff: _stvk_cases}
PATCH = [(cls, case) for cls in CLOSED_FORMS for case in ("uniaxial", "simple_shear", "dilatation")]


@pytest.mark.parametrize("cls,case", PATCH, ids=[f"{c.name}-{k}" for c, k in PATCH])
def test_patch_closed_form_stress(cls, case):
    F, P_expected = CLOSED_FORMS[cls](MU, LAM)[case]
    P = cls().stress(F, MU, LAM)
    np.testing.assert_allclose(P, P_expected, rtol=0, atol=1e-12 * (MU + LAM))
    assert np.max(np.abs(P_expected)) > 0.01 * MU  # the case really loads the material


# ------------------------------------------------------------------ derivatives
def _directions(rng, n):
    """``(n, 3, 3)`` random directions of unit Frobenius norm."""
    D = rng.standard_normal((n, 3, 3))
    return D / np.linalg.norm(D, axis=(1, 2))[:, None, None]


def test_stress_is_gradient_of_energy(material):
    rng = np.random.default_rng(2)
    F = random_F(rng, 20)
    h = 1e-6
    P_fd = np.empty_like(F)
    for i in range(3):
        for j in range(3):
            dF = np.zeros((3, 3))
            dF[i, j] = h
            P_fd[:, i, j] = (
                material.energy_density(F + dF, MU, LAM) - material.energy_density(F - dF, MU, LAM)
            ) / (2 * h)
    P = material.stress(F, MU, LAM)
    np.testing.assert_allclose(P_fd, P, rtol=0, atol=1e-6 * np.abs(P).max())


def test_tangent_is_derivative_of_stress(material):
    rng = np.random.default_rng(3)
    F = random_F(rng, 20)
    h = 1e-6
    C_fd = np.empty(F.shape + (3, 3))
    for k in range(3):
        for l in range(3):
            dF = np.zeros((3, 3))
            dF[k, l] = h
            C_fd[..., k, l] = (material.stress(F + dF, MU, LAM) - material.stress(F - dF, MU, LAM)) / (2 * h)
    C = material.tangent(F, MU, LAM)
    np.testing.assert_allclose(C_fd, C, rtol=0, atol=1e-6 * np.abs(C).max())


def _slopes(remainder, hs):
    r = np.array([remainder(h) for h in hs])
    return np.log2(r[:-1] / r[1:])


def test_taylor_energy_and_stress(material):
    """Remainders of first-order Taylor expansions shrink like h^2 (slope 2 as h halves)."""
    rng = np.random.default_rng(4)
    F = random_F(rng, 8, 0.5, 1.6)
    D = _directions(rng, 8)
    psi = material.energy_density(F, MU, LAM)
    P = material.stress(F, MU, LAM)
    C = material.tangent(F, MU, LAM)
    dpsi = np.einsum("nij,nij->n", P, D)
    dP = np.einsum("nijkl,nkl->nij", C, D)
    hs = 0.02 * 0.5 ** np.arange(10)  # smallest h ~4e-5: remainder >> round-off

    def r_energy(h):
        return np.abs(material.energy_density(F + h * D, MU, LAM) - psi - h * dpsi)

    def r_stress(h):
        return np.linalg.norm(material.stress(F + h * D, MU, LAM) - P - h * dP, axis=(1, 2))

    for rem in (r_energy, r_stress):
        s = _slopes(rem, hs)
        # asymptotic regime: the last halvings (a direction with small D:C:D can start
        # pre-asymptotic, with the cubic term visible)
        np.testing.assert_allclose(s[-3:], 2.0, atol=0.1)  # s : (n_h - 1, n_F)


def test_tangent_major_symmetry(material):
    rng = np.random.default_rng(5)
    F = random_F(rng, 20)
    C = material.tangent(F, MU, LAM).reshape(20, 9, 9)
    np.testing.assert_allclose(C, np.swapaxes(C, 1, 2), rtol=0, atol=1e-12 * np.abs(C).max())


def test_stress_dparams_by_finite_differences(material):
    rng = np.random.default_rng(6)
    F = random_F(rng, 20)
    dmu, dlam = material.stress_dparams(F, MU, LAM)
    h_mu, h_lam = 1e-3 * MU, 1e-3 * LAM
    fd_mu = (material.stress(F, MU + h_mu, LAM) - material.stress(F, MU - h_mu, LAM)) / (2 * h_mu)
    fd_lam = (material.stress(F, MU, LAM + h_lam) - material.stress(F, MU, LAM - h_lam)) / (2 * h_lam)
    np.testing.assert_allclose(dmu, fd_mu, rtol=0, atol=1e-9 * np.abs(fd_mu).max())
    np.testing.assert_allclose(dlam, fd_lam, rtol=0, atol=1e-9 * np.abs(fd_lam).max())
    assert np.abs(dmu).max() > 0.1 and np.abs(dlam).max() > 0.1


# ------------------------------------------------------------------ small-strain limit
def test_reference_tangent_is_linear_elasticity(material):
    d = np.eye(3)
    C_lin = MU * (np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d)) + LAM * np.einsum(
        "ij,kl->ijkl", d, d
    )
    np.testing.assert_allclose(material.tangent(np.eye(3), MU, LAM), C_lin, rtol=0, atol=1e-12 * (MU + LAM))


def test_small_strain_stress_is_linear_elastic(material):
    """P(I + eps H) - sigma_lin(eps H) = O(eps^2): slope 2 in a log-log fit."""
    rng = np.random.default_rng(7)
    H = rng.standard_normal((5, 3, 3))
    eps_values = np.array([1e-3, 5e-4, 2.5e-4, 1.25e-4])
    errs = []
    for eps in eps_values:
        strain = 0.5 * eps * (H + np.swapaxes(H, 1, 2))
        sigma = 2 * MU * strain + LAM * np.trace(strain, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        P = material.stress(np.eye(3) + eps * H, MU, LAM)
        errs.append(np.linalg.norm(P - sigma, axis=(1, 2)) / np.linalg.norm(sigma, axis=(1, 2)))
    errs = np.array(errs)  # relative error, O(eps)
    assert np.all(errs[0] < 1e-2)
    slope = np.polyfit(np.log(eps_values), np.log(errs), 1)[0]
    np.testing.assert_allclose(slope, 1.0, atol=0.05)  # relative error O(eps) <=> absolute O(eps^2)


# ------------------------------------------------------------------ inverted elements
@pytest.mark.parametrize("method", ["energy_density", "stress", "tangent", "stress_dparams"])
def test_nonpositive_J_raises(material, method):
    F = np.stack([np.eye(3)] * 5)
    F[1] = np.diag([-0.5, 1.0, 1.0])  # J = -0.5
    F[3] = np.diag([0.0, 1.0, 1.0])  # J = 0
    with pytest.raises(ValueError, match=r"2 of 5 .*min J = -0\.5"):
        getattr(material, method)(F, MU, LAM)
    with pytest.raises(ValueError, match=r"1 of 1 "):
        getattr(material, method)(np.diag([1.0, 1.0, -2.0]), MU, LAM)
