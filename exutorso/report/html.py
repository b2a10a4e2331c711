"""The run report: one self-contained HTML file, readable offline, built from the files of
run folders only. Everything it shows is inside it: the figures as PNG data, the 3D view's
models (glTF) and its script (three.js, vendored, as ``data:`` modules; :mod:`.view3d`). It
loads nothing from anywhere else, not even from the files beside it.

One folder gives ``DIR/report.html`` (figures also as PNG and SVG, the 3D models as glTF,
in ``DIR/figures/``); several folders give a comparison: the summary with one column per
run, every figure with the runs side by side and their 3D views turning together (default
``report_<a>_vs_<b>.html`` in the current folder, figures in ``<that name>_figures/``). A
design folder (``exutorso design``: it holds ``design.json``) gives the design report
(:mod:`.design`).

Sections: summary (model, load, Cobb angles, solver), the figures, the 3D view, mesh
quality, solver convergence (every load step with its Newton residual history), the brace
contact or pad totals, sensitivities (ranking, tolerance table, finite-difference check,
Fig. 4 validation), timings, provenance (versions, plugins, the resolved case).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

from ..results import write_text
from .rundata import RunData, read_run
from .view3d import VIEW_CSS

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 1280px;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; margin-top: 1.8em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #555; } .bad { color: #b00020; font-weight: bold; }
.ok { color: #1b7f3b; font-weight: bold; } .note { color: #666; font-style: italic; }
pre { background: #f7f7f7; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
.cobb { font-size: 1.15em; }
"""

CAPTIONS = {
    "spine": "Skeleton and skin seen from the back (the subject's left on the left), at rest and in the brace. "
             "Vertebrae in the brace are coloured by their displacement (RMS over the 8 corners of their box); "
             "red lines: the end plates that define the Cobb angle.",
    "pressure": "Skin pressure of the brace (nodal force over the node's share of the skin area) on the skin "
                "unwrapped around the spine (0 deg at the back, the subject's left at +90 deg), with the brace "
                "shell or the pad totals. Skeleton-only runs show the pad forces on the bones.",
    "skin_pressure": "Skin pressure per skin facet (the mean of its nodes' pressures; a contact run's node pressure "
                     "is the sum of its contact pairs' normal force over area) on the unwrapped skin. The circle "
                     "marks the patch of the stated area (default 10 cm2) with the largest mean pressure, the "
                     "mesh-independent pressure measure that design.pressure_limit_kPa limits; the raw peak is "
                     "that of one contact pair and follows the mesh (docs/theory.md).",
    "validation": "Error of the linear prediction S dxi against the re-solved equilibrium, per vertebra (RMS over "
                  "its corners), divided by the largest vertebra displacement under the brace; log colour scale.",
    "displacement": "RMS displacement of each vertebra's box corners for a 100 % change of each of the most "
                    "sensitive parameters (a column of S).",
    "modes": "The first four right singular vectors of S, scaled by their singular value and divided by "
             "sqrt(number of corners): the parameter combinations that move the spine most.",
    "tolerances": "Sensitivity-based tolerances (paper eq. 13) for a 5 mm bound per corner (max) and over all "
                  "corners (RMSE); above 100 % the linear model no longer holds and the value only means 'loose'.",
    "convergence": "Residual norm of every Newton iterate, load step after load step.",
}


def _e(x: Any) -> str:
    return html.escape(str(x))


def _num(x: Any, fmt: str = ".3g") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return f"{x:.0f}" if 1e3 <= abs(x) < 1e7 else format(x, fmt)
    return _e(x)


def _table(rows: list[list[Any]], head: list[str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        cells = []
        for i, c in enumerate(r):
            if i == 0:
                cells.append(f"<th>{_e(c)}</th>")
            elif isinstance(c, str) and c.startswith("<"):
                cells.append(f"<td>{c}</td>")
            else:
                cells.append(f'<td class="num">{_num(c)}</td>' if isinstance(c, (int, float)) else f"<td>{_e(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _get(d: dict, path: str, default: Any = None) -> Any:
    for k in path.split("."):
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def _summary_rows(runs: list[RunData]) -> list[list[Any]]:
    def row(label, fn):
        return [label] + [fn(r.result) for r in runs]

    def cobb(res, key):
        c = res.get("cobb_deg", {})
        if c.get(key) is None:
            return "-"
        return f"{c[key]:.2f} deg ({'-'.join(c.get(f'{key}_end_vertebrae', []))})"

    return [
        row("case", lambda r: r.get("case", "")),
        row("description", lambda r: _get(r, "resolved_case.description", "")),
        row("bodies / joints", lambda r: f"{_get(r, 'model.n_bodies')} / {_get(r, 'model.n_joints')}"),
        row("degrees of freedom (free)", lambda r: f"{_get(r, 'model.n_dof')} ({_get(r, 'model.n_free_dof')})"),
        row("tetrahedra / nodes", lambda r: (f"{_get(r, 'model.n_tets')} / {_get(r, 'model.n_nodes')}"
                                             if _get(r, "model.n_tets") else "no soft tissue")),
        row("load", lambda r: f"{_get(r, 'resolved_case.load.scenario', '')}, {_num(_get(r, 'load.total_N'), '.1f')} N"),
        row("Cobb angle at rest", lambda r: cobb(r, "rest")),
        row("Cobb angle in the brace", lambda r: cobb(r, "loaded")),
        row("apical axial rotation (rest / brace)",
            lambda r: f"{_num(_get(r, 'spine.apical_axial_rotation_deg.rest'), '.2f')} / "
                      f"{_num(_get(r, 'spine.apical_axial_rotation_deg.loaded'), '.2f')} deg "
                      f"({_get(r, 'spine.apical_vertebra_rest', '-')})"),
        row("max vertebra displacement", lambda r: f"{_num(_get(r, 'spine.max_vertebra_displacement_mm'), '.2f')} mm "
                                                   f"({_get(r, 'spine.max_vertebra_displacement_at', '-')})"),
        row("solver", lambda r: f"{_get(r, 'solver.backend')}: "
                                f"{'converged' if _get(r, 'solver.converged') else 'NOT converged'}, "
                                f"{_get(r, 'solver.newton_iterations')} Newton iterations, residual "
                                f"{_num(_get(r, 'solver.residual_norm'), '.2e')}"),
        row("total time", lambda r: f"{_num(_get(r, 'timings_s.total'), '.2f')} s"),
    ]


def _mesh_quality(run: RunData) -> str:
    q = _get(run.result, "model.mesh_quality")
    if not q:
        return '<p class="note">No soft-tissue mesh (skeleton only).</p>'
    keys = [("n_tets", "tetrahedra"), ("n_nodes", "nodes"), ("n_skin_nodes", "skin nodes"),
            ("n_bone_nodes", "bone nodes"), ("n_free_nodes", "free nodes"), ("n_inverted", "inverted tets"),
            ("n_degenerate", "degenerate tets"), ("min_radius_ratio", "min radius ratio"),
            ("median_radius_ratio", "median radius ratio"), ("min_dihedral_deg", "min dihedral [deg]"),
            ("max_dihedral_deg", "max dihedral [deg]"), ("mean_edge", "mean edge [m]"),
            ("volume_ratio", "tet volume / skin volume")]
    rows = [[label, q[k]] for k, label in keys if k in q]
    if "mesher" in q:
        rows.insert(0, ["mesher", {"carved": "carved (bones cut out, Netgen)",
                                   "embedded": "embedded (bone samples as nodes)"}.get(q["mesher"], q["mesher"])])
    hist = q.get("dihedral_histogram")
    if hist:  # tets by their smallest dihedral angle
        e, c = hist["edges_deg"], hist["counts"]
        rows.append(["tets by smallest dihedral [deg]",
                     ", ".join(f"{e[i]:g}-{e[i + 1]:g}: {c[i]}" for i in range(len(c)))])
    cache = q.get("cache")
    if cache:
        rows.append(["mesh cache", ("hit, loaded in {:.2f} s".format(cache["load_s"]) if cache.get("hit")
                                    else "miss, meshed in {:.1f} s".format(cache.get("make_s", float("nan"))))])
    t = _get(run.result, "tissue", {})
    if "principal_stretch_min" in t:
        rows.append(["principal stretch in the brace (min / max)",
                     f"{t['principal_stretch_min']:.3f} / {t['principal_stretch_max']:.3f}"])
    return _table(rows)


def _convergence(run: RunData) -> str:
    steps = _get(run.result, "solver.load_steps")
    if not steps:
        return '<p class="note">This result.json holds no load-step history (written by an older version).</p>'
    rows = []
    for i, s in enumerate(steps):
        hist = ", ".join(f"{v:.2e}" for v in s.get("residual_history", []))
        ok = '<span class="ok">yes</span>' if s.get("converged") else '<span class="bad">no (cut back)</span>'
        phase = "force target" if s.get("phase") == "force_target" else "load step"
        rows.append([str(i + 1), phase, s.get("load_factor"), s.get("iterations"), f"{s.get('residual', 0):.2e}", ok,
                     hist])
    msg = _get(run.result, "solver.message")
    return _table(rows, ["#", "phase", "load factor", "Newton iterations", "final residual", "converged",
                         "residual history [N, N m]"]) + (f"<p>{_e(msg)}</p>" if msg else "")


def _load(run: RunData) -> str:
    load = run.result.get("load", {})
    c = load.get("contact")
    if c:
        keys = ["total_normal_N", "total_tangential_N", "contact_area_m2", "peak_pressure_kPa", "patch_pressure_kPa",
                "patch_area_cm2", "mean_pressure_kPa", "n_active_nodes", "slip_fraction", "net_force_on_brace_N", "strap_tension_N", "friction_coefficient",
                "converged"]
        def fmt(v):
            if isinstance(v, list):
                return ", ".join(f"{x:.4g}" for x in v)
            return f"{v:.4g}" if isinstance(v, float) else str(v)

        rows = [[k, fmt(c[k])] for k in keys if k in c]
        return "<h3>Brace contact totals</h3>" + _table(rows, ["quantity", "value"])
    src = load.get("source_contact")
    if src:  # a contact field carried from another subject: self-equilibrated, no pad resultants
        rows = [["source case", load.get("source_case", "-")], ["source subject", load.get("source_subject", "-")],
                ["directions", load.get("directions", "-")],
                ["carried field: sum of nodal force magnitudes [N]", load.get("total_N")],
                ["carried field: skin nodes", sum(int(p.get("n_nodes", 0)) for p in load.get("pads", []))],
                ["source field: sum of nodal force magnitudes [N]", load.get("source_total_N")]]
        rows += [[f"source contact: {k}", v] for k, v in src.items()]
        return "<h3>Carried contact field</h3>" + _table(rows, ["quantity", "value"])
    pads = load.get("pads", [])
    rows = []
    for p in pads:
        rows.append([p.get("pad", "?"), p.get("side") or ", ".join(p.get("bones", [])), p.get("force_N"),
                     1e4 * p["area_m2"] if isinstance(p.get("area_m2"), (int, float)) else "-",
                     p.get("peak_pressure_kPa", "-"), p.get("n_nodes", "-")])
    rows.append(["total", "", load.get("total_N"), "", "", ""])
    return "<h3>Brace pad totals</h3>" + _table(rows, ["pad", "side / bones", "force [N]", "area [cm^2]",
                                                       "peak pressure [kPa]", "skin nodes"])


def _sensitivity(run: RunData) -> str:
    sen = run.result.get("sensitivity")
    if not sen:
        return ('<p class="note">Sensitivities were not computed (set <code>[sensitivity] enabled = true</code> '
                'or run with <code>--validate</code> / <code>--check-fd</code>).</p>')
    out = []
    norms = sen.get("column_norm_mm", {})
    out.append("<h3>Ranking (column norm of S)</h3>")
    out.append(_table([[str(i + 1), p, norms.get(p)] for i, p in enumerate(sen.get("ranking", []))],
                      ["rank", "parameter", "|S column| [mm per 100 %]"]))
    tol = sen.get("tolerance_pct", {})
    out.append(f"<h3>Tolerances for a {_num(tol.get('bound_mm'), 'g')} mm bound [%]</h3>")
    rows = [["all (uniform)", tol.get("uniform_max"), tol.get("uniform_rmse"), ""]]
    for p in sen.get("params", []):
        mx, rm = _get(tol, f"max.{p}"), _get(tol, f"rmse.{p}")
        flag = '<span class="note">beyond the linear regime</span>' if (mx or 0) > 100 and (rm or 0) > 100 else ""
        rows.append([p, mx, rm, flag])
    out.append(_table(rows, ["parameter", "5 mm max", "5 mm RMSE", ""]))
    fd = sen.get("fd_check")
    out.append("<h3>Finite-difference check</h3>")
    if isinstance(fd, dict):
        state = '<span class="ok">passed</span>' if fd.get("passed") else '<span class="bad">FAILED</span>'
        out.append(f"<p>{state}: {len(fd.get('params', {}))} parameters, relative step {fd.get('rel_step')}, "
                   f"{_num(fd.get('time_s'), '.1f')} s.</p>")
        out.append(_table([[p, v.get("max_abs_error"), v.get("bound"), v.get("max_abs_S"),
                            "passed" if v.get("passed") else "FAILED"] for p, v in fd.get("params", {}).items()],
                          ["parameter", "max |FD - S| [m]", "bound [m]", "max |S| [m]", ""]))
    else:
        out.append(f'<p class="note">{_e(fd or "not run")}</p>')
    val = sen.get("validation_max_rel_error")
    out.append("<h3>Validation (Fig. 4)</h3>")
    if val:
        out.append(_table([[f"{100 * float(k):g} % change", f"{100 * v:.2f} %"] for k, v in val.items()],
                          ["step", "largest error / max vertebra displacement"]))
    else:
        out.append('<p class="note">Not run (<code>--validate</code>).</p>')
    return "\n".join(out)


def _timings(run: RunData) -> str:
    t = run.result.get("timings_s", {})
    return _table([[k, v] for k, v in t.items() if isinstance(v, (int, float))], ["phase", "seconds / count"])


def _provenance(run: RunData) -> str:
    plugins = run.result.get("plugins", {})
    rows = [[kind, p.get("name", ""), p.get("version", "")] for kind, p in plugins.items() if isinstance(p, dict)]
    return (f"<p>exutorso {_e(run.result.get('exutorso_version', '?'))}; run folder <code>{_e(run.path)}</code></p>"
            + _table(rows, ["plugin kind", "name", "version"])
            + "<details><summary>resolved case (case.resolved.toml)</summary><pre>"
            + _e(run.case_toml or "(no case.resolved.toml in the run folder)") + "</pre></details>")


def _img(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img alt="{_e(Path(path).stem)}" src="data:image/png;base64,{data}">'


def cobb_line(run: RunData) -> str:
    """'<label>: Cobb angle .. deg at rest, .. deg in the brace' (HTML), or that the run
    reached no equilibrium."""
    c = run.result.get("cobb_deg", {})
    if c.get("rest") is None:
        return ""
    loaded = (f"{c['loaded']:.1f} deg in the brace" if isinstance(c.get("loaded"), (int, float))
              else '<span class="bad">no equilibrium in the brace</span>')
    return f"<strong>{_e(run.label)}</strong>: Cobb angle {c['rest']:.1f} deg at rest, {loaded}"


def figure_html(key: str, f: dict, caption: str) -> str:
    """A rendered figure (:func:`.figures.render_all`) as an embedded PNG with its caption."""
    return (f'<figure id="fig-{key}">{_img(f["png"])}<figcaption><strong>{_e(f["title"])}.</strong> '
            f'{_e(caption)} (SVG: <code>{_e(Path(f["svg"]).name)}</code>)</figcaption></figure>')


def render_html(runs: list[RunData], figures: dict[str, dict], view: str = "", title: str | None = None,
                intro: str = "") -> str:
    """The report page of ``runs`` with the rendered ``figures`` (see :func:`.figures.render_all`),
    the 3D ``view`` (:func:`.view3d.view_html`) and, before the summary, ``intro`` (HTML);
    ``title`` by default names the run or the runs compared."""
    names = [r.label for r in runs]
    if title is None:
        title = f"exutorso report: {names[0]}" if len(runs) == 1 else "exutorso comparison: " + " vs ".join(names)
    css = CSS + (VIEW_CSS if view else "")
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{_e(title)}</title>",
             f"<style>{css}</style></head><body>", f"<h1>{_e(title)}</h1>"]
    cobb = [line for line in map(cobb_line, runs) if line]
    parts.append('<p class="cobb" id="cobb">' + "<br>".join(cobb) + "</p>")
    parts.append(intro)
    parts.append("<h2>Summary</h2>" + _table(_summary_rows(runs), [""] + names if len(runs) > 1 else None))
    parts.append("<h2>Figures</h2>")
    for key, f in figures.items():
        parts.append(figure_html(key, f, CAPTIONS.get(key, "")))
    if view:
        parts.append("<h2>3D view</h2>" + view)
    missing = [t for k, (t, _) in _figure_titles().items() if k not in figures]
    if missing:
        parts.append('<p class="note">Not drawn, for want of data in the run folder: ' + _e("; ".join(missing))
                     + ". Sensitivity figures need <code>[sensitivity] enabled = true</code>, Fig. 4 needs "
                       "<code>--validate</code>.</p>")
    for r in runs:
        head = f" ({_e(r.label)})" if len(runs) > 1 else ""
        parts += [f"<h2>Mesh quality{head}</h2>", _mesh_quality(r),
                  f"<h2>Solver convergence{head}</h2>", _convergence(r),
                  f"<h2>Load{head}</h2>", _load(r),
                  f"<h2>Sensitivities{head}</h2>", _sensitivity(r),
                  f"<h2>Timings{head}</h2>", _timings(r),
                  f"<h2>Provenance{head}</h2>", _provenance(r)]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _figure_titles() -> dict:
    from .figures import FIGURES

    return FIGURES


def write_report(dirs, out: str | Path | None = None, figures_dir: str | Path | None = None) -> Path:
    """Write the report of one run folder (``DIR/report.html``) or the comparison of
    several, from their files only; ``out`` an HTML file or an existing folder to write it
    into; returns the path of the HTML file."""
    from .figures import render_all

    dirs = [Path(d) for d in ([dirs] if isinstance(dirs, (str, Path)) else dirs)]
    if not dirs:
        raise ValueError("report: give at least one run folder")
    runs = [read_run(d) for d in dirs]
    if out is None:
        if len(runs) == 1:
            out = dirs[0] / "report.html"
        else:
            out = Path("report_" + "_vs_".join(d.name for d in dirs) + ".html")
    out = Path(out)
    if out.is_dir():  # a folder: the report goes inside it
        out = out / ("report.html" if len(runs) == 1 else "report_" + "_vs_".join(d.name for d in dirs) + ".html")
    if figures_dir is None:
        figures_dir = out.parent / "figures" if len(runs) == 1 else out.parent / f"{out.stem}_figures"
    from .view3d import view_html, write_models

    figures = render_all(runs, figures_dir)
    view = view_html(write_models(runs, figures_dir))
    write_text(out, render_html(runs, figures, view))
    return out
