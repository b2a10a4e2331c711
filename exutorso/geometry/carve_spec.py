"""What a carved tissue mesh (:mod:`exutorso.geometry.carve`) is asked for, besides the
geometry: the size field (:class:`MeshSizes`, the named tiers :data:`SIZE_TIERS`), the
clearance between bone surfaces (:data:`GAP_M`) and the version of the pipeline
(:data:`MESHER_VERSION`): with the skin, the bones and the library versions, everything the
cache key (:func:`exutorso.geometry.mesh_cache.cache_key`) hashes. And the mesher's error,
:class:`CarveError`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

MESHER_VERSION = "7"
"""Version of the carved mesher's pipeline; part of the cache key (bump on any change of its output)."""
GAP_M = 0.002
"""Least clearance between two bone surfaces [m] after rebuilding (the synthetic L4/L5 and
T12/L1 touch, every other pair of bones is at least 2.4 mm apart)."""


class CarveError(RuntimeError):
    """The carved mesher cannot mesh this geometry; the message names the bone or surface
    and what failed. A ``RuntimeError``, as the embedded mesher's ``MeshingError``."""


@dataclass(frozen=True)
class MeshSizes:
    """The size field of a carved mesh [m]: target edge lengths on each surface kind and in
    the bulk, and how fast sizes grade (Netgen's ``grading``, 0-1, larger: faster)."""

    global_m: float = 0.023
    skin_m: float = 0.018
    band_skin_m: float = 0.012
    band_levels: tuple[float, float] = (2.0, 20.0)
    rib_m: float = 0.004
    vertebra_m: float = 0.004
    sternum_m: float = 0.003
    pelvis_m: float = 0.006
    grading: float = 0.4
    optsteps3d: int = 5

    def scaled(self, s: float) -> "MeshSizes":
        """Every length times ``s`` (the grading and band kept)."""
        return replace(self, **{k: getattr(self, k) * s for k in _LENGTHS})

    def of_kind(self, kind: str) -> float:
        return float(getattr(self, f"{kind}_m"))

    def check(self, where: str) -> None:
        for k in _LENGTHS:
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and 5e-4 <= v <= 0.2):
                raise ValueError(f"{where}: {k} = {v!r}; valid: a length from 0.0005 to 0.2 m")
        if not 0.05 <= self.grading <= 1.0:
            raise ValueError(f"{where}: grading = {self.grading!r}; valid: 0.05-1 (Netgen's mesh grading)")
        lo, hi = self.band_levels
        if not -2.0 <= lo < hi <= 22.0:
            raise ValueError(f"{where}: band_levels = {list(self.band_levels)!r}; valid: [top, bottom] vertebral "
                             "levels (1 = T1 ... 17 = L5) with top < bottom")


_LENGTHS = ("global_m", "skin_m", "band_skin_m", "rib_m", "vertebra_m", "sternum_m", "pelvis_m")

#: Named size tiers (``tissue.size``). ``default``: the shipped cases; ``coarse``: tests and
#: quick looks (the vertebrae, sternum and pelvis coarser than the default; the ribs at 4 mm
#: as there: a rib is meshed at most at its thickness, about 4.5 mm, so that 4 mm keeps the
#: coarse tier scaled by up to 1.1 a refinement family; at 8 mm the ribs collapsed);
#: ``fine``: every surface size about 0.7 times the default's.
SIZE_TIERS: dict[str, MeshSizes] = {
    "default": MeshSizes(),
    "coarse": MeshSizes(global_m=0.03, skin_m=0.025, band_skin_m=0.02, rib_m=0.004, vertebra_m=0.006,
                        sternum_m=0.005, pelvis_m=0.01, grading=0.5),
    "fine": MeshSizes(global_m=0.02, skin_m=0.012, band_skin_m=0.008, rib_m=0.0025, vertebra_m=0.003,
                      sternum_m=0.0025, pelvis_m=0.004),
}
