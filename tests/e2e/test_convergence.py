"""Mesh convergence study: the order/Richardson arithmetic on manufactured sequences, the
study's plan (its meshes, the nested sequence's two phases, the errors that name the
key) and scripts/convergence.py end to end through the studies runner on a tiny mesh
sequence of the pad case."""

from __future__ import annotations

import csv
import json
import os
import re
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.study.convergence import richardson

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("p", [0.7, 1.0, 2.0, 3.5])
def test_richardson_recovers_order_and_limit_non_uniform_ratio(p):
    h = np.array([0.031, 0.0197, 0.0123])        # refinement ratios 1.57 and 1.60
    f = 4.2 - 1.3e2 * h**p
    out = richardson(h, f)
    assert out["status"] == "ok"
    assert out["order"] == pytest.approx(p, rel=1e-9)
    assert out["extrapolated"] == pytest.approx(4.2, rel=1e-9)


def test_richardson_constant_ratio_matches_classical_formula():
    h = np.array([4.0, 2.0, 1.0])
    f = np.array([10.9, 10.3, 10.1])              # differences 0.6, 0.2: p = log2(3)
    out = richardson(h[::-1], f[::-1])            # any order of the input
    p = np.log(0.6 / 0.2) / np.log(2.0)
    assert out["order"] == pytest.approx(p, rel=1e-10)
    assert out["extrapolated"] == pytest.approx(10.1 - 0.2 / (2.0**p - 1.0), rel=1e-12)


def test_richardson_refuses_oscillating_and_diverging_sequences():
    h = [3.0, 2.0, 1.0]
    osc = richardson(h, [1.0, 1.2, 1.1])
    assert osc["status"] == "oscillating" and osc["order"] is None and osc["extrapolated"] is None
    div = richardson(h, [1.0, 2.0, 4.0])           # differences grow: no positive order
    assert div["status"] == "no_order" and div["order"] is None and div["extrapolated"] is None
    flat = richardson(h, [2.5, 2.5, 2.5])
    assert flat["status"] == "converged" and flat["extrapolated"] == 2.5 and flat["order"] is None
    half = richardson(h, [2.0, 2.5, 2.5])
    assert half["status"] == "no_order"


def test_richardson_input_errors():
    with pytest.raises(ValueError, match="three"):
        richardson([1.0, 2.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="distinct"):
        richardson([1.0, 1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="> 0"):
        richardson([1.0, 0.0, 2.0], [1.0, 2.0, 3.0])


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes for the scripts' studies (--scheduler; the studies with --jobs
    and without either start a LocalCluster of their own, as on the command line)."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c


def _script(args, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["convergence.py", *args])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(ROOT / "scripts" / "convergence.py"), run_name="__main__")
    return exc.value.code


#: the tiny mesh sequence of the pad case that the script's end-to-end tests solve
TINY = [str(ROOT / "cases" / "scoliosis_pads.toml"), "--sizes", "2000", "3000", "4500",
        "--set", "sensitivity.enabled=false", "--set", "tissue.n_tets=3000"]


@pytest.fixture(scope="module")
def scheduler_study(cluster, tmp_path_factory):
    """The tiny sequence solved once on the module's cluster (--scheduler, --keep-runs): its
    folder, its arguments, what it printed and its files as first written. The end-to-end
    test checks this study and its re-run; the cluster test compares it with the same study
    solved on the script's own LocalCluster (the same command, run once for both)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("conv") / "conv"
    args = TINY + ["--out", str(out), "--keep-runs", "--scheduler", cluster.scheduler_address]
    text = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(text):
        code = _script(args, mp)
    files = {f: (out / f).read_text() for f in ("convergence.csv", "convergence.json", "study.json")}
    return {"out": out, "args": args, "code": code, "text": text.getvalue(), "files": files}


def test_script_end_to_end_tiny_meshes(scheduler_study, monkeypatch, capsys):
    out, args = scheduler_study["out"], scheduler_study["args"]
    assert scheduler_study["code"] == 0
    text = scheduler_study["text"]
    assert len(list(out.glob("runs/mesh-n*-*/result.json"))) == 3  # --keep-runs: beside each record
    assert len(list(out.glob("runs/mesh-n4500-*/result.json"))) == 1
    first = scheduler_study["files"]["convergence.csv"]
    assert (out / "convergence.csv").read_text() == first  # (the other test reads the study, never writes it)
    # a re-run (--reuse, as the runner's resume) reads the three meshes back (nothing solved
    # again) and gives the same table
    assert _script(args + ["--reuse"], monkeypatch) == 0
    assert capsys.readouterr().out.count("read from") == 3
    assert (out / "convergence.csv").read_text() == first
    # a run is reused by its id, the resolved case of its mesh: a study of another case (here
    # another load) reuses none of the runs, the same case with its load written out all of them
    from exutorso.study import study_from_dict
    from exutorso.study.plans import tasks

    def ids(load_N):
        st = study_from_dict({"base": args[0], "set": ["sensitivity.enabled=false", "tissue.n_tets=3000",
                                                         f"load.options.total_N={load_N}"],
                              "plan": {"kind": "convergence", "sizes": [2000, 3000, 4500]}})
        return {t["id"] for t in tasks(st)}

    stored = {p.stem for p in (out / "runs").glob("*.json")}
    assert len(stored) == 3 and ids(200.0).isdisjoint(stored) and ids(250.0) == stored
    assert "max_vertebra_displacement_mm" in text and "cobb_loaded_deg" in text
    rows = list(csv.DictReader((out / "convergence.csv").read_text().splitlines()))
    assert [int(r["n_tets_requested"]) for r in rows] == [2000, 3000, 4500]
    assert [r["default"] for r in rows] == ["False", "True", "False"]
    h = [float(r["h_mm"]) for r in rows]
    assert h[0] > h[1] > h[2] > 0
    assert all(int(r["n_tets"]) > 1000 for r in rows)
    data = json.loads((out / "convergence.json").read_text())
    q = data["quantities"]
    assert set(q) == {"max_vertebra_displacement_mm", "cobb_loaded_deg"}   # no contact block in the pad case
    for key in q:
        a = q[key]
        assert a["meshes_used"] == [2000, 3000, 4500]
        if a["order"] is None:        # honest: no extrapolation, no verdict
            assert a["extrapolated"] is None and a["default_within_target"] is None and a["reason"]
        else:
            assert a["default_within_target"] in (True, False)
    disp = [float(r["max_vertebra_displacement_mm"]) for r in rows]
    assert all(d > 0 for d in disp)
    # the study's own files: the runner's table and summary, whose analysis is the table
    # (exutorso study prints its lines: the table the script printed)
    from exutorso.study import read_table
    from exutorso.study.analysis import summary_lines

    tab = read_table(out)
    assert list(tab["mesh"]) == ["2000", "3000", "4500"] and list(tab["n_tets"]) == [int(r["n_tets"]) for r in rows]
    summary = json.loads((out / "study.json").read_text())
    assert summary["analysis"]["kind"] == "convergence" and summary["study"]["plan"]["sizes"] == [2000, 3000, 4500]
    assert "\n".join(summary_lines(summary["analysis"])) in text
    assert {k: summary["analysis"][k] for k in data} == data


def _plan(plan, *set_):
    from exutorso.study import study_from_dict

    return study_from_dict({"base": str(ROOT / "cases" / "scoliosis_pads.toml"),
                            "set": ["sensitivity.enabled=false", "tissue.n_tets=3000", *set_],
                            "plan": {"kind": "convergence", **plan}})


def test_the_meshes_of_a_study_in_the_order_of_its_table():
    """sizes: every size (with its seeds) and the default mesh among them by size, then the
    default mesh's other realisations; each run named by its mesh and its case the base
    case on that mesh."""
    from exutorso.study.plans import needs_base, tasks

    st = _plan({"sizes": [4500, 2000, 2000, 4000], "realisations": 3})
    ts = tasks(st)
    assert not needs_base(st)
    assert [t["values"]["mesh"] for t in ts] == ["2000", "3000", "4000", "4500", "3000s1", "3000s2"]
    assert [t["values"]["default"] for t in ts] == [False, True, False, False, False, False]
    assert [t["values"]["sequence"] for t in ts] == [True, False, True, True, False, False]
    assert [t["index"] for t in ts] == list(range(6)) and ts[4]["id"].startswith("mesh-n3000s1-")
    assert [t["case"]["tissue"]["mesh_seed"] for t in ts] == [0, 0, 0, 0, 1, 2]
    assert [t["case"]["tissue"]["n_tets"] for t in ts] == [2000, 3000, 4000, 4500, 3000, 3000]
    assert all(t["case"]["tissue"]["refine"] == 0 and not t["keep_run"] for t in ts)
    ens = tasks(_plan({"sizes": [2000, 3000, 4500], "seeds": 2}))
    assert [(t["values"]["mesh"], t["values"]["default"]) for t in ens] == [
        ("2000", False), ("2000s1", False), ("3000", True), ("3000s1", False), ("4500", False), ("4500s1", False)]
    # one more size: the other runs keep their ids (a resumed study reuses them)
    more = {t["id"] for t in tasks(_plan({"sizes": [2000, 3000, 4500, 6000]}))}
    assert {t["id"] for t in tasks(_plan({"sizes": [2000, 3000, 4500]}))} < more


def test_a_nested_sequence_takes_its_bone_spacing_from_the_default_mesh():
    """nested: the default mesh (and its realisations) first; the levels, with the bone
    sample spacing of the default mesh measured by its run, once its record is there; the
    first phase's runs are the same runs in the whole study."""
    from exutorso.geometry.mesh import edge_for_tets
    from exutorso.study.plans import needs_base, tasks

    st = _plan({"nested": 400, "levels": [2, 0, 1], "realisations": 2})
    assert st.plan["levels"] == [0, 1, 2] and needs_base(st)
    first = tasks(st)
    assert [(t["index"], t["values"]["mesh"]) for t in first] == [(0, "3000"), (4, "3000s1")]
    vol = 0.0213
    ts = tasks(st, base_record={"status": "ok", "skin_volume_m3": vol})
    assert [t["values"]["mesh"] for t in ts] == ["3000", "400", "400r1", "400r2", "3000s1"]
    assert [t["id"] for t in first] == [ts[0]["id"], ts[4]["id"]]
    spacing = edge_for_tets(vol, 3000)  # bone_sample_ratio 1 of the case
    for t, k in zip(ts[1:4], (0, 1, 2)):
        tissue = t["case"]["tissue"]
        assert (tissue["n_tets"], tissue["refine"], tissue["bone_sample_ratio"]) == (400, k, 1.0)
        assert tissue["bone_sample_spacing"] == pytest.approx(spacing, rel=1e-15)
        assert t["values"]["sequence"] and not t["values"]["default"]
    with pytest.raises(ValueError, match="set tissue.bone_sample_spacing"):
        tasks(st, base_record={"status": "failed", "error": "MeshingError: repair (test)"})
    # a spacing of the case's own: one phase, that spacing
    fixed = _plan({"nested": 400}, "tissue.bone_sample_spacing=0.03")
    assert not needs_base(fixed)
    assert [t["case"]["tissue"]["bone_sample_spacing"] for t in tasks(fixed)] == [0.03] * 4


@pytest.mark.parametrize("plan, set_, msg", [
    ({"sizes": [2000, 3000, 4500], "nested": 400}, [], "plan.sizes (the tissue.n_tets of meshes generated afresh) "
                                                       "or plan.nested"),
    ({}, [], "give plan.sizes"),
    ({"sizes": [2000, 3000, 3000]}, [], "plan.sizes = [2000, 3000, 3000]: give at least three distinct mesh sizes"),
    ({"sizes": [50, 3000, 4500]}, [], "mesh sizes must be >= 100 tets"),
    ({"sizes": [2000, 3000, 4500.0]}, [], "plan.sizes = [2000, 3000, 4500.0] must be a list of integers"),
    ({"nested": 400, "levels": [0, 1]}, [], "plan.levels = [0, 1]: give at least three distinct refinement levels"),
    ({"nested": 400, "levels": [0, 1, 5]}, [], "levels in 0-4"),
    ({"nested": 50}, [], "plan.nested = 50: the nested base mesh needs >= 100 tets"),
    ({"nested": 400, "seeds": 2}, [], "plan.seeds works with plan.sizes"),
    ({"sizes": [2000, 3000, 4500], "seeds": 0}, [], "plan.seeds = 0 must be an integer >= 1"),
    ({"sizes": [2000, 3000, 4500], "seeds": 2, "realisations": 2}, [], "would repeat them"),
    ({"sizes": [2000, 3000, 4500], "jobs": 2}, [], "unknown key 'plan.jobs'"),
    ({"sizes": [2000, 3000, 4500]}, ["tissue.refine=1"], "tissue.refine = 1: a convergence study sets"),
    ({"sizes": [2000, 3000, 4500]}, ["tissue.enabled=false"], "tissue.enabled = false"),
])
def test_a_bad_convergence_plan_names_the_key(plan, set_, msg):
    from exutorso.study import StudyError

    with pytest.raises(StudyError, match=re.escape(msg)):
        _plan(plan, *set_)


def test_a_convergence_study_runs_whole_cases_not_contact_samples():
    from exutorso.study import StudyError, study_from_dict

    with pytest.raises(StudyError, match="contact = 'resolve' applies to parameter samples"):
        study_from_dict({"base": str(ROOT / "cases" / "scoliosis_pads.toml"), "contact": "resolve",
                         "plan": {"kind": "convergence", "sizes": [2000, 3000, 4500]}})


def test_script_needs_three_sizes(tmp_path, monkeypatch, capsys):
    code = _script([str(ROOT / "cases" / "scoliosis_pads.toml"), "--sizes", "2000", "3000", "--out", str(tmp_path)],
                   monkeypatch)
    assert code == 2
    assert "at least three distinct mesh sizes" in capsys.readouterr().err


def test_realisations_of_the_default_mesh(cluster, tmp_path, monkeypatch, capsys):
    """--realisations 3: the default size with mesher seeds 0, 1, 2; their spread is
    reported and each is compared with the extrapolation like the default mesh."""
    out = tmp_path / "conv"
    args = [str(ROOT / "cases" / "scoliosis_pads.toml"), "--sizes", "2000", "3000", "4500", "--out", str(out),
            "--set", "sensitivity.enabled=false", "--set", "tissue.n_tets=3000", "--scheduler",
            cluster.scheduler_address, "--realisations", "3"]
    assert _script(args, monkeypatch) == 0
    text = capsys.readouterr().out
    rows = list(csv.DictReader((out / "convergence.csv").read_text().splitlines()))
    assert [(r["mesh"], r["mesh_seed"]) for r in rows] == [
        ("2000", "0"), ("3000", "0"), ("4500", "0"), ("3000s1", "1"), ("3000s2", "2")]
    data = json.loads((out / "convergence.json").read_text())
    rec = data["realisations"]["max_vertebra_displacement_mm"]
    vals = [float(r["max_vertebra_displacement_mm"]) for r in rows if r["n_tets_requested"] == "3000"]
    assert rec["n"] == 3 and rec["seeds"] == [0, 1, 2] and rec["values"] == vals
    assert len(set(vals)) == 3  # three different meshes
    assert rec["min"] <= rec["mean"] <= rec["max"] and rec["sd"] > 0
    assert abs(rec["sd_rel"] - np.std(vals, ddof=1) / np.mean(vals)) < 1e-12
    q = data["quantities"]["max_vertebra_displacement_mm"]
    if q["extrapolated"] is not None:
        assert rec["differences"] == [q["difference"][k] for k in ("3000", "3000s1", "3000s2")]
        assert 0 <= rec["within_target"] <= 3
    assert "3 realisations of the default mesh (mesh seeds [0, 1, 2])" in text
    assert _script(args[:-1] + ["0"], monkeypatch) == 2
    assert "realisations = 0 must be an integer >= 1" in capsys.readouterr().err


def test_mesh_seed_is_validated():
    case = ROOT / "cases" / "scoliosis_pads.toml"
    for bad in ("-1", "1.5", "true"):
        with pytest.raises(et.CaseError, match="tissue.mesh_seed"):
            et.load_case(case, overrides=[f"tissue.mesh_seed={bad}"])


def test_ensemble_richardson_limit_and_its_uncertainty():
    """Richardson on per-size means: exact means give the exact limit and order; the spread
    of the limit over the means' standard errors matches linear error propagation of the
    fixed-order formula, and vanishes with the errors."""
    from exutorso.study.convergence import ensemble_richardson

    h = np.array([0.02, 0.0141, 0.01])
    f = 2.6 + 40.0 * h**1.5
    se = np.array([0.004, 0.003, 0.002])
    out = ensemble_richardson(h, f, se, samples=4000)
    assert out["status"] == "ok" and out["order"] == pytest.approx(1.5, rel=1e-9)
    assert out["extrapolated"] == pytest.approx(2.6, rel=1e-12)
    assert out["valid_fraction"] > 0.9 and out["extrapolated_p16"] < 2.6 < out["extrapolated_p84"]
    # fixed-order propagation, f* = f3 - (f2 - f3) / ((h2/h3)^p - 1), as a lower bound of the
    # spread (the order is re-estimated in each draw, which only adds to it)
    c = 1.0 / ((h[1] / h[2]) ** 1.5 - 1.0)
    lin = np.hypot((1 + c) * se[2], c * se[1])
    assert out["extrapolated_sd"] >= 0.9 * lin
    zero = ensemble_richardson(h, f, np.zeros(3), samples=50)
    assert zero["extrapolated_sd"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="standard errors"):
        ensemble_richardson(h, f, [0.1, -0.1, 0.1])


def test_script_ensemble_of_seeds_in_parallel(tmp_path, monkeypatch, capsys):
    """--seeds 2 --jobs 2: every size with mesher seeds 0 and 1, solved two at a time; the
    per-size means, the limit's uncertainty and the default mesh's probability of being
    within the target are reported, and each row is the run of its own seed."""
    out = tmp_path / "ens"
    args = [str(ROOT / "cases" / "scoliosis_pads.toml"), "--sizes", "2000", "3000", "4500", "--out", str(out),
            "--set", "sensitivity.enabled=false", "--set", "tissue.n_tets=3000", "--seeds", "2", "--jobs", "2"]
    assert _script(args, monkeypatch) == 0
    text = capsys.readouterr().out
    data = json.loads((out / "convergence.json").read_text())
    rows = data["meshes"]
    assert sorted((r["n_tets_requested"], r["mesh_seed"]) for r in rows) == [
        (2000, 0), (2000, 1), (3000, 0), (3000, 1), (4500, 0), (4500, 1)]
    assert sum(r["default"] for r in rows) == 1
    cl = json.loads((out / "study.json").read_text())["cluster"]  # --jobs 2: two worker processes here
    assert cl["kind"] == "LocalCluster" and cl["n_workers"] == 2
    assert cl["blas_threads"] == max(1, (os.cpu_count() or 1) // 2)
    a = data["quantities"]["max_vertebra_displacement_mm"]
    assert [g["n"] for g in a["sizes"]] == [2, 2, 2]
    for g in a["sizes"]:
        vals = [r["max_vertebra_displacement_mm"] for r in rows if r["n_tets_requested"] == g["n_tets_requested"]]
        assert g["mean"] == pytest.approx(np.mean(vals), rel=1e-12) and vals[0] != vals[1]
    assert "means by size" in text
    if a["extrapolated"] is not None and a.get("extrapolated_sd") is not None:
        assert 0.0 <= a["default_probability_within_target"] <= 1.0
    assert _script(args[:-4] + ["--seeds", "2", "--realisations", "2"], monkeypatch) == 2
    assert "would repeat them" in capsys.readouterr().err


def test_a_failed_mesh_is_left_out_and_the_study_goes_on(tmp_path, monkeypatch, capsys):
    """One mesh whose mesher gives up and one whose equilibrium does not converge: the study
    runs the others, marks both (row, failed_meshes, the table), analyses without them
    (one asked size remains: no order, said so) and exits with 1, not with a traceback."""
    real_run = et.pipeline.run

    def run(case, out_dir=None, **kw):
        n = int(case.data["tissue"]["n_tets"])
        if n == 2500:
            raise RuntimeError("tetrahedralize: mesh repair did not converge in 30 rounds (test)")
        if n == 2000:
            case = case.with_overrides({"solve.max_iterations": 1, "solve.options.path_monitor": "off"})
        return real_run(case, out_dir=out_dir, **kw)

    monkeypatch.setattr(et.pipeline, "run", run)
    out = tmp_path / "conv"
    args = [str(ROOT / "cases" / "scoliosis_pads.toml"), "--sizes", "2000", "2500", "4500", "--out", str(out),
            "--set", "sensitivity.enabled=false", "--set", "tissue.n_tets=3000"]
    from dask.distributed import LocalCluster

    # a worker in this process (threads), which sees the patched pipeline.run
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        assert _script(args + ["--scheduler", cluster.scheduler_address], monkeypatch) == 1
    cap = capsys.readouterr()
    assert "2 mesh(es) failed" in cap.err and "2500: RuntimeError: tetrahedralize" in cap.err
    assert cap.out.count("FAILED, left out") >= 2
    data = json.loads((out / "convergence.json").read_text())
    failed = {f["mesh"]: f["failure"] for f in data["failed_meshes"]}
    assert set(failed) == {2000, 2500}
    assert "did not converge" in failed[2000] and "mesh repair" in failed[2500]
    rows = {int(r["n_tets_requested"]): r for r in csv.DictReader((out / "convergence.csv").read_text().splitlines())}
    assert set(rows) == {2000, 2500, 3000, 4500}
    assert rows[2000]["max_vertebra_displacement_mm"] == "" and rows[3000]["failure"] == ""
    assert float(rows[4500]["max_vertebra_displacement_mm"]) > 0
    for a in data["quantities"].values():  # only 4500 of the asked sizes is left: no order, and the reason
        assert a["order"] is None and a["extrapolated"] is None and "fewer than three" in a["reason"]
        assert a["meshes_used"] == [4500]


def test_a_nested_sequence_runs_after_its_default_mesh(tmp_path, monkeypatch, capsys):
    """--nested: the default mesh is run first, alone; its skin volume gives the levels the
    default mesh's bone sample spacing (the refined levels here fail at once, to keep the
    test small: they are left out, and the default mesh's row stands)."""
    from dask.distributed import LocalCluster

    from exutorso.geometry.mesh import edge_for_tets

    real_run = et.pipeline.run
    seen = []

    def run(case, out_dir=None, **kw):
        t = case.data["tissue"]
        seen.append((t["n_tets"], t["refine"], t["bone_sample_spacing"], t["bone_sample_ratio"]))
        if t["refine"]:
            raise RuntimeError("a refined mesh (test): not solved")
        return real_run(case, out_dir=out_dir, **kw)

    monkeypatch.setattr(et.pipeline, "run", run)
    out = tmp_path / "nested"
    args = [str(ROOT / "cases" / "scoliosis_pads.toml"), "--nested", "400", "--levels", "0", "1", "2", "--out",
            str(out), "--set", "sensitivity.enabled=false", "--set", "tissue.n_tets=2000"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        assert _script(args + ["--scheduler", cluster.scheduler_address], monkeypatch) in (0, 1)
    data = json.loads((out / "convergence.json").read_text())
    default = json.loads(next((out / "runs").glob("mesh-n2000-*.json")).read_text())
    spacing = edge_for_tets(default["skin_volume_m3"], 2000)  # bone_sample_ratio 1 of the case
    assert data["nested"] == {"base_n_tets": 400, "levels": [0, 1, 2], "bone_sample_spacing_m": spacing}
    assert seen[0] == (2000, 0, 0.0, 1.0)
    assert sorted(seen[1:]) == [(400, k, spacing, 1.0) for k in (0, 1, 2)]
    rows = data["meshes"]
    assert [r["mesh"] for r in rows] == [2000, 400, "400r1", "400r2"]
    assert rows[0]["default"] and rows[0]["failure"] == "" and default["mesh"]["values"]["cobb_loaded_deg"] > 0
    failed = {f["mesh"]: f["failure"] for f in data["failed_meshes"]}
    assert "a refined mesh (test)" in failed["400r1"] and "a refined mesh (test)" in failed["400r2"]
    assert "nested sequence: the mesh for n_tets = 400 refined [0, 1, 2] times" in capsys.readouterr().out


def test_script_on_a_dask_cluster_gives_the_local_answers(cluster, scheduler_study, tmp_path, monkeypatch, capsys):
    """--scheduler ADDRESS: every mesh is a task on that Dask cluster; the rows are those of
    the same study solved on this machine's own cluster (no --scheduler), in the same
    order; an unreachable scheduler and a scheduler with --jobs are input errors (exit 2)."""
    args = TINY
    assert _script(args + ["--out", str(tmp_path / "here")], monkeypatch) == 0
    assert json.loads((tmp_path / "here" / "study.json").read_text())["cluster"]["kind"] == "LocalCluster"
    # there: the same study on the module's cluster (--scheduler), solved once for this
    # module by the fixture (with --keep-runs, which keeps the run folders and changes no row)
    assert scheduler_study["code"] == 0
    assert json.loads(scheduler_study["files"]["study.json"])["cluster"] == {
        "kind": "existing", "scheduler": cluster.scheduler_address, "n_workers": 2}
    assert _script(args + ["--out", str(tmp_path / "x"), "--scheduler", cluster.scheduler_address, "--jobs", "2"],
                   monkeypatch) == 2
    assert "not both" in capsys.readouterr().err
    here, there = ([(r["n_tets_requested"], r["n_tets"], r["max_vertebra_displacement_mm"], r["cobb_loaded_deg"])
                    for r in json.loads(text)["meshes"]]
                   for text in ((tmp_path / "here" / "convergence.json").read_text(),
                                scheduler_study["files"]["convergence.json"]))
    assert there == here and len(here) == 3
    monkeypatch.setattr(sys.modules["exutorso.study.runner"], "SCHEDULER_TIMEOUT", "2s")
    assert _script(args + ["--out", str(tmp_path / "y"), "--scheduler", "tcp://127.0.0.1:9"], monkeypatch) == 2
    assert "no Dask scheduler at 'tcp://127.0.0.1:9'" in capsys.readouterr().err
