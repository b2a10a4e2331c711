"""What a brace design puts out (exutorso/design/run.py, exutorso/report/design.py,
exutorso/report/view3d.py): the designed shell as STL and PLY files that read back as a
user brace to the same result, the design report with its figures (also through
``exutorso report DIR``), and the interactive 3D view in headless Chromium.

One coarse contact-brace design (5000 tets, one optimiser iteration, no sensitivities:
about 40 s with its report) and one coarse pad design (2500 tets, no report) are made once
for the module."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.cli import main
from exutorso.report.design import DESIGN_FIGURES, read_design, shell_gap
from exutorso.report.figures import layout_problems
from exutorso.report.rundata import read_run

from chromium_page import Page
from test_report import _png, _share_cmap, assert_self_contained, chromium  # noqa: F401 (a fixture)

CASES = Path(__file__).resolve().parents[2] / "cases"
COARSE = ["tissue.n_tets=5000", "sensitivity.enabled=false"]


@pytest.fixture(scope="module")
def design_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("design") / "design"
    et.run_design(et.load_case(CASES / "scoliosis.toml", overrides=COARSE), out_dir=out, max_iterations=1)
    return out


@pytest.fixture(scope="module")
def pad_design_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pads") / "design"
    et.run_design(et.load_case(CASES / "scoliosis_pads.toml", overrides=[
        "tissue.n_tets=2500", "sensitivity.enabled=false", "output.report=false"]), out_dir=out, max_iterations=1)
    return out


# ---------------------------------------------------------------- the brace as a surface mesh
def test_the_designed_shell_is_written_as_stl_and_ply_in_millimetres(design_dir):
    """brace.<run>.stl / .ply: the run folder's brace_rest.ply (the shell as designed, in
    metres) in millimetres; the PLY declares its units, and design.json says what they are."""
    import trimesh

    from exutorso.mechanics.brace import declared_units

    d = json.loads((design_dir / "design.json").read_text())
    assert d["brace_mesh"]["units"] == "mm"
    assert d["brace_mesh"]["files"] == {"start": ["brace.start.stl", "brace.start.ply"],
                                        "optimised": ["brace.optimised.stl", "brace.optimised.ply"]}
    for name in ("start", "optimised"):
        rest = trimesh.load(design_dir / name / "brace_rest.ply", force="mesh", process=False)
        for fmt in ("stl", "ply"):
            f = design_dir / f"brace.{name}.{fmt}"
            mesh = trimesh.load(f, force="mesh", process=False)
            assert len(mesh.faces) == len(rest.faces) > 1000
            V = np.asarray(mesh.vertices)
            # the triangles' corners (an STL stores each triangle's own), to float32 rounding
            ref_mm = 1e3 * np.asarray(rest.vertices)[np.asarray(rest.faces)]
            assert np.abs(V[np.asarray(mesh.faces)] - ref_mm).max() < 1e-6 * np.abs(ref_mm).max()
            assert 50.0 < np.ptp(V[:, 1]) < 600.0  # mm: a trunk's height, not metres
        assert declared_units(design_dir / f"brace.{name}.ply") == "mm"
        assert declared_units(design_dir / f"brace.{name}.stl") is None


def test_the_designed_brace_reloads_as_a_user_brace_to_the_same_result(design_dir):
    """The optimised case with its brace read from brace.optimised.stl (load.options.mesh, in
    millimetres by mesh_units = 'auto') solves to the result of the generated brace. The file
    is re-sampled on the brace's radial grid: its vertices are that grid's samples, so the
    samples come back to float32 rounding (1e-7 relative); only the rays at the edges of the
    posterior opening miss the shell and are filled by its edge flare, away from the skin.
    Measured: Cobb within 1e-4 deg, total normal force within 0.02 %; the tolerances below
    are 100 and 10 times that. The PLY file gives the same samples."""
    from exutorso.mechanics import brace as B

    generated = json.loads((design_dir / "optimised" / "result.json").read_text())
    assert generated["solver"]["converged"]
    mesh = design_dir / "brace.optimised.stl"
    case = et.load_case(design_dir / "case.optimised.toml", overrides=COARSE + [
        "output.report=false", f"load.options.mesh='{mesh}'"])
    r = et.run(case)
    assert r.summary["load"]["contact"]["converged"]
    assert r.summary["cobb_deg"]["loaded"] == pytest.approx(generated["cobb_deg"]["loaded"], abs=0.01)
    c0, c1 = generated["load"]["contact"], r.summary["load"]["contact"]
    assert c1["total_normal_N"] == pytest.approx(c0["total_normal_N"], rel=2e-3)
    assert c1["patch_pressure_kPa"] == pytest.approx(c0["patch_pressure_kPa"], rel=5e-3)
    assert r.summary["spine"]["apical_axial_rotation_deg"]["loaded"] == pytest.approx(
        generated["spine"]["apical_axial_rotation_deg"]["loaded"], abs=0.01)
    # the shell read back is the generated one on each half, pads included, inside the trims
    # (the first ray at the opening's edge aside: 0.5 mm at one angle of each row)
    gen, back = r1_shape(design_dir), r.model.contact.shape
    g = gen.halves[0].grid
    YY, PP = np.meshgrid(g.Y, g.phi, indexing="ij")
    inside = (YY >= gen.y_range[0]) & (YY <= gen.y_range[1])
    for h, (a, b) in enumerate(zip(gen.halves, back.halves)):
        own = inside & (B._arc_beyond(PP, *gen.half_ranges[h]) == 0)
        err = np.abs(a.radius(YY, PP, 1.0)[0] - b.radius(YY, PP, 1.0)[0])[own]
        assert np.percentile(err, 95) < 1e-6 and err.max() < 1e-3, (h, np.percentile(err, [50, 95, 100]))
    # the PLY (declaring its units) gives the same shell as the STL
    ply = et.build(et.load_case(design_dir / "case.optimised.toml", overrides=COARSE + [
        "output.report=false", f"load.options.mesh='{design_dir / 'brace.optimised.ply'}'"])).contact.shape
    for a, b in zip(ply.halves, back.halves):
        assert np.abs(a.base - b.base).max() < 1e-9 and np.abs(a.pads - b.pads).max() < 1e-9


def r1_shape(design_dir: Path):
    """The optimised design's shell as generated (its case built, not solved)."""
    return et.build(et.load_case(design_dir / "case.optimised.toml",
                                 overrides=COARSE + ["output.report=false"])).contact.shape


# ---------------------------------------------------------------- the design report
def test_a_design_writes_its_report_with_the_design_figures_and_the_3d_view(design_dir):
    page = (design_dir / "report.html").read_text()
    assert_self_contained(page)
    d = json.loads((design_dir / "design.json").read_text())
    for key in DESIGN_FIGURES:
        assert f'id="fig-{key}"' in page and (design_dir / "figures" / f"{key}.png").is_file(), key
    for v in d["variables"]:
        assert f"<th>{v['name']}</th>" in page
    for c in d["optimised"]["constraints"]:
        assert f"<th>{c}</th>" in page
    assert "brace.optimised.stl" in page and 'id="view3d"' in page
    assert len(re.findall(r'<script type="model/gltf-binary" class="exutorso-model"', page)) == 2
    assert sorted(p.name for p in (design_dir / "figures").glob("*.glb")) == ["model_0_start.glb",
                                                                           "model_1_optimised.glb"]
    for run in ("start", "optimised"):
        c = json.loads((design_dir / run / "result.json").read_text())["cobb_deg"]
        assert f"Cobb angle {c['rest']:.1f} deg at rest, {c['loaded']:.1f} deg in the brace" in page


def test_exutorso_report_on_a_design_folder_rebuilds_it_without_solving(pad_design_dir, tmp_path, monkeypatch,
                                                                         capsys):
    import exutorso.pipeline

    def no(*a, **k):
        raise AssertionError("exutorso report must not build or solve")

    monkeypatch.setattr(exutorso.pipeline, "build", no)
    monkeypatch.setattr(exutorso.pipeline, "solve", no)
    d = tmp_path / "design"
    shutil.copytree(pad_design_dir, d)
    assert not (d / "report.html").exists()
    assert main(["report", str(d), "-q"]) == 0
    page = (d / "report.html").read_text()
    assert "exutorso design: " in page and "The design" in page
    for key in DESIGN_FIGURES:
        assert (d / "figures" / f"{key}.png").is_file(), key
    assert "no brace mesh" in page  # a pad brace is pads, not a shell
    assert not list(d.glob("brace.*"))
    # a design folder is reported alone
    assert main(["report", str(d), str(d / "start")]) == 2
    assert "is a design folder" in capsys.readouterr().err
    (d / "history.json").write_text("[{not json")
    assert main(["report", str(d)]) == 2
    assert "history.json: not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize("which", ["contact", "pads"])
def test_design_figures_have_no_overlapping_clipped_or_covering_text(which, design_dir, pad_design_dir):
    d = read_design(design_dir if which == "contact" else pad_design_dir)
    for key, (_, fn) in DESIGN_FIGURES.items():
        fig = fn(d)
        assert fig is not None, key
        assert layout_problems(fig) == [], key


def test_the_shell_map_shows_the_main_pad_pushing_in(design_dir):
    """The design figure colours the shell by its signed gap to the rest skin: the deepest
    point is the main pad, about its depth minus the liner gap inside the skin (the skin is
    the coarse tissue mesh's, so within a few mm), and elsewhere the shell stands off the
    skin by the liner gap."""
    from exutorso.geometry.skinmap import skin_coordinates

    run = read_run(design_dir / "optimised")
    V, F, gap = shell_gap(run)
    res = run.result
    pad = next(p for p in res["load"]["pads"] if p["pad"] == "main")
    o = res["resolved_case"]["load"]["options"]
    depth_mm = 1e3 * (pad["depth_m"] - o["liner_gap_m"])
    assert -depth_mm - 4.0 < gap.min() < -depth_mm + 4.0, (gap.min(), depth_mm)
    geo = run.geometry
    names = [str(n) for n in geo["bone_names"]]
    skin = geo["nodes_rest"][np.unique(geo["skin_faces"])]
    level, angle = skin_coordinates(V[[np.argmin(gap)]], names, geo["com_rest"], skin_points=skin)
    assert abs(level[0] - pad["level"]) < 1.0
    assert abs(np.angle(np.exp(1j * (angle[0] - np.radians(pad["angle_deg"]))))) < np.radians(15)
    # elsewhere the shell stands off the skin by the liner gap (3 mm; measured median 3.3 mm:
    # the coarse mesh's flat facets lie a little inside the smooth skin the brace is built on)
    assert abs(np.median(gap) - 1e3 * o["liner_gap_m"]) < 1.0


def test_the_history_figure_marks_a_failed_solve(design_dir):
    d = read_design(design_dir)
    bad = dict(d.history[-1], evaluation=len(d.history), status="rejected (solve failed)", objective=None,
               **{k: None for k in d.history[-1] if k.startswith("c_")})
    d.history = d.history + [bad]
    fig = DESIGN_FIGURES["design_history"][1](d)
    crosses = [ln for ax in fig.axes for ln in ax.lines if ln.get_marker() == "x"]
    assert len(crosses) == 2 and all(list(ln.get_xdata()) == [len(d.history) - 1] for ln in crosses)
    assert layout_problems(fig) == []


# ---------------------------------------------------------------- the 3D view
def _canvas_boxes(page) -> list[list[float]]:
    return page.evaluate("Array.from(document.querySelectorAll('#view3d canvas')).map(c => { const r = "
                         "c.getBoundingClientRect(); return [r.left + window.scrollX, r.top + window.scrollY, "
                         "r.width, r.height]; })")


def test_the_3d_view_draws_both_designs_in_headless_chromium(design_dir, chromium, tmp_path):
    with Page(chromium, width=1400, height=1000) as page:
        page.open(design_dir / "report.html")
        page.wait_for("window.exutorsoView3d && window.exutorsoView3d.done")
        view = page.evaluate("window.exutorsoView3d")
        states = page.evaluate("Array.from(document.querySelectorAll('.view3d-panel')).map(p => p.dataset.state)")
        page.evaluate("document.getElementById('view3d').scrollIntoView()")
        boxes = _canvas_boxes(page)
        shot = page.screenshot(tmp_path / "design.png")
        # the views turn together: orbit one (its controls' change event), the other follows
        page.evaluate("(() => { const c = document.querySelectorAll('#view3d canvas')[0]; const o = {bubbles: true, "
                      "pointerId: 1, button: 0, pointerType: 'mouse', isPrimary: true}; "
                      "c.dispatchEvent(new PointerEvent('pointerdown', {...o, clientX: 200, clientY: 300})); "
                      "c.ownerDocument.dispatchEvent(new PointerEvent('pointermove', {...o, clientX: 320, clientY: 300}));"
                      " c.ownerDocument.dispatchEvent(new PointerEvent('pointerup', {...o, clientX: 320, clientY: 300}));"
                      " })()")
        turned = tmp_path / "turned.png"
        page.screenshot(turned)
        errors, requests = list(page.errors), list(page.requests)
    assert errors == [] and view == {"ready": 2, "failed": 0, "errors": [], "done": True}, (errors, view)
    assert states == ["ready", "ready"]
    url = (design_dir / "report.html").resolve().as_uri()
    assert all(u == url or u.startswith("data:") for u in requests), set(requests) - {url}
    img = _png(shot)
    crops = []
    for x, y, w, h in boxes:
        assert w > 400 and h > 400
        crop = img[int(y):int(y + h), int(x):int(x + w)]
        crops.append(crop)
        drawn = np.mean(np.any(crop < 0.97, axis=2))  # not the white background
        assert 0.1 < drawn < 0.9, drawn  # the torso, not an empty or a blank-filled canvas
        blue = np.mean((crop[:, :, 2] > crop[:, :, 0] + 0.15) & (crop[:, :, 2] > 0.5))
        assert blue > 0.02  # the brace shell
    after = _png(turned)
    for (x, y, w, h), before in zip(boxes, crops):
        moved = after[int(y):int(y + h), int(x):int(x + w)]
        assert np.mean(np.abs(moved - before) > 0.1) > 0.02  # both views turned


def _with_model(page_text: str, index: int, data: bytes | None = None, parts: str | None = None) -> str:
    """The page with its index-th model replaced by ``data`` or its parts list by ``parts``."""
    blocks = list(re.finditer(r'(<script type="model/gltf-binary" class="exutorso-model" data-label="[^"]*" '
                              r'data-parts=")([^"]*)(">)([^<]*)(</script>)', page_text))
    m = blocks[index]
    new = m.group(1) + (parts if parts is not None else m.group(2)) + m.group(3) + (
        base64.b64encode(data).decode() if data is not None else m.group(4)) + m.group(5)
    return page_text[:m.start()] + new + page_text[m.end():]


def test_a_broken_or_incomplete_model_is_caught(design_dir, chromium, tmp_path):
    """The check can fail: a model that is not glTF, or that lacks a part the page names,
    is reported in its panel and on the console, and the other view still draws."""
    page_text = (design_dir / "report.html").read_text()
    glb = (design_dir / "figures" / "model_1_optimised.glb").read_bytes()
    cases = {"corrupt": (_with_model(page_text, 0, data=b"glTF" + glb[4:64]), "cannot be read"),
             "incomplete": (_with_model(page_text, 0, parts="skin,bones,brace,pads"), "lacks its pads")}
    for name, (text, words) in cases.items():
        f = tmp_path / f"{name.replace(' ', '_')}.html"
        f.write_text(text)
        with Page(chromium) as page:
            page.open(f)
            page.wait_for("window.exutorsoView3d && window.exutorsoView3d.done")
            view = page.evaluate("window.exutorsoView3d")
            states = page.evaluate("Array.from(document.querySelectorAll('.view3d-panel')).map(p => p.dataset.state)")
            shown = page.evaluate("document.querySelector('.view3d-error') ? "
                                  "document.querySelector('.view3d-error').textContent : ''")
            errors = list(page.errors)
        assert view["failed"] == 1 and view["ready"] == 1 and states == ["error", "ready"], (name, view, states)
        assert words in shown and any(words in e for e in errors), (name, shown, errors)


def test_the_report_says_when_the_optimised_design_did_not_re_run(design_dir, tmp_path):
    """An optimised case that reaches no equilibrium when re-run from rest (its folder has a
    failed result.json and no geometry) is reported as such, with the start design's
    figures and 3D view; the report does not fail on the missing loaded Cobb angle."""
    d = tmp_path / "design"
    shutil.copytree(design_dir, d, ignore=shutil.ignore_patterns("report.html", "figures"))
    res = json.loads((d / "optimised" / "result.json").read_text())
    res["solver"].update(converged=False, status="failed", diagnosis="no equilibrium at load factor 0.88")
    res["cobb_deg"].pop("loaded"), res["cobb_deg"].pop("loaded_end_vertebrae")
    (d / "optimised" / "result.json").write_text(json.dumps(res))
    for f in ("geometry.npz", "features.npz", "skin_forces.npz", "contact_pairs.npz"):
        (d / "optimised" / f).unlink()
    assert main(["report", str(d), "-q"]) == 0
    page = (d / "report.html").read_text()
    assert "did not reach equilibrium" in page and "no equilibrium at load factor 0.88" in page
    assert "no equilibrium in the brace" in page
    assert len(re.findall(r'<script type="model/gltf-binary" class="exutorso-model"', page)) == 1
    assert "No 3D model of optimised design" in page
    for key in DESIGN_FIGURES:
        assert (d / "figures" / f"{key}.png").is_file(), key
