r"""The contact brace in the reference engine: its terms of the potential, gradient and tangent.

Contact brace
-------------
With a contact brace (``model.contact``, :mod:`exutorso.mechanics.contact`) the state also
holds the two rigid halves: reference point ``p_h`` and rotation ``R_h`` (``R_h = I``,
``p_h = c0_h`` at rest), with 6 increments each ``(dp_h, dphi_h)`` (global rotation
increment) appended after the tissue nodes and retracted as the bones
(``R_h <- Exp(dphi_h) R_h``); reported coordinates ``[p_h - c0_h, Log(R_h)]``. A material
point ``X`` of half ``h`` is at ``p_h + R_h (X - c0_h)``; a skin node ``x`` of pair ``i``
has the brace-frame point ``y_i = R_h^T (x - p_h) + c0_h``. The potential gains the
pair energies ``W_i(y_i)`` and the link energies ``W_l(x_a - x_b)`` at the put-on factor
``s = t`` (the physics, from :class:`exutorso.mechanics.contact.BraceContact`); the kinematics,
the gradient and the tangent here are this backend's own (see
:meth:`ReferenceSystem.contact_gradient` and :meth:`ReferenceSystem.contact_element_matrices`):
``g`` by the chain rule, ``H`` the Hessian of the pulled-back energy, with the physics'
second derivatives in ``y`` (``d`` for the links) by the complex step.

Coulomb friction is solved inside the Newton iteration (the default ``friction_law``): the
pair forces follow the current normal force, so ``Hy`` (and the pair tangent) is not
symmetrised; the stability checks use the Tresca tangent frozen at the state
(:meth:`ReferenceSystem.tangent_free` with ``frozen``). The put-on: the friction history
is reset at the start (anchors where the skin nodes are) unless the straps are being
re-tensioned on a brace already on (``contact.continuing``); after each converged load
step the anchors of slipping pairs move onto their slip cones (the former
``"tresca_rounds"`` law: the Coulomb fixed point of Tresca problems). With a force target
the strap tension is one more unknown (:mod:`exutorso.solvers.bordered`; the total normal
force's gradient and the strap forces' derivative in this backend's increments:
:meth:`ReferenceSystem.normal_total`, :meth:`ReferenceSystem.strap_gradient`).
``SolveSettings.q0`` (reported coordinates) is a warm start.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .so3 import _T, _exp_geometric, _mv, hat
from .state import State


H_CS = 1e-30  # complex step of the contact pairs' and links' second derivatives (no cancellation)


class ContactTerms:
    """The contact brace's part of :class:`~.system.ReferenceSystem` (a base class of it):
    the pair and link energies, their gradient and tangent in the increments, the total
    normal force and the strap forces' derivative (the force target). It uses the
    system's ``contact`` (the :class:`exutorso.mechanics.contact.BraceContact`),
    ``c_free``, ``c_dofs``, ``ndof`` and ``nt``.
    """

    def pair_points(self, s: State) -> np.ndarray:
        """``(P, 3)`` brace-frame points ``y = R_h^T (x - p_h) + c0_h`` of the contact pairs."""
        C = self.contact
        h = C.pair_half
        r = s.xf[self.c_free] - s.bp[h]
        return np.einsum("nji,nj->ni", s.bR[h], r) + C.c0[h]

    def _link_points(self, s: State, body, X):
        """Spatial points ``(m, 3)`` and levers ``a = R_h (X - c0_h)`` of link ends on
        ``body`` (0, 1, or -1 = ground: ``x = X``, ``a = 0``)."""
        C = self.contact
        on = body >= 0
        b = np.where(on, body, 0)
        a = np.where(on[:, None], _mv(s.bR[b], X - C.c0[b]), 0.0)
        return np.where(on[:, None], s.bp[b] + a, X), a

    def _links(self, s: State, t: float):
        """Energy ``(m,)``, force ``f = dW/dd (m, 3)`` and levers of the links, ``d = x_a - x_b``."""
        L = self.contact.links
        xa, aa = self._link_points(s, L.body_a, L.X_a)
        xb, ab = self._link_points(s, L.body_b, L.X_b)
        W, f = L.energy_and_force(xa - xb, t)
        return xa - xb, W, f, aa, ab

    def contact_energy(self, s: State, t: float) -> float:
        """Energy of the contact pairs (with the current friction history) and the links [J]."""
        C = self.contact
        _, W, _, _, _ = self._links(s, t)
        return float(np.sum(C.pair_energy(self.pair_points(s), t)) + np.sum(W))

    def contact_gradient(self, s: State, t: float) -> np.ndarray:
        """``(ndof,)`` gradient of :meth:`contact_energy` in the increments.

        Pair: ``dy = R^T (dx - dp + [r]x dphi)``, ``r = x - p``; with the spatial force
        ``f = R dW/dy``: ``g_x = f``, ``g_p = -f``, ``g_phi = f x r``. Link end on a half:
        ``dx = dp + dphi x a``: ``g_p = +-f``, ``g_phi = +-(a x f)``.
        """
        C = self.contact
        g = np.zeros(self.ndof)
        h = C.pair_half
        y = self.pair_points(s)
        f = _mv(s.bR[h], C.pair_gradient(y, t))
        r = s.xf[self.c_free] - s.bp[h]
        ge = np.concatenate([f, -f, np.cross(f, r)], axis=1)
        g += np.bincount(self.c_dofs.ravel(), ge.ravel(), minlength=self.ndof)
        L = C.links
        _, _, fl, aa, ab = self._links(s, t)
        for body, a, sgn in ((L.body_a, aa, 1.0), (L.body_b, ab, -1.0)):
            for k in (0, 1):
                m = body == k
                if m.any():
                    i = self.nt + 6 * k
                    g[i : i + 3] += sgn * fl[m].sum(axis=0)
                    g[i + 3 : i + 6] += sgn * np.cross(a[m], fl[m]).sum(axis=0)
        return g

    def pair_hessians_y(self, y: np.ndarray, t: float) -> np.ndarray:
        """``(P, 3, 3)`` ``d2W/dy2`` of every pair: the complex step of ``dW/dy`` in ``y``
        (step :data:`H_CS`), symmetrised; exact to rounding, one-sided at the kinks of the
        second derivatives (``psi = 0``, ``psi = eps``, the ends of the stick-slip blend).

        Central differences were tried first: with a small friction threshold the
        stick-slip blend is only micrometres wide (``s0 = mu N / (a k_t)``), and a step of
        0.1 um then gave errors of a few per cent in the tangent of such pairs (measured at
        the shipped case's equilibrium), enough to move the sensitivities at 1e-4."""
        C = self.contact
        Hy = np.empty((len(y), 3, 3))
        yc = np.asarray(y, complex)
        for a in range(3):
            yi = yc.copy()
            yi[:, a] += 1j * H_CS
            Hy[:, :, a] = C.pair_gradient(yi, t).imag / H_CS
        return Hy if C.coulomb else 0.5 * (Hy + _T(Hy))  # (Coulomb friction has no potential)

    def contact_element_matrices(self, s: State, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Pair tangents ``(P, 9, 9)`` in ``[dx, dp, dphi]`` and the links' ``(12, 12)`` in the
        brace increments: the Hessian of the pulled-back energy (module docstring).

        Pair: ``J = R^T [I, -I, [r]x]`` and ``H = J^T Hy J`` plus the second-order terms of
        ``y`` along the retraction, ``R^T (-[dphi]x (dx - dp) + 1/2 [dphi]x^2 r)``, contracted
        with ``dW/dy``: blocks ``[f]x`` (phi-x), ``-[f]x`` (phi-p) and
        ``1/2 (r f^T + f r^T) - (f . r) I`` (phi-phi). Link: ``K = d2W/dd2`` by the complex
        step of ``dW/dd``, ``J = [I, -[a]x]``
        per end, and the geometric term of each end as for a dead force.
        """
        C = self.contact
        h = C.pair_half
        y = self.pair_points(s)
        R = s.bR[h]
        f = _mv(R, C.pair_gradient(y, t))
        r = s.xf[self.c_free] - s.bp[h]
        Hx = R @ self.pair_hessians_y(y, t) @ _T(R)  # spatial
        Jr = np.concatenate([np.broadcast_to(np.eye(3), r.shape + (3,)), -np.broadcast_to(np.eye(3), r.shape + (3,)),
                             hat(r)], axis=2)  # (P, 3, 9): R^T dropped (Hx is spatial)
        Ke = _T(Jr) @ Hx @ Jr
        F = hat(f)
        Ke[:, 6:, 0:3] += F
        Ke[:, 0:3, 6:] -= F
        Ke[:, 6:, 3:6] -= F
        Ke[:, 3:6, 6:] += F
        Ke[:, 6:, 6:] += _exp_geometric(r, f)
        if not C.coulomb:
            Ke = 0.5 * (Ke + _T(Ke))
        # links
        L = C.links
        d, _, fl, aa, ab = self._links(s, t)
        Kd = np.empty((len(d), 3, 3))
        dc = np.asarray(d, complex)
        for a in range(3):
            di = dc.copy()
            di[:, a] += 1j * H_CS
            Kd[:, :, a] = L.energy_and_force(di, t)[1].imag / H_CS
        Kd = 0.5 * (Kd + _T(Kd))
        J = np.zeros((len(d), 3, 12))
        for body, a, sgn in ((L.body_a, aa, 1.0), (L.body_b, ab, -1.0)):
            for k in (0, 1):
                m = body == k
                J[m, :, 6 * k : 6 * k + 3] += sgn * np.eye(3)
                J[m, :, 6 * k + 3 : 6 * k + 6] += -sgn * hat(a[m])
        Kl = np.einsum("nai,nab,nbj->ij", J, Kd, J)
        for body, a, sgn in ((L.body_a, aa, 1.0), (L.body_b, ab, -1.0)):
            for k in (0, 1):
                m = body == k
                if m.any():
                    Kl[6 * k + 3 : 6 * k + 6, 6 * k + 3 : 6 * k + 6] += _exp_geometric(a[m], sgn * fl[m]).sum(axis=0)
        return Ke, 0.5 * (Kl + Kl.T)

    def contact_stiffness(self, s: State, t: float) -> sp.csr_matrix:
        """``(ndof, ndof)`` tangent of the contact and link energy."""
        Ke, Kl = self.contact_element_matrices(s, t)
        d = self.c_dofs
        bd = self.nt + np.arange(12)
        rows = np.concatenate([np.repeat(d, 9, axis=1).ravel(), np.repeat(bd, 12)])
        cols = np.concatenate([np.tile(d, (1, 9)).ravel(), np.tile(bd, 12)])
        return sp.csr_matrix((np.concatenate([Ke.ravel(), Kl.ravel()]), (rows, cols)), shape=(self.ndof, self.ndof))

    def normal_total(self, s: State, t: float = 1.0) -> tuple[float, np.ndarray]:
        """The total normal force of the contact pairs [N] and its gradient ``(ndof,)`` in the
        increments (``dy = R^T (dx - dp + [r]x dphi)``, as :meth:`contact_gradient`)."""
        C = self.contact
        h = C.pair_half
        N, dN = C.normal_force_gradients(self.pair_points(s), t)
        f = _mv(s.bR[h], dN)
        r = s.xf[self.c_free] - s.bp[h]
        ge = np.concatenate([f, -f, np.cross(f, r)], axis=1)
        return float(N.sum()), np.bincount(self.c_dofs.ravel(), ge.ravel(), minlength=self.ndof)

    def strap_gradient(self, s: State, t: float = 1.0) -> np.ndarray:
        """``(ndof,)`` derivative of :meth:`contact_gradient` in the strap tension (linear in it)."""
        L = self.contact.links
        held = L.value.copy()
        try:
            L.value = L.tensions(1.0)
            g1 = self.contact_gradient(s, t)
            L.value = L.tensions(0.0)
            g0 = self.contact_gradient(s, t)
        finally:
            L.value = held
        return g1 - g0
