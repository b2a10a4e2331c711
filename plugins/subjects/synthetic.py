"""Subject source ``synthetic``: the procedural adolescent torso of :mod:`exutorso.geometry.anatomy`.

Options (case file ``[subject.options]``): ``preset`` ('scoliosis': Lenke 1 type, 'lenke5': Lenke 5 type, or 'healthy') and every
generator parameter of :data:`exutorso.geometry.anatomy.DEFAULTS`; ``None`` (the default) keeps the
preset's value. Values are checked here, with the option name in the message.

Parameters: every numeric generator parameter with a valid range (Cobb angle, axial
rotation, kyphosis, lordosis, the envelope ...) is declared with its unit, the
``scoliosis`` preset's default and its range, and marked ``"differentiable": False``: the
bones, the joint frames, the skin and the tissue mesh change with it, so it has no
derivative at a fixed mesh; studies sweep it (``exutorso study``). The curve type (the
``preset``, the end and apical vertebrae, the convex side) is categorical: an option, not a
parameter.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from exutorso.geometry import anatomy
from exutorso.geometry.subject import Subject


_DESCRIPTIONS = {
    "cobb_deg": "Cobb angle of the main curve", "axial_rotation_deg": "axial rotation of the apical vertebra",
    "kyphosis_deg": "thoracic kyphosis T4-T12", "lordosis_deg": "lumbar lordosis L1-S1",
    "upper_kyphosis_deg": "additional kyphosis T1-T4", "lordosis_skew": "where the lordosis sits (<1: low)",
    "sagittal_balance": "T1 centre anterior of the S1 centre", "age_scale": "adolescent / adult size of the bones",
    "age_years": "age, for the rib growth rates", "thoracic_split": "share of the main Cobb angle in the lower "
    "end vertebra's tilt", "lumbar_ratio": "lumbar Cobb angle / main Cobb angle",
    "proximal_ratio": "proximal thoracic Cobb angle / main Cobb angle",
    "lumbar_rotation_ratio": "lumbar / apical axial rotation", "wedge_fraction": "share of the curve in "
    "vertebral wedging", "chest_breadth": "chest breadth", "chest_depth": "chest depth",
    "hip_breadth": "hip breadth", "sternum_inclination_deg": "sternum from vertical",
    "min_cartilage_fraction": "least share of ribs 1-7 left to the costal cartilage",
}
_LENGTHS_M = {"sagittal_balance", "chest_breadth", "chest_depth", "lateral_tissue", "back_tissue", "front_tissue",
              "hip_breadth", "hip_tissue", "rib_height", "rib_thickness", "rib_head_gap", "cartilage_gap",
              "cartilage_radius"}


def _unit(key: str) -> str:
    for suffix, unit in (("_deg", "deg"), ("_mm", "mm"), ("_years", "year")):
        if key.endswith(suffix):
            return unit
    return "m" if key in _LENGTHS_M else "-"


def _parameters() -> dict[str, dict[str, Any]]:
    """The numeric generator parameters with their ranges (``anatomy._RANGES``), not differentiable."""
    out = {}
    first = ("cobb_deg", "axial_rotation_deg", "kyphosis_deg", "lordosis_deg")
    for key, (lo, hi) in sorted(anatomy._RANGES.items(), key=lambda kv: (kv[0] not in first, first.index(kv[0])
                                                                          if kv[0] in first else 0)):
        what = _DESCRIPTIONS.get(key, key.replace("_", " "))
        out[key] = {"unit": _unit(key), "default": float(anatomy.DEFAULTS["scoliosis"][key]),
                    "range": [float(lo), float(hi)], "differentiable": False,
                    "description": f"{what} (default of the 'scoliosis' preset; the mesh changes with it: "
                                   "studies sweep it)"}
    return out


class SyntheticSubject:
    name: ClassVar[str] = "synthetic"
    version: ClassVar[str] = "0.1.0"
    options: ClassVar[dict[str, Any]] = {"preset": "scoliosis"} | {k: None for k in anatomy.DEFAULTS["scoliosis"]}
    parameters: ClassVar[dict[str, dict[str, Any]]] = _parameters()

    def __init__(self, **options: Any) -> None:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            raise ValueError(f"synthetic subject: unknown option(s) {unknown}; valid: {sorted(self.options)}")
        opts = dict(self.options) | options
        preset = opts.pop("preset")
        if preset not in anatomy.DEFAULTS:
            raise ValueError(f"synthetic subject: option 'preset' = {preset!r}; valid: {sorted(anatomy.DEFAULTS)}")
        self.preset = preset
        self.overrides = {k: v for k, v in opts.items() if v is not None}
        # validate values now (clear message naming the option) without building meshes
        try:
            anatomy._params(preset, self.overrides)
        except ValueError as e:
            raise ValueError(f"synthetic subject option: {e}") from None

    def build(self, base_dir: Path | None = None) -> Subject:
        return anatomy.generate(self.preset, **self.overrides)
