"""The run report: figures, report.html (also in a real headless Chromium), the
``exutorso report`` command, the ParaView export, progress feedback.

One coarse scoliosis run (3000 tets, validation of three parameters, VTK on) and one
skeleton-only run are computed once per session; the brace-contact path is tested on a
copy of the scoliosis folder with a synthetic brace shell and contact block."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.cli import main
from exutorso.report import progress
from exutorso.report.figures import FIGURES
from exutorso.report.rundata import VERTEBRAE, read_run

from chromium_page import Page, find_chromium

CASES = Path(__file__).resolve().parents[2] / "cases"
VALIDATED = ["kv_beta", "mu", "kv_gamma", "kv_alpha", "lambda", "kv_x"]


@pytest.fixture(scope="session")
def scoliosis_run(tmp_path_factory) -> Path:
    """Coarse scoliosis run with the sensitivities of the six usually top-ranked parameters,
    their Fig. 4 validation and the ParaView export."""
    out = tmp_path_factory.mktemp("scoliosis")
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=[
        "tissue.n_tets=3000", "sensitivity.validate=true", f"sensitivity.params={json.dumps(VALIDATED)}",
        "output.vtk=true"])
    et.run(case, out_dir=out)
    return out


@pytest.fixture(scope="session")
def bone_pads_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bone_pads")
    et.run(et.load_case(CASES / "bone_pads.toml"), out_dir=out)
    return out


def _png(path: Path) -> np.ndarray:
    from matplotlib.image import imread

    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4), path
    return img[:, :, :3]


def _share_near(img: np.ndarray, rgb, tol: float = 0.08) -> float:
    """Share of pixels within ``tol`` (per channel) of the colour ``rgb`` (0..1)."""
    return float(np.mean(np.all(np.abs(img - np.asarray(rgb)) < tol, axis=2)))


def _share_cmap(img: np.ndarray, cmap: str, lo: float, hi: float, tol: float = 0.04) -> float:
    """Share of pixels close to the colour map ``cmap`` between ``lo`` and ``hi``."""
    from matplotlib import colormaps

    from scipy.spatial import cKDTree

    cols = colormaps[cmap](np.linspace(lo, hi, 64))[:, :3]
    d, _ = cKDTree(cols).query(img.reshape(-1, 3), p=np.inf, distance_upper_bound=tol)
    return float(np.mean(np.isfinite(d)))


# ---------------------------------------------------------------- figures
def test_every_figure_is_written_as_png_and_svg(scoliosis_run):
    figs = scoliosis_run / "figures"
    for key in FIGURES:
        for fmt in ("png", "svg"):
            f = figs / f"{key}.{fmt}"
            assert f.is_file(), f
            assert 10_000 < f.stat().st_size < 3_000_000, (f, f.stat().st_size)
        img = _png(figs / f"{key}.png")
        assert img.shape[0] > 300 and img.shape[1] > 400
        assert (figs / f"{key}.svg").read_text().lstrip().startswith("<?xml")


def test_spine_figure_shows_a_coloured_spine_and_the_cobb_lines(scoliosis_run):
    img = _png(scoliosis_run / "figures" / "spine.png")
    right = img[:, img.shape[1] // 2:]  # the loaded panel and its colour bar
    left = img[:, : img.shape[1] // 2]
    # vertebrae in the brace coloured by displacement (viridis), beyond the colour bar alone
    assert _share_cmap(right, "viridis", 0.0, 1.0) > 0.02
    # the rest panel has bone-grey vertebrae and no viridis spine
    assert _share_cmap(left, "viridis", 0.1, 0.9) < 0.2 * _share_cmap(right, "viridis", 0.1, 0.9)
    assert _share_near(left, (0.86, 0.84, 0.78), 0.12) > 0.01
    # the Cobb end plates and label in crimson on both panels
    for half in (left, right):
        assert _share_near(half, (0.863, 0.078, 0.235), 0.12) > 1e-4


def test_pressure_figure_shows_the_pads(scoliosis_run, bone_pads_run):
    img = _png(scoliosis_run / "figures" / "pressure.png")
    # the dark end of the pressure colour map: the pad centres
    assert _share_cmap(img[:, : img.shape[1] // 2], "magma_r", 0.45, 0.85) > 0.002
    # pad totals as orange bars
    assert _share_near(img, (1.0, 0.498, 0.055), 0.05) > 0.02
    # skeleton-only: no skin pressure, force arrows in red on the bones
    img = _png(bone_pads_run / "figures" / "pressure.png")
    assert _share_cmap(img, "magma_r", 0.45, 0.85) < 1e-4
    assert _share_near(img, (0.839, 0.153, 0.157), 0.08) > 1e-4


def test_tolerance_chart_has_bars_and_the_linear_regime_line(scoliosis_run):
    img = _png(scoliosis_run / "figures" / "tolerances.png")
    assert _share_near(img, (0.122, 0.467, 0.706), 0.05) > 0.01  # 5 mm max bars
    assert _share_near(img, (0.173, 0.627, 0.173), 0.05) > 0.01  # 5 mm RMSE bars
    assert _share_near(img, (0.863, 0.078, 0.235), 0.1) > 1e-4   # 100 % line


def test_fig4_uses_the_per_vertebra_validation_errors(scoliosis_run):
    rows = list(csv.DictReader((scoliosis_run / "validation.csv").read_text().splitlines()))
    assert list(rows[0])[:3] == ["param", "step", "max_rel_error"]
    assert [c[len("rel_error_"):] for c in list(rows[0])[3:]] == VERTEBRAE
    assert {r["param"] for r in rows} == set(VALIDATED)
    for r in rows:
        per = [float(r[f"rel_error_{v}"]) for v in VERTEBRAE]
        assert np.isclose(max(per), float(r["max_rel_error"]), rtol=1e-5)
        assert min(per) >= 0.0
    ten = [float(r["max_rel_error"]) for r in rows if float(r["step"]) == 0.1]
    one = [float(r["max_rel_error"]) for r in rows if float(r["step"]) == 0.01]
    assert max(ten) < 0.1 and max(one) < max(ten)  # the paper: under 10 % for 10 % changes
    img = _png(scoliosis_run / "figures" / "validation.png")
    assert _share_cmap(img, "magma", 0.0, 1.0) > 0.05


def test_load_steps_and_their_residual_history_are_in_result_json(scoliosis_run):
    res = json.loads((scoliosis_run / "result.json").read_text())
    steps = res["solver"]["load_steps"]
    assert len(steps) >= res["resolved_case"]["solve"]["load_steps"]
    assert steps[-1]["load_factor"] == 1.0 and steps[-1]["converged"]
    assert sum(s["iterations"] for s in steps) == res["solver"]["newton_iterations"]
    for s in steps:
        assert len(s["residual_history"]) == s["iterations"] + 1
        assert s["residual_history"][-1] == pytest.approx(s["residual"])
    assert steps[-1]["residual_history"][0] > 1e3 * steps[-1]["residual_history"][-1]


# ---------------------------------------------------------------- html
def assert_self_contained(page: str) -> None:
    """A report page loads nothing from outside itself: every src and href is a data: URL
    or an anchor in the page, there is no stylesheet link or import, and its scripts are
    inline: the 3D view's import map (modules as data: URLs), its inline module, and the
    models as data blocks (glTF, base64)."""
    import re

    assert "http://" not in page and "https://" not in page
    assert "<link" not in page and "@import" not in page
    for attr, value in re.findall(r'\b(src|href)="([^"]*)"', page):
        assert value.startswith("data:") or (attr == "href" and value.startswith("#")), (attr, value[:80])
    scripts = re.findall(r"<script([^>]*)>", page)
    for head in scripts:
        kind = re.search(r'type="([^"]+)"', head)
        assert kind and kind.group(1) in ("importmap", "module", "model/gltf-binary"), head
        assert "src=" not in head, head
    maps = re.findall(r'<script type="importmap">(.*?)</script>', page, flags=re.S)
    assert len(maps) <= 1
    for m in maps:
        urls = json.loads(m)["imports"].values()
        assert urls and all(u.startswith("data:text/javascript;base64,") for u in urls)


def test_report_html_is_self_contained(scoliosis_run):
    page = (scoliosis_run / "report.html").read_text()
    res = json.loads((scoliosis_run / "result.json").read_text())
    assert_self_contained(page)
    srcs = page.split('src="')[1:]
    assert len(srcs) == len(FIGURES) and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert page.count('class="exutorso-model"') == 1  # the run's 3D model
    c = res["cobb_deg"]
    assert f"Cobb angle {c['rest']:.1f} deg at rest, {c['loaded']:.1f} deg in the brace" in page
    for section in ("Mesh quality", "Solver convergence", "Brace pad totals", "Ranking", "Tolerances for a 5 mm",
                    "Finite-difference check", "Validation (Fig. 4)", "Timings", "Provenance", "[sensitivity]"):
        assert section in page, section
    assert res["plugins"]["engine"]["version"] in page


@pytest.fixture(scope="session")
def chromium():
    binary = find_chromium()
    if binary is None:
        if progress.in_ci():
            pytest.fail("Chromium is not installed (scripts/setup.sh installs the Debian package 'chromium')")
        pytest.skip("no Chromium on PATH (bash scripts/setup.sh installs it)")
    return binary


def test_report_in_headless_chromium(scoliosis_run, chromium, tmp_path):
    res = json.loads((scoliosis_run / "result.json").read_text())
    with Page(chromium) as page:
        page.open(scoliosis_run / "report.html")
        images = page.evaluate("Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth])")
        text = page.evaluate("document.body.innerText")
        cobb_visible = page.evaluate("(() => { const r = document.getElementById('cobb').getBoundingClientRect();"
                                     " return r.width > 0 && r.height > 0 && r.top < window.innerHeight; })()")
        box = page.evaluate("(() => { const r = document.querySelector('#fig-spine img').getBoundingClientRect();"
                            " return [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height]; })()")
        page.wait_for("window.exutorsoView3d && window.exutorsoView3d.done")
        view = page.evaluate("window.exutorsoView3d")
        shot = page.screenshot(tmp_path / "report.png")
        errors, requests = list(page.errors), list(page.requests)
    assert errors == []
    assert view["ready"] == 1 and view["failed"] == 0, view
    # nothing is fetched but the page itself and its own data: URLs (figures, modules, models)
    page_url = (scoliosis_run / "report.html").resolve().as_uri()
    assert requests and all(u == page_url or u.startswith("data:") for u in requests), set(requests) - {page_url}
    assert len(images) == len(FIGURES)
    assert all(ok and width > 300 for _, ok, width in images), images
    c = res["cobb_deg"]
    assert f"Cobb angle {c['rest']:.1f} deg at rest, {c['loaded']:.1f} deg in the brace" in text
    assert f"{c['rest']:.2f} deg ({'-'.join(c['rest_end_vertebrae'])})" in text
    assert cobb_visible
    img = _png(shot)
    assert img.shape[0] > 3000  # the full page, every figure below the summary
    x, y, w, h = (int(round(v)) for v in box)
    assert w > 300 and h > 300
    spine = img[y:y + h, x:x + w]
    assert _share_cmap(spine, "viridis", 0.0, 1.0) > 0.01  # the coloured spine is on screen (~2 %)
    assert _share_cmap(img[:y], "viridis", 0.0, 1.0) < 1e-3  # above it: the summary, no figure
    keep = os.environ.get("EXUTORSO_KEEP_SCREENSHOT")
    if keep:
        shutil.copy(shot, keep)


def test_chromium_check_catches_a_broken_image(chromium, tmp_path):
    """The browser check itself can fail: a missing image and a console error are seen."""
    (tmp_path / "bad.html").write_text('<!DOCTYPE html><html><body><p>Cobb</p><img alt="x" src="missing.png">'
                                       '<script>console.error("boom")</script></body></html>')
    with Page(chromium) as page:
        page.open(tmp_path / "bad.html")
        images = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth])")
        errors = list(page.errors)
    assert images == [[True, 0]]
    assert any("boom" in e for e in errors) and any("load failed" in e or "missing" in e for e in errors)


# ---------------------------------------------------------------- exutorso report
def test_report_command_rebuilds_without_solving(scoliosis_run, tmp_path, monkeypatch, capsys):
    import exutorso.pipeline

    def no(*a, **k):
        raise AssertionError("exutorso report must not build or solve")

    monkeypatch.setattr(exutorso.pipeline, "build", no)
    monkeypatch.setattr(exutorso.pipeline, "solve", no)
    d = tmp_path / "run"
    shutil.copytree(scoliosis_run, d)
    (d / "report.html").unlink()
    shutil.rmtree(d / "figures")
    assert main(["report", str(d), "--verbose"]) == 0
    assert (d / "report.html").is_file() and (d / "figures" / "spine.png").is_file()
    assert f"report    {d / 'report.html'}" in capsys.readouterr().out


def test_report_compares_runs_side_by_side(scoliosis_run, bone_pads_run, tmp_path):
    out = tmp_path / "cmp.html"
    assert main(["report", str(scoliosis_run), str(bone_pads_run), "--out", str(out), "-q"]) == 0
    page = out.read_text()
    for d in (scoliosis_run, bone_pads_run):
        c = json.loads((d / "result.json").read_text())["cobb_deg"]
        assert f"Cobb angle {c['rest']:.1f} deg at rest" in page
    single = _png(scoliosis_run / "figures" / "spine.png")
    both = _png(tmp_path / "cmp_figures" / "spine.png")
    assert both.shape[1] > 1.8 * single.shape[1]  # two runs, two panels each


def test_report_of_a_folder_without_results_is_a_clear_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert f"{tmp_path} holds no result.json" in capsys.readouterr().err
    (tmp_path / "result.json").write_text("{not json")
    assert main(["report", str(tmp_path)]) == 2
    assert "result.json: not valid JSON" in capsys.readouterr().err


# ---------------------------------------------------------------- ParaView
def test_vtk_files_round_trip_through_meshio(scoliosis_run):
    import meshio

    vtk = scoliosis_run / "vtk"
    geo = read_run(scoliosis_run).geometry
    pvd = (vtk / "run.pvd").read_text()
    for part in ("tissue", "skin", "bones"):
        for stage in ("rest", "loaded"):
            assert f'file="{part}_{stage}.vtu"' in pvd
    rest, loaded = meshio.read(vtk / "tissue_rest.vtu"), meshio.read(vtk / "tissue_loaded.vtu")
    assert np.array_equal(loaded.cells_dict["tetra"], geo["tets"])
    assert np.allclose(loaded.point_data["displacement"], geo["nodes_loaded"] - geo["nodes_rest"])
    assert np.allclose(rest.point_data["displacement"], 0.0)
    for name, ncomp in (("principal_stretch", 3), ("cauchy_stress", 9), ("von_mises_stress", 1)):
        v = np.asarray(loaded.cell_data[name][0])
        assert v.shape[0] == len(geo["tets"]) and (v.shape[1] if v.ndim > 1 else 1) == ncomp
    assert np.allclose(rest.cell_data["principal_stretch"][0], 1.0)
    assert np.allclose(rest.cell_data["von_mises_stress"][0], 0.0, atol=1e-6)  # F = I: no stress
    lam = loaded.cell_data["principal_stretch"][0]
    res = json.loads((scoliosis_run / "result.json").read_text())
    assert lam.min() == pytest.approx(res["tissue"]["principal_stretch_min"], rel=1e-9)
    assert lam.max() == pytest.approx(res["tissue"]["principal_stretch_max"], rel=1e-9)
    assert loaded.cell_data["von_mises_stress"][0].max() > 100.0  # Pa: the brace strains the tissue
    bones = meshio.read(vtk / "bones_loaded.vtu")
    u = np.linalg.norm(bones.point_data["displacement"], axis=1)
    assert 1e-3 < u.max() < 0.05
    skin = meshio.read(vtk / "skin_loaded.vtu")
    f = skin.point_data["force"]
    assert np.allclose(f.sum(axis=0), res["load"]["resultant_N"], atol=1e-6)
    assert skin.point_data["pressure_kPa"].max() > 1.0


# ---------------------------------------------------------------- brace contact
def _synthetic_contact_run(src: Path, dst: Path) -> dict:
    import trimesh

    shutil.copytree(src, dst)
    for f in ("report.html",):
        (dst / f).unlink()
    shutil.rmtree(dst / "figures")
    shutil.rmtree(dst / "vtk", ignore_errors=True)
    geo = read_run(dst).geometry
    X = geo["nodes_rest"][np.unique(geo["skin_faces"])]
    lo, hi = X.min(axis=0), X.max(axis=0)
    shell = trimesh.creation.annulus(r_min=0.5 * (hi[0] - lo[0]) + 0.01, r_max=0.5 * (hi[0] - lo[0]) + 0.02,
                                     height=0.5 * (hi[1] - lo[1]), sections=48)
    shell.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    shell.apply_translation([0.5 * (lo[0] + hi[0]), lo[1] + 0.6 * (hi[1] - lo[1]), 0.5 * (lo[2] + hi[2])])
    shell.export(dst / "brace_rest.ply")
    moved = shell.copy()
    moved.apply_translation([0.002, 0.0, 0.0])
    moved.export(dst / "brace_loaded.ply")
    contact = {"total_normal_N": 231.5, "total_tangential_N": 41.25, "contact_area_m2": 0.0345,
               "peak_pressure_kPa": 18.75, "mean_pressure_kPa": 6.5, "n_active_nodes": 123, "slip_fraction": 0.25,
               "net_force_on_brace_N": [0.5, -1.0, 0.25], "strap_tension_N": 77.5, "friction_coefficient": 0.4,
               "converged": True}
    res = json.loads((dst / "result.json").read_text())
    res["load"]["contact"] = contact
    (dst / "result.json").write_text(json.dumps(res))
    return contact


def test_brace_shell_and_contact_totals(scoliosis_run, tmp_path, chromium):
    import meshio

    d = tmp_path / "contact"
    contact = _synthetic_contact_run(scoliosis_run, d)
    assert main(["report", str(d), "--vtk", "-q"]) == 0
    img = _png(d / "figures" / "pressure.png")
    right = img[:, img.shape[1] // 2:]
    # the brace shell (blue, translucent over the skin) instead of the pad bars
    blue = np.mean((right[:, :, 2] > right[:, :, 0] + 0.15) & (right[:, :, 2] > 0.5))
    assert blue > 0.02
    assert _share_near(right, (1.0, 0.498, 0.055), 0.05) < 1e-3
    page = (d / "report.html").read_text()
    assert "Brace contact totals" in page and "Brace pad totals" not in page
    for key in ("total_normal_N", "strap_tension_N", "slip_fraction", "friction_coefficient"):
        assert key in page
    assert "231.5" in page and "77.5" in page and "41.25" in page
    brace = meshio.read(d / "vtk" / "brace_loaded.vtu")
    assert len(brace.cells_dict["triangle"]) > 0
    assert 'file="brace_rest.vtu"' in (d / "vtk" / "run.pvd").read_text()
    with Page(chromium) as p:
        p.open(d / "report.html")
        assert p.evaluate("Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)")
        assert "Brace contact totals" in p.evaluate("document.body.innerText")
        assert p.errors == []


# ---------------------------------------------------------------- progress
def test_a_carried_contact_field_shows_its_totals_not_pad_bars(scoliosis_run, tmp_path):
    """A contact field carried to another subject is self-equilibrated: its one group's
    resultant is zero, so the report shows the carried and source totals, not a 0 N bar."""
    d = tmp_path / "carried"
    shutil.copytree(scoliosis_run, d)
    (d / "report.html").unlink()
    shutil.rmtree(d / "figures")
    res = json.loads((d / "result.json").read_text())
    res["load"] = {"source_case": "cases/scoliosis.toml", "source_subject": "synthetic-scoliosis",
                   "directions": "global", "pads": [{"pad": "brace", "resultant_N": [1e-10, 0.0, 0.0],
                                                      "force_N": 1e-10, "n_nodes": 191}],
                   "source_contact": {"total_normal_N": 250.05, "total_tangential_N": 56.96,
                                      "strap_tension_N": 65.24, "peak_pressure_kPa": 52.52},
                   "total_N": 249.62, "source_total_N": 258.98}
    (d / "result.json").write_text(json.dumps(res))
    assert main(["report", str(d), "-q"]) == 0
    img = _png(d / "figures" / "pressure.png")
    right = img[:, img.shape[1] // 2:]
    assert _share_near(right, (1.0, 0.498, 0.055), 0.05) < 1e-3  # no pad bar
    assert _share_near(right, (0.965, 0.90, 0.86), 0.04) > 0.05  # this subject's skin (translucent)
    page = (d / "report.html").read_text()
    assert "Carried contact field" in page and "Brace pad totals" not in page
    for v in ("250", "259", "65.2", "52.5", "synthetic-scoliosis", "cases/scoliosis.toml"):
        assert v in page


def test_progress_is_silent_off_a_terminal_and_in_ci(monkeypatch):
    class Tty:
        def isatty(self):
            return True

        def write(self, s):
            return len(s)

        def flush(self):
            pass

    monkeypatch.setattr("sys.stderr", Tty())
    monkeypatch.delenv("CI", raising=False)
    progress.set_level(progress.NORMAL)
    assert progress.enabled()
    monkeypatch.setenv("CI", "true")
    assert not progress.enabled()
    monkeypatch.setenv("CI", "0")
    assert progress.enabled()
    progress.set_level(progress.QUIET)
    try:
        assert not progress.enabled()
    finally:
        progress.set_level(progress.NORMAL)
    with pytest.raises(ValueError, match="progress level"):
        progress.set_level(5)


def test_progress_bars_draw_on_a_terminal(monkeypatch):
    import io

    class Tty(io.StringIO):
        def isatty(self):
            return True

    err = Tty()
    monkeypatch.setattr("sys.stderr", err)
    monkeypatch.delenv("CI", raising=False)
    bar = progress.LoadSteps()
    bar.update(0.5, 4, 1e-3)
    bar.update(1.0, 3, 1e-10)
    bar.close()
    with progress.stage("building the model"):
        pass
    assert list(progress.iterate(["a", "b"], "validation")) == ["a", "b"]
    out = err.getvalue()
    assert "100% of the load" in out and "newton 7" in out
    assert "building the model: done in" in out and "validation" in out


def test_cli_quiet_and_verbose(tmp_path, capsys):
    import meshio

    assert main(["run", str(CASES / "bone_pads.toml"), "--out", str(tmp_path / "q"), "--quiet", "--vtk",
                 "--set", "output.report=false"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert not (tmp_path / "q" / "report.html").exists() and (tmp_path / "q" / "result.json").is_file()
    # skeleton only: bones and the point loads on them, no tissue
    vtk = tmp_path / "q" / "vtk"
    assert sorted(p.name for p in vtk.glob("*.vtu")) == ["bone_loads_loaded.vtu", "bone_loads_rest.vtu",
                                                         "bones_loaded.vtu", "bones_rest.vtu"]
    loads = meshio.read(vtk / "bone_loads_loaded.vtu")
    res = json.loads((tmp_path / "q" / "result.json").read_text())
    assert np.allclose(loads.point_data["force"].sum(axis=0), res["load"]["resultant_N"], atol=1e-9)
    with pytest.raises(SystemExit):
        main(["run", str(CASES / "bone_pads.toml"), "--out", str(tmp_path / "x"), "--quiet", "--verbose"])


def test_report_shows_the_finite_difference_outcome(scoliosis_run):
    from exutorso.report.html import render_html

    run = read_run(scoliosis_run)
    assert "not run (sensitivity.check_fd = false)" in render_html([run], {})
    run.result["sensitivity"]["fd_check"] = {
        "rel_step": 1e-3, "time_s": 12.5, "passed": False,
        "params": {"mu": {"max_abs_error": 3e-6, "bound": 1e-6, "max_abs_S": 2e-3, "passed": False},
                   "kv_x": {"max_abs_error": 1e-9, "bound": 1e-8, "max_abs_S": 5e-4, "passed": True}}}
    page = render_html([run], {})
    assert '<span class="bad">FAILED</span>: 2 parameters' in page
    assert "<td>passed</td>" in page and "<td>FAILED</td>" in page


def test_solver_history_of_both_backends():
    from types import SimpleNamespace

    from exutorso.report.geometry import solver_history

    ref = SimpleNamespace(engine={"residuals": [[10.0, 1e-3, 1e-11], [5.0, 1e-12]]}, converged=True,
                          newton_iterations=3, residual_norm=1e-12)
    h = solver_history(ref)
    assert [s["load_factor"] for s in h] == [0.5, 1.0] and [s["iterations"] for s in h] == [2, 1]
    assert h[1]["residual_history"] == [5.0, 1e-12] and all(s["converged"] for s in h)
    assert solver_history(SimpleNamespace(engine={}, converged=True, newton_iterations=0, residual_norm=0.0)) == []


# ---------------------------------------------------------------- quadratic tissue
@pytest.fixture(scope="session")
def tet10_run(tmp_path_factory) -> Path:
    """A coarse pad-brace run with 10-node tets (6-node skin faces), report and ParaView export."""
    out = tmp_path_factory.mktemp("tet10")
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=[
        "tissue.n_tets=2000", "tissue.element=tet10", "sensitivity.enabled=false", "output.vtk=true"])
    et.run(case, out_dir=out)
    return out


def test_quadratic_skin_pressure_uses_the_solvers_lumped_areas(tet10_run):
    """The pressure figure splits 6-node skin faces into their 4 linear sub-triangles: the
    node areas it divides by are the solver's (1/12 of a face to a corner, 1/4 to a mid-edge
    node), and the figure is drawn."""
    from types import SimpleNamespace

    from exutorso.geometry.tetmesh import skin_nodes_and_normals
    from exutorso.report.figures import linear_faces, skin_pressure

    run = read_run(tet10_run)
    geo = run.geometry
    assert geo["skin_faces"].shape[1] == 6 and geo["tets"].shape[1] == 10
    X, F, p = skin_pressure(run)
    assert F.shape == (4 * len(geo["skin_faces"]), 3)
    tri = X[F]
    sub = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    ids, _, areas = skin_nodes_and_normals(SimpleNamespace(nodes=X, skin_faces=geo["skin_faces"]))
    lumped = np.bincount(F.ravel(), weights=np.repeat(sub / 3, 3), minlength=len(X))
    assert np.allclose(lumped[ids], areas, rtol=1e-12, atol=0.0)
    sf = run.skin_forces
    k = np.flatnonzero(np.linalg.norm(sf["forces"], axis=1) > 0)[0]
    node = int(np.argmin(np.linalg.norm(X - sf["points"][k], axis=1)))
    assert p[node] == pytest.approx(1e-3 * np.linalg.norm(sf["forces"][k]) / lumped[node], rel=1e-12)
    with pytest.raises(ValueError, match=r"\(f, 3\) or \(f, 6\)"):
        linear_faces(np.zeros((2, 4), dtype=int))
    assert (tet10_run / "figures" / "pressure.png").stat().st_size > 10_000


def test_quadratic_mesh_exports_tetra10_and_triangle6(tet10_run):
    import meshio

    geo = read_run(tet10_run).geometry
    res = json.loads((tet10_run / "result.json").read_text())
    tissue = meshio.read(tet10_run / "vtk" / "tissue_loaded.vtu")
    assert np.array_equal(tissue.cells_dict["tetra10"], geo["tets"])
    lam = np.asarray(tissue.cell_data["principal_stretch"][0])
    assert lam.shape == (len(geo["tets"]), 3)
    # element means of the Gauss-point stretches lie within the Gauss points' extremes
    assert res["tissue"]["principal_stretch_min"] - 1e-12 <= lam.min() < 1.0 < lam.max() \
        <= res["tissue"]["principal_stretch_max"] + 1e-12
    assert np.allclose(meshio.read(tet10_run / "vtk" / "tissue_rest.vtu").cell_data["principal_stretch"][0], 1.0)
    skin = meshio.read(tet10_run / "vtk" / "skin_loaded.vtu")
    assert skin.cells_dict["triangle6"].shape == geo["skin_faces"].shape
    # the facet pressure of a 6-node face (the area-weighted mean of its 4 sub-triangles) times
    # the face's rest area integrates to the nodal force magnitudes (pads: |f| / lumped area)
    from exutorso.report.figures import linear_faces

    X, sub = geo["nodes_rest"], linear_faces(geo["skin_faces"])
    a = 0.5 * np.linalg.norm(np.cross(X[sub[:, 1]] - X[sub[:, 0]], X[sub[:, 2]] - X[sub[:, 0]]), axis=1)
    cell = np.asarray(meshio.read(tet10_run / "vtk" / "skin_rest.vtu").cell_data["facet_pressure_kPa"][0])
    assert cell.shape == (len(geo["skin_faces"]),)
    sf = read_run(tet10_run).skin_forces
    assert 1e3 * (cell * a.reshape(-1, 4).sum(axis=1)).sum() == pytest.approx(
        np.linalg.norm(sf["forces"], axis=1).sum(), rel=1e-9)
    assert np.allclose(skin.point_data["force"].sum(axis=0), res["load"]["resultant_N"], atol=1e-6)


def test_report_into_an_existing_folder(scoliosis_run, bone_pads_run, tmp_path, capsys):
    """``exutorso report A B --out X`` with X an existing folder writes the comparison inside
    it (it ended in IsADirectoryError, exit 1); a single run's report there is report.html."""
    dest = tmp_path / "reports"
    dest.mkdir()
    assert main(["report", str(scoliosis_run), str(bone_pads_run), "--out", str(dest)]) == 0
    html = list(dest.glob("report_*_vs_*.html"))
    assert len(html) == 1 and html[0].stat().st_size > 1000
    one = tmp_path / "one"
    one.mkdir()
    assert main(["report", str(bone_pads_run), "--out", str(one)]) == 0
    assert (one / "report.html").is_file()
    capsys.readouterr()


def test_result_files_respect_the_umask(tmp_path):
    """Result files are written through a temporary file (mkstemp: mode 0600) and renamed:
    their mode is then that of an ordinary file under the process's umask."""
    from exutorso.results import write_json, write_npz, write_text

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "r.json", {"a": 1})
        write_text(tmp_path / "t.txt", "x")
        write_npz(tmp_path / "a.npz", x=np.zeros(2))
        os.umask(0o077)
        write_text(tmp_path / "private.txt", "x")
    finally:
        os.umask(old)
    for name in ("r.json", "t.txt", "a.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name
    assert (tmp_path / "private.txt").stat().st_mode & 0o777 == 0o600


# ---------------------------------------------------------------- skin pressure per facet
@pytest.fixture(scope="module")
def contact_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("contact")
    et.run(et.load_case(CASES / "scoliosis.toml", overrides=["tissue.n_tets=2500", "sensitivity.enabled=false",
                                                            "output.vtk=true"]), out_dir=out)
    return out


def test_skin_pressure_map_of_a_contact_run(contact_run):
    """The facet pressures the report draws and writes to ParaView are recomputed from the
    run's files (contact_pairs.npz, geometry.npz): their patch measure is result.json's, the
    facets integrate to the total normal force, and the map shows the pressure colours."""
    import meshio

    from exutorso.report.figures import facet_pressure

    res = json.loads((contact_run / "result.json").read_text())
    c = res["load"]["contact"]
    d = facet_pressure(read_run(contact_run))
    assert d["source"] == "contact pairs"
    assert d["patch_pressure_kPa"] == pytest.approx(c["patch_pressure_kPa"], rel=1e-12)
    X, F = d["nodes"], d["facets"]
    area = 0.5 * np.linalg.norm(np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]), axis=1)
    assert (d["pressure_kPa"] * area).sum() * 1e3 == pytest.approx(c["total_normal_N"], rel=1e-9)
    skin = meshio.read(contact_run / "vtk" / "skin_rest.vtu")
    cell = np.asarray(skin.cell_data["facet_pressure_kPa"][0])
    assert np.allclose(cell, d["pressure_kPa"], rtol=1e-12)
    img = _png(contact_run / "figures" / "skin_pressure.png")
    w = img.shape[1]
    # the loaded facets under the pads, in the map (left of the colour bar): orange to purple
    assert _share_cmap(img[:, : int(0.8 * w)], "magma_r", 0.2, 0.8) > 0.005
    page = (contact_run / "report.html").read_text()
    assert "skin_pressure" in page and "patch_pressure_kPa" in page


# ---------------------------------------------------------------- figure layout
@pytest.fixture(scope="module")
def layout_runs(scoliosis_run, contact_run, bone_pads_run, tmp_path_factory) -> dict[str, list]:
    """The runs every figure is drawn for: a pad run (sensitivities, Fig. 4), a contact run
    (the brace shell), a skeleton-only run, and two runs side by side under folder names as
    long as a study's or a design's (the panel titles carry the run's label)."""
    d = tmp_path_factory.mktemp("layout")
    (d / "scoliosis_pads_mirrored_convex_left").symlink_to(scoliosis_run, target_is_directory=True)
    (d / "scoliosis_contact_brace_optimised").symlink_to(contact_run, target_is_directory=True)
    return {"pads": [read_run(scoliosis_run)], "contact": [read_run(contact_run)],
            "skeleton": [read_run(bone_pads_run)],
            "side by side": [read_run(d / "scoliosis_pads_mirrored_convex_left"),
                             read_run(d / "scoliosis_contact_brace_optimised")]}


@pytest.mark.parametrize("key", list(FIGURES))
def test_no_figure_has_overlapping_clipped_or_covering_text(key, layout_runs):
    """Every report figure, for one run and for two side by side: no two text artists
    (titles, axis labels, tick labels of different axes, texts, legends, tables) overlap,
    none reaches outside the figure, and no table of totals covers the drawn data."""
    from exutorso.report.figures import layout_problems

    drawn, problems = 0, {}
    for name, runs in layout_runs.items():
        fig = FIGURES[key][1](runs)
        if fig is None:
            continue
        drawn += 1
        problems[name] = layout_problems(fig)
    assert drawn >= 2, key  # each figure is drawn for a single run and for the pair
    assert all(not p for p in problems.values()), "\n".join(f"{key} figure, {name} runs: {p}"
                                                             for name, ps in problems.items() for p in ps)


def test_the_layout_check_sees_overlap_clipping_and_covered_data():
    """The check itself can fail: a title wider than the figure, two titles that run into
    each other, and a box of totals over the data are each reported; a clean figure is not."""
    from matplotlib.figure import Figure

    from exutorso.report.figures import layout_problems

    fig = Figure(figsize=(4, 3), layout="constrained")
    a, b = fig.subplots(1, 2)
    a.plot([0, 1], [0, 1])
    a.set_title("a title long enough to reach into the next panel")
    b.set_title("and this one off the figure's right edge, beyond it")
    a.text(0.5, 0.5, "totals", transform=a.transAxes, bbox=dict(facecolor="white"))
    problems = layout_problems(fig)
    assert any("overlaps" in p and "title" in p for p in problems), problems
    assert any("reaches outside the figure" in p for p in problems), problems
    assert any("'totals'" in p and "covers the data" in p for p in problems), problems
    fig = Figure(figsize=(4, 3), layout="constrained")
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], label="line")
    ax.set_title("short")
    ax.set_xlabel("x [mm]")
    ax.legend()
    assert layout_problems(fig) == []
