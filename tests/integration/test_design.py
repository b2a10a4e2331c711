"""Brace design by adjoint gradients (exutorso/design/): the [design] table, the adjoint
gradients against central differences of full solves (pads and contact brace, every
objective, constraint measure and variable kind), the optimiser, and the re-run of the
optimised case."""

from __future__ import annotations

import json

import numpy as np
import pytest

import exutorso as et
from exutorso.case import CaseError
from exutorso.design import DEFAULT_PRESSURE_LIMIT_KPA, spec_of
from exutorso.design.measures import ks, spine_reference, spine_values
from exutorso.design.problem import Point, Problem, fd_check

PADS = ["tissue.n_tets=2500", "sensitivity.enabled=false", "output.report=false"]
MEASURES = ["cobb", "cobb_fixed_ends", "apical_rotation", "kyphosis", "lordosis", "score", "sagittal", "total_force", "pressure_ks",
            "patch_pressure_ks"]


# ------------------------------------------------------------------ the [design] table
@pytest.mark.parametrize("override, words", [
    ("design.objectve=cobb", ["design.objectve", "objective"]),
    ("design.objective=flat", ["design.objective", "'cobb'", "'score'"]),
    ("design.budget_N=-1.0", ["design.budget_N", "> 0"]),
    ("design.pressure_patch_cm2=0.0", ["design.pressure_patch_cm2", "> 0"]),
    ("design.pressure_patch_cm2='big'", ["design.pressure_patch_cm2", "'big'"]),
    ("design.variables.main_depth_m=[0.01, 0.02]", ["main_depth_m", "three_point_brace", "valid"]),
    ("design.variables.main_offset=[1.0, -1.0]", ["main_offset", "lower < upper"]),
    ("design.weights.twist=1.0", ["design.weights.twist", "cobb"]),
    ("design.method=nelder", ["design.method", "SLSQP"]),
])
def test_bad_design_table_is_refused_with_the_key(override, words):
    with pytest.raises(CaseError) as err:
        et.load_case("cases/scoliosis_pads.toml", overrides=[override])
    msg = str(err.value)
    assert "scoliosis_pads.toml" in msg
    for w in words:
        assert w in msg


def test_design_needs_a_brace_scenario():
    with pytest.raises(CaseError, match="brace load scenario"):
        et.load_case("cases/bone_pads.toml", overrides=["design.objective=cobb"])


def test_defaults_without_a_design_table():
    case = et.load_case("cases/scoliosis.toml")
    assert case.data["design"] == {}
    spec = spec_of(case)
    assert spec["objective"] == "cobb" and spec["budget_N"] == 250.0
    assert spec["pressure_limit_kPa"] == DEFAULT_PRESSURE_LIMIT_KPA == 30.0


def test_list_element_override():
    case = et.load_case("cases/scoliosis_pads.toml", overrides=["load.options.ratio[1]=1.5"])
    assert case.data["load"]["options"]["ratio"] == [2.0, 1.5, 1.0]
    with pytest.raises(CaseError, match="element 5"):
        et.load_case("cases/scoliosis_pads.toml", overrides=["load.options.ratio[5]=1.5"])


def test_ks_bounds_the_maximum():
    p = np.array([1.0, 3.0, 2.9, 0.0])
    k, w = ks(p, 2.0)
    assert p.max() <= k <= p.max() + np.log(len(p)) / 2.0
    assert w.sum() == pytest.approx(1.0) and np.argmax(w) == 1


# ------------------------------------------------------------------ pads: adjoint vs FD
@pytest.fixture(scope="module")
def pads_point():
    variables = {"main_offset": [-2.0, 2.0], "upper_level": [1.0, 5.0], "main_angle_deg": [-10.0, 50.0],
                 "main_size_m[0]": [0.08, 0.2], "ratio[1]": [0.3, 3.0], "total_N": [50.0, 300.0]}
    case = et.load_case("cases/scoliosis_pads.toml", overrides=PADS + [
        f'design.variables={json.dumps(variables)}'.replace(":", " =").replace('"', "'")])
    model = et.build(case)
    eq = et.solve(model)
    P = Problem(case, model, eq)
    vals, grads = P.gradients(P.x0, model, eq, MEASURES)
    return P, Point(P.x0, model, eq, vals, grads)


def test_rest_reference_is_the_rest_state(pads_point):
    P, _ = pads_point
    ref = P.ref
    assert (ref["upper_end"], ref["lower_end"], ref["apex"]) == ("T5", "T12", "T9")
    assert ref["rest"]["cobb_fixed_ends"] == pytest.approx(32.0, abs=1e-6)  # the subject's rest Cobb angle
    # the soft maximum lies above the largest pair's angle, by at most log(n_pairs) / rho
    assert 32.0 < ref["rest"]["cobb"] <= 32.0 + np.log(136) / P.spec["cobb_rho_per_deg"]
    v = spine_values(P.model0, np.zeros((P.model0.n_bones, 3)), ref)
    assert all(np.real(v[k]) > 0 for k in v)  # signed positive at rest


def test_a_pad_design_is_solved_from_rest_whatever_the_warm_start(pads_point):
    """The pads (dead loads) are solved along their load path from rest, as `exutorso run`
    solves the designed case: a warm start from another design's equilibrium is not used
    (from one, the torso can settle on another equilibrium branch: on scoliosis_pads an
    optimiser warm-started from design to design reported 18.1 deg that re-ran at 42.0)."""
    P, pt = pads_point
    x = np.array(P.x0, float)
    x[2] = x[2] + 0.2 * P.variables[2].span  # (another design: the main pad turned)
    _, cold = P.solve(x)
    _, warm = P.solve(x, warm=pt)
    assert cold.converged and warm.converged
    assert np.array_equal(np.asarray(cold.q), np.asarray(warm.q))
    assert warm.newton_iterations == cold.newton_iterations


def test_pads_adjoint_gradients_match_fd_of_the_full_solve(pads_point):
    """Every measure (objectives and constraints) against every variable kind of the pads:
    level, offset, angle, size, force share, total force."""
    P, pt = pads_point
    assert {v.kind for v in P.variables} == {"level", "angle", "size", "share", "force"}
    fd = fd_check(P, pt, MEASURES)
    assert fd["passed"], {n: {k: r["rel_error"] for k, r in rows.items()} for n, rows in fd["measures"].items()}
    for n in MEASURES:
        if n == "total_force":
            continue
        # non-trivial: the measure moves with the pads
        assert max(abs(r["fd"]) for r in fd["measures"][n].values()) > 1e-3
        for r in fd["measures"][n].values():
            assert r["rel_error"] < 5e-3
    assert fd["measures"]["total_force"]["total_N"]["adjoint"] == pytest.approx(1.0)


def test_lenke5_pads_follow_the_lumbar_curve_and_their_gradients_match_fd():
    """The thoracolumbar subject: the default design puts the main pad at the lumbar curve's
    apex and the counter pads from its end vertebrae (T8, level 18); the design starts there,
    with the lower pad's bounds at the top of the pelvis, and the adjoint matches FD for the
    main pad's offset and the lower pad's level (on its upper bound)."""
    case = et.load_case("cases/lenke5_pads.toml", overrides=PADS)
    model = et.build(case)
    eq = et.solve(model)
    P = Problem(case, model, eq)
    assert (P.ref["upper_end"], P.ref["lower_end"]) == ("T10", "L3")
    assert sorted(P.names) == sorted(["main_offset", "main_angle_deg", "upper_level", "lower_level", "ratio[1]", "total_N"])
    var = {v.name: v for v in P.variables}
    assert (var["upper_level"].start, var["upper_level"].lower, var["upper_level"].upper) == (8.0, 6.0, 10.0)
    assert (var["lower_level"].start, var["lower_level"].lower, var["lower_level"].upper) == (18.0, 16.0, 18.0)
    pads = {p["pad"]: p for p in model.loads.info["pads"]}
    assert pads["main"]["side"] == "left" and pads["main"]["level"] >= 12.0
    names = ["cobb", "apical_rotation", "pressure_ks", "patch_pressure_ks"]
    vals, grads = P.gradients(P.x0, model, eq, names)
    fd = fd_check(P, Point(P.x0, model, eq, vals, grads), names, which=[P.names.index("main_offset"),
                                                                       P.names.index("lower_level")])
    assert fd["passed"], {n: {k: r["rel_error"] for k, r in rows.items()} for n, rows in fd["measures"].items()}
    assert max(abs(r["fd"]) for r in fd["measures"]["cobb"].values()) > 1e-3


# ------------------------------------------------------------------ contact brace: adjoint vs FD
CONTACT = ["tissue.n_tets=2500", "sensitivity.enabled=false", "output.report=false", "load.options.adjust=none",
           "load.options.strap_tension_N=65.0"]
CONTACT_VARS = {"main_offset": [-2.0, 2.0], "main_angle_deg": [-10.0, 50.0], "main_depth_m": [0.005, 0.045],
                "main_size_m[1]": [0.08, 0.22], "upper_level": [3.0, 6.0], "strap_tension_N": [10.0, 300.0]}


def _contact_point(friction, variables=CONTACT_VARS, extra=()):
    from exutorso.design.problem import prepared_case

    text = "{" + ", ".join(f"'{k}' = {v}" for k, v in variables.items()) + "}"
    case = et.load_case("cases/scoliosis.toml", overrides=CONTACT + [f"load.options.friction={friction}",
                                                                     f"design.variables={text}", *extra])
    case = prepared_case(case)  # (a design of the trim lines: the grid spanning their bounds)
    model = et.build(case)
    eq = et.solve(model)
    assert eq.converged
    P = Problem(case, model, eq)
    vals, grads = P.gradients(P.x0, model, eq, MEASURES)
    return P, Point(P.x0, model, eq, vals, grads)


@pytest.fixture(scope="module")
def frictionless_point():
    """The frictionless contact design point, built and solved once for the two tests that
    start from it (each design solve makes its own model: the point is only read)."""
    return _contact_point(0.0)


def test_contact_adjoint_gradients_match_fd_without_friction(frictionless_point):
    """Frictionless contact: the equilibrium is path independent and the adjoint gradient is
    that of the full solve, for the pads' level, angle, depth, size and the strap tension."""
    P, pt = frictionless_point
    assert {v.kind for v in P.variables} == {"level", "angle", "depth", "size", "force"}
    assert pt.values["total_force"] == pytest.approx(pt.model.contact.summary(
        pt.eq.engine["contact_points"], 1.0)["total_normal_N"], rel=1e-9)
    fd = fd_check(P, pt, MEASURES)
    assert fd["passed"], {n: {k: r["rel_error"] for k, r in rows.items()} for n, rows in fd["measures"].items()}
    for n in MEASURES:
        assert max(abs(r["fd"]) for r in fd["measures"][n].values()) > 1e-4


def test_a_failed_contact_step_is_refitted_in_halves(frictionless_point, monkeypatch):
    """A contact design step whose warm re-fit fails is taken in halves: frictionless, the
    path does not matter, so the result is the direct solve's; when every solve fails, the
    halving stops after its bound and the failure is kept."""
    from exutorso.design.optimise import solve_by_halves

    P, pt = frictionless_point
    x = np.array(pt.x, float)
    x[P.names.index("main_depth_m")] += 0.008
    m_ref, eq_ref = P.solve(x, warm=pt)
    assert eq_ref.converged
    ref = P.values(m_ref, eq_ref)
    n0 = P.n_solves
    m, eq, why = solve_by_halves(P, x, pt, eq_ref, m_ref)
    assert eq.converged and "through 1 intermediate" in why and P.n_solves == n0 + 2
    got = P.values(m, eq)
    for k in ("cobb", "apical_rotation", "total_force", "pressure_ks"):
        assert got[k] == pytest.approx(ref[k], rel=1e-5, abs=1e-6)
    assert got["total_force"] != pytest.approx(pt.values["total_force"], rel=1e-3)  # the step did something

    real, calls = P.solve, {"n": 0}

    def failing(xs, warm=None, frozen=False):
        calls["n"] += 1
        mm, ee = real(xs, warm, frozen)
        ee.converged = False
        return mm, ee

    monkeypatch.setattr(P, "solve", failing)
    m2, eq2, why2 = solve_by_halves(P, x, pt, eq_ref, m_ref)
    assert calls["n"] == 2 and why2 == "" and m2 is m_ref


def test_contact_adjoint_gradients_with_frozen_friction_history():
    """With friction: the gradient of the final Tresca problem (friction history frozen)
    against FD of solves of that frozen problem; the Coulomb re-solve is reported beside it."""
    P, pt = _contact_point(0.5)
    fd = fd_check(P, pt, ["cobb", "total_force", "pressure_ks", "patch_pressure_ks"], which=[2, 5])
    assert fd["frozen_friction_history"] and fd["passed"], fd["measures"]
    for rows in fd["measures"].values():
        for r in rows.values():
            assert "fd_coulomb" in r and np.isfinite(r["coulomb_rel_difference"])


# ------------------------------------------------------------------ the optimiser
def test_design_improves_the_objective_within_the_constraints_and_reruns(tmp_path):
    case = et.load_case("cases/scoliosis_pads.toml", overrides=PADS)
    d = et.run_design(case, out_dir=tmp_path / "d", max_iterations=4)
    s = d.summary
    obj = s["objective"]
    assert obj == "cobb"
    assert s["optimised"]["values"][obj] < s["start"]["values"][obj] - 0.1
    assert s["optimised"]["feasible"]
    assert all(c >= -1e-6 for c in s["optimised"]["constraints"].values())
    assert s["optimised"]["values"]["total_force"] <= 250.0 + 1e-6
    # design.pressure_limit_kPa limits the skin patch pressure (its KS aggregate, >= the largest patch mean)
    assert s["optimised"]["values"]["patch_pressure"] <= s["optimised"]["values"]["patch_pressure_ks"] \
        <= s["spec"]["pressure_limit_kPa"] + 1e-6
    for v in s["variables"]:
        assert v["bounds"][0] - 1e-12 <= v["optimised"] <= v["bounds"][1] + 1e-12
    out = tmp_path / "d"
    for f in ("design.json", "history.csv", "history.json", "case.optimised.toml", "optimised/result.json",
              "optimised/skin_forces.npz", "start/result.json"):
        assert (out / f).is_file(), f
    hist = json.loads((out / "history.json").read_text())
    assert len(hist) == s["optimiser"]["evaluations"] >= 2
    assert all(np.isfinite(h["gradient_norm"]) for h in hist if h["status"] == "converged")
    # the optimised case re-runs through exutorso run to the same objective
    from exutorso.cli import main

    assert main(["run", str(out / "case.optimised.toml"), "--out", str(tmp_path / "rerun"), "--quiet"]) == 0
    r = json.loads((tmp_path / "rerun" / "result.json").read_text())
    assert r["design"]["objective_value"] == pytest.approx(s["optimised"]["values"][obj], rel=1e-6)


def test_a_failed_solve_is_rejected_not_used(pads_point, monkeypatch):
    """A solve that fails inside the optimiser is recorded as rejected; its state is never the
    result, and the optimiser carries on from the last converged design."""
    from exutorso.design.optimise import optimise

    P, pt = pads_point
    real = P.solve
    calls = {"n": 0}

    def flaky(x, warm=None, frozen=False):
        calls["n"] += 1
        m, eq = real(x, warm, frozen)
        if calls["n"] == 1:
            eq.converged = False
            eq.engine.update(status="failed", reason="iteration_limit", message="made to fail")
        return m, eq

    monkeypatch.setattr(P, "solve", flaky)
    res = optimise(P, pt, max_iterations=3)
    status = [h["status"] for h in res.history]
    assert status[0] == "converged" and "rejected (solve failed)" in status
    assert "made to fail" in res.history[status.index("rejected (solve failed)")]["why"]
    assert any(s == "converged" for s in status[status.index("rejected (solve failed)") + 1:])
    assert res.best.eq.converged
    assert res.best.values["cobb"] <= pt.values["cobb"]


def test_no_feasible_design_is_said_not_hidden(tmp_path, capsys):
    """A pressure limit below what any brace of the design space reaches: the optimiser finds
    no feasible design, design.json says so, and the command line warns on stderr, naming the
    violated constraint (the start design is what is written)."""
    from exutorso.cli import main

    out = tmp_path / "d"
    code = main(["design", "cases/scoliosis_pads.toml", "--out", str(out), "--max-iterations", "1",
                 *[a for o in PADS for a in ("--set", o)], "--set", "design.pressure_limit_kPa=0.5"])
    err = capsys.readouterr().err
    assert code == 0
    s = json.loads((out / "design.json").read_text())
    assert not s["optimised"]["feasible"] and s["optimised"]["constraints"]["pressure_limit"] < 0
    assert "no design the optimiser evaluated met every constraint" in err and "pressure_limit" in err


# ------------------------------------------------------------------ the orthotist's design space
ORTHOTIST_VARS = {"main_relief_depth_m": [0.0, 0.05], "lower_relief_depth_m": [0.0, 0.05],
                  "trim_levels[0]": [1.5, 3.5], "trim_levels[1]": [18.5, 20.5],
                  "strap_tensions_N[0]": [10.0, 300.0], "strap_tensions_N[2]": [10.0, 300.0]}


def _orthotist_point(variables=ORTHOTIST_VARS):
    return _contact_point(0.0, variables, ["load.options.main_relief_depth_m=0.01",
                                           "load.options.strap_tensions_N=[50.0, 65.0, 80.0]"])


def test_relief_trim_and_strap_gradients_match_fd_of_the_full_solve():
    """The orthotist's variables (a relief window's depth, from inside and from its bound at 0;
    the trim lines; each strap's tension), frictionless: the adjoint gradient against central
    (at the bound: one-sided) differences of full solves, every measure."""
    P, pt = _orthotist_point()
    assert {v.kind for v in P.variables} == {"relief", "trim", "strap"}
    assert pt.model.contact.strap_tensions.tolist() == pytest.approx([50.0, 65.0, 80.0])
    fd = fd_check(P, pt, MEASURES)
    assert fd["passed"], {n: {k: r["rel_error"] for k, r in rows.items()} for n, rows in fd["measures"].items()}
    rows = fd["measures"]["cobb"]
    assert rows["lower_relief_depth_m"]["difference"] == "forward"  # from depth 0: one-sided
    assert rows["main_relief_depth_m"]["difference"] == "central"
    for n in ("cobb", "total_force"):  # every variable kind moves the measure
        for k in ("main_relief_depth_m", "trim_levels[0]", "strap_tensions_N[0]"):
            assert abs(fd["measures"][n][k]["fd"]) > 1e-6, (n, k)


SHELL_VARS = {"main_plateau": [0.0, 0.8], "derotation_depth_m": [0.0, 0.045], "derotation_angle_deg": [10.0, 60.0]}


def test_plateau_and_derotation_pad_gradients_match_fd_of_the_full_solve():
    """A pad's flat top and the derotation pad (its depth from inside
    and from its bound at 0, where there is no pad, and its angle), frictionless: the adjoint
    gradient against central (at the bound: one-sided) differences of full solves, every
    measure."""
    P, pt = _contact_point(0.0, SHELL_VARS, ["load.options.main_plateau=0.3", "load.options.derotation_depth_m=0.01"])
    assert {v.kind for v in P.variables} == {"plateau", "optional_depth", "angle"}
    assert any(p["pad"] == "derotation" for p in pt.model.loads.info["pads"])
    fd = fd_check(P, pt, MEASURES)
    assert fd["passed"], {n: {k: r["rel_error"] for k, r in rows.items()} for n, rows in fd["measures"].items()}
    for n in ("cobb", "total_force"):  # every variable moves the measure
        for k in SHELL_VARS:
            assert abs(fd["measures"][n][k]["fd"]) > 1e-6, (n, k)
    # from no pad at all (depth 0, the bound): one-sided, and the pad's angle does nothing
    P0, pt0 = _contact_point(0.0, {"derotation_depth_m": [0.0, 0.045], "derotation_angle_deg": [10.0, 60.0]})
    assert not any(p["pad"] == "derotation" for p in pt0.model.loads.info["pads"])
    fd0 = fd_check(P0, pt0, ["cobb", "total_force"])
    assert fd0["passed"], fd0["measures"]
    assert fd0["measures"]["cobb"]["derotation_depth_m"]["difference"] == "forward"
    assert abs(fd0["measures"]["total_force"]["derotation_depth_m"]["fd"]) > 1e-3
    assert fd0["measures"]["cobb"]["derotation_angle_deg"]["fd"] == 0.0


def test_shell_slope_constraint_and_its_gradient():
    """The manufacturable-shell constraints: each pad's and relief's steepest incline pi d
    (a^-8 + b^-8)^(1/8) at most design.max_shell_slope; analytic in the design, its gradient
    by differences of that formula, checked here against a direct difference."""
    from exutorso.design.problem import SLOPES, shell_slopes

    P, pt = _orthotist_point(variables={"main_depth_m": [0.005, 0.045], "main_size_m[0]": [0.06, 0.22],
                                        "main_relief_depth_m": [0.0, 0.05]})
    o = P.options(pt.x)
    s = shell_slopes(P.loads(pt.x)[0].info["pads"])
    a, b = o["main_size_m"]
    assert s["slope_main"] == pytest.approx(np.pi * o["main_depth_m"] * (a ** -8 + b ** -8) ** 0.125)
    assert np.pi * o["main_depth_m"] / min(a, b) <= s["slope_main"] <= np.pi * o["main_depth_m"] / min(a, b) * 2 ** 0.125
    assert s["slope_main_relief"] == pytest.approx(np.pi * 0.01 * (a ** -8 + b ** -8) ** 0.125 / 1.2)
    names = P.constraint_names()
    c, dc = P.constraints(pt.values, pt.grads)
    i = names.index("shell_slope_main")
    assert c[i] == pytest.approx(1.0 - s["slope_main"] / P.spec["max_shell_slope"])
    for j, v in enumerate(P.variables):
        h = 1e-6 * v.span
        xp, xm = np.array(pt.x), np.array(pt.x)
        xp[j] += h
        xm[j] -= h
        d = (shell_slopes(P.loads(xp)[0].info["pads"])["slope_main"]
             - shell_slopes(P.loads(xm)[0].info["pads"])["slope_main"]) / (2 * h)
        assert pt.grads["slope_main"][j] == pytest.approx(d, rel=1e-6, abs=1e-9)
    assert set(SLOPES) <= set(pt.values)


def test_strap_tensions_keep_their_ratios_under_the_force_target():
    """Each strap's own tension: the force target scales them together (their ratios kept);
    the wrong number of tensions is refused naming the option."""
    case = et.load_case("cases/scoliosis.toml", overrides=["tissue.n_tets=2500", "sensitivity.enabled=false",
                                                            "load.options.strap_tensions_N=[20.0, 60.0, 100.0]"])
    model = et.build(case)
    eq = et.solve(model)
    assert eq.converged
    T = model.contact.strap_tensions
    assert T / T[1] == pytest.approx([1 / 3, 1.0, 5 / 3], rel=1e-12)
    assert model.contact.strap_tension == pytest.approx(T.mean(), rel=1e-12)
    from exutorso.registry import PluginOptionError

    with pytest.raises(PluginOptionError, match="strap_tensions_N.*2 tensions for 3 straps"):
        et.build(et.load_case("cases/scoliosis.toml", overrides=["tissue.n_tets=2500",
                                                                  "load.options.strap_tensions_N=[20.0, 60.0]"]))


def test_per_pad_reliefs_are_the_reliefs_option():
    """reliefs = true with relief_depth_m is a relief of that depth opposite every pad; the
    per-pad depths give the same shell."""
    from exutorso.mechanics.loads import build_loads  # noqa: F401  (the plugin builds through it)

    a = et.build(et.load_case("cases/scoliosis.toml", overrides=[
        "tissue.n_tets=2500", "load.options.reliefs=true", "load.options.relief_depth_m=0.02"]))
    b = et.build(et.load_case("cases/scoliosis.toml", overrides=[
        "tissue.n_tets=2500", *[f"load.options.{k}_relief_depth_m=0.02" for k in ("main", "upper", "lower")]]))
    pa, pb = a.loads.info["pads"], b.loads.info["pads"]
    assert [p["pad"] for p in pa] == [p["pad"] for p in pb] and sum(p["pad"].endswith("_relief") for p in pa) == 3
    assert pa == pb


def test_trim_lines_outside_the_grid_are_refused():
    from exutorso.registry import PluginOptionError

    with pytest.raises(PluginOptionError, match="grid_levels"):
        et.build(et.load_case("cases/scoliosis.toml", overrides=[
            "tissue.n_tets=2500", "load.options.grid_levels=[3.0, 19.5]"]))


def test_multi_start_shares_the_solve_budget():
    """design.starts = 2: the second start is a seeded Latin-hypercube point, solved from the
    best design so far; both starts together use at most design.max_solves full solves."""
    from exutorso.design.optimise import optimise, start_points

    P, pt = _contact_point(0.0)
    P.spec.update(starts=2, max_solves=6, seed=3)
    u0 = (pt.x - P.lower) / (P.upper - P.lower)
    s1, s2 = start_points(P, u0, 2, 3), start_points(P, u0, 2, 3)
    assert np.array_equal(s1[1], s2[1]) and not np.allclose(s1[1], u0)
    n0 = P.n_solves
    res = optimise(P, pt, max_iterations=5)
    assert P.n_solves - n0 <= 6
    assert [r["start"] for r in res.starts] == [0, 1]
    assert {h["start"] for h in res.history} == {0, 1}
    # the best design is the start or a feasible one, the best feasible of both starts
    feasible = [h for h in res.history if h["status"] == "converged"
                and all(h[f"c_{n}"] >= -1e-6 for n in P.constraint_names())]
    if res.best is not pt:
        assert np.all(P.constraints(res.best.values)[0] >= -1e-6)
        assert res.best.values["cobb"] == pytest.approx(min(h["cobb"] for h in feasible))


def test_a_best_design_that_cannot_be_put_on_from_rest_is_not_the_result(monkeypatch):
    """design.put_on_check: a design that would become the best is first put on from rest (as
    exutorso run puts its case on); one that cannot is recorded as rejected, never the result."""
    from exutorso.design.optimise import optimise

    P, pt = _contact_point(0.0)
    P.spec.update(max_solves=8)
    calls = []

    def never(x, total_N):
        calls.append((np.array(x), total_N))
        P.n_solves += 1
        return False, "made to fail"

    monkeypatch.setattr(P, "puts_on", never)
    res = optimise(P, pt, max_iterations=3)
    status = [h["status"] for h in res.history]
    assert calls and "rejected (no put-on from rest)" in status
    assert res.best is pt  # every candidate for the best failed its put-on from rest
    assert all(h["why"] == "made to fail" for h in res.history if h["status"] == "rejected (no put-on from rest)")
