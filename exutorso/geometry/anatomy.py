"""Synthetic standing adolescent (about 14 years) torso skeleton from published anatomy.

:func:`generate` builds a :class:`exutorso.geometry.subject.Subject` with 43 bones (T1..T12,
L1..L5, pelvis, sternum with costal cartilages, rib_L1..rib_L12, rib_R1..rib_R12) from
numbers collected in ``docs/anatomy.md`` (tags [V] read in a source, [A] abstract only,
[K] general knowledge/assumption; docs/anatomy.md, "Confidence tags"). Every number
is a parameter (see :data:`DEFAULTS`); the sources are given with the code that uses them:

* the vertebral bodies, discs, wedging and pelvis: :mod:`~exutorso.geometry.anatomy_spine`;
* the rib cage, costal cartilages and sternum: :mod:`~exutorso.geometry.anatomy_ribcage`;
* the closed shells every bone is made of: :mod:`~exutorso.geometry.anatomy_shells`;
* the curves of the spine, solved here for their measured angles: below.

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

Frame: X = subject's left, Y = cranial, Z = anterior; metres, float64. The global origin
is the centre of the S1 superior endplate. Deterministic (no randomness).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import brentq

from .anatomy_ribcage import (  # noqa: F401  (the tables: importable from here as before)
    ADULT_RIB_ARC_MM, RIB_DROP_LEVELS, RIB_GROWTH_MM_PER_YR, RIB_WIDTH_FRACTION, STERNAL_BODY_ATTACH, XIPHOID_ATTACH,
    _ribs, _sternum_geometry,
)
from .anatomy_shells import _concat, _frames, _normal
from .anatomy_spine import (  # noqa: F401  (the tables and levels: importable from here as before)
    ADULT_BODY_DEPTH_MM, ADULT_BODY_HEIGHT_MM, ADULT_ENDPLATE_WIDTH_MM, LEVEL_NUMBER, LUMBAR_DISC_MM, _chain,
    _endplates, _frontal_shape, _level, _normals, _pelvis, _sagittal, _sizes, _vertebra_local,
)
from .features import axial_rotation, cobb_angle, frontal_tilt, sagittal_angle
from .subject import RIBS, VERTEBRAE, Bone, Subject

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

