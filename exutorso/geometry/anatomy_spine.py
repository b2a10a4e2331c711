"""The spine and pelvis of the synthetic skeleton (:mod:`exutorso.geometry.anatomy`): the
vertebral levels, the sizes of the vertebral bodies and discs, the shapes of the sagittal and
frontal curves (their amplitudes are solved by :func:`~exutorso.geometry.anatomy.generate`),
the chain of bodies up from the S1 endplate, the shells of a vertebra and the pelvis.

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

Optional frontal wedging (``wedge_fraction``, default 0): that fraction of the local
change of frontal tilt per level is put into the vertebral body (superior and inferior
endplates tilted by +-w/2 about the body's anterior axis; the body mesh follows).

Vertebrae: body (elliptic cylinder) + 2 pedicles + lamina + spinous process + 2 transverse
processes, in the vertebra's local frame (x lateral, y axial, z anterior; body centre at the
origin).

Pelvis: sacrum (convex hull below the S1 endplate, which is the pelvis's top surface,
at the origin of the global frame), two iliac wings and a pubic bar; iliac crest breadth
``hip_breadth`` - 2 ``hip_tissue`` (hip breadth 29-32 cm skin [K]). L5 sits on the
L5-S1 disc (8.8 mm x age_scale) above the S1 endplate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

from .anatomy_shells import _EX, _EY, _box, _concat, _elliptic_body, _hull, _normal, _smooth_cum, _unit
from .subject import VERTEBRAE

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

LEVEL_NUMBER = {name: i + 1 for i, name in enumerate(VERTEBRAE)} | {"S1": 18}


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
