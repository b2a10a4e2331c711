"""Synthetic standing adolescent (about 14 years) torso skeleton from published anatomy.

:func:`generate` builds a :class:`exutorso.geometry.subject.Subject` with 43 bones (T1..T12,
L1..L5, pelvis, sternum with costal cartilages, rib_L1..rib_L12, rib_R1..rib_R12) from
numbers collected in ``docs/anatomy.md`` (tags [V] read in a source, [A] abstract only,
[K] general knowledge/assumption; docs/anatomy.md, "Confidence tags"). Every number
is a parameter (see :data:`DEFAULTS`); the sources are:

Vertebral bodies (docs/anatomy.md, "Vertebral bodies"; adult means, multiplied by
``age_scale`` = 0.9, the 0.85-0.95 x adult for a 14-year-old given there [K]):

=====  ============  ==========  ===========
level  endplate      body depth  posterior
       width (mm)    (mm)        height (mm)
=====  ============  ==========  ===========
T1     24.5 [V]      18          17
T2-T9  24.5 -> ~30   19 -> 28    18 -> 22      (approximate table [V-code]; narrowest T3/T4 [K];
                                               T9 set to 29.8 so the width stays below T10)
T10    30.6          29          22.5
T11    35.2 [V]      30          23
T12    39.2 [V]      32          22.3 (Tan 21.5 - Kunkel 23.1 [V])
L1-L5  41.2 42.6 44.1 46.6 47.3 [V]  33..37   23.8 24.3 23.8 24.1 22.9 [V] (Panjabi 1992)
=====  ============  ==========  ===========

Discs (docs/anatomy.md, "Intervertebral discs"): thoracic 4 -> 6 mm increasing caudally
[K]; T12-L1 9.3, L1-L2 10.3, L2-L3 11.5, L3-L4 11.8, L4-L5 12.7, L5-S1 8.8 mm (Busscher
2010 [V]); all x ``age_scale``.
With the defaults the T1-S1 arc length is about 0.43 m (40-45 cm: docs/anatomy.md,
"Trunk dimensions and skin profiles").

Sagittal profile (docs/anatomy.md, "Sagittal profile"): thoracic kyphosis T4-T12 =
``kyphosis_deg`` (40; Mac-Thiong 43, Voutsinas 38+-8, Bernhardt 36+-10 [A]); lumbar lordosis
L1-S1 = ``lordosis_deg`` (48; Mac-Thiong 48.5 [A]). Both are measured like the Cobb angle on
cranial endplate normals projected on the sagittal plane
(:func:`exutorso.geometry.features.sagittal_angle`, superior endplate of the upper vertebra
against the inferior endplate of the lower one, or the S1 endplate). The curvature of each
region is a smooth bump (zero at the ends, peaking at T7/T8 and L3/L4); the sacral slope is
solved so that the centre of T1 lies ``sagittal_balance`` anterior of the centre of the S1
endplate (0 = plumb; the resulting sacral slope, about 40 deg, is in ``meta``; Mac-Thiong SS
41.2 [A]).

Frontal curve (Lenke 1; docs/anatomy.md, "Scoliotic curve shape and axial rotation"): the
frontal tilt of the vertebrae is a monotone (PCHIP) interpolation through the end vertebrae
(tilt extrema) and the apices (tilt 0): main thoracic curve ``upper_end`` T5 - ``apex``
T8/T9 - ``lower_end`` T12, convex to ``convex_side`` (right, the common AIS pattern),
compensating lumbar curve down to ``lumbar_end`` L4 with apex ``lumbar_apex`` L2 (Lumbar
Cobb = ``lumbar_ratio`` x main; Cobetto 2017: T 29-33, L 25-28 deg [V-abstract]) and a small
proximal thoracic curve (``proximal_ratio``). The amplitude is solved (scipy ``brentq``) so
that :func:`exutorso.geometry.features.cobb_angle` of the generated endplate normals equals
``cobb_deg`` (to 1e-6 deg). The healthy preset uses the same shape at 3 deg (the paper's
healthy subject has 3.2 deg at rest, docs/theory.md, "Loads and supports").

Axial rotation: vertebral rotation about the vertebra's own axial axis, PCHIP profile
peaking at the apex, bodies rotated towards the convexity (so the ribs on the convex side
move posteriorly: rib hump); the lumbar curve rotates the other way
(``lumbar_rotation_ratio``). Its amplitude is solved so that the largest
:func:`exutorso.geometry.features.axial_rotation` in the main curve equals ``axial_rotation_deg``
(12 deg; 10-15 deg for a 30-40 deg curve [K], Cobetto 7-9 deg [A]: docs/anatomy.md,
"Scoliotic curve shape and axial rotation").

Optional frontal wedging (``wedge_fraction``, default 0): that fraction of the local
change of frontal tilt per level is put into the vertebral body (superior and inferior
endplates tilted by +-w/2 about the body's anterior axis; the body mesh follows).

Rib cage (docs/anatomy.md, "Rib cage" and "Trunk dimensions and skin profiles"): rib arc
lengths (adult, Cyclopaedia table [V]) 133 229 279 311 318 320 311 307 292 267 210 114 mm,
shortened for ``age_years`` with the EOS growth rates (linear growth to 20 years, 4 mm/yr
rib 1 to 10.5 mm/yr rib 10 [A]; ribs 11, 12 shortened in the same proportion as rib 10).
Chest breadth ``chest_breadth`` 0.26 m and depth ``chest_depth`` 0.18 m are skin measures
(docs/anatomy.md, "Trunk dimensions and skin profiles" [K]); the rib cage is inside them by
``lateral_tissue``/``front_tissue``/``back_tissue``. Rib i's head articulates with T_i,
posterolateral to its body (30 deg behind the lateral-most point; its surface about
``rib_head_gap`` = 2 mm from the body by construction), its neck runs in front of the
transverse process to the tubercle, then to the rib angle (the most posterior point), around
laterally and anteriorly, descending: ribs 1-7 end on the path to their sternal attachment,
ribs 8-10 at the costal margin, 11-12 float. The posterior part moves rigidly with T_i
(translation, tilt and axial rotation of the scoliotic spine); towards the front the ribs
blend smoothly into a symmetric cage whose anterior ends converge on the (midline) sternum.

Sternum (docs/anatomy.md, "Sternum and pelvis" [K]): manubrium 50, body 95, xiphoid 25 mm
long, 45/30/15 mm wide, 13 mm thick, x ``sternum_scale`` 0.88; the jugular notch at the
height of the T2/T3 disc, inclined ``sternum_inclination_deg`` (15 deg, lower end anterior
[K]), its anterior surface ``chest_depth`` - ``front_tissue`` - ``back_tissue`` in front of
the back of T5 (nipple level [K]); the resulting thoracic inlet depth (T1 body to manubrium)
is in ``meta``. Costal cartilages of ribs 1-10 are tubes (part of the bone 'sternum') from
``cartilage_gap`` (4 mm) beyond each rib's anterior end to the sternal edge (ribs 8-10 to
the lower body/xiphoid region, forming the costal margin); the rib-sternum joint sits in
that gap.

Pelvis: sacrum (convex hull below the S1 endplate, which is the pelvis's top surface,
at the origin of the global frame), two iliac wings and a pubic bar; iliac crest breadth
``hip_breadth`` - 2 ``hip_tissue`` (hip breadth 29-32 cm skin [K]). L5 sits on the
L5-S1 disc (8.8 mm x age_scale) above the S1 endplate.

Meshes: every bone is a set of disjoint closed shells (convex hulls, elliptic cylinders,
boxes, swept tubes with capped ends), concatenated; they are watertight with outward
normals, so ``mesh.volume``/``mesh.center_mass`` are the true volume and homogeneous
centre of mass. Vertebrae: body (elliptic cylinder) + 2 pedicles + lamina + spinous
process + 2 transverse processes.

Frame: X = subject's left, Y = cranial, Z = anterior; metres, float64. The global origin
is the centre of the S1 superior endplate. Deterministic (no randomness).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.optimize import brentq

from .features import axial_rotation, cobb_angle, frontal_tilt, sagittal_angle
from .subject import RIBS, VERTEBRAE, Bone, Subject

# --------------------------------------------------------------------------------------
# tables (adult, mm) -- docs/anatomy.md, "Vertebral bodies" and "Intervertebral discs"
# --------------------------------------------------------------------------------------
ADULT_ENDPLATE_WIDTH_MM = (24.5, 24.5, 24.0, 24.0, 25.0, 26.0, 27.2, 28.4, 29.8, 30.6, 35.2, 39.2,
                           41.2, 42.6, 44.1, 46.6, 47.3)
ADULT_BODY_DEPTH_MM = (18.0, 19.0, 20.3, 21.6, 22.9, 24.1, 25.4, 26.7, 28.0, 29.0, 30.0, 32.0,
                       33.0, 34.0, 35.0, 36.0, 37.0)
ADULT_BODY_HEIGHT_MM = (17.0, 18.0, 18.57, 19.14, 19.71, 20.29, 20.86, 21.43, 22.0, 22.5, 23.0, 22.3,
                        23.8, 24.3, 23.8, 24.1, 22.9)
# disc below each level: T12-L1 .. L5-S1 from Busscher 2010 [V]
LUMBAR_DISC_MM = (9.3, 10.3, 11.5, 11.8, 12.7, 8.8)
ADULT_RIB_ARC_MM = (133.0, 229.0, 279.0, 311.0, 318.0, 320.0, 311.0, 307.0, 292.0, 267.0, 210.0, 114.0)
# rib growth (EOS study [A]): 4 mm/yr (rib 1) .. 10.5 mm/yr (rib 10), linear to 20 years
RIB_GROWTH_MM_PER_YR = tuple(4.0 + 6.5 * (i / 9.0) for i in range(10))
# half-width of the rib cage per rib, as a fraction of the widest rib [K]
RIB_WIDTH_FRACTION = (0.45, 0.62, 0.74, 0.83, 0.90, 0.95, 0.98, 1.0, 1.0, 0.98, 0.95, 0.90)
# anterior end of the (virtual) ring of ribs 8..12 below the rib head, in vertebral levels [K]
RIB_DROP_LEVELS = (4.0, 4.0, 3.5, 2.5, 1.5)
# sternal attachments of costal cartilages 1..7: fraction along manubrium (rib 1), the
# sternal angle (rib 2), and along the body (ribs 3..7) [K]
STERNAL_BODY_ATTACH = (0.17, 0.37, 0.57, 0.75, 0.9)
# ribs 8..10: fraction along the xiphoid [K]
XIPHOID_ATTACH = (0.1, 0.5, 0.9)

LEVEL_NUMBER = {name: i + 1 for i, name in enumerate(VERTEBRAE)} | {"S1": 18}

_COMMON: dict[str, Any] = {
    # global scale and age
    "age_scale": 0.9,          # adolescent / adult size of vertebrae, discs, pelvis [K, 0.85-0.95]
    "age_years": 14.0,         # for the rib growth rates
    # sagittal
    "kyphosis_deg": 40.0,      # T4-T12, sagittal_angle convention
    "lordosis_deg": 48.0,      # L1-S1
    "upper_kyphosis_deg": 8.0,  # additional T1-T4
    "lordosis_skew": 0.6,      # <1 puts the lordosis low: about 2/3 of it in L4-S1 at 0.6 [K]
    "sagittal_balance": 0.0,   # z(T1 centre) - z(S1 centre) [m], used when sacral_slope_deg is None
    "sacral_slope_deg": None,  # None: solved from sagittal_balance
    # frontal / scoliosis
    "cobb_deg": 32.0,
    "apex": "T8/T9",
    "upper_end": "T5",
    "lower_end": "T12",
    "lumbar_apex": "L2",
    "lumbar_end": "L4",
    "convex_side": "right",
    "thoracic_split": 0.5,     # share of the main Cobb angle in the lower end vertebra's tilt
    "lumbar_ratio": 0.75,      # lumbar Cobb / main Cobb
    "proximal_ratio": 0.3,     # proximal thoracic Cobb / main Cobb
    "axial_rotation_deg": 12.0,
    "lumbar_rotation_ratio": 0.5,
    "wedge_fraction": 0.0,
    # discs
    "thoracic_disc_top_mm": 4.0,
    "thoracic_disc_bottom_mm": 6.0,
    # envelope [m]
    "chest_breadth": 0.26,
    "chest_depth": 0.18,
    "lateral_tissue": 0.015,
    "back_tissue": 0.015,
    "front_tissue": 0.010,
    "hip_breadth": 0.30,
    "hip_tissue": 0.03,
    # rib cage and sternum [m]
    "sternum_inclination_deg": 15.0,  # from vertical, lower end anterior [K]
    "sternum_scale": 0.88,
    "rib_height": 0.010,
    "rib_thickness": 0.005,
    "rib_head_gap": 0.002,
    "cartilage_gap": 0.004,
    "cartilage_radius": 0.0035,
    "rib_length_scale": "auto",    # 'auto': largest <= 1 leaving min_cartilage_fraction
    "min_cartilage_fraction": 0.2,  # of the path of ribs 1-7 left to the costal cartilage [K]
}

DEFAULTS: dict[str, dict[str, Any]] = {
    "scoliosis": dict(_COMMON),
    "healthy": dict(_COMMON, cobb_deg=3.0, axial_rotation_deg=1.0),
    # Lenke 5 type: the main curve thoracolumbar/lumbar (T10-L3, apex L1, convex left, the
    # common pattern of such curves), a compensating thoracic curve above it of half its
    # Cobb angle (T1-T10) and no curve below it (L3 returns level towards L4-L5)
    "lenke5": dict(_COMMON, upper_end="T10", apex="L1", lower_end="L3", lumbar_apex="L4", lumbar_end="L5",
                   lumbar_ratio=0.0, lumbar_rotation_ratio=0.0, proximal_ratio=0.5, convex_side="left"),
}
"""Generator parameters per preset (every key may be overridden in :func:`generate`)."""

_EX, _EY, _EZ = np.eye(3)


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _level(value: Any, key: str) -> float:
    """'T8' -> 8, 'T8/T9' -> 8.5, 'L2' -> 14, numbers pass (T1 = 1 ... L5 = 17, S1 = 18)."""
    if isinstance(value, bool):
        raise ValueError(f"option {key!r}: expected a level name like 'T8' or 'T8/T9' or a number, got {value!r}")
    if isinstance(value, (int, float)):
        v = float(value)
    elif isinstance(value, str):
        parts = [p.strip().upper() for p in value.split("/")]
        if not parts or any(p not in LEVEL_NUMBER for p in parts) or len(parts) > 2:
            raise ValueError(
                f"option {key!r}: unknown level {value!r}; use one of {list(LEVEL_NUMBER)} or two "
                "adjacent ones like 'T8/T9', or a level number (T1 = 1 ... L5 = 17)"
            )
        nums = [LEVEL_NUMBER[p] for p in parts]
        if len(nums) == 2 and abs(nums[1] - nums[0]) != 1:
            raise ValueError(f"option {key!r}: {value!r} must name two adjacent levels")
        v = float(np.mean(nums))
    else:
        raise ValueError(f"option {key!r}: expected a level name like 'T8' or a number, got {value!r}")
    if not 1.0 <= v <= 18.0:
        raise ValueError(f"option {key!r}: level {value!r} is outside T1 (1) .. S1 (18)")
    return v


def _smooth_cum(v: np.ndarray) -> np.ndarray:
    """Integral of a (1 - cos) bump, normalised: 0 at v<=0, 1 at v>=1, smooth."""
    v = np.clip(v, 0.0, 1.0)
    return v - np.sin(2 * np.pi * v) / (2 * np.pi)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _normal(psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit vector with frontal tilt psi (atan2(x, y)) and sagittal tilt theta (atan2(z, y))."""
    return _unit(np.stack([np.tan(psi), np.ones_like(psi), np.tan(theta)], axis=-1))


def _frames(axial: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(n, 3, 3) frames, columns (lateral, axial, anterior), rotated by phi about axial."""
    ant0 = _unit(_EZ - (axial @ _EZ)[:, None] * axial)
    lat0 = np.cross(axial, ant0)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    ant = c * ant0 + s * lat0
    lat = c * lat0 - s * ant0
    return np.stack([lat, axial, ant], axis=-1)


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


# --------------------------------------------------------------------------------------
# mesh primitives (closed, outward normals)
# --------------------------------------------------------------------------------------
def _hull(points: np.ndarray) -> trimesh.Trimesh:
    m = trimesh.convex.convex_hull(np.asarray(points, dtype=float))
    if not m.is_watertight:  # pragma: no cover - qhull always closes
        raise RuntimeError("convex hull is not closed")
    return m


def _box(center, axes, half) -> trimesh.Trimesh:
    """Box with orthonormal axes (3 columns) and half extents."""
    axes = np.asarray(axes, float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    pts = np.asarray(center, float) + (corners * np.asarray(half, float)) @ axes.T
    return _hull(pts)


def _elliptic_body(a: float, b: float, h: float, ws: float, wi: float, n: int = 28) -> trimesh.Trimesh:
    """Elliptic cylinder (semi-axes a along x, b along z) with endplates y = +-h/2 - x tan(w)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, z = a * np.cos(t), b * np.sin(t)
    top = np.stack([x, h / 2 - x * math.tan(ws), z], 1)
    bot = np.stack([x, -h / 2 - x * math.tan(wi), z], 1)
    return _hull(np.vstack([top, bot]))


def _tube(path: np.ndarray, half_w: float, half_h: float, n: int = 12) -> trimesh.Trimesh:
    """Tube with elliptic section swept along ``path`` (m, 3), capped at both ends.

    half_w is the semi-axis in the horizontal normal direction, half_h the one closest
    to vertical.
    """
    path = np.asarray(path, float)
    m = len(path)
    tan = np.gradient(path, axis=0)
    tan = _unit(tan)
    nrm = np.cross(_EY, tan)
    bad = np.linalg.norm(nrm, axis=1) < 1e-6
    nrm[bad] = np.cross(_EX, tan[bad])
    nrm = _unit(nrm)
    bin_ = np.cross(tan, nrm)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = (half_w * np.cos(a))[None, :, None] * nrm[:, None, :] + (half_h * np.sin(a))[None, :, None] * bin_[:, None, :]
    verts = (path[:, None, :] + ring).reshape(-1, 3)
    faces = []
    for i in range(m - 1):
        for j in range(n):
            p, q = i * n + j, i * n + (j + 1) % n
            faces.append([p, q, q + n])
            faces.append([p, q + n, p + n])
    c0, c1 = m * n, m * n + 1
    verts = np.vstack([verts, path[0], path[-1]])
    for j in range(n):
        faces.append([c0, (j + 1) % n, j])
        faces.append([c1, (m - 1) * n + j, (m - 1) * n + (j + 1) % n])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _concat(shells: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    mesh = trimesh.util.concatenate(shells)
    mesh.merge_vertices()
    return mesh


# --------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------
def _params(preset: str, overrides: dict[str, Any]) -> dict[str, Any]:
    if preset not in DEFAULTS:
        raise ValueError(f"unknown anatomy preset {preset!r}; valid presets: {sorted(DEFAULTS)}")
    p = dict(DEFAULTS[preset])
    for key, val in overrides.items():
        if key not in p:
            raise ValueError(f"unknown anatomy parameter {key!r}; valid parameters: {sorted(p)}")
        if val is not None:
            p[key] = val
    _validate(p)
    return p


_RANGES = {
    "age_scale": (0.5, 1.2), "age_years": (8.0, 20.0), "kyphosis_deg": (0.0, 80.0),
    "lordosis_deg": (0.0, 80.0), "lordosis_skew": (0.3, 1.5), "upper_kyphosis_deg": (0.0, 30.0), "sagittal_balance": (-0.1, 0.1),
    "cobb_deg": (0.0, 80.0), "thoracic_split": (0.1, 0.9), "lumbar_ratio": (0.0, 0.95),
    "proximal_ratio": (0.0, 0.9), "axial_rotation_deg": (0.0, 40.0), "lumbar_rotation_ratio": (0.0, 1.0),
    "wedge_fraction": (0.0, 0.9), "thoracic_disc_top_mm": (1.0, 10.0), "thoracic_disc_bottom_mm": (1.0, 12.0),
    "chest_breadth": (0.18, 0.40), "chest_depth": (0.12, 0.30), "lateral_tissue": (0.0, 0.05),
    "back_tissue": (0.0, 0.06), "front_tissue": (0.0, 0.05), "hip_breadth": (0.22, 0.45),
    "hip_tissue": (0.0, 0.08), "sternum_inclination_deg": (0.0, 40.0), "sternum_scale": (0.6, 1.2),
    "rib_height": (0.004, 0.02), "rib_thickness": (0.002, 0.01), "rib_head_gap": (0.0011, 0.01),
    "cartilage_gap": (0.001, 0.02), "cartilage_radius": (0.0015, 0.008),
    "min_cartilage_fraction": (0.05, 0.8),
}


def _validate(p: dict[str, Any]) -> None:
    if p["sacral_slope_deg"] is not None:
        v = p["sacral_slope_deg"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 70.0:
            raise ValueError(f"anatomy parameter 'sacral_slope_deg' = {v!r}: expected None or a number in [0, 70]")
    rl = p["rib_length_scale"]
    if rl != "auto" and (isinstance(rl, bool) or not isinstance(rl, (int, float)) or not 0.3 <= rl <= 1.5):
        raise ValueError(f"anatomy parameter 'rib_length_scale' = {rl!r}: expected 'auto' or a number in [0.3, 1.5]")
    for key, (lo, hi) in _RANGES.items():
        v = p[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"anatomy parameter {key!r}: expected a number in [{lo}, {hi}], got {v!r}")
        if not lo <= v <= hi:
            raise ValueError(f"anatomy parameter {key!r} = {v!r} is outside the valid range [{lo}, {hi}]")
    if p["convex_side"] not in ("right", "left"):
        raise ValueError(f"anatomy parameter 'convex_side' = {p['convex_side']!r}; valid: 'right', 'left'")
    lv = [_level(p[k], k) for k in ("upper_end", "apex", "lower_end", "lumbar_apex", "lumbar_end")]
    names = "upper_end < apex < lower_end < lumbar_apex < lumbar_end"
    if not (1.0 < lv[0] and all(a < b for a, b in zip(lv, lv[1:])) and lv[-1] < 18.0):
        raise ValueError(
            f"anatomy parameters must satisfy T1 < {names} < S1 (levels T1 = 1 .. L5 = 17); got "
            + ", ".join(f"{k}={p[k]!r}" for k in ("upper_end", "apex", "lower_end", "lumbar_apex", "lumbar_end"))
        )
    if p["thoracic_split"] > p["lumbar_ratio"] + 1e-12 and p["lumbar_ratio"] > 0:
        # lumbar Cobb = split*A + c with c >= 0
        raise ValueError(
            f"anatomy parameter 'lumbar_ratio' = {p['lumbar_ratio']} must be >= 'thoracic_split' = "
            f"{p['thoracic_split']} (the lumbar curve shares the lower end vertebra's tilt), or 0"
        )
    if p["proximal_ratio"] > 1 - p["thoracic_split"] + 1e-12:
        raise ValueError(
            f"anatomy parameter 'proximal_ratio' = {p['proximal_ratio']} must be <= 1 - thoracic_split "
            f"= {1 - p['thoracic_split']}"
        )


# --------------------------------------------------------------------------------------
# spine
# --------------------------------------------------------------------------------------
def _sizes(p):
    s = p["age_scale"] * 1e-3
    W = np.array(ADULT_ENDPLATE_WIDTH_MM) * s
    D = np.array(ADULT_BODY_DEPTH_MM) * s
    H = np.array(ADULT_BODY_HEIGHT_MM) * s
    thor = np.linspace(p["thoracic_disc_top_mm"], p["thoracic_disc_bottom_mm"], 11)
    disc = np.concatenate([thor, LUMBAR_DISC_MM]) * s  # disc below T1 .. below L5 (17)
    return W, D, H, disc


def _sagittal(p, theta_s1: float) -> np.ndarray:
    lev = np.arange(1, 18, dtype=float)
    g_l = _smooth_cum(np.clip((18.0 - lev) / 5.0, 0.0, 1.0) ** p["lordosis_skew"])
    g_t = _smooth_cum((12.0 - lev) / 8.0)
    g_u = _smooth_cum((4.0 - lev) / 3.0)
    return (theta_s1 - math.radians(p["lordosis_deg"]) * g_l + math.radians(p["kyphosis_deg"]) * g_t
            + math.radians(p["upper_kyphosis_deg"]) * g_u)


def _frontal_shape(p):
    """(tilt(level), rotation(level)) shapes for unit amplitude, sign of the convexity."""
    sgn = -1.0 if p["convex_side"] == "right" else 1.0  # apex displacement direction in X
    ue, ap, le, la, lle = (_level(p[k], k) for k in ("upper_end", "apex", "lower_end", "lumbar_apex", "lumbar_end"))
    split, lr, pr = p["thoracic_split"], p["lumbar_ratio"], p["proximal_ratio"]
    a, b = 1.0 - split, split
    c = max(lr - b, 0.0)
    top = a - pr
    x = np.array([1.0, ue, ap, le, la, lle, 18.0])
    tilt = -sgn * np.array([top, a, 0.0, -b, 0.0, c, 0.0])
    rot = sgn * np.array([0.0, 0.0, 1.0, 0.0, -p["lumbar_rotation_ratio"], 0.0, 0.0])
    if ue == 1.0:  # pragma: no cover - excluded by validation
        x, tilt, rot = x[1:], tilt[1:], rot[1:]
    return PchipInterpolator(x, tilt), PchipInterpolator(x, rot), (ue, ap, le)


def _normals(p, amp, theta, tilt_fn):
    lev = np.arange(1, 18, dtype=float)
    psi = amp * tilt_fn(lev)
    w = p["wedge_fraction"] * amp * (tilt_fn(lev - 0.5) - tilt_fn(lev + 0.5))
    axial = _normal(psi, theta)
    return psi, w, axial


def _endplates(axial, frames, w):
    lat = frames[:, :, 0]
    ax = frames[:, :, 1]
    sup = _unit(np.cos(w / 2)[:, None] * ax + np.sin(w / 2)[:, None] * lat)
    inf = _unit(np.cos(w / 2)[:, None] * ax - np.sin(w / 2)[:, None] * lat)
    return sup, inf


def _chain(p, n_s1, sup, inf, axial, H, disc):
    """Body centres from the S1 endplate (origin) upward; also disc centres."""
    n = len(VERTEBRAE)
    c = np.zeros((n, 3))
    discs = np.zeros((n, 3))
    p_below, n_below = np.zeros(3), n_s1
    for i in range(n - 1, -1, -1):
        d = _unit(n_below + inf[i])
        p_inf = p_below + disc[i] * d
        discs[i] = 0.5 * (p_below + p_inf)
        c[i] = p_inf + 0.5 * H[i] * axial[i]
        p_below, n_below = c[i] + 0.5 * H[i] * axial[i], sup[i]
    return c, discs


# --------------------------------------------------------------------------------------
# vertebra geometry (local frame: x lateral, y axial, z anterior; body centre at origin)
# --------------------------------------------------------------------------------------
def _vertebra_local(i: int, W, D, H, ws, wi, scale) -> tuple[list[trimesh.Trimesh], dict[str, np.ndarray]]:
    lumbar = i >= 12
    w, d, h = W[i], D[i], H[i]
    g = 0.0004  # gap between shells of one bone
    shells = [_elliptic_body(w / 2, d / 2, h, ws, wi)]
    pw = 0.2 * w                    # pedicle width
    px = 0.32 * w                   # pedicle centre |x|
    plen = (16.0 if lumbar else 12.0) * scale
    ph = 0.55 * h
    x_in = px - pw / 2
    z_front = -d / 2 * math.sqrt(1 - (2 * x_in / w) ** 2) - g
    z_back = -d / 2 - plen
    for s in (-1, 1):
        shells.append(_box([s * px, 0.1 * h, 0.5 * (z_front + z_back)], np.eye(3), [pw / 2, ph / 2, (z_front - z_back) / 2]))
    lam_t = 6.0 * scale
    lam_hx = px + pw / 2
    lam_c = np.array([0.0, 0.05 * h, z_back - g - lam_t / 2])
    shells.append(_box(lam_c, np.eye(3), [lam_hx, 0.4 * h, lam_t / 2]))
    # spinous process: posterior-caudal
    sp_len = (28.0 if lumbar else 32.0) * scale
    sp_ang = math.radians(10.0 if lumbar else 45.0)
    sp_sec = np.array([3.5, 9.0 if lumbar else 4.0]) * scale  # half width (x), half "height" in sagittal plane
    sp_dir = np.array([0.0, -math.sin(sp_ang), -math.cos(sp_ang)])
    sp_up = np.array([0.0, math.cos(sp_ang), -math.sin(sp_ang)])
    start = lam_c + np.array([0, 0, -lam_t / 2 - g])
    start = start + sp_up * 0  # starts at the lamina's posterior face
    sp_c = start + sp_dir * (sp_len / 2 + sp_sec[1] * math.tan(sp_ang))
    shells.append(_box(sp_c, np.stack([_EX, sp_up, -sp_dir], 1), [sp_sec[0], sp_sec[1], sp_len / 2]))
    # transverse processes: lateral and posterior from the pedicle-lamina junction
    tp_len = (22.0 if lumbar else 20.0) * scale * (0.45 if i in (10, 11) else 1.0)
    tp_ang = math.radians(5.0 if lumbar else 25.0)
    tp_half = np.array([3.0, 3.5]) * scale  # half section (y, perpendicular-in-plane)
    tips = {}
    for s in (-1, 1):
        dirx = np.array([s * math.cos(tp_ang), 0.0, -math.sin(tp_ang)])
        perp = np.array([s * math.sin(tp_ang), 0.0, math.cos(tp_ang)])  # anterior-ish normal of the TP
        root = np.array([s * (lam_hx + g), 0.15 * h, z_back - lam_t / 2])
        c = root + dirx * tp_len / 2
        axes = np.stack([dirx, _EY, np.cross(dirx, _EY)], 1)
        shells.append(_box(c, axes, [tp_len / 2, tp_half[0], tp_half[1]]))
        tips[s] = (root + dirx * tp_len, perp, tp_half[1])
    return shells, {"tp_tips": tips}


# --------------------------------------------------------------------------------------
# generator
# --------------------------------------------------------------------------------------
def generate(preset: str = "scoliosis", **overrides: Any) -> Subject:
    """Build a synthetic standing adolescent torso skeleton.

    preset    : 'scoliosis' (Lenke 1, Cobb 32 deg, AAR 12 deg), 'healthy' (3 deg, 1 deg) or
                'lenke5' (a thoracolumbar/lumbar main curve T10-L3, Cobb 32 deg, convex left)
    overrides : any key of ``DEFAULTS[preset]`` (None keeps the preset's value)
    Returns a :class:`~exutorso.geometry.subject.Subject` with 41 bones, endplates, frames, rib
    heads, ``skin=None`` and ``meta`` (parameters and measured numbers).
    """
    p = _params(preset, overrides)
    scale = p["age_scale"] * 1e-3  # adult mm -> adolescent m
    W, D, H, disc = _sizes(p)
    n = len(VERTEBRAE)
    lev = np.arange(1, 18, dtype=float)
    tilt_fn, rot_fn, (ue, ap, le) = _frontal_shape(p)
    zero = np.zeros(n)

    # --- sagittal balance on the symmetric reference spine -----------------------------
    def ref_spine(theta_s1):
        theta = _sagittal(p, theta_s1)
        axial = _normal(zero, theta)
        fr = _frames(axial, zero)
        n_s1 = _normal(np.array([0.0]), np.array([theta_s1]))[0]
        c, dc = _chain(p, n_s1, axial, axial, axial, H, disc)
        return theta, axial, fr, n_s1, c, dc

    def balance(theta_s1):
        c = ref_spine(theta_s1)[4]
        return c[0, 2] - p["sagittal_balance"]

    if p["sacral_slope_deg"] is None:
        theta_s1 = brentq(balance, math.radians(-10), math.radians(75), xtol=1e-12)
    else:
        theta_s1 = math.radians(p["sacral_slope_deg"])
    theta, axial0, frames0, n_s1, c0, _ = ref_spine(theta_s1)

    # --- frontal curve: amplitude for the target Cobb -----------------------------------
    main_idx = [i for i in range(n) if ue - 1e-9 <= lev[i] <= le + 1e-9]

    def cobb_of(amp):
        psi, w, axial = _normals(p, amp, theta, tilt_fn)
        fr = _frames(axial, zero)
        sup, inf = _endplates(axial, fr, w)
        return cobb_angle(sup, inf, VERTEBRAE)

    target = p["cobb_deg"]
    if target > 0:
        hi = math.radians(target) * 1.5 + 0.01
        while cobb_of(hi)[0] < target:
            hi *= 1.5
        amp = brentq(lambda a: cobb_of(a)[0] - target, 0.0, hi, xtol=1e-14, rtol=1e-14)
    else:
        amp = 0.0
    psi, w, axial = _normals(p, amp, theta, tilt_fn)

    def rot_of(r):
        fr = _frames(axial, r * rot_fn(lev))
        return max(abs(axial_rotation(fr[i])) for i in main_idx)

    aar = p["axial_rotation_deg"]
    if aar > 0:
        hi = math.radians(aar) * 1.5 + 0.01
        while rot_of(hi) < aar:
            hi *= 1.5
        ramp = brentq(lambda r: rot_of(r) - aar, 0.0, hi, xtol=1e-14, rtol=1e-14)
    else:
        ramp = 0.0
    phi = ramp * rot_fn(lev)
    frames = _frames(axial, phi)
    sup, inf = _endplates(axial, frames, w)
    c, disc_c = _chain(p, n_s1, sup, inf, axial, H, disc)

    # --- vertebra meshes ------------------------------------------------------------------
    bones: list[Bone] = []
    local_info = []
    vmesh = {}
    vmesh0 = {}
    for i, name in enumerate(VERTEBRAE):
        shells, info = _vertebra_local(i, W, D, H, w[i] / 2, -w[i] / 2, scale)
        local = _concat(shells)
        local_info.append(info)
        m = local.copy()
        m.vertices = c[i] + local.vertices @ frames[i].T
        m0 = local.copy()
        m0.vertices = c0[i] + local.vertices @ frames0[i].T
        vmesh[name], vmesh0[name] = m, m0
        bones.append(Bone(name=name, kind="vertebra", mesh=m, com=np.asarray(m.center_mass, float)))

    # --- pelvis ---------------------------------------------------------------------------
    pelvis = _pelvis(p, n_s1, W[-1], D[-1], scale)
    bones.append(Bone(name="pelvis", kind="pelvis", mesh=pelvis, com=np.asarray(pelvis.center_mass, float)))

    # --- sternum (reference, midline) -----------------------------------------------------
    st = _sternum_geometry(p, c0, frames0, D, disc, vmesh0)

    # --- ribs -----------------------------------------------------------------------------
    rib_meshes, cart_shells, rib_meta = _ribs(p, c, frames, c0, frames0, W, D, H, local_info, st, scale)
    sternum = _concat(st["shells"] + cart_shells)
    bones.append(Bone(name="sternum", kind="sternum", mesh=sternum, com=np.asarray(sternum.center_mass, float)))
    for name in RIBS:
        m = rib_meshes[name]
        bones.append(Bone(name=name, kind="rib", mesh=m, com=np.asarray(m.center_mass, float)))

    endplates = {name: (sup[i].copy(), inf[i].copy()) for i, name in enumerate(VERTEBRAE)}
    frame_d = {name: frames[i].copy() for i, name in enumerate(VERTEBRAE)}
    rib_heads = {r: f"T{int(r[5:])}" for r in RIBS}

    # --- measured numbers -----------------------------------------------------------------
    cobb, up_end, lo_end = cobb_angle(sup, inf, VERTEBRAE)
    rots = np.array([axial_rotation(frames[i]) for i in range(n)])
    api = main_idx[int(np.argmax(np.abs(rots[main_idx])))]
    i_le, i_ue = VERTEBRAE.index(lo_end), VERTEBRAE.index(up_end)
    lum = [i for i in range(i_le, n)]
    lcobb = cobb_angle(sup[lum], inf[lum], [VERTEBRAE[i] for i in lum])
    prox = list(range(0, i_ue + 1))
    pcobb = cobb_angle(sup[prox], inf[prox], [VERTEBRAE[i] for i in prox]) if len(prox) > 1 else (0.0, "", "")
    t4, t12, l1, l5 = (VERTEBRAE.index(k) for k in ("T4", "T12", "L1", "L5"))
    top_sup = c[0] + 0.5 * H[0] * axial[0]
    arc = float(sum(H) + sum(disc))
    meta = {
        "generator": "exutorso.geometry.anatomy.generate",
        "preset": preset,
        "params": {k: (v if not isinstance(v, np.generic) else v.item()) for k, v in p.items()},
        "units": "m, deg",
        "origin": "centre of the S1 superior endplate",
        "cobb_target_deg": float(target),
        "cobb_deg": cobb,
        "cobb_upper_end": up_end,
        "cobb_lower_end": lo_end,
        "lumbar_cobb_deg": lcobb[0],
        "lumbar_cobb_ends": [lcobb[1], lcobb[2]],
        "proximal_cobb_deg": pcobb[0],
        "apex_level": float(ap),
        "apex_param": p["apex"],
        "apical_vertebra": VERTEBRAE[api],
        "apical_axial_rotation_deg": float(rots[api]),
        "axial_rotation_target_deg": float(aar),
        "axial_rotation_deg": {k: float(v) for k, v in zip(VERTEBRAE, rots)},
        "frontal_tilt_deg": {k: float(np.degrees(frontal_tilt(axial[i]))) for i, k in enumerate(VERTEBRAE)},
        "convention_sagittal": "features.sagittal_angle: kyphosis = superior T4 vs inferior T12; "
        "lordosis = superior L1 vs S1 endplate (also L1-L5 given)",
        "kyphosis_T4_T12_deg": sagittal_angle(sup[t4], inf[t12]),
        "lordosis_L1_S1_deg": sagittal_angle(sup[l1], n_s1),
        "lordosis_L1_L5_deg": sagittal_angle(sup[l1], inf[l5]),
        "sacral_slope_deg": float(math.degrees(theta_s1)),
        "s1_normal": n_s1.tolist(),
        "s1_centre": [0.0, 0.0, 0.0],
        "t1_s1_arc_length": arc,
        "t1_s1_distance": float(np.linalg.norm(top_sup)),
        "coronal_offset_T1": float(c[0, 0]),
        "sagittal_offset_T1": float(c[0, 2]),
        "max_lateral_deviation": float(c[np.argmax(np.abs(c[:, 0])), 0]),
        "body_centres": {k: c[i].tolist() for i, k in enumerate(VERTEBRAE)},
        "disc_centres": {f"{VERTEBRAE[i]}-{VERTEBRAE[i + 1] if i + 1 < n else 'S1'}": disc_c[i].tolist() for i in range(n)},
        "body_width": {k: float(W[i]) for i, k in enumerate(VERTEBRAE)},
        "body_depth": {k: float(D[i]) for i, k in enumerate(VERTEBRAE)},
        "body_height": {k: float(H[i]) for i, k in enumerate(VERTEBRAE)},
        "disc_height_below": {k: float(disc[i]) for i, k in enumerate(VERTEBRAE)},
        "sternum": {k: v for k, v in st.items() if k != "shells" and k != "_geom"},
        "ribs": rib_meta,
        "rib_joint_convention": "rib surface and vertebra surface are disjoint: rib heads sit "
        "rib_head_gap outside the vertebral body by construction; costal cartilages start "
        "cartilage_gap beyond the rib's anterior end",
        "envelope": {k: p[k] for k in ("chest_breadth", "chest_depth", "hip_breadth", "lateral_tissue",
                                       "back_tissue", "front_tissue", "hip_tissue")},
    }
    meta["ribcage_breadth"] = float(rib_meta["cage_breadth"])
    meta["ribcage_depth"] = float(rib_meta["cage_depth"])
    return Subject(name=f"synthetic-{preset}", bones=bones, endplates=endplates, frames=frame_d,
                   rib_heads=rib_heads, skin=None, meta=meta)


# --------------------------------------------------------------------------------------
# pelvis
# --------------------------------------------------------------------------------------
def _pelvis(p, n_s1, w_l5, d_l5, scale) -> trimesh.Trimesh:
    half_b = 0.5 * (p["hip_breadth"] - 2 * p["hip_tissue"])  # iliac crest half breadth
    a_s1 = _unit(np.cross(_EX, n_s1))  # anterior direction in the S1 plane
    # sacrum: S1 endplate ellipse, alae, body tapering to the apex
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    top = np.outer(0.5 * w_l5 * np.cos(t), _EX) + np.outer(0.5 * d_l5 * np.sin(t), a_s1)
    down = -n_s1
    pts = [top]
    ala_x = 0.30 * half_b
    for s in (-1, 1):
        pts.append(np.array([s * ala_x * _EX + 12 * scale * down - 8 * scale * a_s1,
                             s * ala_x * _EX + 35 * scale * down - 15 * scale * a_s1,
                             s * 0.8 * ala_x * _EX + 55 * scale * down - 18 * scale * a_s1]))
    tip = 100 * scale * down + 15 * scale * a_s1
    pts.append(np.array([tip + 10 * scale * _EX, tip - 10 * scale * _EX, tip - 8 * scale * a_s1]))
    sacrum = _hull(np.vstack(pts))
    shells = [sacrum]
    # iliac wings (x as fraction of the crest half breadth, y and z [adult mm])
    wing = np.array([
        [0.38, 0.0, -50.0],    # PSIS
        [0.70, 35.0, -40.0],   # posterior crest
        [0.95, 45.0, -5.0],    # crest top (tubercle)
        [0.90, 5.0, 55.0],     # ASIS
        [0.72, -35.0, 55.0],   # AIIS
        [0.62, -90.0, 30.0],   # acetabulum (bottom)
        [0.40, -60.0, -40.0],  # greater sciatic notch / SI bottom
    ])
    for s in (-1, 1):
        q = np.stack([s * wing[:, 0] * half_b, wing[:, 1] * scale, wing[:, 2] * scale], 1)
        thick = 5.0 * scale
        shells.append(_hull(np.vstack([q + s * thick * _EX, q - s * thick * _EX])))
    # pubic bar (superior rami and symphysis)
    pub = []
    for s in (-1, 1):
        pub += [[s * 0.5 * half_b, -85 * scale, 45 * scale], [s * 0.08 * half_b, -100 * scale, 80 * scale]]
    pub = np.array(pub)
    shells.append(_hull(np.vstack([pub + [0, 6 * scale, 0], pub - [0, 6 * scale, 0],
                                   pub + [0, 0, 5 * scale], pub - [0, 0, 5 * scale]])))
    return _concat(shells)


# --------------------------------------------------------------------------------------
# sternum
# --------------------------------------------------------------------------------------
def _sternum_geometry(p, c0, frames0, D, disc, vmesh0) -> dict[str, Any]:
    ss = p["sternum_scale"] * 1e-3
    lm, lb, lx = 50.0 * ss, 95.0 * ss, 25.0 * ss
    wm_top, wm_bot, wb, wx = 45.0 * ss, 30.0 * ss, 30.0 * ss, 15.0 * ss
    th = 13.0 * ss
    gap = 0.001
    # jugular notch at the height of the T2/T3 disc; the sternum inclined by
    # sternum_inclination_deg (lower end anterior); its anterior surface at the height of
    # T5 (nipple level [K]) lies chest_depth - front_tissue in front of the posterior skin
    # (back_tissue behind the most posterior point of T5)
    y_top = float(0.5 * (c0[1, 1] + c0[2, 1]))
    t5 = VERTEBRAE.index("T5")
    z_skin_back = float(vmesh0["T5"].vertices[:, 2].min()) - p["back_tissue"]
    z_ant5 = z_skin_back + p["chest_depth"] - p["front_tissue"]
    y5 = float(c0[t5, 1])
    incl = math.radians(p["sternum_inclination_deg"])
    t_st = np.array([0.0, -math.cos(incl), math.sin(incl)])   # down the sternum
    n_st = np.array([0.0, math.sin(incl), math.cos(incl)])    # anterior normal
    # anterior surface point at height y5: top + s t + th n, solve s from the height
    s5 = (y_top + th * n_st[1] - y5) / math.cos(incl)
    z_top = float(z_ant5 - s5 * t_st[2] - th * n_st[2])
    inlet = z_top - float(c0[0, 2] + 0.5 * D[0])
    if inlet < 0.015:
        raise ValueError(
            f"sternum: chest_depth={p['chest_depth']} with sternum_inclination_deg="
            f"{p['sternum_inclination_deg']} puts the manubrium only {inlet * 1e3:.1f} mm in front of T1; "
            "increase chest_depth or decrease sternum_inclination_deg"
        )
    top = np.array([0.0, y_top, z_top])

    def pt(s, x, d):
        return top + s * t_st + x * _EX + d * n_st

    def plate(s0, s1, w0, w1, t):
        q = [pt(s, sx * ww / 2, dd) for (s, ww) in ((s0, w0), (s1, w1)) for sx in (-1, 1) for dd in (0, t)]
        return _hull(np.array(q))

    s_m0, s_m1 = 0.0, lm
    s_b0, s_b1 = lm + gap, lm + gap + lb
    s_x0, s_x1 = s_b1 + gap, s_b1 + gap + lx
    shells = [plate(s_m0, s_m1, wm_top, wm_bot, th), plate(s_b0, s_b1, wb, wb * 1.05, th),
              plate(s_x0, s_x1, wx, 0.4 * wx, 0.6 * th)]

    def half_width(s):
        if s <= s_m1:
            return 0.5 * (wm_top + (wm_bot - wm_top) * s / lm)
        if s <= s_b1:
            return 0.5 * wb * (1 + 0.05 * (s - s_b0) / lb)
        return 0.5 * wx * (1 - 0.6 * (s - s_x0) / lx)

    attach = []  # (s, depth) for ribs 1..10
    attach.append((0.3 * lm, 0.5 * th))
    attach.append((lm + gap / 2, 0.5 * th))
    for f in STERNAL_BODY_ATTACH:
        attach.append((s_b0 + f * lb, 0.5 * th))
    for f in XIPHOID_ATTACH:
        attach.append((s_x0 + f * lx, 0.3 * th))
    return {
        "shells": shells,
        "inclination_deg": float(math.degrees(incl)),
        "length": float(s_x1),
        "thickness": float(th),
        "jugular_notch": top.tolist(),
        "inlet_depth": float(inlet),
        "_geom": (top, t_st, n_st, half_width, attach, th),
        "posterior_skin_z_T5": z_skin_back,
    }


# --------------------------------------------------------------------------------------
# ribs
# --------------------------------------------------------------------------------------
def _rib_lengths(p) -> np.ndarray:
    yrs = max(0.0, 20.0 - p["age_years"])
    L = np.array(ADULT_RIB_ARC_MM, float)
    out = L.copy()
    out[:10] = L[:10] - np.array(RIB_GROWTH_MM_PER_YR) * yrs
    f10 = out[9] / L[9]
    out[10:] = L[10:] * f10
    return out * 1e-3


def _ribs(p, c, frames, c0, frames0, W, D, H, local_info, st, scale):
    top, t_st, n_st, half_width, attach, th = st["_geom"]
    a_max = 0.5 * p["chest_breadth"] - p["lateral_tissue"] - 0.5 * p["rib_thickness"]
    lengths = _rib_lengths(p)
    r_th, r_h = 0.5 * p["rib_thickness"], 0.5 * p["rib_height"]
    gap = p["rib_head_gap"]
    cg = p["cartilage_gap"]
    rc = p["cartilage_radius"]
    spacing = float(np.mean(-np.diff(c0[:12, 1])))
    meshes: dict[str, trimesh.Trimesh] = {}
    cart: list[trimesh.Trimesh] = []
    meta: dict[str, Any] = {"length_target": {}, "length": {}, "path_length": {}, "cartilage_length": {},
                            "clamped": []}
    paths = []
    xs_all, zs_all = [], []
    for k in range(12):  # rib k+1 at vertebra T(k+1)
        i = k
        w, d, h = W[i], D[i], H[i]
        dR = frames[i] @ frames0[i].T
        for side, s in (("L", 1.0), ("R", -1.0)):
            name = f"rib_{side}{k + 1}"
            # local head: outside the body ellipse at 40 deg posterolateral
            beta = math.radians(30.0)
            e = np.array([s * w / 2 * math.cos(beta), 0.0, -d / 2 * math.sin(beta)])
            ne = _unit(np.array([s * math.cos(beta) / (w / 2), 0.0, -math.sin(beta) / (d / 2)]))
            head_loc = e + ne * (max(r_th, r_h) + gap) + np.array([0.0, 0.2 * h, 0.0])
            tip, perp, tp_h = local_info[i]["tp_tips"][int(s)]
            tub_loc = tip + perp * (tp_h + r_th + max(gap, 0.002)) + np.array([s * 0.002, -0.15 * h, 0.0])
            head = c0[i] + frames0[i] @ head_loc
            tub = c0[i] + frames0[i] @ tub_loc
            # ring in the global horizontal plane
            a = a_max * RIB_WIDTH_FRACTION[k]
            x_ang = abs(tub[0]) + 22.0 * scale
            z_ang = tub[2] - 12.0 * scale
            y_ang = tub[1] - 0.003
            if k < 7:
                s_att, dep = attach[k]
                x_f = half_width(s_att) + 0.001
                P = top + s_att * t_st + dep * n_st
                y_f, z_f = P[1], P[2]
            else:
                y_f = head[1] - RIB_DROP_LEVELS[k - 7] * spacing
                s_f = (top[1] - y_f) / (-t_st[1])
                z_f = float((top + s_f * t_st + 0.5 * th * n_st)[2])
                x_f = 0.35 * a
            a_eff = max(a, x_ang * 1.05, x_f * 1.05)
            phi_a = math.asin(x_ang / a_eff)
            phi_f = math.pi - math.asin(x_f / a_eff)
            b = (z_f - z_ang) / (math.cos(phi_a) - math.cos(phi_f))
            zc = z_ang + b * math.cos(phi_a)
            ph = np.linspace(phi_a, phi_f, 48)
            u = (ph - phi_a) / (phi_f - phi_a)
            ring = np.stack([s * a_eff * np.sin(ph), y_ang + (y_f - y_ang) * _smoothstep(u), zc - b * np.cos(ph)], 1)
            ctrl = np.vstack([head, tub, ring])
            seg = np.linalg.norm(np.diff(ctrl, axis=0), axis=1)
            tpar = np.concatenate([[0.0], np.cumsum(np.sqrt(seg))])
            spl = CubicSpline(tpar, ctrl, axis=0, bc_type="natural")
            dense = spl(np.linspace(0, tpar[-1], 600))
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
            total = arc[-1]
            tau_ang = arc[np.argmin(np.linalg.norm(dense - ring[0], axis=1))]
            # blend: rigid with the vertebra up to the angle, into the symmetric cage at the end
            wgt = _smoothstep((arc - tau_ang) / (total - tau_ang))
            moved = c[i] + (dense - c0[i]) @ dR.T
            path = wgt[:, None] * dense + (1 - wgt[:, None]) * moved
            paths.append((k, side, s, name, path, arc, total))
    # rib length scale: the table's proportions, shortened if the sternal ribs would leave
    # less than min_cartilage_fraction of their path to the costal cartilage
    if p["rib_length_scale"] == "auto":
        lim = min((1 - p["min_cartilage_fraction"]) * tot / lengths[k] for k, _, _, _, _, _, tot in paths if k < 7)
        rscale = min(1.0, lim)
    else:
        rscale = float(p["rib_length_scale"])
    meta["length_scale"] = rscale
    for k, side, s, name, path, arc, total in paths:
        L_t = lengths[k] * rscale
        if k < 10:
            L = min(L_t, total - cg - 0.01)
        else:
            L = min(L_t, total)
        if L < L_t - 1e-12:
            meta["clamped"].append(name)
        end = int(np.searchsorted(arc, L))
        rib_path = _resample(path[: end + 1], arc[: end + 1], 0.004)
        meshes[name] = _tube(rib_path, r_th, r_h)
        meta["length_target"][name] = float(lengths[k])
        meta["length"][name] = float(arc[end])
        meta["path_length"][name] = float(total)
        xs_all.append(np.abs(path[: end + 1, 0]).max() + r_th)
        zs_all.append((path[: end + 1, 2].min() - r_h, path[: end + 1, 2].max()))
        if k < 10:
            j0 = int(np.searchsorted(arc, arc[end] + cg))
            if k < 7:
                cpath = _resample(path[j0:], arc[j0:], 0.004)
            else:
                p0 = path[j0]
                t0 = _unit(path[min(j0 + 1, len(path) - 1)] - path[j0 - 1])
                s_att, dep = attach[k]
                P1 = top + s_att * t_st + dep * n_st + s * (half_width(s_att) + rc + 0.001) * _EX
                ln = float(np.linalg.norm(P1 - p0))
                m1 = _unit(np.array([-s, 0.6, 0.0])) * ln
                uu = np.linspace(0, 1, 40)[:, None]
                h00, h10 = 2 * uu**3 - 3 * uu**2 + 1, uu**3 - 2 * uu**2 + uu
                h01, h11 = -2 * uu**3 + 3 * uu**2, uu**3 - uu**2
                cpath = h00 * p0 + h10 * (t0 * ln) + h01 * P1 + h11 * m1
            cart.append(_tube(cpath, rc, rc, n=10))
            meta["cartilage_length"][name] = float(np.sum(np.linalg.norm(np.diff(cpath, axis=0), axis=1)))
    meta["cage_breadth"] = 2 * float(max(xs_all))
    meta["cage_depth"] = float(max(z for _, z in zs_all) - min(z for z, _ in zs_all))
    return meshes, cart, meta


def _resample(path: np.ndarray, arc: np.ndarray, step: float) -> np.ndarray:
    """Points along a polyline at about ``step`` spacing (keeps both ends)."""
    L = arc[-1] - arc[0]
    m = max(int(math.ceil(L / step)), 2) + 1
    t = np.linspace(arc[0], arc[-1], m)
    return np.stack([np.interp(t, arc, path[:, j]) for j in range(3)], 1)
