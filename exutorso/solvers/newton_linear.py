"""The linear solves of the Newton steps (:class:`exutorso.solvers.newton.NewtonSolver`;
docs/theory.md, "Static equilibrium and the Newton solver"): with ``reuse``, conjugate
gradients (GMRES for a non-symmetric tangent, :mod:`~exutorso.solvers.krylov`) preconditioned
with a factorisation (:mod:`~exutorso.solvers.linalg`) of an earlier tangent's symmetric frozen
part, renewed when the Krylov solve gets slow; a single-precision factor that falls short is
replaced by a double one; without ``reuse``, a direct solve each iteration (the problem's
own, when it has one).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from . import krylov, linalg
from .problem import StaticProblem


class LinearSteps:
    """The Newton steps' linear solves for ``problem``: factorisation reuse and Krylov solves,
    or direct. ``o`` are the driver's :class:`~exutorso.solvers.newton.NewtonOptions` (``reuse``,
    ``linear_solver``, ``factor_precision``, ``reproducible``, ``pcg_max_iterations``), ``tm``
    its timings [s], to which the factorisations and solves add."""

    def __init__(self, problem: StaticProblem, o, tm: dict):
        self.p, self.o, self.tm = problem, o, tm
        precision = o.factor_precision if o.reuse else "double"
        self.solver = linalg.Solver(o.linear_solver, precision, o.reproducible)
        self.F = None
        self.aged = True
        self.factorizations = 0
        self.used: dict[str, int] = {}
        self.skipped: dict[str, str] = {}
        self.kry = {"solves": 0, "iterations": 0, "refused": 0, "precision": precision, "direct": 0}

    def factorize(self, K):
        t1 = time.perf_counter()
        F = self.solver.factorize(K)
        self.tm["factorize_s"] += time.perf_counter() - t1
        self.factorizations += 1
        self.used[F.solver] = self.used.get(F.solver, 0) + 1
        self.skipped.update({k: v for k, v in F.info["skipped"]})
        self.F, self.aged = F, False
        if not self.kry["precision"].endswith("fell short)"):
            self.kry["precision"] = F.info["precision"]
        return F

    def _krylov(self, K, rhs, eta):
        t0 = time.perf_counter()
        method = krylov.pcg if self.p.symmetric else krylov.gmres
        x, its = method(K, rhs, self.F.solve, eta, self.o.pcg_max_iterations)
        self.tm["krylov_s"] += time.perf_counter() - t0
        self.kry["iterations"] += its
        self.kry["solves" if x is not None else "refused"] += 1
        # the preconditioner only ages: once a step needs more than half the iterations
        # allowed, the next one factorises
        self.aged = x is None or its > self.o.pcg_max_iterations // 2
        return x

    def _direct(self, K, rhs):
        t0 = time.perf_counter()
        dx = self.p.direct_solve(K, rhs)
        if dx is None:
            dx = linalg.solve_unsymmetric(K, rhs) if not self.p.symmetric else self.factorize(K).solve(rhs)
        self.tm["linear_solve_s"] += time.perf_counter() - t0
        return dx

    def step(self, K, rhs, eta, Ks: Callable):
        """``K^-1 rhs``: ``(dx, why)``, ``dx = None`` if ``K`` could not be factorised."""
        try:
            if not self.o.reuse:
                self.kry["direct"] += 1
                return self._direct(K, rhs), ""
            if self.F is not None and not self.aged:
                dx = self._krylov(K, rhs, eta)
                if dx is not None:
                    return dx, ""
            self.factorize(Ks())
            dx = self._krylov(K, rhs, eta)
            if dx is None and self.F.info["precision"] == "single":
                # not a good enough preconditioner in single precision: double from here on
                self.solver.close()
                self.solver = linalg.Solver(self.o.linear_solver, "double", self.o.reproducible)
                self.kry["precision"] = "double (single fell short)"
                self.factorize(Ks())
                dx = self._krylov(K, rhs, eta)
            if dx is None:  # K not positive definite (or not symmetric): the exact solve
                self.kry["direct"] += 1
                t0 = time.perf_counter()
                dx = self.F.solve(rhs) if self.p.symmetric else linalg.solve_unsymmetric(K, rhs)
                self.tm["linear_solve_s"] += time.perf_counter() - t0
            return dx, ""
        except (linalg.LinalgError, RuntimeError, ValueError, np.linalg.LinAlgError) as err:
            return None, f"tangent not factorisable: {err}"

    def record(self) -> dict:
        return {"used": self.used, "skipped": self.skipped}

    def krylov_record(self) -> dict:
        k = self.kry
        return {"reuse": self.o.reuse, "accepted": k["solves"], "refused": k["refused"],
                "pcg_iterations": k["iterations"], "factor_precision": k["precision"], "direct_solves": k["direct"]}
