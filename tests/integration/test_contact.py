"""The contact brace: contact law against closed forms (a rigid plate pressed onto a block,
stick and slip under a tangential pull), the exact contact tangent, the force balance on
the brace, the target force, and a brace read from a mesh file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import exutorso as et
from exutorso.analytic import chain_model
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.mechanics.brace import TWO_PI, Axis, BraceShape, Grid, RadialSurface, _ghost, declared_units
from exutorso.mechanics.contact import BLEND, BraceContact, PointLink
from exutorso.solvers.equilibrium import SolveSettings
from exutorso.mechanics.loads import Loads
from exutorso.geometry.mesh import TetMesh
from exutorso.model import Tissue
from exutorso.registry import create
from exutorso.mechanics.tissue import TetElements
from exutorso_plugins.engines.exudyn_engine import ExudynEngine
from exutorso_plugins.materials.neo_hookean import NeoHookean

# ------------------------------------------------------------------ a plate on a block
R_BIG = 1.0e4  # radius of the (locally flat) brace surface [m]
TOP = 0.05  # the block's top face x = TOP


def _block_mesh(n: int = 4, size=(0.05, 0.1, 0.1)):
    """A structured block [0, a] x [-b/2, b/2] x [-c/2, c/2] of 6 n^3 tets (Kuhn split)."""
    a, b, c = size
    g = np.stack(np.meshgrid(np.linspace(0, a, n + 1), np.linspace(-b / 2, b / 2, n + 1),
                             np.linspace(-c / 2, c / 2, n + 1), indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    tets = []
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    for i in range(n):
        for j in range(n):
            for k in range(n):
                for p in perms:
                    v = [np.array([i, j, k])]
                    for ax in p:
                        w = v[-1].copy()
                        w[ax] += 1
                        v.append(w)
                    tets.append([idx[tuple(x)] for x in v])
    return g, np.array(tets)


def _plate_model(T_normal: float, T_tangent: float, mu: float, k_spring: float = 2e4, E: float = 1e10,
                 friction_law: str = "coulomb", n: int = 4):
    """Bone 0 (fixed) carries the bottom of a stiff block (``n`` tet cubes a side); brace half 0
    is a flat plate on the block's top (x = TOP) pulled onto it with ``T_normal`` and along +Y
    with ``T_tangent``, held by four springs ``k_spring`` at its rest position; half 1 is tied
    to ground."""
    law = create("joint_law", "linear_axis_angle", {}, "test")
    model = chain_model(np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]]), np.array([[0.0, 0.15, 0.0]]),
                        np.eye(3)[None], np.full((1, 6), 1e4), law)
    X, tets = _block_mesh(n)
    bone = np.where(X[:, 0] < 1e-12, 0, -1)
    top = np.flatnonzero(np.abs(X[:, 0] - TOP) < 1e-12)
    mesh = TetMesh(nodes=X, tets=tets, bone=bone, skin_faces=np.zeros((0, 3), int), quality={})
    mat = NeoHookean()
    el = TetElements(X, tets, mat)
    mu_t, lam_t = E / 2.6, E * 0.3 / (1.3 * 0.4)
    att = np.flatnonzero(bone >= 0)
    tissue = Tissue(mesh=mesh, elements=el, material=mat, mu_bar=mu_t, lam_bar=lam_t, free=np.flatnonzero(bone < 0),
                    attached=att, attached_bone=bone[att], attached_local=X[att] - model.com[0])
    # a brace surface rho = R_BIG about the vertical axis x = TOP - R_BIG: locally the plane x = TOP
    grid = Grid(-0.2, 0.02, 21, 120)
    axis = Axis(grid, _ghost(np.tile([TOP - R_BIG, 0.0], (grid.ny, 1))))
    base = np.full((grid.ny, grid.nphi), R_BIG)
    halves = [RadialSurface.from_samples(grid, axis, base, 0 * base, n) for n in ("plate", "far")]
    shape = BraceShape(halves=halves, half_ranges=[(-0.1, 0.1), (np.pi - 0.1, np.pi + 0.1)],
                       hinge_points=np.zeros((0, 3)), strap_points=np.zeros((0, 2, 3)), y_range=(-0.1, 0.1))
    c0 = np.array([[TOP, 0.0, 0.0], [TOP + 1.0, 0.0, 0.0]])  # the pulls act in the contact plane
    far = 1.0e4
    ba, bb, Xa, Xb, kind, val = [], [], [], [], [], []
    def link(a, b, xa, xb, k, v):
        ba.append(a), bb.append(b), Xa.append(xa), Xb.append(xb), kind.append(k), val.append(v)
    link(0, -1, c0[0], c0[0] - [far, 0, 0], 1, T_normal)             # pressing
    link(0, -1, c0[0], c0[0] + [0, far, 0], 1, T_tangent)            # tangential pull
    for off in ([0, 0, 0.04], [0, 0, -0.04], [0, 0.04, 0], [0, -0.04, 0]):  # holding springs
        link(0, -1, c0[0] + off, c0[0] + off, 0, k_spring)
    for off in ([0, 0, 0.1], [0, 0.1, 0], [0.1, 0, 0]):              # the far half fixed
        link(1, -1, c0[1] + off, c0[1] + off, 0, 1e6)
    links = PointLink(np.array(ba), np.array(bb), np.array(Xa, float), np.array(Xb, float), np.array(kind),
                      np.array(val, float))
    area = 0.1 * 0.1 / len(top)  # uniform lumped areas summing to the top face
    C = BraceContact(shape=shape, c0=c0, pair_node=top, pair_half=np.zeros(len(top), int),
                     pair_area=np.full(len(top), area), k_n=2e7, eps=2e-4, k_t=2e7, mu=mu, links=links,
                     strap_tension=T_normal, law=friction_law)
    model.tissue, model.mu, model.lam = tissue, mu_t, lam_t
    model.loads, model.contact = Loads(), C
    return model, 0.1 * 0.1


def _solve_plate(model):
    eq = ExudynEngine().solve(model, SolveSettings(load_steps=2, rel_tol=1e-10, abs_tol=1e-6))
    assert eq.converged, eq.engine["message"]
    C = model.contact
    C.set_history(eq.engine["contact_history"])
    return eq, C.forces(eq.engine["contact_points"], 1.0), eq.engine["brace_pose"][0][0] - C.c0[0]


def test_plate_normal_force_and_penetration_closed_form():
    """Frictionless plate: sum of normal forces = the pull minus the holding springs, and the
    uniform penetration solves T - 4 k d = A k_n (d - eps / 2)."""
    T, k = 200.0, 2e4
    model, A = _plate_model(T, 0.0, mu=0.0, k_spring=k)
    eq, fr, u = _solve_plate(model)
    C = model.contact
    d = (T + A * C.k_n * C.eps / 2) / (A * C.k_n + 4 * k)
    assert fr["psi"].min() > C.eps  # beyond the regularisation: the closed form applies
    assert np.allclose(fr["psi"], d, rtol=1e-3)  # the block is 1e5 x stiffer than the liner
    assert fr["N"].sum() == pytest.approx(T - 4 * k * d, rel=1e-3)
    assert -u[0] == pytest.approx(d, rel=1e-3)


@pytest.mark.parametrize("law", ["coulomb", "active_set", "tresca_rounds"])
@pytest.mark.parametrize("ratio", [0.4, 1.6])
def test_plate_stick_and_slip_under_a_tangential_pull(ratio, law):
    """A tangential pull below mu N sticks (elastic stick displacement T_t / (4 k + A k_t));
    above it the plate slides until the springs carry T_t - mu N (the block's analytic stick
    limit and slip force). Coulomb inside Newton holds the slip force to rounding, the
    Tresca rounds to their fixed-point tolerance."""
    T, k, mu = 200.0, 2e4, 0.5
    model, A = _plate_model(T, 0.0, mu=mu, k_spring=k, friction_law=law)
    N = _solve_plate(model)[1]["N"].sum()  # the normal force (the pull does not change it)
    Tt = ratio * mu * N
    model, A = _plate_model(T, Tt, mu=mu, k_spring=k, friction_law=law)
    eq, fr, u = _solve_plate(model)
    C = model.contact
    assert fr["N"].sum() == pytest.approx(N, rel=1e-4)
    ft = np.linalg.norm(fr["ft"], axis=1)
    if ratio < 1:
        assert not fr["slip"].any()
        assert u[1] == pytest.approx(Tt / (4 * k + A * C.k_t), rel=1e-3)
        assert ft.sum() < (1 - BLEND) * mu * N  # (in stick below the blend, as without it)
    else:
        assert fr["slip"].all()
        if law != "tresca_rounds":  # |f_t| = mu N at every slipping pair, to rounding
            assert np.abs(ft - mu * fr["N"]).max() <= 1e-9 * mu * fr["N"].max()
        # Coulomb holds to the fixed-point tolerance of the thresholds (1e-3 of the largest)
        assert ft.sum() == pytest.approx(mu * N, rel=1e-3)
        assert u[1] == pytest.approx((Tt - mu * N) / (4 * k), rel=1e-3 / (ratio - 1) * 1.5)


# ------------------------------------------------------------------ the torso in the brace
COARSE = ["tissue.n_tets=2500", "sensitivity.enabled=false"]


@pytest.fixture(scope="module")
def brace_model():
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE)
    return et.build(case)


def test_skin_nodes_inside_the_brace_at_rest_are_recorded(brace_model, caplog):
    """Linear-tet skin nodes lie on the skin, so none starts inside the brace (the liner gap
    is between). Straight-sided 10-node tets have mid-edge skin nodes on chords, outside the
    skin where it is concave: on a coarse mesh some start past the brace's inner surface,
    which the load info records (``rest_overlap``) and the log says. Curved 10-node tets (the
    default) put them on the skin, apart from those the Jacobian floor holds back: fewer
    and shallower."""
    assert brace_model.loads.info["rest_overlap"] == {"n_nodes": 0, "max_depth_m": 0.0}
    with caplog.at_level("WARNING", logger="exutorso_plugins.loads.contact_brace"):
        m10 = et.build(et.load_case("cases/scoliosis.toml", overrides=COARSE + ["tissue.element=tet10",
                                                                               "tissue.curved=false"]))
    ov = m10.loads.info["rest_overlap"]
    assert ov["n_nodes"] > 0 and 0.0 < ov["max_depth_m"] < 0.02
    assert f"{ov['n_nodes']} skin nodes lie inside the brace at rest" in caplog.text
    curved = et.build(et.load_case("cases/scoliosis.toml", overrides=COARSE + ["tissue.element=tet10"]))
    oc = curved.loads.info["rest_overlap"]
    assert oc["n_nodes"] < ov["n_nodes"] and oc["max_depth_m"] < ov["max_depth_m"]


def test_contact_tangent_is_the_derivative_of_the_force(brace_model):
    """Taylor test of the Tresca problem's contact energy, force and tangent at a state with
    pairs in contact, stick, blend and slip (remainders shrink as h^2 and h^3 without the
    tangent term); its tangent is symmetric."""
    model = brace_model
    asm = RxyzAssembly(model)
    C = model.contact
    C.law = "tresca_rounds"
    try:
        _tresca_taylor(asm, C)
    finally:
        C.law = "coulomb"


def _tresca_taylor(asm, C):
    rng = np.random.default_rng(3)
    q = 2e-3 * rng.standard_normal(asm.ndof)
    y = asm.pair_points(q)
    C.reset(y - 1e-4 * rng.standard_normal(y.shape))
    psi, _ = C.level_set(y, 0.8)
    assert (psi > 0).sum() >= 5
    C.threshold[:] = np.where(psi > 0, 0.02 * rng.random(C.n_pairs), 0.0)
    C.normal_a[:] = rng.standard_normal(y.shape)
    C.normal_a /= np.linalg.norm(C.normal_a, axis=1, keepdims=True)
    e0, f0, K = asm.contact_energy(q, 0.8), asm.contact_force(q, 0.8), asm.contact_stiffness(q, 0.8)
    d = rng.standard_normal(asm.ndof) * 1e-3
    r1, r2 = [], []
    for h in (1e-2, 5e-3, 2.5e-3):
        r1.append(abs(asm.contact_energy(q + h * d, 0.8) - e0 - h * f0 @ d))
        r2.append(np.linalg.norm(asm.contact_force(q + h * d, 0.8) - f0 - h * (K @ d)))
    assert r1[0] / r1[1] == pytest.approx(4, rel=0.15) and r1[1] / r1[2] == pytest.approx(4, rel=0.15)
    assert r2[0] / r2[1] > 3.3 and r2[1] / r2[2] > 3.3
    assert abs(K - K.T).max() <= 1e-9 * abs(K).max()


def _coulomb_state(asm, C, rng, regime: str):
    """Coordinates with the brace pressed on and every active pair's anchor placed so that
    its normalised slip ``u`` is in ``regime``: "stick" (u < 1 - b), "slip" (u > 1 + b) or
    "boundary" (u at the ends of the stick-slip blend, 1 - b and 1 + b, where the law is
    only C^1)."""
    q = 2e-3 * rng.standard_normal(asm.ndof)
    y = asm.pair_points(q)
    C.reset(y)
    t = C._coulomb_terms(y, 0.8)
    act = t["psi"] > 0
    assert act.sum() >= 5
    s0 = C.stick_limit(C.mu * t["N"], C.pair_area * C.k_t)  # the stick limit of each pair [m]
    b = C.blend if C.blend > 0 else 1e-3  # (without the blend: just either side of the switch at u = 1)
    u = {"stick": rng.uniform(0.1, 0.6, C.n_pairs), "slip": rng.uniform(1.5, 3.0, C.n_pairs),
         "boundary": np.where(rng.random(C.n_pairs) < 0.5, 1 - b, 1 + b)}[regime]
    d = rng.standard_normal(y.shape)
    d -= np.sum(d * t["n"], axis=1)[:, None] * t["n"]  # in the tangent plane
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    anchor = y - np.where(act, u * s0, 0.0)[:, None] * d
    C.anchor = anchor
    return q, act


@pytest.mark.parametrize("law", ["coulomb", "active_set"])
@pytest.mark.parametrize("regime", ["stick", "slip", "boundary"])
def test_coulomb_tangent_against_differences_of_the_force(brace_model, regime, law):
    """The consistent tangent of Coulomb friction inside Newton (threshold mu N(y), current
    tangent plane) against central differences of the contact residual, in stick, in slip
    and across the stick/slip boundary (the blend's ends; without the blend, just either
    side of the switch: the semismooth Newton's generalised derivative of each pair's set);
    it is not symmetric where pairs slip. The frozen merit's gradient is the Coulomb force
    at the point it was frozen at."""
    model = brace_model
    asm = RxyzAssembly(model)
    C = model.contact
    C.law = law
    try:
        _check_coulomb_tangent(asm, C, regime)
    finally:
        C.law = "coulomb"


def _check_coulomb_tangent(asm, C, regime):
    assert C.coulomb
    rng = np.random.default_rng({"stick": 1, "slip": 2, "boundary": 3}[regime])
    q, act = _coulomb_state(asm, C, rng, regime)
    fr = C.forces(asm.pair_points(q), 0.8)
    ft, N = np.linalg.norm(fr["ft"], axis=1), fr["N"]
    assert np.all(ft <= C.mu * N * (1 + 1e-12) + 1e-300)  # Coulomb at every iterate
    if regime == "slip":
        assert fr["slip"][act].all() and np.allclose(ft[act], C.mu * N[act], rtol=1e-12)
    if regime == "stick":
        assert not fr["slip"].any() and not fr["blend"].any()
    K = asm.contact_stiffness(q, 0.8)
    d = rng.standard_normal(asm.ndof) * 1e-3
    h = 1e-4 if regime != "boundary" else 1e-7  # (one-sided kinks of the derivative there)
    fd = (asm.contact_force(q + h * d, 0.8) - asm.contact_force(q - h * d, 0.8)) / (2 * h)
    Kd = K @ d
    tol = 1e-6 if regime != "boundary" else 1e-3
    assert np.linalg.norm(fd - Kd) <= tol * np.linalg.norm(Kd), np.linalg.norm(fd - Kd) / np.linalg.norm(Kd)
    asym = abs(K - K.T).max() / abs(K).max()
    assert (asym > 1e-6) if regime in ("slip", "boundary") else True
    # the merit frozen at q: its gradient there is the Coulomb force
    C.freeze(asm.pair_points(q), 0.8)
    e0 = asm.contact_energy(q, 0.8)
    g_merit = (asm.contact_energy(q + 1e-7 * d, 0.8) - asm.contact_energy(q - 1e-7 * d, 0.8)) / 2e-7
    assert g_merit == pytest.approx(float(asm.contact_force(q, 0.8) @ d), rel=1e-5)
    assert np.isfinite(e0)


def test_coulomb_law_holds_at_every_pair_of_the_converged_state(brace_run):
    """``contact_pairs.npz``: one row per pair in contact, ``|f_t| <= mu N`` to 1e-6 relative
    and ``|f_t| = mu N`` at slipping pairs, forces normal/tangential to the normal used."""
    r, out = brace_run
    f = np.load(out / "contact_pairs.npz")
    mu = r.summary["load"]["contact"]["friction_coefficient"]
    N, ft, n = f["normal_force_N"], f["tangential_force_N"], f["normals"]
    assert len(N) == r.summary["load"]["contact"]["n_pairs_in_contact"] > 10
    assert set(f.files) >= {"node_ids", "normals", "normal_force_N", "tangential_force_N", "state", "gap_m"}
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.abs(np.sum(ft * n, axis=1)).max() <= 1e-9 * N.max()  # tangential to the contact normal
    mag = np.linalg.norm(ft, axis=1)
    assert np.all(mag <= mu * N * (1 + 1e-6))
    slip = f["state"] == 1
    assert 0 < slip.sum() < len(N)
    assert np.allclose(mag[slip], mu * N[slip], rtol=1e-6)
    assert np.all(f["gap_m"] < 0) and np.all(N > 0)


@pytest.fixture(scope="module")
def brace_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("brace")
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE + ["output.tissue_nodes=true"])
    return et.run(case, out_dir=out), out


def test_brace_reaches_the_target_and_balances(brace_run):
    r, out = brace_run
    c = r.summary["load"]["contact"]
    assert c["converged"] and c["put_on"]["reached"]
    assert c["total_normal_N"] == pytest.approx(250.0, abs=0.5)
    assert c["net_force_on_brace_norm_N"] < 1e-6 * c["total_normal_N"]
    for key in ("total_normal_N", "total_tangential_N", "contact_area_m2", "peak_pressure_kPa", "mean_pressure_kPa",
                "n_active_nodes", "slip_fraction", "net_force_on_brace_N", "strap_tension_N",
                "friction_coefficient", "converged"):
        assert key in c
    assert 0 < c["slip_fraction"] <= 1 and c["n_active_nodes"] > 3
    assert c["peak_pressure_kPa"] > c["mean_pressure_kPa"] > 0
    # the fixed skin field reproduces the contact equilibrium
    assert c["fixed_field"]["converged"] and c["fixed_field"]["max_bone_position_difference_m"] < 1e-8
    res = json.loads((out / "result.json").read_text())
    assert res["load"]["contact"]["strap_tension_N"] == pytest.approx(c["strap_tension_N"])
    f = np.load(out / "skin_forces.npz")
    assert np.abs(f["forces"].sum(axis=0)).max() < 1e-6  # the brace is a free body
    assert (out / "brace_rest.ply").stat().st_size > 1000 and (out / "brace_loaded.ply").stat().st_size > 1000


def test_brace_from_a_mesh_file_matches_the_generated_one(tmp_path):
    """The generated brace exported as an STL (mm) and read back gives the same solution.
    The design is the plugin's default (main pad turned 20 deg posteriorly), on which the
    tolerances were set; a lateral main pad (main_angle_deg = 0) reads back within 0.002 deg
    of loaded Cobb at this coarse mesh (0.051 deg before the reader counted rays grazing the
    shell's edges as hits and stopped tapering a file's pads a second time at the trims)."""
    design = COARSE + ["load.options.main_angle_deg=20.0"]
    r = et.run(et.load_case("cases/scoliosis.toml", overrides=design))
    C = r.model.contact
    shell = C.shape.trimesh(1.0)
    shell.vertices *= 1e3
    shell.export(tmp_path / "brace.stl")
    case = et.load_case("cases/scoliosis.toml", overrides=design + [
        f"load.options.mesh='{tmp_path / 'brace.stl'}'", "load.options.mesh_units='mm'"])
    r2 = et.run(case)
    c1, c2 = r.summary["load"]["contact"], r2.summary["load"]["contact"]
    assert c2["converged"] and c2["total_normal_N"] == pytest.approx(250.0, abs=0.5)
    assert c2["strap_tension_N"] == pytest.approx(c1["strap_tension_N"], rel=0.02)
    assert r2.summary["cobb_deg"]["loaded"] == pytest.approx(r.summary["cobb_deg"]["loaded"], abs=0.05)
    assert r2.summary["spine"]["max_vertebra_displacement_mm"] == pytest.approx(
        r.summary["spine"]["max_vertebra_displacement_mm"], rel=0.02)


def test_brace_mesh_with_wrong_units_is_refused(brace_run, tmp_path):
    r, _ = brace_run
    shell = r.model.contact.shape.trimesh(1.0)
    shell.export(tmp_path / "brace_m.stl")  # metres, read as mm
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE + [
        f"load.options.mesh='{tmp_path / 'brace_m.stl'}'", "load.options.mesh_units='mm'"])
    with pytest.raises(et.CaseError, match="units"):
        et.build(case)


def test_run_brace_files_declare_their_units(brace_run, tmp_path):
    """The brace surfaces a run writes are in metres and say so in their PLY header, so the
    run's own brace reads back as a user brace with the default mesh_units ('auto'); asking
    for millimetres then is refused, naming the declared units."""
    r, out = brace_run
    path = out / "brace_rest.ply"
    assert declared_units(path) == "m" and declared_units(out / "brace_loaded.ply") == "m"
    import trimesh

    back = trimesh.load(path, force="mesh", process=False)
    assert np.allclose(back.vertices, r.model.contact.shape.trimesh(1.0).vertices)
    m = et.build(et.load_case("cases/scoliosis.toml", overrides=COARSE + [f"load.options.mesh='{path}'"]))
    assert m.contact is not None
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE + [
        f"load.options.mesh='{path}'", "load.options.mesh_units='mm'"])
    with pytest.raises(et.CaseError, match="declares 'm'"):
        et.build(case)
    from exutorso.registry import PluginOptionError

    with pytest.raises(PluginOptionError, match="mesh_units = 'inch'; valid: 'auto', 'm', 'mm'"):
        et.build(et.load_case("cases/scoliosis.toml", overrides=COARSE + ["load.options.mesh_units='inch'"]))


@pytest.mark.parametrize("preset, apex_range, convex, kind", [
    ("scoliosis", (8, 9), "right", "thoracic"),
    ("lenke5", (12, 13), "left", "thoracolumbar/lumbar"),
])
def test_default_brace_follows_the_curve(preset, apex_range, convex, kind):
    """The default design puts the main pad on the convex side at the apex of the main curve
    and the counter pads on the concave side above and below it, inside the trim lines."""
    from exutorso.geometry import anatomy
    from exutorso.mechanics.loads import LoadContext
    from exutorso_plugins.loads.contact_brace import ContactBrace

    sub = anatomy.generate(preset)
    ctx = LoadContext(subject=sub, bone_names=sub.names, com=np.array([b.com for b in sub.bones]), skin=None,
                      n_nodes=0, base_dir=".")
    plugin = ContactBrace()
    pads, curve = plugin.design(ctx)
    main, upper, lower = pads
    assert curve["type"] == kind and curve["convex_side"] == convex
    assert apex_range[0] <= main.level <= apex_range[1]
    lateral = 0.0 if convex == "left" else np.pi
    assert abs(np.angle(np.exp(1j * (main.angle - lateral)))) == pytest.approx(np.radians(20))
    for p in (upper, lower):
        assert abs(np.angle(np.exp(1j * (p.angle - (np.pi - lateral))))) < 1e-12  # concave side, lateral
    t0, t1 = plugin.o["trim_levels"]
    assert t0 < upper.level < main.level < lower.level < t1


@pytest.mark.parametrize("preset", ["scoliosis", "lenke5"])
def test_derotation_pad_sits_anterior_on_the_concave_side(preset):
    """The derotation pad (none at depth 0, the default) sits on the concave side, turned
    derotation_angle_deg towards anterior, derotation_offset levels below the main pad; with
    the main pad (convex, posterolateral) it makes a couple about the trunk axis."""
    from exutorso.geometry import anatomy
    from exutorso.mechanics.loads import LoadContext
    from exutorso_plugins.loads.contact_brace import ContactBrace

    sub = anatomy.generate(preset)
    ctx = LoadContext(subject=sub, bone_names=sub.names, com=np.array([b.com for b in sub.bones]), skin=None,
                      n_nodes=0, base_dir=".")
    plugin = ContactBrace()
    assert [p.name for p in plugin.design(ctx)[0]] == ["main", "upper", "lower"]
    plugin = ContactBrace(derotation_depth_m=0.02, derotation_angle_deg=40.0)
    pads, curve = plugin.design(ctx)
    main, derot = pads[0], pads[-1]
    assert derot.name == "derotation" and derot.depth == 0.02
    assert derot.level == pytest.approx(main.level + 2.0) == pytest.approx(curve["derotation_level"])
    concave = 0.0 if curve["convex_side"] == "right" else np.pi  # skin-map angle: 0 left, pi/2 anterior
    toward_anterior = 1.0 if concave == 0.0 else -1.0
    turn = np.angle(np.exp(1j * (derot.angle - concave)))
    assert turn == pytest.approx(toward_anterior * np.radians(40.0))
    # main pad posterior, derotation pad anterior: opposite sides in both directions
    assert np.sin(main.angle) < 0 < np.sin(derot.angle)
    assert np.cos(main.angle) * np.cos(derot.angle) < 0


def _held_brace_fd_errors(model, eq, h):
    """Relative max errors of S (brace held, sensitivity.brace = "in_contact") against
    central differences of the full nonlinear solve of that problem: the brace pose fixed,
    the friction state of the equilibrium kept, every other coordinate free."""
    import scipy.sparse.linalg as spla

    from exutorso.mechanics.assembly import FreeTangent
    from exutorso.solvers.equilibrium import feature_points

    C = model.contact
    solved = eq.engine["contact_fixed_point"]["solved_history"]  # the history S is taken at
    C.set_history(solved)
    sens = et.sensitivities(model, eq, params=["mu", "kv_gamma", "kv_beta"], check_fd=False, validate=False)
    S = sens["S"]

    def held_solve(m):
        asm = RxyzAssembly(m)
        ft = FreeTangent(asm)
        keep = ft.free < asm.brace0
        free = ft.free[keep]
        q = eq.q.copy()
        hist = []
        for _ in range(40):
            g = asm.gradient(q)[free]
            hist.append(float(np.linalg.norm(g)))
            if hist[-1] < 1e-9:
                break
            dq = spla.spsolve(ft(q, 1.0)[keep][:, keep].tocsc(), g)
            a = 1.0  # backtracking on the potential (Coulomb: the merit frozen at q)
            if C.coulomb:
                C.freeze(asm.pair_points(q), 1.0)
            E0 = asm.potential(q, 1.0)
            while a > 1e-4:
                qn = q.copy()
                qn[free] -= a * dq
                if asm.potential(qn, 1.0) <= E0 - 1e-4 * a * float(g @ dq) or hist[-1] < 1e-6:
                    break
                a *= 0.5
            q = qn
        else:
            raise AssertionError(f"held-brace Newton did not converge: {hist[-5:]}")
        p, A = asm.bone_pose(q)
        return feature_points(m, p, A).ravel()

    err = {}
    for j, name in enumerate(S.params):
        C.set_history(solved)
        fd = (held_solve(model.with_params({name: 1 + h})) - held_solve(model.with_params({name: 1 - h}))) / (2 * h)
        err[name] = float(np.abs(fd - S.S[:, j]).max() / np.abs(S.S[:, j]).max())
    return err


def test_in_contact_sensitivities_against_finite_differences(brace_run):
    """Frictionless contact: the held-brace sensitivities match central differences of the
    full solve to O(h^2). With friction the contact law is only C^1 at the ends of its
    stick-slip blend, so the differences converge to S more slowly and not as a power of h
    (measured at 2500 tets, mu: 1.8e-2, 5.0e-3, 1.8e-3 for h = 1e-2, 1e-3, 1e-4; 1.5e-2 at
    h = 1e-4 from another put-on path): there the test checks that they converge towards S."""
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE + ["load.options.friction=0.0"])
    m0 = et.build(case)
    e0 = et.solve(m0)
    assert e0.converged
    assert max(_held_brace_fd_errors(m0, e0, 1e-3).values()) < 1e-5
    r, _ = brace_run
    coarse_h = _held_brace_fd_errors(r.model, r.equilibrium, 1e-3)
    fine_h = _held_brace_fd_errors(r.model, r.equilibrium, 1e-4)
    assert all(fine_h[p] < coarse_h[p] for p in fine_h), (coarse_h, fine_h)
    assert max(fine_h.values()) < 0.05, fine_h


def test_a_brace_that_does_not_enclose_the_torso_is_refused(brace_run, tmp_path):
    import trimesh

    r, _ = brace_run
    c = r.model.com[r.model.bone_names.index("T8")]
    trimesh.creation.icosphere(radius=0.03).apply_translation(c).export(tmp_path / "ball.stl")
    case = et.load_case("cases/scoliosis.toml", overrides=COARSE + [
        f"load.options.mesh='{tmp_path / 'ball.stl'}'", "load.options.mesh_units='m'"])
    with pytest.raises(et.CaseError, match="enclose the torso"):
        et.build(case)


def test_friction_that_does_not_settle_is_diagnosed(monkeypatch):
    """A Coulomb fixed point allowed a single round cannot settle the plate's friction: the
    solve fails with reason contact_not_settled instead of returning an unsettled state."""
    from exutorso.solvers import subsystems

    monkeypatch.setattr(subsystems.coulomb_fixed_point, "__defaults__", (1, 1e-3))
    model, _ = _plate_model(200.0, 30.0, mu=0.5, friction_law="tresca_rounds")
    eq = ExudynEngine().solve(model, SolveSettings(load_steps=2, rel_tol=1e-10, abs_tol=1e-6))
    assert not eq.converged
    assert eq.engine["reason"] == "contact_not_settled"
    assert "did not settle" in eq.engine["message"]


def test_a_brace_mesh_that_intersects_itself_is_refused(brace_run, tmp_path, capsys):
    """A shell with a fold through its own wall is refused with exit 2, naming the file and
    where it crosses; the generated shell (an open surface) passes the same check."""
    import trimesh

    from exutorso.cli import main
    from exutorso.validation import self_intersections

    r, _ = brace_run
    shell = r.model.contact.shape.trimesh(1.0)
    assert len(self_intersections(shell.vertices, shell.faces)) == 0 and not shell.is_watertight
    c = shell.vertices.mean(axis=0)
    f0 = shell.faces[len(shell.faces) // 3]
    p = shell.vertices[f0].mean(axis=0)  # a point of the wall; a triangle through it, across the wall
    n = (p - c) * np.array([1.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    t = np.cross(n, [0.0, 1.0, 0.0])
    extra = np.array([p - 0.02 * n - 0.01 * t, p + 0.02 * n - 0.01 * t, p + 0.02 * t])
    bad = trimesh.Trimesh(np.vstack([shell.vertices, extra]),
                          np.vstack([shell.faces, len(shell.vertices) + np.arange(3)[None]]), process=False)
    assert len(self_intersections(bad.vertices, bad.faces)) > 0
    bad.vertices *= 1e3
    bad.export(tmp_path / "folded.stl")
    code = main(["run", "cases/scoliosis.toml", "--out", str(tmp_path / "out")] + sum(
        (["--set", s] for s in COARSE + [f"load.options.mesh='{tmp_path / 'folded.stl'}'",
                                          "load.options.mesh_units='mm'"]), []))
    err = capsys.readouterr().err
    assert code == 2
    assert "folded.stl" in err and "intersects itself" in err and "pairs of triangles cross" in err
    assert not (tmp_path / "out").exists()
