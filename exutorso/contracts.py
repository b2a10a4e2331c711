"""The contract of every plugin kind, in one place.

A plugin is a class. The registry (:mod:`exutorso.registry`) finds it by name in the
entry-point group ``exutorso.<kind>``, checks it against the protocol below and
instantiates it with the options of the case file, validated against the class's
``options`` schema (:class:`Option`: type, allowed values, range; unknown option keys are
errors). The same schema fills in the defaults, is printed by ``exutorso plugins NAME`` and
makes the option reference of the documentation (docs/plugins-reference.md).

Conventions shared by all kinds (see also docs/index.md, "Conventions"):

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

import copy
import inspect
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from .validation import closest

KINDS = ("joint_law", "material", "load", "engine", "subject", "support")

#: The fields of every declared parameter (``parameters = {name: {field: value}}``), each
#: required: ``unit`` (str), ``default`` (number), ``range`` ([low, high], low <= default <=
#: high), ``description`` (str). Optional: ``differentiable`` (bool, default True): False
#: for parameters without a derivative (subject geometry), which studies sweep instead.
PARAMETER_FIELDS = ("unit", "default", "range", "description")


# ----------------------------------------------------------------------------- options
def _num(v: float) -> str:
    return f"{v:g}"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: how :meth:`Option.valid` names the value type of an option: (one, several)
_NOUNS = {bool: ("true or false", "booleans"), int: ("an integer", "integers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


@dataclass(frozen=True)
class Option:
    """One option of a plugin, declared once: its default and what is valid.

    ``default`` is the value a case file gets when it does not set the option; its type is
    the type accepted (``float`` accepts an ``int``, a ``bool`` is no number, a ``list``
    default takes lists whose items have the type of its items). ``None`` as the default
    means "unset" (the plugin chooses); it is always accepted, and ``type`` then says what
    else is (``None``: anything).

    ``description`` says what the option is (the documentation and the error messages show
    it), ``unit`` the unit of a number (``"N"``, ``"m"``, ``"deg"``; ``""`` for none).
    ``choices`` lists the values allowed; ``range = (low, high)`` bounds a number (each item
    of a list of numbers), ``None`` for an open side, and ``bounds`` says which ends belong
    to it (``"[]"`` both, ``"()"`` neither, ``"[)"``, ``"(]"``); a number with a range must
    be finite. ``length`` is the length of a list, exact or ``(least, most)`` (``most``
    ``None`` for no limit); ``item`` the type of the items of a list whose default is
    empty.

    What the schema cannot say (a relation between two options, a value that depends on
    the model) the plugin checks itself, in ``__init__`` or :meth:`Configurable.configure`.
    """

    default: Any
    description: str = ""
    unit: str = ""
    choices: tuple | None = None
    range: tuple[float | None, float | None] | None = None
    bounds: str = "[]"
    length: int | tuple[int, int | None] | None = None
    type: type | None = None
    item: type | None = None

    def __post_init__(self) -> None:
        if self.choices is not None:
            object.__setattr__(self, "choices", tuple(self.choices))
        if self.range is not None:
            object.__setattr__(self, "range", tuple(self.range))

    @classmethod
    def from_default(cls, default: Any) -> "Option":
        """The option of a plain default (a plugin that declares ``options = {key: default}``):
        the type of the default is checked, the items of a list are the plugin's to check."""
        return cls(default, item=object if isinstance(default, list) else None)

    # ------------------------------------------------------------------ types
    def value_type(self) -> type | None:
        """The type a value must have (``None``: any); ``float`` stands for a number."""
        if self.type is not None:
            return self.type
        d = self.default
        for t in (bool, int, float, str, list):
            if isinstance(d, t):
                return t
        return None if d is None else type(d)

    def item_type(self) -> type | None:
        """The type of the items of a list option (``None``: any)."""
        if self.item is not None:
            return self.item
        items = self.default if isinstance(self.default, (list, tuple)) else []
        for t in (bool, int, float, str):
            if items and all(isinstance(v, t) for v in items):
                return t
        if items and all(_is_number(v) for v in items):
            return float
        return None

    @staticmethod
    def _type_ok(t: type | None, v: Any) -> bool:
        if t is None:
            return True
        if t is bool:
            return isinstance(v, bool)
        if t is float:
            return _is_number(v)
        if t is int:
            return isinstance(v, int) and not isinstance(v, bool)
        return isinstance(v, t)

    # ------------------------------------------------------------------ checks
    def _in_range(self, v: Any) -> bool:
        lo, hi = self.range
        if not (_is_number(v) and math.isfinite(v)):
            return False
        left = lo is None or (v >= lo if self.bounds[0] == "[" else v > lo)
        right = hi is None or (v <= hi if self.bounds[1] == "]" else v < hi)
        return left and right

    def _range_text(self) -> str:
        lo, hi = self.range
        if lo is not None and hi is not None:
            return f"in {self.bounds[0]}{_num(lo)}, {_num(hi)}{self.bounds[1]}"
        if lo is not None:
            return (">= " if self.bounds[0] == "[" else "> ") + _num(lo)
        return ("<= " if self.bounds[1] == "]" else "< ") + _num(hi)

    def _length_text(self) -> str:
        n = self.length
        if n is None:
            return ""
        if isinstance(n, int):
            return f"{n} "
        lo, hi = n
        if hi is None:
            return "non-empty " if lo == 1 else f"at least {lo} "
        return f"{lo} to {hi} "

    def _length_ok(self, v: list) -> bool:
        n = self.length
        if n is None:
            return True
        if isinstance(n, int):
            return len(v) == n
        lo, hi = n
        return len(v) >= lo and (hi is None or len(v) <= hi)

    def valid(self) -> str:
        """What is valid, in words: ``"a number >= 0"``, ``"'coronal', 'support'"``,
        ``"a list of 3 numbers, each >= 0"``."""
        t = self.value_type()
        if t is list:
            it = self.item_type()
            nouns = _NOUNS.get(it, ("a value", "values"))[1]
            n = self._length_text()
            text = f"a {n}list of {nouns}" if n == "non-empty " else f"a list of {n}{nouns}"
            cond = []
            if self.choices is not None:
                cond.append("each one of " + ", ".join(repr(c) for c in self.choices))
            if self.range is not None:
                cond.append("each " + self._range_text())
            return ", ".join([text] + cond)
        if self.choices is not None:
            return ", ".join(repr(c) for c in self.choices)
        noun = _NOUNS.get(t, (f"a {t.__name__}" if t is not None else "see the description",))[0]
        return noun + (" " + self._range_text() if self.range is not None else "")

    def problem(self, value: Any) -> str | None:
        """``None`` if ``value`` is valid, else what is wrong: ``"must be a number >= 0"``,
        or ``"; valid: 'a', 'b'"`` for a value that is not one of the choices."""
        if value is None and self.default is None:
            return None
        t = self.value_type()
        if t is list:
            if not isinstance(value, (list, tuple)):  # a tuple from Python; a case file gives lists
                return f"must be {self.valid()}"
            it = self.item_type()
            if (not self._length_ok(value) or not all(self._type_ok(it, v) for v in value)
                    or (self.choices is not None and any(v not in self.choices for v in value))
                    or (self.range is not None and not all(self._in_range(v) for v in value))):
                return f"must be {self.valid()}"
            return None
        if self.choices is not None:
            if isinstance(value, bool) != isinstance(self.default, bool) or value not in self.choices:
                return "; valid: " + ", ".join(repr(c) for c in self.choices)
            return None
        if not self._type_ok(t, value) or (self.range is not None and not self._in_range(value)):
            return f"must be {self.valid()}"
        return None

    def type_problem(self, value: Any) -> str | None:
        """What is wrong with the type of ``value`` alone, judged by the type of the default
        (``None`` if it is right; a ``None`` default takes anything): the check a case file's
        options get when the case is read (:meth:`problem`, every check, when the plugin is
        made)."""
        d = self.default
        if d is None:
            return None
        if isinstance(d, bool):
            ok = isinstance(value, bool)
        elif isinstance(d, float):
            ok = _is_number(value)
        elif isinstance(d, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, type(d))
        if ok:
            return None
        return "; valid: " + ", ".join(repr(c) for c in self.choices) if self.choices is not None else \
            f"must be {self.valid()}"

    def declaration_problem(self) -> str | None:
        """What is wrong with the declaration itself (``None``: nothing): the fields' types,
        and the default valid under its own schema."""
        if not isinstance(self.description, str) or not isinstance(self.unit, str):
            return "description and unit must be strings"
        if len(self.bounds) != 2 or self.bounds[0] not in "[(" or self.bounds[1] not in ")]":
            return f"bounds = {self.bounds!r} must be one of '[]', '()', '[)', '(]'"
        if self.range is not None:
            if len(self.range) != 2 or self.range == (None, None) or not all(
                    r is None or (_is_number(r) and math.isfinite(r)) for r in self.range):
                return f"range = {self.range!r} must be (low, high), finite numbers or None for an open side"
            if None not in self.range and self.range[0] > self.range[1]:
                return f"range = {self.range!r} has low > high"
        why = self.problem(self.default)
        if why is not None:
            return f"its default {self.default!r} {why.lstrip('; ')}"
        return None

    # ------------------------------------------------------------------ views
    def parameter(self, **fields: Any) -> dict[str, Any]:
        """The declaration of a sensitivity parameter (:data:`PARAMETER_FIELDS`) that is this
        option: its unit, default, range and description, each of which ``fields`` may
        replace (a parameter's range is closed and finite: give one when the option's is
        open), plus ``differentiable``."""
        lo, hi = fields.pop("range", self.range)
        out = {"unit": fields.pop("unit", self.unit or "-"), "default": float(self.default),
               "range": [float(lo), float(hi)], "description": fields.pop("description", self.description)}
        return out | fields

    def spec(self) -> dict[str, Any]:
        """A JSON-ready view: ``default``, ``unit``, ``description``, ``valid`` (in words) and the
        declared ``choices``, ``range``, ``bounds``, ``length``."""
        out = {"default": copy.deepcopy(self.default), "unit": self.unit, "description": self.description,
               "valid": self.valid()}
        if self.choices is not None:
            out["choices"] = list(self.choices)
        if self.range is not None:
            out["range"] = list(self.range)
            out["bounds"] = self.bounds
        if self.length is not None:
            out["length"] = self.length if isinstance(self.length, int) else list(self.length)
        return out


class OptionError(ValueError):
    """An option value its schema refuses. ``key``, ``value``, ``problem`` (what is wrong,
    from :meth:`Option.problem`), ``option`` and ``owner`` (``"load plugin 'bone_pads'"``)
    let the registry say it with the case file's key."""

    def __init__(self, owner: str, key: str, value: Any, option: Option, problem: str):
        self.owner, self.key, self.value, self.option, self.problem = owner, key, value, option, problem
        super().__init__(self.message(f"option {key}"))

    def message(self, subject: str) -> str:
        """``"<subject> = <value> <problem> (<owner>: <description> [<unit>])"``."""
        about = " ".join(p for p in (self.option.description, f"[{self.option.unit}]" if self.option.unit else "") if p)
        sep = "" if self.problem.startswith(";") else " "
        return f"{subject} = {self.value!r}{sep}{self.problem} ({self.owner}{': ' + about if about else ''})"


def option_schema(cls: type) -> dict[str, Option]:
    """A plugin class's options as :class:`Option` s (a plain default ``{key: value}`` becomes
    ``Option(value)``)."""
    return {k: v if isinstance(v, Option) else Option.from_default(v) for k, v in cls.options.items()}


def option_defaults(cls: type) -> dict[str, Any]:
    """``{key: default}`` of a plugin class's options (copies: a list default is never shared)."""
    return {k: copy.deepcopy(o.default) for k, o in option_schema(cls).items()}


def owner(cls: type) -> str:
    """``"load plugin 'bone_pads'"``: how messages name a plugin class."""
    kind = getattr(cls, "kind", None)
    return f"{kind + ' ' if kind else ''}plugin {getattr(cls, 'name', cls.__name__)!r}"


def check_option(cls: type, key: str, value: Any, option: Option | None = None) -> None:
    """Raise :class:`OptionError` if the schema of ``cls`` refuses ``value`` for ``key``."""
    option = option or option_schema(cls)[key]
    why = option.problem(value)
    if why is not None:
        raise OptionError(owner(cls), key, value, option, why)


def resolve(cls: type, given: dict[str, Any]) -> dict[str, Any]:
    """Every option of ``cls``: its defaults updated with ``given``, each value checked
    against the schema. Unknown keys raise :class:`ValueError`, refused values
    :class:`OptionError`."""
    schema = option_schema(cls)
    unknown = sorted(set(given) - set(schema))
    if unknown:
        raise ValueError(f"{owner(cls)}: unknown option(s) {unknown}"
                         f"{closest(unknown[0], schema) if len(unknown) == 1 else ''}; valid: {sorted(schema) or 'none'}")
    out = {k: copy.deepcopy(o.default) for k, o in schema.items()}
    for key, value in given.items():
        check_option(cls, key, value, schema[key])
        out[key] = value
    return out


class Configurable:
    """Optional base class of a plugin whose options are an :class:`Option` schema.

    ``__init__(**options)`` checks the given options against the schema (unknown keys,
    type, choices, range), fills in the defaults and hands every option to
    :meth:`configure`, so a plugin declares each option once (``options``) and writes only
    what it makes of them::

        class BonePads(Configurable):
            options = {"total_N": Option(250.0, "total brace force", unit="N", range=(0, None))}

            def configure(self, total_N):
                self.total = float(total_N)

    The registry checks when it loads the plugin that ``configure`` takes every option.
    Constructed directly (``BonePads(total_N=100.0)``) or by the registry from a case file,
    a plugin gets the same checks.
    """

    options: ClassVar[dict[str, Option]] = {}

    def __init__(self, **options: Any) -> None:
        self.configure(**resolve(type(self), options))

    def configure(self, **options: Any) -> None:
        """Keep what the plugin needs of its (checked, complete) options; check what the
        schema cannot say (raise :class:`ValueError` naming the option)."""


def configure_problem(cls: type) -> str | None:
    """What is wrong with a :class:`Configurable` plugin's ``configure`` signature (``None``:
    nothing): it must take every option of the schema by name."""
    if not (isinstance(cls, type) and issubclass(cls, Configurable)):
        return None
    sig = inspect.signature(cls.configure)
    try:
        sig.bind(None, **{k: None for k in cls.options})
    except TypeError as exc:
        return f"configure{sig} does not take its options {sorted(cls.options)}: {exc}"
    return None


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
    ``options`` maps each accepted option to its :class:`Option` (default, description,
    unit and what is valid). A plain default in its place (``{"factor": 0.9}``, the older
    form, still accepted) is an :class:`Option` with only a default: the type of the
    default is the type accepted (``None`` means "any", float accepts int).

    The registry instantiates the class with every option (the case's values, the defaults
    for the rest), each checked against its schema. A plugin derived from
    :class:`Configurable` gets the same checks when it is constructed directly and
    receives the options in :meth:`Configurable.configure`; any other plugin receives them
    as keyword arguments of ``__init__``.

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
