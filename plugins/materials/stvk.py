r"""St. Venant-Kirchhoff tissue material (the paper's comparison law, docs/theory.md, "Soft tissue").

Green-Lagrange strain ``E = (F^T F - I)/2`` and Lame constants ``mu``, ``lam`` [Pa]::

    Psi(F) = mu tr(E^2) + lam/2 (tr E)^2                                    [J/m^3]

Second and first Piola-Kirchhoff stresses::

    S = 2 mu E + lam tr(E) I,        P = dPsi/dF = F S                      [Pa]

Tangent (``dE_MJ/dF_kL = (d_LM F_kJ + F_kM d_LJ)/2``, ``d trE/dF_kL = F_kL``)::

    C_iJkL = dP_iJ/dF_kL
           = d_ik S_LJ + mu F_iL F_kJ + mu (F F^T)_ik d_JL + lam F_iJ F_kL

with major symmetry ``C_iJkL = C_kLiJ``; at ``F = I`` it is the isotropic linear-elastic
tensor ``mu (d_ik d_JL + d_iL d_Jk) + lam d_iJ d_kL``.

Sensitivities (linear in the parameters)::

    dP/dmu = 2 F E,        dP/dlam = tr(E) F

The energy itself is finite for any ``F``, but St. Venant-Kirchhoff is known to
lose stability under strong compression and to resist inversion only weakly; an
inverted tissue element is a modelling failure, not a state. For the same contract
as :mod:`exutorso_plugins.materials.neo_hookean`, every method raises :class:`ValueError`
(number of offending deformation gradients, smallest ``J``) when ``J = det F <= 0``.
"""

from __future__ import annotations

import numpy as np

from exutorso.contracts import LAME_PARAMETERS, Configurable

from exutorso_plugins.materials.neo_hookean import check_jacobian


def _checked(F: np.ndarray, who: str) -> np.ndarray:
    """``F`` as float array ``(..., 3, 3)``, after checking ``det F > 0``."""
    F = np.asarray(F, dtype=float)
    if F.shape[-2:] != (3, 3):
        raise ValueError(f"{who}: F must have shape (..., 3, 3), got {F.shape}")
    J = (
        F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
        + F[..., 0, 1] * (F[..., 1, 2] * F[..., 2, 0] - F[..., 1, 0] * F[..., 2, 2])
        + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0])
    )
    check_jacobian(J, who)
    return F


def _green(F: np.ndarray) -> np.ndarray:
    """Green-Lagrange strain ``(F^T F - I)/2``, ``(..., 3, 3)``."""
    return 0.5 * (np.swapaxes(F, -1, -2) @ F - np.eye(3))


class StVenantKirchhoff(Configurable):
    """St. Venant-Kirchhoff material, ``Psi = mu tr(E^2) + lam/2 (tr E)^2``.

    No options. ``mu``, ``lam`` are Lame constants [Pa].
    """

    kind = "material"
    name = "st_venant_kirchhoff"
    version = "0.1.0"
    options: dict = {}
    parameters = LAME_PARAMETERS

    def energy_density(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(...)`` strain energy per reference volume [J/m^3] of ``F : (..., 3, 3)``."""
        E = _green(_checked(F, self.name))
        trE = np.einsum("...ii->...", E)
        return mu * np.einsum("...ij,...ij->...", E, E) + 0.5 * lam * trE * trE

    def stress(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3)`` first Piola-Kirchhoff stress ``F (2 mu E + lam tr(E) I)`` [Pa]."""
        F = _checked(F, self.name)
        E = _green(F)
        trE = np.einsum("...ii->...", E)
        return 2.0 * mu * (F @ E) + lam * trE[..., None, None] * F

    def tangent(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3, 3, 3)`` with ``[..., i, J, k, L] = dP_iJ / dF_kL`` [Pa]."""
        F = _checked(F, self.name)
        E = _green(F)
        trE = np.einsum("...ii->...", E)
        S = 2.0 * mu * E + lam * trE[..., None, None] * np.eye(3)
        B = F @ np.swapaxes(F, -1, -2)
        O = F[..., :, :, None, None] * F[..., None, None, :, :]         # F_iJ F_kL
        C = lam * O
        C += mu * np.swapaxes(O, -3, -1)                                # mu F_iL F_kJ
        for a in range(3):
            C[..., a, :, a, :] += S                                     # d_ik S_LJ (S symmetric)
            C[..., :, a, :, a] += mu * B                                # mu B_ik d_JL
        return C

    def stress_dparams(self, F: np.ndarray, mu: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """``(dP/dmu, dP/dlam) = (2 F E, tr(E) F)``, each ``(..., 3, 3)`` [-]."""
        F = _checked(F, self.name)
        E = _green(F)
        trE = np.einsum("...ii->...", E)
        return 2.0 * (F @ E), trE[..., None, None] * F
