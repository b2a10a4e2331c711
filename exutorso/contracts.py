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

Joint laws, tissue materials, load scenarios and support sets are pure physics: they never import the
engine. Only engine backends do.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

KINDS = ("joint_law", "material", "load", "engine", "subject", "support")

#: The fields of every declared parameter (``parameters = {name: {field: value}}``), each
#: required: ``unit`` (str), ``default`` (number), ``range`` ([low, high], low <= default <=
#: high), ``description`` (str). Optional: ``differentiable`` (bool, default True): False
#: for parameters without a derivative (subject geometry), which studies sweep instead.
PARAMETER_FIELDS = ("unit", "default", "range", "description")

#: The two parameters every tissue material has (the defaults of docs/theory.md: E = 30 kPa, nu = 0.4).
LAME_PARAMETERS = {
    "mu": {"unit": "Pa", "default": 10714.285714285714, "range": [0.0, 1e9],
           "description": "shear modulus (Lame's second constant), from tissue.young_pa and poisson"},
    "lambda": {"unit": "Pa", "default": 42857.142857142855, "range": [0.0, 1e10],
               "description": "Lame's first constant, from tissue.young_pa and poisson"},
}


@runtime_checkable
class Plugin(Protocol):
    """What every plugin class carries.

    ``name`` is the key used in case files, ``version`` is recorded in every result,
    ``options`` maps each accepted option to its default (the type of the default is
    the type accepted; ``None`` means "any", float accepts int).

    A plugin found in a plugin file (``--plugin-path``, the case key ``plugins.paths``,
    ``EXUTORSO_PLUGIN_PATH``) also declares its ``kind`` (one of :data:`KINDS`); built-in
    and entry-point plugins may. The first line of the class docstring (or an optional
    ``description`` string) is the one-line description ``exutorso plugins`` shows.

    Every plugin may declare ``parameters`` (see :data:`PARAMETER_FIELDS` and each
    kind's protocol; ``{}`` or absent: none), and every built-in plugin does.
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
    (docs/theory.md, "Joint law").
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

    # Optional (checked when ``parameters`` is non-empty): the law's own sensitivity
    # parameters, beyond the stiffness ``k`` that every law receives.
    #
    # ``parameters: ClassVar[dict[str, dict]]`` maps each name to ``{"unit": str,
    # "default": float, "range": [low, high], "description": str}``;
    # ``param_values(self) -> dict[str, float]`` gives the instance's current values;
    # ``with_param_values(self, **values) -> JointLaw`` a new instance with some changed;
    # ``wrench_dparams(self, u, k) -> (n, 6, P)`` the derivative of the wrench by each
    # parameter, in the order of ``parameters``.
    #
    # A case addresses them as ratios ``law.<name>`` (``[params]`` and
    # ``sensitivity.params`` / ``extra_params``), which multiply the current value exactly
    # as ``kv_*`` multiply the stiffness; the sensitivity layer assembles ``dg/dxi`` from
    # ``wrench_dparams`` in every engine, so a new law needs no change elsewhere.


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

    # Sensitivity parameters: ``parameters`` (class attribute, as for joint laws) names
    # ``mu`` and ``lambda`` (:data:`LAME_PARAMETERS`); their derivatives are
    # ``stress_dparams``. The values come from the case (``tissue.young_pa``, ``poisson``,
    # the ratios ``mu``, ``lambda`` and per region ``mu.<region>``, ``lambda.<region>``).
    #
    # Optional (not part of the protocol check): a closed-form element stiffness of linear
    # tetrahedra, ``element_stiffness(F, grad_N, volumes, mu, lam) -> (m, 3k, 3k)`` equal to
    # ``V G_aJ C_iJkL G_bL`` (local dof ``3a + i``), with F (m, 3, 3), grad_N (m, k, 3)
    # and volumes (m,); k = 4 for linear tets, 10 for a quadrature point of a quadratic tet.
    # A material that also sets ``element_stiffness_quadrature = True`` accepts a quadrature
    # axis, F (m, q, 3, 3), grad_N (m, q, k, 3), volumes (m, q) (weighted), and returns the
    # sum over the points, (m, 3k, 3k); ``Tet10Elements`` then passes its 4 points at once.
    # :class:`exutorso.mechanics.tissue.TetElements` and ``Tet10Elements`` use it when present and
    # otherwise contract ``tangent``.


@runtime_checkable
class LoadScenario(Plugin, Protocol):
    """Fixed (dead) external loads: a brace, a file, nothing.

    ``build`` receives a :class:`exutorso.mechanics.loads.LoadContext` (the subject, the bones and,
    when the model has soft tissue, the skin nodes with their outward normals and
    areas) and returns a :class:`exutorso.mechanics.loads.Loads`.
    """

    def build(self, context: Any) -> Any:
        """Return the loads of this scenario for the given model context."""

    # Sensitivity parameters: ``parameters: ClassVar[dict[str, dict]]`` (the fields of
    # :data:`PARAMETER_FIELDS`; ``{}`` for a scenario without any). When it is non-empty,
    # the scenario also gives
    #
    # ``param_values(self) -> dict[str, float]``: the instance's current values;
    # ``with_param_values(self, **values) -> LoadScenario``: a new instance with some changed;
    # ``loads_dparams(self, context, names) -> list[Loads]``: per name, the derivative of
    # the loads by the parameter's value, in the representation of ``build``: the same
    # ``bone`` and ``bone_point`` (the application points do not move with a parameter),
    # ``bone_force`` and ``node_force`` replaced by ``d/dtheta`` of the forces [N per unit].
    #
    # The derivative is exact (a closed form; for a load linear in its parameter, the
    # loads built at the value 1). A case addresses the parameters as ratios
    # ``load.<name>`` (``[params]``, ``sensitivity.params`` / ``extra_params``) that
    # multiply the current value; they are not in the grouped 20. Every engine assembles
    # their columns of ``dg/dxi = -d(f_ext)/dxi`` from ``loads_dparams`` with its own
    # generalized dead-load force, so a new scenario needs no change elsewhere.


@runtime_checkable
class SubjectSource(Plugin, Protocol):
    """Where the rest geometry of a subject comes from (synthetic, user meshes).

    ``parameters`` declares the subject's numeric geometric parameters (Cobb angle, axial
    rotation, envelope ...) with unit, default and valid range, each marked
    ``"differentiable": False``: the mesh, the joint frames and the skin change with them,
    so no ``df/dxi`` exists at a fixed mesh; studies sweep them instead (``exutorso
    study``). A subject read from files declares ``{}`` (its geometry is the files).
    """

    def build(self, base_dir: Any) -> Any:
        """Return an :class:`exutorso.geometry.subject.Subject`; relative paths resolve against ``base_dir``."""


@runtime_checkable
class EngineBackend(Plugin, Protocol):
    """A static equilibrium solver for a :class:`exutorso.model.Model`.

    ``parameters = {}``: an engine is a solver, not physics; its options (tolerances,
    linear solvers) change how an equilibrium is found, not which one, so none of them is a
    sensitivity parameter. The registry refuses a non-empty declaration.
    """

    def solve(self, model: Any, settings: Any) -> Any:
        """Return an :class:`exutorso.solvers.equilibrium.Equilibrium` for the model under its loads.

        ``Equilibrium.q`` is in the backend's own coordinates; ``Equilibrium.engine["gradient"]``
        holds the gradient of the potential (the residual) at the solution in the same
        coordinates.
        """

    def linearize(self, model: Any, equilibrium: Any, parameterisation: Any) -> Any:
        """Return an :class:`exutorso.solvers.linearization.Linearization` (tangent, ``dg/dxi`` and
        ``dz/dx`` on the backend's free coordinates) at an equilibrium it computed."""


@runtime_checkable
class SupportSet(Plugin, Protocol):
    """Which global degrees of freedom of which bones are fixed (the boundary conditions).

    Supports are coordinate constraints on a bone's global translation axes and on its
    rotation axes (``"x"``, ``"y"``, ``"z"``; X left, Y cranial, Z anterior). A rotation
    fixes no, two or three axes (two fixed axes leave an exact hinge about the third). A
    valid set removes every rigid motion of the whole skeleton (its constraints have
    rank 6 on the rigid motions); see :func:`exutorso.testing.check_support`.

    ``parameters = {}``: a support set is a set of kinematic constraints (which
    coordinates are fixed), with nothing continuous to differentiate by; its alternatives
    are compared as variants (``supports.variant``). The registry refuses a non-empty
    declaration.
    """

    def fixed(self, bone_names: list[str]) -> dict[str, dict[str, list[str]]]:
        """``{bone: {"translation": [axes], "rotation": [axes]}}`` for the bones it fixes."""
