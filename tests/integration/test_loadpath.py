"""The load-path monitor (limit-point / hopeless-path predictor, exutorso.solvers.loadpath), the
inertia of the linear solvers' factorisations and the lowest tangent mode, on problems
with known answers; and on the pad torso, a hopeless load stopped early."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from exutorso.solvers import diagnosis, linalg, loadpath
from exutorso.cli import main

CASES = Path(__file__).resolve().parents[2] / "cases"


class Spring:
    """One degree of freedom, ``r(u, t) = t P - f(u)``: a softening spring
    ``f = k u (1 - u / (2 u_c))`` has its limit point at ``u_c``, load ``P* = k u_c / 2``;
    a stiffening one ``f = k (u + u^3 / u_c^2)`` has none."""

    def __init__(self, P, k=100.0, u_c=0.1, soft=True):
        self.P, self.k, self.u_c, self.soft = P, k, u_c, soft

    def stiffness(self, u):
        return self.k * (1 - u / self.u_c) if self.soft else self.k * (1 + 3 * u**2 / self.u_c**2)

    def equilibrium(self, t):
        if self.soft:  # the stable root
            a = self.k / (2 * self.u_c)
            disc = self.k**2 - 4 * a * t * self.P
            return None if disc < 0 else (self.k - np.sqrt(disc)) / (2 * a)
        return float(np.roots([self.k / self.u_c**2, 0.0, self.k, -t * self.P])[-1].real)

    def probe(self, u, t, state):
        K = sp.csr_matrix([[self.stiffness(u)]])
        return loadpath.stiffness_probe(K, np.array([self.P]), lambda A: linalg.factorize(A, "dense"))


def test_stiffness_probe_of_a_spring():
    s = Spring(P=10.0)
    p = s.probe(0.05, 0.5, None)
    assert p["k"] == pytest.approx(s.stiffness(0.05)) and p["negative"] == 0
    assert s.probe(0.12, 0.5, None)["negative"] == 1 and s.probe(0.12, 0.5, None)["work"] < 0


def _walk(s, mon, max_attempts):
    """Adaptive load stepping of the spring ``s`` watched by ``mon``: a failed attempt cuts the
    step by 4 and asks for the verdict, an accepted one doubles it (up to 0.5). Returns the
    verdict, the attempts, and the last accepted load factor and the next increment."""
    t_done, dt = 0.0, 0.5
    verdict, attempts = None, 0
    while verdict is None and attempts < max_attempts:
        attempts += 1
        t = t_done + dt
        u = s.equilibrium(t)
        if u is None:  # no equilibrium: the attempt fails, the step is cut
            dt *= 0.25
            verdict = mon.verdict(s.equilibrium(t_done), t_done, t, dt)
        else:
            verdict = mon.accepted(u, t, dt)
            t_done, dt = t, min(0.5, 2 * dt)
    return verdict, attempts, t_done, dt


def test_limit_point_far_below_the_load_is_predicted():
    """A spring whose limit load is 1/4 of the load asked for: the monitor, started at the
    first failure, predicts the limit from the falling stiffness and stops the path."""
    s = Spring(P=20.0)  # limit at t* = 5 / 20 = 0.25
    mon = loadpath.LoadPathMonitor(s.probe)
    mon.start(0.0, 0.0)
    verdict, attempts, t_done, dt = _walk(s, mon, 40)
    assert verdict is not None and verdict[0] == "limit_point", verdict
    assert attempts <= 8
    star = mon.predicted_limit()
    assert star is not None and 0.2 < star < 0.3 and t_done < 0.25


def test_without_a_dead_load_only_the_inertia_and_progress_rules_stop_the_path():
    """``dead_load = False`` (the brace put-on): the falling stiffness that stops the dead-load
    path above within 8 attempts predicts nothing; the path is cut until it makes no
    progress (``stagnation``), and an unstable equilibrium still stops it as a limit point."""
    s = Spring(P=20.0)
    mon = loadpath.LoadPathMonitor(s.probe, dead_load=False)
    mon.start(0.0, 0.0)
    verdict, attempts, t_done, dt = _walk(s, mon, 200)
    assert verdict is not None and verdict[0] == "stagnation", verdict
    assert attempts > 8 and mon.limit(t_done, t_done + dt) is None
    assert mon.predicted_limit() is not None           # the extrapolation exists, but is not used
    unstable = loadpath.LoadPathMonitor(s.probe, dead_load=False, always=True)
    unstable.start(0.0, 0.0)
    got = unstable.accepted(0.12, 0.2, 0.1)             # past the limit: a negative eigenvalue
    assert got is not None and got[0] == "limit_point" and "1 negative eigenvalue" in got[1]


def test_a_stiffening_path_is_never_stopped_by_the_stiffness_rules():
    s = Spring(P=20.0, soft=False)
    mon = loadpath.LoadPathMonitor(s.probe, always=True)
    mon.start(0.0, 0.0)
    for t in (0.25, 0.5, 0.75, 1.0):
        assert mon.accepted(s.equilibrium(t), t, 0.25) is None
    assert mon.limit(1.0, 1.0) is None and mon.predicted_limit() is None
    assert mon.points[-1]["stiffness_ratio"] > 1


def test_an_unstable_equilibrium_stops_the_path():
    s = Spring(P=10.0)
    mon = loadpath.LoadPathMonitor(s.probe, always=True)
    mon.start(0.0, 0.0)
    got = mon.accepted(0.15, 0.2, 0.1)  # past u_c: the spring's tangent is negative
    assert got is not None and got[0] == "limit_point" and "1 negative eigenvalue" in got[1]


def test_no_progress_is_stagnation():
    """Failures that shrink the step below MIN_STEP without a falling stiffness."""
    s = Spring(P=1.0, soft=False)
    mon = loadpath.LoadPathMonitor(s.probe)
    mon.start(0.0, 0.0)
    got = mon.verdict(0.0, 0.0, 0.01, loadpath.MIN_STEP / 2)
    assert got is not None and got[0] == "stagnation"


@pytest.mark.parametrize("solver", ["pardiso", "cholmod", "dense"])
def test_factorisations_report_the_inertia(solver):
    if linalg.why_unavailable(solver):
        pytest.skip(linalg.why_unavailable(solver))
    rng = np.random.default_rng(1)
    n = 60
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    w = np.linspace(1.0, 5.0, n)
    K = sp.csr_matrix(Q @ np.diag(w) @ Q.T)
    assert linalg.factorize(K, solver).info["inertia"] == {"positive": n, "negative": 0}
    if solver == "cholmod":
        return  # (an indefinite matrix falls through to another solver)
    w[:3] = [-2.0, -1.0, -0.5]
    F = linalg.factorize(sp.csr_matrix(Q @ np.diag(w) @ Q.T), solver)
    assert F.info["inertia"] == {"positive": n - 3, "negative": 3}


@pytest.mark.parametrize("precision", ["double", "single"])
def test_pardiso_tries_cholesky_first_and_keeps_to_ldlt_after_an_indefinite_matrix(precision):
    """PARDISO factorises a positive definite matrix by Cholesky (its success is the
    inertia), an indefinite one by L D L^T; a Solver that met an indefinite matrix stays
    with L D L^T for the next (positive definite) one, which it still solves right."""
    if linalg.why_unavailable("pardiso"):
        pytest.skip(linalg.why_unavailable("pardiso"))
    rng = np.random.default_rng(3)
    n = 80
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    w = np.linspace(1.0, 5.0, n)
    Kp = sp.csr_matrix(Q @ np.diag(w) @ Q.T)
    w_neg = w.copy()
    w_neg[:2] = [-3.0, -0.7]
    Kn = sp.csr_matrix(Q @ np.diag(w_neg) @ Q.T)
    b = rng.standard_normal(n)
    tol = 1e-10 if precision == "double" else 1e-4
    S = linalg.Solver("pardiso", precision)
    F = S.factorize(Kp)
    assert F.info["factor_type"] == "LL^T" and F.info["inertia"] == {"positive": n, "negative": 0}
    assert np.linalg.norm(Kp @ F.solve(b) - b) < tol * np.linalg.norm(b)
    F = S.factorize(Kn)
    assert F.info["factor_type"] == "LDL^T" and F.info["inertia"] == {"positive": n - 2, "negative": 2}
    assert np.linalg.norm(Kn @ F.solve(b) - b) < tol * np.linalg.norm(b)
    F = S.factorize(Kp)  # the solver remembers: no second failed Cholesky
    assert F.info["factor_type"] == "LDL^T" and F.info["inertia"] == {"positive": n, "negative": 0}
    assert F.info["reused_analysis"]
    assert np.linalg.norm(Kp @ F.solve(b) - b) < tol * np.linalg.norm(b)
    S.close()
    # one-shot factorisations decide afresh
    assert linalg.factorize(Kp, "pardiso").info["factor_type"] == "LL^T"
    assert linalg.factorize(Kn, "pardiso").info["factor_type"] == "LDL^T"


def test_lowest_mode_finds_a_negative_eigenvalue_far_from_zero():
    """A tangent with a small positive eigenvalue and a negative one further from zero: the
    nearest-zero search finds the positive one; the inertia tells, and the search goes on."""
    if linalg.why_unavailable("pardiso"):
        pytest.skip("needs PARDISO's inertia")
    rng = np.random.default_rng(2)
    n = 700
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    w = np.linspace(1.0, 10.0, n)
    w[5], w[9] = 0.02, -0.8
    K = sp.csr_matrix(Q @ np.diag(w) @ Q.T)
    near, _ = diagnosis.tangent_modes(K, 1)
    assert near[0] == pytest.approx(0.02, rel=1e-6)
    low, v, neg = diagnosis.lowest_mode(K)
    assert low == pytest.approx(-0.8, rel=1e-6) and neg == 1


def test_hopeless_load_path_stops_early(tmp_path, capsys):
    """The pad torso (3000 tets) under 5000 N, 20 times the shipped load: its stiffness along
    the load falls to a few percent near 350 N. The path is stopped as a limit point (the
    stiffness gone, or a step that lands beyond the limit on an unstable equilibrium)
    in well under 150 Newton iterations (without the monitor it walks on for hundreds and
    ends on an unstable branch), with the stiffness history, and no loaded results."""
    out = tmp_path / "r"
    code = main(["run", str(CASES / "scoliosis_pads.toml"), "--out", str(out), "--set", "tissue.n_tets=3000",
                 "--set", "load.options.total_N=5000", "--set", "sensitivity.enabled=false"])
    err = capsys.readouterr().err
    assert code == 4
    s = json.loads((out / "result.json").read_text())["solver"]
    assert s["status"] == "failed" and s["reason"] == "limit_point", s["message"]
    assert s["newton_iterations"] < 150 and s["load_factor_reached"] < 0.2
    path = s["load_path"]
    pts = path["points"]
    assert pts[0]["stiffness_ratio"] == 1.0 and pts[0]["negative"] == 0 and path["failed_attempts"]
    # a limit point by either documented criterion: the stiffness along the load has fallen
    # (no unstable equilibrium on the way), or a load step landed on an unstable equilibrium
    # beyond the limit (a negative eigenvalue of the tangent)
    by_stiffness = min(p["stiffness_ratio"] for p in pts) < 0.2 and all(p["negative"] == 0 for p in pts)
    by_inertia = pts[-1]["negative"] >= 1 and all(p["negative"] == 0 for p in pts[:-1])
    assert by_stiffness or by_inertia, pts
    assert not (out / "features.npz").exists() and (out / "failed_state.npz").exists()
    for w in ("limit_point", "stiffness along the load", "load factor reached", "load steps that failed"):
        assert w in err


def _spring_path(s, ts, unstable_from):
    """Equilibria of the softening spring at the load factors ``ts``: on the stable branch
    below ``unstable_from``, on the unstable one (``u > u_c``, where Newton converges as
    readily) from there on."""
    a = s.k / (2 * s.u_c)
    path = []
    for t in ts:
        root = np.sqrt(s.k**2 - 4 * a * t * s.P)
        u = (s.k - root) / (2 * a) if t < unstable_from else (s.k + root) / (2 * a)
        path.append((u, t, None))
    return path


def test_final_check_finds_where_a_converged_path_lost_stability():
    """A path whose every load step converged, on the unstable branch from load factor 0.6
    on: the check of the end point finds it unstable, and bisection over the accepted
    equilibria finds the last stable one (0.5) in log2 factorisations."""
    s = Spring(P=4.0)  # limit at t* = 5 / 4 > 1: both branches exist on the whole path
    ts = [0.1 * k for k in range(1, 11)]
    path = _spring_path(s, ts, unstable_from=0.55)
    calls = []

    def count_negative(u, t, state):
        calls.append(t)
        return int(s.stiffness(u) < 0), "dense"

    mon = loadpath.LoadPathMonitor(s.probe)
    mon.start(0.0, 0.0)
    rec, stable = loadpath.final_stability(path, mon, count_negative)
    assert stable is not None and stable[1] == pytest.approx(0.5)
    assert rec["negative_eigenvalues"] == 1 and rec["last_stable_load_factor"] == pytest.approx(0.5)
    assert "not stable" in rec["message"] and "0.5" in rec["message"] and "before load factor 0.6" in rec["message"]
    assert calls[0] == 1.0 and len(calls) <= 1 + int(np.ceil(np.log2(len(ts) + 1)))


def test_final_check_of_a_stable_path_and_of_one_unstable_from_the_start():
    s = Spring(P=4.0)
    ts = [0.25, 0.5, 0.75, 1.0]
    mon = loadpath.LoadPathMonitor(s.probe)
    mon.start(0.0, 0.0)
    count = lambda u, t, state: (int(s.stiffness(u) < 0), "dense")  # noqa: E731
    rec, stable = loadpath.final_stability(_spring_path(s, ts, unstable_from=2.0), mon, count)
    assert stable is None and rec["negative_eigenvalues"] == 0 and "message" not in rec
    rec, stable = loadpath.final_stability(_spring_path(s, ts, unstable_from=0.0), mon, count)
    assert stable == mon.first and rec["last_stable_load_factor"] == 0.0 and "from the start" in rec["message"]
    # no inertia known (a solver without it): nothing is claimed, the path stands
    rec, stable = loadpath.final_stability(_spring_path(s, ts, unstable_from=0.0), mon, lambda *a: (None, "superlu"))
    assert stable is None and rec["negative_eigenvalues"] is None


def test_final_check_reuses_the_monitors_probe_of_the_end_point():
    s = Spring(P=4.0)
    mon = loadpath.LoadPathMonitor(s.probe, always=True)
    mon.start(0.0, 0.0)
    path = _spring_path(s, [0.5, 1.0], unstable_from=2.0)
    for u, t, _ in path:
        mon.accepted(u, t, 0.5)

    def count_negative(u, t, state):
        raise AssertionError("the end point was probed already")

    rec, stable = loadpath.final_stability(path, mon, count_negative)
    assert stable is None and rec["checked_by"] == "load-path monitor"


def test_a_warm_start_onto_an_unstable_equilibrium_is_not_a_result():
    """The pad torso (3000 tets) warm-started from its 250 N equilibrium straight to 1000 N
    (as a study sample or a design step is solved). Its path is stable up to a bifurcation
    between load factor 0.61 and 0.63 (610-630 N: 32 equal load steps from rest find a first
    negative tangent eigenvalue there, with either line search; the stiffness along the load
    falls to 6.5 % of its initial value near 375 N and recovers). With the residual rule,
    Newton either converged in one step onto an unstable equilibrium (the final check refused
    it) or failed near 375 N, where the monitor's fold extrapolation stopped it; with the
    energy line search (the default) the adaptive steps follow the path through 375 N and
    the monitor stops it at the first unstable equilibrium. With the check off the
    one-step solve is reported as converged. Either way the run is not a result, and it
    stops at a stable equilibrium before the bifurcation. At the shipped load
    the check passes, and the linearisation reuses the tangent it assembled: S is the same
    as without the check."""
    from dataclasses import replace

    import exutorso as et
    from exutorso import pipeline as api
    from exutorso.solvers.equilibrium import SolveSettings

    base = et.load_case(CASES / "scoliosis_pads.toml", overrides=["tissue.n_tets=3000"])
    m = api.build(base)
    eq0 = api.solve(m)
    fs = eq0.engine["final_stability"]
    assert eq0.converged and fs["load_factor"] == 1.0
    if linalg.why_unavailable("pardiso"):
        pytest.skip("needs PARDISO's inertia")
    assert fs["negative_eigenvalues"] == 0 and fs["checked_by"] == "pardiso"
    S_checked = api.sensitivities(m, eq0)["S"].S
    m_off = api.build(base.with_overrides({"solve.options.path_monitor": "off"}))
    eq_off = api.solve(m_off)
    assert "final_stability" not in eq_off.engine
    S_off = api.sensitivities(m_off, eq_off)["S"].S
    assert np.abs(S_checked - S_off).max() <= 1e-8 * np.abs(S_off).max()

    for pm, converged in (("auto", False), ("off", True)):
        c = base.with_overrides({"load.options.total_N": 1000.0, "solve.options.path_monitor": pm})
        m2 = api.build(c)
        eq = api.engine_of(m2).solve(m2, replace(SolveSettings.from_case(c), q0=eq0.q, load_steps=1))
        assert eq.converged is converged, eq.engine["message"]
        if not converged:
            e = eq.engine
            assert e["reason"] == "limit_point"
            if "final_stability" in e:  # the step converged, onto the unstable branch: the final check
                assert e["final_stability"]["negative_eigenvalues"] >= 1
                assert "not stable" in e["message"] and "negative eigenvalue" in e["message"]
                assert e["load_factor"] == e["final_stability"]["last_stable_load_factor"]
            else:  # the step failed: the monitor stops the adaptive steps (at an unstable point, or predicted)
                assert "not stable" in e["message"] or e["load_path"]["predicted_limit"] < 0.63
            # either way the run stops at a stable equilibrium, before the bifurcation (610-630 N)
            assert e["load_factor"] <= 0.63


@pytest.mark.parametrize("concave", [True, False])
def test_a_stiffness_falling_ever_faster_bounds_the_limit(concave):
    """No progress after failed steps while the stiffness along the load is still 0.6-0.8:
    when ``S_p^2`` falls ever faster (concave in t: the chord extrapolation is an upper bound
    of the limit load) the path is a limit point at or below the prediction; when it falls at
    a steady rate (the fold law, the prediction no bound) it stays ``stagnation``."""
    t_star = 0.1

    def probe(q, t, state):
        S2 = 1.0 - (t / t_star) ** 2 if concave else 1.0 - t / (0.16 if t > 0 else 1.0)
        return {"k": 100.0 * np.sqrt(S2), "work": 1.0, "negative": 0, "direction_norm": 1.0}

    mon = loadpath.LoadPathMonitor(probe)
    mon.start(0.0, 0.0)
    t_done, verdict = 0.0, None
    for t_next in (0.02, 0.035, 0.045, 0.05, 0.055, 0.057):
        verdict = mon.verdict(None, t_done, t_next + 0.01, 0.01)  # the step beyond fails
        if verdict is not None:
            break
        assert mon.accepted(None, t_next, t_next - t_done) is None  # a smaller step converges
        t_done = t_next
    assert verdict is not None
    S = mon.points[-1]["stiffness_ratio"]
    assert S > loadpath.S_FALLING  # the rule for a stiffness already low does not apply
    if concave:
        assert verdict[0] == "limit_point" and "at the latest" in verdict[1]
        assert mon.limit_is_bound() and t_done < mon.predicted_limit() <= loadpath.FAR_LIMIT
    else:
        assert verdict[0] == "stagnation" and not mon.limit_is_bound()
