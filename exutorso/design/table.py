"""The ``[design]`` table of a case: its keys, defaults and validation, and the design
variables each brace scenario has. Reading a case needs this and nothing else of the
design package (docs/theory.md, "Brace design")."""

from __future__ import annotations

import copy
import math
from typing import Any

from ..errors import CaseError
from ..mechanics.skin_pressure import DEFAULT_PATCH_AREA_CM2
from ..validation import closest

#: Default limit of the skin patch pressure [kPa] (the measured in-brace pressures it is
#: chosen from: docs/theory.md, "Skin pressure field and patch measure").
DEFAULT_PRESSURE_LIMIT_KPA = 30.0

OBJECTIVES = ("cobb", "apical_rotation", "score", "sagittal")
SPINE_MEASURES = ("cobb", "apical_rotation", "kyphosis", "lordosis")
#: every spinal measure (the fixed-ends Cobb angle reported beside the one the design uses)
SPINE_ALL = (*SPINE_MEASURES, "cobb_fixed_ends")
SCENARIOS = ("three_point_brace", "contact_brace")

#: The ``[design]`` table: key -> default.
DEFAULTS: dict[str, Any] = {
    "objective": "cobb",
    "cobb": "soft_max",
    "cobb_rho_per_deg": 2.0,
    "weights": {"cobb": 1.0, "apical_rotation": 0.5, "kyphosis": 0.25, "lordosis": 0.25},
    "sagittal_scale_deg": 5.0,
    "budget_N": 250.0,
    "pressure_limit_kPa": DEFAULT_PRESSURE_LIMIT_KPA,
    "pressure_patch_cm2": DEFAULT_PATCH_AREA_CM2,
    "ks_rho_per_kPa": 1.0,
    "sagittal_tolerance_deg": 5.0,
    "max_shell_slope": 1.0,
    "method": "SLSQP",
    "max_iterations": 20,
    "max_solves": 30,
    "starts": 1,
    "seed": 0,
    "rerun_attempts": 3,
    "put_on_check": True,
    "tolerance": 1e-4,
    "fd_rel_step": 1e-3,
    "variables": {},
}

#: Straps a design may tension one by one (``strap_tensions_N[i]``, i < the brace's straps).
MAX_STRAPS = 6

#: Design variables per scenario: option key (``key[i]`` an element of a list option) -> kind.
VARIABLE_KINDS: dict[str, dict[str, str]] = {
    "three_point_brace": {
        "main_offset": "level", "upper_level": "level", "lower_level": "level",
        "main_angle_deg": "angle", "upper_angle_deg": "angle", "lower_angle_deg": "angle",
        **{f"{p}_size_m[{i}]": "size" for p in ("main", "upper", "lower") for i in (0, 1)},
        **{f"ratio[{i}]": "share" for i in range(3)},
        "total_N": "force",
    },
    "contact_brace": {
        "main_offset": "level", "upper_level": "level", "lower_level": "level",
        "main_angle_deg": "angle", "upper_angle_deg": "angle", "lower_angle_deg": "angle",
        **{f"{p}_size_m[{i}]": "size" for p in ("main", "upper", "lower") for i in (0, 1)},
        **{f"{p}_depth_m": "depth" for p in ("main", "upper", "lower")},
        **{f"{p}_relief_depth_m": "relief" for p in ("main", "upper", "lower")},
        **{f"{p}_plateau": "plateau" for p in ("main", "upper", "lower")},
        "derotation_level": "level", "derotation_angle_deg": "angle",
        **{f"derotation_size_m[{i}]": "size" for i in (0, 1)},
        "derotation_depth_m": "optional_depth", "derotation_plateau": "plateau",
        "trim_levels[0]": "trim", "trim_levels[1]": "trim",
        "strap_tension_N": "force",
        **{f"strap_tensions_N[{i}]": "strap" for i in range(MAX_STRAPS)},
    },
}

#: Variables of a case without ``design.variables``.
DEFAULT_VARIABLES = {
    "three_point_brace": ["main_offset", "main_angle_deg", "upper_level", "lower_level", "ratio[1]", "total_N"],
    # the variables whose gradient at the default brace moves the Cobb angle or the patch
    # pressure most at the fixed total force (docs/design.md, "Which variables matter")
    "contact_brace": ["main_offset", "main_angle_deg", "main_depth_m", "main_size_m[0]", "main_size_m[1]",
                      "main_relief_depth_m", "upper_level", "upper_depth_m", "lower_level", "lower_depth_m",
                      "lower_relief_depth_m", "strap_tension_N"],
}


class DesignError(CaseError):
    """An invalid ``[design]`` table or design run."""

def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate_table(table: dict[str, Any], scenario: str, where: str) -> dict[str, Any]:
    """The ``[design]`` table with every default filled in; :class:`DesignError` naming the
    file, the key and what would be valid otherwise."""
    if not isinstance(table, dict):
        raise DesignError(f"{where}: design must be a table")
    for k in table:
        if k not in DEFAULTS:
            raise DesignError(f"{where}: unknown key design.{k}{closest(k, DEFAULTS)}; valid keys: {sorted(DEFAULTS)}")
    out = copy.deepcopy(DEFAULTS)
    for k, v in table.items():
        if k in ("weights", "variables"):
            if not isinstance(v, dict):
                raise DesignError(f"{where}: design.{k} must be a table")
            out[k] = dict(out[k]) | dict(v) if k == "weights" else dict(v)
        else:
            out[k] = v
    if out["objective"] not in OBJECTIVES:
        raise DesignError(f"{where}: design.objective = {out['objective']!r}; valid: "
                          + ", ".join(repr(o) for o in OBJECTIVES))
    for k, v in out["weights"].items():
        if k not in SPINE_MEASURES:
            raise DesignError(f"{where}: unknown weight design.weights.{k}{closest(k, SPINE_MEASURES)}; valid: "
                              f"{list(SPINE_MEASURES)}")
        if not _num(v) or v < 0:
            raise DesignError(f"{where}: design.weights.{k} = {v!r} must be a number >= 0")
    positive = ("sagittal_scale_deg", "budget_N", "pressure_limit_kPa", "pressure_patch_cm2", "ks_rho_per_kPa",
                "tolerance", "max_shell_slope")
    for k in positive:
        if not _num(out[k]) or out[k] <= 0:
            raise DesignError(f"{where}: design.{k} = {out[k]!r} must be a number > 0")
    if not _num(out["sagittal_tolerance_deg"]) or out["sagittal_tolerance_deg"] < 0:
        raise DesignError(f"{where}: design.sagittal_tolerance_deg = {out['sagittal_tolerance_deg']!r} must be "
                          ">= 0 (0: no sagittal constraints)")
    if not _num(out["fd_rel_step"]) or not 0 < out["fd_rel_step"] < 0.1:
        raise DesignError(f"{where}: design.fd_rel_step = {out['fd_rel_step']!r} must be in (0, 0.1) "
                          "(a fraction of each variable's range)")
    if out["cobb"] not in ("soft_max", "fixed_ends"):
        raise DesignError(f"{where}: design.cobb = {out['cobb']!r}; valid: 'soft_max' (a smooth maximum over all "
                          "pairs of vertebrae), 'fixed_ends' (between the end vertebrae of the rest state)")
    if not _num(out["cobb_rho_per_deg"]) or out["cobb_rho_per_deg"] <= 0:
        raise DesignError(f"{where}: design.cobb_rho_per_deg = {out['cobb_rho_per_deg']!r} must be a number > 0")
    out["cobb_rho_per_deg"] = float(out["cobb_rho_per_deg"])
    if not isinstance(out["put_on_check"], bool):
        raise DesignError(f"{where}: design.put_on_check = {out['put_on_check']!r} must be true or false")
    if out["method"] not in ("SLSQP", "trust-constr"):
        raise DesignError(f"{where}: design.method = {out['method']!r}; valid: 'SLSQP', 'trust-constr'")
    for k, least in (("max_iterations", 1), ("max_solves", 1), ("starts", 1), ("seed", 0), ("rerun_attempts", 1)):
        v = out[k]
        if not isinstance(v, int) or isinstance(v, bool) or v < least:
            raise DesignError(f"{where}: design.{k} = {v!r} must be an integer >= {least}")
    for k in ("sagittal_scale_deg", "budget_N", "pressure_limit_kPa", "pressure_patch_cm2", "ks_rho_per_kPa", "tolerance",
              "sagittal_tolerance_deg", "fd_rel_step", "max_shell_slope"):
        out[k] = float(out[k])
    out["weights"] = {k: float(v) for k, v in out["weights"].items()}
    if scenario not in SCENARIOS:
        raise DesignError(f"{where}: design needs a brace load scenario (load.scenario = "
                          f"{' or '.join(repr(s) for s in SCENARIOS)}), not {scenario!r}")
    kinds = VARIABLE_KINDS[scenario]
    for name, b in out["variables"].items():
        if name not in kinds:
            raise DesignError(f"{where}: design.variables.{name}: not a design variable of {scenario!r}"
                              f"{closest(name, kinds)}; valid: {sorted(kinds)}")
        if not (isinstance(b, list) and len(b) == 2 and all(_num(v) for v in b) and b[0] < b[1]):
            raise DesignError(f"{where}: design.variables.{name} = {b!r} must be bounds [lower, upper] with "
                              "lower < upper")
        out["variables"][name] = [float(b[0]), float(b[1])]
    return out


def spec_of(case) -> dict[str, Any]:
    """The resolved ``[design]`` table of a case (defaults when it has none)."""
    where = str(case.path) if case.path is not None else "<case>"
    return validate_table(case.data.get("design") or {}, case.data["load"]["scenario"], where)
