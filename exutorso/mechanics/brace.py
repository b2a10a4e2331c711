"""The brace as a shape: a Boston-type thoraco-lumbo-sacral shell, generated from the
subject's skin or read from a mesh file, as smooth radial surfaces for contact.

Data path: skin surface (trimesh) -> axis and radial samples ``R(Y, phi)`` -> brace
design (liner gap, trim lines, posterior opening, pads, reliefs) -> two rigid halves
(:class:`RadialSurface` each) -> :mod:`exutorso.mechanics.contact`.

Geometry, in the brace's rest frame (the global rest frame of the subject):

* the **axis** ``c(Y) = (c_x(Y), c_z(Y))`` is the smoothed centroid of the skin's
  horizontal sections (:func:`exutorso.geometry.skinmap.ring_centres`);
* a point ``y`` has height ``Y = y_1``, radius ``rho = |(y_0, y_2) - c(Y)|`` and angle
  ``phi = atan2(y_2 - c_z, y_0 - c_x)`` about the axis, with the convention of
  :mod:`exutorso.geometry.skinmap` (0 = left, pi/2 = anterior, pi = right, -pi/2 = posterior);
* the inner surface of a half is ``rho = R(Y, phi)``, a tensor-product cubic B-spline
  (C^2) interpolating samples on a regular ``(Y, phi)`` grid (periodic in ``phi``), so
  ``psi(y) = rho - R(Y, phi)`` is a smooth level-set function: ``psi > 0`` is
  penetration of the brace, ``grad psi`` the outward normal direction of the surface.

Design of the generated brace (:func:`design_brace`): ``R = R_skin + liner_gap`` inside
the trim lines (``trim_levels``: top below the axillae, bottom over the pelvis), minus
a smooth inward bump per **pad** (``depth cos^2(pi r / 2)`` for ``r < 1``, ``r^2 =
(dY / (h/2))^2 + (ds / (w/2))^2``, ``ds`` arc length), plus an outward relief (window)
opposite each pad on request. Beyond the trim lines and the edges of each half the
surface **flares** outward (quadratically, ``flare_m`` at 3 cm beyond the edge), as real
brace shells do, so contact fades smoothly at the edges instead of switching off.
The shell opens posteriorly (``opening_deg`` wide, centred at ``opening_angle_deg``) and
its two halves (left and right of the anterior midline) are separate rigid bodies
joined at the front by a hinge and across the opening by straps (:mod:`exutorso.mechanics.contact`).

The pads are stored separately from the base surface (``R = R_base - s R_pads``) so
that the contact solve can push them in gradually (load factor ``s``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla

from ..geometry.skinmap import level_height, ring_centres, vertebra_heights
from ..validation import self_intersections

TWO_PI = 2.0 * np.pi


# ------------------------------------------------------------------ cubic B-splines
def _bspline_basis(t):
    """Uniform cubic B-spline basis ``(4, ...)`` and its derivative at local ``t`` in [0, 1)
    (complex-step safe: ``t`` may be complex)."""
    t2, t3 = t * t, t * t * t
    b = [(1 - t) ** 3 / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6, t3 / 6]
    d = [-(1 - t) ** 2 / 2, (3 * t2 - 4 * t) / 2, (-3 * t2 + 2 * t + 1) / 2, t2 / 2]
    return b, d


def _cell(u, n: int):
    """Cell index (from the real part) and local coordinate of the knot coordinate ``u``."""
    i = np.floor(np.real(u)).astype(int)
    return i, u - i


def _interp_ctrl_1d(s: np.ndarray, axis: int, periodic: bool) -> np.ndarray:
    """Control values of the uniform cubic B-spline interpolating ``s`` at the knots along
    ``axis`` (``(c[i-1] + 4 c[i] + c[i+1]) / 6 = s[i]``); non-periodic ends use ghost
    values ``c[-1] = 2 c[0] - c[1]`` (zero second derivative)."""
    s = np.moveaxis(np.asarray(s, float), axis, 0)
    n = s.shape[0]
    if periodic:
        lam = (4 + 2 * np.cos(TWO_PI * np.arange(n) / n)) / 6
        c = np.real(np.fft.ifft(np.fft.fft(s, axis=0) / lam.reshape((-1,) + (1,) * (s.ndim - 1)), axis=0))
    else:
        # with the ghost values the end rows become s[0] = c[0], s[n-1] = c[n-1]
        ab = np.zeros((3, n))
        ab[0, 2:] = 1 / 6
        ab[1, :] = 4 / 6
        ab[2, :-2] = 1 / 6
        ab[1, 0] = ab[1, -1] = 1.0
        ab[0, 1] = ab[2, -2] = 0.0
        c = sla.solve_banded((1, 1), ab, s.reshape(n, -1)).reshape(s.shape)
    return np.moveaxis(c, 0, axis)


def _ghost(c: np.ndarray, axis: int = 0) -> np.ndarray:
    """Pad control values by two ghost layers on both ends along ``axis`` (linear
    extrapolation, matching the zero-second-derivative end condition)."""
    c = np.moveaxis(c, axis, 0)
    lo = [2 * c[0] - c[1], 3 * c[0] - 2 * c[1]]
    hi = [2 * c[-1] - c[-2], 3 * c[-1] - 2 * c[-2]]
    out = np.concatenate([lo[1][None], lo[0][None], c, hi[0][None], hi[1][None]])
    return np.moveaxis(out, 0, axis)


@dataclass
class Grid:
    """A regular ``(Y, phi)`` grid: ``Y = y0 + i dy`` (``ny`` rows), ``phi = -pi + j dphi``
    (``nphi`` columns, periodic)."""

    y0: float
    dy: float
    ny: int
    nphi: int

    @property
    def dphi(self) -> float:
        return TWO_PI / self.nphi

    @property
    def Y(self) -> np.ndarray:
        return self.y0 + self.dy * np.arange(self.ny)

    @property
    def phi(self) -> np.ndarray:
        return -np.pi + self.dphi * np.arange(self.nphi)


@dataclass
class Axis:
    """The brace axis ``c(Y)``: a cubic B-spline of the section centroids (``(ny, 2)`` control
    values ``(c_x, c_z)`` on the grid's Y knots, with ghosts)."""

    grid: Grid
    ctrl: np.ndarray  # (ny + 4, 2)

    @classmethod
    def fit(cls, grid: Grid, points: np.ndarray) -> "Axis":
        my, mc = ring_centres(points)
        c = np.column_stack([np.interp(grid.Y, my, mc[:, 0]), np.interp(grid.Y, my, mc[:, 1])])
        return cls(grid, _ghost(_interp_ctrl_1d(c, 0, periodic=False)))

    def __call__(self, Y):
        """``(c_x, c_z, dc_x/dY, dc_z/dY)`` at heights ``Y`` (complex-step safe)."""
        g = self.grid
        u = (Y - g.y0) / g.dy
        i, t = _cell(u, g.ny)
        i = np.clip(i, -1, g.ny - 1)
        t = u - i
        b, d = _bspline_basis(t)
        out = [0.0, 0.0, 0.0, 0.0]
        for k in range(4):
            c = self.ctrl[i + 1 + k]  # ghost offset 2, minus 1 for the stencil
            for a in range(2):
                out[a] = out[a] + b[k] * c[..., a]
                out[2 + a] = out[2 + a] + d[k] * c[..., a] / g.dy
        return tuple(out)


def cs_atan2(z, x):
    """``atan2(z, x)``, exact to first order in complex perturbations (complex step)."""
    if not (np.iscomplexobj(z) or np.iscomplexobj(x)):
        return np.arctan2(z, x)
    zr, xr = np.real(z), np.real(x)
    return np.arctan2(zr, xr) + 1j * (xr * np.imag(z) - zr * np.imag(x)) / (xr * xr + zr * zr)


@dataclass
class RadialSurface:
    """The inner surface ``rho = R(Y, phi) = R_base - s R_pads`` of one brace half (see the
    module docstring); control values ``(ny + 4, nphi)`` (ghost rows in Y)."""

    grid: Grid
    axis: Axis
    base: np.ndarray
    pads: np.ndarray
    name: str = ""

    @classmethod
    def from_samples(cls, grid: Grid, axis: Axis, base: np.ndarray, pads: np.ndarray, name: str = ""):
        """From samples ``(ny, nphi)`` [m] on the grid (interpolated by the spline)."""
        def ctrl(s):
            return _ghost(_interp_ctrl_1d(_interp_ctrl_1d(s, 1, True), 0, False), 0)
        return cls(grid, axis, ctrl(base), ctrl(pads), name)

    def radius(self, Y, phi, s: float = 1.0):
        """``(R, dR/dY, dR/dphi)`` [m, -, m/rad] at heights ``Y`` and angles ``phi``."""
        g = self.grid
        u = (Y - g.y0) / g.dy
        i, t = _cell(u, g.ny)
        i = np.clip(i, -1, g.ny - 1)
        t = u - i
        v = (phi + np.pi) / g.dphi
        j, w = _cell(v, g.nphi)
        by, dby = _bspline_basis(t)
        bp, dbp = _bspline_basis(w)
        C = self.base - s * self.pads if s != 0 else self.base
        k4 = np.arange(4)
        blk = C[(i + 1)[..., None, None] + k4[:, None], ((j - 1)[..., None, None] + k4) % g.nphi]  # (..., 4, 4)
        by, dby, bp, dbp = (np.stack(b, axis=-1) for b in (by, dby, bp, dbp))  # (..., 4)
        Cp = np.einsum("...km,...m->...k", blk, bp)
        R = np.einsum("...k,...k->...", by, Cp)
        dRy = np.einsum("...k,...k->...", dby, Cp)
        dRp = np.einsum("...k,...km,...m->...", by, blk, dbp)
        return R, dRy / g.dy, dRp / g.dphi

    def level_set(self, y: np.ndarray, s: float = 1.0):
        """``psi (n,)`` and ``grad psi (n, 3)`` at points ``y (n, 3)`` of the brace frame [m]:
        ``psi = rho - R`` (> 0: penetration). Complex-step safe."""
        Y = y[:, 1]
        cx, cz, dcx, dcz = self.axis(Y)
        dx, dz = y[:, 0] - cx, y[:, 2] - cz
        rho2 = dx * dx + dz * dz
        rho = np.sqrt(rho2)
        phi = cs_atan2(dz, dx)
        R, RY, Rp = self.radius(Y, phi, s)
        psi = rho - R
        g = np.empty(y.shape, dtype=np.result_type(y, R))
        g[:, 0] = dx / rho + Rp * dz / rho2
        g[:, 2] = dz / rho - Rp * dx / rho2
        g[:, 1] = -(dx * dcx + dz * dcz) / rho - RY - Rp * (dz * dcx - dx * dcz) / rho2
        return psi, g

    def mesh(self, s: float = 1.0, y_range=None, phi_range=None, thickness: float = 0.0):
        """Vertices ``(n, 3)`` and faces of the surface on the grid (restricted to
        ``y_range`` and the angle interval ``phi_range = (start, end)`` swept towards
        increasing angle), offset outward by ``thickness``."""
        g = self.grid
        Y = g.Y if y_range is None else g.Y[(g.Y >= y_range[0] - 1e-12) & (g.Y <= y_range[1] + 1e-12)]
        if phi_range is None:
            ph = g.phi
        else:
            a, b = phi_range
            span = (b - a) % TWO_PI or TWO_PI
            n = max(2, int(round(span / g.dphi)) + 1)
            ph = a + np.linspace(0.0, span, n)
        YY, PP = np.meshgrid(Y, ph, indexing="ij")
        R, _, _ = self.radius(YY.ravel(), np.angle(np.exp(1j * PP.ravel())), s)
        cx, cz, _, _ = self.axis(YY.ravel())
        r = R + thickness
        V = np.column_stack([cx + r * np.cos(PP.ravel()), YY.ravel(), cz + r * np.sin(PP.ravel())])
        ny, nph = YY.shape
        idx = np.arange(ny * nph).reshape(ny, nph)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        return V, F


# ------------------------------------------------------------------ design
@dataclass
class Pad:
    """A pad: centre at vertebral ``level`` and ``angle`` [rad] (skin-map convention), size
    ``(height, width)`` [m], inward ``depth`` [m] (negative: a relief)."""

    name: str
    level: float
    angle: float
    size: tuple[float, float]
    depth: float
    plateau: float = 0.0


@dataclass
class BraceShape:
    """A designed brace: two halves, the attachment points of hinge and straps, the design
    record, and surface meshes for output.

    halves      : [left, right] :class:`RadialSurface`
    half_ranges : angle interval ``(start, end)`` [rad] of each half (towards increasing angle)
    hinge_points: (k, 3) points on the anterior midline joining the halves [m]
    strap_points: (m, 2, 3) each strap's attachment on the left and right half [m]
    y_range     : (Y_bottom, Y_top) of the trim lines [m]
    info        : JSON-able design record (levels, angles in degrees, sizes, depths)
    grid_range  : (Y_bottom, Y_top) of the levels the grid spans (``grid_levels``; None: the
                  trim lines), see :attr:`span`
    """

    halves: list[RadialSurface]
    half_ranges: list[tuple[float, float]]
    hinge_points: np.ndarray
    strap_points: np.ndarray
    y_range: tuple[float, float]
    info: dict[str, Any] = field(default_factory=dict)
    thickness: float = 0.004
    grid_range: tuple[float, float] | None = None

    @property
    def span(self) -> tuple[float, float]:
        """``(Y_bottom, Y_top)`` of the grid's levels: the trim lines, or the wider grid levels of
        a design that moves them (its contact pairs and reference points do not move then)."""
        return self.grid_range or self.y_range

    def trimesh(self, s: float = 1.0, poses=None):
        """The shell's inner surface as one ``trimesh.Trimesh`` (both halves), optionally
        moved by ``poses = [(p, R, c0) per half]`` (``x = p + R (X - c0)``)."""
        import trimesh

        parts = []
        for k, (h, rng) in enumerate(zip(self.halves, self.half_ranges)):
            V, F = h.mesh(s, self.y_range, rng)
            if poses is not None:
                p, R, c0 = poses[k]
                V = p + (V - c0) @ np.asarray(R).T
            parts.append(trimesh.Trimesh(V, F, process=False))
        return trimesh.util.concatenate(parts)


def _radial_rays(axis: Axis, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Origins on the axis and horizontal outward directions ``(ny * nphi, 3)`` of the grid's rays."""
    YY, PP = np.meshgrid(grid.Y, grid.phi, indexing="ij")
    cx, cz, _, _ = axis(YY.ravel())
    o = np.column_stack([cx, YY.ravel(), cz])
    d = np.column_stack([np.cos(PP.ravel()), np.zeros(PP.size), np.sin(PP.ravel())])
    return o, d


def _skin_radius(skin, axis: Axis, grid: Grid) -> np.ndarray:
    """``(ny, nphi)`` radius of the skin surface along rays from the axis [m]."""
    YY, _ = np.meshgrid(grid.Y, grid.phi, indexing="ij")
    R = ray_radius(skin, *_radial_rays(axis, grid))
    if np.isnan(R).any():
        bad = np.isnan(R).reshape(YY.shape)
        rows = np.flatnonzero(bad.any(axis=1))
        raise ValueError(f"brace: rays from the trunk axis miss the skin at {int(bad.sum())} of {bad.size} grid "
                         f"points (heights {grid.Y[rows[0]]:.3f}..{grid.Y[rows[-1]]:.3f} m); the skin must enclose "
                         "the axis over the brace's height (check the trim levels)")
    return R.reshape(YY.shape)


def ray_radius(mesh, origins: np.ndarray, directions: np.ndarray, largest: bool = False) -> np.ndarray:
    """Distance along each ray to its nearest (``largest``: farthest) intersection with
    ``mesh``, NaN where a ray misses."""
    loc, ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=True)
    out = np.full(len(origins), np.nan)
    if len(ray):
        dist = np.einsum("ij,ij->i", loc - origins[ray], directions[ray])
        order = np.argsort(-dist if largest else dist)
        ray, dist = ray[order], dist[order]
        first = np.unique(ray, return_index=True)[1]
        out[ray[first]] = dist[first]
    return out


@dataclass
class _Frame:
    """The brace grid about a skin: grid and axis, the skin radius ``Rs (ny, nphi)``, the grid's
    heights and angles ``YY``, ``PP``, and the trim heights [m]."""

    grid: Grid
    axis: Axis
    Rs: np.ndarray
    YY: np.ndarray
    PP: np.ndarray
    y_top: float
    y_bot: float
    heights: np.ndarray


#: The last few brace grids (:func:`_frame`): the skin's ray casts cost seconds, and a brace
#: design that changes only the pads (exutorso/design/problem.py rebuilds the brace per design) reuses them.
_FRAMES: dict = {}


def _frame(skin, bone_names: list[str], com: np.ndarray, trim_levels, grid_dy: float, grid_nphi: int) -> _Frame:
    """The grid of a brace between ``trim_levels`` (plus 5 cm) around ``skin`` (kept for the
    same skin and arguments; treat it as read-only)."""
    key = (id(skin), tuple(bone_names), np.asarray(com, float).tobytes(), tuple(map(float, trim_levels)),
           float(grid_dy), int(grid_nphi))
    hit = _FRAMES.get(key)
    if hit is not None and hit[0] is skin:
        return hit[1]
    fr = _frame_uncached(skin, bone_names, com, trim_levels, grid_dy, grid_nphi)
    while len(_FRAMES) >= 4:
        _FRAMES.pop(next(iter(_FRAMES)))
    _FRAMES[key] = (skin, fr)
    return fr


def _frame_uncached(skin, bone_names: list[str], com: np.ndarray, trim_levels, grid_dy: float,
                    grid_nphi: int) -> _Frame:
    heights = vertebra_heights(bone_names, com)
    y_top, y_bot = level_height(trim_levels[0], heights), level_height(trim_levels[1], heights)
    if not y_top > y_bot:
        raise ValueError(f"brace: trim_levels = {list(trim_levels)} must be [top, bottom] with top above bottom")
    margin = 0.05
    pts = np.asarray(skin.vertices)
    lo, hi = max(y_bot - margin, pts[:, 1].min() + 0.01), min(y_top + margin, pts[:, 1].max() - 0.01)
    ny = int(np.ceil((hi - lo) / grid_dy)) + 1
    grid = Grid(lo, (hi - lo) / (ny - 1), ny, grid_nphi)
    axis = Axis.fit(grid, pts)
    YY, PP = np.meshgrid(grid.Y, grid.phi, indexing="ij")
    return _Frame(grid, axis, _skin_radius(skin, axis, grid), YY, PP, y_top, y_bot, heights)


def _arc_beyond(phi: np.ndarray, start: float, end: float) -> np.ndarray:
    """Angular distance [rad] of angles outside the interval ``(start -> end)`` to it (0 inside)."""
    span = (end - start) % TWO_PI
    a = (phi - start) % TWO_PI
    beyond = np.where(a <= span, 0.0, np.minimum(a - span, TWO_PI - a))
    return beyond


def _window(Y: np.ndarray, lo: float, hi: float, taper: float) -> np.ndarray:
    """1 inside ``[lo + taper, hi - taper]``, 0 outside ``[lo, hi]``, smoothstep in between."""
    def step(x):
        x = np.clip(x, 0.0, 1.0)
        return x * x * (3 - 2 * x)
    return step((Y - lo) / taper) * step((hi - Y) / taper)


def _flare(dist: np.ndarray, flare_m: float) -> np.ndarray:
    """Outward flare [m] at arc or height distance ``dist`` [m] beyond an edge."""
    return flare_m * (np.maximum(dist, 0.0) / 0.03) ** 2


def pad_profile(Y, phi, R0, pad: Pad, heights: np.ndarray) -> np.ndarray:
    """The profile of a pad on the grid: 1 over its plateau (``r <= p``), ``cos^2(pi t / 2)``
    with ``t = (r - p) / (1 - p)`` on its rim, 0 outside (``p = 0``: the plain ``cos^2``)."""
    yc = level_height(pad.level, heights)
    ds = np.angle(np.exp(1j * (phi - pad.angle))) * R0
    r = np.sqrt(((Y - yc) / (pad.size[0] / 2)) ** 2 + (ds / (pad.size[1] / 2)) ** 2)
    t = np.clip((r - pad.plateau) / (1.0 - pad.plateau), 0.0, None)
    return np.where(t < 1, np.cos(0.5 * np.pi * t) ** 2, 0.0)


def design_brace(skin, bone_names: list[str], com: np.ndarray, pads: list[Pad], *, liner_gap: float = 0.003,
                 trim_levels: tuple[float, float] = (2.5, 19.5), opening_deg: float = 30.0,
                 opening_angle_deg: float = -90.0, strap_levels=(6.0, 11.0, 16.0), flare_m: float = 0.02,
                 grid_dy: float = 0.01, grid_nphi: int = 120, thickness: float = 0.004,
                 inner_radius: np.ndarray | None = None, grid_levels: tuple[float, float] | None = None) -> BraceShape:
    """A Boston-type brace around a skin surface (``trimesh``), see the module docstring.

    ``grid_levels``: the levels ``[top, bottom]`` the grid spans (plus 5 cm; default the trim
    lines), so that a design that moves the trim lines keeps one grid.

    ``inner_radius``: samples ``(ny, nphi)`` of the inner surface on the brace grid (a brace
    read from a file) instead of ``R_skin + liner_gap``; where it lies inside ``R_skin +
    liner_gap`` the difference is taken as its pads (pushed in with the put-on factor).
    """
    fr = _frame(skin, bone_names, com, grid_levels or trim_levels, grid_dy, grid_nphi)
    grid, axis, Rs, YY, PP, heights = fr.grid, fr.axis, fr.Rs, fr.YY, fr.PP, fr.heights
    y_top, y_bot = level_height(trim_levels[0], heights), level_height(trim_levels[1], heights)
    if grid_levels and not (fr.y_bot - 1e-9 <= y_bot < y_top <= fr.y_top + 1e-9):
        raise ValueError(f"brace: trim_levels = {list(trim_levels)} must lie within grid_levels = "
                         f"{list(grid_levels)}")
    base0 = Rs + liner_gap
    pad_field = np.zeros_like(Rs)
    file_pads = 0.0
    if inner_radius is not None:
        # a shell read from a file: where it reaches inside the skin plus the liner gap, that is
        # its pads (pushed in during the put-on like the generated ones); elsewhere its surface.
        # Its pads are as the file has them between the trim lines (not tapered again, as the
        # generated pads are below) and end at them: beyond, the shell is the flare of its edge
        R_file = np.asarray(inner_radius, float)
        file_pads = np.maximum(base0 - R_file, 0.0) * ((YY >= y_bot) & (YY <= y_top))
        base0 = np.maximum(R_file, base0)
    # trims: flare above the top and below the bottom trim line
    base0 = base0 + _flare(YY - y_top, flare_m) + _flare(y_bot - YY, flare_m)
    info_pads = []
    for pad in pads:
        prof = pad_profile(YY, PP, Rs, pad, heights)
        if pad.depth > 0 and not prof.any():
            raise ValueError(f"brace: pad {pad.name!r} at level {pad.level:.2f} covers no grid point; enlarge it")
        pad_field += pad.depth * prof
        info_pads.append({"pad": pad.name, "level": pad.level, "angle_deg": float(np.degrees(pad.angle)),
                          "size_m": list(pad.size), "depth_m": pad.depth, "plateau": pad.plateau})
    # pads end at the trim lines (tapered over the last 1.5 cm inside the shell)
    pad_field = pad_field * _window(YY, y_bot, y_top, 0.015) + file_pads
    o = np.radians(opening_deg)
    oc = np.radians(opening_angle_deg)
    ant = oc + np.pi  # the hinge, opposite the opening
    ranges = [(oc + o / 2, ant), (ant, oc - o / 2 + TWO_PI)]  # left half (via 0), right half (via pi)
    halves = []
    for k, (a, b) in enumerate(ranges):
        beyond = _arc_beyond(PP, a, b) * Rs
        base = base0 + _flare(beyond, flare_m)
        halves.append(RadialSurface.from_samples(grid, axis, base, pad_field, ("left", "right")[k]))
    # hinge points on the anterior midline, straps across the opening
    def surf_point(level, phi, extra=0.0):
        Y = level_height(level, heights)
        cx, cz, _, _ = axis(np.array([Y]))
        R, _, _ = halves[0].radius(np.array([Y]), np.array([np.angle(np.exp(1j * phi))]), 0.0)
        r = float(R[0]) + extra
        return np.array([float(cx[0]) + r * np.cos(phi), Y, float(cz[0]) + r * np.sin(phi)])

    t0, t1 = trim_levels
    hinge = np.array([surf_point(lv, ant, thickness) for lv in (t0 + 1.0, 0.5 * (t0 + t1), t1 - 1.0)])
    straps = []
    for lv in strap_levels:
        if not t0 <= lv <= t1:
            raise ValueError(f"brace: strap level {lv} lies outside the trim levels {list(trim_levels)}")
        straps.append([surf_point(lv, oc + o / 2 + 0.02, thickness), surf_point(lv, oc - o / 2 - 0.02, thickness)])
    info = {"liner_gap_m": liner_gap, "trim_levels": list(trim_levels), "opening_deg": opening_deg,
            "grid_levels": list(grid_levels or trim_levels),
            "opening_angle_deg": opening_angle_deg, "strap_levels": list(strap_levels), "pads": info_pads,
            "grid": {"dy_m": grid.dy, "n_y": grid.ny, "n_phi": grid.nphi}}
    return BraceShape(halves=halves, half_ranges=ranges, hinge_points=hinge, strap_points=np.array(straps),
                      y_range=(y_bot, y_top), info=info, thickness=thickness,
                      grid_range=(fr.y_bot, fr.y_top) if grid_levels else None)


#: the ``mesh_units`` a brace file may be read in: ``"auto"`` takes the units the file declares
#: (:func:`declared_units`), and millimetres for a file that declares none
BRACE_UNITS = ("auto", "m", "mm")


def ply_with_units(data: bytes, units: str) -> bytes:
    """A PLY file's bytes with a ``comment units <units>`` header line after its ``format``
    line (the brace surfaces a run writes declare their units, so that reading one back
    as a user brace needs no ``mesh_units``)."""
    head, sep, rest = data.partition(b"\n")
    if not head.startswith(b"ply") or not sep:
        raise ValueError("ply_with_units: not a PLY file")
    fmt, sep2, rest2 = rest.partition(b"\n")
    if not fmt.startswith(b"format"):
        raise ValueError("ply_with_units: no format line after 'ply'")
    return head + sep + fmt + sep2 + f"comment units {units}\n".encode() + rest2


def declared_units(path: str | Path) -> str | None:
    """The units a PLY brace file declares in a ``comment units m`` or ``comment units mm``
    header line (:func:`ply_with_units`), or None (no such line, or not a PLY file)."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        return None
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if not head.startswith(b"ply"):
        return None
    for line in head.split(b"end_header")[0].splitlines():
        words = line.decode("ascii", "replace").split()
        if len(words) == 3 and words[:2] == ["comment", "units"]:
            return words[2]
    return None


def read_brace_radius(path: str | Path, units: str, skin, bone_names: list[str], com: np.ndarray,
                      trim_levels: tuple[float, float], grid_dy: float = 0.01, grid_nphi: int = 120,
                      flare_m: float = 0.02, grid_levels: tuple[float, float] | None = None) -> np.ndarray:
    """Inner-surface samples ``(ny, nphi)`` of a brace shell read from an STL/OBJ/PLY file,
    on the grid :func:`design_brace` uses for this skin (rays from the trunk axis; the
    nearest hit outside the skin is the inner surface; the grid over ``grid_levels``, default
    the trim lines, as :func:`design_brace` takes it). Where a ray misses the shell
    (the opening, beyond the rims) the surface is flared away from the skin."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"brace mesh {path} not found")
    if units not in BRACE_UNITS:
        raise ValueError(f"brace mesh {path}: units = {units!r}; valid: " + ", ".join(map(repr, BRACE_UNITS)))
    declared = declared_units(path)
    if declared is not None and declared not in BRACE_UNITS[1:]:
        raise ValueError(f"brace mesh {path}: its header declares 'comment units {declared}'; valid: "
                         + ", ".join(map(repr, BRACE_UNITS[1:])))
    if units == "auto":
        units = declared or "mm"
    elif declared is not None and declared != units:
        raise ValueError(f"brace mesh {path}: read in {units!r} (mesh_units), but the file declares {declared!r} "
                         f"('comment units {declared}' in its header); set mesh_units = 'auto' or {declared!r}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"brace mesh {path}: cannot be read as STL/OBJ/PLY ({exc})") from None
    if len(mesh.faces) == 0:
        raise ValueError(f"brace mesh {path}: no triangles")
    V = np.asarray(mesh.vertices, float) * (1e-3 if units == "mm" else 1.0)
    ratio = np.ptp(V, axis=0) / np.ptp(np.asarray(skin.vertices), axis=0)
    if np.any(ratio > 3.0) or np.all(ratio < 0.2):
        raise ValueError(f"brace mesh {path}: its size is {ratio.max():.3g} times the skin's along an axis (read "
                         f"in {units!r}); check the brace units ('m' or 'mm')")
    mesh = trimesh.Trimesh(V, np.asarray(mesh.faces), process=False)
    crossing = self_intersections(mesh.vertices, mesh.faces, limit=None)
    if len(crossing):
        i, j = crossing[0]
        at = 1e3 * mesh.vertices[mesh.faces[i]].mean(axis=0)
        raise ValueError(f"brace mesh {path}: the shell intersects itself ({len(crossing)} pairs of triangles cross, "
                         f"e.g. triangles {i} and {j} near [{at[0]:.1f}, {at[1]:.1f}, {at[2]:.1f}] mm); a brace shell "
                         "must be a surface without self-intersections (an open shell is fine): repair it and read "
                         "it again")
    fr = _frame(skin, bone_names, com, grid_levels or trim_levels, grid_dy, grid_nphi)
    grid, Rs, YY = fr.grid, fr.Rs, fr.YY
    y_top, y_bot = level_height(trim_levels[0], fr.heights), level_height(trim_levels[1], fr.heights)
    origins, directions = _radial_rays(fr.axis, grid)
    R = ray_radius(mesh, origins, directions)
    R = _grazing_hits(mesh, origins, directions, R).reshape(YY.shape)
    inside = (YY <= y_top) & (YY >= y_bot)
    hit = ~np.isnan(R) & inside
    if hit.sum() < 0.3 * inside.sum():
        raise ValueError(f"brace mesh {path}: rays from the trunk axis hit the shell at only {int(hit.sum())} of "
                         f"{int(inside.sum())} points between the trim levels {list(trim_levels)}; the brace must "
                         "enclose the torso (check its units and position)")
    if np.any(R[hit] < Rs[hit] - 0.03):
        raise ValueError(f"brace mesh {path}: its inner surface lies more than 3 cm inside the skin; it does not "
                         "enclose the torso (check units, position and the trim levels)")
    return _fill_misses(R, grid, Rs, flare_m)


#: how far a ray that misses the shell is moved to see whether it grazed an edge [m]
GRAZE_M = 1e-6


def _grazing_hits(mesh, origins: np.ndarray, directions: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``R`` with the rays that missed the shell by less than :data:`GRAZE_M` counted as hits:
    each missed ray is cast again moved by that much up, down and sideways, and the nearest of
    its hits is kept. A shell whose edges lie on the sampling grid (a brace written by this
    tool and read back: its trim rows and half edges are grid rows and angles) otherwise loses
    rays to the rounding of its coordinates (float32 in STL and PLY)."""
    miss = np.flatnonzero(np.isnan(R))
    if len(miss) == 0:
        return R
    side = np.cross(directions[miss], [0.0, 1.0, 0.0])
    shifts = [np.array([0.0, s, 0.0]) for s in (GRAZE_M, -GRAZE_M)] + [s * side for s in (GRAZE_M, -GRAZE_M)]
    tries = np.stack([ray_radius(mesh, origins[miss] + d, directions[miss]) for d in shifts])
    out = R.copy()
    with np.errstate(invalid="ignore"):
        out[miss] = np.where(np.isnan(tries).all(axis=0), np.nan, np.nanmin(np.where(np.isnan(tries), np.inf, tries),
                                                                           axis=0))
    return out


def _fill_misses(R: np.ndarray, grid: Grid, Rs: np.ndarray, flare_m: float) -> np.ndarray:
    """Continue a sampled shell smoothly where the rays missed it, at the gap to the skin
    of the nearest hit (parallel to the skin, as the generated shell runs at its liner gap):
    rows with hits take the nearest hit's gap around the trunk plus the edge flare at that
    arc distance; rows without any hit take the gap of the nearest row with hits, angle by
    angle (the trim flares are added by :func:`design_brace`)."""
    gap = R - Rs
    ok = ~np.isnan(gap)
    j = np.arange(grid.nphi)
    for i in np.flatnonzero(ok.any(axis=1) & ~ok.all(axis=1)):
        hits = np.flatnonzero(ok[i])
        dj = (j[:, None] - hits[None, :]) % grid.nphi
        dist = np.minimum(dj, grid.nphi - dj)
        k = np.argmin(dist, axis=1)
        miss = ~ok[i]
        gap[i, miss] = gap[i, hits[k[miss]]] + _flare(dist[miss, k[miss]] * grid.dphi * Rs[i, miss], flare_m)
    rows = np.flatnonzero(ok.any(axis=1))
    for i in np.flatnonzero(~ok.any(axis=1)):
        gap[i] = gap[rows[np.argmin(np.abs(rows - i))]]
    return Rs + gap
