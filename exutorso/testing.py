"""Contract suites: the checks every plugin of a kind must pass.

A plugin author runs them on a new plugin; the project's tests run them over every
registered plugin (entry points, plugin files, run-time registrations), so a plugin is
tested the moment it is registered::

    from exutorso import testing

    @testing.parametrize("joint_law")        # every registered joint law, by name
    def test_joint_law_contract(name):
        testing.check_joint_law(testing.instance("joint_law", name))

    testing.check_plugin("joint_law", "my_law")   # or all the model-free checks of one plugin

What is checked, per kind:

* joint laws: zero energy and zero wrench at zero displacement; the wrench is the
  gradient of the energy and the tangent the derivative of the wrench (central
  differences and Taylor tests: the first-order remainder falls as ``h^2``); the
  tangent is symmetric; ``wrench_dk`` against central differences in ``k``; and the
  energy of a joint between two bones is invariant under a rigid motion of both
  (:func:`check_joint_rigid_motion`);
* tissue materials: a stress-free reference (``Psi(I) = 0``, ``P(I) = 0``);
  objectivity (``Psi(QF) = Psi(F)``, ``P(QF) = Q P(F)``); stress against the energy
  and the tangent against the stress (Taylor tests); the tangent's major symmetry;
  ``stress_dparams`` against central differences in ``mu`` and ``lam``;
* load scenarios: the loads have the documented shapes, finite values and valid bone
  indices (:func:`check_load`), the declared parameters' ``loads_dparams`` match central
  differences of ``build`` in each parameter (:func:`check_load_parameters`), and at an
  equilibrium the support reactions balance their resultant force
  (:func:`check_load_balance`);
* support sets: a table of known bones and axes, no single fixed rotation axis, and
  constraints that remove every rigid motion of the skeleton (rank 6);
* the options of every kind (:func:`check_options`): each declared
  :class:`~exutorso.contracts.Option` is valid (its default passes its own schema) and
  described, and a value outside its schema (a wrong type, a value not among the choices,
  a number outside the range, a list of the wrong length) is refused with a message that
  names the option, the value, the plugin and what is valid.

Sample points are drawn with ``np.random.default_rng(seed)``; displacements stay away
from zero by a fifth of their scale, so a law with a kink at zero (the bilinear one)
is checked where it is smooth. A failure raises ``AssertionError`` naming the plugin,
the check and the numbers. A plugin whose defaults cannot be instantiated may declare
the class attribute ``contract_options`` (a dict of options for these checks).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from . import registry

#: Typical displacement scale of a joint axis: [m, m, m, rad, rad, rad].
U_SCALE = np.array([1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.05])
#: Typical stiffness of a joint axis: [N/m, N/m, N/m, N*m/rad, N*m/rad, N*m/rad] (Table 1 magnitudes).
K_SCALE = np.array([2e5, 1e6, 2e5, 150.0, 140.0, 150.0])


def _fail(what: str, msg: str) -> None:
    raise AssertionError(f"{what}: {msg}")


def instance(kind: str, name: str, options: dict[str, Any] | None = None) -> Any:
    """A registered plugin instantiated for the checks (``contract_options`` unless given)."""
    cls = registry.get(kind, name)
    opts = dict(getattr(cls, "contract_options", {}) if options is None else options)
    return registry.create(kind, name, opts, where=f"contract suite ({kind} {name!r})")


def taylor_check(f: Callable, df: Callable, x: np.ndarray, dx: np.ndarray, what: str, h0: float = 0.1,
                 n: int = 8, min_slope: float = 1.8) -> list[float]:
    """Taylor test of a derivative: ``r(h) = |f(x + h dx) - f(x) - h df(x)[dx]|`` must fall
    as ``h^2``. ``df(x)`` returns the directional derivative along ``dx``. Returns the
    observed slopes; the last one (smallest steps) must reach ``min_slope``. A remainder at
    rounding level (``f`` linear along ``dx``) passes.
    """
    f0 = np.asarray(f(x), dtype=float)
    d0 = np.asarray(df(x), dtype=float)
    hs = h0 * 0.5 ** np.arange(n)
    r = np.array([np.linalg.norm(np.asarray(f(x + h * dx), float) - f0 - h * d0) for h in hs])
    scale = max(np.linalg.norm(f0), max(np.linalg.norm(h * d0) for h in hs), 1e-300)
    floor = 1e-11 * scale
    if np.all(r <= floor):
        return []
    slopes = []
    for a, b in zip(r[:-1], r[1:]):
        if a > floor * 100 and b > floor * 10:
            slopes.append(float(np.log2(a / b)))
    if not slopes:
        return []
    if slopes[-1] < min_slope:  # the asymptotic slope, at the smallest steps
        _fail(what, f"Taylor remainder does not fall as h^2 (slopes {np.round(slopes, 2).tolist()}, "
                    f"remainders {r.tolist()}): the derivative does not match the function")
    return slopes


def parametrize(kind: str):
    """``pytest.mark.parametrize("name", <every registered plugin of kind>)``, ids = names."""
    import pytest

    names = registry.available(kind)
    return pytest.mark.parametrize("name", names, ids=names)


def check_plugin(kind: str, name: str) -> None:
    """Every check of a plugin's contract that needs no model (joint laws, materials,
    supports, and the options of each); loads need a model (:func:`check_load`,
    :func:`check_load_balance`)."""
    check_options(kind, name)
    obj = instance(kind, name)
    if kind == "joint_law":
        check_joint_law(obj)
        check_joint_rigid_motion(obj)
    elif kind == "material":
        check_material(obj)
    elif kind == "support":
        check_support(obj)
    else:
        raise ValueError(f"check_plugin: {kind} plugins need a model; use check_load / check_load_balance, "
                         "or solve a case with the engine")


# ------------------------------------------------------------------ options
def _bad_values(opt: Any) -> list[Any]:
    """Values the schema of an option must refuse (none for an option that takes anything)."""
    t, bad = opt.value_type(), []
    if t is list:
        bad.append("not a list")
        if isinstance(opt.length, int):
            bad.append([opt.default[0] if opt.default else 0.0] * (opt.length + 1))
        item = opt.item_type()
        if opt.range is not None:
            lo, hi = opt.range
            v = lo - 1.0 if lo is not None else hi + 1.0
            n = opt.length if isinstance(opt.length, int) else max(len(opt.default), 1)
            bad.append([v] * n)
        elif item in (float, int, str):
            n = opt.length if isinstance(opt.length, int) else max(len(opt.default), 1)
            bad.append([{float: "x", int: 0.5, str: 1.0}[item]] * n)
        return bad
    if opt.choices is not None:
        return ["<not one of the choices>", 1.5]
    if t is bool:
        return ["yes", 1]
    if t in (int, float):
        bad.append("x")
        if t is int:
            bad.append(0.5)
        if opt.range is not None:
            lo, hi = opt.range
            bad.append(lo - 1 if lo is not None else hi + 1)
            bad.append(float("nan"))
        return bad
    if t is str:
        return [1.0]
    return []


def check_options(kind: str, name: str) -> None:
    """The plugin's option schema: every option declared as an
    :class:`~exutorso.contracts.Option` (or, in the older form, a plain default) is valid and,
    as an Option, described; the defaults resolve; and values outside the schema are
    refused, by the registry with the case file's key (and by a
    :class:`~exutorso.contracts.Configurable` constructed directly) in a message that names
    the option, the value, the plugin and what is valid."""
    from .contracts import Configurable, Option, OptionError, configure_problem, option_defaults, option_schema

    cls = registry.get(kind, name)
    what = f"{kind} plugin {name!r}"
    if not isinstance(cls.options, dict):
        _fail(what, f"options must be a dict name -> Option, got {type(cls.options).__name__}")
    for key, opt in cls.options.items():
        if not isinstance(opt, Option):
            continue  # a plain default: its type is the schema
        why = opt.declaration_problem()
        if why is not None:
            _fail(what, f"option {key!r}: {why}")
        if not opt.description.strip():
            _fail(what, f"option {key!r} has no description (the documentation and the error messages show it)")
    why = configure_problem(cls)
    if why is not None:
        _fail(what, why)
    resolved = registry.resolve_options(kind, name, {}, f"contract suite ({what})")
    if resolved != option_defaults(cls):
        _fail(what, f"the defaults resolve to {resolved}, the schema says {option_defaults(cls)}")
    for key, opt in option_schema(cls).items():
        for bad in _bad_values(opt):
            try:
                registry.resolve_options(kind, name, {key: bad}, "case.toml [table]", prefix="table.options.")
            except registry.PluginOptionError as exc:
                msg = str(exc)
                for word in (f"table.options.{key} = {bad!r}", repr(name), opt.valid() if opt.problem(bad)[0] != ";"
                             else "valid: "):
                    if word not in msg:
                        _fail(what, f"the error for option {key} = {bad!r} does not say {word!r}: {msg}")
            else:
                _fail(what, f"option {key} = {bad!r} is outside its schema ({opt.valid()}) but was accepted")
            if isinstance(cls, type) and issubclass(cls, Configurable):
                try:
                    cls(**{key: bad})
                except OptionError as exc:
                    if exc.key != key:
                        _fail(what, f"constructed with {key} = {bad!r}, it refused option {exc.key!r}")
                else:
                    _fail(what, f"constructed with {key} = {bad!r} (outside its schema), it did not refuse it")


# ------------------------------------------------------------------ joint laws
def _joint_samples(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    mag = rng.uniform(0.2, 1.0, size=(n, 6)) * U_SCALE
    u = mag * rng.choice([-1.0, 1.0], size=(n, 6))
    k = K_SCALE * rng.uniform(0.5, 2.0, size=(n, 6))
    return u, k


def check_joint_law(law: Any, seed: int = 0, n: int = 8) -> None:
    """Every check of the joint-law contract that needs no model (see the module docstring)."""
    name = f"joint law {type(law).name!r}"
    rng = np.random.default_rng(seed)
    u, k = _joint_samples(rng, n)
    z = np.zeros_like(u)
    e0, w0 = np.asarray(law.energy(z, k)), np.asarray(law.wrench(z, k))
    if e0.shape != (n,) or w0.shape != (n, 6):
        _fail(name, f"energy and wrench must have shapes ({n},) and ({n}, 6), got {e0.shape} and {w0.shape}")
    if np.max(np.abs(e0)) > 0 or np.max(np.abs(w0)) > 0:
        _fail(name, f"energy {e0.max()} and wrench {np.abs(w0).max()} must vanish at zero displacement")
    H = np.asarray(law.tangent(u, k))
    D = np.asarray(law.wrench_dk(u, k))
    if H.shape != (n, 6, 6) or D.shape != (n, 6, 6):
        _fail(name, f"tangent and wrench_dk must be ({n}, 6, 6), got {H.shape} and {D.shape}")
    if not np.allclose(H, np.swapaxes(H, 1, 2), rtol=1e-12, atol=1e-12 * np.abs(H).max()):
        _fail(name, "the tangent is not symmetric (it must be the Hessian of the energy)")
    w = np.asarray(law.wrench(u, k))
    # central differences: wrench = dE/du, tangent = dw/du, wrench_dk = dw/dk
    for a in range(6):
        h = 1e-6 * U_SCALE[a]
        e = np.zeros(6)
        e[a] = h
        g = (law.energy(u + e, k) - law.energy(u - e, k)) / (2 * h)
        if not np.allclose(g, w[:, a], rtol=1e-5, atol=1e-8 * np.abs(w).max()):
            _fail(name, f"wrench[:, {a}] is not dE/du_{a}: {w[:, a]} against central differences {g}")
        dw = (law.wrench(u + e, k) - law.wrench(u - e, k)) / (2 * h)
        if not np.allclose(dw, H[:, :, a], rtol=1e-5, atol=1e-7 * np.abs(H).max()):
            _fail(name, f"tangent[:, :, {a}] is not dw/du_{a} (max error {np.abs(dw - H[:, :, a]).max():.3g})")
        hk = 1e-6 * k[:, a:a + 1]
        ek = np.zeros((n, 6))
        ek[:, a:a + 1] = hk
        dwk = (law.wrench(u, k + ek) - law.wrench(u, k - ek)) / (2 * hk)
        if not np.allclose(dwk, D[:, :, a], rtol=1e-5, atol=1e-8 * np.abs(D).max()):
            _fail(name, f"wrench_dk[:, :, {a}] is not dw/dk_{a} (max error {np.abs(dwk - D[:, :, a]).max():.3g})")
    check_law_parameters(law, u, k)
    du = rng.normal(size=u.shape) * U_SCALE
    taylor_check(lambda x: law.energy(x, k), lambda x: np.sum(law.wrench(x, k) * du, axis=-1), u, du,
                 f"{name} (energy -> wrench)")
    taylor_check(lambda x: law.wrench(x, k), lambda x: np.einsum("nij,nj->ni", law.tangent(x, k), du), u, du,
                 f"{name} (wrench -> tangent)")


def check_law_parameters(law: Any, u: np.ndarray, k: np.ndarray) -> None:
    """The law's declared parameters: values within range and ``wrench_dparams`` against
    central differences of the wrench in each (non-zero) parameter."""
    params = getattr(law, "parameters", None) or {}
    if not params:
        return
    name = f"joint law {type(law).name!r}"
    vals = law.param_values()
    if set(vals) != set(params):
        _fail(name, f"param_values() gives {sorted(vals)}, it declares {sorted(params)}")
    W = np.asarray(law.wrench_dparams(u, k))
    if W.shape != u.shape + (len(params),):
        _fail(name, f"wrench_dparams must be {u.shape + (len(params),)}, got {W.shape}")
    for i, (p, spec) in enumerate(params.items()):
        lo, hi = spec["range"]
        v = vals[p]
        if not lo <= v <= hi:
            _fail(name, f"parameter {p} = {v} outside its range [{lo}, {hi}]")
        h = 1e-6 * (abs(v) if v != 0 else max(hi - lo, 1e-12) * 1e-3)
        if v - h < lo or v + h > hi:
            continue
        fd = (law.with_param_values(**{p: v + h}).wrench(u, k) - law.with_param_values(**{p: v - h}).wrench(u, k)) / (2 * h)
        if not np.allclose(fd, W[:, :, i], rtol=1e-5, atol=1e-8 * max(np.abs(fd).max(), np.abs(W).max(), 1e-300)):
            _fail(name, f"wrench_dparams[..., {i}] ({p}) differs from central differences by "
                        f"{np.abs(fd - W[:, :, i]).max():.3g}")


def check_joint_rigid_motion(law: Any, seed: int = 0) -> None:
    """Energy and joint displacement of a joint between two bones are unchanged when a
    rigid motion moves both bones (the law sees only the relative displacement)."""
    from scipy.spatial.transform import Rotation

    from .analytic import chain_model, random_frame
    from .mechanics.assembly import RxyzAssembly
    from .mechanics.rotations import rxyz

    name = f"joint law {type(law).name!r}"
    rng = np.random.default_rng(seed)
    coms = np.array([[0.0, 0.0, 0.0], [0.01, 0.03, -0.005]])
    model = chain_model(coms, origins=[[0.004, 0.015, 0.0]], frames=[random_frame(rng)],
                        k=[K_SCALE * rng.uniform(0.5, 2, 6)], joint_law=law)
    asm = RxyzAssembly(model)
    q = np.concatenate([rng.normal(size=6) * [1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.05] for _ in range(2)])
    Q = random_frame(rng)
    t = rng.normal(size=3) * 0.05
    q2 = q.copy()
    for b in range(2):
        p = coms[b] + q[6 * b:6 * b + 3]
        A = rxyz(q[6 * b + 3:6 * b + 6][None])[0]
        q2[6 * b:6 * b + 3] = Q @ p + t - coms[b]
        q2[6 * b + 3:6 * b + 6] = Rotation.from_matrix(Q @ A).as_euler("XYZ")
    u1, u2 = asm.joint_displacements(q), asm.joint_displacements(q2)
    if not np.allclose(u1, u2, atol=1e-10):
        _fail(name, f"joint displacement changed under a rigid motion: {u1} -> {u2}")
    e1, e2 = asm.joints_energy(q), asm.joints_energy(q2)
    if not np.isclose(e1, e2, rtol=1e-8, atol=1e-14):
        _fail(name, f"joint energy changed under a rigid motion of both bones: {e1} -> {e2}")


# ------------------------------------------------------------------ materials
def _random_F(rng: np.random.Generator, n: int, amp: float = 0.15) -> np.ndarray:
    F = np.eye(3) + amp * rng.normal(size=(n, 3, 3))
    bad = np.linalg.det(F) <= 0.3
    F[bad] = np.eye(3)
    return F


def check_material(mat: Any, mu: float = 10.7e3, lam: float = 42.9e3, seed: int = 0, n: int = 6) -> None:
    """Every check of the material contract (see the module docstring)."""
    from .analytic import random_frame

    name = f"material {type(mat).name!r}"
    declared = getattr(mat, "parameters", None)
    if declared and set(declared) != {"mu", "lambda"}:
        _fail(name, f"a material's parameters are mu and lambda (stress_dparams), it declares {sorted(declared)}")
    rng = np.random.default_rng(seed)
    identity = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    psi0, P0 = np.asarray(mat.energy_density(identity, mu, lam)), np.asarray(mat.stress(identity, mu, lam))
    if np.max(np.abs(psi0)) > 1e-9 * mu or np.max(np.abs(P0)) > 1e-9 * mu:
        _fail(name, f"the reference is not stress-free: Psi(I) = {psi0.max()}, |P(I)| = {np.abs(P0).max()}")
    F = _random_F(rng, n)
    psi, P, C = mat.energy_density(F, mu, lam), mat.stress(F, mu, lam), mat.tangent(F, mu, lam)
    if np.shape(psi) != (n,) or np.shape(P) != (n, 3, 3) or np.shape(C) != (n, 3, 3, 3, 3):
        _fail(name, f"shapes: energy {np.shape(psi)}, stress {np.shape(P)}, tangent {np.shape(C)} "
                    f"(expected ({n},), ({n}, 3, 3), ({n}, 3, 3, 3, 3))")
    Q = np.array([random_frame(rng) for _ in range(n)])
    QF = Q @ F
    if not np.allclose(mat.energy_density(QF, mu, lam), psi, rtol=1e-10, atol=1e-10 * mu):
        _fail(name, "not objective: Psi(QF) != Psi(F) for a rotation Q")
    if not np.allclose(mat.stress(QF, mu, lam), Q @ P, rtol=1e-9, atol=1e-9 * mu):
        _fail(name, "not objective: P(QF) != Q P(F) for a rotation Q")
    Cm = C.reshape(n, 9, 9)
    if not np.allclose(Cm, np.swapaxes(Cm, 1, 2), rtol=1e-10, atol=1e-10 * np.abs(Cm).max()):
        _fail(name, "the tangent lacks major symmetry (dP_iJ/dF_kL = dP_kL/dF_iJ)")
    dF = 0.1 * rng.normal(size=F.shape)
    taylor_check(lambda X: mat.energy_density(X, mu, lam),
                 lambda X: np.einsum("nij,nij->n", mat.stress(X, mu, lam), dF), F, dF, f"{name} (energy -> stress)")
    taylor_check(lambda X: mat.stress(X, mu, lam),
                 lambda X: np.einsum("nijkl,nkl->nij", mat.tangent(X, mu, lam), dF), F, dF,
                 f"{name} (stress -> tangent)")
    dmu, dlam = mat.stress_dparams(F, mu, lam)
    for label, got, fd in (
        ("mu", dmu, (mat.stress(F, mu * (1 + 1e-6), lam) - mat.stress(F, mu * (1 - 1e-6), lam)) / (2e-6 * mu)),
        ("lam", dlam, (mat.stress(F, mu, lam * (1 + 1e-6)) - mat.stress(F, mu, lam * (1 - 1e-6))) / (2e-6 * lam)),
    ):
        if not np.allclose(got, fd, rtol=1e-5, atol=1e-7 * max(np.abs(fd).max(), 1e-300)):
            _fail(name, f"stress_dparams ({label}) differs from central differences by {np.abs(got - fd).max():.3g}")


# ------------------------------------------------------------------ supports
def rigid_motion_rank(table: dict[str, dict[str, list[str]]], bone_names: list[str], com: np.ndarray) -> int:
    """Rank of the support constraints on the 6 rigid motions of the whole skeleton
    (translation ``t`` and small rotation ``w`` about the origin: bone ``b`` moves by
    ``t + w x c_b`` and turns by ``w``). 6 means no rigid motion is left free."""
    ax = {"x": 0, "y": 1, "z": 2}
    rows = []
    for bone, spec in table.items():
        c = com[bone_names.index(bone)]
        # d(t + w x c)/d(t, w) = [I, -[c]x]
        skew_c = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
        J = np.hstack([np.eye(3), -skew_c])
        rows += [J[ax[a]] for a in spec.get("translation", [])]
        rows += [np.eye(6)[3 + ax[a]] for a in spec.get("rotation", [])]
    return int(np.linalg.matrix_rank(np.array(rows))) if rows else 0


def skeleton_layout() -> tuple[list[str], np.ndarray]:
    """Bone names of the torso skeleton and typical centres of mass [m] (a spine of 0.45 m
    above the pelvis, ribs to the sides), for support checks without a subject."""
    from .case import skeleton_bones

    names = skeleton_bones()
    com = np.zeros((len(names), 3))
    for i, b in enumerate(names):
        if b[0] in "TL" and b[1:].isdigit():
            level = int(b[1:]) + (12 if b[0] == "L" else 0)  # 1..17
            com[i] = [0.0, 0.50 - 0.026 * level, -0.04]
        elif b == "pelvis":
            com[i] = [0.0, 0.0, 0.0]
        elif b == "sternum":
            com[i] = [0.0, 0.38, 0.09]
        else:
            side, lev = (1.0 if b[4] == "L" else -1.0), int(b[5:])
            com[i] = [side * 0.12, 0.50 - 0.026 * lev - 0.03, 0.0]
    return names, com


def check_support(sup: Any, bone_names: list[str] | None = None, com: np.ndarray | None = None) -> dict:
    """The support set is a valid table that removes every rigid motion; returns the table."""
    from .case import CaseError, _validate_supports

    name = f"support set {type(sup).name!r}"
    if bone_names is None or com is None:
        bone_names, com = skeleton_layout()
    table = sup.fixed(list(bone_names))
    if not isinstance(table, dict) or not table:
        _fail(name, f"fixed() must return a non-empty table {{bone: {{translation, rotation}}}}, got {table!r}")
    unknown = [b for b in table if b not in bone_names]
    if unknown:
        _fail(name, f"fixes unknown bones {unknown}")
    try:
        _validate_supports({b: dict(s) for b, s in table.items()}, name, prefix="bone")
    except CaseError as exc:
        _fail(name, str(exc))
    rank = rigid_motion_rank(table, list(bone_names), np.asarray(com))
    if rank < 6:
        _fail(name, f"its constraints leave {6 - rank} rigid motion(s) of the skeleton free (rank {rank} of 6)")
    return table


# ------------------------------------------------------------------ loads
def check_load(scenario: Any, context: Any) -> Any:
    """The scenario builds loads of the documented shapes on ``context``; returns them."""
    from .mechanics.loads import Loads

    name = f"load scenario {type(scenario).name!r}"
    L = scenario.build(context)
    if not isinstance(L, Loads):
        _fail(name, f"build() must return exutorso.mechanics.loads.Loads, got {type(L).__name__}")
    m = len(L.bone)
    if np.shape(L.bone_point) != (m, 3) or np.shape(L.bone_force) != (m, 3):
        _fail(name, f"bone_point and bone_force must be ({m}, 3), got {np.shape(L.bone_point)}, "
                    f"{np.shape(L.bone_force)}")
    if m and (np.min(L.bone) < 0 or np.max(L.bone) >= len(context.bone_names)):
        _fail(name, f"bone indices outside 0..{len(context.bone_names) - 1}")
    if L.node_force is not None:
        if context.skin is None:
            _fail(name, "loads tissue nodes although the model has no soft tissue")
        if np.shape(L.node_force) != (context.n_nodes, 3):
            _fail(name, f"node_force must be ({context.n_nodes}, 3), got {np.shape(L.node_force)}")
    arrays = [L.bone_point, L.bone_force] + ([L.node_force] if L.node_force is not None else [])
    if not all(np.all(np.isfinite(a)) for a in arrays) or not np.isfinite(L.total()):
        _fail(name, "loads hold non-finite values")
    return L


def check_load_parameters(scenario: Any, context: Any, rel_step: float = 1e-4) -> dict[str, float]:
    """The scenario's declared parameters: values within range, and ``loads_dparams``
    (``d(loads)/dtheta``) against central differences of ``build`` in each parameter, on
    ``context``. The derivative keeps the loads' bone indices and application points.
    Returns the largest difference per parameter relative to the derivative's size.
    A scenario without parameters passes with ``{}``."""
    params = getattr(scenario, "parameters", None) or {}
    params = {p: s for p, s in params.items() if s.get("differentiable", True)}
    if not params:
        return {}
    name = f"load scenario {type(scenario).name!r}"
    vals = scenario.param_values()
    if set(vals) != set(params):
        _fail(name, f"param_values() gives {sorted(vals)}, it declares {sorted(params)}")
    names = list(params)
    L0 = scenario.build(context)
    D = scenario.loads_dparams(context, names)
    if len(D) != len(names):
        _fail(name, f"loads_dparams gave {len(D)} derivatives for the {len(names)} parameters {names}")
    out = {}
    for p, dL in zip(names, D):
        lo, hi = params[p]["range"]
        v = vals[p]
        if not lo <= v <= hi:
            _fail(name, f"parameter {p} = {v} outside its range [{lo}, {hi}]")
        if not np.array_equal(np.asarray(dL.bone), np.asarray(L0.bone)) or \
                not np.allclose(dL.bone_point, L0.bone_point, rtol=0, atol=1e-12):
            _fail(name, f"loads_dparams ({p}) must keep the bones and application points of build()")
        if (dL.node_force is None) != (L0.node_force is None):
            _fail(name, f"loads_dparams ({p}) must give node forces exactly when build() does")
        h = rel_step * (abs(v) if v != 0 else max(hi - lo, 1e-12) * 1e-3)
        if v - h < lo or v + h > hi:
            continue
        Lp, Lm = (scenario.with_param_values(**{p: v + s * h}).build(context) for s in (1, -1))
        parts = [("bone_force", Lp.bone_force, Lm.bone_force, dL.bone_force)]
        if L0.node_force is not None:
            parts.append(("node_force", Lp.node_force, Lm.node_force, dL.node_force))
        worst = 0.0
        for what, fp, fm, d in parts:
            fd = (np.asarray(fp, float) - np.asarray(fm, float)) / (2 * h)
            d = np.asarray(d, float)
            if fd.shape != d.shape:
                _fail(name, f"loads_dparams ({p}): {what} has shape {d.shape}, build() gives {fd.shape}")
            scale = max(np.abs(fd).max(initial=0.0), np.abs(d).max(initial=0.0), 1e-300)
            err = float(np.abs(fd - d).max(initial=0.0)) / scale
            if err > 1e-6:
                _fail(name, f"loads_dparams ({p}): {what} differs from central differences of build() by "
                            f"{err:.3g} of its size")
            worst = max(worst, err)
        out[p] = worst
    return out


def check_load_balance(model: Any, eq: Any, rtol: float = 1e-6) -> None:
    """Global force balance at an equilibrium: the translation reactions of the supports
    and the resultant of the loads sum to zero on every globally fixed axis (all three for
    supports that fix some bone's translations along x, y and z)."""
    name = f"load scenario {model.plugins.get('load', {}).get('name', '?')!r}"
    if not eq.converged:
        _fail(name, "the equilibrium did not converge; cannot check the force balance")
    R = np.zeros(3)
    for r in eq.reactions:
        if r["dof"] in ("ux", "uy", "uz"):
            R["xyz".index(r["dof"][1])] += r["value"]
    F = model.loads.total_force()
    scale = max(model.loads.magnitude_sum(), 1e-12)
    if np.linalg.norm(R + F) > rtol * scale + 1e-8:
        _fail(name, f"reactions {R} do not balance the load resultant {F} (N)")
