"""The figures of a run or of runs side by side (matplotlib, headless: ``Figure`` objects
on the Agg canvas, never pyplot), each written as PNG and SVG.

    spine        Fig. 3: skeleton and skin at rest and in the brace, seen from the back;
                 vertebrae coloured by displacement, Cobb end plates and angle marked
    pressure     skin pressure of the brace on the unwrapped skin, and the brace shell
                 (or the pad totals, or a carried contact field's totals); for a
                 skeleton-only run the bone forces
    skin_pressure the skin pressure per skin facet (unwrapped) and the patch of the
                 largest mean pressure (:func:`facet_pressure`)
    validation   Fig. 4: linearisation error per vertebra, 1 % and 10 % changes (log colours)
    displacement Fig. 5: per-vertebra displacement for a 100 % change of the top parameters
    modes        Fig. 6: the first four right singular vectors scaled by their singular value
    tolerances   Table 2 as a chart: sensitivity-based tolerances, log scale, 100 % marked
    convergence  Newton residual per iteration, per load step

Every function takes a list of :class:`~.rundata.RunData` (one panel column per run, so
``exutorso report runs/scoliosis runs/healthy`` draws the subjects side by side) and
returns a ``Figure``, or ``None`` when no run holds the data it needs. Views from the
back: the subject's left is on the left of the picture (global X points to the
subject's left, Y cranially, Z anteriorly).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.collections import PolyCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from ..geometry.tetmesh import linear_skin_faces
from .rundata import VERTEBRAE, RunData, loaded_bone_vertices

BONE_GREY = np.array([0.86, 0.84, 0.78])
DISP_CMAP = "viridis"
PRESSURE_CMAP = "magma_r"
N_TOP = 6


def _fig(n_cols: int, n_rows: int = 1, w: float = 4.2, h: float = 4.2) -> Figure:
    return Figure(figsize=(w * n_cols, h * n_rows), layout="constrained")


def _wrap(text: str, width_in: float, fontsize: float = 10.0) -> str:
    """``text`` broken into lines that fit ``width_in`` inches at ``fontsize`` (at most 0.6
    em per character in DejaVu Sans; long words, such as folder names, are broken too)."""
    n = max(8, int(width_in * 72.0 / (0.6 * fontsize)))
    return "\n".join(textwrap.wrap(str(text), n, break_long_words=True, break_on_hyphens=False)) or str(text)


def _run_columns(fig: Figure, runs: list[RunData], width_in: float) -> list:
    """One subfigure per run, side by side, each titled with its run's label (wrapped to
    its ``width_in``), so that panel titles stay short and never run into the next run's."""
    sfs = fig.subfigures(1, len(runs), squeeze=False)[0]
    for sf, run in zip(sfs, runs):
        sf.suptitle(_wrap(run.label, width_in - 0.3, 10.5), fontsize=10.5, fontweight="bold")
    return list(sfs)


def _text_panel(ax, lines: list[str], fontsize: float = 7.5) -> None:
    """Lines of totals in a panel of their own (no axes), from its top left, beside the
    panel they describe instead of over its data."""
    ax.axis("off")
    ax.text(0.0, 1.0, "\n".join(lines), transform=ax.transAxes, ha="left", va="top", fontsize=fontsize,
            family="monospace")


def _back_view(ax, title: str) -> None:
    """Axes in mm, seen from the back (subject's left on the left)."""
    ax.set_aspect("equal")
    ax.invert_xaxis()
    ax.set_xlabel("X [mm]\n(<- subject's left | right ->)")
    ax.set_ylabel("Y [mm] (cranial)")
    ax.set_title(title, fontsize=10)


def _shade(faces_xyz: np.ndarray) -> np.ndarray:
    """Lambert factor of each triangle seen along +Z (from the back)."""
    n = np.cross(faces_xyz[:, 1] - faces_xyz[:, 0], faces_xyz[:, 2] - faces_xyz[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    return 0.45 + 0.55 * np.abs(n[:, 2])


def _draw_mesh(ax, V: np.ndarray, F: np.ndarray, colors: np.ndarray, alpha: float = 1.0, zorder: int = 2) -> None:
    """Triangles ``V[F]`` projected on X-Y, painted back to front as seen from behind
    (largest Z first), shaded; ``colors`` (n_faces, 3). Triangles that face away from the
    viewer are left out (hidden on a closed, outward-oriented surface)."""
    tri = V[F]
    n_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    front = n_z <= 0.0  # outward normal towards -Z: faces the viewer behind the subject
    tri, colors = tri[front], colors[front]
    order = np.argsort(-tri[:, :, 2].mean(axis=1))
    tri = tri[order]
    rgb = np.clip(colors[order] * _shade(tri)[:, None], 0, 1)
    pc = PolyCollection(1e3 * tri[:, :, :2], facecolors=np.c_[rgb, np.full(len(rgb), alpha)],
                        edgecolors="none", zorder=zorder, rasterized=True)
    ax.add_collection(pc)


def linear_faces(F: np.ndarray) -> np.ndarray:
    """Skin faces as 3-node triangles: ``(f, 3)`` as they are; the 6-node faces of a
    quadratic mesh as their four linear sub-triangles ``(4f, 3)``, the split by which the
    solver lumps their area (:func:`exutorso.geometry.tetmesh.linear_skin_faces`)."""
    return linear_skin_faces(F, "skin faces (node indices)")


def _skin_surface(geo: dict, loaded: bool) -> tuple[np.ndarray, np.ndarray] | None:
    if "skin_faces" in geo:
        return (geo["nodes_loaded"] if loaded else geo["nodes_rest"]), linear_faces(geo["skin_faces"])
    if "skin_vertices" in geo:
        return geo["skin_vertices"], geo["skin_faces_surface"]
    return None


def _vertebra_names(geo: dict) -> list[str]:
    return [str(geo["bone_names"][i]) for i in geo["vertebra_index"]]


def _cobb_lines(ax, run: RunData, loaded: bool) -> str:
    """The end plates that define the Cobb angle, extended; returns the angle as text for
    the panel's title ('' without one)."""
    geo = run.geometry
    cobb = run.result.get("cobb_deg", {})
    key = "loaded" if loaded else "rest"
    ends = cobb.get(f"{key}_end_vertebrae")
    if not ends or cobb.get(key) is None:
        return ""
    names = _vertebra_names(geo)
    pos = geo["position"] if loaded else geo["com_rest"]
    for name, plate in zip(ends, ("endplate_sup", "endplate_inf")):
        if name not in names:
            continue
        j = names.index(name)
        b = int(geo["vertebra_index"][j])
        n = geo[plate][j]
        if loaded:
            n = geo["rotation"][b] @ n
        d = np.array([n[1], -n[0]])
        d /= np.linalg.norm(d) + 1e-30
        c = pos[b, :2]
        seg = 1e3 * np.array([c - 0.09 * d, c + 0.09 * d])
        ax.plot(seg[:, 0], seg[:, 1], color="crimson", lw=1.6, zorder=5)
        ax.annotate(name, 1e3 * (c + 0.095 * d), color="crimson", fontsize=8, zorder=6, ha="center", va="center")
    return f"Cobb {cobb[key]:.1f}\N{DEGREE SIGN} ({ends[0]}-{ends[1]})"


def fig_spine(runs: list[RunData]) -> Figure | None:
    """Fig. 3: each run at rest and in the brace, from the back."""
    runs = [r for r in runs if r.geometry is not None]
    if not runs:
        return None
    fig = _fig(2 * len(runs), w=3.6, h=5.6)
    cmap = colormaps[DISP_CMAP]
    first = None
    for k, (sf, run) in enumerate(zip(_run_columns(fig, runs, 7.2), runs)):
        axes = sf.subplots(1, 2, sharey=True)
        if first is None:
            first = axes[0]
        else:
            axes[0].sharey(first)
        geo = run.geometry
        disp = run.result.get("spine", {}).get("vertebra_rms_corner_displacement_mm", {})
        vmax = max(disp.values()) if disp else 1.0
        norm = Normalize(0.0, vmax)
        owner = geo["bone_vertex_bone"][geo["bone_faces"][:, 0]]
        names = geo["bone_names"]
        for col, loaded in enumerate((False, True)):
            ax = axes[col]
            skin = _skin_surface(geo, loaded)
            if skin is not None:
                _draw_mesh(ax, skin[0], skin[1], np.tile([0.93, 0.80, 0.72], (len(skin[1]), 1)), alpha=0.32,
                           zorder=1)
            V = loaded_bone_vertices(geo) if loaded else geo["bone_vertices"]
            colors = np.tile(BONE_GREY, (len(owner), 1))
            if loaded:
                for b, name in enumerate(names):
                    if str(name) in disp:
                        colors[owner == b] = cmap(norm(disp[str(name)]))[:3]
            _draw_mesh(ax, V, geo["bone_faces"], colors)
            cobb = _cobb_lines(ax, run, loaded)
            _back_view(ax, ("in the brace" if loaded else "at rest") + (f"\n{cobb}" if cobb else ""))
            ax.autoscale_view()
            if col == 1:
                sm = _scalar_mappable(cmap, norm)
                sf.colorbar(sm, ax=ax, shrink=0.6, label="vertebra displacement [mm]\n(RMS of box corners)")
            if k > 0 or col > 0:
                ax.set_ylabel("")
    fig.suptitle("Spine and torso from the back (Fig. 3)", fontsize=11)
    return fig


def _scalar_mappable(cmap, norm):
    from matplotlib.cm import ScalarMappable

    sm = ScalarMappable(norm=norm, cmap=cmap)
    sm.set_array([])
    return sm


def skin_pressure(run: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(nodes_rest (n, 3) [m], skin_faces (f, 3), pressure (n,) [kPa])``: the nodal skin
    force divided by the node's lumped share of the skin's rest area (the solver's,
    :func:`exutorso.geometry.tetmesh.lumped_skin_areas`); the faces are
    :func:`linear_faces`, for drawing."""
    geo, sf = run.geometry, run.skin_forces
    if geo is None or sf is None or "skin_faces" not in geo or len(sf["points"]) == 0:
        return None
    from scipy.spatial import cKDTree

    from ..geometry.tetmesh import lumped_skin_areas

    X = geo["nodes_rest"]
    node_area = lumped_skin_areas(X, geo["skin_faces"])  # the solver's lumping
    dist, idx = cKDTree(X).query(sf["points"])
    if dist.max() > 1e-9:
        raise ValueError(f"{run.path}/skin_forces.npz: {int((dist > 1e-9).sum())} force points are not tissue "
                         f"nodes of geometry.npz (farthest {dist.max():.3g} m); the files are from different runs")
    p = np.zeros(len(X))
    with np.errstate(divide="ignore", invalid="ignore"):
        p[idx] = np.where(node_area[idx] > 0, np.linalg.norm(sf["forces"], axis=1) / node_area[idx], 0.0)
    return X, linear_faces(geo["skin_faces"]), 1e-3 * p


def facet_pressure(run: RunData) -> dict | None:
    """The skin pressure per skin facet (docs/theory.md, "Skin pressure field and patch
    measure"): ``{"nodes": (n, 3) rest [m], "facets": (f, 3), "pressure_kPa": (f,), "source",
    "patch_area_cm2", "patch_pressure_kPa", "patch_centre_m"}``. A contact run's node pressure
    is the sum over its pairs of normal force / pair area (``contact_pairs.npz``), another
    run's the nodal force over the node's lumped area (:func:`skin_pressure`); a facet's is
    the mean of its nodes'. The patch measure is recomputed from these files at the patch
    area of ``result.json`` (default 10 cm^2). None without skin data."""
    from ..mechanics.skin_pressure import DEFAULT_PATCH_AREA_CM2, PatchPressure

    geo = run.geometry
    if geo is None or "skin_faces" not in geo:
        return None
    X = geo["nodes_rest"]
    cp = run.contact_pairs
    if cp is not None and len(cp.get("node_ids", [])):
        nodes, p_pair, source = cp["node_ids"], cp["normal_force_N"] / cp["area_m2"], "contact pairs"
    else:
        sp = skin_pressure(run)
        if sp is None:
            return None
        nodes, p_pair, source = np.arange(len(X)), 1e3 * sp[2], "nodal skin force"
    c = run.result.get("load", {}).get("contact") or {}
    pp = PatchPressure.of(X, geo["skin_faces"], float(c.get("patch_area_cm2", DEFAULT_PATCH_AREA_CM2)))
    rec = pp.record(nodes, p_pair)
    return {"nodes": X, "facets": pp.tri, "pressure_kPa": 1e-3 * pp.facet_pressure(nodes, p_pair),
            "source": source, **rec}


def fig_skin_pressure(runs: list[RunData]) -> Figure | None:
    """The skin pressure per facet on the unwrapped skin, the centre of the patch of the
    largest mean pressure marked, with the patch pressure and the raw (single pair or node)
    peak."""
    data = [(r, facet_pressure(r)) for r in runs]
    data = [(r, d) for r, d in data if d is not None]
    if not data:
        return None
    fig = _fig(len(data), w=7.4, h=5.4)
    for sf, (run, d) in zip(_run_columns(fig, [r for r, _ in data], 7.4), data):
        ax, a_text = sf.subplots(1, 2, width_ratios=[3.0, 1.0])
        geo = run.geometry
        X, F, p = d["nodes"], d["facets"], d["pressure_kPa"]
        centre = geo["com_rest"][geo["vertebra_index"]].mean(axis=0)
        uv = _unwrap(X, centre)
        keep = np.ptp(uv[F, 0], axis=1) < 180.0  # facets across the seam at the front
        vmax = max(float(p.max()), 1e-9)
        ax.tripcolor(uv[:, 0], uv[:, 1], F[keep], facecolors=p[keep], cmap=PRESSURE_CMAP, vmin=0.0, vmax=vmax,
                     rasterized=True)
        from matplotlib.patches import Ellipse

        from ..mechanics.skin_pressure import patch_radius_m

        c0 = np.asarray(d["patch_centre_m"], float)
        pc = _unwrap(c0[None], centre)[0]
        r = patch_radius_m(d["patch_area_cm2"])  # the patch's disc, to scale: r around the torso axis and along Y
        rho = max(float(np.hypot(c0[0] - centre[0], c0[2] - centre[2])), 1e-6)
        ax.add_patch(Ellipse(pc, 2 * np.degrees(r / rho), 2e3 * r, fill=False, ec="tab:cyan", lw=2.0, zorder=6))
        c = run.result.get("load", {}).get("contact") or {}
        peak = c.get("peak_pressure_kPa")
        lines = [f"patch {d['patch_area_cm2']:g} cm2", f"  {d['patch_pressure_kPa']:.1f} kPa (circle)",
                 "facet max", f"  {p.max():.1f} kPa",
                 *(("raw peak", f"  {_fmt(peak)} kPa") if peak is not None else ("source", f"  {d['source']}"))]
        _text_panel(a_text, lines)
        ax.set_xlim(180, -180)
        ax.set_xticks([180, 90, 0, -90, -180], ["front", "left", "back", "right", "front"])
        ax.set_ylabel("Y [mm] (cranial)")
        ax.set_title("skin pressure per facet", fontsize=10)
        sf.colorbar(_scalar_mappable(colormaps[PRESSURE_CMAP], Normalize(0.0, vmax)), ax=ax, shrink=0.7,
                    label="facet pressure [kPa]")
    fig.suptitle("Skin pressure field and the patch measure", fontsize=11)
    return fig


def _unwrap(X: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(n, 2): angle around the torso axis [deg] (0 at the back, +90 at the subject's left)
    and height [mm]."""
    th = np.degrees(np.arctan2(X[:, 0] - centre[0], -(X[:, 2] - centre[2])))
    return np.c_[th, 1e3 * X[:, 1]]


def _fmt(v, fmt: str = ".1f", scale: float = 1.0) -> str:
    """A number of result.json as text, or '-' when it is missing."""
    return "-" if not isinstance(v, (int, float)) else format(scale * v, fmt)


def _contact_lines(c: dict) -> list[str]:
    def f(k, scale=1.0, fmt=".1f"):
        return _fmt(c.get(k), fmt, scale)

    return ["normal force", f"  {f('total_normal_N')} N", "tangential force", f"  {f('total_tangential_N')} N",
            "contact area", f"  {f('contact_area_m2', 1e4, '.0f')} cm2", "peak pressure", f"  {f('peak_pressure_kPa')} kPa",
            "patch pressure", f"  {f('patch_pressure_kPa')} kPa", "mean pressure", f"  {f('mean_pressure_kPa')} kPa",
            "active nodes", f"  {c.get('n_active_nodes', '-')}", "slip fraction", f"  {f('slip_fraction', 1, '.2f')}",
            "strap tension", f"  {f('strap_tension_N')} N", "friction coeff.", f"  {f('friction_coefficient', 1, '.2f')}",
            "converged", f"  {c.get('converged', '-')}"]


def _pad_totals(ax, run: RunData) -> list[str]:
    """Bars of the pad forces, each with its peak pressure and area."""
    load = run.result.get("load", {})
    pads = load.get("pads", [])
    where = [p.get("side") or ", ".join(p.get("bones", [])) for p in pads]
    names = [f"{p.get('pad', '?')}" + (f"\n({w})" if w else "") for p, w in zip(pads, where)]
    forces = [float(p.get("force_N", 0.0)) for p in pads]
    y = np.arange(len(pads))
    ax.barh(y, forces, color="tab:orange")
    for i, p in enumerate(pads):
        txt = []
        if "peak_pressure_kPa" in p:
            txt.append(f"peak {p['peak_pressure_kPa']:.1f} kPa")
        if "area_m2" in p:
            txt.append(f"{1e4 * p['area_m2']:.0f} cm\N{SUPERSCRIPT TWO}")
        ax.text(forces[i] * 0.03, i, f"{forces[i]:.1f} N" + ("\n" + ", ".join(txt) if txt else ""),
                va="center", fontsize=8)
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("pad force [N]")
    ax.set_title(f"pad totals, {load.get('total_N', float('nan')):.0f} N in all", fontsize=10)
    return []


def fig_pressure(runs: list[RunData]) -> Figure | None:
    """The brace's skin pressure field (unwrapped skin) and the brace shell or the pad
    totals; for a skeleton-only run, the pad forces on the bones."""
    runs = [r for r in runs if r.geometry is not None]
    if not runs:
        return None
    texts = [bool(r.brace and (r.result.get("load", {}).get("contact") or {}))
             or bool(r.result.get("load", {}).get("source_contact")) for r in runs]
    width = [10.4 if t else 8.8 for t in texts]
    fig = Figure(figsize=(sum(width), 5.4), layout="constrained")
    sfs = fig.subfigures(1, len(runs), squeeze=False, width_ratios=width)[0]
    for sf, run, text, w in zip(sfs, runs, texts, width):
        sf.suptitle(_wrap(run.label, w - 0.3, 10.5), fontsize=10.5, fontweight="bold")
        axes = sf.subplots(1, 3 if text else 2, width_ratios=[4.6, 3.8, 1.6] if text else [1.0, 1.0])
        a_map, a_side = axes[0], axes[1]
        geo = run.geometry
        sp = skin_pressure(run)
        if sp is not None:
            X, F, p = sp
            centre = geo["com_rest"][geo["vertebra_index"]].mean(axis=0)
            uv = _unwrap(X, centre)
            span = np.ptp(uv[F, 0], axis=1)
            keep = span < 180.0  # triangles across the seam at the front
            vmax = max(p.max(), 1e-9)
            a_map.tripcolor(uv[:, 0], uv[:, 1], F[keep], p, shading="gouraud", cmap=PRESSURE_CMAP,
                            vmin=0.0, vmax=vmax, rasterized=True)
            sm = _scalar_mappable(colormaps[PRESSURE_CMAP], Normalize(0.0, vmax))
            sf.colorbar(sm, ax=a_map, shrink=0.7, label="skin pressure [kPa]")
            for pad in run.result.get("load", {}).get("pads", []):
                if "centre" in pad:  # a transferred field has no pad centres to label
                    c = _unwrap(np.array([pad["centre"]]), centre)[0]
                    a_map.annotate(f"{pad['pad']} {pad['force_N']:.0f} N", c + [0, 70], fontsize=8,
                                   ha="center", va="bottom", bbox=dict(facecolor="white", alpha=0.8, lw=0))
            a_map.set_xlim(180, -180)
            a_map.set_xticks([180, 90, 0, -90, -180], ["front", "left", "back", "right", "front"])
            a_map.set_ylabel("Y [mm] (cranial)")
            a_map.set_title("skin pressure (unwrapped)", fontsize=10)
        else:
            _draw_mesh(a_map, geo["bone_vertices"], geo["bone_faces"],
                       np.tile(BONE_GREY, (len(geo["bone_faces"]), 1)))
            P, Fo = 1e3 * geo["load_point"], geo["load_force"]
            if len(P):
                a_map.quiver(P[:, 0] - 0.5 * Fo[:, 0], P[:, 1] - 0.5 * Fo[:, 1], Fo[:, 0], Fo[:, 1],
                             angles="xy", scale_units="xy", scale=2.0, color="tab:red", width=0.012, zorder=5)
            _back_view(a_map, "pad forces on the bones\n(arrow length: 0.5 mm per N)")
            a_map.autoscale_view()
        if run.brace:
            lines = _draw_brace(a_side, run)
        elif run.result.get("load", {}).get("source_contact"):
            lines = _carried_contact(a_side, run)
        else:
            lines = _pad_totals(a_side, run)
        if text:
            _text_panel(axes[2], lines)
    fig.suptitle("Brace load on the torso", fontsize=11)
    return fig


def _draw_loaded_skin(ax, geo: dict) -> None:
    """The loaded skin, translucent, under what a side panel draws over it."""
    skin = _skin_surface(geo, True)
    if skin is not None:
        _draw_mesh(ax, skin[0], skin[1], np.tile([0.93, 0.80, 0.72], (len(skin[1]), 1)), alpha=0.5, zorder=1)


def _carried_contact(ax, run: RunData) -> list[str]:
    """A contact field carried from another subject (``transfer``): this skin from the back;
    returns the field's totals beside the source's (for a text panel). The field is
    self-equilibrated (the brace is a free body), so its resultant, which pad bars would
    show, is zero."""
    load = run.result.get("load", {})
    _draw_loaded_skin(ax, run.geometry)
    _back_view(ax, _wrap(f"contact field carried from {load.get('source_subject', '?')}", 3.4))
    ax.autoscale_view()
    src = load.get("source_contact") or {}
    n = sum(int(p.get("n_nodes", 0)) for p in load.get("pads", []))
    return ["carried field", f" sum |f|    {_fmt(load.get('total_N'))} N", f" skin nodes {n}",
            f" directions {load.get('directions', '-')}", "", "source contact",
            f" sum |f|    {_fmt(load.get('source_total_N'))} N", f" normal     {_fmt(src.get('total_normal_N'))} N",
            f" tangential {_fmt(src.get('total_tangential_N'))} N",
            f" peak       {_fmt(src.get('peak_pressure_kPa'))} kPa",
            f" straps     {_fmt(src.get('strap_tension_N'))} N"]


def _draw_brace(ax, run: RunData) -> list[str]:
    """The brace shell (loaded if present, else at rest) over the skin, from the back;
    returns the contact totals (for a text panel beside it)."""
    _draw_loaded_skin(ax, run.geometry)
    mesh = run.brace.get("loaded", run.brace.get("rest"))
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    _draw_mesh(ax, V, F, np.tile([0.25, 0.45, 0.85], (len(F), 1)), alpha=0.55, zorder=3)
    _back_view(ax, f"brace shell ({'in place' if 'loaded' in run.brace else 'as designed'})")
    ax.autoscale_view()
    c = run.result.get("load", {}).get("contact") or {}
    return _contact_lines(c) if c else []


def _validation_matrix(run: RunData, step: float, params: list[str]) -> np.ndarray | None:
    rows = {r["param"]: r for r in run.validation or [] if abs(r["step"] - step) < 1e-12 and r.get("per_vertebra")}
    if not rows:
        return None
    verts = [v for v in VERTEBRAE if v in next(iter(rows.values()))["per_vertebra"]]
    M = np.full((len(params), len(verts)), np.nan)
    for i, p in enumerate(params):
        if p in rows:
            M[i] = [rows[p]["per_vertebra"][v] for v in verts]
    return M


def _top_params(run: RunData, n: int = N_TOP) -> list[str]:
    sens = run.result.get("sensitivity", {})
    ranking = sens.get("ranking") or []
    return list(ranking[:n])


def fig_validation(runs: list[RunData]) -> Figure | None:
    """Fig. 4: relative linearisation error per vertebra (log colours) for the most
    sensitive parameters, for each validation step."""
    runs = [r for r in runs if r.validation and any(x.get("per_vertebra") for x in r.validation)]
    if not runs:
        return None
    steps = sorted({r["step"] for run in runs for r in run.validation})
    allv = [v for run in runs for r in run.validation for v in r["per_vertebra"].values() if v > 0]
    norm = LogNorm(max(min(allv), 1e-6), max(allv))
    fig = _fig(len(steps) * len(runs), w=4.6, h=3.6)
    im, all_axes = None, []
    for sf, run in zip(_run_columns(fig, runs, 4.6 * len(steps)), runs):
        axes = sf.subplots(1, len(steps), squeeze=False)[0]
        all_axes += list(axes)
        validated = list(dict.fromkeys(r["param"] for r in run.validation))
        params = [p for p in _top_params(run, len(validated)) if p in validated][:N_TOP] or validated[:N_TOP]
        for j, step in enumerate(steps):
            ax = axes[j]
            M = _validation_matrix(run, step, params)
            if M is None:
                ax.axis("off")
                continue
            im = ax.imshow(np.where(M > 0, M, np.nan), norm=norm, cmap="magma", aspect="auto")
            ax.set_yticks(range(len(params)), params)
            ax.set_xticks(range(M.shape[1]), VERTEBRAE[: M.shape[1]], rotation=90, fontsize=7)
            ax.set_title(f"{100 * step:g} % change", fontsize=10)
        if im is not None:
            sf.colorbar(im, ax=list(axes), shrink=0.9, label="error / max\ndisplacement [-]")
    fig.suptitle("Linearisation error per vertebra (Fig. 4)", fontsize=11)
    return fig


def fig_displacement(runs: list[RunData]) -> Figure | None:
    """Fig. 5: per-vertebra RMS displacement for a 100 % change of each top parameter."""
    runs = [r for r in runs if r.sensitivity is not None]
    if not runs:
        return None
    fig = _fig(len(runs), w=5.2, h=3.6)
    axes = fig.subplots(1, len(runs), sharey=True, squeeze=False)[0]
    for ax, run in zip(axes, runs):
        s = run.sensitivity
        params = [str(p) for p in s["params"]]
        bones = [str(b) for b in s["per_bone_names"]]
        top = [p for p in _top_params(run) if p in params]
        x = np.arange(len(bones))
        for p in top:
            ax.plot(x, 1e3 * s["per_bone_rms"][:, params.index(p)], marker="o", ms=3, label=p)
        ax.set_xticks(x, bones, rotation=90, fontsize=8)
        ax.set_ylabel("RMS displacement of box corners [mm]")
        ax.set_title(_wrap(run.label, 4.4), fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, title="100 % change of", title_fontsize=8)
    fig.suptitle("Per-vertebra displacement for a 100 % parameter change (Fig. 5)", fontsize=11)
    return fig


def fig_modes(runs: list[RunData], n_modes: int = 4) -> Figure | None:
    """Fig. 6: the first right singular vectors scaled by their singular value, RMS per corner."""
    runs = [r for r in runs if r.sensitivity is not None]
    if not runs:
        return None
    k = min(n_modes, min(r.sensitivity["modes_scaled"].shape[1] for r in runs))
    fig = _fig(len(runs), k, w=6.0, h=1.9)
    axes = fig.subplots(k, len(runs), sharex="col", squeeze=False)
    for c, run in enumerate(runs):
        s = run.sensitivity
        params = [str(p) for p in s["params"]]
        for j in range(k):
            ax = axes[j, c]
            v = 1e3 * s["modes_scaled"][:, j]
            ax.bar(range(len(params)), v, color=np.where(v >= 0, "tab:blue", "tab:orange"))
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylabel(f"mode {j + 1} [mm]", fontsize=8)
            if j == 0:
                ax.set_title(_wrap(run.label, 5.2), fontsize=10)
        axes[-1, c].set_xticks(range(len(params)), params, rotation=90, fontsize=8)
    fig.suptitle("First right singular vectors x singular value / sqrt(n corners) (Fig. 6)", fontsize=11)
    return fig


def fig_tolerances(runs: list[RunData]) -> Figure | None:
    """Table 2 as a chart: sensitivity-based tolerances [%] (5 mm max and RMSE), log scale,
    the linear-regime limit (100 %) marked."""
    runs = [r for r in runs if r.tolerances]
    if not runs:
        return None
    fig = _fig(len(runs), w=4.6, h=6.0)
    axes = fig.subplots(1, len(runs), sharex=True, squeeze=False)[0]
    for ax, run in zip(axes, runs):
        rows = run.tolerances
        names = [r["param"] if r["param"] != "all" else "all (uniform)" for r in rows]
        y = np.arange(len(rows))
        ax.barh(y - 0.2, [r["max_5mm_pct"] for r in rows], height=0.4, label="5 mm max", color="tab:blue")
        ax.barh(y + 0.2, [r["rmse_5mm_pct"] for r in rows], height=0.4, label="5 mm RMSE", color="tab:green")
        ax.set_xscale("log")
        ax.axvline(100.0, color="crimson", ls="--", lw=1.2, label="linear-regime limit (100 %)")
        ax.set_yticks(y, names, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("tolerance on the parameter [%]")
        ax.set_title(_wrap(run.label, 3.6), fontsize=10)
        ax.grid(axis="x", which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("Parameter tolerances for a 5 mm bound (Table 2)", fontsize=11)
    return fig


def fig_convergence(runs: list[RunData]) -> Figure | None:
    """Newton residual norm per iteration, each load step (and a contact brace's force-target
    phase) in its own colour: every iteration of the solve."""
    runs = [r for r in runs if r.result.get("solver", {}).get("load_steps")]
    if not runs:
        return None
    fig = _fig(len(runs), w=4.8, h=3.2)
    axes = fig.subplots(1, len(runs), squeeze=False)[0]
    for ax, run in zip(axes, runs):
        start = 0
        for i, st in enumerate(run.result["solver"]["load_steps"]):
            h = [v for v in st.get("residual_history", []) if v is not None and v > 0]
            if not h:
                continue
            it = np.arange(start, start + len(h))
            what = ("force target" if st.get("phase") == "force_target"
                    else f"step {i + 1}: load {st['load_factor']:.2f}")
            ax.semilogy(it, h, marker="o", ms=3, label=what + ("" if st.get("converged", True) else " (cut back)"))
            start += len(h)
        tol = run.result.get("resolved_case", {}).get("solve", {}).get("abs_tol")
        if tol:
            ax.axhline(tol, color="grey", ls=":", lw=1)
            ax.text(0, tol, " abs_tol", color="grey", fontsize=7, va="bottom")
        ax.set_xlabel("Newton iterate (all load steps)")
        ax.set_ylabel("residual norm [N, N m]")
        ax.set_title(_wrap(run.label, 4.0), fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("Solver convergence", fontsize=11)
    return fig


def fig_decomposition(runs: list[RunData]) -> Figure | None:
    """What each parameter's column of S is made of (sensitivity.decomposition): its relative
    weight split by the shares of the squared norm into the vertebrae's translations, axial
    rotations and bending; and, with a skin field, its moment about the spinal axis per
    vertebral level (load.levels)."""
    runs = [r for r in runs if r.result.get("sensitivity", {}).get("decomposition")]
    if not runs:
        return None
    with_levels = any(r.result.get("load", {}).get("levels") for r in runs)
    fig = _fig(len(runs), 2 if with_levels else 1, w=5.4, h=3.8)
    axes = np.array(fig.subplots(2 if with_levels else 1, len(runs), squeeze=False))
    colors = {"translation": "#4c72b0", "axial rotation": "#dd8452", "bending": "#55a868"}
    for j, run in enumerate(runs):
        d = run.result["sensitivity"]["decomposition"]["per_parameter"]
        names = sorted(d, key=lambda k: -d[k]["norm_mm"])[:10][::-1]
        ax = axes[0, j]
        left = np.zeros(len(names))
        for label, key in (("translation", "translation_mm"), ("axial rotation", "axial_rotation_mm"),
                           ("bending", "bending_mm")):
            w = np.array([d[n]["relative_weight"] * (d[n][key] / d[n]["norm_mm"]) ** 2 if d[n]["norm_mm"] > 0 else 0.0
                          for n in names])
            ax.barh(np.arange(len(names)), w, left=left, color=colors[label], label=label)
            left += w
        ax.set_yticks(np.arange(len(names)), names, fontsize=8)
        ax.set_xlabel("relative weight, split by share of |S_j|^2")
        ax.set_title(_wrap(run.label, 4.2), fontsize=10)
        ax.grid(alpha=0.3, axis="x")
        ax.legend(fontsize=7, loc="lower right")
        if with_levels:
            ax2 = axes[1, j]
            lv = run.result.get("load", {}).get("levels") or []
            x = np.arange(len(lv))
            ax2.bar(x, [v["axial_moment_Nm"] for v in lv], color="#8172b3")
            ax2.set_xticks(x, [v["vertebra"] for v in lv], rotation=90, fontsize=8)
            ax2.set_ylabel("skin field's axial moment [N m]")
            ax2.axhline(0, color="grey", lw=0.8)
            ax2.grid(alpha=0.3, axis="y")
    fig.suptitle("The parts of each column of S" + ("; the field's twist per level" if with_levels else ""),
                 fontsize=10)
    return fig


# ------------------------------------------------------------------ layout check
def _text_artists(fig: Figure) -> list[tuple[str, str, object]]:
    """``(name, group, artist)`` of every visible, non-empty text artist of ``fig``: the
    figure's and subfigures' titles and texts, each axes' titles, axis labels, offset texts
    and drawn tick labels (those inside the view interval), texts, annotations, legends and
    tables. Tick labels of one axis share a group (the axis spaces them itself); a legend or
    table is one artist."""
    from matplotlib.text import Text

    out: list[tuple[str, str, object]] = []
    seen: set[int] = set()

    def add(name, group, a):
        if a is None or id(a) in seen or not a.get_visible():
            return
        if isinstance(a, Text) and not a.get_text().strip():
            return
        seen.add(id(a))
        out.append((name, group, a))

    def figure_texts(f, tag):
        add(f"{tag} suptitle", f"{tag}", getattr(f, "_suptitle", None))
        for t in f.texts:
            add(f"{tag} text {t.get_text()[:30]!r}", f"{tag}text{id(t)}", t)
        for leg in f.legends:
            add(f"{tag} legend", f"{tag}legend{id(leg)}", leg)
        for k, sf in enumerate(getattr(f, "subfigs", [])):
            figure_texts(sf, f"{tag}.sub{k}")

    figure_texts(fig, "figure")
    for i, ax in enumerate(fig.get_axes()):
        if not ax.get_visible():
            continue
        tag = f"axes {i} ({ax.get_title()[:30]!r})"
        for loc, t in (("left", ax._left_title), ("center", ax.title), ("right", ax._right_title)):
            add(f"{tag} {loc} title", f"{i}title{loc}", t)
        if ax.axison:
            for w, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
                add(f"{tag} {w} label", f"{i}{w}label", axis.label)
                add(f"{tag} {w} offset text", f"{i}{w}ticks", axis.get_offset_text())
                lo, hi = sorted(axis.get_view_interval())
                eps = 1e-9 * max(abs(lo), abs(hi), 1e-300)
                for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                    if lo - eps <= tick.get_loc() <= hi + eps:
                        for lab in (tick.label1, tick.label2):
                            if lab.get_visible():
                                add(f"{tag} {w} tick label {lab.get_text()!r}", f"{i}{w}ticks", lab)
        for t in ax.texts:
            add(f"{tag} text {t.get_text()[:30]!r}", f"{i}text{id(t)}", t)
        leg = ax.get_legend()
        if leg is not None:
            add(f"{tag} legend", f"{i}legend", leg)
        for tb in ax.tables:
            add(f"{tag} table", f"{i}table{id(tb)}", tb)
    return out


def layout_problems(fig: Figure, tol_px: float = 0.5) -> list[str]:
    """What is wrong with the layout of ``fig`` after a draw, as sentences (empty: nothing):

    * two text artists (:func:`_text_artists`: titles, axis labels, tick labels of different
      axes, texts, annotations, legends, tables) whose window extents overlap by more than
      ``tol_px`` in both directions;
    * a text artist that reaches outside the figure;
    * a table or a boxed text (a text with a background box, as a table of totals) over the
      drawn data of an axes (the window extent of its lines, collections, patches and images).
      Annotations (labels that point at their data) and legends are exempt."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.table import Table
    from matplotlib.transforms import Bbox
    from matplotlib.text import Annotation, Text

    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    r = canvas.get_renderer()
    arts = _text_artists(fig)
    boxes = [(n, g, a, a.get_window_extent(r)) for n, g, a in arts]
    W, H = fig.bbox.width, fig.bbox.height
    out = []

    def overlap(b1, b2):
        return (min(b1.x1, b2.x1) - max(b1.x0, b2.x0) > tol_px) and (min(b1.y1, b2.y1) - max(b1.y0, b2.y0) > tol_px)

    for n, _, _, b in boxes:
        if b.x0 < -tol_px or b.y0 < -tol_px or b.x1 > W + tol_px or b.y1 > H + tol_px:
            out.append(f"{n} reaches outside the figure (its box {b.x0:.0f}..{b.x1:.0f} x {b.y0:.0f}..{b.y1:.0f} px, "
                       f"the figure 0..{W:.0f} x 0..{H:.0f})")
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            (n1, g1, _, b1), (n2, g2, _, b2) = boxes[i], boxes[j]
            if g1 != g2 and overlap(b1, b2):
                out.append(f"{n1} overlaps {n2}")
    data = []  # the region each axes draws its data in: its data limits on screen, inside the axes
    for ax in fig.get_axes():
        lim = ax.dataLim
        if not (ax.get_visible() and np.all(np.isfinite(lim.get_points()))):
            continue
        b = Bbox.intersection(lim.transformed(ax.transData), ax.bbox)
        if b is not None:
            data.append((ax, b))
    for n, _, a, b in boxes:
        boxed = isinstance(a, Table) or (isinstance(a, Text) and not isinstance(a, Annotation)
                                         and a.get_bbox_patch() is not None)
        for ax, bd in data if boxed else []:
            if overlap(b, bd):
                out.append(f"{n} covers the data drawn in axes {ax.get_title()[:30]!r}")
    return out


FIGURES = {
    "spine": ("Fig. 3: spine and torso from the back", fig_spine),
    "pressure": ("Brace load: skin pressure and the brace or pad totals", fig_pressure),
    "skin_pressure": ("Skin pressure per facet and the patch measure", fig_skin_pressure),
    "validation": ("Fig. 4: linearisation error per vertebra", fig_validation),
    "displacement": ("Fig. 5: per-vertebra displacement for a 100 % change", fig_displacement),
    "modes": ("Fig. 6: scaled right singular vectors", fig_modes),
    "tolerances": ("Table 2: parameter tolerances", fig_tolerances),
    "decomposition": ("What makes a ranking: translation, axial rotation and bending of each column", fig_decomposition),
    "convergence": ("Solver convergence", fig_convergence),
}


def render_figures(figures: dict, data, out_dir: str | Path, dpi: int = 110) -> dict[str, dict]:
    """Render each figure ``figures = {key: (title, fn)}`` of ``fn(data)`` into ``out_dir`` as
    ``<key>.png`` and ``<key>.svg`` (written whole; the SVG without a date, so the same data
    give the same file); ``{key: {'title', 'png', 'svg'}}`` in their order (a figure without
    data, ``fn`` returning None, is left out)."""
    from ..results import _atomic_write
    import io

    out = Path(out_dir)
    done: dict[str, dict] = {}
    for key, (title, fn) in figures.items():
        fig = fn(data)
        if fig is None:
            continue
        paths = {}
        for fmt in ("png", "svg"):
            buf = io.BytesIO()
            fig.savefig(buf, format=fmt, dpi=dpi, metadata={"Date": None} if fmt == "svg" else None)
            paths[fmt] = out / f"{key}.{fmt}"
            _atomic_write(paths[fmt], buf.getvalue())
        done[key] = {"title": title, **paths}
    return done


def render_all(runs: list[RunData], out_dir: str | Path, dpi: int = 110) -> dict[str, dict]:
    """Render every figure the runs have data for (:data:`FIGURES`, :func:`render_figures`)."""
    return render_figures(FIGURES, runs, out_dir, dpi)
