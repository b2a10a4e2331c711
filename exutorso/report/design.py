"""The report of a brace design: ``exutorso report DIR`` on a folder that ``exutorso design
CASE --out DIR`` wrote (it holds ``design.json``), and the ``DIR/report.html`` the design
writes. Built from the folder's files only (no solve).

    design_brace    the brace and the skin pressure, start and optimised: the shell as
                    designed on the unwrapped torso, coloured by its gap to the skin at
                    rest (negative: a pad pushing in), beside the facet pressure (one
                    scale), and horizontal sections through the pads (a pad brace: the pad
                    forces and the pressure)
    design_spine    the spine in the frontal and the sagittal plane at rest and in the
                    start and the optimised brace, and what each brace moves per vertebra
    design_history  the objective and every constraint per evaluation of the optimiser
                    (history.json), failed solves marked

The page: the outcome and the tables of ``design.json`` (variables, measures, constraints,
solves, files), these figures, the 3D view of the two designs side by side, then the two
runs compared as ``exutorso report DIR/start DIR/optimised`` compares them. Figures (PNG,
SVG) and 3D models (glTF) go to ``DIR/figures/``.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import Normalize, TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .rundata import VERTEBRAE, RunData, read_run

START_COLOUR, OPTIMISED_COLOUR, REST_COLOUR = "tab:blue", "tab:orange", "0.45"
GAP_CMAP = "RdBu"
#: the brace files a design folder holds (the shell as designed, in millimetres)
BRACE_FILES = ("brace.start.stl", "brace.start.ply", "brace.optimised.stl", "brace.optimised.ply")


def is_design_folder(d: str | Path) -> bool:
    return (Path(d) / "design.json").is_file()


@dataclass
class DesignData:
    """The files of a design folder: ``design.json``, ``history.json`` and the runs of the
    start and the optimised design (None where a run folder has no result.json)."""

    path: Path
    design: dict[str, Any]
    history: list[dict[str, Any]]
    start: RunData | None
    optimised: RunData | None

    @property
    def runs(self) -> list[RunData]:
        return [r for r in (self.start, self.optimised) if r is not None]


def _json(path: Path, what: str):
    if not path.is_file():
        raise FileNotFoundError(f"{path.parent} is a design folder without {path.name} ({what}); re-run the design")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def read_design(d: str | Path) -> DesignData:
    """Read a design folder; a missing or unreadable file is an error naming it."""
    d = Path(d)
    design = _json(d / "design.json", "the design's summary")
    history = _json(d / "history.json", "every evaluation of the optimiser")
    if not isinstance(history, list):
        raise ValueError(f"{d / 'history.json'}: expected a list of evaluations, got {type(history).__name__}")
    runs = {}
    for name, title in (("start", "start design"), ("optimised", "optimised design")):
        runs[name] = read_run(d / name) if (d / name / "result.json").is_file() else None
        if runs[name] is not None:
            runs[name].title = title
    return DesignData(d, design, history, runs["start"], runs["optimised"])


# ------------------------------------------------------------------ figures
def _is_contact(d: DesignData) -> bool:
    return d.design.get("scenario") == "contact_brace"


def _colour(run: RunData) -> str:
    return START_COLOUR if run.title == "start design" else OPTIMISED_COLOUR


def _rest_skin(geo: dict):
    import trimesh

    from .figures import linear_faces

    return trimesh.Trimesh(geo["nodes_rest"], linear_faces(geo["skin_faces"]), process=False)


def shell_gap(run: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(vertices (n, 3) [m], faces, gap (n,) [mm])`` of a run's brace shell as designed
    (``brace_rest.ply``): the signed distance of each vertex to the skin at rest, positive
    outside it (clearance), negative inside (a pad that pushes the skin in by that much
    when the brace is on). None without a shell or a tissue skin."""
    geo = run.geometry
    mesh = run.brace.get("rest")
    if geo is None or mesh is None or "skin_faces" not in geo:
        return None
    import trimesh

    V = np.asarray(mesh.vertices, float)
    inside = trimesh.proximity.signed_distance(_rest_skin(geo), V)  # trimesh: positive inside the skin
    return V, np.asarray(mesh.faces, np.int64), -1e3 * inside


def _map_axes(ax, title: str) -> None:
    ax.set_xlim(180, -180)
    ax.set_xticks([180, 90, 0, -90, -180], ["front", "left", "back", "right", "front"])
    ax.set_ylabel("Y [mm] (cranial)")
    ax.set_title(title, fontsize=10)


def _torso_centre(geo: dict) -> np.ndarray:
    return geo["com_rest"][geo["vertebra_index"]].mean(axis=0)


def _pad_heights(run: RunData) -> list[tuple[str, float, float]]:
    """``(pad, level, height [m])`` of the brace's pads at rest (reliefs left out)."""
    from ..geometry.skinmap import level_height, vertebra_heights

    geo = run.geometry
    names = [str(n) for n in geo["bone_names"]]
    heights = vertebra_heights(names, geo["com_rest"])
    pads = run.result.get("load", {}).get("pads", [])
    return [(p["pad"], float(p["level"]), level_height(float(p["level"]), heights)) for p in pads
            if "level" in p and not str(p["pad"]).endswith("_relief")]


def _section(mesh, y: float) -> np.ndarray:
    """Segments ``(k, 2, 2)`` [mm] (X, Z) of a surface cut by the plane at height ``y``."""
    import trimesh

    seg = trimesh.intersections.mesh_plane(mesh, [0.0, 1.0, 0.0], [0.0, y, 0.0])
    return 1e3 * np.asarray(seg)[:, :, [0, 2]] if len(seg) else np.zeros((0, 2, 2))


def _design_lines(run: RunData) -> list[str]:
    from .figures import _fmt

    load = run.result.get("load", {})
    c = load.get("contact") or {}
    m = (run.result.get("design") or {}).get("measures", {})
    cobb = run.result.get("cobb_deg", {}).get("loaded")
    lines = ["Cobb in the brace", f"  {_fmt(cobb)} deg", "patch pressure", f"  {_fmt(m.get('patch_pressure'))} kPa",
             "raw peak", f"  {_fmt(m.get('peak_pressure'))} kPa", "total force", f"  {_fmt(m.get('total_force'))} N"]
    if c:
        lines += ["strap tension", f"  {_fmt(c.get('strap_tension_N'))} N"]
    return lines


def fig_design_brace(d: DesignData) -> Figure | None:
    """The brace and the skin pressure before and after (see the module docstring)."""
    from .figures import PRESSURE_CMAP, _draw_mesh, _pad_totals, _scalar_mappable, _text_panel, _unwrap, \
        _wrap, facet_pressure
    from matplotlib.patches import Ellipse

    from ..mechanics.skin_pressure import patch_radius_m

    runs = [r for r in d.runs if r.geometry is not None]
    if not runs:
        return None
    contact = _is_contact(d) and all(r.brace.get("rest") is not None for r in runs)
    press = {id(r): facet_pressure(r) for r in runs}
    vmax = max([float(p["pressure_kPa"].max()) for p in press.values() if p is not None] + [1e-9])
    gaps = {id(r): shell_gap(r) for r in runs} if contact else {}
    glim = max([float(np.abs(g[2]).max()) for g in gaps.values() if g is not None] + [1.0])
    gnorm = TwoSlopeNorm(0.0, -glim, glim)
    fig = Figure(figsize=(13.5, 5.2 * len(runs) + (4.4 if contact else 0.0)), layout="constrained")
    rows = fig.subfigures(len(runs) + (1 if contact else 0), 1, squeeze=False,
                          height_ratios=[5.2] * len(runs) + ([4.4] if contact else []))[:, 0]
    for sf, run in zip(rows, runs):
        sf.suptitle(_wrap(run.label, 13.0, 10.5), fontsize=10.5, fontweight="bold")
        a_brace, a_map, a_text = sf.subplots(1, 3, width_ratios=[4.6, 4.6, 1.5])
        geo = run.geometry
        centre = _torso_centre(geo)
        g = gaps.get(id(run))
        if g is not None:
            V, F, gap = g
            uv = _unwrap(V, centre)
            keep = np.ptp(uv[F, 0], axis=1) < 180.0
            a_brace.tripcolor(uv[:, 0], uv[:, 1], F[keep], gap, shading="gouraud", cmap=GAP_CMAP, norm=gnorm,
                              rasterized=True)
            sf.colorbar(_scalar_mappable(colormaps[GAP_CMAP], gnorm), ax=a_brace, shrink=0.75,
                        label="shell's gap to the skin at rest [mm]\n(< 0: pushes in)")
            _map_axes(a_brace, "the shell as designed (unwrapped)")
        else:
            _pad_totals(a_brace, run)
        p = press[id(run)]
        if p is not None:
            X, Fp, pk = p["nodes"], p["facets"], p["pressure_kPa"]
            uv = _unwrap(X, centre)
            keep = np.ptp(uv[Fp, 0], axis=1) < 180.0
            a_map.tripcolor(uv[:, 0], uv[:, 1], Fp[keep], facecolors=pk[keep], cmap=PRESSURE_CMAP, vmin=0.0,
                            vmax=vmax, rasterized=True)
            sf.colorbar(_scalar_mappable(colormaps[PRESSURE_CMAP], Normalize(0.0, vmax)), ax=a_map, shrink=0.75,
                        label="facet pressure [kPa]\n(one scale for both)")
            c0 = np.asarray(p["patch_centre_m"], float)
            r = patch_radius_m(p["patch_area_cm2"])
            rho = max(float(np.hypot(c0[0] - centre[0], c0[2] - centre[2])), 1e-6)
            a_map.add_patch(Ellipse(_unwrap(c0[None], centre)[0], 2 * np.degrees(r / rho), 2e3 * r, fill=False,
                                    ec="tab:cyan", lw=2.0, zorder=6))
        else:
            _draw_mesh(a_map, geo["bone_vertices"], geo["bone_faces"], np.full((len(geo["bone_faces"]), 3), 0.8))
        _map_axes(a_map, f"skin pressure per facet (circle: the {p['patch_area_cm2']:g} cm\N{SUPERSCRIPT TWO} "
                         "patch of the largest mean)" if p is not None else "no skin pressure")
        if p is not None:
            a_map.set_title(_wrap(a_map.get_title(), 4.2), fontsize=10)
        _text_panel(a_text, _design_lines(run))
    if contact:
        _sections(rows[-1], runs)
    fig.suptitle("The brace and the skin pressure, start and optimised design", fontsize=11)
    return fig


def _sections(sf, runs: list[RunData]) -> None:
    """Horizontal sections through the pads of the optimised design (at its pad heights):
    the skin at rest and the start and optimised shells as designed, seen from above."""
    from matplotlib.collections import LineCollection

    last = runs[-1]
    pads = _pad_heights(last)
    if not pads:
        return
    skin = _rest_skin(last.geometry)
    axes = sf.subplots(1, len(pads), squeeze=False)[0]
    sf.suptitle("Sections through the pads (at the optimised pad heights), seen from above: the skin at rest and "
                "each shell as designed", fontsize=10)
    for ax, (name, level, y) in zip(axes, pads):
        ax.add_collection(LineCollection(_section(skin, y), colors=REST_COLOUR, lw=1.2, label="skin at rest"))
        for run in runs:
            ax.add_collection(LineCollection(_section(run.brace["rest"], y), colors=_colour(run), lw=1.6,
                                             label=run.label))
        ax.autoscale_view()
        ax.set_aspect("equal")
        ax.invert_xaxis()
        ax.set_xlabel("X [mm] (<- subject's left)")
        ax.set_ylabel("Z [mm] (anterior up)")
        ax.set_title(f"{name} pad, level {level:.2f}", fontsize=10)
        ax.grid(alpha=0.3)
    sf.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=8)


def _vertebra_path(run: RunData, loaded: bool) -> np.ndarray:
    """``(17, 3)`` [mm] centres of T1..L5 at rest or in the brace."""
    geo = run.geometry
    idx = geo["vertebra_index"]
    return 1e3 * (geo["position"][idx] if loaded else geo["com_rest"][idx])


def fig_design_spine(d: DesignData) -> Figure | None:
    """The spine (vertebral centres T1..L5) in the frontal and the sagittal plane, at rest
    and in the start and the optimised brace, and each brace's shift of every vertebra."""
    from .figures import _fmt

    runs = [r for r in d.runs if r.geometry is not None]
    if not runs:
        return None
    fig = Figure(figsize=(13.0, 6.8), layout="constrained")
    a_front, a_sag, a_shift = fig.subplots(1, 3, width_ratios=[1.0, 1.0, 1.3], sharey=False)
    rest = _vertebra_path(runs[0], False)
    rv = (runs[0].result.get("design") or {}).get("rest", {})
    rc = runs[0].result.get("cobb_deg", {}).get("rest")
    a_front.plot(rest[:, 0], rest[:, 1], color=REST_COLOUR, ls="--", marker="o", ms=3,
                 label=f"rest: Cobb {_fmt(rc)} deg")
    a_sag.plot(rest[:, 2], rest[:, 1], color=REST_COLOUR, ls="--", marker="o", ms=3,
               label=f"rest: kyphosis {_fmt(rv.get('kyphosis'))}, lordosis {_fmt(rv.get('lordosis'))} deg")
    x = np.arange(len(VERTEBRAE))
    for run in runs:
        colour = _colour(run)
        p = _vertebra_path(run, True)
        m = (run.result.get("design") or {}).get("measures", {})
        cobb = run.result.get("cobb_deg", {}).get("loaded")
        a_front.plot(p[:, 0], p[:, 1], color=colour, marker="o", ms=3, label=f"{run.label}: Cobb {_fmt(cobb)} deg")
        a_sag.plot(p[:, 2], p[:, 1], color=colour, marker="o", ms=3,
                   label=f"{run.label}: {_fmt(m.get('kyphosis'))}, {_fmt(m.get('lordosis'))} deg")
        shift = p - rest
        a_shift.plot(x, shift[:, 0], color=colour, marker="o", ms=3, label=f"{run.label}: lateral (X)")
        a_shift.plot(x, shift[:, 2], color=colour, marker="s", ms=3, ls=":", label=f"{run.label}: anterior (Z)")
    for ax in (a_front, a_sag):
        ax.set_yticks(rest[:, 1], VERTEBRAE, fontsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.2))  # below the axis label
    a_front.invert_xaxis()
    a_front.set_xlabel("X [mm]\n(<- subject's left | right ->)")
    a_front.set_title("frontal plane, from the back\n(X stretched: not to scale)", fontsize=10)
    a_sag.set_xlabel("Z [mm]\n(posterior | anterior ->)")
    a_sag.set_title("sagittal plane, from the right\n(Z stretched: not to scale)", fontsize=10)
    a_shift.axhline(0.0, color="k", lw=0.6)
    a_shift.set_xticks(x, VERTEBRAE, rotation=90, fontsize=8)
    a_shift.set_ylabel("shift of the centre in the brace [mm]")
    a_shift.set_title("what each brace moves, per vertebra\n(+X: to the subject's left)", fontsize=10)
    a_shift.grid(alpha=0.3)
    a_shift.legend(fontsize=7.5)
    fig.suptitle("The spine at rest and in each brace", fontsize=11)
    return fig


def _history_array(history: list[dict], key: str) -> np.ndarray:
    return np.array([np.nan if h.get(key) is None else float(h[key]) for h in history], float)


def fig_design_history(d: DesignData) -> Figure | None:
    """The objective and each constraint per evaluation (each a full solve), the optimiser's
    iterations shaded in turn, failed solves marked, the design written out starred."""
    h = d.history
    if not h:
        return None
    ev = np.array([int(r.get("evaluation", i)) for i, r in enumerate(h)])
    failed = np.array([r.get("status") != "converged" for r in h])
    cnames = [k for k in h[0] if k.startswith("c_")]
    fig = Figure(figsize=(12.0, 4.6), layout="constrained")
    a_obj, a_con = fig.subplots(1, 2)
    it = np.array([int(r.get("iteration", 0)) for r in h])
    for ax in (a_obj, a_con):
        for k in np.unique(it)[::2]:  # every other iteration shaded
            sel = ev[it == k]
            ax.axvspan(sel.min() - 0.5, sel.max() + 0.5, color="0.93", lw=0, zorder=0)
    f = _history_array(h, "objective")
    a_obj.plot(ev[~failed], f[~failed], color="tab:blue", marker="o", ms=4, label="objective (start = 1)")
    best = d.design.get("variables", [])
    names = [v["name"] for v in best]
    opt = np.array([v["optimised"] for v in best], float)
    written = [i for i, r in enumerate(h) if r.get("status") == "converged" and names
               and np.allclose([r.get(n, np.nan) for n in names], opt, rtol=1e-12, atol=1e-12)]
    if written:
        a_obj.plot(ev[written[0]], f[written[0]], marker="*", ms=14, color="gold", mec="k", ls="none",
                   label="the optimised design (written out)", zorder=5)
    for ax in (a_obj, a_con):
        if failed.any():
            ax.plot(ev[failed], np.full(failed.sum(), 0.97), transform=ax.get_xaxis_transform(), marker="x",
                    ms=9, mew=2, color="crimson", ls="none", label="failed solve (not used)", zorder=6)
        ax.set_xlabel("evaluation (a full solve); shaded: every other optimiser iteration")
        ax.grid(alpha=0.3)
        ax.set_xlim(ev.min() - 0.6, ev.max() + 0.6)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    obj = d.design.get("objective", "objective")
    a_obj.set_ylabel(f"{obj} / its start value")
    a_obj.set_title(f"objective ({obj})", fontsize=10)
    a_obj.legend(fontsize=8)
    cmap = colormaps["tab10"]
    for i, c in enumerate(cnames):
        a_con.plot(ev[~failed], _history_array(h, c)[~failed], marker="o", ms=3, color=cmap(i % 10),
                   label=c[2:].replace("_", " "))
    a_con.axhline(0.0, color="crimson", lw=1.0)
    lo = min(-0.1, float(np.nanmin([_history_array(h, c)[~failed].min() for c in cnames] + [0.0])) - 0.05)
    a_con.axhspan(lo, 0.0, color="crimson", alpha=0.08, lw=0)
    a_con.set_ylim(bottom=lo)
    a_con.set_ylabel("constraint (>= 0: met; 1: the whole margin)")
    a_con.set_title("constraints (below the red line: violated)", fontsize=10)
    a_con.legend(fontsize=7.5, ncols=2)
    fig.suptitle(f"The optimiser's {len(h)} evaluations", fontsize=11)
    return fig


DESIGN_FIGURES = {
    "design_brace": ("The brace and the skin pressure, start and optimised", fig_design_brace),
    "design_spine": ("The spine in the frontal and the sagittal plane, at rest and in each brace", fig_design_spine),
    "design_history": ("The objective and the constraints per evaluation", fig_design_history),
}

DESIGN_CAPTIONS = {
    "design_brace": "Top rows: each design's shell as designed (before it is put on) on the torso unwrapped around "
                    "the spine (0 deg at the back, the subject's left at +90 deg), coloured by its signed distance to "
                    "the skin at rest: blue is clearance, red a pad that pushes the skin in by that much; beside it "
                    "the skin pressure per facet in the brace, one colour scale for both designs, the circle the "
                    "patch of the largest mean pressure that design.pressure_limit_kPa limits. Bottom: horizontal "
                    "sections through the pads at the optimised design's pad heights. A pad brace shows its pad "
                    "forces instead of a shell.",
    "design_spine": "Centres of T1-L5 at rest (dashed) and in the start and the optimised brace, in the frontal plane "
                    "seen from the back and in the sagittal plane seen from the subject's right; right: the shift of "
                    "each vertebra's centre by each brace, lateral (solid) and anterior (dotted). The Cobb angles "
                    "are those of each run (result.json), kyphosis T4-T12 and lordosis L1-L5 the design measures.",
    "design_history": "Every evaluation of the optimiser in order (history.json), each a full solve from the last "
                      "converged design; the bands mark the optimiser's iterations. Left: the objective over its start "
                      "value; right: each constraint, normalised so that 0 is the limit and 1 the whole margin "
                      "(force budget, patch pressure limit, kyphosis and lordosis within the sagittal tolerance). A "
                      "failed solve (a cross) is not used: the optimiser steps back.",
}


def render_design_figures(d: DesignData, out_dir: str | Path, dpi: int = 110) -> dict[str, dict]:
    """Render :data:`DESIGN_FIGURES` into ``out_dir`` as PNG and SVG (:func:`.figures.render_figures`)."""
    from .figures import render_figures

    return render_figures(DESIGN_FIGURES, d, out_dir, dpi)


# ------------------------------------------------------------------ page
def _e(x: Any) -> str:
    return html.escape(str(x))


def _n(x: Any, fmt: str = ".4g") -> str:
    if isinstance(x, bool) or x is None:
        return "-" if x is None else str(x)
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return "-" if not math.isfinite(x) else format(x, fmt)
    return _e(x)


def _rows(head: list[str], rows: list[list[Any]]) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"]
    for r in rows:
        cells = [f"<th>{_e(r[0])}</th>"]
        for c in r[1:]:
            if isinstance(c, str) and c.startswith("<"):
                cells.append(f"<td>{c}</td>")
            elif isinstance(c, (int, float)) or c is None:
                cells.append(f'<td class="num">{_n(c)}</td>')
            else:
                cells.append(f"<td>{_e(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(out + ["</table>"])


def _ok(v: Any) -> str:
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return "-"
    return f'<span class="{"ok" if v >= -1e-6 else "bad"}">{v:.4g}</span>'


def design_html(d: DesignData) -> str:
    """The design's own sections: outcome, variables, measures, constraints, solves, files."""
    j = d.design
    obj = j.get("objective", "")
    st, op, re_ = j.get("start", {}), j.get("optimised", {}), j.get("rerun", {}) or {}
    o = j.get("optimiser", {})
    parts = ["<h2>The design</h2>"]
    head = []
    for run, what in ((d.start, "start design"), (d.optimised, "optimised design (re-run from its case file)")):
        c = run.result.get("cobb_deg", {}) if run is not None else {}
        if run is None:
            head.append(f"{what}: no run folder")
        elif isinstance(c.get("loaded"), (int, float)):
            head.append(f"{what}: Cobb {c['loaded']:.1f} deg in the brace (rest {c.get('rest', float('nan')):.1f})")
        else:
            head.append(f'{what}: <span class="bad">did not reach equilibrium</span> '
                        f"({_e(run.result.get('solver', {}).get('diagnosis', run.result.get('solver', {}).get('message', '')))})")
    feasible = op.get("feasible")
    parts.append('<p id="design-outcome">' + "<br>".join(head) + "<br>"
                 + ("optimised design " + ('<span class="ok">feasible</span>' if feasible
                                           else '<span class="bad">infeasible</span>') if feasible is not None else "")
                 + f"; optimiser {_e(o.get('method', ''))}: {_e(o.get('message', ''))} ({_n(o.get('iterations'))} "
                   f"iterations, {_n(o.get('evaluations'))} evaluations, {_n(o.get('rejected'))} rejected)</p>")
    parts.append("<h3>Variables</h3>" + _rows(
        ["variable", "kind", "lower", "upper", "start", "optimised", "change"],
        [[v["name"], v.get("kind", ""), v["bounds"][0], v["bounds"][1], v["start"], v["optimised"],
          v["optimised"] - v["start"]] for v in j.get("variables", [])]))
    rest = (d.start.result.get("design") or {}).get("rest", {}) if d.start is not None else {}
    keys = list(dict.fromkeys([*st.get("values", {}), *op.get("values", {})]))
    rr = re_.get("measures") or {}
    parts.append(f"<h3>Measures (objective: {_e(obj)})</h3>" + _rows(
        ["measure", "rest", "start", "optimised (optimiser's solve)", "optimised, re-run"],
        [[k, rest.get(k), st.get("values", {}).get(k), op.get("values", {}).get(k), rr.get(k)] for k in keys])
        + f'<p class="note">{_e(re_.get("note", ""))}</p>')
    cn = list(dict.fromkeys([*st.get("constraints", {}), *op.get("constraints", {})]))
    parts.append("<h3>Constraints (>= 0: met)</h3>" + _rows(
        ["constraint", "start", "optimised"],
        [[c, _ok(st.get("constraints", {}).get(c)), _ok(op.get("constraints", {}).get(c))] for c in cn]))
    mp = j.get("main_pad", {})
    if mp:
        parts.append("<h3>Main pad</h3>" + _rows(["", "level", "angle posterior of lateral [deg]"], [
            [k, (mp.get(k) or {}).get("level"), (mp.get(k) or {}).get("angle_deg_posterior_of_lateral")]
            for k in ("start", "optimised")]))
    sv = j.get("solves", {})
    parts.append("<h3>Solves and time</h3>" + _rows(["", "count / seconds"], [[k, v] for k, v in sv.items()]
                                                     + [[f"time: {k}", v] for k, v in j.get("timings_s", {}).items()]))
    fd = j.get("fd_check")
    if isinstance(fd, dict):
        parts.append("<h3>Finite-difference check of the gradients</h3><pre>" + _e(json.dumps(fd, indent=1)[:4000])
                     + "</pre>")
    files = [(f, (d.path / f).stat().st_size) for f in
             ("case.optimised.toml", "design.json", "history.csv", "history.json", *BRACE_FILES)
             if (d.path / f).is_file()]
    mesh = j.get("brace_mesh", {})
    parts.append("<h3>Files</h3>" + _rows(["file", "bytes"], [[f, s] for f, s in files])
                 + (f'<p>{_e(mesh.get("note", ""))}</p>' if mesh else ""))
    return "\n".join(parts)


def write_design_report(directory: str | Path, out: str | Path | None = None,
                        figures_dir: str | Path | None = None) -> Path:
    """Write the report of a design folder (``DIR/report.html``; ``out`` an HTML file or an
    existing folder); returns its path."""
    from ..results import write_text
    from .figures import render_all
    from .html import figure_html, render_html
    from .view3d import view_html, write_models

    d = read_design(directory)
    out = Path(out) if out is not None else d.path / "report.html"
    if out.is_dir():
        out = out / "report.html"
    figures_dir = Path(figures_dir) if figures_dir is not None else out.parent / "figures"
    runs = d.runs
    own = render_design_figures(d, figures_dir)
    figures = render_all(runs, figures_dir) if runs else {}
    view = view_html(write_models(runs, figures_dir)) if runs else ""
    intro = design_html(d) + "<h2>Design figures</h2>" + "\n".join(
        figure_html(k, f, DESIGN_CAPTIONS.get(k, "")) for k, f in own.items())
    if runs:
        intro += '<p class="note">Below: the two runs compared (as <code>exutorso report DIR/start DIR/optimised</code>).</p>'
    title = f"exutorso design: {d.design.get('case', '') or d.path.name}"
    write_text(out, render_html(runs, figures, view, title=title, intro=intro) if runs else
               f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{_e(title)}</title></head><body>"
               f"<h1>{_e(title)}</h1>{intro}</body></html>\n")
    return out
