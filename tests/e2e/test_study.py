"""Studies on Dask: the same numbers as serial runs, an existing scheduler, resume after a
killed study, failed runs recorded. Coarse mesh (tissue.n_tets = 2500) or the skeleton
alone (cases/bone_pads.toml); localhost only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.study import StudyError, load_study, read_table, study_from_dict
from exutorso.study.plans import tasks

ROOT = Path(__file__).resolve().parents[2]
SCOLIOSIS = str(ROOT / "cases" / "scoliosis_pads.toml")  # the runner machinery, on the fast pad case
BONE_PADS = str(ROOT / "cases" / "bone_pads.toml")
COARSE = ["tissue.n_tets=2500", "sensitivity.enabled=false"]
EXE = str(Path(sys.executable).parent / "exutorso")


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cl, \
            Client(cl) as c:
        yield c


def _close(a, b, what):
    # both are converged to rel_tol 1e-10 / abs_tol 1e-9 on the residual from different
    # starting points (warm vs rest): agreement far below any modelling scale
    assert abs(a - b) <= 1e-7 * max(1.0, abs(b)), f"{what}: study {a!r} vs serial {b!r}"


def test_grid_on_two_workers_matches_serial_runs(client, tmp_path):
    raw = {"base": SCOLIOSIS, "set": COARSE,
           "plan": {"kind": "grid", "grid": {"load.options.total_N": [200.0, 250.0], "kv_beta": [1.1]}}}
    res = et.run_study(raw, tmp_path, client=client, progress=False)
    assert res.counts["ok"] == 2 and res.counts["failed"] == 0
    tab = read_table(tmp_path)
    assert len(set(tab["worker"])) == 2  # one model per worker
    import xarray as xr

    with xr.open_dataset(tmp_path / "features.nc", engine="scipy") as ds:
        z = ds["z_loaded"].values
        run_ids = list(ds["run"].values)
    for total in (200.0, 250.0):
        model = et.build(et.load_case(SCOLIOSIS, overrides=COARSE + [f"load.options.total_N={total}"]))
        for kb in (1.1,):
            m = model.with_params({"kv_beta": kb})
            eq = et.solve(m)
            ana = et.analyse(m, eq)
            row = tab[(tab["load.options.total_N"] == total) & (tab["kv_beta"] == kb)].iloc[0]
            assert row["status"] == "ok"
            _close(row["max_vertebra_displacement_mm"], ana["spine"]["max_vertebra_displacement_mm"], "displacement")
            _close(row["cobb_loaded_deg"], ana["cobb_deg"]["loaded"], "loaded Cobb")
            zi = z[run_ids.index(row["id"])]
            assert np.abs(zi - ana["z_loaded"]).max() < 1e-9  # m
    # kv_beta != 1: solved from the equilibrium of the model at its own ratios
    assert tab["warm_start"].all()


def test_sobol_sample_on_two_workers_matches_serial_runs(client, tmp_path):
    raw = {"base": SCOLIOSIS, "set": COARSE,
           "plan": {"kind": "sample", "method": "sobol", "n": 2, "seed": 3,
                      "params": {"kv_beta": [0.8, 1.2], "mu": [0.8, 1.2]}}}
    res = et.run_study(raw, tmp_path, client=client, progress=False)
    assert res.counts["runs"] == 1 + 2 * (2 + 2) and res.counts["failed"] == 0
    tab = read_table(tmp_path)
    smp = tab[tab["group"] == "sample"].sort_values("index")
    # the sample is SALib's: the same matrix as sampling directly
    from SALib.sample import sobol

    X = sobol.sample({"num_vars": 2, "names": ["kv_beta", "mu"], "bounds": [[0.8, 1.2]] * 2}, 2,
                     calc_second_order=False, seed=3)
    assert np.allclose(smp[["kv_beta", "mu"]].to_numpy(), X)
    model = et.build(et.load_case(SCOLIOSIS, overrides=COARSE))
    for _, row in smp.iloc[:3].iterrows():
        m = model.with_params({"kv_beta": row["kv_beta"], "mu": row["mu"]})
        ana = et.analyse(m, et.solve(m))
        _close(row["max_vertebra_displacement_mm"], ana["spine"]["max_vertebra_displacement_mm"], "displacement")
        _close(row["cobb_loaded_deg"], ana["cobb_deg"]["loaded"], "loaded Cobb")
    # the analysis: Sobol indices for both outputs, beside the local ranking of S
    a = res.analysis
    for y in ("max_vertebra_displacement_mm", "cobb_loaded_deg"):
        for p in ("kv_beta", "mu"):
            idx = a["outputs"][y]["indices"][p]
            assert set(idx) == {"S1", "S1_conf", "ST", "ST_conf"} and all(np.isfinite(list(idx.values())))
    assert {a["local"][p]["local_rank_in_design"] for p in ("kv_beta", "mu")} == {1, 2}
    assert (tmp_path / "sobol.csv").is_file() and json.loads((tmp_path / "study.json").read_text())["counts"]["ok"] == 9


def test_morris_on_the_skeleton(client, tmp_path):
    raw = {"base": BONE_PADS, "plan": {"kind": "sample", "method": "morris", "n": 2, "num_levels": 4, "seed": 0,
                                         "params": {"kv_beta": [0.8, 1.2], "kv_gamma": [0.8, 1.2]}}}
    res = et.run_study(raw, tmp_path, client=client, progress=False)
    assert res.counts["ok"] == 1 + 2 * 3
    idx = res.analysis["outputs"]["max_vertebra_displacement_mm"]["indices"]
    # mu* (mean |elementary effect|) orders the two ratios as the local ranking of S does
    loc = res.analysis["local"]
    assert min(idx[p]["mu_star"] for p in idx) > 0
    assert sorted(idx, key=lambda p: -idx[p]["mu_star"]) == sorted(idx, key=lambda p: loc[p]["local_rank"])
    assert (tmp_path / "morris.csv").read_text().startswith("output,param,mu,mu_star,mu_star_conf,sigma")


def _grid_study(tmp_path: Path, values, key="load.options.upper_ribs"):
    p = tmp_path / "grid.toml"
    p.write_text(f'base = "{BONE_PADS}"\nn_workers = 1\n[plan]\nkind = "grid"\n[plan.grid]\n'
                 f'"{key}" = {json.dumps(values)}\n')
    return p


def test_failing_run_is_recorded_and_the_study_goes_on(client, tmp_path):
    study = _grid_study(tmp_path, [[3, 4, 5], [30], [4, 5, 6]])
    out = tmp_path / "out"
    res = et.run_study(study, out, client=client, progress=False)
    tab = read_table(out)
    assert list(tab["status"]) == ["ok", "failed", "ok"]
    assert "load.options.upper_ribs = [30] must be a list of integers, each in [1, 12]" in tab["error"].iloc[1]
    summary = json.loads((out / "study.json").read_text())
    assert summary["counts"] == {"runs": 3, "ok": 2, "failed": 1, "reused": 0, "run": 3}
    assert res.summary["failed"][0]["id"].startswith("grid-00001")
    # a re-run keeps the failure; --retry-failed runs it again (and it fails again)
    assert et.run_study(study, out, client=client, progress=False).counts["run"] == 0
    assert et.run_study(study, out, client=client, retry_failed=True, progress=False).counts["run"] == 1


def test_resume_after_a_killed_study(client, tmp_path):
    ribs = [0.8, 0.9, 1.1, 1.2, 1.3, 1.4]  # kv_beta: one model, warm-started solves
    study = _grid_study(tmp_path, ribs, "kv_beta")
    out = tmp_path / "out"
    proc = subprocess.Popen([EXE, "study", str(study), "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        t0 = time.time()
        while not list(out.glob("runs/*.json")):
            assert proc.poll() is None, "the study ended before a run finished"
            assert time.time() - t0 < 240
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the study and its cluster: killed
        proc.wait()
    first = {p.name: p.read_bytes() for p in (out / "runs").glob("*.json")}
    assert 1 <= len(first) < len(ribs)
    assert not (out / "table.parquet").exists()
    res = et.run_study(study, out, client=client, progress=False)
    assert res.counts["reused"] == len(first) and res.counts["run"] == len(ribs) - len(first)
    assert res.counts["ok"] == len(ribs)
    for name, data in first.items():  # finished runs were not redone
        assert (out / "runs" / name).read_bytes() == data
    again = et.run_study(study, out, client=client, progress=False)
    assert again.counts["run"] == 0 and again.counts["reused"] == len(ribs)


def test_study_on_an_existing_scheduler_and_worker(tmp_path):
    dask = str(Path(sys.executable).parent / "dask")
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                       "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))
        t0 = time.time()
        # the scheduler creates the file before it writes it: wait for the whole JSON
        while not (sched_file.is_file() and sched_file.read_text().rstrip().endswith("}")):
            assert time.time() - t0 < 60 and procs[0].poll() is None, "dask scheduler did not start"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                                       "--nthreads", "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))
        study = _grid_study(tmp_path, [1.0, 1.2], "kv_beta")
        out = tmp_path / "out"
        r = subprocess.run([EXE, "study", str(study), "--out", str(out), "--scheduler", address],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        s = json.loads((out / "study.json").read_text())
        assert s["cluster"]["kind"] == "existing" and s["cluster"]["scheduler"] == address
        assert s["counts"]["ok"] == 2
        # the same numbers as a run of the case itself
        case = et.load_case(BONE_PADS, overrides=["params.kv_beta=1.2"])
        ref = et.run(case).summary
        row = read_table(out).iloc[1]
        _close(row["max_vertebra_displacement_mm"], ref["spine"]["max_vertebra_displacement_mm"], "displacement")
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_shipped_studies_validate_and_design_their_runs():
    for name, n in (("convergence", 4), ("mesh_grid", 4), ("sobol", 1 + 64 * 22), ("sobol_narrow", 1 + 16 * 22),
                    ("cohort", 8), ("tolerance_check", 1)):
        st = load_study(ROOT / "studies" / f"{name}.toml")
        assert len(tasks(st)) == n, name
    # the nested sequence of convergence.toml: its default mesh first (the levels take its bone spacing)
    st = load_study(ROOT / "studies" / "convergence.toml", overrides=["plan.sizes=[]", "plan.nested=4000"])
    assert [t["values"]["mesh"] for t in tasks(st)] == ["20000"]
    assert [t["values"]["mesh"] for t in tasks(st, base_record={"skin_volume_m3": 0.02})] == [
        "20000", "4000", "4000r1", "4000r2"]
    st = load_study(ROOT / "studies" / "sobol.toml", overrides=["plan.method=\"morris\"", "plan.n=3"])
    assert len(tasks(st)) == 1 + 3 * 21


def test_tolerance_boxes_from_a_base_record():
    st = load_study(ROOT / "studies" / "tolerance_check.toml", overrides=["plan.n_corners=4", "plan.n_interior=2"])
    params = ["kv_x", "kv_beta"]
    base = {"status": "ok", "sensitivity": {"params": params, "tolerance": {
        "uniform_max": 0.2, "uniform_rmse": 0.4, "max": {"kv_x": 0.3, "kv_beta": 2.0},
        "rmse": {"kv_x": 0.5, "kv_beta": 0.1}}}}
    ts = tasks(st, base_record=base)[1:]
    assert len(ts) == 4 * (4 + 2)
    by = {(t["values"]["mode"], t["values"]["point"]) for t in ts}
    assert len(by) == 8
    corners = [t for t in ts if t["values"]["mode"] == "max" and t["values"]["point"] == "corner"]
    # all 2^2 corners of the box [0.7, 1.3] x [1 - 2.0 (clipped to 0.05), 3.0]
    got = sorted((t["params"]["kv_x"], t["params"]["kv_beta"]) for t in corners)
    assert np.allclose(got, [(0.7, 0.05), (0.7, 3.0), (1.3, 0.05), (1.3, 3.0)])
    assert [t["values"]["clipped"] for t in corners].count(True) == 2
    inner = [t for t in ts if t["values"]["mode"] == "uniform_max" and t["values"]["point"] == "interior"]
    assert all(0.8 <= t["params"][p] <= 1.2 for t in inner for p in params)


@pytest.mark.parametrize("raw, msg", [
    ({"plan": {"kind": "grid", "grid": {"tissue.n_tets": [10]}}}, "tissue.n_tets = 10 is too small"),
    ({"plan": {"kind": "sample", "n": 6, "params": {"kv_x": [0.5, 1.5]}}}, "needs a power of 2"),
    ({"plan": {"kind": "sample", "params": {"kv_q": [0.5, 1.5]}}}, "unknown parameter params.kv_q"),
    ({"plan": {"kind": "sample", "params": {"kv_x": [1.5, 0.5]}}}, "lower bound must be below"),
    ({"plan": {"kind": "cohort", "curve_types": {"a": {"preset": "nope"}}}}, "preset"),
    ({"plan": {"kind": "tolerance_check", "modes": ["worst"]}}, "plan.modes"),
    ({"plan": {"kind": "spiral"}}, "plan.kind = 'spiral'"),
    ({"plan": {"kind": "grid", "grid": {"kv_x": [1.0]}}, "workers": 2}, "unknown key 'workers'"),
])
def test_bad_studies_name_the_key(raw, msg):
    with pytest.raises(StudyError, match=msg.replace("(", r"\(").replace(".", r"\.")):
        study_from_dict({"base": BONE_PADS, **raw})


def test_a_study_of_an_earlier_release_names_its_plan_design(tmp_path):
    """``[design]`` (and ``--set design.*``) of an earlier release is read as ``[plan]``,
    with a warning that says so; a file with both is refused."""
    old = {"base": BONE_PADS, "design": {"kind": "grid", "grid": {"params.mu": [1.0, 1.1]}}}
    with pytest.warns(FutureWarning, match=r"\[design\] is now \[plan\]"):
        st = study_from_dict(old)
    assert st.plan["grid"] == {"params.mu": [1.0, 1.1]} and "design" not in st.data
    p = tmp_path / "s.toml"
    p.write_text(f'base = "{BONE_PADS}"\n[plan]\nkind = "sample"\nn = 2\nparams = {{ mu = [0.5, 1.5] }}\n')
    with pytest.warns(FutureWarning, match="is now"):
        assert load_study(p, overrides=["design.n=4"]).plan["n"] == 4
    with pytest.raises(StudyError, match=r"both \[design\] and \[plan\]"), pytest.warns(FutureWarning):
        study_from_dict({**old, "plan": {"kind": "grid", "grid": {"params.mu": [1.0]}}})


def test_a_failed_warm_start_falls_back_to_the_load_path_from_rest(monkeypatch):
    """A sample whose Newton solve from the base equilibrium fails is solved again from
    rest in the case's load steps, and the record says so."""
    from dataclasses import replace as _replace

    from exutorso import pipeline as api
    from exutorso.study import worker

    case = et.load_case(BONE_PADS)
    calls = []
    real = api.engine_of

    class Engine:
        def __init__(self, inner):
            self.inner = inner

        def solve(self, model, settings):
            calls.append(settings.q0 is not None)
            eq = self.inner.solve(model, settings)
            return _replace(eq, converged=False) if settings.q0 is not None else eq

    monkeypatch.setattr(api, "engine_of", lambda m, backend=None: Engine(real(m, backend)))
    worker.clear_cache()
    task = {"id": "s-0", "index": 0, "group": "sample", "values": {"kv_beta": 1.1}, "params": {"kv_beta": 1.1},
            "case": case.data, "warm_start": True, "sensitivity": False}
    rec = worker.execute(task)
    worker.clear_cache()
    assert calls[-2:] == [True, False]  # warm, then from rest
    assert rec["status"] == "ok" and rec["warm_start"] is False and rec["warm_start_failed"] is True
    m = et.build(case).with_params({"kv_beta": 1.1})
    ana = et.analyse(m, et.solve(m))
    assert abs(rec["outputs"]["max_vertebra_displacement_mm"] - ana["spine"]["max_vertebra_displacement_mm"]) < 1e-6


def test_an_unreachable_scheduler_is_bad_input(tmp_path, monkeypatch, capsys):
    """A study that names a Dask scheduler nobody serves ends in exit 2 with the address,
    not in an internal error."""
    from exutorso.cli import main
    from exutorso.study import runner

    monkeypatch.setattr(runner, "SCHEDULER_TIMEOUT", "2s")
    p = tmp_path / "s.toml"
    p.write_text(f'base = "{BONE_PADS}"\nscheduler = "tcp://127.0.0.1:9"\n[plan]\nkind = "grid"\n'
                 'grid = { "params.mu" = [1.0] }\n')
    assert main(["study", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no Dask scheduler at 'tcp://127.0.0.1:9'" in err and "internal error" not in err
    assert not (tmp_path / "out" / "table.parquet").exists()
