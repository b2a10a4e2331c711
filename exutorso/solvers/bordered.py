"""The force target of a contact brace as an equation of the Newton system.

"Tighten the straps until the skin carries ``N*``" makes the strap tension ``T`` one more
unknown and ``h(q) = sum_i N_i(q) - N* = 0`` one more equation (docs/theory.md, "The force
target"). With ``r(q, T)`` the residual (``-dPi/dq``), ``K = -dr/dq``,
``b = -dr/dT`` (the strap forces are linear in ``T``) and ``c = dh/dq``, the Newton step
solves the bordered system

    [ K   b ] [dq]   [ r ]
    [ c^T 0 ] [dT] = [-h ]

by block elimination with two solves of the same tangent, ``K x1 = r`` and ``K x2 = b``:
``dT = (c . x1 + h) / (c . x2)``, ``dq = x1 - x2 dT``. The engines take ``dT`` whole and
search ``dq`` on the potential at the new tension, for which ``dq`` is a descent direction
(``K dq = r - b dT``).

A target far from the force of the put-on (more than :data:`MAX_RATIO` times it, or less
than its inverse) is approached through intermediate targets (:func:`targets`), each
solved from the last, so that every phase starts near its solution; a phase that fails is
retried from the last equilibrium with a target half the way (:func:`halfway`), at most
:data:`MAX_RETRIES` times in a solve.
"""

from __future__ import annotations

import math

#: The largest ratio between successive force targets of the phase (and between the first
#: one and the put-on's force).
MAX_RATIO = 1.5
#: How often a failed force-target phase is retried half the way, in one solve.
MAX_RETRIES = 4
#: Targets closer than this ratio are not split further.
MIN_SPLIT = 1.02


def targets(N_start: float, target: float, max_ratio: float = MAX_RATIO) -> list[float]:
    """The force targets [N] from the put-on's total normal force ``N_start`` to ``target``:
    geometric, each within ``max_ratio`` of the one before, the last exactly ``target``."""
    if not (target > 0 and max_ratio > 1):
        raise ValueError(f"bordered.targets: target = {target!r} must be > 0, max_ratio = {max_ratio!r} > 1")
    if not N_start > 0:
        return [target]
    n = max(1, math.ceil(abs(math.log(target / N_start)) / math.log(max_ratio) - 1e-12))
    return [N_start * (target / N_start) ** (k / n) for k in range(1, n)] + [target]


def splittable(reached: float, goal: float) -> bool:
    """Whether the way from the force ``reached`` to ``goal`` can still be halved."""
    return reached > 0 and goal > 0 and abs(math.log(goal / reached)) > math.log(MIN_SPLIT)


def halfway(reached: float, goal: float) -> float:
    """The geometric middle of the forces ``reached`` and ``goal``."""
    return math.sqrt(reached * goal)


def safe_tension_step(T: float, dT: float) -> float:
    """The tension's Newton step, kept from taking the tension to or below zero (at most half
    of it downwards)."""
    return max(dT, -0.5 * T)
