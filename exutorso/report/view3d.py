"""The report's interactive 3D view: each run's torso in the brace, which a reader turns,
zooms and compares, offline.

Per run a glTF binary (``model_<k>_<folder>.glb`` beside the figures, embedded in the page
too) holds three meshes, in metres in the subject's frame (X to the subject's left, Y
cranial, Z anterior: glTF's +Y up and +Z front):

    skin   the skin in the brace (the loaded tissue nodes), one colour per facet: its
           facet pressure (:func:`.figures.facet_pressure`) on the report's pressure colour
           map, one scale for every run of the page
    bones  the bone surfaces in the brace
    brace  the brace shell in place (``brace_loaded.ply``; as designed without it), if any

The page shows them with three.js (MIT; ``vendor/three``, see its README), embedded as
``data:`` modules of an import map, and ``viewer.js``: the views side by side, turning
together. Nothing is fetched: a page opened from a file cannot load module scripts from
the files next to it, and a report is read offline.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path

import numpy as np

from .rundata import RunData, loaded_bone_vertices

HERE = Path(__file__).resolve().parent
VENDOR = HERE / "vendor" / "three"

#: import-map name -> (vendored file, {relative import in it: the import-map name it means})
IMPORTS = {
    "three": ("three.module.min.js", {"./three.core.min.js": "three/core"}),
    "three/core": ("three.core.min.js", {}),
    "three/addons/controls/OrbitControls.js": ("OrbitControls.js", {}),
    "three/addons/loaders/GLTFLoader.js": ("GLTFLoader.js", {
        "../utils/BufferGeometryUtils.js": "three/addons/utils/BufferGeometryUtils.js",
        "../utils/SkeletonUtils.js": "three/addons/utils/SkeletonUtils.js"}),
    "three/addons/utils/BufferGeometryUtils.js": ("BufferGeometryUtils.js", {}),
    "three/addons/utils/SkeletonUtils.js": ("SkeletonUtils.js", {}),
}

SKIN_ALPHA = 255
PARTS = ("skin", "bones", "brace")


def _module_source(file: str, rewrite: dict[str, str]) -> str:
    """A vendored module's text with its relative imports named as in the import map; an
    import left relative (another three.js release) is an error, not a page that fails."""
    text = (VENDOR / file).read_text(encoding="utf-8")
    for rel, name in rewrite.items():
        pattern = re.compile(r"""(from\s*)(["'])""" + re.escape(rel) + r"\2")
        text, n = pattern.subn(lambda m: f"{m.group(1)}{m.group(2)}{name}{m.group(2)}", text)
        if n == 0:
            raise RuntimeError(f"{VENDOR / file}: no import of {rel!r} to map to {name!r} (vendor/three/README.md)")
    left = re.findall(r"""from\s*["'](\.{1,2}/[^"']+)["']""", text)
    if left:
        raise RuntimeError(f"{VENDOR / file}: relative imports {left} are not in the import map (view3d.IMPORTS)")
    return text


def import_map() -> str:
    """The ``<script type="importmap">`` of the vendored three.js modules as ``data:`` URLs."""
    imports = {}
    for name, (file, rewrite) in IMPORTS.items():
        data = base64.b64encode(_module_source(file, rewrite).encode("utf-8")).decode("ascii")
        imports[name] = "data:text/javascript;base64," + data
    return '<script type="importmap">' + json.dumps({"imports": imports}) + "</script>"


def _rgba(colors: np.ndarray, alpha: int = 255) -> np.ndarray:
    c = np.clip(np.round(255 * np.asarray(colors, float)[:, :3]), 0, 255).astype(np.uint8)
    return np.c_[c, np.full(len(c), alpha, np.uint8)]


def model_parts(run: RunData, vmax_kpa: float):
    """``{part: trimesh.Trimesh}`` of a run in the brace (see the module docstring), or None
    without geometry (a run that did not reach equilibrium writes none)."""
    import trimesh
    from matplotlib import colormaps

    from .figures import BONE_GREY, PRESSURE_CMAP, facet_pressure, linear_faces

    geo = run.geometry
    if geo is None:
        return None
    parts = {}
    if "skin_faces" in geo:
        d = facet_pressure(run)
        tri = linear_faces(geo["skin_faces"]) if d is None else d["facets"]
        p = np.zeros(len(tri)) if d is None else d["pressure_kPa"]
        V = geo["nodes_loaded"][tri].reshape(-1, 3)  # a vertex per facet corner: one colour per facet
        col = colormaps[PRESSURE_CMAP](np.clip(p / max(vmax_kpa, 1e-12), 0.0, 1.0))
        parts["skin"] = trimesh.Trimesh(V, np.arange(len(V)).reshape(-1, 3),
                                        vertex_colors=np.repeat(_rgba(col, SKIN_ALPHA), 3, axis=0), process=False)
    elif "skin_vertices" in geo:
        n = len(geo["skin_vertices"])
        parts["skin"] = trimesh.Trimesh(geo["skin_vertices"], geo["skin_faces_surface"],
                                        vertex_colors=np.repeat(_rgba([[0.93, 0.80, 0.72]]), n, axis=0),
                                        process=False)
    parts["bones"] = trimesh.Trimesh(loaded_bone_vertices(geo), geo["bone_faces"],
                                     vertex_colors=np.repeat(_rgba([BONE_GREY]), len(geo["bone_vertices"]), axis=0),
                                     process=False)
    mesh = run.brace.get("loaded", run.brace.get("rest"))
    if mesh is not None:
        parts["brace"] = trimesh.Trimesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64),
                                         process=False)
    return parts


def glb_bytes(parts: dict) -> bytes:
    """The parts as one glTF binary, a node per part named by it."""
    import trimesh

    scene = trimesh.Scene()
    for name, mesh in parts.items():
        scene.add_geometry(mesh, node_name=name, geom_name=name)
    return scene.export(file_type="glb", include_normals=False)


def pressure_scale(runs: list[RunData]) -> float:
    """The upper end of the skin-pressure colours [kPa]: the largest facet pressure of the runs."""
    from .figures import facet_pressure

    top = 0.0
    for r in runs:
        d = facet_pressure(r) if r.geometry is not None else None
        if d is not None and len(d["pressure_kPa"]):
            top = max(top, float(np.max(d["pressure_kPa"])))
    return top


def write_models(runs: list[RunData], out_dir: str | Path) -> list[dict]:
    """Write each run's model as ``out_dir/model_<k>_<folder>.glb``; returns per run ``{'label',
    'glb' (path or None), 'parts', 'vmax_kPa'}`` (None: the run has no geometry)."""
    from ..results import _atomic_write

    vmax = pressure_scale(runs)
    out = []
    for k, run in enumerate(runs):
        parts = model_parts(run, vmax)
        rec = {"label": run.label, "glb": None, "parts": [], "vmax_kPa": vmax, "run": run}
        if parts is not None:
            path = Path(out_dir) / f"model_{k}_{re.sub(r'[^A-Za-z0-9_.-]+', '_', run.path.name)}.glb"
            _atomic_write(path, glb_bytes(parts))
            rec.update(glb=path, parts=list(parts))
        out.append(rec)
    return out


def _colour_bar(vmax: float) -> str:
    from matplotlib import colormaps

    from .figures import PRESSURE_CMAP

    stops = ", ".join("rgb({:.0f},{:.0f},{:.0f}) {:.0f}%".format(*(255 * np.array(colormaps[PRESSURE_CMAP](t)[:3])),
                                                              100 * t) for t in np.linspace(0, 1, 11))
    return (f'<div class="view3d-scale"><span>0</span><span class="view3d-bar" style="background: linear-gradient(to '
            f'right, {stops})"></span><span>{vmax:.1f} kPa</span> <span class="note">facet pressure on the skin '
            f'(one scale for every view)</span></div>')


VIEW_CSS = """
#view3d .view3d-row { display: flex; gap: 8px; }
#view3d .view3d-panel { flex: 1 1 0; min-width: 0; border: 1px solid #ddd; }
#view3d .view3d-panel h3 { font-size: 0.95em; margin: 0.3em 0.5em; }
#view3d canvas { width: 100%; height: 560px; display: block; touch-action: none; }
#view3d .view3d-controls { margin: 0.4em 0; font-size: 0.92em; }
#view3d .view3d-controls label { margin-right: 1.2em; }
#view3d .view3d-scale { display: flex; align-items: center; gap: 0.5em; font-size: 0.9em; margin: 0.3em 0; }
#view3d .view3d-bar { display: inline-block; width: 240px; height: 12px; border: 1px solid #aaa; }
"""


def _title(run: RunData) -> str:
    c = run.result.get("cobb_deg", {})
    cobb = f": Cobb {c['loaded']:.1f} deg in the brace" if isinstance(c.get("loaded"), (int, float)) else ""
    return html.escape(run.label + cobb)


def view_html(models: list[dict]) -> str:
    """The 3D section of the page for :func:`write_models`' records ('' when no run has a
    model)."""
    shown = [m for m in models if m["glb"] is not None]
    if not shown:
        return ""
    panels, blocks = [], []
    for m in shown:
        data = base64.b64encode(Path(m["glb"]).read_bytes()).decode("ascii")
        label = html.escape(m["label"], quote=True)
        panels.append(f'<div class="view3d-panel" data-state="loading"><h3>{_title(m["run"])}</h3><canvas '
                      f'aria-label="3D view of {label}"></canvas></div>')
        blocks.append(f'<script type="model/gltf-binary" class="exutorso-model" data-label="{label}" '
                      f'data-parts="{",".join(m["parts"])}">{data}</script>')
    boxes = "".join(f'<label><input type="checkbox" data-part="{p}" checked> {p}</label>' for p in PARTS)
    missing = [m["label"] for m in models if m["glb"] is None]
    note = (f'<p class="note">No 3D model of {html.escape(", ".join(missing))}: the run folder has no geometry.npz '
            "(a run that did not reach equilibrium writes none).</p>" if missing else "")
    viewer = (HERE / "viewer.js").read_text(encoding="utf-8")
    if "<script" in viewer or "</script" in viewer:  # would end or confuse the inline script element
        raise RuntimeError(f"{HERE / 'viewer.js'}: must not contain a script tag")
    return "\n".join([
        '<section id="view3d" data-state="loading">',
        '<p class="note">In the brace, seen from the back (the subject\'s left on the left). Drag to turn, scroll to '
        "zoom, right-drag to move; the views turn together. The models are glTF files (metres) beside the "
        "figures.</p>",
        f'<div class="view3d-controls">{boxes}<label>skin opacity <input type="range" name="skin-opacity" min="0" '
        'max="1" step="0.05" value="0.6"></label> view from the ' + " ".join(
            f'<button type="button" data-side="{s}">{s}</button>' for s in ("back", "left", "right", "front"))
        + "</div>",
        _colour_bar(shown[0]["vmax_kPa"]),
        '<div class="view3d-row">' + "".join(panels) + "</div>", note, *blocks, import_map(),
        f'<script type="module">\n{viewer}\n</script>', "</section>"])
