r"""Frictional contact of the skin with a rigid two-part brace, its hinge and its straps:
the physics, in terms of points, shared by every engine backend (no engine imported).

Bodies and coordinates
----------------------
The brace is two rigid halves (:class:`exutorso.mechanics.brace.BraceShape`), each with a rest
reference point ``c0`` and a pose ``(p, A)``; a material point at rest position ``X``
is at ``x = p + A (X - c0)``; a spatial point ``x`` has brace-frame (rest) coordinates
``y = A^T (x - p) + c0``. An engine supplies ``y`` of every contact pair and the
current load factor ``s`` and maps the derivatives below to its own coordinates.

Normal contact (penalty, regularised)
-------------------------------------
Pair ``i`` (skin node, half) with lumped skin area ``a_i``, level set
``psi = rho - R(Y, phi)`` of the half's inner surface (penetration where ``psi > 0``):

    W_n = a_i k_n Pi(psi),   Pi'(d) = d^2 / (2 eps)  (0 < d < eps),  d - eps / 2  (d >= eps)

so the contact pressure ``k_n Pi'(psi)`` grows smoothly from zero (C^1 force, continuous
tangent). ``k_n`` [Pa/m] is the compliance of the foam liner (default ``2e7``: a 5 mm
liner of about 100 kPa compressive modulus), ``eps`` the regularisation depth.

Friction (Coulomb, inside the Newton iteration; ``law = "coulomb"``, the default)
--------------------------------------------------------------------------------
Within a load step the tangential slip of pair ``i`` is measured from its anchor ``y_a``
(where the step started, after the previous step's return mapping) in the tangent plane
of the *current* contact normal ``n = grad psi / |grad psi|``: ``s_t = P(n) (y - y_a)``,
``P = I - n n^T``. The slip bound is the current Coulomb threshold ``L_i = mu N_i(y)``
(``N_i = a_i k_n Pi'(psi) |grad psi|``, the pair's normal force), and the friction force
on the skin node is

    f_t = -L_i F(u) s_t / |s_t|,   u = |s_t| a_i k_t / L_i,

with ``F(u) = u`` (stick: ``f_t = -a_i k_t s_t``, the liner's tangential compliance) up
to ``u = 1 - b``, ``F = 1`` (slip: ``|f_t| = mu N_i`` exactly) from ``u = 1 + b`` and a
cubic Hermite blend in between (``b`` = :data:`BLEND`). ``|f_t| <= mu N_i`` holds at every
iterate, not only at a fixed point, and the force is differentiated in full: the
tangent holds the derivative of the threshold in the normal force and of the tangent
plane in the normal (the consistent tangent of the regularised Coulomb law; it is not
symmetric: Coulomb friction has no potential). An engine computes it by the complex
step of :meth:`BraceContact.pair_gradient` (docs/theory.md, "Contact and friction").

The stick limit is floored: a pair sticks elastically up to the slip
``s0 = sqrt((L_i / (a_i k_t))^2 + s_floor^2)`` (``s_floor``, option ``stick_floor_m``,
default 0.1 mm): without the floor the stick-slip blend of a lightly pressed pair is only
micrometres wide (``mu N / (a k_t)`` = 1.5 um at 0.03 N) and Newton converges only
linearly near the solution; the floor is a pre-sliding displacement of the liner at low
contact pressure (it acts below about ``k_t s_floor / mu`` = 4 kPa), measured on the shipped
case to move the loaded Cobb angle by 6e-4 deg and the largest vertebra displacement by
0.03 %.

Coulomb friction has no potential, so the Newton line search uses a merit function:
:meth:`BraceContact.freeze` fixes the thresholds and tangent planes at the current
iterate (``threshold``, ``normal_a``), and :meth:`BraceContact.pair_energy` is then the
Tresca potential with those: its gradient at the iterate is exactly the Coulomb force,
so Armijo's rule on the total potential with this term tests the Newton step as for the
other loads. After each converged load step :meth:`BraceContact.return_map` moves the
anchor of every slipping pair onto its slip cone (its force unchanged).

Friction as a fixed point of Tresca problems (``law = "tresca_rounds"``, the former default)
-------------------------------------------------------------------------------------------
The threshold is a constant ``L_i`` within a solve; a load step is solved for a
sequence of thresholds: after a solve :meth:`BraceContact.update_thresholds` sets
``L_i = mu N_i`` (and the tangent planes to the current normals) and the step is solved
again until the thresholds change by less than a relative tolerance (Panagiotopoulos'
treatment of Coulomb friction as a fixed point of Tresca problems). For fixed thresholds
the problem is a minimisation with a symmetric tangent. It is kept for comparison; the
rounds stop on the largest threshold change, so small pairs can end above ``mu N``.

Hinge, straps, positioning
--------------------------
* hinge: points on the anterior midline of both halves joined by springs ``k_h |d|^2 / 2``;
* straps: across the posterior opening, each with the constant tension ``s T``
  (potential ``s T |d|``): tightening the straps closes the brace onto the trunk;
* positioning: each half held at three points by springs ``(1 - s) k_p |x - X|^2 / 2``
  that vanish at the end of the put-on (they only keep the first load steps regular,
  when the brace does not touch the skin yet). The pads are pushed in with ``s`` too.

At the end (``s = 1``) the brace is a free body: skin forces, hinge and strap forces
balance on it, and the net skin force on it is zero to the solver tolerance.

Force target (a bordered Newton system)
---------------------------------------
"Tighten the straps until the skin carries ``N*``" adds the strap tension ``T`` as an
unknown and ``h = sum_i N_i - N* = 0`` as its equation. :meth:`BraceContact.normal_total`
gives ``sum_i N_i`` of pair points; an engine differentiates it by the complex step and
the strap forces are linear in ``T`` (see :mod:`exutorso.solvers.bordered`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .brace import BraceShape


def penalty(d, k: float, eps: float):
    """``(Pi, Pi')`` of the regularised penalty at penetration ``d`` (complex-step safe)."""
    dr = np.real(d)
    lo = (dr > 0) & (dr < eps)
    hi = dr >= eps
    zero = 0.0 * d
    P = np.where(lo, d ** 3 / (6 * eps), np.where(hi, d * d / 2 - eps * d / 2 + eps * eps / 6, zero))
    dP = np.where(lo, d * d / (2 * eps), np.where(hi, d - eps / 2, zero))
    return k * P, k * dP


#: Half-width of the stick-slip blend of the friction law (in units of the stick limit).
BLEND = 0.3

#: Friction laws of :class:`BraceContact`: Coulomb inside the Newton iteration (the
#: default), or the former fixed point of Tresca problems around whole solves.
FRICTION_LAWS = ("coulomb", "active_set", "tresca_rounds")

#: The laws solved inside the Newton iteration (the threshold follows the current normal force).
NEWTON_LAWS = ("coulomb", "active_set")


def friction_profile(u, blend: float = BLEND):
    """``(F(u), W(u))``: friction force and energy per (threshold x stick limit) at the
    normalised tangential slip ``u >= 0`` (complex-step safe); see :meth:`BraceContact._friction`.
    ``blend = 0``: the unregularised law ``F = min(u, 1)`` (``law = "active_set"``)."""
    ur = np.real(u)
    if blend == 0.0:
        stick = ur <= 1.0
        return np.where(stick, u, 1.0 + 0 * u), np.where(stick, u * u / 2, u - 0.5)
    a, b = 1.0 - blend, 1.0 + blend
    h = b - a
    x = (u - a) / h
    # Hermite cubic from (F = a, F' = 1) at x = 0 to (F = 1, F' = 0) at x = 1 (derivatives in u)
    h00, h10, h01 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2
    Fb = h00 * a + h10 * h * 1.0 + h01 * 1.0
    # its integral from a to u
    i00 = h * (x**4 / 2 - x**3 + x)
    i10 = h * h * (x**4 / 4 - 2 * x**3 / 3 + x**2 / 2)
    i01 = h * (-x**4 / 2 + x**3)
    Wb = a * a / 2 + i00 * a + i10 + i01
    Wend = a * a / 2 + h * (0.5 * a) + h * h / 12 + h * 0.5  # Wb at x = 1
    F = np.where(ur <= a, u, np.where(ur >= b, 1.0 + 0 * u, Fb))
    W = np.where(ur <= a, u * u / 2, np.where(ur >= b, Wend + (u - b), Wb))
    return F, W


@dataclass
class PointLink:
    """Point-to-point links of the brace: ``body_a``/``body_b`` (0 or 1, ``-1`` = ground), rest
    points ``X_a``, ``X_b`` (m, 3) [m], ``kind`` ``"spring"`` (``value`` = k [N/m], scaled by
    ``scale(s)``) or ``"tension"`` (``value`` = T [N]). Each strap carries its ``share`` of the
    brace's strap tension ``T`` (``value = share T``; all 1: every strap at ``T``), so that the
    force target adjusts one unknown and keeps the straps' ratios (docs/theory.md, "Brace
    design")."""

    body_a: np.ndarray
    body_b: np.ndarray
    X_a: np.ndarray
    X_b: np.ndarray
    kind: np.ndarray  # 0 hinge spring, 1 strap tension, 2 positioning spring (fades)
    value: np.ndarray
    #: re-tensioning from this strap tension (the brace already on; a number: the common
    #: tension, times each strap's share; an ``(m,)`` array: each link's tension), or None (the put-on)
    T_from: float | np.ndarray | None = None
    #: ``(m,)`` each strap's share of the strap tension (ignored for the other links); None: all 1
    share: np.ndarray | None = None

    def __post_init__(self):
        if self.share is None:
            self.share = np.ones(len(self.kind))

    def tensions(self, T: float) -> np.ndarray:
        """``value`` with every strap at its share of the strap tension ``T`` [N]."""
        return np.where(self.kind == 1, self.share * float(T), self.value)

    def energy_and_force(self, d, s: float):
        """Energy ``(m,)`` and ``dW/dd`` ``(m, 3)`` of links with separation ``d = x_a - x_b``
        (complex-step safe)."""
        n2 = np.sum(d * d, axis=1)
        n = np.sqrt(n2 + 1e-300)
        hinge = self.kind == 0
        strap = self.kind == 1
        on = self.T_from is not None  # re-tensioning: no positioning, tension from T_from to value
        k = np.where(hinge, self.value, np.where(strap, 0.0, 0.0 if on else (1.0 - s) * self.value))
        if on:
            Tf = self.share * self.T_from if np.ndim(self.T_from) == 0 else np.asarray(self.T_from, float)
            T = np.where(strap, Tf + s * (self.value - Tf), 0.0)
        else:
            T = np.where(strap, s * self.value, 0.0)
        W = 0.5 * k * n2 + T * n
        f = k[:, None] * d + (T / n)[:, None] * d
        return W, f


@dataclass
class BraceContact:
    """Contact pairs, penalty and friction parameters, links and friction history.

    shape       : the brace
    c0          : (2, 3) rest reference point of each half [m]
    pair_node   : (P,) tissue-mesh node of each pair
    pair_half   : (P,) half (0 left, 1 right)
    pair_area   : (P,) lumped skin area [m^2]
    k_n, eps, k_t, mu : normal penalty [Pa/m], regularisation depth [m], stick penalty [Pa/m],
                  friction coefficient [-]
    links       : :class:`PointLink` (hinge, straps, positioning)
    strap_tension : the strap tension at the end of the put-on [N] (each strap at its
                  ``links.share`` of it)
    law         : friction law, one of :data:`FRICTION_LAWS` (module docstring)
    anchor, normal_a, threshold : friction history (P, 3), (P, 3), (P,) [m, -, N]; with
                  ``law = "coulomb"`` only the anchors carry history, and ``normal_a``,
                  ``threshold`` are the line search's frozen merit (:meth:`freeze`)
    """

    shape: BraceShape
    c0: np.ndarray
    pair_node: np.ndarray
    pair_half: np.ndarray
    pair_area: np.ndarray
    k_n: float
    eps: float
    k_t: float
    mu: float
    links: PointLink
    strap_tension: float
    law: str = "coulomb"
    #: the stick limit's floor [m]: a pair sticks elastically up to the slip
    #: ``s0 = sqrt((L / (a k_t))^2 + s_floor^2)`` (module docstring)
    s_floor: float = 0.0
    #: the force target of the put-on [N] (the strap tension then one more unknown of the
    #: Newton system), or None (the tension as given)
    target_N: float | None = None
    anchor: np.ndarray = field(default=None)
    normal_a: np.ndarray = field(default=None)
    threshold: np.ndarray = field(default=None)
    info: dict[str, Any] = field(default_factory=dict)
    _frozen: bool = field(default=False, repr=False, compare=False)

    def __post_init__(self):
        if not (self.s_floor >= 0.0):
            raise ValueError(f"contact: s_floor = {self.s_floor!r} must be >= 0 [m]")
        if self.law not in FRICTION_LAWS:
            raise ValueError(f"contact: friction law {self.law!r}; valid: {', '.join(FRICTION_LAWS)}")
        if self.anchor is None:
            self.reset(None)
        self.initial_tension = float(self.strap_tension)

    @property
    def n_pairs(self) -> int:
        return len(self.pair_node)

    def reset(self, y0: np.ndarray | None) -> None:
        """Clear the friction history (anchors at ``y0``, default the rest positions)."""
        P = self.n_pairs
        self.anchor = np.zeros((P, 3)) if y0 is None else np.array(y0, float)
        self.normal_a = np.tile([0.0, 0.0, 1.0], (P, 1))
        self.threshold = np.zeros(P)

    @property
    def continuing(self) -> bool:
        """True while the straps are re-tensioned on a brace that is already on."""
        return self.links.T_from is not None

    def set_strap_tension(self, T: float) -> None:
        """The strap tension at the end of the put-on [N]: each strap at its share of ``T``."""
        self.strap_tension = float(T)
        self.links.value = self.links.tensions(T)

    @property
    def strap_tensions(self) -> np.ndarray:
        """Each strap's tension [N]."""
        return self.links.value[self.links.kind == 1].copy()

    def copy_history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.anchor.copy(), self.normal_a.copy(), self.threshold.copy()

    def set_history(self, h) -> None:
        self.anchor, self.normal_a, self.threshold = (np.array(a) for a in h)

    # ------------------------------------------------------------- pairs
    def level_set(self, y, s: float, idx=None):
        """``psi (P,)``, ``grad psi (P, 3)`` of every pair (or the pairs ``idx``) at brace-frame
        points ``y (P, 3)``."""
        psi = np.empty(len(y), dtype=np.result_type(y, float))
        g = np.empty(y.shape, dtype=psi.dtype)
        half = self.pair_half if idx is None else self.pair_half[idx]
        sp = 1.0 if self.links.T_from is not None else s  # pads: pushed in during the put-on
        for h, surf in enumerate(self.shape.halves):
            m = half == h
            psi[m], g[m] = surf.level_set(y[m], sp)
        return psi, g

    def pair_energy(self, y, s: float) -> np.ndarray:
        """``(P,)`` contact energy of each pair [J]: the Tresca potential with the thresholds
        and tangent planes held (with ``law = "coulomb"`` the line search's merit, see
        :meth:`freeze`)."""
        psi, _ = self.level_set(y, s)
        Pn, _ = penalty(psi, self.k_n, self.eps)
        st = self._slip(y)
        return self.pair_area * Pn + self._friction(st)[0]

    @property
    def coulomb(self) -> bool:
        """True when friction is Coulomb's law inside the Newton iteration (``law`` "coulomb"
        or "active_set"), outside :meth:`frozen_merit`."""
        return self.law in NEWTON_LAWS and not self._frozen

    @property
    def blend(self) -> float:
        """Half-width ``b`` of the stick-slip blend: :data:`BLEND`, or 0 with ``law =
        "active_set"`` (the semismooth Newton on the unregularised law)."""
        return 0.0 if self.law == "active_set" else BLEND

    @contextlib.contextmanager
    def frozen_merit(self, y, s: float = 1.0):
        """Within: the Tresca problem frozen at pair points ``y`` (:meth:`freeze`; a law inside
        Newton only), whose energy is the line search's merit and whose symmetric Hessian the
        stability checks and the preconditioner use."""
        if not self.coulomb:
            yield
            return
        self.freeze(y, s)
        self._frozen = True
        try:
            yield
        finally:
            self._frozen = False

    def pair_gradient(self, y, s: float, idx=None) -> np.ndarray:
        """``(P, 3)`` ``dW/dy`` of each pair [N], the negative force on the skin node (complex-step
        safe). ``law = "coulomb"``: the current threshold ``mu N(y)`` and tangent plane, not a
        potential's gradient. ``"tresca_rounds"``: a pair that opens within a load step keeps
        its (lagged) threshold until the next history update, which sets it to ``mu N = 0``."""
        sel = slice(None) if idx is None else idx
        if self.coulomb:
            t = self._coulomb_terms(y, s, idx)
            return t["an"][:, None] * t["g"] + t["coef"][:, None] * t["st"]
        psi, g = self.level_set(y, s, idx)
        _, dPn = penalty(psi, self.k_n, self.eps)
        st = self._slip(y, sel)
        _, coef = self._friction(st, sel)
        return (self.pair_area[sel] * dPn)[:, None] * g + coef[:, None] * st

    def _coulomb_terms(self, y, s: float, idx=None) -> dict[str, np.ndarray]:
        """The Coulomb law's parts at pair points ``y`` (complex-step safe): level set ``psi``,
        its gradient ``g``, ``an = a k_n Pi'(psi)`` (``dW_n/dy = an g``), normal force ``N``,
        unit normal ``n``, slip ``st`` in the current tangent plane, ``coef`` (``dW_t/dy =
        coef st``) and the normalised slip ``u``."""
        sel = slice(None) if idx is None else idx
        psi, g = self.level_set(y, s, idx)
        _, dPn = penalty(psi, self.k_n, self.eps)
        a = self.pair_area[sel]
        gn = np.sqrt(np.sum(g * g, axis=1))
        N = a * dPn * gn
        n = g / gn[:, None]
        d = y - self.anchor[sel]
        st = d - np.sum(d * n, axis=1)[:, None] * n
        L = self.mu * N
        on = np.real(L) > 0
        Ls = np.where(on, L, 1.0)
        ns = np.sqrt(np.sum(st * st, axis=1) + 1e-300)
        u = ns / self.stick_limit(Ls, a * self.k_t)
        F, _ = friction_profile(u, self.blend)
        coef = np.where(on, Ls * F / ns, 0.0)
        return {"psi": psi, "g": g, "an": a * dPn, "N": N, "n": n, "st": st, "coef": coef,
                "u": np.where(on, u, 0.0), "pressure": dPn * gn}

    def stick_limit(self, L, akt):
        """The slip ``s0`` [m] at which the stick force ``(L / s0) |s_t|`` reaches the threshold
        ``L`` (``akt = a k_t``): ``L / akt``, floored smoothly at ``s_floor`` (complex-step safe)."""
        return np.sqrt((L / akt) ** 2 + self.s_floor**2)

    def pair_normal_forces(self, y, s: float = 1.0, idx=None):
        """``(P,)`` normal force ``N_i = a_i k_n Pi'(psi) |grad psi|`` of each pair (or the pairs
        ``idx``) at pair points ``y`` [N] (complex-step safe)."""
        sel = slice(None) if idx is None else idx
        psi, g = self.level_set(y, s, idx)
        _, dPn = penalty(psi, self.k_n, self.eps)
        return self.pair_area[sel] * dPn * np.sqrt(np.sum(g * g, axis=1))

    def normal_total(self, y, s: float = 1.0):
        """Sum of the pairs' normal forces ``sum_i N_i`` at pair points ``y`` [N] (complex-step safe)."""
        return np.sum(self.pair_normal_forces(y, s))

    def normal_force_gradients(self, y, s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """``N (P,)`` and ``dN_i/dy_i (P, 3)`` (complex step; zero for open pairs)."""
        N = self.pair_normal_forces(y, s)
        dN = np.zeros(y.shape)
        on = np.flatnonzero(N > 0)
        yc = np.asarray(y[on], complex)
        for a in range(3):
            yi = yc.copy()
            yi[:, a] += 1j * 1e-30
            dN[on, a] = self.pair_normal_forces(yi, s, on).imag / 1e-30
        return N, dN

    def freeze(self, y, s: float = 1.0) -> None:
        """``law = "coulomb"``: fix the thresholds ``mu N`` and tangent planes at the pair points
        ``y`` for the line search's merit (:meth:`pair_energy`; module docstring)."""
        self._freeze(self._coulomb_terms(y, s))

    def _freeze(self, t: dict[str, np.ndarray]) -> None:
        """:meth:`freeze` from the Coulomb terms of the pair points."""
        self.normal_a = np.where((t["psi"] > 0)[:, None], t["n"], self.normal_a)
        self.threshold = self.mu * t["N"]

    def _slip(self, y, sel=slice(None)):
        d = y - self.anchor[sel]
        n = self.normal_a[sel]
        return d - np.sum(d * n, axis=1)[:, None] * n

    def _friction(self, st, sel=slice(None)):
        """Energy ``(P,)`` and ``coef`` with ``dW_t/dy = coef * s_t``: the friction force is
        ``L F(u) s_t / |s_t|`` with ``u = |s_t| / s0``, ``F(u) = u`` (stick) up to ``1 - b``,
        ``F = 1`` (slip, exactly the threshold) from ``1 + b``, and the cubic Hermite blend
        in between (``b`` = :attr:`blend`, none with ``law = 'active_set'``), so the potential
        is C^2 (Newton keeps its convergence across the switch)."""
        akt = self.pair_area[sel] * self.k_t
        L = self.threshold[sel]
        s0 = np.where(L > 0, self.stick_limit(L, akt), 1.0)
        n = np.sqrt(np.sum(st * st, axis=1) + 1e-300)
        u = n / s0
        F, Wu = friction_profile(u, self.blend)
        W = L * s0 * Wu
        coef = L * F / n
        return W, coef

    def forces(self, y, s: float = 1.0) -> dict[str, np.ndarray]:
        """Per pair: normal force magnitude ``N (P,)`` [N], the force on the skin node in the
        brace frame ``f (P, 3)`` [N] (``-dW/dy``), its normal and tangential parts, pressure
        [Pa], the contact normal and stick/slip state (``slip``: ``|f_t| = mu N``)."""
        if self.coulomb:
            t = self._coulomb_terms(y, s)
            fn = -t["an"][:, None] * t["g"]
            ft = -t["coef"][:, None] * t["st"]
            active = t["psi"] > 0
            slip = active & (t["u"] >= (1 + self.blend) * (1 - 1e-9))  # (on the cone after the return mapping)
            return {"N": t["N"], "f": fn + ft, "fn": fn, "ft": ft, "pressure": t["pressure"], "psi": t["psi"],
                    "active": active, "slip": slip, "normal": t["n"],
                    "blend": active & (t["u"] > 1 - self.blend) & ~slip}
        psi, g = self.level_set(y, s)
        _, dPn = penalty(psi, self.k_n, self.eps)
        gn = np.linalg.norm(g, axis=1)
        N = self.pair_area * dPn * gn
        st = self._slip(y)
        _, coef = self._friction(st)
        ft = -coef[:, None] * st
        fn = -(self.pair_area * dPn)[:, None] * g
        akt = self.pair_area * self.k_t
        ns = np.linalg.norm(st, axis=1)
        s0 = self.stick_limit(self.threshold, akt)
        slip = (ns >= (1 + self.blend) * s0 * (1 - 1e-6)) & (self.threshold > 0)
        blend = (ns > (1 - self.blend) * s0) & ~slip & (self.threshold > 0)
        return {"N": N, "f": fn + ft, "fn": fn, "ft": ft, "pressure": dPn * gn, "psi": psi,
                "active": psi > 0, "slip": slip & (psi > 0), "normal": g / gn[:, None], "blend": blend & (psi > 0)}

    def update_thresholds(self, y, s: float = 1.0) -> dict[str, float]:
        """One Coulomb fixed-point update within a load step: thresholds ``L = mu N`` from the
        normal forces at ``y`` and tangent planes at the current normals (anchors kept);
        returns the largest threshold change [N] and the largest threshold."""
        fr = self.forces(y, s)
        L = self.mu * fr["N"]
        active = fr["active"]
        dL = float(np.max(np.abs(L - self.threshold))) if len(L) else 0.0
        self.normal_a = np.where(active[:, None], fr["normal"], self.normal_a)
        self.threshold = L
        return {"threshold_change_N": dL, "max_threshold_N": float(L.max(initial=0.0))}

    def return_map(self, y, s: float = 1.0) -> float:
        """At the end of a load step: the anchor of a slipping pair moves onto its slip cone
        (its force unchanged), an open pair's anchor follows its node; returns the largest
        anchor move [m]."""
        if self.coulomb:
            t = self._coulomb_terms(y, s)
            active = t["psi"] > 0
            st, ns = t["st"], np.linalg.norm(t["st"], axis=1)
            s0 = (1 + self.blend) * self.stick_limit(self.mu * t["N"], self.pair_area * self.k_t)
        else:
            active = self.level_set(y, s)[0] > 0
            n = self.normal_a
            d = y - self.anchor
            st = d - np.sum(d * n, axis=1)[:, None] * n
            ns = np.linalg.norm(st, axis=1)
            s0 = (1 + self.blend) * self.stick_limit(self.threshold, self.pair_area * self.k_t)  # the force at the threshold
        new_anchor = self.anchor.copy()
        slip = active & (ns > s0)
        new_anchor[slip] = y[slip] - (s0[slip] / ns[slip])[:, None] * st[slip]
        new_anchor[~active] = y[~active]
        da = float(np.max(np.linalg.norm(new_anchor - self.anchor, axis=1)[active])) if active.any() else 0.0
        self.anchor = new_anchor
        if self.coulomb:  # the merit frozen at y (the anchors moved, the normal forces and planes did not)
            self._freeze(t)
        return da

    def update_history(self, y, s: float = 1.0) -> dict[str, float]:
        """:meth:`update_thresholds` then :meth:`return_map` (both changes returned)."""
        ch = self.update_thresholds(y, s)
        ch["anchor_change_m"] = self.return_map(y, s)
        return ch

    def progress(self, y, s: float = 1.0) -> dict[str, float]:
        """What a Newton iteration's record shows of the contact at pair points ``y``: pairs in
        contact, the slipping share of them and the total normal force [N]."""
        fr = self.forces(y, s)
        act = fr["active"]
        return {"active_pairs": int(act.sum()), "slip_fraction": float(fr["slip"][act].mean()) if act.any() else 0.0,
                "total_normal_N": float(fr["N"].sum())}

    # ------------------------------------------------------------- summary
    def summary(self, y, s: float) -> dict[str, Any]:
        """Totals of a contact state (for ``result.json``'s ``load.contact``)."""
        fr = self.forces(y, s)
        act = fr["active"]
        area = float(self.pair_area[act].sum())
        N = fr["N"]
        tang = np.linalg.norm(fr["ft"], axis=1)
        p = fr["pressure"][act]
        return {
            "total_normal_N": float(N.sum()),
            "total_tangential_N": float(tang[act].sum()),
            "contact_area_m2": area,
            "peak_pressure_kPa": float(p.max(initial=0.0) * 1e-3),
            "mean_pressure_kPa": float(N[act].sum() / area * 1e-3) if area > 0 else 0.0,
            "n_active_nodes": int(len(np.unique(self.pair_node[act]))),
            "n_pairs_in_contact": int(act.sum()),
            "slip_fraction": float(fr["slip"][act].mean()) if act.any() else 0.0,
            "blend_fraction": float(fr["blend"][act].mean()) if act.any() else 0.0,
            "coulomb_ratio_max": float(np.max(tang[act] / np.maximum(self.mu * N[act], 1e-300), initial=0.0))
            if self.mu > 0 else 0.0,
            "friction_coefficient": self.mu,
            "friction_law": self.law,
            "strap_tension_N": self.strap_tension,
            "strap_tensions_N": self.strap_tensions.tolist(),
        }
