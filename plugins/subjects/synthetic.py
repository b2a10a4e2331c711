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

from exutorso.contracts import Configurable, Option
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
    "thoracic_disc_top_mm": "height of the uppermost thoracic disc (the discs thicken caudally)",
    "thoracic_disc_bottom_mm": "height of the lowest thoracic disc", "lateral_tissue": "soft tissue lateral of the rib cage",
    "back_tissue": "soft tissue behind the rib cage", "front_tissue": "soft tissue in front of the rib cage",
    "hip_tissue": "soft tissue lateral of the pelvis", "sternum_scale": "size of the sternum",
    "rib_height": "height of a rib's cross-section", "rib_thickness": "thickness of a rib's cross-section",
    "rib_head_gap": "gap between a rib head and its vertebral body", "cartilage_gap": "gap between a rib's anterior "
    "end and its costal cartilage", "cartilage_radius": "radius of the costal cartilages",
}
_LENGTHS_M = {"sagittal_balance", "chest_breadth", "chest_depth", "lateral_tissue", "back_tissue", "front_tissue",
              "hip_breadth", "hip_tissue", "rib_height", "rib_thickness", "rib_head_gap", "cartilage_gap",
              "cartilage_radius"}


def _unit(key: str) -> str:
    for suffix, unit in (("_deg", "deg"), ("_mm", "mm"), ("_years", "year")):
        if key.endswith(suffix):
            return unit
    return "m" if key in _LENGTHS_M else "-"


def _what(key: str) -> str:
    return _DESCRIPTIONS.get(key, key.replace("_", " "))


#: the generator parameters that are not numbers in a range (anatomy checks them)
_OTHER = {
    "sacral_slope_deg": Option(None, "sacral slope (unset: solved from sagittal_balance)", unit="deg", type=float,
                               range=(0.0, 70.0)),
    "convex_side": Option(None, "convex side of the main curve (unset: the preset's)", choices=("right", "left")),
    "rib_length_scale": Option(None, "rib length scale: 'auto' (the largest <= 1 that leaves "
                               "min_cartilage_fraction to the cartilage) or a number in [0.3, 1.5] (unset: the "
                               "preset's)"),
    **{k: Option(None, f"{what} vertebra: a level name ('T8', 'T8/T9') or number (T1 = 1 ... L5 = 17) (unset: "
                 "the preset's)") for k, what in (("upper_end", "upper end"), ("apex", "apical"),
                                                     ("lower_end", "lower end"), ("lumbar_apex", "lumbar apical"),
                                                     ("lumbar_end", "lumbar end"))},
}


def _options() -> dict[str, Option]:
    """``preset`` and every generator parameter (:data:`exutorso.geometry.anatomy.DEFAULTS`), unset
    by default (the preset's value)."""
    out = {"preset": Option("scoliosis", "anatomy preset: 'scoliosis' (Lenke 1 type), 'lenke5' (Lenke 5 type) or "
                            "'healthy'", choices=tuple(sorted(anatomy.DEFAULTS)))}
    for key, default in anatomy.DEFAULTS["scoliosis"].items():
        if key in _OTHER:
            out[key] = _OTHER[key]
        elif key in anatomy._RANGES:
            out[key] = Option(None, f"{_what(key)} (unset: the preset's value, {default!r} for 'scoliosis')",
                              unit=_unit(key), type=float, range=anatomy._RANGES[key])
        else:
            out[key] = Option(None, f"{_what(key)} (unset: the preset's value)")
    return out


def _parameters() -> dict[str, dict[str, Any]]:
    """The numeric generator parameters with their ranges (``anatomy._RANGES``), not differentiable."""
    out = {}
    first = ("cobb_deg", "axial_rotation_deg", "kyphosis_deg", "lordosis_deg")
    for key, (lo, hi) in sorted(anatomy._RANGES.items(), key=lambda kv: (kv[0] not in first, first.index(kv[0])
                                                                          if kv[0] in first else 0)):
        what = _what(key)
        out[key] = {"unit": _unit(key), "default": float(anatomy.DEFAULTS["scoliosis"][key]),
                    "range": [float(lo), float(hi)], "differentiable": False,
                    "description": f"{what} (default of the 'scoliosis' preset; the mesh changes with it: "
                                   "studies sweep it)"}
    return out


class SyntheticSubject(Configurable):
    """The procedural adolescent torso: a preset (Lenke 1, Lenke 5, healthy) and its generator parameters."""

    kind: ClassVar[str] = "subject"
    name: ClassVar[str] = "synthetic"
    version: ClassVar[str] = "0.1.0"
    options: ClassVar[dict[str, Option]] = _options()
    parameters: ClassVar[dict[str, dict[str, Any]]] = _parameters()

    def configure(self, preset: str, **generator: Any) -> None:
        self.preset = preset
        self.overrides = {k: v for k, v in generator.items() if v is not None}
        # validate values now (clear message naming the option) without building meshes
        try:
            anatomy._params(preset, self.overrides)
        except ValueError as e:
            raise ValueError(f"synthetic subject option: {e}") from None

    def build(self, base_dir: Path | None = None) -> Subject:
        return anatomy.generate(self.preset, **self.overrides)
