"""Heterogeneous soft tissue: material regions by anatomy.

A case may split the tissue mesh into regions (``[tissue.regions.<name>]``), each with its
own material plugin and its own Young's modulus and Poisson's ratio (default: the
tissue's). A tet belongs to a region when its centroid satisfies every selector the
region gives:

* ``near_spine_m = r``: within ``r`` [m] of the spine line (the polyline through the
  centres of mass of T1 ... L5 and the pelvis): a paraspinal layer;
* ``levels = ["T6", "T10"]``: between those vertebral levels (cranio-caudal position
  between the two vertebrae's centres of mass, widened by half a level on either side;
  ``["L1", "pelvis"]`` is the abdomen, ``["T1", "T12"]`` the chest).

Regions are assigned in the order written, a later one taking the tets it selects from
an earlier one; tets in no region keep the tissue's material (region ``rest``).

Each region ``r`` has Lame constants ``mu_r = mu * s_mu_r``, ``lam_r = lam * s_lam_r``
where ``mu``, ``lam`` are the tissue's (so the paper's ratios ``mu`` and ``lambda`` still
scale the whole tissue) and ``s`` is the region's default ratio (its own Young's modulus
and Poisson's ratio against the tissue's) times the case ratios ``mu.<r>`` and
``lambda.<r>``. These ratios are sensitivity parameters: ``d forces / d s_mu_r`` is the
region's ``mu * dP/dmu`` assembled over its tets (and likewise for ``lambda``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..geometry.subject import VERTEBRAE
from .tissue import ELEMENT_BLOCK, TetElements

SPINE_LEVELS = tuple(VERTEBRAE) + ("pelvis",)
#: keys of a region table and their defaults (None: the tissue's value)
REGION_KEYS = {"material": "", "options": {}, "young_pa": None, "poisson": None, "near_spine_m": 0.0, "levels": []}
REST = "rest"


@dataclass
class Region:
    """One material region: its tets (indices into the mesh), material and Lame scales."""

    name: str
    tets: np.ndarray
    material: object
    s_mu: float = 1.0
    s_lam: float = 1.0


def _distance_to_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("nsj,sj->ns", p[:, None, :] - a[None], ab) / np.einsum("sj,sj->s", ab, ab), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(p[:, None, :] - closest, axis=2), axis=1)


def select_tets(centroids: np.ndarray, spec: dict, bone_names: list[str], com: np.ndarray, where: str) -> np.ndarray:
    """Boolean ``(n_tets,)`` mask of the tets a region's selectors pick."""
    mask = np.ones(len(centroids), dtype=bool)
    spine = np.array([com[bone_names.index(b)] for b in SPINE_LEVELS])
    if spec["near_spine_m"] > 0:
        mask &= _distance_to_polyline(centroids, spine) <= spec["near_spine_m"]
    if spec["levels"]:
        lv = spec["levels"]
        if len(lv) != 2 or any(v not in SPINE_LEVELS for v in lv) or SPINE_LEVELS.index(lv[0]) > SPINE_LEVELS.index(lv[1]):
            raise ValueError(f"{where}.levels = {lv!r}: give [cranial, caudal] levels from {list(SPINE_LEVELS)}")
        i, j = SPINE_LEVELS.index(lv[0]), SPINE_LEVELS.index(lv[1])
        y = spine[:, 1]
        half = 0.5 * np.abs(np.diff(y)).mean()
        top = np.inf if i == 0 else y[i] + half
        bottom = -np.inf if j == len(y) - 1 else y[j] - half
        mask &= (centroids[:, 1] <= top) & (centroids[:, 1] >= bottom)
    return mask


class RegionalTetElements(TetElements):
    """Linear tetrahedra whose material and Lame constants differ by region.

    The geometry, the dof numbering and the sparsity pattern are those of
    :class:`~exutorso.mechanics.tissue.TetElements` for the whole mesh; only the material laws are
    evaluated region by region. ``mu``, ``lam`` passed to every method are the tissue's;
    region ``r`` uses ``mu * s_mu_r`` and ``lam * s_lam_r``.
    """

    def __init__(self, X: np.ndarray, tets: np.ndarray, material, regions: list[Region]):
        super().__init__(X, tets, material)
        covered = np.concatenate([r.tets for r in regions]) if regions else np.zeros(0, int)
        if len(covered) != self.n_tets or len(np.unique(covered)) != self.n_tets:
            raise ValueError("material regions must partition the tets (each tet in exactly one region)")
        self.regions = regions

    @property
    def region_names(self) -> list[str]:
        return [r.name for r in self.regions]

    def with_scales(self, scales: dict[str, tuple[float, float]]) -> "RegionalTetElements":
        """A copy (geometry shared) with other ``(s_mu, s_lam)`` of the named regions."""
        out = copy.copy(self)
        out.regions = [Region(r.name, r.tets, r.material, *scales.get(r.name, (r.s_mu, r.s_lam)))
                       for r in self.regions]
        return out

    def region_sizes(self) -> dict[str, dict[str, float]]:
        return {r.name: {"n_tets": int(len(r.tets)), "volume_m3": float(self.rest_volumes[r.tets].sum()),
                         "mu_scale": r.s_mu, "lambda_scale": r.s_lam, "material": type(r.material).name}
                for r in self.regions}

    def _stress(self, F, mu, lam):
        P = np.empty_like(F)
        for r in self.regions:
            P[r.tets] = r.material.stress(F[r.tets], mu * r.s_mu, lam * r.s_lam)
        return P

    def energy(self, x, mu, lam):
        F = self._F_checked(x)
        return float(sum(self.rest_volumes[r.tets] @ r.material.energy_density(F[r.tets], mu * r.s_mu, lam * r.s_lam)
                         for r in self.regions))

    def forces(self, x, mu, lam):
        F = self._F_checked(x)
        return self._assemble_vector(self._VG @ np.swapaxes(self._stress(F, mu, lam), 1, 2))

    def _dP(self, F, mu, lam):
        dm, dl = np.zeros_like(F), np.zeros_like(F)
        for r in self.regions:
            a, b = r.material.stress_dparams(F[r.tets], mu * r.s_mu, lam * r.s_lam)
            dm[r.tets], dl[r.tets] = a * r.s_mu, b * r.s_lam
        return dm, dl

    def forces_dparams(self, x, mu, lam):
        """``(d forces/d mu, d forces/d lam)`` of the tissue's ``mu``, ``lam`` (every region scales with them)."""
        F = self._F_checked(x)
        dm, dl = self._dP(F, mu, lam)
        return (self._assemble_vector(self._VG @ np.swapaxes(dm, 1, 2)),
                self._assemble_vector(self._VG @ np.swapaxes(dl, 1, 2)))

    def forces_dscale(self, x, mu, lam, region: str, which: str) -> np.ndarray:
        """``(n_nodes, 3)`` ``d forces / d s`` of region ``region``'s ``which`` scale ('mu' or 'lambda')."""
        r = self.regions[self.region_names.index(region)]
        F = self._F_checked(x)
        a, b = r.material.stress_dparams(F[r.tets], mu * r.s_mu, lam * r.s_lam)
        d = np.zeros_like(F)
        d[r.tets] = a * mu if which == "mu" else b * lam
        return self._assemble_vector(self._VG @ np.swapaxes(d, 1, 2))

    def element_stiffness(self, x, mu, lam, out=None):
        F = self._F_checked(x)
        n = self.n_tets
        if out is None:
            out = np.empty((n, 12, 12))
        elif out.shape != (n, 12, 12) or out.dtype != np.float64:
            raise ValueError(f"out must be a float64 array of shape ({n}, 12, 12), got {out.dtype} {out.shape}")
        for r in self.regions:
            m_r, l_r = mu * r.s_mu, lam * r.s_lam
            closed = getattr(r.material, "element_stiffness", None)
            for s in range(0, len(r.tets), ELEMENT_BLOCK):
                e = r.tets[s: s + ELEMENT_BLOCK]
                if closed is not None:
                    out[e] = closed(F[e], self.grad_N[e], self.rest_volumes[e], m_r, l_r)
                    continue
                C = r.material.tangent(F[e], m_r, l_r)
                Ke = np.einsum("naJ,niJkL,nbL->naibk", self._VG[e], C, self.grad_N[e]).reshape(len(e), 12, 12)
                out[e] = 0.5 * (Ke + np.swapaxes(Ke, 1, 2))
        return out


def build_regions(spec: dict, base_material, tissue_young: float, tissue_poisson: float, centroids: np.ndarray,
                  bone_names: list[str], com: np.ndarray, params: dict[str, float], create_material, lame,
                  where: str) -> list[Region]:
    """The regions of a case's ``tissue.regions`` table (see the module docstring)."""
    owner = np.full(len(centroids), -1)
    for i, (name, rs) in enumerate(spec.items()):
        owner[select_tets(centroids, rs, bone_names, com, f"{where}.{name}")] = i
    mu0, lam0 = lame(tissue_young, tissue_poisson)
    regions = []
    rest = np.flatnonzero(owner < 0)
    if len(rest):
        regions.append(Region(REST, rest, base_material, params.get(f"mu.{REST}", 1.0),
                              params.get(f"lambda.{REST}", 1.0)))
    for i, (name, rs) in enumerate(spec.items()):
        idx = np.flatnonzero(owner == i)
        if not len(idx):
            raise ValueError(f"{where}.{name} selects no tet (check near_spine_m and levels)")
        mat = create_material(rs["material"], rs["options"], f"{where}.{name}") if rs["material"] else base_material
        mu_r, lam_r = _region_lame(rs, tissue_young, tissue_poisson, lame)
        regions.append(Region(name, idx, mat, mu_r / mu0 * params.get(f"mu.{name}", 1.0),
                              lam_r / lam0 * params.get(f"lambda.{name}", 1.0)))
    return regions


def default_scales(tissue: dict, name: str, lame) -> tuple[float, float]:
    """A region's ``(s_mu, s_lam)`` before the case ratios: its Lame constants over the tissue's."""
    if name == REST:
        return 1.0, 1.0
    mu0, lam0 = lame(tissue["young_pa"], tissue["poisson"])
    mu_r, lam_r = _region_lame(tissue["regions"][name], tissue["young_pa"], tissue["poisson"], lame)
    return mu_r / mu0, lam_r / lam0


def _region_lame(rs: dict, young: float, poisson: float, lame) -> tuple[float, float]:
    return lame(young if rs.get("young_pa") is None else rs["young_pa"],
                poisson if rs.get("poisson") is None else rs["poisson"])
