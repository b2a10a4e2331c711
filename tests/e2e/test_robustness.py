"""Failed solves are diagnosed and leave no result-looking files; output folders are
written as a whole, locked, refused when they hold a run; runs are reproducible; the
case parser, the override syntax and the study validation hold as properties."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import exutorso as et
from exutorso import validation
from exutorso.solvers import diagnosis, linalg
from exutorso.case import CaseError, case_from_dict, dumps_toml, load_case
from exutorso.cli import main
from exutorso.rundir import OutputError, RunDirectory

ROOT = Path(__file__).resolve().parents[2]
CASES = ROOT / "cases"
EXE = [sys.executable, "-m", "exutorso.cli"]


# ----------------------------------------------------------------- solver diagnosis
def test_stvk_limit_point_is_diagnosed_fast(tmp_path, capsys):
    """St. Venant-Kirchhoff tissue under the 250 N brace reaches its compressive limit
    before the full load: exit 4 in well under 150 Newton iterations, the reason, the
    load factor, the elements, and no loaded quantities."""
    out = tmp_path / "stvk"
    code = main(["run", str(CASES / "scoliosis_pads.toml"), "--out", str(out), "--set", "tissue.n_tets=3000",
                 "--set", "tissue.material=st_venant_kirchhoff", "--set", "sensitivity.enabled=false"])
    err = capsys.readouterr().err
    assert code == 4
    res = json.loads((out / "result.json").read_text())
    s = res["solver"]
    assert s["status"] == "failed" and s["reason"] == "material_limit_point"
    assert 0.2 < s["load_factor_reached"] < 0.95
    assert s["newton_iterations"] < 150 and len(s["history"]) >= s["newton_iterations"]
    assert s["material_stability"]["ratio"] < 0.05 and s["worst_elements"]
    assert "loaded" not in res["cobb_deg"] and "spine" not in res and "reactions" not in res
    assert not (out / "features.npz").exists()
    with np.load(out / "failed_state.npz") as z:
        assert float(z["load_factor"]) == pytest.approx(s["load_factor_reached"])
        assert z["z_last_equilibrium"].shape == z["z_rest"].shape
    for w in ("material_limit_point", "load factor reached", "St. Venant-Kirchhoff", "failed_state.npz"):
        assert w in err


def test_a_mesh_the_mesher_cannot_make_is_an_input_error(tmp_path, capsys):
    """Bone samples far denser than the fill (a quarter of the 3000-tet mesh's edge): the
    mesher's repair runs away. That is the tissue options' doing, not a bug: exit 2 with
    the case, the options and the mesher's reason (before: 'internal error', exit 1), and
    nothing written."""
    out = tmp_path / "mesh"
    code = main(["run", str(CASES / "scoliosis_pads.toml"), "--out", str(out), "--set", "tissue.n_tets=3000",
                 "--set", "tissue.bone_sample_spacing=0.0111", "--set", "sensitivity.enabled=false"])
    err = capsys.readouterr().err
    assert code == 2
    assert "scoliosis_pads.toml: the tissue mesh cannot be made" in err and "bone_sample_spacing" in err
    assert "mesh repair is running away" in err and "internal error" not in err
    assert not out.exists()


def test_failed_brace_put_on_explains_itself(tmp_path, capsys):
    """A contact brace whose put-on fails (here: two Newton iterations allowed) has no total
    force: the command still prints the failure, its diagnosis and exit code 4 (before, it
    ended with an internal error, exit 1, while printing the load line)."""
    out = tmp_path / "put_on"
    code = main(["run", str(CASES / "scoliosis.toml"), "--out", str(out), "--set", "tissue.n_tets=2000",
                 "--set", "solve.max_iterations=2", "--set", "sensitivity.enabled=false"])
    cap = capsys.readouterr()
    assert code == 4
    assert "FAILED after" in cap.out and "internal error" not in cap.err
    assert "put-on: the target total normal force 250 N was not reached" in cap.err
    assert "failed_state.npz" in cap.err
    res = json.loads((out / "result.json").read_text())
    assert res["solver"]["status"] == "failed" and "total_N" not in res["load"]


def test_converged_run_reports_status_and_history(tmp_path):
    r = et.run(et.load_case(CASES / "bone_pads.toml"), out_dir=tmp_path / "bp")
    s = json.loads((tmp_path / "bp" / "result.json").read_text())["solver"]
    assert s["status"] == "converged" and s["reason"] == "" and s["load_factor_reached"] == 1.0
    assert s["history"][-1]["load_factor"] == 1.0 and s["history"][-1]["residual"] <= 1e-9
    assert r.summary["cobb_deg"]["loaded"] > 0


@pytest.mark.parametrize("supports, words", [
    ({"T1": {"translation": [], "rotation": []}}, ["rotation about the x axis"]),
    ({"pelvis": {"translation": ["x", "z"], "rotation": ["y", "z"]}}, ["translation along y"]),
    ({"T1": {"translation": [], "rotation": []}, "pelvis": {"translation": [], "rotation": []}},
     ["6 rigid mode"]),
])
def test_free_rigid_modes_named(supports, words):
    """Named when the model is built (before the tissue is meshed) and, for a model built
    otherwise, when it is solved."""
    from dataclasses import replace

    with pytest.raises(CaseError) as e:
        et.build(case_from_dict({"supports": supports, "tissue": {"enabled": True, "n_tets": 2000}}))
    for w in words:
        assert w in str(e.value)
    from exutorso.model import _supports

    model = et.build(case_from_dict({}))
    bad = replace(model, supports=_supports(case_from_dict({"supports": supports}), model.bone_names))
    with pytest.raises(ValueError) as e:
        et.solve(bad)
    for w in words:
        assert w in str(e.value)


def test_default_supports_leave_no_rigid_mode():
    assert diagnosis.free_rigid_modes(et.build(case_from_dict({}))) == []


def test_tangent_modes_finds_the_negative_eigenvalue():
    import scipy.sparse as sp

    rng = np.random.default_rng(3)
    n = 800
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    w = np.linspace(1.0, 10.0, n)
    w[17] = -0.05
    K = sp.csr_matrix(Q @ np.diag(w) @ Q.T)
    got, V = diagnosis.tangent_modes(K, 1)
    assert got[0] == pytest.approx(-0.05, rel=1e-6)


# ----------------------------------------------------------------- safe outputs
def test_existing_run_refused_then_overwritten_whole(tmp_path, capsys):
    out = tmp_path / "r"
    args = ["run", str(CASES / "bone_pads.toml"), "--out", str(out), "--set", "load.options.total_N=50"]
    assert main(args) == 0
    (out / "stale.txt").write_text("from an older run")
    assert main(args) == 5
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "stale.txt").exists()
    assert main(args + ["--overwrite"]) == 0
    assert not (out / "stale.txt").exists() and (out / "result.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".r.lock", "r"]


def test_lock_refuses_a_second_writer(tmp_path):
    with RunDirectory(tmp_path / "x") as stage:
        (stage / "a").write_text("1")
        with pytest.raises(OutputError, match="another exutorso run"):
            RunDirectory(tmp_path / "x").__enter__()
        assert not (tmp_path / "x").exists()
    assert (tmp_path / "x" / "a").read_text() == "1"


def test_deleted_lock_file_cannot_mix_two_runs(tmp_path):
    """Deleting the lock file during a run lets a second run in; it must leave the first's
    staging folder alone, and the first must not publish over it."""
    second = ("import sys; from exutorso.rundir import RunDirectory\n"
              "with RunDirectory(sys.argv[1], overwrite=True) as st:\n"
              "    (st / 'who').write_text('second')\n")
    a = RunDirectory(tmp_path / "x")
    stage = a.__enter__()
    (stage / "who").write_text("first")
    (tmp_path / ".x.lock").unlink()
    r = subprocess.run([sys.executable, "-c", second, str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (stage / "who").read_text() == "first"  # the second run did not take it for a dead run's
    with pytest.raises(OutputError, match="lock file .* was deleted or replaced during this run"):
        a.__exit__(None, None, None)
    assert (tmp_path / "x" / "who").read_text() == "second"  # one whole result, not a mix
    assert (stage / "who").read_text() == "first"  # the first's result kept, unpublished


def test_error_inside_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with RunDirectory(tmp_path / "x") as stage:
            (stage / "result.json").write_text("{}")
            raise RuntimeError("boom")
    assert [p.name for p in tmp_path.iterdir()] == [".x.lock"]


def _wait_for(path: Path, timeout: float = 60.0) -> None:
    t0 = time.time()
    while not path.exists():
        if time.time() - t0 > timeout:
            raise TimeoutError(path)
        time.sleep(0.05)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_interrupted_run_leaves_nothing_and_says_so(tmp_path, sig, code):
    out = tmp_path / "r"
    p = subprocess.Popen(EXE + ["run", str(CASES / "bone_pads.toml"), "--out", str(out), "--set",
                                "solve.load_steps=400"], stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    _wait_for(tmp_path / ".r.lock")
    time.sleep(1.5)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert f"interrupted by {signal.Signals(sig).name}" in err and "nothing was written" in err
    assert "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".r.partial-*"))


def test_a_signal_inside_a_c_callback_is_silent_and_still_stops_the_run(capsys):
    """A signal that lands while C code calls back into Python (the mesh tools' R-tree
    queries do) cannot raise there; it must not print "Exception ignored ... Traceback",
    and the run must still stop on it."""
    import ctypes
    import ctypes.util

    from exutorso import rundir

    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    CMP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int))

    def cmp(a, b):
        os.kill(os.getpid(), signal.SIGTERM)  # delivered here, inside the callback
        return a[0] - b[0]

    arr = (ctypes.c_int * 3)(3, 1, 2)
    previous = rundir.install_signal_handlers()
    try:
        libc.qsort(arr, 3, ctypes.sizeof(ctypes.c_int), CMP(cmp))
        with pytest.raises(rundir.Interrupted):
            rundir.check_interrupted()
    finally:
        rundir.restore_signal_handlers(previous)
        rundir.interrupted["signal"] = ""
    assert "Traceback" not in capsys.readouterr().err


def test_concurrent_runs_do_not_mix(tmp_path):
    out = tmp_path / "r"
    cmd = EXE + ["run", str(CASES / "bone_pads.toml"), "--out", str(out)]
    a = subprocess.Popen(cmd + ["--set", "solve.load_steps=40"], stderr=subprocess.PIPE, text=True)
    _wait_for(tmp_path / ".r.lock")
    time.sleep(0.5)
    b = subprocess.run(cmd + ["--set", "load.options.total_N=10"], capture_output=True, text=True, timeout=120)
    a.communicate(timeout=300)
    assert a.returncode == 0
    assert b.returncode == 5 and "another exutorso run" in b.stderr
    res = json.loads((out / "result.json").read_text())
    assert res["resolved_case"]["solve"]["load_steps"] == 40 and res["load"]["total_N"] == 250.0


def test_bit_for_bit_reproducible(tmp_path, monkeypatch):
    monkeypatch.setenv("EXUTORSO_MESH_CACHE", "off")  # the mesher itself, twice
    case = load_case(CASES / "scoliosis_pads.toml", overrides=["tissue.n_tets=2000", "sensitivity.enabled=false"])
    et.run(case, out_dir=tmp_path / "a")
    et.run(case, out_dir=tmp_path / "b")
    for name in ("features.npz", "case.resolved.toml", "skin_forces.npz"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    def numbers(node):  # everything but the wall-clock times
        if isinstance(node, dict):
            return {k: numbers(v) for k, v in node.items() if not (k.startswith("timings") or k.endswith("_s"))}
        return node

    ra, rb = (numbers(json.loads((tmp_path / d / "result.json").read_text())) for d in "ab")
    assert json.dumps(ra, sort_keys=True) == json.dumps(rb, sort_keys=True)


@pytest.mark.skipif(linalg.available().get("pardiso") is not None, reason="needs PARDISO (pypardiso)")
def test_bit_for_bit_reproducible_with_threaded_pardiso(tmp_path):
    """Two processes with two MKL threads give byte-identical equilibria on a mesh big
    enough for PARDISO to split the factorisation over its threads (PARDISO's CNR mode,
    ``iparm[33]``; without it two such runs at 5k tets differed from Newton iteration 3 on)."""
    script = (
        "import hashlib, numpy as np, exutorso as et\n"
        f"case = et.load_case({str(CASES / 'scoliosis_pads.toml')!r}, overrides=['tissue.n_tets=5000', "
        "'sensitivity.enabled=false'])\n"
        "eq = et.solve(et.build(case))\n"
        "assert eq.converged\n"
        "print(hashlib.sha256(np.ascontiguousarray(eq.q).tobytes()).hexdigest(), eq.newton_iterations)\n")
    env = {**os.environ, "MKL_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for _ in range(2)]  # at once: they also compete for the cores
    out = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, out):
        assert p.returncode == 0, err[-2000:]
    assert out[0][0].split()[0] == out[1][0].split()[0], [o for o, _ in out]


# ----------------------------------------------------------------- properties
KEY = st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True)
SCALAR = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False, width=64),
                   st.booleans(), st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")),
                                          max_size=12))


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(KEY, SCALAR, min_size=1, max_size=4))
def test_plugin_options_round_trip_through_toml(opts):
    """Any scalar plugin options survive dumps_toml -> tomllib unchanged."""
    import tomllib

    data = {"subject": {"options": opts}}
    assert tomllib.loads(dumps_toml(data)) == data


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 100.0), st.sampled_from(["kv_gamma", "kr_x", "ks_beta", "mu", "lambda"]),
       st.integers(1, 50), st.floats(0.0, 5000.0))
def test_override_syntax_sets_values(ratio, name, steps, total):
    case = case_from_dict({}, overrides={f"params.{name}": ratio, "solve.load_steps": steps,
                                         "load.options.total_N": total})
    assert case.data["params"][name] == ratio and case.data["solve"]["load_steps"] == steps
    again = case_from_dict({}, overrides=None).with_overrides(
        [f"params.{name}={ratio!r}", f"solve.load_steps={steps}", f"load.options.total_N={total!r}"])
    assert again.data == case.data


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=30))
def test_override_garbage_is_a_case_error(text):
    """Any string as an override either applies or raises CaseError, never anything else."""
    try:
        case_from_dict({}).with_overrides([text])
    except CaseError:
        pass


@settings(max_examples=40, deadline=None)
@given(st.dictionaries(KEY, st.integers(0, 3), min_size=1, max_size=3))
def test_unknown_keys_always_refused(extra):
    extra = {k: v for k, v in extra.items() if k not in ("name", "description", "base_dir", "subject", "joints",
                                                          "tissue", "params", "supports", "load", "solve",
                                                          "sensitivity", "output")}
    if not extra:
        return
    with pytest.raises(CaseError, match="unknown key"):
        case_from_dict(extra)


NUMBER = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**9, 10**9))
ANY_VALUE = st.one_of(NUMBER, st.booleans(), st.text(max_size=8), st.lists(st.integers(0, 9), max_size=3))


@settings(max_examples=60, deadline=None)
@given(young=NUMBER, poisson=NUMBER, n_tets=ANY_VALUE, steps=ANY_VALUE, ratio=NUMBER)
def test_case_file_parser_accepts_or_names_the_key(tmp_path_factory, young, poisson, n_tets, steps, ratio):
    """A case file with any values of these keys is either accepted with exactly those
    values or refused with a CaseError naming the file and the key (never another error)."""
    import math
    import tomllib

    data = {"tissue": {"young_pa": young, "poisson": poisson, "n_tets": n_tets}, "solve": {"load_steps": steps},
            "params": {"kv_gamma": ratio}}
    try:
        text = dumps_toml(data)
        tomllib.loads(text)
    except (ValueError, TypeError):  # a value TOML cannot hold (e.g. an integer beyond 64 bits)
        return
    path = tmp_path_factory.mktemp("case") / "c.toml"
    path.write_text(text)
    try:
        case = load_case(path)
    except CaseError as e:
        assert str(path) in str(e)
        assert any(k in str(e) for k in ("young_pa", "poisson", "n_tets", "load_steps", "kv_gamma", "memory",
                                           "GiB")), str(e)
        return
    t = case.data["tissue"]
    assert t["young_pa"] == young and t["poisson"] == poisson and t["n_tets"] == n_tets
    assert case.data["solve"]["load_steps"] == steps and case.data["params"]["kv_gamma"] == ratio
    assert young > 0 and -1 < poisson < 0.5 and math.isfinite(ratio) and ratio > 0


@settings(max_examples=50, deadline=None)
@given(name=st.sampled_from(["kv_gamma", "mu", "lambda", "kv_gama", "load.options.total_N", "tissue.young_pa",
                             "nonsense.key"]),
       lo=NUMBER, hi=NUMBER, n=st.integers(-3, 70), method=st.sampled_from(["sobol", "latin", "morris", "mc"]))
def test_study_file_accepts_or_names_the_key(tmp_path_factory, name, lo, hi, n, method):
    """A sample study file with any bounds, size and method is either accepted with those
    bounds (low < high, ratios > 0) or refused with a StudyError naming the file (never
    another error)."""
    import tomllib

    from exutorso.study.spec import StudyError, load_study

    raw = {"base": str(CASES / "bone_pads.toml"), "plan": {"kind": "sample", "method": method, "n": n,
                                                              "params": {name: [lo, hi]}}}
    try:
        text = dumps_toml(raw)
        tomllib.loads(text)
    except (ValueError, TypeError):
        return
    path = tmp_path_factory.mktemp("study") / "s.toml"
    path.write_text(text)
    try:
        study = load_study(path)
    except StudyError as e:
        assert str(path) in str(e)
        return
    b = study.plan["params"][name]["bounds"]
    assert b == [float(lo), float(hi)] and lo < hi and n >= 2
    assert "." in name or lo > 0
    assert method in ("sobol", "latin", "morris") and (method != "sobol" or n & (n - 1) == 0)


def test_memory_estimate_refuses_and_suggests():
    with pytest.raises(ValueError, match="at most about"):
        validation.check_memory(10**7, "c.toml", available_mib=4096)
    validation.check_memory(20000, "c.toml", available_mib=4096)


def test_adaptive_load_stepping_recovers_and_says_so(tmp_path, capsys):
    """The brace in one load step fails, reduced steps converge, and the run says that it
    recovered."""
    out = tmp_path / "r"
    assert main(["run", str(CASES / "bone_pads.toml"), "--out", str(out), "--set", "solve.load_steps=1"]) == 0
    s = json.loads((out / "result.json").read_text())["solver"]
    assert s["status"] == "converged" and s["adaptive_recoveries"] > 0 and s["load_factor_reached"] == 1.0
    assert "reduced load step(s) recovered" in capsys.readouterr().out


def test_benchmark_refuses_a_size_the_case_refuses(tmp_path):
    """``benchmarks/run.py`` checks every size against the case before a worker starts: a
    size below the case's minimum ends with exit 2 naming it, and no result file is written."""
    out = tmp_path / "latest.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--sizes", "10", "--quick", "--out",
                        str(out)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert "--sizes 10" in r.stderr and "tissue.n_tets = 10 is too small" in r.stderr
    assert not out.exists() and not out.with_suffix(".failed.json").exists()


def test_a_linear_algebra_failure_inside_is_internal_not_bad_input(monkeypatch, capsys):
    """numpy's LinAlgError is a ValueError, but a singular solve inside the code is not bad
    input: exit 1 (internal), with the error's type and the run stage, not exit 2 with a
    bare "Singular matrix" (what a 384k-tet mesher failure printed)."""
    import exutorso.pipeline as api

    def broken(*a, **k):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(api, "build_model", broken)
    code = main(["run", str(CASES / "bone_pads.toml"), "--out", "/nonexistent/never"])
    err = capsys.readouterr().err
    assert code == 1
    assert "internal error LinAlgError while building the model: Singular matrix" in err


@pytest.mark.parametrize("argv", [["--verbose", "run", "{case}", "--out", "{out}"],
                                  ["run", "{case}", "--out", "{out}", "--verbose"]])
def test_verbose_before_or_after_the_command_shows_the_traceback(argv, tmp_path, capsys):
    """``exutorso --verbose run ...`` and ``exutorso run ... --verbose`` both show the
    traceback of an error (the subcommand's own flag no longer overrides the first)."""
    args = [a.format(case=tmp_path / "missing.toml", out=tmp_path / "out") for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "missing.toml does not exist" in err


def test_a_closed_pipe_is_not_an_error():
    """``exutorso plugins --json | head -c 10``: the reader leaves early; the command stops
    quietly with 141 (128 + SIGPIPE), no "internal error". The reader here is gone before
    the command writes (it needs a second to start), so its one large write (about 68 kB, in
    the command, not at exit) meets a closed pipe whatever the pipe's buffer."""
    exe = str(Path(sys.executable).parent / "exutorso")
    r, w = os.pipe()
    p = subprocess.Popen([exe, "plugins", "--json"], stdout=w, stderr=subprocess.PIPE)
    os.close(w)
    os.close(r)
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(timeout=60) == 141, err
    assert "internal error" not in err and "Traceback" not in err
