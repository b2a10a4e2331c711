"""The reference engine (plugins/engines/reference/): its own SO(3) maps and
derivatives, closed-form cases, and agreement with the Exudyn backend.

Tolerances of the backend comparisons (derived, not tuned): each solver stops at a
residual ``r`` (reported as ``residual_norm``, gradient of the potential on the free
coordinates). To first order its pose is off the exact equilibrium by
``|dx| <= |K^-1|_2 r`` (``K`` the tangent on the free increments, from the reference
engine). The Exudyn residual is in Tait-Bryan generalized forces ``G^T m``; with
``|G^-1| <= 2`` for the angles reached here, both poses agree within

    tol_x = 2 |K^-1|_2 (r_ref + 2 r_exu) + 1e-13          (factor 2: second-order terms;
                                                            1e-13: rounding of the poses)

in metres and radians (positions, and the rotation angle of ``R_ref^T R_exu``). Joint
displacements are ``B dx`` with ``|B| <= 3`` here. Translation reactions: the joints'
and tissue's internal forces cancel in the sum over bones, so the reaction at the
fixed bone is ``-(total load) + (sum of the free translation residuals)`` and both
agree within ``sqrt(n_bones) (r_ref + r_exu) + 1e-9``.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from exutorso import registry
from exutorso.analytic import chain_model, random_frame
from exutorso.mechanics.assembly import RxyzAssembly
from exutorso.solvers.equilibrium import SolveSettings
from exutorso.mechanics.loads import Loads
from exutorso.model import Model, Support, Tissue
from exutorso.mechanics.tissue import TetElements
from exutorso.mechanics.joints import JointSet
from exutorso_plugins.engines.reference import (
    ReferenceEngine,
    ReferenceSystem,
    exp_so3,
    hat,
    jr_inv,
    joint_displacements,
    log_so3,
    tangent_free,
)
from exutorso_plugins.materials.neo_hookean import NeoHookean

K6 = np.array([2.0e5, 1.2e6, 3.0e5, 150.0, 120.0, 90.0])
TIGHT = SolveSettings(load_steps=2, rel_tol=1e-12, abs_tol=1e-10, max_iterations=40)


def _exudyn():
    return registry.create("engine", "exudyn")


# ----------------------------------------------------------------------------- SO(3)
def test_exp_log_roundtrip_and_near_pi(rng):
    phi = rng.normal(size=(200, 3))
    phi *= (rng.uniform(0, np.pi - 1e-6, size=200) / np.linalg.norm(phi, axis=1))[:, None]
    phi[:5] *= 1e-9  # tiny angles
    R = exp_so3(phi)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-14)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(log_so3(R), phi, rtol=0, atol=1e-10)
    # Rodrigues against a matrix exponential
    from scipy.linalg import expm
    assert np.allclose(R[7], expm(hat(phi[7])), atol=1e-13)
    # within 1e-3 rad of pi the axis comes from the symmetric part
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    for ang in (np.pi - 1e-4, np.pi - 1e-8):
        assert np.allclose(log_so3(exp_so3(ang * n)), ang * n, atol=1e-7)


@pytest.mark.parametrize("scale", [1e-3, 0.02, 0.3, 1.5])
def test_jr_inv_is_derivative_of_log(rng, scale):
    """Log(Exp(theta) Exp(h w)) = theta + h Jr^-1(theta) w + O(h^2), both sides of the series switch."""
    theta = rng.normal(size=3)
    theta *= scale / np.linalg.norm(theta)
    Rt = exp_so3(theta)
    h = 1e-6
    fd = np.column_stack([(log_so3(Rt @ exp_so3(h * e)) - log_so3(Rt @ exp_so3(-h * e))) / (2 * h) for e in np.eye(3)])
    assert np.abs(fd - jr_inv(theta)).max() < 1e-8


# ----------------------------------------------------------------------------- models
def _chain(rng, n=5, law="linear_axis_angle", force=(200.0, 50.0, -100.0), lever=0.03):
    coms = np.cumsum(rng.normal(size=(n, 3)) * 0.01 + [0, 0.03, 0], axis=0)
    origins = 0.5 * (coms[1:] + coms[:-1]) + rng.normal(size=(n - 1, 3)) * 0.003
    frames = np.array([random_frame(rng) for _ in range(n - 1)])
    k = K6 * rng.uniform(0.5, 2.0, size=(n - 1, 6))
    return chain_model(coms, origins, frames, k, registry.create("joint_law", law),
                       load_points=coms[-1:] + lever, load_forces=np.array([force]))


def _tissue_model(rng):
    """Two bones on a soft joint and a 3x3x3-node Neo-Hookean block (48 Kuhn tets): the
    bottom layer rides on bone 0 (fixed), the top layer on bone 1, the middle layer is
    free and pushed sideways."""
    h = 0.02
    g = np.arange(3)
    I, J, K = np.meshgrid(g, g, g, indexing="ij")
    ijk = np.column_stack([I.ravel(), J.ravel(), K.ravel()])
    X = (ijk - [1, 0, 1]) * h
    nid = {tuple(v): i for i, v in enumerate(ijk)}
    tets = []
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    for c in np.ndindex(2, 2, 2):
        c = np.array(c)
        for p in perms:
            e = np.eye(3, dtype=int)
            v1, v2 = c + e[p[0]], c + e[p[0]] + e[p[1]]
            tets.append([nid[tuple(c)], nid[tuple(v1)], nid[tuple(v2)], nid[tuple(c + 1)]])
    tets = np.array(tets)
    com = np.array([[0.0, -0.01, 0.0], [0.0, 0.05, 0.0]])
    origin = np.array([[0.001, 0.02, -0.002]])
    R0 = random_frame(rng)[None]
    kj = np.array([[1.0e3, 3.0e3, 1.5e3, 0.5, 0.4, 0.6]])
    joints = JointSet(names=["J0"], types=["thoracic"], parent=np.array([0]), child=np.array([1]), origin=origin,
                      R0=R0, r_p=origin - com[0], r_c=origin - com[1], kbar=kj)
    bone = np.where(ijk[:, 1] == 0, 0, np.where(ijk[:, 1] == 2, 1, -1))
    att = np.flatnonzero(bone >= 0)
    mat = NeoHookean()
    mu, lam = 10714.0, 42857.0
    tissue = Tissue(mesh=SimpleNamespace(nodes=X, tets=tets), elements=TetElements(X, tets, mat), material=mat,
                    mu_bar=mu, lam_bar=lam, free=np.flatnonzero(bone < 0), attached=att, attached_bone=bone[att],
                    attached_local=X[att] - com[bone[att]])
    nf = np.zeros_like(X)
    nf[bone < 0] = [1.5, 0.3, -0.5]
    nf[att[bone[att] == 1][0]] = [0.0, -1.0, 0.5]  # a force on an attached node acts on its bone
    loads = Loads(bone=np.array([1]), bone_point=np.array([[0.01, 0.06, 0.0]]), bone_force=np.array([[0.5, -2.0, 1.0]]),
                  node_force=nf)
    return Model(bone_names=["B0", "B1"], bone_kinds=["test"] * 2, com=com, joints=joints,
                 joint_law=registry.create("joint_law", "linear_axis_angle"), k=kj.copy(),
                 supports=[Support(bone=0, translation=(0, 1, 2), rotation=(0, 1, 2))], loads=loads,
                 tissue=tissue, mu=mu, lam=lam)


def _rot_diff(Ra, Rb):
    return np.linalg.norm(log_so3(np.swapaxes(Ra, 1, 2) @ Rb), axis=1)


def _tol_x(model, eq_ref, eq_exu):
    K, _ = tangent_free(model, eq_ref)
    kinv = 1.0 / np.linalg.eigvalsh(K.toarray()).min()
    assert kinv > 0
    return 2 * kinv * (eq_ref.residual_norm + 2 * eq_exu.residual_norm) + 1e-13


def _compare(model, settings=TIGHT):
    ref = ReferenceEngine().solve(model, settings)
    exu = _exudyn().solve(model, settings)
    assert ref.converged and exu.converged, (ref.engine["message"], ref.residual_norm, exu.residual_norm)
    tol = _tol_x(model, ref, exu)
    assert np.abs(ref.position - exu.position).max() <= tol
    assert _rot_diff(ref.rotation, exu.rotation).max() <= tol
    u_ref = joint_displacements(model, ref.position, ref.rotation)
    u_exu = RxyzAssembly(model).joint_displacements(exu.q)
    assert np.abs(u_ref - u_exu).max() <= 3 * tol
    return ref, exu, tol


def _translation_reactions_agree(model, ref, exu):
    rt = {(r["bone"], r["dof"]): r["value"] for r in ref.reactions if r["dof"] in ("ux", "uy", "uz")}
    et = {(r["bone"], r["dof"]): r["value"] for r in exu.reactions if r["dof"] in ("ux", "uy", "uz")}
    assert rt.keys() == et.keys() and rt
    tol = np.sqrt(model.n_bones) * (ref.residual_norm + exu.residual_norm) + 1e-9
    for key in rt:
        assert abs(rt[key] - et[key]) <= tol, key


# ----------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("which", ["chain", "bilinear", "tissue"])
def test_taylor_gradient_and_tangent(rng, which):
    """Along the retraction: Pi(x (+) h v) - Pi - h g.v = O(h^2); minus 1/2 h^2 v.Hv: O(h^3)."""
    if which == "tissue":
        m = _tissue_model(rng)
    else:
        m = _chain(rng, law="linear_axis_angle" if which == "chain" else "bilinear_asymmetric")
    S = ReferenceSystem(m)
    d0 = rng.normal(size=S.ndof) * (0.002 if which == "tissue" else 0.1)
    s = S.retract(S.rest_state(), d0)
    E0, g, H = S.energy(s, 0.7), S.gradient(s, 0.7), S.hessian(s, 0.7)
    v = rng.normal(size=S.ndof) * (0.02 if which == "tissue" else 1.0)
    hs = 1e-2 * 0.5 ** np.arange(5)
    r1, r2 = [], []
    for h in hs:
        e = S.energy(S.retract(s, h * v), 0.7) - E0 - h * g @ v
        r1.append(abs(e))
        r2.append(abs(e - 0.5 * h * h * v @ (H @ v)))
    s1 = np.polyfit(np.log(hs), np.log(r1), 1)[0]
    s2 = np.polyfit(np.log(hs), np.log(r2), 1)[0]
    assert 1.9 < s1 < 2.1
    assert s2 > 2.8


def test_tangent_is_symmetrised_gradient_derivative(rng):
    """H = sym(Dg) and skew(Dg) = -1/2 [g_phi]x per bone (the BCH correction), Dg by central
    differences of the gradient along the retraction."""
    m = _tissue_model(rng)
    S = ReferenceSystem(m)
    s = S.retract(S.rest_state(), rng.normal(size=S.ndof) * 0.004)
    g, H = S.gradient(s), S.hessian(s).toarray()
    h = 1e-7
    Dg = np.column_stack([(S.gradient(S.retract(s, h * e)) - S.gradient(S.retract(s, -h * e))) / (2 * h)
                          for e in np.eye(S.ndof)])
    scale = np.abs(H).max()
    tol = 1e-8 * scale  # central differences, h = 1e-7: truncation and round-off ~1e-9 relative
    assert np.abs(H - H.T).max() == 0.0
    assert np.abs(0.5 * (Dg + Dg.T) - H).max() < tol
    skew = np.zeros_like(H)
    for b in range(m.n_bones):
        i = 6 * b + 3
        skew[i:i + 3, i:i + 3] = -0.5 * hat(g[i:i + 3])
    assert np.abs(skew).max() > 100 * tol  # the correction is resolved by this check
    assert np.abs(0.5 * (Dg - Dg.T) - skew).max() < tol


# ----------------------------------------------------------------------------- closed forms
def _single(rng, F, M=None, R0=None, law="linear_axis_angle"):
    R0 = random_frame(rng) if R0 is None else R0
    coms = np.array([[0.0, 0.0, 0.0], [0.012, 0.05, -0.02]])
    o = np.array([0.004, 0.025, -0.006])
    pts, frc = [o], [F]
    if M is not None:
        a = np.cross(M, rng.normal(size=3))
        a *= 0.01 / np.linalg.norm(a)
        f = np.cross(M, a) / (2 * np.dot(a, a))
        pts += [o + a, o - a]
        frc += [f, -f]
    return chain_model(coms, o[None], R0[None], K6[None], registry.create("joint_law", law),
                       load_points=np.array(pts), load_forces=np.array(frc)), R0


def test_force_at_joint_origin_is_exactly_linear(rng):
    F = np.array([3.0, -40.0, 5.0])
    m, R0 = _single(rng, F)
    eq = ReferenceEngine().solve(m, SolveSettings())
    assert eq.converged
    u = joint_displacements(m, eq.position, eq.rotation)[0]
    assert np.allclose(u[:3], R0.T @ F / K6[:3], rtol=1e-9, atol=1e-15)
    assert np.abs(u[3:]).max() < 1e-12
    assert np.allclose(eq.q[6:9], eq.position[1] - m.com[1]) and np.allclose(eq.q[9:], log_so3(eq.rotation[1:])[0])


@pytest.mark.parametrize("direction", range(3, 6))
def test_small_moment_first_order(rng, direction):
    """theta = k^-1 R0^T M to first order (relative error O(|theta|) ~ 1e-4)."""
    R0 = random_frame(rng)
    w = np.zeros(3)
    w[direction - 3] = 1e-4 * K6[direction]
    m, _ = _single(rng, np.zeros(3), M=R0 @ w, R0=R0)
    eq = ReferenceEngine().solve(m, SolveSettings())
    u = joint_displacements(m, eq.position, eq.rotation)[0]
    expected = w / K6[3:]
    assert np.abs(u[3:] - expected).max() < 2e-3 * np.abs(expected).max()
    assert abs(u[direction] - expected[direction - 3]) < 1e-3 * np.abs(expected).max()


def test_zero_load_gives_rest_pose(rng):
    m, _ = _single(rng, np.zeros(3))
    eq = ReferenceEngine().solve(m, SolveSettings())
    assert eq.converged and eq.newton_iterations == 0
    assert np.all(eq.q == 0.0)
    assert np.array_equal(eq.position, m.com) and np.array_equal(eq.rotation, np.broadcast_to(np.eye(3), (2, 3, 3)))


def test_springs_in_series():
    coms = np.array([[0, 0, 0], [0, 0.03, 0], [0, 0.06, 0]], float)
    origins = np.array([[0, 0.015, 0], [0, 0.045, 0]], float)
    k = np.array([K6, 2 * K6])
    F = np.array([0.0, -50.0, 0.0])
    m = chain_model(coms, origins, np.array([np.eye(3)] * 2), k, registry.create("joint_law", "linear_axis_angle"),
                    load_points=coms[2:], load_forces=F[None])
    eq = ReferenceEngine().solve(m, SolveSettings())
    assert np.isclose(eq.position[2, 1] - 0.06, F[1] * (1 / k[0, 1] + 1 / k[1, 1]), rtol=1e-10)
    assert np.isclose(eq.position[1, 1] - 0.03, F[1] / k[0, 1], rtol=1e-10)


# ----------------------------------------------------------------------------- vs Exudyn
@pytest.mark.parametrize("law", ["linear_axis_angle", "bilinear_asymmetric"])
def test_chain_agrees_with_exudyn(rng, law):
    m = _chain(rng, law=law)
    ref, exu, tol = _compare(m)
    rot = np.linalg.norm(log_so3(ref.rotation), axis=1)
    assert 0.1 < rot[1] and rot.max() < 0.8  # a genuinely nonlinear case
    _translation_reactions_agree(m, ref, exu)
    # bone 0 is fixed at rest, where Exudyn's G = I: rotation reactions are moments there
    rr = [r["value"] for r in ref.reactions if r["dof"] in ("mx", "my", "mz")]
    er = [r["value"] for r in exu.reactions if r["dof"] in ("a", "b", "c")]
    Fl = np.abs(m.loads.bone_force).sum()
    assert np.allclose(rr, er, rtol=0, atol=np.sqrt(m.n_bones) * 1.1 * (ref.residual_norm + exu.residual_norm)
                       + Fl * tol + 1e-9)


def test_hinge_support_agrees_with_exudyn(rng):
    """The last bone on a hinge about global x with y, z translation fixed (the paper's pelvis)."""
    m = _chain(rng, n=4)
    m.supports.append(Support(bone=3, translation=(0, 2), rotation=(1, 2)))
    ref, exu, tol = _compare(m)
    phi = log_so3(ref.rotation[3])
    assert abs(phi[0]) > 1e-3 and np.abs(phi[1:]).max() < 1e-15  # an exact hinge about x
    _translation_reactions_agree(m, ref, exu)
    # Exudyn's angle reactions are G^T m with G = [e_x, Rx(a) e_y, Rx(a) e_z] on this hinge
    a = exu.q[6 * 3 + 3]
    Rx = exp_so3(np.array([a, 0.0, 0.0]))
    mvec = np.zeros(3)
    for r in ref.reactions:
        if r["bone"] == "B3" and r["dof"] in ("my", "mz"):
            mvec["xyz".index(r["dof"][1])] = r["value"]
    lam = {r["dof"]: r["value"] for r in exu.reactions if r["bone"] == "B3"}
    conv = (Rx @ np.eye(3)[:, 1:]).T @ mvec
    scale = np.abs(mvec).max()
    assert scale > 1e-3
    # the moments differ from the solution by |m| * (pose difference) plus the residuals
    atol = scale * tol + 10 * (ref.residual_norm + exu.residual_norm) + 1e-12
    assert np.allclose(conv, [lam["b"], lam["c"]], rtol=0, atol=atol)
    assert np.abs(mvec[1:] - [lam["b"], lam["c"]]).max() > 1e3 * atol  # unconverted they differ


def test_tissue_model_agrees_with_exudyn(rng):
    m = _tissue_model(rng)
    ref, exu, tol = _compare(m)
    # node positions: attached ones follow the poses, free ones are coordinates
    assert np.abs(ref.nodes - exu.nodes).max() <= tol * (1 + 0.1)
    free_disp = np.linalg.norm(ref.nodes[m.tissue.free] - m.tissue.mesh.nodes[m.tissue.free], axis=1)
    assert free_disp.max() > 2e-3  # 10 % strain: a nonlinear tissue case
    _translation_reactions_agree(m, ref, exu)
    # the reactions balance the total load (the joint and tissue forces are internal)
    R = np.array([r["value"] for r in ref.reactions[:3]])
    assert np.allclose(R, -m.loads.total_force(), atol=np.sqrt(2) * ref.residual_norm + 1e-12)
    # both engines check the equilibrium they reached for stability, on their own tangents
    from exutorso.solvers import linalg

    for eq in (ref, exu):
        fs = eq.engine["final_stability"]
        assert fs["load_factor"] == 1.0
        if not linalg.why_unavailable("pardiso"):
            assert fs["negative_eigenvalues"] == 0 and fs["checked_by"] == "pardiso"


# ----------------------------------------------------------------------------- solver
def test_newton_converges_quadratically(rng):
    """Full Newton steps on a nonlinear chain (rotations up to 0.2 rad).

    Quadratic convergence: the Newton step (the error estimate) obeys
    ``s_{k+1} <= M s_k^2`` with ``M ~ |K^-1| |d3 Pi| / 2 ~ 1e2`` per metre here
    (rotation stiffness ~50 N*m/rad, translational ~1e6 N/m at levers ~0.03 m); a linearly
    converging solver (a wrong tangent, ratio rho) has ``s_{k+1} / s_k^2 = rho / s_k``,
    which exceeds ``1e3`` once ``s_k < rho * 1e-3``. The residual's contraction ratio falls
    towards zero (it stays near rho for a linear method)."""
    m = _chain(rng, force=(60.0, 20.0, -30.0))
    eq = ReferenceEngine(line_search=False).solve(m, SolveSettings(load_steps=1, rel_tol=1e-14, abs_tol=1e-9,
                                                                   max_iterations=30))
    assert eq.converged
    assert np.all(np.array(eq.engine["step_lengths"][0]) == 1.0)
    s = np.array(eq.engine["step_norms"][0])
    tail = [(a, b) for a, b in zip(s[:-1], s[1:]) if a < 1e-2]
    assert len(tail) >= 2 and min(a for a, _ in tail) < 1e-5
    for a, b in tail:
        assert b <= 1e3 * a * a, (a, b)
    r = np.array(eq.engine["residuals"][0])
    pre = r[r > 1e-8]  # above the rounding floor (~1e-11 N here)
    ratio = pre[1:] / pre[:-1]
    assert ratio[-1] < 1e-4 and ratio[-1] < 0.1 * ratio[-2]


def test_nonconvergence_is_reported(rng):
    m = _chain(rng)
    s = SolveSettings(load_steps=1, rel_tol=1e-14, abs_tol=1e-12, max_iterations=2)
    eq = ReferenceEngine().solve(m, s)
    assert not eq.converged
    assert eq.residual_norm > s.abs_tol
    assert "without convergence" in eq.engine["message"] and eq.engine["load_factor"] == 0.0
    # the same diagnosis as the Exudyn backend's: status, reason, history, stability, load path
    e = eq.engine
    assert e["status"] == "failed" and e["reason"] == "iteration_limit"
    assert [h["iteration"] for h in e["history"]] == [0, 1, 2] and e["history"][0]["load_factor"] == 1.0
    assert e["stability"]["verdict"] == "positive_definite" and e["load_path"]["points"][0]["stiffness_ratio"] == 1.0
    assert np.allclose(eq.position, m.com)  # the last equilibrium (rest), not the failed iterate


@pytest.mark.parametrize("solver", ["spsolve", "dense"])
def test_linear_solvers_agree(rng, solver):
    m = _chain(rng, n=4)
    a = ReferenceEngine().solve(m, TIGHT)
    b = ReferenceEngine(linear_solver=solver).solve(m, TIGHT)
    assert np.abs(a.position - b.position).max() < 1e-12 and _rot_diff(a.rotation, b.rotation).max() < 1e-12


def test_invalid_options_and_supports(rng):
    with pytest.raises(ValueError, match="linear_solver"):
        ReferenceEngine(linear_solver="cg")
    with pytest.raises(ValueError, match="unknown option"):
        ReferenceEngine(threads=2)
    m = _chain(rng, n=3)
    m.supports.append(Support(bone=2, translation=(), rotation=(1,)))
    with pytest.raises(ValueError, match="exactly one rotation axis"):
        ReferenceEngine().solve(m, SolveSettings())


def test_linearization_sensitivities_agree_with_exudyn(rng):
    """S = -Z K^-1 dg/dxi does not depend on the coordinates: the reference engine's
    (global rotation increments) equals the Exudyn backend's (Rxyz angles), on the tissue
    model with corners on bone 1 and the ungrouped joint ratios plus mu and lambda."""
    from exutorso.geometry.features import FeatureLayout
    from exutorso.mechanics.params import parameterisation
    from exutorso.analysis.sensitivity import sensitivity_matrix

    m = _tissue_model(rng)
    corners = np.array([[0.01, 0.0, 0.01], [-0.01, 0.005, 0.0], [0.0, 0.0, -0.02]])
    m.features = FeatureLayout(bone_index=np.array([1, 1, 1]), bone_name=np.array(["B1"] * 3), local=corners)
    par = parameterisation(m.joints.names, m.joints.types, mode="ungrouped")
    ref_eng, exu_eng = ReferenceEngine(), _exudyn()
    ref, exu = ref_eng.solve(m, TIGHT), exu_eng.solve(m, TIGHT)
    S_ref = sensitivity_matrix(ref_eng.linearize(m, ref, par), par).S
    S_exu = sensitivity_matrix(exu_eng.linearize(m, exu, par), par).S
    assert np.abs(S_ref).max() > 0
    # both at equilibria within ~1e-13 of each other; K and G are exact to ~1e-9 (FD geometric term)
    assert np.allclose(S_ref, S_exu, rtol=0, atol=1e-9 * np.abs(S_exu).max())  # measured 1.4e-12
