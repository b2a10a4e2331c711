"""The constrained optimisation of a design problem (scipy ``minimize`` on the variables
scaled to [0, 1]) and what it writes: the history and the optimised case."""

from __future__ import annotations

import copy
import csv
import io
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..case import dumps_toml
from .problem import Point, Problem


@dataclass
class DesignResult:
    """The outcome of :func:`optimise`."""

    problem: Problem
    start: Point
    best: Point
    history: list[dict[str, Any]]
    message: str
    success: bool
    iterations: int
    seconds: float
    #: one record per start of the multi-start (``design.starts``): where it began, its best
    #: objective, solves, and why it ended
    starts: list[dict[str, Any]] = None
    #: every feasible design evaluated, best objective first
    ranked_feasible: list[Point] = None


class _SolveBudget(Exception):
    """The optimiser's full solves (``design.max_solves``) are used up."""


def solve_by_halves(problem: Problem, x, warm: Point, eq, m, max_halvings: int = 2):
    """A contact brace whose design step from ``warm`` failed (a jump of the pads into the skin
    the single warm-started load step cannot follow): the step is taken in halves instead,
    the brace re-fitted at ``warm.x + (x - warm.x) / 2`` and from there at ``x`` (each half
    halved again, down to ``2**-max_halvings``). Returns ``(model, eq, why)``: the last
    solve at ``x`` and a note of the path (empty when no intermediate design converged)."""
    n_mid = 0

    def go(xa: np.ndarray, pa: Point, depth: int):
        nonlocal n_mid
        xm = 0.5 * (pa.x + xa)
        mm, em = problem.solve(xm, warm=pa)
        if not em.converged:
            if depth + 1 >= max_halvings:
                return None
            got = go(xm, pa, depth + 1)
            if got is None:
                return None
            mm, em = got
        n_mid += 1
        mid = Point(x=xm, model=mm, eq=em, values={})
        m2, e2 = problem.solve(xa, warm=mid)
        if not e2.converged and depth + 1 < max_halvings:
            got = go(xa, mid, depth + 1)
            if got is not None:
                return got
        return m2, e2

    got = go(np.asarray(x, float), warm, 0)
    if got is None:
        return m, eq, ""
    m2, e2 = got
    return m2, e2, (f"the step re-fitted through {n_mid} intermediate design(s)" if e2.converged else
                    f"also failed through {n_mid} intermediate design(s)")


def start_points(problem: Problem, u_start: np.ndarray, n: int, seed: int) -> list[np.ndarray]:
    """The starts of a multi-start, in [0, 1] scaled variables: the start design, then ``n - 1``
    points of a Latin hypercube of the design space (``scipy.stats.qmc``, seeded: the same
    case gives the same starts)."""
    from scipy.stats import qmc

    pts = [np.asarray(u_start, float)]
    if n > 1:
        pts += list(qmc.LatinHypercube(d=len(u_start), seed=seed).random(n - 1))
    return pts


def optimise(problem: Problem, start: Point, max_iterations: int | None = None, log=None) -> DesignResult:
    """Minimise the objective over the variables (scaled to [0, 1]) under the constraints, by
    ``scipy.optimize.minimize`` (``design.method``), each design solved from the last
    converged one; see the module docstring for failed solves. With ``design.starts`` > 1,
    the optimiser runs again from Latin-hypercube points of the design space (each warm-started
    from the best design so far), sharing ``design.max_solves`` full solves among the starts
    (every start and every halving counted); the result is the best feasible design of all."""
    from scipy.optimize import Bounds, NonlinearConstraint, minimize

    spec = problem.spec
    obj = spec["objective"]
    lo, hi = problem.lower, problem.upper
    span = hi - lo
    f0 = abs(start.values[obj]) or 1.0
    cnames = problem.constraint_names()
    history: list[dict[str, Any]] = []
    cache: dict[tuple, dict[str, Any]] = {}
    state = {"last": start, "best": start, "worst_f": start.values[obj] / f0, "iteration": 0, "start": 0,
             "solves0": problem.n_solves, "budget": spec["max_solves"], "warm_from_last": True, "feasible": []}
    t_all = time.perf_counter()

    def record(p: Point | None, x, status, f=None, c=None, gnorm=None, why=""):
        row = {"evaluation": len(history), "start": state["start"], "iteration": state["iteration"], "status": status,
               **{v.name: float(xv) for v, xv in zip(problem.variables, x)}}
        if p is not None:
            row.update({k: float(p.values[k]) for k in ("cobb", "cobb_fixed_ends", "apical_rotation", "kyphosis", "lordosis", "score",
                                                        "sagittal", "total_force", "pressure_ks", "peak_pressure",
                                                        "patch_pressure_ks", "patch_pressure")})
        row["objective"] = float(f) if f is not None else float("nan")
        for i, n in enumerate(cnames):
            row[f"c_{n}"] = float(c[i]) if c is not None else float("nan")
        row["gradient_norm"] = float(gnorm) if gnorm is not None else float("nan")
        row["seconds"] = float(p.seconds) if p is not None else float("nan")
        row["why"] = why
        history.append(row)
        if log:
            log(row)

    def used() -> int:  # full solves of the optimiser so far
        return problem.n_solves - state["solves0"]

    def rejected(x) -> dict[str, Any]:
        # not used: above every objective seen, every constraint violated, so the line search
        # steps back; the gradients of the last good point keep SLSQP's model defined
        last = cache.get("_last_good")
        return {"f": state["worst_f"] + 1.0, "df": last["df"] if last else np.zeros(len(x)),
                "c": -np.ones(len(cnames)), "dc": last["dc"] if last else np.zeros((len(cnames), len(x))),
                "point": None}

    def evaluate(u):
        key = tuple(np.round(np.asarray(u, float), 14))
        if key in cache:
            return cache[key]
        if used() >= state["budget"]:
            raise _SolveBudget
        x = lo + np.clip(u, 0, 1) * span
        t0 = time.perf_counter()
        why = ""
        warm = state["last"] if state["warm_from_last"] else state["best"]
        try:
            m, eq = problem.solve(x, warm=warm)
            if not eq.converged and m.contact is not None and state["budget"] - used() >= 2:  # (one halving: 2 more)
                m, eq, why = solve_by_halves(problem, x, warm, eq, m, max_halvings=1)
            ok = eq.converged
            if not ok:
                why = f"{eq.engine.get('reason', '')}: {eq.engine.get('message', '')}" + (f"; {why}" if why else "")
        except ValueError as exc:  # the scenario refuses the design (e.g. pads that cannot balance)
            ok, why = False, str(exc)
        if ok:
            vals, grads = problem.gradients(x, m, eq)
            p = Point(x=x, model=m, eq=eq, values=vals, grads=grads, seconds=time.perf_counter() - t0)
            c, dc = problem.constraints(vals, grads)
            f = vals[obj] / f0
            df = grads[obj] / f0 * span
            out = {"f": f, "df": df, "c": c, "dc": dc * span[None, :], "point": p}
            state["last"] = p
            state["worst_f"] = max(state["worst_f"], f)
            feasible = bool(np.all(c >= -1e-6))
            best = state["best"]
            bc, _ = problem.constraints(best.values)
            improves = feasible and (not np.all(bc >= -1e-6) or vals[obj] < best.values[obj])
            if improves and spec["put_on_check"] and m.contact is not None and used() < state["budget"]:
                # a new best design must go on from rest, as exutorso run puts its case on
                worn, cold_why = problem.puts_on(x, vals["total_force"])
                if not worn:  # (state["last"] stays p: its re-fit is still a good warm start)
                    record(p, x, "rejected (no put-on from rest)", f, c, np.linalg.norm(df), cold_why)
                    cache[key] = out = rejected(x)
                    return out
            if improves:
                state["best"] = p
            if feasible:
                state["feasible"].append(p)
            record(p, x, "converged", f, c, np.linalg.norm(df), why)
        else:
            out = rejected(x)
            record(None, x, "rejected (solve failed)", None, None, None, why)
        cache[key] = out
        if out["point"] is not None:
            cache["_last_good"] = out
        return out

    u0 = (start.x - lo) / span
    maxit = max_iterations or spec["max_iterations"]
    # the start design is solved already: its evaluation is the first record
    c, dc = problem.constraints(start.values, start.grads)
    df = start.grads[obj] / f0 * span
    cache[tuple(np.round(u0, 14))] = cache["_last_good"] = {"f": start.values[obj] / f0, "df": df, "c": c,
                                                             "dc": dc * span[None, :], "point": start}
    record(start, start.x, "converged", start.values[obj] / f0, c, np.linalg.norm(df), "start")

    def callback(*args):
        state["iteration"] += 1

    def run_from(u_begin):
        if spec["method"] == "SLSQP":
            cons = [{"type": "ineq", "fun": lambda u, i=i: evaluate(u)["c"][i],
                     "jac": lambda u, i=i: evaluate(u)["dc"][i]} for i in range(len(cnames))]
            return minimize(lambda u: evaluate(u)["f"], u_begin, jac=lambda u: evaluate(u)["df"], method="SLSQP",
                            bounds=[(0.0, 1.0)] * len(u_begin), constraints=cons, callback=callback,
                            options={"maxiter": maxit, "ftol": spec["tolerance"]})
        nc = NonlinearConstraint(lambda u: evaluate(u)["c"], 0.0, np.inf, jac=lambda u: evaluate(u)["dc"])
        return minimize(lambda u: evaluate(u)["f"], u_begin, jac=lambda u: evaluate(u)["df"], method="trust-constr",
                        bounds=Bounds(0.0, 1.0), constraints=[nc], callback=callback,
                        options={"maxiter": maxit, "gtol": spec["tolerance"]})

    starts = start_points(problem, u0, spec["starts"], spec["seed"])
    records: list[dict[str, Any]] = []
    messages, success = [], False
    for k, u_begin in enumerate(starts):
        n_used = used()
        left = spec["max_solves"] - n_used
        if left <= 0:
            records.append({"start": k, "u": u_begin.tolist(), "message": "not run: no solves left", "solves": 0})
            continue
        state.update(start=k, budget=n_used + (left if k == len(starts) - 1 else max(1, left // (len(starts) - k))))
        # a new start is solved from the best design so far; within a start, from the last one
        state["warm_from_last"] = k == 0
        n_before, best_before = problem.n_solves, state["best"]
        try:
            if k > 0:
                first = evaluate(u_begin)
                if first["point"] is None:
                    raise RuntimeError("its first design did not solve")
                state["last"] = first["point"]
                state["warm_from_last"] = True
            res = run_from(u_begin)
            msg, ok = str(res.message), bool(res.success)
        except _SolveBudget:
            msg, ok = f"solve budget of this start used ({state['budget'] - n_used} of design.max_solves = " \
                      f"{spec['max_solves']})", False
        except RuntimeError as exc:
            msg, ok = f"start skipped: {exc}", False
        success |= ok
        messages.append(msg)
        rows = [h for h in history if h["start"] == k and h["status"] == "converged"]
        records.append({"start": k, "u": np.asarray(u_begin).tolist(), "message": msg, "success": ok,
                        "solves": problem.n_solves - n_before,
                        "best_objective": (min(h["objective"] for h in rows) * f0) if rows else None,
                        "improved_best": state["best"] is not best_before})
    message = messages[0] if len(messages) == 1 else "; ".join(f"start {r['start']}: {r['message']}" for r in records)
    return DesignResult(problem=problem, start=start, best=state["best"], history=history, message=message,
                        success=success, iterations=state["iteration"], seconds=time.perf_counter() - t_all,
                        starts=records, ranked_feasible=sorted(state["feasible"], key=lambda p: p.values[obj]))


# ------------------------------------------------------------------ outputs
HISTORY_COLUMNS_HEAD = ["evaluation", "iteration", "status"]


def history_csv(history: list[dict[str, Any]]) -> str:
    cols: list[str] = []
    for row in history:
        for k in row:
            if k not in cols:
                cols.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow(row)
    return buf.getvalue()


def optimised_case_text(problem: Problem, x, note: str, total_N: float | None = None) -> str:
    """The optimised case as TOML (``exutorso run`` re-runs it): the source case with the
    optimised load options and the resolved ``[design]`` table (so the run reports the design
    measures). A contact brace is put on at the design's total force ``total_N`` (at most
    the budget), its straps fitted to it from their optimised tensions (``adjust =
    "strap_tension"``): re-run from rest, its friction path differs from the optimiser's
    re-fits, and at the optimised tensions the force would miss the budget (measured on the
    Lenke 5 subject: 261.5 N)."""
    data = copy.deepcopy(problem.case.data)
    data["load"]["options"] = problem.options(x, total_N if problem.scenario == "contact_brace" else None)
    data["design"] = copy.deepcopy(problem.spec)
    data["design"]["variables"] = {v.name: [v.lower, v.upper] for v in problem.variables}
    data["name"] = (data.get("name") or "case") + "_optimised"
    data.pop("base_dir", None)
    data["base_dir"] = str(problem.case.base_dir)
    return "# " + note.replace("\n", "\n# ") + "\n" + dumps_toml(data)


def main_pad(problem: Problem, x) -> dict[str, Any]:
    """Where the main pad sits for design ``x``: level and angle (deg, posterior of lateral)."""
    info = problem.loads(x)[0].info
    for p in info["pads"]:
        if p["pad"] == "main":
            ang = p["angle_deg"]
            if problem.scenario == "contact_brace":  # skin-map angle -> posterior of lateral
                o = problem.options(x)
                ang = o["main_angle_deg"]
            return {"level": p["level"], "angle_deg_posterior_of_lateral": float(ang)}
    return {}
