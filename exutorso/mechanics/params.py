"""Parameter ratios ``xi`` and how they map to physical parameters.

Every physical parameter is ``k = xi * kbar`` with ``kbar`` its default (docs/theory.md,
"Joint law"). The paper groups the 368 parameters (61 joints x 6 stiffness + 2 Lame
constants) into 20 ratios:

* ``kv_x ... kv_gamma``: all intervertebral joints (thoracic and lumbar share a ratio but
  keep their own defaults), ``kr_*``: rib-vertebra, ``ks_*``: rib-sternum;
* ``mu``, ``lambda``: the Lame constants of the soft tissue.

Single joints, levels and regions are addressed with ``k.<selector>.<axis>`` keys, whose
ratio multiplies the group ratio (one line of a case's ``[params]`` table):

* ``<selector>``: a joint name (``T7-T8``, ``T5-rib_L5``), a joint type
  (``thoracic``, ``lumbar``, ``rib_vertebra``, ``rib_sternum``), a region
  (``intervertebral``, ``rib``, ``all``) or a spinal range ``<from>..<to>`` of
  vertebrae (or ``pelvis``), meaning every intervertebral joint between them
  (``T6..T10`` is T6-T7 ... T9-T10: a stiffer curve; ``L5..pelvis`` is L5-pelvis);
* ``<axis>``: one of ``x y z alpha beta gamma``, or ``translation``, ``rotation``,
  ``all``.

For example ``"k.T6..T10.all" = 1.5`` stiffens the apical curve, ``"k.T8-T9.beta" =
2.0`` one apical segment in axial rotation (``gamma`` is lateral bending; docs/theory.md, "Joint law"). The same keys may be sensitivity
parameters (``sensitivity.params``).

Plugins bring parameters of their own: a joint law's declared ``parameters`` are the
ratios ``law.<name>`` (for example ``law.asymmetry_alpha`` of the bilinear law), which
multiply the law's current value; they are not in the grouped 20 (the paper's default
set) and join a sensitivity analysis through ``sensitivity.extra_params``. So do the
Lame ratios of heterogeneous tissue regions, ``mu.<region>`` and ``lambda.<region>``
(:mod:`exutorso.mechanics.regions`), and the load scenario's declared parameters, the
ratios ``load.<name>`` (for example ``load.total_N`` of the pad brace: how accurately
must the brace force be known), which multiply the scenario's current value.

A :class:`Parameterisation` is a linear map from a parameter vector to the per-joint,
per-axis stiffness multipliers and the two Lame multipliers. The grouped one has the 20
names above; the ungrouped one has one ratio per joint and axis (``k.<joint>.<axis>``)
plus ``mu`` and ``lambda``; any subset of either can be selected. The same sensitivity
code serves all of them, since it only needs the map's matrix.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .joints import COMPONENTS, GROUP_PREFIX

LAW_PREFIX = "law."
LOAD_PREFIX = "load."
GROUPED = tuple(f"{g}_{c}" for g in ("kv", "kr", "ks") for c in COMPONENTS) + ("mu", "lambda")
TISSUE_PARAMS = ("mu", "lambda")


@dataclass
class Parameterisation:
    """A linear map from parameter ratios to model multipliers.

    names : (p,) parameter names
    B     : (n_joints * 6, p) sparse 0/1 matrix: d(joint multiplier[j, c]) / d xi, row 6*j + c
    T     : (2, p) dense 0/1 matrix: d(mu, lambda multipliers) / d xi
    law   : column -> name of the joint law's own parameter that the column's ratio multiplies
    region: column -> (tissue region, 'mu' or 'lambda') whose Lame scale the ratio multiplies
    load  : column -> name of the load scenario's parameter that the column's ratio multiplies
    """

    names: list[str]
    B: sp.csr_matrix
    T: np.ndarray
    law: dict[int, str] = field(default_factory=dict)
    region: dict[int, tuple[str, str]] = field(default_factory=dict)
    load: dict[int, str] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.names)


def group_of(joint_type: str, component: str) -> str:
    return f"{GROUP_PREFIX[joint_type]}_{component}"


AXIS_GROUPS = {"translation": (0, 1, 2), "rotation": (3, 4, 5), "all": (0, 1, 2, 3, 4, 5)}
REGIONS = {"intervertebral": ("thoracic", "lumbar"), "rib": ("rib_vertebra", "rib_sternum"),
           "all": ("thoracic", "lumbar", "rib_vertebra", "rib_sternum")}
SPINE = tuple(f"T{i}" for i in range(1, 13)) + tuple(f"L{i}" for i in range(1, 6)) + ("pelvis",)
SELECTOR_HELP = ("'k.<selector>.<axis>' with a selector = a joint of this model, a joint type "
                 "(thoracic, lumbar, rib_vertebra, rib_sternum), a region (intervertebral, rib, all) or a spinal "
                 "range such as T6..T10, and an axis in x, y, z, alpha, beta, gamma, translation, rotation, all")


def _spinal_range(sel: str, joint_names: list[str]) -> list[int] | None:
    a, _, b = sel.partition("..")
    if a not in SPINE or b not in SPINE or SPINE.index(a) >= SPINE.index(b):
        return None
    levels = SPINE[SPINE.index(a): SPINE.index(b) + 1]
    names = {f"{u}-{lo}" for u, lo in zip(levels[:-1], levels[1:])}
    return [j for j, n in enumerate(joint_names) if n in names]


def select(key: str, joint_names: list[str], joint_types: list[str]) -> list[tuple[int, int]]:
    """``[(joint, component)]`` that a ``k.<selector>.<axis>`` key multiplies.

    Raises ``KeyError`` naming the key and what is valid.
    """
    parts = key.split(".", 1)
    sel, _, axis = parts[1].rpartition(".") if len(parts) == 2 else ("", "", "")
    if parts[0] != "k" or not sel:
        raise KeyError(f"parameter {key!r}: ungrouped ratios are {SELECTOR_HELP}")
    if axis in COMPONENTS:
        comps: tuple[int, ...] = (COMPONENTS.index(axis),)
    elif axis in AXIS_GROUPS:
        comps = AXIS_GROUPS[axis]
    else:
        raise KeyError(f"parameter {key!r}: unknown axis {axis!r}; {SELECTOR_HELP}")
    if sel in joint_names:
        joints = [joint_names.index(sel)]
    elif sel in GROUP_PREFIX or sel in REGIONS:
        types = REGIONS.get(sel, (sel,))
        joints = [j for j, t in enumerate(joint_types) if t in types]
    elif ".." in sel:
        joints = _spinal_range(sel, joint_names)
        if joints is None:
            raise KeyError(f"parameter {key!r}: {sel!r} is not a spinal range from a cranial to a caudal level "
                           f"of {list(SPINE)}")
    else:
        raise KeyError(f"parameter {key!r}: {sel!r} selects no joint of this model; {SELECTOR_HELP}")
    return [(j, c) for j in joints for c in comps]


def joint_ratio_matrix(params: dict[str, float], joint_names: list[str], joint_types: list[str]) -> np.ndarray:
    """``(n_joints, 6)`` stiffness multipliers from a ratio dictionary.

    Keys: the 20 grouped names (applied to every joint of the group) and, optionally,
    ``k.<selector>.<axis>`` ratios of joints, levels and regions (see the module
    docstring), which multiply the group ratio.
    Unknown keys raise ``KeyError`` naming the key and what is valid.
    """
    m = np.ones((len(joint_names), 6))
    for key, val in params.items():
        if key in GROUPED:
            if key in TISSUE_PARAMS:
                continue
            pre, comp = key.split("_", 1)
            c = COMPONENTS.index(comp)
            for j, t in enumerate(joint_types):
                if GROUP_PREFIX[t] == pre:
                    m[j, c] *= val
        elif key.startswith("k."):
            for j, c in select(key, joint_names, joint_types):
                m[j, c] *= val
        elif key.startswith((LAW_PREFIX, LOAD_PREFIX, "mu.", "lambda.")):
            continue  # the joint law's and the load's own parameters (law_values, load_values), tissue regions
        else:
            raise KeyError(f"unknown parameter ratio {key!r}; valid: {list(GROUPED)} or {SELECTOR_HELP}")
    return m


def _plugin_values(obj, params: dict[str, float], prefix: str, what: str) -> dict[str, float]:
    given = {k[len(prefix):]: v for k, v in params.items() if k.startswith(prefix)}
    if not given:
        return {}
    declared = getattr(obj, "parameters", None) or {}
    unknown = sorted(set(given) - set(declared))
    if unknown:
        raise KeyError(f"parameters {[prefix + u for u in unknown]}: {what} {type(obj).name!r} declares "
                       f"{[prefix + d for d in declared] or 'no parameters'}")
    cur = obj.param_values()
    out = {}
    for name, ratio in given.items():
        value = ratio * cur[name]
        lo, hi = declared[name]["range"]
        if not lo <= value <= hi:
            raise KeyError(f"parameter {prefix + name} = {ratio} gives {value}, outside the valid range "
                           f"[{lo}, {hi}] [{declared[name]['unit']}] of {what} {type(obj).name!r}")
        out[name] = value
    return out


def law_values(law, params: dict[str, float]) -> dict[str, float]:
    """The joint law's own parameter values with the ``law.<name>`` ratios of ``params``
    applied to ``law``'s current values; unknown names raise ``KeyError``."""
    return _plugin_values(law, params, LAW_PREFIX, "joint law")


def load_values(scenario, params: dict[str, float]) -> dict[str, float]:
    """The load scenario's parameter values with the ``load.<name>`` ratios of ``params``
    applied to ``scenario``'s current values; unknown names raise ``KeyError``."""
    return _plugin_values(scenario, params, LOAD_PREFIX, "load scenario")


def with_load_values(scenario, params: dict[str, float]):
    """``scenario`` with the ``load.<name>`` ratios of ``params`` applied (itself when there are none)."""
    lv = load_values(scenario, params)
    return scenario.with_param_values(**lv) if lv else scenario


def ungrouped_names(joint_names: list[str]) -> list[str]:
    return [f"k.{j}.{c}" for j in joint_names for c in COMPONENTS] + list(TISSUE_PARAMS)


def parameterisation(
    joint_names: list[str], joint_types: list[str], mode: str = "grouped", subset: list[str] | None = None,
    law_params: list[str] | tuple[str, ...] = (), extra: list[str] | None = None,
    regions: list[str] | tuple[str, ...] = (), load_params: list[str] | tuple[str, ...] = (),
) -> Parameterisation:
    """Build the grouped (20) or ungrouped (6 per joint + 2) parameterisation, optionally a subset.

    The subset may also name ``k.<selector>.<axis>`` keys outside the mode's set (a level,
    a region) and ``law.<name>`` ratios of the joint law's own parameters (``law_params``
    are the names the law declares); each is one more parameter, appended in the order
    given, as are the names of ``extra``; and ``mu.<r>``, ``lambda.<r>`` of the tissue
    ``regions``, and ``load.<name>`` ratios of the load scenario's parameters
    (``load_params``: the names it declares).
    """
    nj = len(joint_names)
    if mode == "grouped":
        names = list(GROUPED)
    elif mode == "ungrouped":
        names = ungrouped_names(joint_names)
    else:
        raise ValueError(f"parameterisation mode {mode!r}; valid: 'grouped', 'ungrouped'")
    law_names = [LAW_PREFIX + n for n in law_params]
    region_names = [f"{w}.{r}" for r in regions for w in TISSUE_PARAMS]
    load_names = [LOAD_PREFIX + n for n in load_params]

    def _extra(items: list[str]) -> list[str]:
        out = [s for s in items if s not in names and (s.startswith("k.") or s.startswith(LAW_PREFIX)
                                                       or s in region_names or s in load_names)]
        unknown = [s for s in items if s not in names and s not in out]
        if unknown:
            raise ValueError(f"parameters {unknown} are not in the {mode} set; valid: {names}, {SELECTOR_HELP}, "
                             f"the joint law's {law_names or 'parameters (it declares none)'}, the tissue "
                             f"regions' {region_names or 'ratios (the tissue has no regions)'}, or the load "
                             f"scenario's {load_names or 'parameters (it declares none)'}")
        for s_ in out:
            if s_ in region_names or s_ in load_names:
                continue
            if s_.startswith(LAW_PREFIX):
                if s_ not in law_names:
                    raise ValueError(f"parameter {s_!r}: the joint law declares {law_names or 'no parameters'}")
                continue
            try:
                select(s_, joint_names, joint_types)
            except KeyError as exc:
                raise ValueError(exc.args[0]) from None
        return out

    if subset is not None:
        more = _extra(subset)
        names = [n for n in names if n in set(subset)] + list(dict.fromkeys(more))
    if extra:
        names += [n for n in dict.fromkeys(_extra(extra)) if n not in names]
    rows, cols = [], []
    T = np.zeros((2, len(names)))
    law: dict[int, str] = {}
    region: dict[int, tuple[str, str]] = {}
    load: dict[int, str] = {}
    for p, name in enumerate(names):
        if name.startswith(LAW_PREFIX):
            law[p] = name[len(LAW_PREFIX):]
        elif name in load_names:
            load[p] = name[len(LOAD_PREFIX):]
        elif name in region_names:
            w, r = name.split(".", 1)
            region[p] = (r, w)
        elif name in TISSUE_PARAMS:
            T[TISSUE_PARAMS.index(name), p] = 1.0
        elif name.startswith("k."):
            for j, c in select(name, joint_names, joint_types):
                rows.append(6 * j + c), cols.append(p)
        elif mode == "grouped":
            pre, comp = name.split("_", 1)
            c = COMPONENTS.index(comp)
            for j, t in enumerate(joint_types):
                if GROUP_PREFIX[t] == pre:
                    rows.append(6 * j + c), cols.append(p)
    B = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(6 * nj, len(names)))
    return Parameterisation(names=names, B=B, T=T, law=law, region=region, load=load)
