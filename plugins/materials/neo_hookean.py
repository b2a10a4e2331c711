r"""Compressible Neo-Hookean tissue material (docs/theory.md, "Soft tissue"; the paper's eq. 7).

Strain energy per reference volume, with ``F = dx/dX``, ``J = det F``,
``I1 = tr(F^T F)`` and Lame constants ``mu``, ``lam`` [Pa]::

    Psi(F) = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2                       [J/m^3]

First Piola-Kirchhoff stress (``dJ/dF = J F^-T``, ``dI1/dF = 2 F``)::

    P = dPsi/dF = mu (F - F^-T) + lam ln(J) F^-T                            [Pa]

Tangent (``d(F^-T)_iJ / dF_kL = -F^-1_Jk F^-1_Li``)::

    C_iJkL = dP_iJ/dF_kL
           = mu d_ik d_JL + (mu - lam ln J) F^-1_Li F^-1_Jk + lam F^-1_Ji F^-1_Lk

It has major symmetry ``C_iJkL = C_kLiJ`` (it is a Hessian). At ``F = I`` it reduces
to the isotropic linear-elastic tensor ``mu (d_ik d_JL + d_iL d_Jk) + lam d_iJ d_kL``,
so ``mu`` and ``lam`` are the small-strain Lame constants.

Sensitivities (the stress is linear in the parameters)::

    dP/dmu  = F - F^-T,        dP/dlam = ln(J) F^-T

The energy is undefined for ``J <= 0`` (inverted or collapsed elements): every method
raises :class:`ValueError` with the number of offending deformation gradients and the
smallest ``J`` instead of clamping.

All methods are vectorised over leading batch axes, ``F : (..., 3, 3)``; the 3x3
determinant and inverse are written out with cofactors (faster than the LAPACK loop
for large batches).
"""

from __future__ import annotations

import numpy as np

from exutorso.contracts import LAME_PARAMETERS, Configurable


def _det_inv(F: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray]:
    """``J : (...)`` and ``F^-1 : (..., 3, 3)`` of ``F : (..., 3, 3)``; raise if ``J <= 0``."""
    F = np.asarray(F, dtype=float)
    if F.shape[-2:] != (3, 3):
        raise ValueError(f"{who}: F must have shape (..., 3, 3), got {F.shape}")
    a, b, c = F[..., 0, 0], F[..., 0, 1], F[..., 0, 2]
    d, e, f = F[..., 1, 0], F[..., 1, 1], F[..., 1, 2]
    g, h, i = F[..., 2, 0], F[..., 2, 1], F[..., 2, 2]
    c00 = e * i - f * h
    c01 = f * g - d * i
    c02 = d * h - e * g
    J = a * c00 + b * c01 + c * c02
    check_jacobian(J, who)
    inv = np.empty(F.shape)
    rJ = 1.0 / J
    inv[..., 0, 0] = c00 * rJ
    inv[..., 1, 0] = c01 * rJ
    inv[..., 2, 0] = c02 * rJ
    inv[..., 0, 1] = (c * h - b * i) * rJ
    inv[..., 1, 1] = (a * i - c * g) * rJ
    inv[..., 2, 1] = (b * g - a * h) * rJ
    inv[..., 0, 2] = (b * f - c * e) * rJ
    inv[..., 1, 2] = (c * d - a * f) * rJ
    inv[..., 2, 2] = (a * e - b * d) * rJ
    return J, inv


def check_jacobian(J: np.ndarray, who: str) -> None:
    """Raise :class:`ValueError` if any ``J = det F`` is not strictly positive (or NaN)."""
    bad = ~(J > 0.0)
    if np.any(bad):
        n_bad = int(np.count_nonzero(bad))
        raise ValueError(
            f"{who}: {n_bad} of {J.size} deformation gradient(s) have J = det F <= 0 "
            f"(min J = {np.nanmin(J) if np.any(~np.isnan(J)) else float('nan'):.6g}); the "
            "energy is undefined for inverted or collapsed elements. Reduce the load "
            "step or check the mesh orientation."
        )


class NeoHookean(Configurable):
    """Compressible Neo-Hookean material, ``Psi = mu/2 (I1-3) - mu ln J + lam/2 ln^2 J``.

    No options. ``mu``, ``lam`` are Lame constants [Pa] (docs/theory.md:
    ``mu = 10.714 kPa``, ``lam = 42.857 kPa``).
    """

    kind = "material"
    name = "neo_hookean"
    version = "0.2.0"
    options: dict = {}
    parameters = LAME_PARAMETERS

    def energy_density(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(...)`` strain energy per reference volume [J/m^3] of ``F : (..., 3, 3)``."""
        J, _ = _det_inv(F, self.name)
        F = np.asarray(F, dtype=float)
        lnJ = np.log(J)
        I1 = np.einsum("...ij,...ij->...", F, F)
        return 0.5 * mu * (I1 - 3.0) - mu * lnJ + 0.5 * lam * lnJ * lnJ

    def stress(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3)`` first Piola-Kirchhoff stress ``mu (F - F^-T) + lam ln J F^-T`` [Pa]."""
        J, Finv = _det_inv(F, self.name)
        F = np.asarray(F, dtype=float)
        FinvT = np.swapaxes(Finv, -1, -2)
        return mu * F + (lam * np.log(J) - mu)[..., None, None] * FinvT

    def tangent(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3, 3, 3)`` with ``[..., i, J, k, L] = dP_iJ / dF_kL`` [Pa]."""
        J, Finv = _det_inv(F, self.name)
        U = np.swapaxes(Finv, -1, -2)                                   # U_iJ = F^-1_Ji
        O = U[..., :, :, None, None] * U[..., None, None, :, :]         # U_iJ U_kL
        C = lam * O
        C += (mu - lam * np.log(J))[..., None, None, None, None] * np.swapaxes(O, -3, -1)
        C9 = np.ascontiguousarray(C).reshape(C.shape[:-4] + (9, 9))     # [(iJ), (kL)]
        r = np.arange(9)
        C9[..., r, r] += mu                                             # mu d_ik d_JL
        return C9.reshape(C.shape)

    def element_stiffness(self, F: np.ndarray, grad_N: np.ndarray, volumes: np.ndarray, mu: float,
                          lam: float) -> np.ndarray:
        """``(m, 12, 12)`` stiffness ``V G_aJ C_iJkL G_bL`` of linear tets [N/m], local dof ``3a + i``
        (``(m, 3k, 3k)`` for ``k`` nodes: a quadrature point of a quadratic tet is passed as an
        element of 10 nodes with its weighted volume).

        With ``H = G F^-1`` (``H_ai = G_aJ F^-1_Ji``) the tangent above contracts to

            K_aibk = V (mu (G G^T)_ab d_ik + (mu - lam ln J) H_ak H_bi + lam H_ai H_bk)

        (144 products per element instead of the 81-entry tangent and two contractions;
        exactly symmetric). ``F`` ``(m, 3, 3)``, ``grad_N`` ``(m, k, 3)`` [1/m],
        ``volumes`` ``(m,)`` [m^3].

        With a quadrature axis, ``F`` ``(m, q, 3, 3)``, ``grad_N`` ``(m, q, k, 3)`` and
        ``volumes`` ``(m, q)`` (the weighted volumes of the points), the points of each
        element are summed (:attr:`element_stiffness_quadrature`): the two ``H H`` terms are
        then one batched product ``(3k, q) (q, 3k)`` each, instead of ``q`` element
        matrices formed and added (3x faster for 10-node tets at 4 points).
        """
        if np.ndim(F) == 4:
            return self._element_stiffness_summed(F, grad_N, volumes, mu, lam)
        J, Finv = _det_inv(F, self.name)
        G = np.asarray(grad_N, dtype=float)
        m = G.shape[0]
        H = G @ Finv                                                    # (m, a, i)
        V = np.asarray(volumes, dtype=float)[:, None, None, None, None]
        O = H[:, :, :, None, None] * H[:, None, None, :, :]            # H_ai H_bk
        K = (lam * V) * O
        K += (V * (mu - lam * np.log(J))[:, None, None, None, None]) * O.transpose(0, 1, 4, 3, 2)
        GG = (mu * V[:, :, 0, 0, 0, None]) * (G @ np.swapaxes(G, 1, 2))  # (m, a, b)
        for i in range(3):
            K[:, :, i, :, i] += GG                                      # d_ik
        return K.reshape(m, 3 * G.shape[1], 3 * G.shape[1])

    #: :meth:`element_stiffness` takes a quadrature axis and sums over it
    element_stiffness_quadrature = True

    def _element_stiffness_summed(self, F, grad_N, volumes, mu, lam) -> np.ndarray:
        """``sum_q`` of the element stiffness of the quadrature points (see :meth:`element_stiffness`)."""
        J, Finv = _det_inv(F, self.name)                                # (m, q), (m, q, 3, 3)
        G = np.asarray(grad_N, dtype=float)                             # (m, q, k, 3)
        m, nq, k = G.shape[:3]
        V = np.asarray(volumes, dtype=float)
        if V.shape != (m, nq) or F.shape[:2] != (m, nq):
            raise ValueError(f"{self.name}: element_stiffness with a quadrature axis needs F (m, q, 3, 3), "
                             f"grad_N (m, q, k, 3) and volumes (m, q); got {np.shape(F)}, {G.shape}, {V.shape}")
        A = (G @ Finv).reshape(m, nq, 3 * k)                            # H_(ai) at each point
        At = np.swapaxes(A, 1, 2)                                       # (m, 3k, q)
        K = (At * (lam * V)[:, None, :]) @ A                            # sum_q lam V H_ai H_bk
        P = (At * (V * (mu - lam * np.log(J)))[:, None, :]) @ A         # sum_q c H_ai H_bk, then i <-> k
        K += P.reshape(m, k, 3, k, 3).transpose(0, 1, 4, 3, 2).reshape(m, 3 * k, 3 * k)
        Gs = np.swapaxes(G, 1, 2).reshape(m, k, 3 * nq)                 # (m, a, (q J))
        GG = (Gs * np.repeat(mu * V, 3, axis=1)[:, None, :]) @ np.swapaxes(Gs, 1, 2)  # sum_q mu V (G G^T)_ab
        K4 = K.reshape(m, k, 3, k, 3)
        for i in range(3):
            K4[:, :, i, :, i] += GG                                     # d_ik
        return K

    def stress_dparams(self, F: np.ndarray, mu: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """``(dP/dmu, dP/dlam) = (F - F^-T, ln(J) F^-T)``, each ``(..., 3, 3)`` [-]."""
        J, Finv = _det_inv(F, self.name)
        F = np.asarray(F, dtype=float)
        FinvT = np.swapaxes(Finv, -1, -2)
        return F - FinvT, np.log(J)[..., None, None] * FinvT
