"""One Newton solver for every engine backend: a static problem's load path, line search,
convergence tests, failure diagnosis, factorisation reuse and inexact solves.

An engine backend states its problem as a :class:`~exutorso.solvers.problem.StaticProblem`
(residual, tangent, merit, state update, and the hooks of its subsystems, the force terms
with a state of their own such as the brace in contact: :mod:`~exutorso.solvers.subsystems`) and
:class:`NewtonSolver` solves it. The
residuals and tangents stay the engines' own (Exudyn's assembly against the reference
backend's), so that comparing the engines still compares two independent assemblies; the
driver on top is shared and tested on its own (``tests/unit/test_newton.py``, toy problems).
Modelled on DOLFINx's ``NewtonSolver`` over a ``NonlinearProblem``.

The algorithm (docs/theory.md, "Static equilibrium and the Newton solver"):

* **load path**: ``load_steps`` equal steps of the load factor ``t``; a step that fails is
  retried with a quarter of the increment and the increment doubles again after a success
  (as Exudyn's ``adaptiveStep``), down to ``1/4^max_cuts`` of a step; a later step starts
  from the secant predictor of the last two equilibria when the problem gives one; a warm
  start (``x0`` given) takes the full load at once;
* **convergence** per load step, as Exudyn's Newton: ``|r| <= abs_tol`` or ``|r| <= rel_tol
  r_ref`` (2-norm; ``r_ref`` the larger of the residual at the start of the step and after
  its first iteration), at most ``max_iterations`` iterations;
* **line search**: Armijo's rule on the problem's merit (the total potential; with Coulomb
  friction the Tresca potential frozen at the iterate) with halvings (``line_search =
  "energy"``), or none (``"none"``: the full Newton step, halved only where the trial state
  is refused or not finite; a problem without a merit needs it);
* **linear solves** (:mod:`~exutorso.solvers.newton_linear`): with ``reuse``, conjugate
  gradients (GMRES for a non-symmetric tangent) preconditioned with a factorisation of an
  earlier tangent (its symmetric frozen part), renewed when the Krylov solve gets slow
  (Eisenstat-Walker forcing terms, at most :data:`ETA_MAX`); without, a direct solve each
  iteration (the problem's own, when it has one);
* **failure**, detected early: stagnation, shrinking steps, inverted elements on every
  trial, a tangent that does not factorise, a non-finite residual; the load path ends after
  ``max_cuts`` cuts at one load factor or when the path monitor predicts a limit point;
  a failed solve is diagnosed at its last equilibrium (:mod:`exutorso.solvers.diagnosis`);
* **subsystems**: after each converged load step their states advance
  (:meth:`~exutorso.solvers.problem.StaticProblem.accept_load_step`; the brace in contact:
  the friction anchors' return mapping, or the former Tresca rounds); a subsystem's bordered
  equation (the contact brace's force target) makes its control (the strap tension) one
  more unknown (the bordered system of :mod:`exutorso.solvers.bordered`), as a phase at the
  full load, through intermediate targets, each failed one retried from the last
  equilibrium half the way first. The driver knows no contact: it calls the hooks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import bordered, diagnosis, linalg, loadpath
from .newton_linear import LinearSteps
from .problem import Inadmissible, StaticProblem  # noqa: F401  (importable from here as before)
from .subsystems import coulomb_fixed_point  # noqa: F401  (importable from here as before)

#: Largest relative residual of an inexact Newton step (``reuse``): a PCG iteration costs
#: a few percent of a Newton iteration on the torso, so the linear solves are kept tight.
ETA_MAX = 1e-4
#: Failure detection: a load step stagnates when the best residual of its last
#: ``STALL_WINDOW`` iterations is not below half the best one before them (an oscillating
#: residual that still makes progress goes on); the steps shrink when ``SHRINK_COUNT``
#: consecutive iterations needed a line-search factor of at most ``SHRINK_ALPHA``; the load
#: path stops after ``MAX_CUTS`` consecutive cuts of the load increment at one load factor
#: (a limit point, not a hard step). Reference: the StVK limit point at 36 % of 250 N took
#: 758 iterations to give up before these checks.
STALL_WINDOW = loadpath.STALL_WINDOW
SHRINK_ALPHA = 1.0 / 16.0
SHRINK_COUNT = 3
MAX_CUTS = 5
#: Newton step acceptance: Armijo on the merit (the potential), or none (full Newton steps,
#: unless the trial state is refused or not finite).
LINE_SEARCHES = ("energy", "none")
#: Line searches that were removed, and what to use instead.
REMOVED_LINE_SEARCHES = {
    "residual": "the former residual-growth rule (the full step unless the residual grew more than tenfold) "
                "was removed; use 'energy' (Armijo on the total potential, the default)",
}


def _norm(v) -> float:
    """The 2-norm, ``inf`` for a vector that overflows or is not finite (a diverging trial)."""
    with np.errstate(over="ignore", invalid="ignore"):
        e = float(np.linalg.norm(v))
    return e if np.isfinite(e) else np.inf


@dataclass
class NewtonOptions:
    """The driver's options (see the module docstring)."""

    abs_tol: float = 1e-9
    rel_tol: float = 1e-10
    max_iterations: int = 25
    line_search: str = "energy"
    max_halvings: int = 30
    #: not used: the residual-growth rule it bounded (``line_search = "residual"``) was removed;
    #: still accepted, as callers pass it
    max_growth: float = 10.0
    max_load_steps: int = 200
    max_cuts: int = MAX_CUTS
    reuse: bool = True
    linear_solver: str = "auto"
    factor_precision: str = "single"
    pcg_max_iterations: int = 30
    reproducible: bool = True
    path_monitor: str = "auto"
    adaptive: bool = True  # cut failed load steps (False: a failed step ends the path)

    def __post_init__(self):
        if self.line_search in REMOVED_LINE_SEARCHES:
            raise ValueError(f"newton: line_search = {self.line_search!r}: "
                             f"{REMOVED_LINE_SEARCHES[self.line_search]}")
        if self.line_search not in LINE_SEARCHES:
            raise ValueError(f"newton: line_search = {self.line_search!r}; valid: "
                             + ", ".join(repr(x) for x in LINE_SEARCHES))
        if self.path_monitor not in ("auto", "always", "off"):
            raise ValueError(f"newton: path_monitor = {self.path_monitor!r}; valid: 'auto', 'always', 'off'")


class _Silent:
    """No progress bar (an engine passes its own: :class:`exutorso.report.progress.LoadSteps`)."""

    def iteration(self, rec: dict) -> None:
        pass

    def steps_done(self, load_factor: float, residual: float) -> None:
        pass

    def close(self) -> None:
        pass


class NewtonSolver:
    """Solve a :class:`StaticProblem` along its load path (module docstring)."""

    def __init__(self, options: NewtonOptions | None = None):
        self.o = options or NewtonOptions()

    # ------------------------------------------------------------------ one load step
    def _step(self, p: StaticProblem, lin: LinearSteps, x0, t: float, target: float | None, st: dict):
        """Newton at load factor ``t`` from ``x0``: ``(ok, x, iterations, residual, why)``;
        ``target``: the force target as one more equation, the strap tension one more
        unknown (the tension takes its whole step, ``x`` is searched on the merit at it)."""
        o = self.o
        x = x0
        with_target = target is not None
        bc = p.bordered if with_target else None  # the subsystem whose control is one more unknown
        T = bc.control() if with_target else None
        fail_info = st["failure"]

        def residual(xs):
            r = p.residual(xs, t)
            e = _norm(r)
            if with_target:
                h_ = p.force_error(xs, t, target)
                e = float(np.hypot(e, h_))
            else:
                h_ = 0.0
            return r, (e if np.isfinite(e) else np.inf), h_

        try:
            r, e, h = residual(x)
        except Inadmissible as err:  # the state the step starts from (a warm start of another design)
            fail_info["reason"] = "element_inversion" if err.inverted else "inadmissible_start"
            return False, x, 0, np.inf, f"the step's start state is not admissible at load factor {t:.4g}: {err}"
        e_ref, e_prev = e, np.inf
        st["step_residuals"] = [e]
        eta = ETA_MAX
        it, short = 0, 0
        errs = [e]
        st["history"].append({"load_factor": t, "iteration": 0, "residual": e, "step_length": None})
        merit = o.line_search == "energy"

        def fail(reason, why):
            fail_info["reason"] = reason
            if with_target:
                bc.set_control(T)
                fail_info["force_error_N"] = float(h)
            return False, x, it, e, why

        while True:
            p.check_interrupted()
            if it == 1:
                e_ref = max(e_ref, e)
            if e <= o.abs_tol or e <= o.rel_tol * e_ref:
                return True, x, it, e, ""
            if not np.isfinite(e):
                return fail("non_finite", "non-finite residual")
            if it >= o.max_iterations:
                return fail("iteration_limit", f"{it} iterations without convergence (residual {e:.3e})")
            if it >= STALL_WINDOW and min(errs[-STALL_WINDOW:]) > 0.5 * min(errs[:-STALL_WINDOW]):
                return fail("stagnation", f"the residual stagnates at {e:.3e} (its best value did not halve "
                                          f"in the last {STALL_WINDOW} iterations: {min(errs):.3e})")
            if short >= SHRINK_COUNT:
                return fail("shrinking_steps", f"{short} Newton steps in a row shortened to <= "
                                               f"{SHRINK_ALPHA:g} by the line search (residual {e:.3e})")
            t0 = time.perf_counter()
            K = p.tangent(x, t)
            st["tm"]["tangent_s"] += time.perf_counter() - t0
            # inexact Newton: Eisenstat-Walker forcing term (choice 2, safeguarded), at most
            # ETA_MAX, and no tighter than reaching the convergence tolerance needs
            if it > 0:
                eta_ew = 0.9 * (e / e_prev) ** 2
                eta = min(ETA_MAX, max(eta_ew, 0.9 * eta**2 if 0.9 * eta**2 > 0.1 else 0.0))
            tol = max(o.abs_tol, o.rel_tol * e_ref)
            eta_k = max(1e-12, min(ETA_MAX, max(eta, 0.5 * tol / e)))
            xk = x

            def Ks():
                return p.frozen_tangent(K, xk, t)

            dx, why = lin.step(K, r, eta_k, Ks)
            if dx is None:
                return fail("singular_tangent", why)
            if not np.all(np.isfinite(dx)):
                return fail("singular_tangent", "singular tangent (non-finite Newton step)")
            b = None
            if with_target:  # K dx + b dT = r, c . dx = -h: block elimination with two solves
                c, b = p.force_rows(x, t)
                x2, why = lin.step(K, b, eta_k, Ks)
                if x2 is None:
                    return fail("singular_tangent", why)
                cx2 = float(c @ x2)
                if not (np.isfinite(cx2) and cx2 != 0.0):
                    return fail("target_force_not_reached", bc.uncontrollable)
                dT = bc.control_step(T, (float(c @ dx) + h) / cx2)
                dx = dx - x2 * dT
                bc.set_control(T + dT)
            alpha = 1.0
            p.before_line_search(x, t)
            if merit:  # Armijo on the merit (each load step minimises it)
                E0, E_scale = p.merit(x, t, scale=True)
                # d(merit)/d(alpha) at 0 (r = -gradient; at the new tension r - b dT)
                slope = -float(((r - b * dT) if with_target else r) @ dx)
            n_inverted = 0
            for _ in range(o.max_halvings + 1):
                xn = p.advance(x, dx, alpha)
                try:
                    rn, en, hn = residual(xn)
                except Inadmissible as err:  # the trial state is not admissible: shorten the step
                    p.check_interrupted()
                    rn, en, hn = None, np.inf, h
                    if err.inverted:
                        n_inverted += 1
                        fail_info["n_inverted"] += 1
                        if fail_info["inverted"] is None:
                            fail_info["inverted"] = xn
                    else:
                        fail_info["refused"] = str(err)
                if merit and np.isfinite(en):
                    En = p.merit(xn, t)
                    # below rounding of the merit, a smaller residual decides
                    if En <= E0 + 1e-4 * alpha * slope or (abs(En - E0) <= 1e-13 * E_scale and en < e):
                        break
                elif not merit and np.isfinite(en):  # line_search = "none": the first admissible trial
                    break
                alpha *= 0.5
                st["halvings"] += 1
            else:
                if n_inverted == o.max_halvings + 1:
                    return fail("element_inversion", f"every trial step inverts tissue elements, down to "
                                                     f"{alpha * 2:.2g} of the Newton step")
                if merit:
                    return fail("shrinking_steps", f"line search failed: no decrease of the potential along the "
                                                   f"Newton step after {o.max_halvings} halvings (residual {e:.3e})")
                return fail("shrinking_steps", f"backtracking failed: no admissible trial state (refused or not "
                                               f"finite) after {o.max_halvings} halvings (residual {e:.3e})")
            short = short + 1 if alpha <= SHRINK_ALPHA else 0
            x, r, e, e_prev, h = xn, rn, en, e, hn
            errs.append(e)
            st["step_residuals"].append(e)
            it += 1
            rec = {"load_factor": t, "iteration": it, "residual": e, "step_length": alpha,
                   "step_norm": alpha * _norm(dx)}
            if with_target:
                T = T + dT
                rec.update(phase=bc.target_phase, **bc.control_record(T, h))
            elif p.step_phase:
                rec["phase"] = p.step_phase
            rec.update(p.iteration_record(x, t))
            st["history"].append(rec)
            st["bar"].iteration(rec)

    # ------------------------------------------------------------------ the load path
    def solve(self, p: StaticProblem, x0, load_steps: int, warm: bool = False, bar=None) -> dict:
        """Solve ``p`` along its load path from ``x0`` (``warm``: a warm start, the full load at
        once; ``bar``: a progress bar with ``iteration(record)``, ``steps_done(t, residual)``
        and ``close()``). Returns a dict: ``converged``, ``status``, ``reason`` (a code of
        :data:`exutorso.solvers.diagnosis.CAUSES`), ``x``, ``load_factor``, ``iterations``,
        ``message``, ``history`` (one record per Newton iteration), ``steps`` (one per
        load-step attempt and force-target phase), ``adaptive_recoveries``,
        ``contact_fixed_point``, ``factorizations``, ``line_search_halvings``,
        ``linear_solver``, ``krylov``, ``timings``, ``preconditioner`` (the last
        factorisation, held alive), ``final_tangent`` (no contact brace) and, for a failed
        solve, the diagnosis (``stability``, ``worst_elements``, ``material_stability``);
        ``load_path`` and ``final_stability`` when the monitor ran."""
        o = self.o
        # the subsystems' record of the solve (the contact's friction rounds and anchor moves)
        fixed_point: dict = {}
        p.start(x0, fixed_point)
        tm = {"tangent_s": 0.0, "factorize_s": 0.0, "linear_solve_s": 0.0, "krylov_s": 0.0}
        lin = LinearSteps(p, o, tm)
        st = {"history": [], "halvings": 0, "tm": tm, "step_residuals": [],
              "failure": {"reason": "", "inverted": None, "refused": "", "n_inverted": 0},
              "bar": bar or _Silent()}
        failure = st["failure"]
        steps: list[dict] = []
        iterations = 0
        message = ""
        x = x0
        probe_solver = linalg.Solver(o.linear_solver, "double", o.reproducible)

        def load_derivative(xp, tp):
            h = 1e-4
            lo, hi = max(0.0, tp - h), tp + h
            return (p.residual(xp, hi) - p.residual(xp, lo)) / (hi - lo)

        def path_probe(xp, tp, state):
            """The stiffness along the load at an equilibrium (:func:`loadpath.stiffness_probe`):
            the frozen tangent and ``dr/dt`` (a central difference: exact for dead loads)."""
            with p.in_state(state):  # the friction state of that point
                f = load_derivative(xp, tp)
                t1 = time.perf_counter()
                K = p.frozen_tangent(p.tangent(xp, tp), xp, tp)
                tm["tangent_s"] += time.perf_counter() - t1
                return loadpath.stiffness_probe(K, f, probe_solver.factorize)

        def solve_step(xs, ts):  # for the Tresca rounds
            return self._step(p, lin, xs, ts, None, st)

        monitor = loadpath.LoadPathMonitor(path_probe, always=o.path_monitor == "always", dead_load=p.dead_load)
        monitor.start(x, 0.0, p.history())
        # the accepted equilibria of the path, with the friction state each was solved as
        path: list[tuple[Any, float, Any]] = []
        dt_max = 1.0 / max(1, load_steps)
        t_done, dt = 0.0, (1.0 if warm else dt_max)
        ok = True
        cuts, recoveries = 0, 0
        verdict = None
        prev_point = None
        bc = p.bordered  # a subsystem's bordered equation (the force target), or None
        target = bc.target if bc is not None else None
        target_done = False
        while t_done < 1.0 - 1e-12:
            t = 1.0 if t_done + dt > 1.0 - 1e-12 else t_done + dt  # (the last step ends exactly at 1)
            failure.update(reason="", inverted=None, refused="", n_inverted=0)
            saved = p.history()
            x_start = x
            if prev_point is not None:  # the secant predictor along the load path
                pred = p.predict(prev_point, x, t_done, t)
                x_start = x if pred is None else pred
            # a warm start near the solution takes the force target from its first iteration
            warm_target = target is not None and warm and t_done == 0.0 and t == 1.0
            good, x_new, it, e, why = self._step(p, lin, x_start, t, target if warm_target else None, st)
            target_done = target_done or (good and warm_target)
            iterations += it
            steps.append({"load_factor": t, "iterations": it, "residual": e, "converged": good,
                          "reason": failure["reason"], "residual_history": list(st["step_residuals"])})
            if good:
                good, x_new, why, its = p.accept_load_step(x_new, t, solve_step, fixed_point)
                iterations += its
                if not good and "did not settle" in why:
                    failure["reason"] = "contact_not_settled"
            st["bar"].steps_done(t_done if not good else t, e)
            if good:
                verdict = None if o.path_monitor == "off" else monitor.accepted(x_new, t, t - t_done)
                if verdict:  # an unstable equilibrium: stop at the last stable one
                    p.set_history(saved)
                    ok = False
                    message = f"load factor {t:.6g}: {verdict[1]}; stopped at load factor {t_done:.6g}"
                    break
                prev_point = (x, t_done)
                x, t_done = x_new, t
                if o.path_monitor != "off":
                    path.append((x, t, p.solved_history(fixed_point)))
                recoveries += cuts > 0
                cuts = 0
                dt = min(dt_max, 2.0 * dt)  # grow back after a reduced step (Exudyn: adaptiveStepIncrease)
                continue
            p.set_history(saved)  # a failed attempt leaves the friction history as it was
            dt *= 0.25  # Exudyn: adaptiveStepDecrease
            cuts += 1
            hard = failure["reason"] in ("singular_tangent", "non_finite")
            tiny = dt < dt_max * 0.25**o.max_cuts
            # can smaller steps still lead to the full load? (a limit point ahead, no progress;
            # without adaptive steps only whether the path passed a limit point)
            verdict = (None if hard or o.path_monitor == "off"
                       else monitor.verdict(x, t_done, t, dt if o.adaptive else dt_max))
            if (not o.adaptive or verdict or tiny or len(steps) >= o.max_load_steps or cuts >= o.max_cuts
                    or (hard and cuts >= 2)):
                ok = False
                if verdict:
                    limit = verdict[1]
                elif not o.adaptive:
                    limit = "load steps are not cut"
                elif tiny or cuts >= o.max_cuts:
                    limit = (f"the load increment fell to {4 * dt:.2g} (1/{dt_max / (4 * dt):.0f} of a load step) "
                             f"after {len(steps)} attempts")
                else:
                    limit = f"{len(steps)} load-step attempts"
                message = f"load factor {t:.6g}: {why}; {limit}; stopped at load factor {t_done:.6g}"
                break
        if ok and target is not None and not target_done:
            # the force target: the strap tension one more unknown of the Newton system at the
            # full put-on, from its equilibrium and friction state (a phase of the same loop),
            # through intermediate targets when the put-on's force is far from it
            T_start = bc.control()
            N_put_on = p.force_error(x, 1.0, 0.0)
            reached = N_put_on
            goals = bordered.targets(N_put_on, target)
            retries = 0
            while goals:
                goal = goals[0]
                failure.update(reason="", inverted=None, refused="", n_inverted=0)
                T_from = bc.control()
                good, x_new, it, e, why = self._step(p, lin, x, 1.0, goal, st)
                iterations += it
                steps.append({"load_factor": 1.0, "iterations": it, "residual": e, "converged": good,
                              "reason": failure["reason"], "residual_history": list(st["step_residuals"]),
                              "phase": bc.target_phase, "target_N": float(goal), **bc.phase_record(T_from)})
                st["bar"].steps_done(1.0, e)
                if not good and retries < bordered.MAX_RETRIES and bordered.splittable(reached, goal):
                    # a failed phase: from the last equilibrium, half the way first (geometrically)
                    bc.set_control(T_from)
                    goals.insert(0, bordered.halfway(reached, goal))
                    retries += 1
                    continue
                if not good:
                    break
                good, x_new, why, its = p.accept_load_step(x_new, 1.0, solve_step, fixed_point)
                iterations += its
                if not good:
                    break
                goals.pop(0)
                x, reached = x_new, goal
                if path:
                    path[-1] = (x, 1.0, p.solved_history(fixed_point))
            if not good:
                ok = False
                failure["reason"] = "target_force_not_reached" if failure["reason"] in (
                    "", "stagnation", "shrinking_steps", "iteration_limit", "target_force_not_reached") \
                    else failure["reason"]
                message = bc.target_failure(target, goal, reached, N_put_on, T_start, why)
        st["bar"].close()
        final = None
        final_tangent: dict = {}
        if ok and o.path_monitor != "off":
            # is the equilibrium reached stable? (a path with no failed step is never probed on the way)
            def count_negative(xp, tp, state):
                """By the Newton loop's own factorisation (its precision, the ordering reused): the
                factor of the final tangent is then the one the sensitivity solves are
                preconditioned with, and its matrix is kept for the linearisation."""
                def assemble():
                    t1 = time.perf_counter()
                    K = p.frozen_tangent(p.tangent(xp, tp), xp, tp)
                    tm["tangent_s"] += time.perf_counter() - t1
                    if not final_tangent and not p.subsystems:  # the end point's (the first one checked;
                        # with a subsystem the linearisation is not this frozen tangent's)
                        final_tangent.update(x=xp, t=float(tp), K=K)
                    return K

                return loadpath.count_negative(assemble, lin.factorize, p, state)

            final, unstable = loadpath.final_stability(path, monitor, count_negative)
            if unstable is not None:
                ok = False
                x, t_done, hist_last = unstable
                message = final.pop("message")
                p.set_history(hist_last)
                verdict = ("limit_point", message)
                failure["reason"] = "limit_point"
                lin.F = None  # (not the factor of a converged equilibrium)
        probe_solver.close()
        reason = failure["reason"] if not ok else ""
        # the monitor's reason, except that a path stopped for want of progress keeps a specific
        # symptom of its last attempt (contact that does not settle, inverted elements, ...)
        if verdict and not (verdict[0] == "stagnation" and reason not in ("", "stagnation", "shrinking_steps",
                                                                           "iteration_limit")):
            reason = verdict[0]
        if not ok and len(steps) >= o.max_load_steps and cuts < o.max_cuts:
            reason = "load_step_limit"
        diag: dict = {}
        if not ok:
            diag = self._diagnose(p, x, t_done, reason, failure, bool(verdict))
            reason = diag.pop("reason")
            message += diag.pop("message_suffix", "")
        if monitor.points or o.path_monitor == "always":
            diag["load_path"] = monitor.record()
        if final is not None:
            diag["final_stability"] = final
        held = None
        if ok and lin.F is not None:
            # the last factorisation stays alive with its solver (freed with the equilibrium):
            # the preconditioner of the sensitivity solves (exutorso.analysis.sensitivity)
            held = linalg.HeldFactor(lin.solver, lin.F)
        else:
            lin.solver.close()
        return {
            "converged": ok, "status": "converged" if ok else "failed", "reason": reason,
            "history": st["history"], "adaptive_recoveries": recoveries, **diag,
            "x": x, "load_factor": t_done, "iterations": iterations,
            "contact_fixed_point": fixed_point, "factorizations": lin.factorizations,
            "line_search_halvings": st["halvings"], "message": message, "steps": steps,
            "linear_solver": {"requested": o.linear_solver, **lin.record()}, "krylov": lin.krylov_record(),
            "timings": tm, "preconditioner": held, "final_tangent": final_tangent if ok else {},
        }

    def _diagnose(self, p: StaticProblem, x, t_done: float, reason: str, failure: dict, predicted: bool) -> dict:
        """Why a solve failed, at its last equilibrium: the frozen tangent's eigenvalue nearest
        zero against the one at rest and its mode, the least stable and the worst elements."""
        t0 = time.perf_counter()
        x0 = p.rest()
        stab = diagnosis.stability(p.model, p.free, p.frozen_tangent(p.tangent(x, t_done), x, t_done),
                                   p.frozen_tangent(p.tangent(x0, 0.0), x0, 0.0),
                                   factorize=lambda A: linalg.factorize(A, self.o.linear_solver))
        nodes = p.tissue_nodes(x)
        mat = diagnosis.element_stability(p.model, nodes) if nodes is not None else {}
        reason = diagnosis.classify(reason, stab, mat, failure["n_inverted"], predicted=predicted)
        suffix = ""
        if failure["n_inverted"] and reason in ("element_inversion", "limit_point"):
            suffix += f" ({failure['n_inverted']} trial steps of the last attempt inverted tissue elements)"
        worst_at = failure["inverted"] if failure["inverted"] is not None else x
        worst_nodes = p.tissue_nodes(worst_at if reason == "element_inversion" else x)
        worst = diagnosis.worst_elements(p.model, worst_nodes) if worst_nodes is not None else []
        if failure.get("refused"):
            suffix += f" (trial states refused: {failure['refused'].strip()})"
        return {"reason": reason, "message_suffix": suffix, "stability": stab, "worst_elements": worst,
                "material_stability": mat, "diagnosis_s": time.perf_counter() - t0}
