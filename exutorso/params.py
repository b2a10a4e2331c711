"""Parameter ratios ``xi`` and how they map to physical parameters.

Every physical parameter is ``k = xi * kbar`` with ``kbar`` its default (METHOD.md
section 1). The paper groups the 368 parameters (61 joints x 6 stiffness + 2 Lame
constants) into 20 ratios (section 8):

* ``kv_x ... kv_gamma``: all intervertebral joints (thoracic and lumbar share a ratio but
  keep their own defaults), ``kr_*``: rib-vertebra, ``ks_*``: rib-sternum;
* ``mu``, ``lambda``: the Lame constants of the soft tissue.

A :class:`Parameterisation` is a linear map from a parameter vector to the per-joint,
per-axis stiffness multipliers and the two Lame multipliers. The grouped one has the 20
names above; the ungrouped one has one ratio per joint and axis (``k.<joint>.<axis>``)
plus ``mu`` and ``lambda``; any subset of either can be selected. The same sensitivity
code serves all of them, since it only needs the map's matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .joints import COMPONENTS, GROUP_PREFIX

GROUPED = tuple(f"{g}_{c}" for g in ("kv", "kr", "ks") for c in COMPONENTS) + ("mu", "lambda")
TISSUE_PARAMS = ("mu", "lambda")


@dataclass
class Parameterisation:
    """A linear map from parameter ratios to model multipliers.

    names : (p,) parameter names
    B     : (n_joints * 6, p) sparse 0/1 matrix: d(joint multiplier[j, c]) / d xi, row 6*j + c
    T     : (2, p) dense 0/1 matrix: d(mu, lambda multipliers) / d xi
    """

    names: list[str]
    B: sp.csr_matrix
    T: np.ndarray

    @property
    def n(self) -> int:
        return len(self.names)


def group_of(joint_type: str, component: str) -> str:
    return f"{GROUP_PREFIX[joint_type]}_{component}"


def joint_ratio_matrix(params: dict[str, float], joint_names: list[str], joint_types: list[str]) -> np.ndarray:
    """``(n_joints, 6)`` stiffness multipliers from a ratio dictionary.

    Keys: the 20 grouped names (applied to every joint of the group) and, optionally,
    ungrouped ``k.<joint>.<axis>`` ratios, which multiply the group ratio.
    Unknown keys raise ``KeyError`` naming the key and what is valid.
    """
    jidx = {n: i for i, n in enumerate(joint_names)}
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
            parts = key.split(".")
            if len(parts) != 3 or parts[1] not in jidx or parts[2] not in COMPONENTS:
                raise KeyError(
                    f"parameter {key!r}: ungrouped ratios are 'k.<joint>.<axis>' with a joint of "
                    f"this model and an axis in {COMPONENTS}"
                )
            m[jidx[parts[1]], COMPONENTS.index(parts[2])] *= val
        else:
            raise KeyError(f"unknown parameter ratio {key!r}; valid: {list(GROUPED)} or 'k.<joint>.<axis>'")
    return m


def ungrouped_names(joint_names: list[str]) -> list[str]:
    return [f"k.{j}.{c}" for j in joint_names for c in COMPONENTS] + list(TISSUE_PARAMS)


def parameterisation(
    joint_names: list[str], joint_types: list[str], mode: str = "grouped", subset: list[str] | None = None
) -> Parameterisation:
    """Build the grouped (20) or ungrouped (6 per joint + 2) parameterisation, optionally a subset."""
    nj = len(joint_names)
    if mode == "grouped":
        names = list(GROUPED)
    elif mode == "ungrouped":
        names = ungrouped_names(joint_names)
    else:
        raise ValueError(f"parameterisation mode {mode!r}; valid: 'grouped', 'ungrouped'")
    if subset is not None:
        unknown = [s for s in subset if s not in names]
        if unknown:
            raise ValueError(f"parameters {unknown} are not in the {mode} set; valid: {names}")
        names = [n for n in names if n in set(subset)]
    rows, cols = [], []
    T = np.zeros((2, len(names)))
    for p, name in enumerate(names):
        if name in TISSUE_PARAMS:
            T[TISSUE_PARAMS.index(name), p] = 1.0
        elif mode == "grouped":
            pre, comp = name.split("_", 1)
            c = COMPONENTS.index(comp)
            for j, t in enumerate(joint_types):
                if GROUP_PREFIX[t] == pre:
                    rows.append(6 * j + c), cols.append(p)
        else:
            _, jn, comp = name.split(".")
            rows.append(6 * joint_names.index(jn) + COMPONENTS.index(comp)), cols.append(p)
    B = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(6 * nj, len(names)))
    return Parameterisation(names=names, B=B, T=T)
