"""The contract of every plugin kind, in one place.

A plugin is a class. The registry (:mod:`exutorso.registry`) finds it by name in the
entry-point group ``exutorso.<kind>``, checks it against the protocol below and
instantiates it with the options of the case file, validated against the class's
``options`` defaults (unknown option keys are errors).

Conventions shared by all kinds (see also the README):

* SI units and float64 inside: m, N, N*m, Pa, rad. Millimetres and degrees only at
  input and output, and labelled there.
* Global frame of a subject: X towards the subject's left, Y cranial (up), Z anterior.
  X-Y is the frontal plane, Y-Z the sagittal plane.
* Batch axes first: points ``(n, 3)``, deformation gradients ``(..., 3, 3)``,
  joint displacements ``(n_joints, 6) = [dx, dy, dz, theta_x, theta_y, theta_z]``.

Joint laws, tissue materials and load scenarios are pure physics: they never import the
engine. Only engine backends do.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

KINDS = ("joint_law", "material", "load", "engine", "subject")


@runtime_checkable
class Plugin(Protocol):
    """What every plugin class carries.

    ``name`` is the key used in case files, ``version`` is recorded in every result,
    ``options`` maps each accepted option to its default (the type of the default is
    the type accepted; ``None`` means "any", float accepts int).
    """

    name: ClassVar[str]
    version: ClassVar[str]
    options: ClassVar[dict[str, Any]]


@runtime_checkable
class JointLaw(Plugin, Protocol):
    """Constitutive law of a 6D joint, in the joint frame.

    ``u : (n, 6) float`` joint displacement ``[d, theta]``: translation of the child
    attachment point relative to the parent's, in the joint frame [m], and the rotation
    vector (axis-angle) of the relative joint rotation [rad]
    (METHOD.md section 2).
    ``k : (n, 6) float`` stiffness per local axis ``[k_x, k_y, k_z, k_alpha, k_beta,
    k_gamma]`` [N/m, N*m/rad], already multiplied by the parameter ratios.
    """

    def energy(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        """``(n,)`` elastic energy of each joint [J]."""

    def wrench(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        """``(n, 6)`` generalized joint force ``dE/du`` [N, N*m]."""

    def tangent(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        """``(n, 6, 6)`` joint tangent ``d2E/du2`` [N/m, N*m/rad]."""

    def wrench_dk(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        """``(n, 6, 6)`` with ``[j, a, c] = d wrench[j, a] / d k[j, c]``."""


@runtime_checkable
class TissueMaterial(Plugin, Protocol):
    """Hyperelastic material of the soft tissue, parameterised by Lame constants.

    ``F : (..., 3, 3) float`` deformation gradient [-]; ``mu``, ``lam`` [Pa].
    Every method is vectorised over the leading batch axes.
    """

    def energy_density(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(...)`` strain energy per reference volume [J/m^3]."""

    def stress(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3)`` first Piola-Kirchhoff stress ``dPsi/dF`` [Pa]."""

    def tangent(self, F: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(..., 3, 3, 3, 3)`` with ``[..., i, J, k, L] = dP_iJ / dF_kL`` [Pa]."""

    def stress_dparams(self, F: np.ndarray, mu: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """``(dP/dmu, dP/dlam)``, each ``(..., 3, 3)`` [-]."""

    # Optional (not part of the protocol check): a closed-form element stiffness of linear
    # tetrahedra, ``element_stiffness(F, grad_N, volumes, mu, lam) -> (m, 3k, 3k)`` equal to
    # ``V G_aJ C_iJkL G_bL`` (local dof ``3a + i``), with F (m, 3, 3), grad_N (m, k, 3)
    # and volumes (m,); k = 4 for linear tets, 10 for a quadrature point of a quadratic tet.
    # :class:`exutorso.tissue.TetElements` and ``Tet10Elements`` use it when present and
    # otherwise contract ``tangent``.


@runtime_checkable
class LoadScenario(Plugin, Protocol):
    """Fixed (dead) external loads: a brace, a file, nothing.

    ``build`` receives a :class:`exutorso.loads.LoadContext` (the subject, the bones and,
    when the model has soft tissue, the skin nodes with their outward normals and
    areas) and returns a :class:`exutorso.loads.Loads`.
    """

    def build(self, context: Any) -> Any:
        """Return the loads of this scenario for the given model context."""


@runtime_checkable
class SubjectSource(Plugin, Protocol):
    """Where the rest geometry of a subject comes from (synthetic, user meshes)."""

    def build(self, base_dir: Any) -> Any:
        """Return an :class:`exutorso.subject.Subject`; relative paths resolve against ``base_dir``."""


@runtime_checkable
class EngineBackend(Plugin, Protocol):
    """A static equilibrium solver for a :class:`exutorso.model.Model`."""

    def solve(self, model: Any, settings: Any) -> Any:
        """Return an :class:`exutorso.equilibrium.Equilibrium` for the model under its loads.

        ``Equilibrium.q`` is in the backend's own coordinates; ``Equilibrium.engine["gradient"]``
        holds the gradient of the potential (the residual) at the solution in the same
        coordinates.
        """

    def linearize(self, model: Any, equilibrium: Any, parameterisation: Any) -> Any:
        """Return an :class:`exutorso.linearization.Linearization` (tangent, ``dg/dxi`` and
        ``dz/dx`` on the backend's free coordinates) at an equilibrium it computed."""
