"""What :class:`exutorso.solvers.newton.NewtonSolver` needs of a static problem ``r(x, t) = 0``:
a :class:`StaticProblem` (residual, tangent, merit, state update, and the contact brace's
hooks), which each engine backend subclasses with its own assembly, and the trial states
it refuses (:class:`Inadmissible`). After a converged load step a contact brace's friction
history advances (:func:`accept_contact_step`: the return mapping, or the former Tresca
rounds, :func:`coulomb_fixed_point`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np


class Inadmissible(Exception):
    """A trial state the problem refuses (inverted tissue elements, a joint rotation a plugin
    cannot take): the line search shortens the step. ``inverted``: it was element inversion."""

    def __init__(self, why: str, inverted: bool = False):
        super().__init__(why)
        self.inverted = inverted



class StaticProblem:
    """What :class:`NewtonSolver` needs of a static problem ``r(x, t) = 0`` (``t`` the load
    factor). ``x`` is the problem's state (a vector, or a state object with its own update),
    vectors are on the free unknowns. An engine subclasses it; the defaults are those of a
    problem without a contact brace.

    Attributes: ``contact`` (the :class:`exutorso.mechanics.contact.BraceContact` or None),
    ``symmetric`` (the tangent; False for Coulomb friction), ``model`` (for the diagnosis),
    ``free`` (the free coordinates' indices, for the diagnosis)."""

    contact = None
    symmetric = True
    model = None
    free = None

    def residual(self, x, t: float) -> np.ndarray:
        """``r = -dPi/dx`` on the free unknowns; raises :class:`Inadmissible` for a state it refuses."""
        raise NotImplementedError

    def tangent(self, x, t: float):
        """``K = -dr/dx`` (sparse)."""
        raise NotImplementedError

    def frozen_tangent(self, K, x, t: float):
        """The symmetric matrix to factorise as the preconditioner and whose inertia the
        stability checks count (with Coulomb friction: the Tresca problem frozen at ``x``)."""
        return K

    def merit(self, x, t: float, scale: bool = False):
        """The potential whose gradient is ``-r`` (``scale``: ``(value, sum of the magnitudes of
        its terms)``); a problem without one returns None and is solved with ``line_search =
        "none"`` (``"energy"`` uses it)."""
        return None

    def pair_points(self, x):
        """``(P, 3)`` brace-frame points of the contact pairs at ``x`` (a contact brace)."""
        raise NotImplementedError

    def before_line_search(self, x, t: float) -> None:
        """Called at each iterate before its line search: with Coulomb friction, the merit
        (thresholds and tangent planes) frozen there."""
        if self.contact is not None and self.contact.coulomb:
            self.contact.freeze(self.pair_points(x), t)

    def advance(self, x, dx: np.ndarray, alpha: float):
        """The state ``x + alpha dx``."""
        raise NotImplementedError

    def predict(self, prev, x, t_done: float, t: float):
        """A start for the load step to ``t`` from the equilibria ``prev = (x_prev, t_prev)``
        and ``(x, t_done)``, or None (start at ``x``)."""
        return None

    def direct_solve(self, K, rhs: np.ndarray) -> np.ndarray | None:
        """The problem's own direct solve of ``K dx = rhs`` for ``reuse = False`` (None: the
        driver's)."""
        return None

    def accept_load_step(self, x, t: float, solve_step: Callable, record: dict):
        """After a converged load step: advance the contact's friction history
        (:func:`accept_contact_step`). Returns ``(ok, x, why, iterations)`` (the Tresca rounds
        may re-solve the step)."""
        if self.contact is None:
            return True, x, "", 0
        return accept_contact_step(self, self.pair_points, x, t, solve_step, record)

    def iteration_record(self, x, t: float) -> dict:
        """What an iteration's history record shows of the problem (the contact's progress)."""
        return {} if self.contact is None else self.contact.progress(self.pair_points(x), t)

    # force target (a contact brace): the strap tension one more unknown
    def force_error(self, x, t: float, target: float) -> float:
        """The total normal force of the contact pairs minus ``target`` [N]."""
        return self.contact.normal_total(self.pair_points(x), t) - target

    def force_rows(self, x, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(c, b)``: the total normal force's gradient and ``-dr/dT`` on the free unknowns."""
        raise NotImplementedError

    # the friction history, saved with each equilibrium of the path
    def history(self):
        return self.contact.copy_history() if self.contact is not None else None

    def set_history(self, h) -> None:
        if self.contact is not None and h is not None:
            self.contact.set_history(h)

    # diagnosis of a failed solve
    def tissue_nodes(self, x):
        return None

    def rest(self):
        """The state at rest (the tangent there is the diagnosis's reference)."""
        raise NotImplementedError

    def check_interrupted(self) -> None:
        """Raise if a signal arrived whose exception a user function swallowed."""


def coulomb_fixed_point(p: StaticProblem, pair_points: Callable, x, t: float, solve_step: Callable, record: dict,
                        max_rounds: int = 40, rel_tol: float = 1e-3):
    """The former friction law (``friction_law = "tresca_rounds"``): Coulomb friction in one
    load step as successive Tresca problems. From the step's solution ``x`` at ``t``, set the
    thresholds to ``mu N`` and solve the step again (``solve_step(x, t)``, the anchors kept)
    until the thresholds change by less than ``rel_tol`` of the largest one (the thresholds
    ``x`` was solved with are kept, so forces and state agree exactly); then the return
    mapping. Appends to ``record``; returns ``(ok, x, why, iterations)``."""
    C = p.contact
    its = 0
    for k in range(max_rounds):
        solved_with = C.copy_history()
        ch = C.update_thresholds(pair_points(x), t)
        record["threshold_change_N"].append(ch["threshold_change_N"])
        if ch["threshold_change_N"] <= rel_tol * max(ch["max_threshold_N"], 1e-12) + 1e-9:
            C.set_history(solved_with)  # keep the thresholds x was solved with (consistent forces)
            break
        good, x_new, it, e, why = solve_step(x, t)
        its += it
        record["rounds"] += 1
        if not good:
            return False, x, f"friction round {k + 1} at load factor {t:.4g}: {why}", its
        x = x_new
    else:
        return False, x, (f"friction did not settle in {max_rounds} rounds at load factor {t:.4g} (threshold "
                          f"change {record['threshold_change_N'][-1]:.3g} N)"), its
    # the friction history this step's state was solved with (before the return mapping moves the
    # anchors of slipping pairs onto their slip cones): the Tresca problem of the equilibrium
    record["solved_history"] = C.copy_history()
    record["anchor_change_m"].append(C.return_map(pair_points(x), t))
    return True, x, "", its


def accept_contact_step(p: StaticProblem, pair_points: Callable, x, t: float, solve_step: Callable, record: dict):
    """:meth:`StaticProblem.accept_load_step` of a contact brace: with Coulomb friction inside
    Newton the anchors of slipping pairs move onto their slip cones (the force unchanged);
    with the former Tresca rounds, :func:`coulomb_fixed_point`."""
    C = p.contact
    if C.coulomb:
        record["solved_history"] = C.copy_history()
        record["anchor_change_m"].append(C.return_map(pair_points(x), t))
        return True, x, "", 0
    return coulomb_fixed_point(p, pair_points, x, t, solve_step, record)
