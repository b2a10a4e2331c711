"""The Exudyn engine backend.

Model in Exudyn 1.13.6 (each choice below measured on that version; the tests hold the checks):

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

from exutorso.contracts import Configurable, Option
from exutorso.solvers import linalg, newton
from exutorso.mechanics.assembly import FreeTangent, RxyzAssembly
from exutorso.solvers.equilibrium import Equilibrium, SolveSettings
from exutorso.solvers.linearization import Linearization, rxyz_linearization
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


#: Failure detection and line searches: :mod:`exutorso.solvers.newton` (the driver both
#: engines share); the names are kept here for scripts that read them.
ETA_MAX = newton.ETA_MAX
STALL_WINDOW = newton.STALL_WINDOW
SHRINK_ALPHA = newton.SHRINK_ALPHA
SHRINK_COUNT = newton.SHRINK_COUNT
MAX_CUTS = newton.MAX_CUTS
#: the engine's ``line_search`` option (the driver also takes "none", which this engine does not offer)
LINE_SEARCHES = ("energy", "residual")


class ExudynProblem(newton.StaticProblem):
    """The static problem of an :class:`ExudynSystem` for :class:`exutorso.solvers.newton.NewtonSolver`:
    Exudyn's residual (:class:`ExudynResidual`) on the free coordinates (the supports are
    linear coordinate constraints ``q_fixed = 0``, eliminated, so their multipliers never
    enter the free rows), the free tangent :attr:`ExudynSystem.free_tangent` (the same
    sparse user-function Jacobians Exudyn's own Newton assembles, in one fixed pattern), the
    total potential as the merit (:meth:`exutorso.mechanics.assembly.RxyzAssembly.potential`;
    the driver's ``line_search`` decides whether it is used), and the contact brace's
    friction history and force target."""

    def __init__(self, system: "ExudynSystem"):
        self.system = system
        self.asm = asm = system.asm
        self.model = system.model
        self.free = np.setdiff1d(np.arange(asm.ndof), asm.fixed_dofs())
        self.res = ExudynResidual(system)
        self.ftangent = system.free_tangent
        if not np.array_equal(self.ftangent.free, self.free):
            raise RuntimeError("exudyn: free coordinates of the tangent and of the Newton loop differ")
        self.contact = asm.contact
        # Coulomb friction inside the Newton iteration: a non-symmetric consistent tangent (GMRES
        # preconditioned with the frozen Tresca tangent, SuperLU as the direct fallback) and the
        # line search's merit frozen at each iterate (exutorso.mechanics.contact.BraceContact.freeze)
        self.symmetric = self.contact is None or not self.contact.coulomb
        self.check_interrupted = check_interrupted

    def residual(self, q, t):
        try:
            return self.res(q, t)[self.free]
        except exu.ModelError as err:  # the trial state is not admissible (inverted tissue elements,
            # or a plugin that refuses the state, e.g. a joint rotation of 180 deg)
            self.check_interrupted()  # a Ctrl-C inside a user function arrives wrapped
            msg = str(err)
            raise newton.Inadmissible(msg.split("\n")[1] if "\n" in msg else msg,
                                      inverted="InvertedElementError" in msg) from None

    def tangent(self, q, t):
        return self.ftangent(q, t)

    def frozen_tangent(self, K, q, t):
        return self.ftangent.frozen(K, q, t)

    def merit(self, q, t, scale=False):
        return self.asm.potential(q, t, scale=scale)

    def advance(self, q, dq, alpha):
        qn = q.copy()
        qn[self.free] += alpha * dq
        return qn

    def predict(self, prev, q, t_done, t):
        if self.contact is None or not self.contact.coulomb or t_done <= prev[1]:
            return None
        return q + (t - t_done) / (t_done - prev[1]) * (q - prev[0])

    def pair_points(self, q):
        return self.asm.pair_points(q)

    def force_rows(self, q, t):
        _, c = self.asm.normal_total(q, t)
        return c[self.free], self.asm.strap_gradient(q, t)[self.free]

    def tissue_nodes(self, q):
        return self.asm.tissue_positions(q) if self.model.tissue is not None else None

    def rest(self):
        return np.zeros(self.asm.ndof)


def newton_fast(system: "ExudynSystem", settings: SolveSettings, linear_solver: str = "auto",
                max_halvings: int = 30, max_growth: float = 10.0, max_load_steps: int = 200,
                reuse: bool = True, factor_precision: str = "single", pcg_max_iterations: int = 30,
                max_cuts: int = MAX_CUTS, path_monitor: str = "auto", reproducible: bool = True,
                line_search: str = "energy") -> dict:
    """Static equilibrium by the shared Newton driver (:class:`exutorso.solvers.newton.NewtonSolver`)
    on Exudyn's residual (:class:`ExudynProblem`); the state reached is written back into
    Exudyn (coordinates, load factor, support multipliers). What the driver does:

    * residual: Exudyn's (:class:`ExudynResidual`), restricted to the free coordinates
      (the supports are linear coordinate constraints ``q_fixed = 0``; they are
      eliminated, so their multipliers never enter the free rows);
    * tangent: :attr:`ExudynSystem.free_tangent`, the same sparse user-function
      Jacobians Exudyn's own Newton assembles (:meth:`ExudynSystem.tangent`), restricted
      to the free coordinates and assembled into one fixed pattern;
    * load steps: ``settings.load_steps`` equal steps of the load factor; a step that
      fails (iteration limit, failed backtracking, non-finite values) is retried with a
      quarter of the increment and the increment doubles again after a success (as
      Exudyn's ``adaptiveStep``), at most ``max_cuts`` times in a row at one load factor and
      ``max_load_steps`` attempts in all; a later step of a contact put-on starts from the
      secant predictor of the last two equilibria;
    * convergence per load step, as Exudyn's Newton (``weightTolerancePerCoordinate``
      off, ``adaptInitialResidual`` on): ``|r_free| <= abs_tol`` or
      ``|r_free| <= rel_tol r_ref`` (2-norm; ``r_ref`` = the larger of the residual at the
      start of the step and after its first iteration), at most
      ``settings.max_iterations`` iterations per step;
    * linear systems, ``reuse = True`` (default): an inexact Newton method. The step
      solves ``K dq = -r`` with the current tangent by conjugate gradients
      (:func:`exutorso.solvers.linalg.pcg`) preconditioned with a factorisation of an earlier
      tangent (:class:`exutorso.solvers.linalg.Solver` with ``linear_solver``, in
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
      equilibrium (:func:`exutorso.solvers.diagnosis.stability`: the tangent's eigenvalue nearest
      zero against the one at rest, and its mode; :func:`exutorso.solvers.diagnosis.worst_elements`).

    The converged coordinates, the load factor and the support multipliers (recovered
    from the residual rows of the fixed coordinates) are written back into Exudyn's
    current state. Returns a dict with ``converged``, ``q`` ``(ndof,)``, ``load_factor``,
    ``iterations``, ``message``, ``linear_solver`` (what ran, what was skipped) and
    per-phase ``timings`` [s]; and the diagnosis: ``status`` (``"converged"`` or
    ``"failed"``), ``reason`` (a code of :data:`exutorso.solvers.diagnosis.CAUSES`, ``""`` when
    converged), ``history`` (one record per Newton iteration: load factor, iteration,
    residual, line-search factor), ``adaptive_recoveries`` (cut load steps that then
    converged), ``stability`` and ``worst_elements`` (failed solves).
    """
    problem = ExudynProblem(system)
    asm = system.asm
    n = asm.ndof
    q = system.q()  # the initial state (InitializeSolver reset it)
    if settings.q0 is not None:  # a warm start
        if len(settings.q0) != n:
            raise ValueError(f"exudyn: initial coordinates q0 have {len(settings.q0)} entries, the model has {n}")
        q = np.array(settings.q0, dtype=float)
    options = newton.NewtonOptions(
        abs_tol=settings.abs_tol, rel_tol=settings.rel_tol, max_iterations=settings.max_iterations,
        line_search=line_search, max_halvings=max_halvings, max_growth=max_growth, max_load_steps=max_load_steps,
        max_cuts=max_cuts, reuse=reuse, linear_solver=linear_solver, factor_precision=factor_precision,
        pcg_max_iterations=pcg_max_iterations, reproducible=reproducible, path_monitor=path_monitor)
    out = newton.NewtonSolver(options).solve(problem, q, settings.load_steps, warm=settings.q0 is not None,
                                             bar=progress.LoadSteps())  # (on a terminal; silent otherwise)
    q, t_done, res = out.pop("x"), out["load_factor"], problem.res
    ft = out.get("final_tangent") or {}
    if ft:
        out["final_tangent"] = {"q": np.array(ft["x"], copy=True), "t": ft["t"], "K": ft["K"]}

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
    res.finalize()
    sd = system.mbs.systemData
    sd.SetODE2Coordinates(q, exu.ConfigurationType.Current)
    sd.SetAECoordinates(lam, exu.ConfigurationType.Current)
    sd.SetTime(t_done, exu.ConfigurationType.Current)
    out["timings"] = {**out["timings"], "residual_s": res.seconds, "residual_calls": res.calls}
    return {**out, "q": q, "lambda": lam, "residual_ode2": r[:n]}


class ExudynEngine(Configurable):
    """Exudyn backend: the model as Exudyn bodies, user-function forces and constraints, solved by Newton.

    Options (declared with their defaults in :attr:`options`), in more detail:

    * ``threads``: Exudyn's ``parallel.numberOfThreads`` (C++ object loops);
    * ``newton``: ``"fast"`` (default): a Newton loop driven from Python on Exudyn's
      residual, with the user-function tangent factorised by :mod:`exutorso.solvers.linalg`
      (:func:`newton_fast`); ``"exudyn"``: Exudyn's own ``mbs.SolveStatic`` with
      ``EigenSparse`` (Eigen's SparseLU; ~10-40x slower factorisations on torso meshes);
    * ``linear_solver``: for ``newton = "fast"``: ``"auto"`` or a solver name of
      :mod:`exutorso.solvers.linalg` (``pardiso``, ``cholmod``, ``superlu``, ...); a missing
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
      of adaptive load stepping (:mod:`exutorso.solvers.loadpath`). ``"auto"`` (default): it
      starts probing the path's stiffness at the first failed load step and stops the
      path when smaller steps cannot reach the full load, and it checks the stability of
      the equilibrium a path reaches (:func:`exutorso.solvers.loadpath.final_stability`:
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
    (``Equilibrium.engine["preconditioner"]``, an :class:`exutorso.solvers.linalg.HeldFactor`,
    freed with it; with the final check, that of the final tangent): the preconditioner of
    the sensitivity solves.
    """

    kind = "engine"
    name = "exudyn"
    version = "0.9.0"
    #: ``SolveSettings.q0`` (a warm start in this engine's coordinates) is honoured
    warm_start = True
    options = {
        "threads": Option(1, "Exudyn's parallel.numberOfThreads (its C++ object loops)", range=(1, None)),
        "newton": Option("fast", "'fast': a Newton loop driven from Python on Exudyn's residual; 'exudyn': "
                         "Exudyn's own SolveStatic (EigenSparse)", choices=("fast", "exudyn")),
        "linear_solver": Option("auto", "factorisation of the tangent (newton = 'fast'); a missing optional solver "
                                "falls back, recorded in result.json", choices=("auto",) + linalg.SOLVERS),
        "reuse_factorization": Option(True, "inexact Newton: each step by PCG preconditioned with an earlier "
                                      "factorisation (false: a factorisation per iteration)"),
        "factor_precision": Option("single", "precision of the preconditioner's factorisation (PARDISO only)",
                                   choices=linalg.PRECISIONS),
        "pcg_max_iterations": Option(30, "PCG iterations per Newton step before the tangent is factorised anew",
                                     range=(2, None)),
        "path_monitor": Option("auto", "limit-point predictor of adaptive load stepping: 'auto' from the first "
                               "failed step, 'always' at every step, 'off'", choices=("auto", "always", "off")),
        "reproducible": Option(True, "PARDISO's conditional numerical reproducibility (bit-identical runs; false: "
                               "faster preconditioner solves)"),
        "line_search": Option("energy", "accept a Newton step by Armijo's rule on the potential ('energy') or "
                              "unless the residual grows tenfold ('residual')", choices=LINE_SEARCHES),
    }
    parameters: dict = {}  # a solver: see exutorso.contracts.EngineBackend

    def configure(self, threads, newton, linear_solver, reuse_factorization, factor_precision, pcg_max_iterations,
                  path_monitor, reproducible, line_search):
        self.threads = threads
        self.newton = newton
        #: a contact brace's force target is solved in the Newton system (``contact.target_N``)
        self.force_target = newton == "fast"
        self.linear_solver = linear_solver
        self.reuse_factorization = bool(reuse_factorization)
        self.factor_precision = factor_precision
        self.pcg_max_iterations = pcg_max_iterations
        self.path_monitor = path_monitor
        self.reproducible = reproducible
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
