"""The Exudyn engine backend.

Model in Exudyn 1.13.6 (see ``shared`` engine notes for the measurements behind it):

* every bone is an ``ObjectRigidBody`` on a ``NodeRigidBodyRxyz`` with reference
  rotation I (coordinates: displacement and Tait-Bryan angles from rest; far from the
  Rxyz singularity at 90 deg);
* the 61 joints (and the dead loads at bone points) are one ``ObjectGenericODE2`` on
  all bone nodes, whose force and sparse-Jacobian user functions evaluate the joint-law
  plugin with the paper's exact law (translation in the joint frame, axis-angle
  rotation) and its exact tangent (:mod:`exutorso.mechanics.assembly`). Exudyn's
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

from exutorso.solve import loadpath
from exutorso.mechanics.assembly import FreeTangent, RxyzAssembly
from exutorso.solve.equilibrium import Equilibrium, SolveSettings
from exutorso.solve.linearization import Linearization, rxyz_linearization
from exutorso.report import progress
from exutorso.rundir import check_interrupted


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

        # the contact brace: two rigid halves (Rxyz nodes after the tissue nodes) and one more
        # GenericODE2 for the contact pairs, hinge, straps and positioning springs
        self.brace_nodes = []
        if model.loads.contact is not None:
            for c in model.loads.contact.c0:
                d = mbs.CreateRigidBody(inertia=InertiaSphere(1.0, 0.05), referencePosition=list(c),
                                        referenceRotationMatrix=np.eye(3), nodeType=exu.NodeType.RotationRxyz,
                                        returnDict=True)
                self.brace_nodes.append(d["nodeNumber"])
            con_force, con_jac = self._user_functions("contact_force", "contact_stiffness")
            self.contact = mbs.AddObject(ObjectGenericODE2(
                nodeNumbers=self.bone_nodes + self.tissue_nodes + self.brace_nodes,
                forceUserFunction=con_force, jacobianUserFunction=con_jac))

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
        idx = [mbs.GetNodeODE2Index(n) for n in self.bone_nodes + self.tissue_nodes + self.brace_nodes]
        nt = 6 * len(self.bone_nodes) + 3 * len(self.tissue_nodes)
        expected = (list(range(0, 6 * len(self.bone_nodes), 6)) + list(range(6 * len(self.bone_nodes), nt, 3))
                    + list(range(nt, asm.ndof, 6)))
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
        nt = asm.nbd + 3 * asm.nf  # the tissue object's coordinates (bones, tissue nodes)
        return (t * asm.node_load_force(q) - asm.tissue_force(q))[:nt]

    def tissue_stiffness(self, q: np.ndarray, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` ``-d(tissue_force)/dq`` (sparse, symmetric)."""
        asm = self.asm
        K = asm.tissue_stiffness(q) + t * asm.node_load_stiffness(q)
        nt = asm.nbd + 3 * asm.nf
        return K[:nt, :nt] if K.shape[0] > nt else K

    def contact_force(self, q: np.ndarray, t: float) -> np.ndarray:
        """``(ndof,)`` RHS of the contact object: ``-d(contact energy)/dq`` at put-on factor ``t``."""
        return -self.asm.contact_force(q, t)

    def contact_stiffness(self, q: np.ndarray, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` ``-d(contact_force)/dq`` (sparse, symmetric)."""
        return self.asm.contact_stiffness(q, t)

    def tangent(self, q: np.ndarray, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` tangent ``K = -d(f_ext t - f_int)/dq`` at load factor ``t``:
        the sum of the two user-function Jacobians that Exudyn's Newton would assemble
        (:meth:`skeleton_stiffness` and :meth:`tissue_stiffness` are its two parts)."""
        return self.asm.hessian(q, t)

    @property
    def free_tangent(self) -> FreeTangent:
        """The tangent on the free coordinates (supports eliminated), ``free_tangent(q, t)``:
        :meth:`tangent` ``[free][:, free]`` assembled directly into a fixed pattern
        (:class:`exutorso.mechanics.assembly.FreeTangent`; built on first use)."""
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


#: Failure detection of :func:`newton_fast`: a load step stagnates when the best residual of
#: its last ``STALL_WINDOW`` iterations is not below half the best one before them (an
#: oscillating residual that still makes progress goes on); the steps
#: shrink when ``SHRINK_COUNT`` consecutive iterations needed a line-search factor of at
#: most ``SHRINK_ALPHA``; the load path stops after ``MAX_CUTS`` consecutive cuts of the
#: load increment at one load factor (a limit point, not a hard step). Reference: the
#: StVK limit point at 36 % of 250 N took 758 iterations to give up before these checks.
STALL_WINDOW = loadpath.STALL_WINDOW
SHRINK_ALPHA = 1.0 / 16.0
SHRINK_COUNT = 3
MAX_CUTS = 5
#: Newton step acceptance of :func:`newton_fast` (its docstring): Armijo on the total potential,
#: or the former residual-growth safeguard (no effect with a contact brace, which always uses the potential).
LINE_SEARCHES = ("energy", "residual")


def newton_fast(system: "ExudynSystem", settings: SolveSettings, linear_solver: str = "auto",
                max_halvings: int = 30, max_growth: float = 10.0, max_load_steps: int = 200,
                reuse: bool = True, factor_precision: str = "single", pcg_max_iterations: int = 30,
                max_cuts: int = MAX_CUTS, path_monitor: str = "auto", reproducible: bool = True,
                line_search: str = "energy") -> dict:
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
      (:func:`exutorso.solve.linalg.pcg`) preconditioned with a factorisation of an earlier
      tangent (:class:`exutorso.solve.linalg.Solver` with ``linear_solver``, in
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
    * line search, ``line_search = "energy"`` (default): every load step minimises the
      total potential (:meth:`exutorso.mechanics.assembly.Assembly.potential`: joints,
      tissue, the work of the dead loads, the brace), so a Newton step is accepted by
      Armijo's rule on it (sufficient decrease ``1e-4 alpha`` times its slope; below the
      potential's rounding a smaller residual decides) and halved otherwise, up to
      ``max_halvings`` times. Newton's own step passes the rule wherever the model is
      near its quadratic model, so well-behaved solves are unchanged; after a load
      increment the residual of the torso typically grows 3-4x in the first iteration
      before converging quadratically, and a monotone residual decrease test would
      reject those good steps (measured: 142 instead of 15 iterations at the default
      mesh), while the potential falls. ``line_search = "residual"`` (the former rule,
      for a pad or field load only): the full step unless it gives a non-finite residual
      or one more than ``max_growth`` times the current one. Measured on the pad case at
      435k tets: with ``"residual"`` the step from load factor 0.5 to 1 overshoots and
      stagnates (10 iterations), and adaptive stepping needs 32 iterations and 270 s in
      all; with ``"energy"`` the same step converges in 10 iterations with two halvings
      (15 iterations, 120 s). A contact brace always uses the potential: a decrease of
      the residual alone can step over the contact's narrow regularisation zones;
    * failure, detected early: a load step fails on stagnation (no halving of the best
      residual in :data:`STALL_WINDOW` iterations), on shrinking steps
      (:data:`SHRINK_COUNT` line-search factors <= :data:`SHRINK_ALPHA` in a row), on
      element inversion (every backtracking trial inverts tets), on a tangent that does
      not factorise or a non-finite residual; the load path fails after ``max_cuts``
      consecutive cuts at one load factor. A failed solve is diagnosed at its last
      equilibrium (:func:`exutorso.solve.diagnosis.stability`: the tangent's eigenvalue nearest
      zero against the one at rest, and its mode; :func:`exutorso.solve.diagnosis.worst_elements`).

    The converged coordinates, the load factor and the support multipliers (recovered
    from the residual rows of the fixed coordinates) are written back into Exudyn's
    current state. Returns a dict with ``converged``, ``q`` ``(ndof,)``, ``load_factor``,
    ``iterations``, ``message``, ``linear_solver`` (what ran, what was skipped) and
    per-phase ``timings`` [s]; and the diagnosis: ``status`` (``"converged"`` or
    ``"failed"``), ``reason`` (a code of :data:`exutorso.solve.diagnosis.CAUSES`, ``""`` when
    converged), ``history`` (one record per Newton iteration: load factor, iteration,
    residual, line-search factor), ``adaptive_recoveries`` (cut load steps that then
    converged), ``stability`` and ``worst_elements`` (failed solves).
    """
    from exutorso.solve import bordered, diagnosis, linalg

    asm = system.asm
    n = asm.ndof
    free = np.setdiff1d(np.arange(n), asm.fixed_dofs())
    res = ExudynResidual(system)
    tangent = system.free_tangent
    if not np.array_equal(tangent.free, free):
        raise RuntimeError("exudyn: free coordinates of the tangent and of the Newton loop differ")
    q = system.q()  # the initial state (InitializeSolver reset it)
    if settings.q0 is not None:  # a warm start
        if len(settings.q0) != n:
            raise ValueError(f"exudyn: initial coordinates q0 have {len(settings.q0)} entries, the model has {n}")
        q = np.array(settings.q0, dtype=float)
    energy_search = asm.contact is not None or line_search == "energy"
    # Coulomb friction inside the Newton iteration: a non-symmetric consistent tangent (GMRES
    # preconditioned with a symmetric factorisation, SuperLU as the direct fallback) and the
    # line search's merit frozen at each iterate (exutorso.mechanics.contact.BraceContact.freeze)
    coulomb = asm.contact is not None and asm.contact.coulomb
    tm = {"tangent_s": 0.0, "factorize_s": 0.0, "linear_solve_s": 0.0, "krylov_s": 0.0}
    precision = factor_precision if reuse else "double"
    lsolver = linalg.Solver(linear_solver, precision, reproducible)  # reuses the ordering/analysis across iterations
    solvers_used: dict[str, int] = {}
    skipped: dict[str, str] = {}
    iterations, factorizations, halvings = 0, 0, 0
    steps: list[dict] = []
    history: list[dict] = []
    failure = {"reason": "", "inverted": None, "refused": "", "n_inverted": 0}
    step_residuals: list[float] = []  # residual norm of each Newton iterate of the current load step [N, N*m]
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
        x, its = (linalg.gmres if coulomb else linalg.pcg)(K, rhs, prev["F"].solve, eta, pcg_max_iterations)
        tm["krylov_s"] += time.perf_counter() - t0
        kry["iterations"] += its
        kry["solves" if x is not None else "refused"] += 1
        # the preconditioner only ages: once a step needs more than half the iterations
        # allowed, the next one factorises
        prev["aged"] = x is None or its > pcg_max_iterations // 2
        return x

    def newton_step(K, rhs, eta, Ks=None):
        """The Newton step ``K^-1 rhs``: ``(dq, why)``, ``dq = None`` if ``K`` could not be
        factorised (``why``). ``Ks()``: the symmetric matrix to factorise as the
        preconditioner (a Coulomb tangent's frozen Tresca part), default ``K``."""
        Ks = Ks or (lambda: K)
        nonlocal lsolver
        try:
            if coulomb and not reuse:  # plain Newton on the non-symmetric tangent
                t0 = time.perf_counter()
                dq = linalg.solve_unsymmetric(K, rhs)
                tm["linear_solve_s"] += time.perf_counter() - t0
                kry["direct"] += 1
                return dq, ""
            if not reuse:
                F = factorize(Ks())
                t0 = time.perf_counter()
                dq = F.solve(rhs)
                tm["linear_solve_s"] += time.perf_counter() - t0
                return dq, ""
            if prev["F"] is not None and not prev["aged"]:
                dq = krylov(K, rhs, eta)
                if dq is not None:
                    return dq, ""
            factorize(Ks())
            dq = krylov(K, rhs, eta)
            if dq is None and prev["F"].info["precision"] == "single":
                # not a good enough preconditioner in single precision: double from here on
                lsolver.close()
                lsolver = linalg.Solver(linear_solver, "double", reproducible)
                kry["precision"] = "double (single fell short)"
                factorize(Ks())
                dq = krylov(K, rhs, eta)
            if dq is None:  # K not positive definite: the exact solve with its (double) LDL^T
                kry["direct"] += 1
                t0 = time.perf_counter()
                dq = linalg.solve_unsymmetric(K, rhs) if coulomb else prev["F"].solve(rhs)
                tm["linear_solve_s"] += time.perf_counter() - t0
            return dq, ""
        except linalg.LinalgError as err:
            return None, f"tangent not factorisable: {err}"

    def load_step(q0, t, target=None):
        """Newton at load factor t from q0: (ok, q, iterations, residual, why). ``target``: the
        force target as an equation, the strap tension as one more unknown (the bordered
        system of :mod:`exutorso.solve.bordered`; the residual is then that of both): the
        tension takes its whole Newton step, the coordinates are searched on the potential
        at the new tension."""
        nonlocal halvings
        qk = q0.copy()
        with_target = target is not None
        if with_target:
            C = asm.contact
            T = C.strap_tension

            def force_error(qx):
                return C.normal_total(asm.pair_points(qx), t) - target

            h = force_error(qk)
        r = res(qk, t)
        e = e_ref = float(np.hypot(norm(r), h)) if with_target else norm(r)
        e_prev = np.inf
        step_residuals.clear()
        step_residuals.append(e)
        eta = ETA_MAX
        it = 0
        errs = [e]
        short = 0
        history.append({"load_factor": t, "iteration": 0, "residual": e, "step_length": None})

        def fail(reason, why):
            failure["reason"] = reason
            if with_target:
                C.set_strap_tension(T)
                failure["force_error_N"] = float(h)
            return False, qk, it, e, why

        while True:
            check_interrupted()  # a signal whose exception was swallowed (e.g. in a __del__)
            if it == 1:
                e_ref = max(e_ref, e)
            if e <= settings.abs_tol or e <= settings.rel_tol * e_ref:
                return True, qk, it, e, ""
            if not np.isfinite(e):
                return fail("non_finite", "non-finite residual")
            if it >= settings.max_iterations:
                return fail("iteration_limit", f"{it} iterations without convergence (residual {e:.3e})")
            if it >= STALL_WINDOW and min(errs[-STALL_WINDOW:]) > 0.5 * min(errs[:-STALL_WINDOW]):
                return fail("stagnation", f"the residual stagnates at {e:.3e} (its best value did not halve "
                                          f"in the last {STALL_WINDOW} iterations: {min(errs):.3e})")
            if short >= SHRINK_COUNT:
                return fail("shrinking_steps", f"{short} Newton steps in a row shortened to <= "
                                               f"{SHRINK_ALPHA:g} by the line search (residual {e:.3e})")
            t0 = time.perf_counter()
            K = tangent(qk, t)
            tm["tangent_s"] += time.perf_counter() - t0
            # inexact Newton: Eisenstat-Walker forcing term (choice 2, safeguarded), at most
            # ETA_MAX, and no tighter than reaching the convergence tolerance needs
            if it > 0:
                eta_ew = 0.9 * (e / e_prev) ** 2
                eta = min(ETA_MAX, max(eta_ew, 0.9 * eta**2 if 0.9 * eta**2 > 0.1 else 0.0))
            tol = max(settings.abs_tol, settings.rel_tol * e_ref)
            eta_k = max(1e-12, min(ETA_MAX, max(eta, 0.5 * tol / e)))
            Ks = (lambda: tangent.frozen(K, qk, t)) if coulomb else None
            dq, why = newton_step(K, r[free], eta_k, Ks)
            if dq is None:
                return fail("singular_tangent", why)
            if with_target:  # K dq + b dT = r, c . dq = -h: block elimination with two solves
                _, c = asm.normal_total(qk, t)
                b = asm.strap_gradient(qk, t)[free]
                x2, why = newton_step(K, b, eta_k, Ks)
                if x2 is None:
                    return fail("singular_tangent", why)
                cx2 = float(c[free] @ x2)
                if not (np.isfinite(cx2) and cx2 != 0.0):
                    return fail("target_force_not_reached", "the total normal force does not depend on the strap "
                                                            "tension (no skin node touches the brace)")
                dT = bordered.safe_tension_step(T, (float(c[free] @ dq) + h) / cx2)
                dq = dq - x2 * dT
                # the tension's step is taken whole; the coordinates' step is then a descent
                # direction of the potential at the new tension (K dq = r - b dT), searched on it
                C.set_strap_tension(T + dT)
            alpha = 1.0
            if coulomb:  # the merit: friction thresholds and tangent planes of this iterate
                asm.contact.freeze(asm.pair_points(qk), t)
            if energy_search:  # Armijo on the potential (each load step minimises it)
                E0, E_scale = asm.potential(qk, t, scale=True)
                # d(potential)/d(alpha) at 0 (r = -gradient; at the new tension r - b dT)
                slope = -float((r[free] - b * dT) @ dq) if with_target else -float(r[free] @ dq)
            n_inverted = 0
            for _ in range(max_halvings + 1):
                qn = qk.copy()
                qn[free] += alpha * dq
                try:
                    if with_target:
                        hn = force_error(qn)
                    rn = res(qn, t)
                    en = float(np.hypot(norm(rn), hn)) if with_target else norm(rn)
                except exu.ModelError as err:  # the trial state is not admissible: shorten the step
                    # (inverted tissue elements, or a plugin that refuses the state, e.g. a joint
                    # rotation of 180 deg, whose rotation vector is undefined)
                    check_interrupted()  # a Ctrl-C inside a user function arrives wrapped
                    rn, en = None, np.inf
                    if "InvertedElementError" in str(err):
                        n_inverted += 1
                        failure["n_inverted"] += 1
                        if failure["inverted"] is None:
                            failure["inverted"] = qn
                    else:
                        failure["refused"] = str(err).split("\n")[1] if "\n" in str(err) else str(err)
                if energy_search and np.isfinite(en):
                    En = asm.potential(qn, t)
                    # below rounding of the potential, a smaller residual decides
                    if En <= E0 + 1e-4 * alpha * slope or (abs(En - E0) <= 1e-13 * E_scale and en < e):
                        break
                elif not energy_search and en <= max_growth * e:
                    break
                alpha *= 0.5
                halvings += 1
            else:
                if n_inverted == max_halvings + 1:
                    return fail("element_inversion", f"every trial step inverts tissue elements, down to "
                                                     f"{alpha * 2:.2g} of the Newton step")
                if energy_search:
                    return fail("shrinking_steps", f"line search failed: no decrease of the potential along the "
                                                   f"Newton step after {max_halvings} halvings (residual {e:.3e})")
                return fail("shrinking_steps", f"backtracking failed: residual above {max_growth:g} x {e:.3e} "
                                               f"after {max_halvings} halvings")
            short = short + 1 if alpha <= SHRINK_ALPHA else 0
            qk, r, e, e_prev = qn, rn, en, e
            errs.append(e)
            step_residuals.append(e)
            it += 1
            rec = {"load_factor": t, "iteration": it, "residual": e, "step_length": alpha}
            if with_target:
                T, h = T + dT, hn
                rec.update(phase="force_target", strap_tension_N=float(T), force_error_N=float(h))
            elif asm.contact is not None:
                rec["phase"] = "put_on"
            if asm.contact is not None:
                rec.update(asm.contact.progress(asm.pair_points(qk), t))
            history.append(rec)
            bar.iteration(rec)

    contact = asm.contact
    fixed_point: dict = {"rounds": 0, "threshold_change_N": [], "anchor_change_m": []}
    if contact is not None and not contact.continuing:  # a new put-on: anchors where the skin is, no friction
        contact.reset(asm.pair_points(q))
    probe_solver = linalg.Solver(linear_solver, "double", reproducible)  # its own factorisations (the loop keeps its own)

    def path_probe(qp, tp, state):
        """The stiffness along the load at an equilibrium (:func:`exutorso.solve.loadpath.stiffness_probe`):
        the free tangent and the load derivative ``dr/dt`` (a central difference of the residual in
        the load factor: exact for dead loads, which enter linearly)."""
        held = None
        if state is not None:  # the friction state of that point
            held = contact.copy_history()
            contact.set_history(state)
        try:
            h = 1e-4
            lo, hi = max(0.0, tp - h), tp + h
            f = (res(qp, hi)[free] - res(qp, lo)[free]) / (hi - lo)
            t1 = time.perf_counter()
            K = tangent(qp, tp)
            tm["tangent_s"] += time.perf_counter() - t1
            return loadpath.stiffness_probe(tangent.frozen(K, qp, tp), f, probe_solver.factorize)
        finally:
            if held is not None:
                contact.set_history(held)

    monitor = loadpath.LoadPathMonitor(path_probe, always=path_monitor == "always", dead_load=contact is None)
    monitor.start(q, 0.0, contact.copy_history() if contact is not None else None)
    # the accepted equilibria of the path, with the friction state each was solved as (for the final
    # stability check: where a path that ends unstable lost its stability)
    path: list[tuple[np.ndarray, float, Any]] = []
    dt_max = 1.0 / max(1, settings.load_steps)
    t_done, dt = 0.0, (1.0 if settings.q0 is not None else dt_max)  # warm start: the full load at once
    ok = True
    bar = progress.LoadSteps()  # a progress bar on a terminal, silent otherwise
    prev_point = None
    target = contact.target_N if contact is not None else None
    target_done = False
    cuts, recoveries = 0, 0
    verdict = None
    while t_done < 1.0 - 1e-12:
        t = 1.0 if t_done + dt > 1.0 - 1e-12 else t_done + dt  # (the last step ends exactly at 1)
        failure.update(reason="", inverted=None, refused="", n_inverted=0)
        saved = contact.copy_history() if contact is not None else None
        q_start = q
        if prev_point is not None and coulomb:  # secant predictor along the load path
            q_start = q + (t - t_done) / (t_done - prev_point[1]) * (q - prev_point[0])
        # a warm start near the solution takes the force target from its first iteration
        warm_target = target is not None and coulomb and settings.q0 is not None and t_done == 0.0 and t == 1.0
        good, q_new, it, e, why = load_step(q_start, t, target if warm_target else None)
        target_done = target_done or (good and warm_target)
        iterations += it
        steps.append({"load_factor": t, "iterations": it, "residual": e, "converged": good,
                      "reason": failure["reason"], "residual_history": list(step_residuals)})
        if good and coulomb:  # Coulomb friction held in the step: slipping anchors onto their cones
            fixed_point["solved_history"] = contact.copy_history()
            fixed_point["anchor_change_m"].append(contact.return_map(asm.pair_points(q_new), t))
        elif good and contact is not None:  # Tresca rounds: the step's thresholds to their fixed point
            good, q_new, why, its = coulomb_fixed_point(contact, asm, q_new, t, load_step, fixed_point)
            iterations += its
            if not good and "did not settle" in why:
                failure["reason"] = "contact_not_settled"
        bar.steps_done(t_done if not good else t, e)
        if good:
            verdict = None if path_monitor == "off" else monitor.accepted(q_new, t, t - t_done)
            if verdict:  # an unstable equilibrium: stop at the last stable one
                if saved is not None:
                    contact.set_history(saved)
                ok = False
                message = f"load factor {t:.6g}: {verdict[1]}; stopped at load factor {t_done:.6g}"
                break
            prev_point = (q, t_done)
            q, t_done = q_new, t
            if path_monitor != "off":
                path.append((q, t, fixed_point.get("solved_history") if contact is not None else None))
            recoveries += cuts > 0
            cuts = 0
            dt = min(dt_max, 2.0 * dt)  # grow back after a reduced step (Exudyn: adaptiveStepIncrease)
            continue
        if saved is not None:  # a failed attempt leaves the friction history as it was
            contact.set_history(saved)
        dt *= 0.25  # Exudyn: adaptiveStepDecrease
        cuts += 1
        hard = failure["reason"] in ("singular_tangent", "non_finite")
        tiny = dt < dt_max * 0.25**max_cuts
        # can smaller steps still lead to the full load? (a limit point ahead, no progress)
        verdict = None if hard or path_monitor == "off" else monitor.verdict(q, t_done, t, dt)
        if verdict or tiny or len(steps) >= max_load_steps or cuts >= max_cuts or (hard and cuts >= 2):
            ok = False
            if verdict:
                limit = verdict[1]
            elif tiny or cuts >= max_cuts:
                limit = (f"the load increment fell to {4 * dt:.2g} (1/{dt_max / (4 * dt):.0f} of a load step) "
                         f"after {len(steps)} attempts")
            else:
                limit = f"{len(steps)} load-step attempts"
            message = f"load factor {t:.6g}: {why}; {limit}; stopped at load factor {t_done:.6g}"
            break
    if ok and target is not None and not target_done:
        # the force target: the strap tension one more unknown of the Newton system at the
        # full put-on, from its equilibrium and friction state (one phase of the same loop)
        if not coulomb:
            raise ValueError("exudyn: a force target in the Newton system needs friction_law = 'coulomb'")
        T_start = contact.strap_tension
        N_put_on = contact.normal_total(asm.pair_points(q), 1.0)
        reached = N_put_on
        for goal in bordered.targets(N_put_on, target):
            failure.update(reason="", inverted=None, refused="", n_inverted=0)
            T_from = contact.strap_tension
            good, q_new, it, e, why = load_step(q, 1.0, target=goal)
            iterations += it
            steps.append({"load_factor": 1.0, "iterations": it, "residual": e, "converged": good,
                          "reason": failure["reason"], "residual_history": list(step_residuals),
                          "phase": "force_target", "target_N": float(goal), "strap_tension_from_N": float(T_from),
                          "strap_tension_N": float(contact.strap_tension)})
            bar.steps_done(1.0, e)
            if not good:
                break
            fixed_point["solved_history"] = contact.copy_history()
            fixed_point["anchor_change_m"].append(contact.return_map(asm.pair_points(q_new), 1.0))
            q, reached = q_new, goal
            if path:
                path[-1] = (q, 1.0, fixed_point["solved_history"])
        if not good:
            ok = False
            failure["reason"] = "target_force_not_reached" if failure["reason"] in (
                "", "stagnation", "shrinking_steps", "iteration_limit", "target_force_not_reached") else failure["reason"]
            message = (f"force target {target:g} N: {why} (on the way to {goal:.4g} N); the last equilibrium "
                       f"reached carries {reached:.4g} N at {contact.strap_tension:.4g} N strap tension (the "
                       f"put-on: {N_put_on:.4g} N at {T_start:.4g} N)")
            failure["reached_N"] = float(reached)
    bar.close()
    final = None
    final_tangent: dict = {}
    if ok and path_monitor != "off":
        # is the equilibrium reached stable? (a path with no failed step is never probed on the way)
        def count_negative(qp, tp, state):
            """By the Newton loop's own factorisation (its precision, the ordering reused): the
            factor of the final tangent is then the one the sensitivity solves are
            preconditioned with, and its matrix is kept for the linearisation."""
            def assemble():
                t1 = time.perf_counter()
                K = tangent.frozen(tangent(qp, tp), qp, tp)
                tm["tangent_s"] += time.perf_counter() - t1
                if not final_tangent and contact is None:  # the end point's (the first one checked)
                    final_tangent.update(q=np.array(qp, copy=True), t=float(tp), K=K)
                return K

            return loadpath.count_negative(assemble, factorize, contact, state)

        final, unstable = loadpath.final_stability(path, monitor, count_negative)
        if unstable is not None:
            ok = False
            q, t_done, hist_last = unstable
            message = final.pop("message")
            if contact is not None and hist_last is not None:
                contact.set_history(hist_last)
            verdict = ("limit_point", message)
            failure["reason"] = "limit_point"
            prev["F"] = None  # (not the factor of a converged equilibrium)
    probe_solver.close()
    reason = failure["reason"] if not ok else ""
    # the monitor's reason, except that a path stopped for want of progress keeps a specific
    # symptom of its last attempt (contact that does not settle, inverted elements, ...)
    if verdict and not (verdict[0] == "stagnation" and reason not in ("", "stagnation", "shrinking_steps",
                                                                       "iteration_limit")):
        reason = verdict[0]
    if not ok and len(steps) >= max_load_steps and cuts < max_cuts:
        reason = "load_step_limit"
    diag: dict = {}
    if not ok:
        t0 = time.perf_counter()
        stab = diagnosis.stability(system.model, free, tangent.frozen(tangent(q, t_done), q, t_done),
                                   tangent.frozen(tangent(np.zeros(n), 0.0), np.zeros(n), 0.0),
                                   factorize=lambda A: linalg.factorize(A, linear_solver))
        worst_at = failure["inverted"] if failure["inverted"] is not None else q
        mat = (diagnosis.element_stability(system.model, asm.tissue_positions(q))
               if system.model.tissue is not None else {})
        reason = diagnosis.classify(reason, stab, mat, failure["n_inverted"], predicted=bool(verdict))
        if failure["n_inverted"] and reason in ("element_inversion", "limit_point"):
            message += f" ({failure['n_inverted']} trial steps of the last attempt inverted tissue elements)"
        worst = (diagnosis.worst_elements(system.model, asm.tissue_positions(
            worst_at if reason == "element_inversion" else q)) if system.model.tissue is not None else [])
        if failure.get("refused"):
            message += f" (trial states refused: {failure['refused'].strip()})"
        diag = {"stability": stab, "worst_elements": worst, "material_stability": mat,
                "diagnosis_s": time.perf_counter() - t0}
    if monitor.points or path_monitor == "always":
        diag["load_path"] = monitor.record()
    if final is not None:
        diag["final_stability"] = final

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
    held = None
    if ok and prev["F"] is not None:
        # the last factorisation stays alive with its solver (freed with the equilibrium):
        # the preconditioner of the sensitivity solves (exutorso.analysis.sensitivity)
        held = linalg.HeldFactor(lsolver, prev["F"])
    else:
        lsolver.close()
    res.finalize()
    sd = system.mbs.systemData
    sd.SetODE2Coordinates(q, exu.ConfigurationType.Current)
    sd.SetAECoordinates(lam, exu.ConfigurationType.Current)
    sd.SetTime(t_done, exu.ConfigurationType.Current)
    return {
        "converged": ok, "status": "converged" if ok else "failed", "reason": reason, "history": history,
        "adaptive_recoveries": recoveries, **diag,
        "q": q, "lambda": lam, "load_factor": t_done, "iterations": iterations,
        "contact_fixed_point": fixed_point,
        "factorizations": factorizations, "line_search_halvings": halvings, "message": message,
        "residual_ode2": r[:n], "steps": steps,
        "linear_solver": {"requested": linear_solver, "used": solvers_used, "skipped": skipped},
        "krylov": {"reuse": reuse, "accepted": kry["solves"], "refused": kry["refused"],
                   "pcg_iterations": kry["iterations"], "factor_precision": kry["precision"],
                   "direct_solves": kry["direct"]},
        "timings": {**tm, "residual_s": t_res, "residual_calls": res.calls},
        "preconditioner": held,
        # the free tangent at the equilibrium reached, when the stability check assembled it
        # (``q``, ``t``, ``K``; no contact brace): the linearisation's tangent, not assembled twice
        "final_tangent": final_tangent if ok else {},
    }


def coulomb_fixed_point(contact, asm, q, t, load_step, record, max_rounds: int = 40, rel_tol: float = 1e-3):
    """Coulomb friction in one load step as successive Tresca problems (:mod:`exutorso.mechanics.contact`):
    from the step's solution ``q`` at load factor ``t``, set the thresholds to ``mu N`` and
    solve the step again (``load_step(q, t)``, the anchors of the step kept) until the
    thresholds change by less than ``rel_tol`` of the largest one (the thresholds ``q`` was
    solved with are kept, so forces and state agree exactly); then the return mapping
    of the anchors. Appends to ``record``; returns ``(ok, q, why, iterations)``."""
    its = 0
    for k in range(max_rounds):
        solved_with = contact.copy_history()
        ch = contact.update_thresholds(asm.pair_points(q), t)
        record["threshold_change_N"].append(ch["threshold_change_N"])
        if ch["threshold_change_N"] <= rel_tol * max(ch["max_threshold_N"], 1e-12) + 1e-9:
            contact.set_history(solved_with)  # keep the thresholds q was solved with (consistent forces)
            break
        good, q_new, it, e, why = load_step(q, t)
        its += it
        record["rounds"] += 1
        if not good:
            return False, q, f"friction round {k + 1} at load factor {t:.4g}: {why}", its
        q = q_new
    else:
        return False, q, (f"friction did not settle in {max_rounds} rounds at load factor {t:.4g} (threshold "
                          f"change {record['threshold_change_N'][-1]:.3g} N)"), its
    # the friction history this step's state was solved with (before the return mapping moves the
    # anchors of slipping pairs onto their slip cones): the Tresca problem of the equilibrium
    record["solved_history"] = contact.copy_history()
    record["anchor_change_m"].append(contact.return_map(asm.pair_points(q), t))
    return True, q, "", its


class ExudynEngine:
    """Exudyn backend.

    Options:

    * ``threads``: Exudyn's ``parallel.numberOfThreads`` (C++ object loops);
    * ``newton``: ``"fast"`` (default): a Newton loop driven from Python on Exudyn's
      residual, with the user-function tangent factorised by :mod:`exutorso.solve.linalg`
      (:func:`newton_fast`); ``"exudyn"``: Exudyn's own ``mbs.SolveStatic`` with
      ``EigenSparse`` (Eigen's SparseLU; ~10-40x slower factorisations on torso meshes);
    * ``linear_solver``: for ``newton = "fast"``: ``"auto"`` or a solver name of
      :mod:`exutorso.solve.linalg` (``pardiso``, ``cholmod``, ``superlu``, ...); a missing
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
      is factorised anew (default 30; more than half of them also renews it);
    * ``path_monitor``: for ``newton = "fast"``: the limit-point / hopeless-path predictor
      of adaptive load stepping (:mod:`exutorso.solve.loadpath`). ``"auto"`` (default): it
      starts probing the path's stiffness at the first failed load step and stops the
      path when smaller steps cannot reach the full load, and it checks the stability of
      the equilibrium a path reaches (:func:`exutorso.solve.loadpath.final_stability`:
      one more tangent and factorisation; an unstable end fails as ``limit_point`` at the
      last stable equilibrium of the path); ``"always"``: it also probes
      every accepted step of a path that goes well (a record of the stiffness along the
      whole path, ``solver.load_path``; one factorisation per load step more);
      ``"off"``: the step control of Exudyn's ``adaptiveStep`` alone (cut, at most
      ``MAX_CUTS`` times in a row), no check;
    * ``reproducible``: ``true`` (default): PARDISO in its conditional numerical
      reproducibility mode, so that two runs of a case on the same machine and thread
      count are bit-for-bit identical; ``false``: without it, and with PARDISO's parallel
      forward/backward solve: the preconditioner solves are about twice as fast on 2
      cores at 200k tets (an equilibrium 7-24 % faster from 100k to 440k tets, see
      ``benchmarks/README.md``), and
      two runs agree to the solver tolerance but not in every bit. For large meshes and
      studies where bit-identity does not matter;
    * ``line_search``: for ``newton = "fast"``: ``"energy"`` (default) accepts a Newton step
      by Armijo's rule on the total potential, ``"residual"`` takes the full step unless the
      residual grows more than tenfold (the rule before engine 0.8; a contact brace uses the
      potential either way). See :func:`newton_fast`.

    A converged fast Newton solve keeps its last factorisation with the equilibrium
    (``Equilibrium.engine["preconditioner"]``, an :class:`exutorso.solve.linalg.HeldFactor`,
    freed with it; with the final check, that of the final tangent): the preconditioner of
    the sensitivity solves.
    """

    name = "exudyn"
    version = "0.9.0"
    #: ``SolveSettings.q0`` (a warm start in this engine's coordinates) is honoured
    warm_start = True
    options = {"threads": 1, "newton": "fast", "linear_solver": "auto", "reuse_factorization": True,
               "factor_precision": "single", "pcg_max_iterations": 30, "path_monitor": "auto",
               "reproducible": True, "line_search": "energy"}
    parameters: dict = {}  # a solver: see exutorso.contracts.EngineBackend

    def __init__(self, threads: int = 1, newton: str = "fast", linear_solver: str = "auto",
                 reuse_factorization: bool = True, factor_precision: str = "single",
                 pcg_max_iterations: int = 30, path_monitor: str = "auto", reproducible: bool = True,
                 line_search: str = "energy"):
        from exutorso.solve import linalg

        if threads < 1:
            raise ValueError(f"exudyn engine: threads = {threads} must be >= 1")
        if newton not in ("fast", "exudyn"):
            raise ValueError(f"exudyn engine: newton = {newton!r}; valid: 'fast', 'exudyn'")
        if linear_solver != "auto" and linear_solver not in linalg.SOLVERS:
            raise ValueError(f"exudyn engine: linear_solver = {linear_solver!r}; valid: 'auto', "
                             + ", ".join(repr(x) for x in linalg.SOLVERS))
        self.threads = threads
        self.newton = newton
        #: a contact brace's force target is solved in the Newton system (``contact.target_N``)
        self.force_target = newton == "fast"
        self.linear_solver = linear_solver
        self.reuse_factorization = bool(reuse_factorization)
        if factor_precision not in linalg.PRECISIONS:
            raise ValueError(f"exudyn engine: factor_precision = {factor_precision!r}; valid: "
                             + ", ".join(repr(p) for p in linalg.PRECISIONS))
        self.factor_precision = factor_precision
        if not isinstance(pcg_max_iterations, int) or isinstance(pcg_max_iterations, bool) or pcg_max_iterations < 2:
            raise ValueError(f"exudyn engine: pcg_max_iterations = {pcg_max_iterations!r} must be an integer >= 2")
        self.pcg_max_iterations = pcg_max_iterations
        if path_monitor not in ("auto", "always", "off"):
            raise ValueError(f"exudyn engine: path_monitor = {path_monitor!r}; valid: 'auto', 'always', 'off'")
        self.path_monitor = path_monitor
        if not isinstance(reproducible, bool):
            raise ValueError(f"exudyn engine: reproducible = {reproducible!r} must be true or false")
        self.reproducible = reproducible
        if line_search not in LINE_SEARCHES:
            raise ValueError(f"exudyn engine: line_search = {line_search!r}; valid: "
                             + ", ".join(repr(x) for x in LINE_SEARCHES))
        self.line_search = line_search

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
                              pcg_max_iterations=self.pcg_max_iterations, path_monitor=self.path_monitor,
                              reproducible=self.reproducible, line_search=self.line_search)
            t_solve = time.perf_counter() - t0
            ok, iters = out["converged"], out["iterations"]
            q, lam, r = out["q"], out["lambda"], out["residual_ode2"]
            extra.update({k: out[k] for k in ("linear_solver", "krylov", "load_factor", "message", "steps",
                                              "factorizations", "line_search_halvings", "status", "reason",
                                              "history", "adaptive_recoveries", "stability", "worst_elements",
                                              "material_stability", "contact_fixed_point", "preconditioner",
                                              "load_path", "final_stability", "final_tangent")
                          if k in out})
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
        if model.loads.contact is not None:
            bp, bA = system.asm.brace_pose(q)
            extra.update({"brace_pose": (bp, bA), "contact_points": system.asm.pair_points(q),
                          "contact_history": model.loads.contact.copy_history(),
                          "strap_tension_N": float(model.loads.contact.strap_tension)})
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
        kept = eq.engine.get("final_tangent") or {}
        K = (kept["K"] if ft is not None and kept and kept["t"] == 1.0 and np.array_equal(kept["q"], eq.q)
             else None)  # the tangent the stability check of the equilibrium assembled at this state
        return rxyz_linearization(model, eq.q, par, ft, K=K)
