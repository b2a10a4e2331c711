"""The Exudyn engine backend.

Model in Exudyn 1.13.6 (see ``shared`` engine notes for the measurements behind it):

* every bone is an ``ObjectRigidBody`` on a ``NodeRigidBodyRxyz`` with reference
  rotation I (coordinates: displacement and Tait-Bryan angles from rest; far from the
  Rxyz singularity at 90 deg);
* the 61 joints (and the dead loads at bone points) are one ``ObjectGenericODE2`` on
  all bone nodes, whose force and sparse-Jacobian user functions evaluate the joint-law
  plugin with the paper's exact law (translation in the joint frame, axis-angle
  rotation) and its exact tangent (:mod:`exutorso.assembly`). Exudyn's
  ``ObjectConnectorRigidBodySpringDamper`` measures rotation with Tait-Bryan angles
  (non-intrinsic) or mixes translation into an SE(3) logarithm (intrinsic), and has a
  numerical, slightly unsymmetric Jacobian, so it is not used;
* the soft tissue is a second ``ObjectGenericODE2`` on all bone nodes and the free
  tissue ``NodePoint`` s; nodes sampled on bones are not Exudyn nodes, they sit at
  ``p_b + A_b r`` (exact rigid attachment, no Lagrange multipliers);
* supports are ``CoordinateConstraint`` s between a ground node and Rxyz coordinates
  (linear, with an exact constant Jacobian);
* loads are scaled by the load factor inside the user functions (Exudyn does not scale
  user-function forces), and the static solver runs ``load_steps`` steps with
  ``EigenSparse``.
"""

from __future__ import annotations

import time
import weakref

import numpy as np
import scipy.sparse as sp

import exudyn as exu
from exudyn.utilities import InertiaSphere, ObjectGenericODE2, NodePoint, NodePointGround
from exudyn.utilities import MarkerNodeCoordinate, CoordinateConstraint

from exutorso.assembly import FreeTangent, RxyzAssembly
from exutorso.equilibrium import Equilibrium, SolveSettings
from exutorso.linearization import Linearization, rxyz_linearization


def _container(K: sp.spmatrix, factor: float) -> "exu.MatrixContainer":
    K = (K * factor).tocsr()
    K.eliminate_zeros()
    return exu.MatrixContainer(K)


class ExudynSystem:
    """An assembled Exudyn system for a model (kept for residual/Jacobian queries)."""

    def __init__(self, model, settings: SolveSettings, threads: int = 1):
        self.model = model
        self.asm = asm = RxyzAssembly(model)
        self.SC = exu.SystemContainer()
        self.mbs = mbs = self.SC.AddSystem()
        self.calls = {"force": 0, "jacobian": 0, "force_s": 0.0, "jacobian_s": 0.0}
        self._free_tangent = None

        self.bone_nodes = []
        for c in model.com:
            d = mbs.CreateRigidBody(
                inertia=InertiaSphere(1.0, 0.05),
                referencePosition=list(c),
                referenceRotationMatrix=np.eye(3),
                nodeType=exu.NodeType.RotationRxyz,
                returnDict=True,
            )
            self.bone_nodes.append(d["nodeNumber"])

        skel_force, skel_jac = self._user_functions("skeleton_force", "skeleton_stiffness")
        self.skeleton = mbs.AddObject(
            ObjectGenericODE2(nodeNumbers=self.bone_nodes, forceUserFunction=skel_force, jacobianUserFunction=skel_jac)
        )

        self.tissue_nodes = []
        if model.tissue is not None:
            X = model.tissue.mesh.nodes
            for i in model.tissue.free:
                self.tissue_nodes.append(mbs.AddNode(NodePoint(referenceCoordinates=list(X[i]))))

            tis_force, tis_jac = self._user_functions("tissue_force", "tissue_stiffness")
            self.tissue = mbs.AddObject(
                ObjectGenericODE2(
                    nodeNumbers=self.bone_nodes + self.tissue_nodes,
                    forceUserFunction=tis_force,
                    jacobianUserFunction=tis_jac,
                )
            )

        ground = mbs.AddNode(NodePointGround(referenceCoordinates=[0, 0, 0]))
        mg = mbs.AddMarker(MarkerNodeCoordinate(nodeNumber=ground, coordinate=0))
        self.constraints = []  # (object, bone, coordinate index within the node)
        for s in model.supports:
            for c in list(s.translation) + [3 + a for a in s.rotation]:
                mb = mbs.AddMarker(MarkerNodeCoordinate(nodeNumber=self.bone_nodes[s.bone], coordinate=c))
                o = mbs.AddObject(CoordinateConstraint(markerNumbers=[mg, mb]))
                self.constraints.append((o, s.bone, c))

        mbs.Assemble()
        self.settings = self._settings(settings, threads)
        # Exudyn's global ODE2 order must match the assembly's layout (checked once here)
        idx = [mbs.GetNodeODE2Index(n) for n in self.bone_nodes + self.tissue_nodes]
        expected = list(range(0, 6 * len(self.bone_nodes), 6)) + list(
            range(6 * len(self.bone_nodes), asm.ndof, 3)
        )
        if idx != expected:
            raise RuntimeError("exudyn: unexpected ODE2 coordinate layout; the assembly cannot map coordinates")

    def _user_functions(self, force: str, stiffness: str):
        """Exudyn's force and sparse-Jacobian user functions for one GenericODE2 object
        (calling the methods named ``force`` and ``stiffness``), timed and counted in
        ``self.calls``. Exudyn passes ``q`` as a list of the object's coordinates; the
        Jacobian is ``fODE2 * stiffness`` (``fODE2 = -1`` in statics). The functions hold
        the system by a weak reference: Exudyn keeps them alive in C++, where Python's
        garbage collector cannot see the cycle back to the system (a strong reference
        would keep every solved system in memory)."""
        calls = self.calls
        ref = weakref.ref(self)

        def uf_force(mbs_, t, item, q, q_t):
            t0 = time.perf_counter()
            out = getattr(ref(), force)(np.asarray(q), t)
            calls["force"] += 1
            calls["force_s"] += time.perf_counter() - t0
            return out

        def uf_jacobian(mbs_, t, item, q, q_t, fODE2, fODE2_t):
            t0 = time.perf_counter()
            out = _container(getattr(ref(), stiffness)(np.asarray(q), t), fODE2)
            calls["jacobian"] += 1
            calls["jacobian_s"] += time.perf_counter() - t0
            return out

        return uf_force, uf_jacobian

    # ------------------------------------------------ the user functions' physics
    # (the force and sparse-Jacobian user functions handed to Exudyn call exactly these;
    # the fast Newton loop assembles its tangent from the same two pieces)
    def skeleton_force(self, qb: np.ndarray, t: float) -> np.ndarray:
        """``(6 nb,)`` RHS of the joints object: ``t f_bone_loads - f_joints`` [N, N*m]."""
        asm = self.asm
        return t * asm.bone_load_force(qb) - asm.joints_force(qb)

    def skeleton_stiffness(self, qb: np.ndarray, t: float) -> sp.csr_matrix:
        """``(6 nb, 6 nb)`` ``-d(skeleton_force)/dq`` (sparse, symmetric)."""
        asm = self.asm
        return asm.joints_stiffness(qb) + t * asm.bone_load_stiffness(qb)

    def tissue_force(self, q: np.ndarray, t: float) -> np.ndarray:
        """``(ndof,)`` RHS of the tissue object: ``t f_skin_loads - f_tissue``."""
        asm = self.asm
        return t * asm.node_load_force(q) - asm.tissue_force(q)

    def tissue_stiffness(self, q: np.ndarray, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` ``-d(tissue_force)/dq`` (sparse, symmetric)."""
        asm = self.asm
        return asm.tissue_stiffness(q) + t * asm.node_load_stiffness(q)

    def tangent(self, q: np.ndarray, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` tangent ``K = -d(f_ext t - f_int)/dq`` at load factor ``t``:
        the sum of the two user-function Jacobians that Exudyn's Newton would assemble
        (:meth:`skeleton_stiffness` and :meth:`tissue_stiffness` are its two parts)."""
        return self.asm.hessian(q, t)

    @property
    def free_tangent(self) -> FreeTangent:
        """The tangent on the free coordinates (supports eliminated), ``free_tangent(q, t)``:
        :meth:`tangent` ``[free][:, free]`` assembled directly into a fixed pattern
        (:class:`exutorso.assembly.FreeTangent`; built on first use)."""
        if self._free_tangent is None:
            self._free_tangent = FreeTangent(self.asm)
        return self._free_tangent

    def ae_indices(self) -> np.ndarray:
        """``(n_constraints,)`` index of each support constraint's multiplier in Exudyn's AE vector."""
        return np.array([self.mbs.systemData.GetObjectLTGAE(o)[0] for o, _, _ in self.constraints], dtype=int)

    def constrained_dofs(self) -> np.ndarray:
        """``(n_constraints,)`` ODE2 index each support constraint fixes (in constraint order)."""
        return np.array([6 * b + c for _, b, c in self.constraints], dtype=int)

    @staticmethod
    def _settings(settings: SolveSettings, threads: int):
        s = exu.SimulationSettings()
        s.solution.file.write = False
        s.solution.sensors.active = False
        s.staticSolver.verboseMode = 0
        s.staticSolver.numberOfLoadSteps = settings.load_steps
        s.staticSolver.adaptiveStep = True
        s.staticSolver.newton.relativeTolerance = settings.rel_tol
        s.staticSolver.newton.absoluteTolerance = settings.abs_tol
        s.staticSolver.newton.maxIterations = settings.max_iterations
        s.linearSolver.solverType = exu.LinearSolverType.EigenSparse
        s.parallel.numberOfThreads = threads
        return s

    def q(self) -> np.ndarray:
        return np.array(self.mbs.systemData.GetODE2Coordinates())

    def residual_and_jacobian(self, dense: bool = True):
        """Exudyn's Newton residual ``[f_ext - f_int + C_q^T lambda ; C]`` and its dense
        Jacobian at the current state (load factor 1). Dense: for small systems only."""
        mbs = self.mbs
        state = mbs.systemData.GetSystemState()
        solver = exu.MainSolverStatic()
        solver.InitializeSolver(mbs, self.settings)
        mbs.systemData.SetSystemState(state, exu.ConfigurationType.Current)
        mbs.systemData.SetTime(1.0, exu.ConfigurationType.Current)
        solver.ComputeNewtonResidual(mbs, self.settings)
        r = np.array(solver.GetSystemResidual())
        J = None
        if dense:
            solver.ComputeNewtonJacobian(mbs, self.settings)
            J = np.array(solver.GetSystemJacobian())
        solver.FinalizeSolver(mbs, self.settings)
        mbs.systemData.SetSystemState(state, exu.ConfigurationType.Current)
        return r, J


class ExudynResidual:
    """Exudyn's static Newton residual at given coordinates and load factor.

    Wraps one ``exu.MainSolverStatic`` (``InitializeSolver`` resets the state to the
    initial one and the time to 0, so it is called once, here). ``__call__(q, t)`` writes
    ``q`` ``(ndof,)`` into Exudyn's current configuration, sets the time to the load factor
    ``t`` (the user functions scale the loads by ``t``), and returns Exudyn's residual
    ``[t f_ext - f_int + C_q^T lambda ; C(q)]`` ``(ndof + n_ae,)`` [N, N*m; m, rad].
    """

    def __init__(self, system: "ExudynSystem"):
        self.system = system
        self.mbs = system.mbs
        self.solver = exu.MainSolverStatic()
        self.solver.InitializeSolver(self.mbs, system.settings)
        self.calls = 0
        self.seconds = 0.0

    def __call__(self, q: np.ndarray, t: float) -> np.ndarray:
        t0 = time.perf_counter()
        sd = self.mbs.systemData
        sd.SetODE2Coordinates(np.asarray(q, dtype=float), exu.ConfigurationType.Current)
        sd.SetTime(float(t), exu.ConfigurationType.Current)
        self.solver.ComputeNewtonResidual(self.mbs, self.system.settings)
        r = np.array(self.solver.GetSystemResidual())
        self.calls += 1
        self.seconds += time.perf_counter() - t0
        return r

    def finalize(self) -> None:
        self.solver.FinalizeSolver(self.mbs, self.system.settings)


#: Largest relative residual of an inexact Newton step (``reuse``): a PCG iteration costs
#: a few percent of a Newton iteration on the torso, so the linear solves are kept tight.
ETA_MAX = 1e-4


def newton_fast(system: "ExudynSystem", settings: SolveSettings, linear_solver: str = "auto",
                max_halvings: int = 12, max_growth: float = 10.0, max_load_steps: int = 200,
                reuse: bool = True, factor_precision: str = "single", pcg_max_iterations: int = 30) -> dict:
    """Static equilibrium by a Newton loop driven from Python on Exudyn's residual.

    * residual: Exudyn's (:class:`ExudynResidual`), restricted to the free coordinates
      (the supports are linear coordinate constraints ``q_fixed = 0``; they are
      eliminated, so their multipliers never enter the free rows);
    * tangent: :attr:`ExudynSystem.free_tangent`, the same sparse user-function
      Jacobians Exudyn's own Newton assembles (:meth:`ExudynSystem.tangent`), restricted
      to the free coordinates and assembled into one fixed pattern;
    * load steps: ``settings.load_steps`` equal steps of the load factor; a step that
      fails (iteration limit, failed backtracking, non-finite values) is retried with a
      quarter of the increment and the increment doubles again after a success (as
      Exudyn's ``adaptiveStep``), down to ``1e-8`` and at most ``max_load_steps`` attempts;
    * convergence per load step, as Exudyn's Newton (``weightTolerancePerCoordinate``
      off, ``adaptInitialResidual`` on): ``|r_free| <= abs_tol`` or
      ``|r_free| <= rel_tol r_ref`` (2-norm; ``r_ref`` = the larger of the residual at the
      start of the step and after its first iteration), at most
      ``settings.max_iterations`` iterations per step;
    * linear systems, ``reuse = True`` (default): an inexact Newton method. The step
      solves ``K dq = -r`` with the current tangent by conjugate gradients
      (:func:`exutorso.linalg.pcg`) preconditioned with a factorisation of an earlier
      tangent (:class:`exutorso.linalg.Solver` with ``linear_solver``, in
      ``factor_precision``; single-precision PARDISO factorises about 1.5x and solves
      about 3.7x faster than double at 100k tets), to the relative residual
      ``eta`` (Eisenstat-Walker choice 2, at most :data:`ETA_MAX`, no tighter than the
      convergence tolerance needs), in at most ``pcg_max_iterations`` iterations (the
      default 30 is about the cost of one factorisation at every mesh size measured:
      one factorisation costs 20-35 PCG iterations from 20k to 100k tets). The
      tangent is factorised anew when there is no factorisation yet, when PCG did not
      get there, or when it needed more than half the allowed iterations (the
      preconditioner only ages). The rule counts iterations, not seconds, so a solve
      is reproducible; a single-precision factor that
      falls short even on its own tangent is replaced by a double one for the rest of
      the solve, and when PCG fails on a fresh double factor (``K`` not positive
      definite) the step is the direct solve with it. ``reuse = False``: plain Newton,
      every iteration factorises (double) and solves directly;
    * safeguard: backtracking on the residual norm (halving, up to ``max_halvings``
      times) when a step gives a non-finite residual or one more than ``max_growth``
      times the current one. The full Newton step is otherwise taken, as in Exudyn:
      after a load increment the residual of the torso typically grows 3-4x in the
      first iteration before converging quadratically, and a monotone residual
      decrease test would reject those good steps (measured: 142 instead of 15
      iterations at the default mesh).

    The converged coordinates, the load factor and the support multipliers (recovered
    from the residual rows of the fixed coordinates) are written back into Exudyn's
    current state. Returns a dict with ``converged``, ``q`` ``(ndof,)``, ``load_factor``,
    ``iterations``, ``message``, ``linear_solver`` (what ran, what was skipped) and
    per-phase ``timings`` [s].
    """
    from exutorso import linalg

    asm = system.asm
    n = asm.ndof
    free = np.setdiff1d(np.arange(n), asm.fixed_dofs())
    res = ExudynResidual(system)
    tangent = system.free_tangent
    if not np.array_equal(tangent.free, free):
        raise RuntimeError("exudyn: free coordinates of the tangent and of the Newton loop differ")
    q = system.q()  # the initial state (InitializeSolver reset it)
    if settings.q0 is not None:  # a warm start (SolveSettings.q0)
        if np.shape(settings.q0) != q.shape:
            raise ValueError(f"exudyn: SolveSettings.q0 has shape {np.shape(settings.q0)}, the model has {q.shape}")
        q = np.array(settings.q0, dtype=float)
    tm = {"tangent_s": 0.0, "factorize_s": 0.0, "linear_solve_s": 0.0, "krylov_s": 0.0}
    precision = factor_precision if reuse else "double"
    lsolver = linalg.Solver(linear_solver, precision)  # reuses the ordering/analysis across iterations
    solvers_used: dict[str, int] = {}
    skipped: dict[str, str] = {}
    iterations, factorizations, halvings = 0, 0, 0
    steps: list[dict] = []
    message = ""

    def norm(r):
        e = float(np.linalg.norm(r[free]))
        return e if np.isfinite(e) else np.inf

    prev = {"F": None, "aged": True}
    kry = {"solves": 0, "iterations": 0, "refused": 0, "precision": precision, "direct": 0}

    def factorize(K):
        t1 = time.perf_counter()
        F = lsolver.factorize(K)
        dt = time.perf_counter() - t1
        tm["factorize_s"] += dt
        nonlocal factorizations
        factorizations += 1
        solvers_used[F.solver] = solvers_used.get(F.solver, 0) + 1
        skipped.update({k: v for k, v in F.info["skipped"]})
        prev.update(F=F, aged=False)
        if not kry["precision"].endswith("fell short)"):
            kry["precision"] = F.info["precision"]
        return F

    def krylov(K, rhs, eta):
        """PCG with the current factorisation in at most ``pcg_max_iterations``;
        ``None`` if it does not converge there."""
        t0 = time.perf_counter()
        x, its = linalg.pcg(K, rhs, prev["F"].solve, eta, pcg_max_iterations)
        tm["krylov_s"] += time.perf_counter() - t0
        kry["iterations"] += its
        kry["solves" if x is not None else "refused"] += 1
        # the preconditioner only ages: once a step needs more than half the iterations
        # allowed, the next one factorises
        prev["aged"] = x is None or its > pcg_max_iterations // 2
        return x

    def newton_step(K, rhs, eta):
        """The Newton step ``K^-1 rhs``: ``(dq, why)``, ``dq = None`` if ``K`` could not be
        factorised (``why``)."""
        nonlocal lsolver
        try:
            if not reuse:
                F = factorize(K)
                t0 = time.perf_counter()
                dq = F.solve(rhs)
                tm["linear_solve_s"] += time.perf_counter() - t0
                return dq, ""
            if prev["F"] is not None and not prev["aged"]:
                dq = krylov(K, rhs, eta)
                if dq is not None:
                    return dq, ""
            factorize(K)
            dq = krylov(K, rhs, eta)
            if dq is None and prev["F"].info["precision"] == "single":
                # not a good enough preconditioner in single precision: double from here on
                lsolver.close()
                lsolver = linalg.Solver(linear_solver, "double")
                kry["precision"] = "double (single fell short)"
                factorize(K)
                dq = krylov(K, rhs, eta)
            if dq is None:  # K not positive definite: the exact solve with its (double) LDL^T
                kry["direct"] += 1
                t0 = time.perf_counter()
                dq = prev["F"].solve(rhs)
                tm["linear_solve_s"] += time.perf_counter() - t0
            return dq, ""
        except linalg.LinalgError as err:
            return None, f"tangent not factorisable: {err}"

    def load_step(q0, t):
        """Newton at load factor t from q0: (ok, q, iterations, residual, why)."""
        nonlocal halvings
        qk = q0.copy()
        r = res(qk, t)
        e = e_ref = norm(r)
        e_prev = np.inf
        eta = ETA_MAX
        it = 0
        while True:
            if it == 1:
                e_ref = max(e_ref, e)
            if e <= settings.abs_tol or e <= settings.rel_tol * e_ref:
                return True, qk, it, e, ""
            if not np.isfinite(e):
                return False, qk, it, e, "non-finite residual"
            if it >= settings.max_iterations:
                return False, qk, it, e, f"{it} iterations without convergence (residual {e:.3e})"
            t0 = time.perf_counter()
            K = tangent(qk, t)
            tm["tangent_s"] += time.perf_counter() - t0
            # inexact Newton: Eisenstat-Walker forcing term (choice 2, safeguarded), at most
            # ETA_MAX, and no tighter than reaching the convergence tolerance needs
            if it > 0:
                eta_ew = 0.9 * (e / e_prev) ** 2
                eta = min(ETA_MAX, max(eta_ew, 0.9 * eta**2 if 0.9 * eta**2 > 0.1 else 0.0))
            tol = max(settings.abs_tol, settings.rel_tol * e_ref)
            dq, why = newton_step(K, r[free], max(1e-12, min(ETA_MAX, max(eta, 0.5 * tol / e))))
            if dq is None:
                return False, qk, it, e, why
            alpha = 1.0
            for _ in range(max_halvings + 1):
                qn = qk.copy()
                qn[free] += alpha * dq
                try:
                    rn = res(qn, t)
                    en = norm(rn)
                except exu.ModelError as err:  # the trial step inverted tissue elements: shorten it
                    if "InvertedElementError" not in str(err):
                        raise
                    rn, en = None, np.inf
                if en <= max_growth * e:
                    break
                alpha *= 0.5
                halvings += 1
            else:
                return False, qk, it, e, (f"backtracking failed: residual above {max_growth:g} x {e:.3e} "
                                          f"after {max_halvings} halvings")
            qk, r, e, e_prev = qn, rn, en, e
            it += 1

    dt_max = 1.0 / max(1, settings.load_steps)
    t_done, dt = 0.0, (1.0 if settings.q0 is not None else dt_max)  # warm start: the full load at once
    ok = True
    while t_done < 1.0 - 1e-12:
        t = min(1.0, t_done + dt)
        good, q_new, it, e, why = load_step(q, t)
        iterations += it
        steps.append({"load_factor": t, "iterations": it, "residual": e, "converged": good})
        if good:
            q, t_done = q_new, t
            dt = min(dt_max, 2.0 * dt)  # grow back after a reduced step (Exudyn: adaptiveStepIncrease)
            continue
        dt *= 0.25  # Exudyn: adaptiveStepDecrease
        if dt < 1e-8 or len(steps) >= max_load_steps:
            ok = False
            limit = "step size below 1e-8" if dt < 1e-8 else f"{len(steps)} load-step attempts"
            message = f"load factor {t:.6g}: {why}; {limit}, stopped at load factor {t_done:.6g}"
            break

    # write the state back into Exudyn: coordinates, time, support multipliers
    cd = system.constrained_dofs()
    ae = system.ae_indices()
    n_ae = system.mbs.systemData.AEsize()
    lam = np.zeros(n_ae)
    system.mbs.systemData.SetAECoordinates(lam, exu.ConfigurationType.Current)
    r0 = res(q, t_done)
    if len(cd):
        # the residual rows of the fixed coordinates are r0 + s lambda with s = +-1 (C_q^T)
        probe = np.zeros(n_ae)
        probe[ae] = 1.0
        system.mbs.systemData.SetAECoordinates(probe, exu.ConfigurationType.Current)
        s = res(q, t_done)[cd] - r0[cd]
        lam[ae] = -r0[cd] / s
        system.mbs.systemData.SetAECoordinates(lam, exu.ConfigurationType.Current)
    r = res(q, t_done)
    t_res = res.seconds
    lsolver.close()
    res.finalize()
    sd = system.mbs.systemData
    sd.SetODE2Coordinates(q, exu.ConfigurationType.Current)
    sd.SetAECoordinates(lam, exu.ConfigurationType.Current)
    sd.SetTime(t_done, exu.ConfigurationType.Current)
    return {
        "converged": ok, "q": q, "lambda": lam, "load_factor": t_done, "iterations": iterations,
        "factorizations": factorizations, "line_search_halvings": halvings, "message": message,
        "residual_ode2": r[:n], "steps": steps,
        "linear_solver": {"requested": linear_solver, "used": solvers_used, "skipped": skipped},
        "krylov": {"reuse": reuse, "accepted": kry["solves"], "refused": kry["refused"],
                   "pcg_iterations": kry["iterations"], "factor_precision": kry["precision"],
                   "direct_solves": kry["direct"]},
        "timings": {**tm, "residual_s": t_res, "residual_calls": res.calls},
    }


class ExudynEngine:
    """Exudyn backend.

    Options:

    * ``threads``: Exudyn's ``parallel.numberOfThreads`` (C++ object loops);
    * ``newton``: ``"fast"`` (default): a Newton loop driven from Python on Exudyn's
      residual, with the user-function tangent factorised by :mod:`exutorso.linalg`
      (:func:`newton_fast`); ``"exudyn"``: Exudyn's own ``mbs.SolveStatic`` with
      ``EigenSparse`` (Eigen's SparseLU; ~10-40x slower factorisations on torso meshes);
    * ``linear_solver``: for ``newton = "fast"``: ``"auto"`` or a solver name of
      :mod:`exutorso.linalg` (``pardiso``, ``cholmod``, ``superlu``, ...); a missing
      optional solver falls back (recorded in ``Equilibrium.engine["linear_solver"]``);
    * ``reuse_factorization``: for ``newton = "fast"``: ``true`` (default): inexact
      Newton, each step by conjugate gradients on the current tangent preconditioned
      with a factorisation of an earlier one, refactorised only when that gets slow
      (:func:`newton_fast`; ``Equilibrium.engine["krylov"]``); ``false``: plain Newton,
      a factorisation per iteration. Both converge to the same tolerance on Exudyn's
      residual; measured on the scoliosis case (``benchmarks/``): 2 instead of 11
      factorisations at 100k tets;
    * ``factor_precision``: ``"single"`` (default) or ``"double"``, the precision of the
      preconditioner's factorisation (PARDISO only; the other solvers factorise in
      double). The Newton steps themselves are computed in double precision either way;
    * ``pcg_max_iterations``: PCG iterations allowed per Newton step before the tangent
      is factorised anew (default 30; more than half of them also renews it).
    """

    name = "exudyn"
    version = "0.3.0"
    options = {"threads": 1, "newton": "fast", "linear_solver": "auto", "reuse_factorization": True,
               "factor_precision": "single", "pcg_max_iterations": 30}

    def __init__(self, threads: int = 1, newton: str = "fast", linear_solver: str = "auto",
                 reuse_factorization: bool = True, factor_precision: str = "single",
                 pcg_max_iterations: int = 30):
        from exutorso import linalg

        if threads < 1:
            raise ValueError(f"exudyn engine: threads = {threads} must be >= 1")
        if newton not in ("fast", "exudyn"):
            raise ValueError(f"exudyn engine: newton = {newton!r}; valid: 'fast', 'exudyn'")
        if linear_solver != "auto" and linear_solver not in linalg.SOLVERS:
            raise ValueError(f"exudyn engine: linear_solver = {linear_solver!r}; valid: 'auto', "
                             + ", ".join(repr(x) for x in linalg.SOLVERS))
        self.threads = threads
        self.newton = newton
        self.linear_solver = linear_solver
        self.reuse_factorization = bool(reuse_factorization)
        if factor_precision not in linalg.PRECISIONS:
            raise ValueError(f"exudyn engine: factor_precision = {factor_precision!r}; valid: "
                             + ", ".join(repr(p) for p in linalg.PRECISIONS))
        self.factor_precision = factor_precision
        if not isinstance(pcg_max_iterations, int) or isinstance(pcg_max_iterations, bool) or pcg_max_iterations < 2:
            raise ValueError(f"exudyn engine: pcg_max_iterations = {pcg_max_iterations!r} must be an integer >= 2")
        self.pcg_max_iterations = pcg_max_iterations

    def build(self, model, settings: SolveSettings | None = None) -> ExudynSystem:
        return ExudynSystem(model, settings or SolveSettings(), self.threads)

    def solve(self, model, settings: SolveSettings | None = None) -> Equilibrium:
        settings = settings or SolveSettings()
        t0 = time.perf_counter()
        system = self.build(model, settings)
        t_build = time.perf_counter() - t0
        mbs = system.mbs
        extra: dict = {"newton": self.newton}
        timings: dict = {}
        t0 = time.perf_counter()
        if self.newton == "fast":
            out = newton_fast(system, settings, self.linear_solver, reuse=self.reuse_factorization,
                              factor_precision=self.factor_precision,
                              pcg_max_iterations=self.pcg_max_iterations)
            t_solve = time.perf_counter() - t0
            ok, iters = out["converged"], out["iterations"]
            q, lam, r = out["q"], out["lambda"], out["residual_ode2"]
            extra.update({k: out[k] for k in ("linear_solver", "krylov", "load_factor", "message", "steps",
                                              "factorizations", "line_search_halvings")})
            timings = {f"newton_{k}": v for k, v in out["timings"].items()}
        else:
            message = ""
            try:
                ok = mbs.SolveStatic(system.settings, updateInitialValues=False, storeSolver=True)
            except exu.SolverError as err:  # no convergence (step size below the minimum): reported, not raised
                ok, message = False, str(err)
            t_solve = time.perf_counter() - t0
            solver = mbs.sys["staticSolver"]
            iters = int(solver.it.newtonStepsCount)
            extra.update({"factorizations": int(solver.it.newtonJacobiCount), "message": message,
                          "linear_solver": {"used": {"exudyn EigenSparse": int(solver.it.newtonJacobiCount)}}})
            q = system.q()
            lam = np.array(mbs.systemData.GetAECoordinates())
            r, _ = system.residual_and_jacobian(dense=False)
        n2 = system.asm.ndof
        ae = system.ae_indices()
        reactions = [
            {"bone": model.bone_names[b], "dof": ["ux", "uy", "uz", "a", "b", "c"][c], "value": float(lam[ae[i]])}
            for i, (_, b, c) in enumerate(system.constraints)
        ]
        p, A = system.asm.bone_pose(q)
        nodes = system.asm.tissue_positions(q) if model.tissue is not None else None
        return Equilibrium(
            q=q,
            position=p,
            rotation=A,
            nodes=nodes,
            reactions=reactions,
            converged=bool(ok),
            newton_iterations=int(iters),
            residual_norm=float(np.linalg.norm(r[:n2])),
            timings={
                "engine_build_s": t_build,
                "solve_s": t_solve,
                "user_force_s": system.calls["force_s"],
                "user_jacobian_s": system.calls["jacobian_s"],
                **timings,
            },
            engine={"backend": self.name, "system": system, "jacobian_calls": system.calls["jacobian"],
                    "gradient": system.asm.gradient(q), **extra},
        )

    def linearize(self, model, eq: Equilibrium, par) -> Linearization:
        """Tangent, parameter derivatives and feature Jacobian on the free Rxyz coordinates.

        The tangent is the sum of the sparse Jacobians that the two GenericODE2 user
        functions hand to Exudyn's Newton solver (Exudyn exports system Jacobians only
        densely); the supports' coordinate constraints are eliminated, which is the same
        as solving the KKT system of these linear constraints.
        """
        system = eq.engine.get("system")
        ft = system.free_tangent if isinstance(system, ExudynSystem) and system.model is model else None
        return rxyz_linearization(model, eq.q, par, ft)
