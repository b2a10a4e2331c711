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

import numpy as np
import scipy.sparse as sp

import exudyn as exu
from exudyn.utilities import InertiaSphere, ObjectGenericODE2, NodePoint, NodePointGround
from exudyn.utilities import MarkerNodeCoordinate, CoordinateConstraint

from exutorso.assembly import RxyzAssembly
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

        calls = self.calls

        def skel_force(mbs_, t, item, q, q_t):
            t0 = time.perf_counter()
            q = np.asarray(q)
            out = t * asm.bone_load_force(q) - asm.joints_force(q)
            calls["force"] += 1
            calls["force_s"] += time.perf_counter() - t0
            return out

        def skel_jac(mbs_, t, item, q, q_t, fODE2, fODE2_t):
            t0 = time.perf_counter()
            q = np.asarray(q)
            K = asm.joints_stiffness(q) + t * asm.bone_load_stiffness(q)
            calls["jacobian"] += 1
            out = _container(K, fODE2)
            calls["jacobian_s"] += time.perf_counter() - t0
            return out

        self.skeleton = mbs.AddObject(
            ObjectGenericODE2(nodeNumbers=self.bone_nodes, forceUserFunction=skel_force, jacobianUserFunction=skel_jac)
        )

        self.tissue_nodes = []
        if model.tissue is not None:
            X = model.tissue.mesh.nodes
            for i in model.tissue.free:
                self.tissue_nodes.append(mbs.AddNode(NodePoint(referenceCoordinates=list(X[i]))))

            def tis_force(mbs_, t, item, q, q_t):
                t0 = time.perf_counter()
                q = np.asarray(q)
                out = t * asm.node_load_force(q) - asm.tissue_force(q)
                calls["force"] += 1
                calls["force_s"] += time.perf_counter() - t0
                return out

            def tis_jac(mbs_, t, item, q, q_t, fODE2, fODE2_t):
                t0 = time.perf_counter()
                q = np.asarray(q)
                K = asm.tissue_stiffness(q) + t * asm.node_load_stiffness(q)
                calls["jacobian"] += 1
                out = _container(K, fODE2)
                calls["jacobian_s"] += time.perf_counter() - t0
                return out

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


class ExudynEngine:
    name = "exudyn"
    version = "0.1.0"
    options = {"threads": 1}

    def __init__(self, threads: int = 1):
        if threads < 1:
            raise ValueError(f"exudyn engine: threads = {threads} must be >= 1")
        self.threads = threads

    def build(self, model, settings: SolveSettings | None = None) -> ExudynSystem:
        return ExudynSystem(model, settings or SolveSettings(), self.threads)

    def solve(self, model, settings: SolveSettings | None = None) -> Equilibrium:
        settings = settings or SolveSettings()
        t0 = time.perf_counter()
        system = self.build(model, settings)
        t_build = time.perf_counter() - t0
        mbs = system.mbs
        t0 = time.perf_counter()
        try:
            ok = mbs.SolveStatic(system.settings, updateInitialValues=False, storeSolver=True)
        except exu.SolverError:  # no convergence (step size below the minimum): reported, not raised
            ok = False
        t_solve = time.perf_counter() - t0
        solver = mbs.sys["staticSolver"]
        iters = int(solver.it.newtonStepsCount)
        q = system.q()
        lam = np.array(mbs.systemData.GetAECoordinates())
        r, _ = system.residual_and_jacobian(dense=False)
        n2 = system.asm.ndof
        reactions = [
            {"bone": model.bone_names[b], "dof": ["ux", "uy", "uz", "a", "b", "c"][c], "value": float(lam[i])}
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
            newton_iterations=iters,
            residual_norm=float(np.linalg.norm(r[:n2])),
            timings={
                "engine_build_s": t_build,
                "solve_s": t_solve,
                "user_force_s": system.calls["force_s"],
                "user_jacobian_s": system.calls["jacobian_s"],
            },
            engine={"system": system, "jacobian_calls": system.calls["jacobian"],
                    "gradient": system.asm.gradient(q)},
        )

    def linearize(self, model, eq: Equilibrium, par) -> Linearization:
        """Tangent, parameter derivatives and feature Jacobian on the free Rxyz coordinates.

        The tangent is the sum of the sparse Jacobians that the two GenericODE2 user
        functions hand to Exudyn's Newton solver (Exudyn exports system Jacobians only
        densely); the supports' coordinate constraints are eliminated, which is the same
        as solving the KKT system of these linear constraints.
        """
        return rxyz_linearization(model, eq.q, par)
