"""Design variables: load options of the brace scenario (``key[i]`` an element of a list
option), with their anatomical bounds."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from .table import VARIABLE_KINDS

_IDX = re.compile(r"^(\w+)\[(\d)\]$")


def _split_name(name: str) -> tuple[str, int | None]:
    m = _IDX.match(name)
    return (m.group(1), int(m.group(2))) if m else (name, None)


def get_option(options: dict[str, Any], name: str) -> float:
    key, i = _split_name(name)
    return float(options[key] if i is None else options[key][i])


def set_option(options: dict[str, Any], name: str, value: float) -> None:
    key, i = _split_name(name)
    if i is None:
        options[key] = float(value)
    else:
        v = list(options[key])
        v[i] = float(value)
        options[key] = v


@dataclass
class Variable:
    """A design variable: load option ``name``, its ``kind``, bounds and start value."""

    name: str
    kind: str
    lower: float
    upper: float
    start: float

    @property
    def span(self) -> float:
        return self.upper - self.lower


def default_variables(scenario: str, options: dict[str, Any], loads_info: dict[str, Any],
                      start: dict[str, float]) -> dict[str, list[float]]:
    """Anatomical bounds of the default variables: pad levels within 2 vertebral levels of the
    start design and inside levels 1-18 (pads: T1 to the top of the pelvis) or the trim lines
    (contact brace), the main pad within 2 levels of the apex; angles from 10 deg anterior to 50 deg posterior of lateral;
    sizes 0.06-0.22 m; depths 5-45 mm; relief depths 0-50 mm; pad plateaus 0-0.8 of the pad's
    size; the derotation pad's depth 0 (none) to 45 mm; trim lines a level up or down;
    the shares of the counter pads 0.3-3 x the main pad's; total pad force 50-300 N; strap
    tensions 10-300 N."""
    out: dict[str, list[float]] = {}
    if scenario == "contact_brace":
        t0, t1 = options["trim_levels"]
        lo_lv, hi_lv = t0 + 0.5, t1 - 0.5
    else:  # T1 to the top of the pelvis (the pad scenario's counter-pad levels)
        lo_lv, hi_lv = 1.0, 18.0
    for name in VARIABLE_KINDS[scenario]:
        kind = VARIABLE_KINDS[scenario][name]
        if name not in start:  # (a strap the brace does not have)
            continue
        s = start[name]
        if name == "main_offset":
            b = [-2.0, 2.0]
        elif kind == "level":
            b = [max(lo_lv, s - 2.0), min(hi_lv, s + 2.0)]
        elif kind == "angle":
            b = [-10.0, 50.0]
        elif kind == "size":
            b = [0.06, 0.22]
        elif kind == "depth":
            b = [0.005, 0.045]
        elif kind == "share":
            b = [0.3, 3.0]
        elif kind == "relief":
            b = [0.0, 0.05]
        elif kind == "plateau":
            b = [0.0, 0.8]
        elif kind == "optional_depth":  # 0: no such pad
            b = [0.0, 0.045]
        elif kind == "trim":  # a level up or down, the top trim above T1's lower half
            b = [max(s - 1.0, 1.0), s + 1.0] if name.endswith("[0]") else [s - 1.0, s + 1.0]
        elif name == "total_N":
            b = [50.0, 300.0]
        else:  # strap tension
            b = [10.0, 300.0]
        out[name] = b
    return out
