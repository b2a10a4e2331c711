r"""The reference engine backend: an independent Lie-group Newton solver (no Exudyn).

It solves the same static equilibrium as the Exudyn backend (docs/theory.md, "Bodies and
coordinates", "Joint law", "Soft tissue", "Loads and supports") with its own coordinates, kinematics, derivatives and linear algebra, calling the
very same plugin objects (joint law, tissue elements), so that a comparison of the two
backends tests the engines.

State and increments
--------------------
Bone ``b`` has the position ``p_b`` of its centre of mass [m] and the rotation matrix
``R_b`` relative to rest (``R_b = I`` at rest). Free tissue nodes have positions
``x_n`` [m]. A Newton increment ``delta`` has, in this order,

* per bone (6 entries): ``du_b`` [m] and the *global* (spatial) incremental rotation
  vector ``dphi_b`` [rad];
* per free tissue node (3 entries, order of ``model.tissue.free``): ``dx_n`` [m];
* with a contact brace, per half (6 entries): ``dp_h`` [m], ``dphi_h`` [rad] (see below);

and is applied by the retraction (Lie-group update)

    p_b <- p_b + du_b,    R_b <- Exp(dphi_b) R_b,    x_n <- x_n + dx_n,

with ``Exp(phi) = I + sin|phi| [n]x + (1 - cos|phi|) [n]x^2`` (Rodrigues). The
coordinates reported in ``Equilibrium.q`` (``model.n_dof`` entries, same layout) are
``[p_b - com_b, Log(R_b)]`` per bone and ``x_n - X_n`` per free node.

Total potential (load factor ``t``)
-----------------------------------

    Pi = sum_j E_j(u_j) + sum_e V_e Psi(F_e) - t sum_i F_i . (p_b(i) + R_b(i) r_i)
         - t sum_n f_n . x_n

``E_j`` from ``model.joint_law`` (``u_j = (d, theta)``), ``Psi`` through
``model.tissue.elements`` in nodal coordinates (linear or quadratic tets: the sum over
elements is then a sum over their quadrature points; nothing here depends on the
number of nodes per element), ``r_i = bone_point_i - com_b`` the
material lever of a dead point force, ``f_n`` = ``loads.node_force`` (on every node; a
force on an attached node acts on its bone). Attached tissue nodes sit exactly at
``x = p_b + R_b r`` (``r = tissue.attached_local``): no constraints, no multipliers.

Joint kinematics and gradient
-----------------------------
With ``M = R0^T R_p^T``, ``a_c = R_c r_c``, ``a_p = R_p r_p``:

    d     = M (p_c + a_c - p_p - a_p)
    Q     = R0^T R_p^T R_c R0,         theta = Log(Q)

Variations (``dR = [dphi]x R``): ``d(R_p^T) = -R_p^T [dphi_p]x`` gives

    dd     = M (du_c - du_p) + M [p_c + a_c - p_p]x dphi_p - M [a_c]x dphi_c
    Q + dQ = Q (I + [w]x),  w = R0^T R_c^T (dphi_c - dphi_p),   dtheta = Jr^-1(theta) w

with the inverse right Jacobian of SO(3)

    Jr^-1(theta) = I + 1/2 [theta]x + (1/|theta|^2 - (1 + cos|theta|)/(2 |theta| sin|theta|)) [theta]x^2

(series ``1/12 + |theta|^2/720 + |theta|^4/30240`` for the last coefficient below
``|theta| = 0.03``). So ``du6 = B delta_j`` with the ``(6, 12)`` joint matrix ``B`` in
the local increments ``[du_p, dphi_p, du_c, dphi_c]`` and the joint's gradient is
``B^T w``, ``w = joint_law.wrench(u)``.

Tangent
-------
The tangent is the Hessian of the pulled-back potential ``Pi(x (+) delta)`` at
``delta = 0`` (symmetric by construction). The directional derivative of the
(left-trivialised) gradient ``g`` along the retraction, ``Dg``, is *not* symmetric:
by the Baker-Campbell-Hausdorff formula ``Exp(s eta + t delta) =
Exp(s eta - st/2 eta x delta + ...) Exp(t delta)``, so

    H = Dg + 1/2 blockdiag_b([g_phi,b]x)        (a skew correction per bone)

hence ``H = sym(Dg)``, and at an equilibrium (``g = 0`` on the free coordinates, and the
free-free block of the skew correction vanishes for the allowed supports) ``H = Dg``:
Newton's method with ``H`` converges quadratically.

* Joints: ``Dg_j = B^T C B + [d(B^T)/d delta] w`` with ``C = joint_law.tangent(u)``. The
  second (geometric) term is obtained by **central finite differences of ``B^T w`` at
  fixed ``w``** in the 12 local increments (retractions of the two bones), vectorised
  over joints: ``B`` is affine in the bone positions (exact central differences,
  ``h = 1e-3 m``) and smooth in the rotations (``h = 1e-5 rad``: truncation
  ``~h^2 = 1e-10``, round-off ``~eps/h = 2e-11`` relative to the geometric term only,
  which is itself of the order of the load, not of the stiffness). The analytic
  alternative needs the derivative of ``Jr^-1``; the finite difference is short, checked
  by a Taylor test, and the Newton solution's accuracy is set by the residual, not by
  the tangent. Each element matrix is symmetrised (exact for ``H``, see above).
* Tissue and dead loads: analytic. ``T = dx/ddelta`` has rows ``I`` for free nodes and
  ``[I, -[R_b r]x]`` for attached nodes, so the generalized force is ``T^T f``
  (``f = forces - t f_ext``) and ``H = T^T K_x T + sum_b G_b`` with the exact second
  derivative of ``Exp(phi) v``: ``G_b = sum_n (1/2 (v f^T + f v^T) - (f . v) I)``,
  ``v = R_b r_n``. Dead point forces on bones contribute ``g = [-F, -(v x F)]`` and
  ``G_b = -sum (1/2 (v F^T + F v^T) - (F . v) I)``.

Contact brace
-------------
With a contact brace (``model.loads.contact``, :mod:`exutorso.mechanics.contact`) the state also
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

Supports
--------
A support fixes global translation axes and global rotation-increment components of a
bone; those increments are eliminated (never applied). With three fixed rotation axes
the bone keeps its rest orientation; with two, it rotates on an exact hinge about the
remaining global axis (``R = Exp(phi e_k)``), which is the same set of poses as the
Exudyn backend's constraints on two Rxyz angles (``Rx(0) Ry(0) Rz(c)``, ``Rx(a)``, ...).
A single fixed rotation axis is not a subgroup constraint of this kind (and differs from
fixing one Tait-Bryan angle): it is refused.

Reactions (convention)
----------------------
``value`` = the component of the gradient ``g = f_int - f_ext`` at the eliminated
increment, i.e. the generalized force the support exerts on the bone: a force [N] along
the global axis (``dof`` ``ux``, ``uy``, ``uz``) or a moment [N*m] about the global axis
through the bone's centre of mass (``dof`` ``mx``, ``my``, ``mz``). The Exudyn backend's
translation reactions are the same quantity (measured equal, see the tests); its rotation
reactions (``a``, ``b``, ``c``) are conjugate to Tait-Bryan angles: ``lambda = G^T m``
with ``G = [e_x, Rx(a) e_y, Rx(a) Ry(b) e_z]``; they equal these moments only where
``G = I`` (e.g. at a bone fixed at rest, or a hinge about global z).

Solver
------
The Newton driver both engines share (:class:`exutorso.solvers.newton.NewtonSolver`) on this
backend's own residual, tangent and retraction (:class:`ReferenceProblem`): ``settings.load_steps``
equal load steps ``t = s/N`` that are not cut (a step that fails ends the solve with
``converged=False`` at the last equilibrium, diagnosed; ``engine["load_factor"]`` the last
converged load factor and ``engine["message"]`` saying why); per step, Newton iterations until
``|g_free| <= abs_tol`` or ``|g_free| <= rel_tol * r_ref`` (2-norm over the free
increments, mixed N and N*m), at most ``max_iterations`` per step. Linear solves with
SciPy (``splu`` or ``spsolve``, or ``dense``), every iteration. Backtracking line search
(halving, at most 30 times): Armijo's condition on the potential (``c = 1e-4``; with
Coulomb friction the Tresca potential frozen at the iterate), or a smaller residual where
the potentials agree to rounding; an element inversion
(:class:`exutorso.mechanics.tissue.InvertedElementError`) or a non-finite value also halves
the step. Without the line search (``line_search = False``) the full step is taken unless
it inverts an element.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from exutorso.solvers.equilibrium import Equilibrium, SolveSettings
from exutorso.mechanics.tissue import InvertedElementError
from exutorso.solvers import linalg, newton

__all__ = [
    "ReferenceEngine",
    "ReferenceSystem",
    "State",
    "hat",
    "exp_so3",
    "log_so3",
    "jr_inv",
    "joint_displacements",
    "tangent_free",
]

H_TRANS = 1e-3  # m, FD step of the joint geometric term in translation (B is affine there)
H_ROT = 1e-5  # rad, FD step of the joint geometric term in rotation
H_CS = 1e-30  # complex step of the contact pairs' and links' second derivatives (no cancellation)
_SERIES = 0.03  # rad, below: series for the Jr^-1 coefficient
_AXES = "xyz"


# ----------------------------------------------------------------------------- SO(3)
def hat(v: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` skew matrix ``[v]x`` of ``v : (..., 3)`` (``[v]x w = v x w``)."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrix ``Exp(phi)`` of rotation vectors ``phi : (..., 3)`` [rad]."""
    phi = np.asarray(phi, float)
    a2 = np.einsum("...i,...i->...", phi, phi)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    s = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - a2 / 24.0 + a2 * a2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(phi)
    return np.eye(3) + s[..., None, None] * K + c[..., None, None] * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """``(..., 3)`` rotation vector ``Log(R)`` [rad], angle in ``[0, pi]``, of ``R : (..., 3, 3)``.

    Angle from ``atan2(|vee(R - R^T)|/2, (tr R - 1)/2)`` (accurate at all angles); axis
    from the skew part, except within 1e-3 rad of ``pi``, where it comes from the
    symmetric part ``(R + R^T)/2 - cos I = (1 - cos) n n^T`` (sign from the skew part).
    """
    R = np.asarray(R, float)
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    ang = np.arctan2(s, c)
    small = s < 1e-7
    fac = np.where(small & (c > 0), 1.0 + ang * ang / 6.0, ang / np.where(s > 0, s, 1.0))
    out = fac[..., None] * v
    near_pi = (ang > np.pi - 1e-3)
    if np.any(near_pi):
        Rn = R[near_pi]
        cn = c[near_pi]
        S = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        i = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        col = S[np.arange(len(i)), :, i]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.sign(np.einsum("ni,ni->n", n, v[near_pi]))
        sign = np.where(sign == 0, 1.0, sign)
        out[near_pi] = (sign * ang[near_pi])[:, None] * n
    return out


def jr_inv(theta: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` inverse right Jacobian of SO(3) at rotation vectors ``theta : (..., 3)``.

    ``Log(Exp(theta) Exp(w)) = theta + Jr^-1(theta) w + O(|w|^2)``.
    """
    theta = np.asarray(theta, float)
    a2 = np.einsum("...i,...i->...", theta, theta)
    a = np.sqrt(a2)
    small = a < _SERIES
    safe = np.where(small, 1.0, a)
    closed = 1.0 / (safe * safe) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe))
    coef = np.where(small, 1.0 / 12.0 + a2 / 720.0 + a2 * a2 / 30240.0, closed)
    K = hat(theta)
    return np.eye(3) + 0.5 * K + coef[..., None, None] * (K @ K)


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", M, v)


def _T(M: np.ndarray) -> np.ndarray:
    return np.swapaxes(M, -1, -2)


def _exp_geometric(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` second derivative of ``f . Exp(phi) v`` in ``phi`` at 0:
    ``1/2 (v f^T + f v^T) - (f . v) I``, for ``v, f : (n, 3)``."""
    vf = v[:, :, None] * f[:, None, :]
    return 0.5 * (vf + _T(vf)) - np.einsum("ni,ni->n", v, f)[:, None, None] * np.eye(3)


# ----------------------------------------------------------------------------- state
@dataclass
class State:
    """A configuration: bone positions ``pos (nb, 3)`` [m], rotations ``rot (nb, 3, 3)``,
    free tissue node positions ``xf (n_free, 3)`` [m] and, with a contact brace, the
    reference points ``bp (2, 3)`` [m] and rotations ``bR (2, 3, 3)`` of its halves."""

    pos: np.ndarray
    rot: np.ndarray
    xf: np.ndarray
    bp: np.ndarray | None = None
    bR: np.ndarray | None = None


def joint_displacements(model, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``(n_joints, 6)`` joint displacements ``[d, theta]`` of bone poses (docs/theory.md, "Joint law")."""
    J = model.joints
    pp, Rp, pc, Rc = position[J.parent], rotation[J.parent], position[J.child], rotation[J.child]
    M = _T(J.R0) @ _T(Rp)
    d = _mv(M, pc + _mv(Rc, J.r_c) - pp - _mv(Rp, J.r_p))
    return np.concatenate([d, log_so3(M @ Rc @ J.R0)], axis=1)


class ReferenceSystem:
    """Potential, gradient and tangent of a model in the reference engine's increments.

    ``ndof = 6 n_bones + 3 n_free`` (``nt``, the torso), plus 12 with a contact brace;
    ``free`` / ``fixed`` index the increments kept and eliminated by the supports (see the
    module docstring).
    """

    def __init__(self, model):
        self.model = model
        self.nb = nb = model.n_bones
        self.nbd = 6 * nb
        tis = model.tissue
        self.nf = len(tis.free) if tis is not None else 0
        self.ndof = self.nbd + 3 * self.nf
        self.nt = self.ndof  # end of the torso increments
        self.contact = C = model.loads.contact
        if C is not None:
            if tis is None:
                raise ValueError("reference engine: a contact brace needs the soft tissue (tissue.enabled = true)")
            self.ndof += 12  # two brace halves (du, dphi) after the tissue nodes
            fidx = np.full(len(tis.mesh.nodes), -1, dtype=int)
            fidx[np.asarray(tis.free, dtype=int)] = np.arange(self.nf)
            self.c_free = fidx[C.pair_node]
            if np.any(self.c_free < 0):
                raise ValueError("reference engine: a skin node of the contact brace is attached to a bone; "
                                 "contact nodes must be free tissue nodes")
            # increments of each pair: node (3), half (6)
            self.c_dofs = np.concatenate([self.nbd + 3 * self.c_free[:, None] + np.arange(3),
                                          self.nt + 6 * C.pair_half[:, None] + np.arange(6)], axis=1)
        J = model.joints
        self.nj = len(J)
        self.jdofs = np.concatenate([6 * J.parent[:, None] + np.arange(6), 6 * J.child[:, None] + np.arange(6)], 1)
        L = model.loads
        self.lb = np.asarray(L.bone, dtype=int)
        self.lr = (np.asarray(L.bone_point, float) - model.com[self.lb]) if len(self.lb) else np.zeros((0, 3))
        self.lf = np.asarray(L.bone_force, float).reshape(-1, 3)
        if L.node_force is not None and tis is None:
            raise ValueError("reference engine: the loads have node forces but the model has no tissue")
        fixed = self._fixed(model)
        self.fixed = fixed
        self.free = np.setdiff1d(np.arange(self.ndof), fixed)
        if tis is not None:
            nn = len(tis.mesh.nodes)
            self.nn = nn
            self.X = np.asarray(tis.mesh.nodes, float)
            self.t_free = np.asarray(tis.free, dtype=int)
            self.t_att = np.asarray(tis.attached, dtype=int)
            self.t_bone = np.asarray(tis.attached_bone, dtype=int)
            self.t_r = np.asarray(tis.attached_local, float)
            self.node_f = np.zeros((nn, 3)) if L.node_force is None else np.asarray(L.node_force, float)
            na = len(self.t_att)
            rf = (3 * self.t_free[:, None] + np.arange(3)).ravel()
            cf = (self.nbd + np.arange(3 * self.nf))
            ra = np.broadcast_to((3 * self.t_att[:, None] + np.arange(3))[:, :, None], (na, 3, 6))
            ca = np.broadcast_to((6 * self.t_bone[:, None] + np.arange(6))[:, None, :], (na, 3, 6))
            self._Trows = np.concatenate([rf, ra.ravel()])
            self._Tcols = np.concatenate([cf, ca.ravel()])

    # ------------------------------------------------------------------ supports
    def _fixed(self, model) -> np.ndarray:
        trans: dict[int, set] = {}
        rot: dict[int, set] = {}
        for s in model.supports:
            if not 0 <= s.bone < self.nb:
                raise ValueError(f"reference engine: support on bone {s.bone}, model has {self.nb} bones")
            trans.setdefault(s.bone, set()).update(s.translation)
            rot.setdefault(s.bone, set()).update(s.rotation)
        out = []
        for b in sorted(trans):
            if len(rot[b]) == 1:
                raise ValueError(
                    f"reference engine: support of bone {model.bone_names[b]!r} fixes exactly one rotation axis "
                    f"({_AXES[next(iter(rot[b]))]}); supported are none, two (a hinge about the third global "
                    "axis) or all three"
                )
            out += [6 * b + a for a in sorted(trans[b])] + [6 * b + 3 + a for a in sorted(rot[b])]
        return np.array(sorted(out), dtype=int)

    def reaction_dofs(self) -> list[tuple[int, int]]:
        """``[(bone, local increment 0..5)]`` of the supports, in support order (translations first)."""
        out, seen = [], set()
        for s in self.model.supports:
            for c in list(s.translation) + [3 + a for a in s.rotation]:
                if (s.bone, c) not in seen:
                    seen.add((s.bone, c))
                    out.append((s.bone, c))
        return out

    # ------------------------------------------------------------------ states
    def rest_state(self) -> State:
        m = self.model
        xf = self.X[self.t_free].copy() if self.nf else np.zeros((0, 3))
        bp, bR = (self.contact.c0.copy(), np.tile(np.eye(3), (2, 1, 1))) if self.contact is not None else (None, None)
        return State(m.com.copy(), np.broadcast_to(np.eye(3), (self.nb, 3, 3)).copy(), xf, bp, bR)

    def state_from(self, position, rotation, nodes=None, brace_pose=None) -> State:
        """A state from bone poses, (all) tissue node positions and, with a contact brace,
        the pose ``(p (2, 3), R (2, 3, 3))`` of its halves."""
        xf = np.asarray(nodes, float)[self.t_free].copy() if self.nf else np.zeros((0, 3))
        bp = bR = None
        if self.contact is not None:
            if brace_pose is None:
                raise ValueError("reference engine: a state of a contact model needs the brace pose")
            bp, bR = (np.array(a, float) for a in brace_pose)
        return State(np.array(position, float), np.array(rotation, float), xf, bp, bR)

    def state_from_coordinates(self, q) -> State:
        """The state of reported coordinates ``q`` (:meth:`coordinates`; a warm start)."""
        q = np.asarray(q, float)
        if q.shape != (self.ndof,):
            raise ValueError(f"reference engine: initial coordinates q0 have shape {q.shape}, the model has "
                             f"{self.ndof} coordinates (6 per bone, 3 per free tissue node"
                             + (", 12 for the brace)" if self.contact is not None else ")"))
        qb = q[: self.nbd].reshape(self.nb, 6)
        xf = self.X[self.t_free] + q[self.nbd : self.nt].reshape(self.nf, 3) if self.nf else np.zeros((0, 3))
        bp = bR = None
        if self.contact is not None:
            qc = q[self.nt :].reshape(2, 6)
            bp, bR = self.contact.c0 + qc[:, :3], exp_so3(qc[:, 3:])
        return State(self.model.com + qb[:, :3], exp_so3(qb[:, 3:]), xf, bp, bR)

    def retract(self, s: State, delta: np.ndarray) -> State:
        """``s (+) delta`` (module docstring); ``delta : (ndof,)``."""
        db = delta[: self.nbd].reshape(self.nb, 6)
        bp = bR = None
        if self.contact is not None:
            dc = delta[self.nt :].reshape(2, 6)
            bp, bR = s.bp + dc[:, :3], exp_so3(dc[:, 3:]) @ s.bR
        return State(s.pos + db[:, :3], exp_so3(db[:, 3:]) @ s.rot,
                     s.xf + delta[self.nbd : self.nt].reshape(self.nf, 3), bp, bR)

    def coordinates(self, s: State) -> np.ndarray:
        """``(ndof,)`` reported coordinates ``[p - com, Log(R)]`` per bone, ``x - X`` per free node."""
        qb = np.concatenate([s.pos - self.model.com, log_so3(s.rot)], axis=1).ravel()
        qn = (s.xf - self.X[self.t_free]).ravel() if self.nf else np.zeros(0)
        if self.contact is None:
            return np.concatenate([qb, qn])
        qc = np.concatenate([s.bp - self.contact.c0, log_so3(s.bR)], axis=1).ravel()
        return np.concatenate([qb, qn, qc])

    def nodes(self, s: State) -> np.ndarray:
        """``(n_nodes, 3)`` all tissue node positions [m]."""
        x = self.X.copy()
        x[self.t_free] = s.xf
        x[self.t_att] = s.pos[self.t_bone] + _mv(s.rot[self.t_bone], self.t_r)
        return x

    # ------------------------------------------------------------------ joints
    def _joint_B(self, pp, Rp, pc, Rc):
        """``u (nj, 6)`` and ``B (nj, 6, 12)`` at the given joint-gathered bone poses."""
        J = self.model.joints
        M = _T(J.R0) @ _T(Rp)
        ac = _mv(Rc, J.r_c)
        d = _mv(M, pc + ac - pp - _mv(Rp, J.r_p))
        theta = log_so3(M @ Rc @ J.R0)
        B = np.zeros((len(pp), 6, 12))
        B[:, :3, 0:3] = -M
        B[:, :3, 3:6] = M @ hat(pc + ac - pp)
        B[:, :3, 6:9] = M
        B[:, :3, 9:12] = -M @ hat(ac)
        W = jr_inv(theta) @ _T(J.R0) @ _T(Rc)
        B[:, 3:, 3:6] = -W
        B[:, 3:, 9:12] = W
        return np.concatenate([d, theta], axis=1), B

    def _gather(self, s: State):
        J = self.model.joints
        return s.pos[J.parent], s.rot[J.parent], s.pos[J.child], s.rot[J.child]

    def joint_displacements(self, s: State) -> np.ndarray:
        return self._joint_B(*self._gather(s))[0]

    def joint_element_matrices(self, s: State, k=None) -> tuple[np.ndarray, np.ndarray]:
        """Local gradients ``(nj, 12)`` and symmetric tangents ``(nj, 12, 12)`` of the joints."""
        law, k = self.model.joint_law, self.model.k if k is None else k
        pp, Rp, pc, Rc = self._gather(s)
        u, B = self._joint_B(pp, Rp, pc, Rc)
        w = law.wrench(u, k)
        C = law.tangent(u, k)
        ge = np.einsum("nai,na->ni", B, w)
        Ke = np.einsum("nai,nab,nbj->nij", B, C, B)
        for i in range(12):
            blk, ax = divmod(i, 3)
            cols = []
            for sgn in (1.0, -1.0):
                P = [pp, Rp, pc, Rc]
                if blk in (0, 2):
                    e = np.zeros(3)
                    e[ax] = sgn * H_TRANS
                    P[blk] = P[blk] + e
                else:
                    e = np.zeros(3)
                    e[ax] = sgn * H_ROT
                    P[blk] = exp_so3(e) @ P[blk]
                _, Bh = self._joint_B(*P)
                cols.append(np.einsum("nai,na->ni", Bh, w))
            h = H_TRANS if blk in (0, 2) else H_ROT
            Ke[:, :, i] += (cols[0] - cols[1]) / (2 * h)
        Ke = 0.5 * (Ke + _T(Ke))
        return ge, Ke

    # ------------------------------------------------------------------ tissue
    def _Tmat(self, s: State) -> sp.csr_matrix:
        v = _mv(s.rot[self.t_bone], self.t_r)
        blk = np.zeros((len(self.t_att), 3, 6))
        blk[:, :, :3] = np.eye(3)
        blk[:, :, 3:] = -hat(v)
        data = np.concatenate([np.ones(3 * self.nf), blk.ravel()])
        return sp.csr_matrix((data, (self._Trows, self._Tcols)), shape=(3 * self.nn, self.ndof))

    def _reduce(self, s: State, f: np.ndarray) -> np.ndarray:
        """``T^T f`` for nodal forces ``f : (n_nodes, 3)``."""
        out = np.zeros(self.ndof)
        out[self.nbd : self.nt] = f[self.t_free].ravel()
        fa = f[self.t_att]
        mom = np.cross(_mv(s.rot[self.t_bone], self.t_r), fa)
        for a in range(3):
            out[a : self.nbd : 6] += np.bincount(self.t_bone, fa[:, a], minlength=self.nb)
            out[3 + a : self.nbd : 6] += np.bincount(self.t_bone, mom[:, a], minlength=self.nb)
        return out

    def _bone_blocks(self, bones, blocks) -> sp.csr_matrix:
        """Sum ``(m, 3, 3)`` blocks into the rotation-rotation blocks of ``bones : (m,)``."""
        base = 6 * np.asarray(bones) + 3
        rows = np.broadcast_to((base[:, None] + np.arange(3))[:, :, None], blocks.shape)
        cols = np.broadcast_to((base[:, None] + np.arange(3))[:, None, :], blocks.shape)
        return sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(self.ndof, self.ndof))

    # ------------------------------------------------------------------ contact brace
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

    # ------------------------------------------------------------------ totals
    def energy(self, s: State, t: float = 1.0) -> float:
        """Total potential ``Pi`` [J] at load factor ``t``."""
        m = self.model
        e = float(np.sum(m.joint_law.energy(self.joint_displacements(s), m.k)))
        if len(self.lb):
            x = s.pos[self.lb] + _mv(s.rot[self.lb], self.lr)
            e -= t * float(np.sum(self.lf * x))
        if m.tissue is not None:
            x = self.nodes(s)
            e += m.tissue.elements.energy(x, m.mu, m.lam) - t * float(np.sum(self.node_f * x))
        if self.contact is not None:
            e += self.contact_energy(s, t)
        return e

    def gradient(self, s: State, t: float = 1.0) -> np.ndarray:
        """``(ndof,)`` gradient ``g = f_int - t f_ext`` of ``Pi`` in the increments."""
        m = self.model
        g = np.zeros(self.ndof)
        if self.nj:
            pp, Rp, pc, Rc = self._gather(s)
            u, B = self._joint_B(pp, Rp, pc, Rc)
            ge = np.einsum("nai,na->ni", B, m.joint_law.wrench(u, m.k))
            g += np.bincount(self.jdofs.ravel(), ge.ravel(), minlength=self.ndof)
        if len(self.lb):
            v = _mv(s.rot[self.lb], self.lr)
            for a in range(3):
                np.add.at(g, 6 * self.lb + a, -t * self.lf[:, a])
            np.add.at(g, (6 * self.lb[:, None] + 3 + np.arange(3)).ravel(), -t * np.cross(v, self.lf).ravel())
        if m.tissue is not None:
            x = self.nodes(s)
            f = m.tissue.elements.forces(x, m.mu, m.lam) - t * self.node_f
            g += self._reduce(s, f)
        if self.contact is not None:
            g += self.contact_gradient(s, t)
        return g

    def hessian(self, s: State, t: float = 1.0) -> sp.csr_matrix:
        """``(ndof, ndof)`` symmetric tangent ``H`` (module docstring), CSR."""
        m = self.model
        parts = []
        if self.nj:
            _, Ke = self.joint_element_matrices(s)
            r = np.broadcast_to(self.jdofs[:, :, None], Ke.shape)
            c = np.broadcast_to(self.jdofs[:, None, :], Ke.shape)
            parts.append(sp.csr_matrix((Ke.ravel(), (r.ravel(), c.ravel())), shape=(self.ndof, self.ndof)))
        if len(self.lb):
            v = _mv(s.rot[self.lb], self.lr)
            parts.append(self._bone_blocks(self.lb, -t * _exp_geometric(v, self.lf)))
        if m.tissue is not None:
            x = self.nodes(s)
            el = m.tissue.elements
            f = el.forces(x, m.mu, m.lam) - t * self.node_f
            T = self._Tmat(s)
            parts.append((T.T @ el.stiffness(x, m.mu, m.lam) @ T).tocsr())
            v = _mv(s.rot[self.t_bone], self.t_r)
            parts.append(self._bone_blocks(self.t_bone, _exp_geometric(v, f[self.t_att])))
        K = sp.csr_matrix((self.ndof, self.ndof))
        for p in parts:
            K = K + p
        K = 0.5 * (K + K.T)
        if self.contact is not None:
            # (its own symmetry: the Tresca problem's is symmetric, Coulomb friction's is not)
            K = K + self.contact_stiffness(s, t)
        return K.tocsr()

    def tangent_free(self, s: State, t: float = 1.0, frozen: bool = False) -> sp.csr_matrix:
        """``(n_free, n_free)`` tangent on the free increments. ``frozen``: with Coulomb
        friction, that of the Tresca problem frozen at ``s`` (symmetric; the matrix whose
        inertia the stability checks count, :meth:`BraceContact.freeze`)."""
        C = self.contact
        if frozen and C is not None and C.coulomb:
            C.freeze(self.pair_points(s), t)
            C.law = "tresca_rounds"
            try:
                return self.hessian(s, t)[self.free][:, self.free].tocsr()
            finally:
                C.law = "coulomb"
        return self.hessian(s, t)[self.free][:, self.free].tocsr()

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
            L.value = np.where(L.kind == 1, 1.0, held)
            g1 = self.contact_gradient(s, t)
            L.value = np.where(L.kind == 1, 0.0, held)
            g0 = self.contact_gradient(s, t)
        finally:
            L.value = held
        return g1 - g0

    # ------------------------------------------------------------------ parameters
    def gradient_dparams(self, s: State, par, xi: np.ndarray) -> np.ndarray:
        """``(ndof, p)`` ``dg/dxi``: joints from ``wrench_dk`` (``dk/dxi_p = k / xi_p`` for
        the components ratio ``p`` multiplies) and, for the joint law's own parameters,
        ``wrench_dparams``; tissue from ``forces_dparams``; the load scenario's own parameters
        from its ``loads_dparams`` (:meth:`external_force`)."""
        m = self.model
        G = np.zeros((self.ndof, par.n))
        Bc = par.B.tocoo()
        if Bc.nnz and self.nj:
            u, B = self._joint_B(*self._gather(s))
            D = m.joint_law.wrench_dk(u, m.k)  # (nj, 6, 6) [j, a, c]
            j, c, p = Bc.row // 6, Bc.row % 6, Bc.col
            vals = np.einsum("nai,na->ni", B[j], D[j, :, c]) * (m.k[j, c] / xi[p])[:, None]
            np.add.at(G, (self.jdofs[j].ravel(), np.repeat(p, 12)), vals.ravel())
        if par.law and self.nj:
            from exutorso.solvers.linearization import add_law_columns

            def force_dparams(names):
                u, B = self._joint_B(*self._gather(s))
                W = m.joint_law.wrench_dparams(u, m.k)[:, :, [list(m.joint_law.parameters).index(n) for n in names]]
                return np.einsum("nai,nap->nip", B, W)

            add_law_columns(m, G, par, xi, self.jdofs, force_dparams)
        if par.region:
            from exutorso.solvers.linearization import add_region_columns

            add_region_columns(m, G, par, xi, lambda f: self._reduce(s, f), self.nodes(s))
        if par.load:
            from exutorso.solvers.linearization import add_load_columns

            add_load_columns(m, G, par, xi, lambda loads: self.external_force(s, loads))
        if m.tissue is not None and np.any(par.T):
            fm, fl = m.tissue.elements.forces_dparams(self.nodes(s), m.mu, m.lam)
            for row, (f, val) in enumerate(((fm, m.mu), (fl, m.lam))):
                red = self._reduce(s, f)
                for p in np.flatnonzero(par.T[row]):
                    G[:, p] += red * (val / xi[p])
        return G

    def external_force(self, s: State, loads) -> np.ndarray:
        """``(ndof,)`` generalized force (in the increments) of other dead loads ``loads``: a
        point force ``F`` at ``p + R r`` of a bone gives ``F`` and the moment ``(R r) x F``;
        skin node forces go through ``T^T``."""
        out = np.zeros(self.ndof)
        lb = np.asarray(loads.bone, dtype=int)
        if len(lb):
            f = np.asarray(loads.bone_force, float).reshape(-1, 3)
            v = _mv(s.rot[lb], np.asarray(loads.bone_point, float) - self.model.com[lb])
            for a in range(3):
                np.add.at(out, 6 * lb + a, f[:, a])
            np.add.at(out, (6 * lb[:, None] + 3 + np.arange(3)).ravel(), np.cross(v, f).ravel())
        if loads.node_force is not None:
            if self.model.tissue is None:
                raise ValueError("reference engine: node forces on a model without tissue")
            out += self._reduce(s, np.asarray(loads.node_force, float))
        return out

    def feature_jacobian(self, s: State) -> sp.csr_matrix:
        """``(3 n_corners, ndof)`` ``dz/ddelta`` of the OBB corners: ``[I, -[R_b r]x]``."""
        F = self.model.features
        b = np.asarray(F.bone_index)
        blk = np.zeros((len(b), 3, 6))
        blk[:, :, :3] = np.eye(3)
        blk[:, :, 3:] = -hat(_mv(s.rot[b], F.local))
        rows = np.broadcast_to((3 * np.arange(len(b))[:, None] + np.arange(3))[:, :, None], blk.shape)
        cols = np.broadcast_to((6 * b[:, None] + np.arange(6))[:, None, :], blk.shape)
        return sp.csr_matrix((blk.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * len(b), self.ndof))


def _state_of(system: ReferenceSystem, eq: Equilibrium) -> State:
    st = eq.engine.get("state") if isinstance(eq.engine, dict) else None
    if isinstance(st, State):
        return st
    bp = eq.engine.get("brace_pose") if isinstance(eq.engine, dict) else None
    return system.state_from(eq.position, eq.rotation, eq.nodes, bp if system.contact is not None else None)


def tangent_free(model, eq: Equilibrium) -> tuple[sp.csr_matrix, np.ndarray]:
    """``(K, free)``: the symmetric tangent on the free increments at an equilibrium
    (any backend's poses; load factor 1) and the indices of those increments."""
    system = ReferenceSystem(model)
    return system.tangent_free(_state_of(system, eq)), system.free


# ----------------------------------------------------------------------------- engine
class ReferenceProblem(newton.StaticProblem):
    """This engine's static problem for :class:`exutorso.solvers.newton.NewtonSolver`: the
    gradient and tangent of :class:`ReferenceSystem` on the free increments, its retraction
    as the state update, the potential as the merit, its own direct solves, and the contact
    brace's friction history and force target."""

    def __init__(self, sysm: ReferenceSystem, direct_solve):
        self.sysm = sysm
        self.model = sysm.model
        self.free = sysm.free
        self.contact = sysm.contact
        self.symmetric = self.contact is None or not self.contact.coulomb
        self._direct = direct_solve

    def residual(self, s, t):
        try:
            g = self.sysm.gradient(s, t)
        except InvertedElementError as err:
            raise newton.Inadmissible(str(err), inverted=True) from None
        return -g[self.free]

    def tangent(self, s, t):
        return self.sysm.tangent_free(s, t)

    def frozen_tangent(self, K, s, t):
        return K if self.symmetric else self.sysm.tangent_free(s, t, frozen=True)

    def merit(self, s, t, scale=False):
        E = self.sysm.energy(s, t)
        return (E, max(abs(E), 1.0)) if scale else E

    def advance(self, s, dx, alpha):
        delta = np.zeros(self.sysm.ndof)
        delta[self.free] = alpha * dx
        return self.sysm.retract(s, delta)

    def direct_solve(self, K, rhs):
        return self._direct(K, rhs)

    def pair_points(self, s):
        return self.sysm.pair_points(s)

    def force_rows(self, s, t):
        return self.sysm.normal_total(s, t)[1][self.free], self.sysm.strap_gradient(s, t)[self.free]

    def tissue_nodes(self, s):
        return self.sysm.nodes(s) if self.model.tissue is not None else None

    def rest(self):
        return self.sysm.rest_state()


class ReferenceEngine:
    """Independent static solver (module docstring). Options: ``line_search`` (bool),
    ``linear_solver`` in ``{"splu", "spsolve", "dense"}``."""

    name = "reference"
    version = "0.4.0"
    #: ``SolveSettings.q0`` (a warm start in this engine's reported coordinates) is honoured
    warm_start = True
    #: a contact brace's force target is solved in the Newton system (``contact.target_N``)
    force_target = True
    options = {"line_search": True, "linear_solver": "splu"}
    parameters: dict = {}  # a solver: see exutorso.contracts.EngineBackend
    _SOLVERS = ("splu", "spsolve", "dense")

    def __init__(self, **options):
        unknown = set(options) - set(self.options)
        if unknown:
            raise ValueError(f"reference engine: unknown option(s) {sorted(unknown)}; valid: {sorted(self.options)}")
        opts = {**self.options, **options}
        if not isinstance(opts["line_search"], bool):
            raise ValueError(f"reference engine: line_search must be a bool, got {opts['line_search']!r}")
        if opts["linear_solver"] not in self._SOLVERS:
            raise ValueError(
                f"reference engine: linear_solver {opts['linear_solver']!r}; valid: {list(self._SOLVERS)}"
            )
        self.line_search = opts["line_search"]
        self.linear_solver = opts["linear_solver"]

    def build(self, model) -> ReferenceSystem:
        return ReferenceSystem(model)

    def _solve_linear(self, K: sp.csr_matrix, rhs: np.ndarray) -> np.ndarray:
        if self.linear_solver == "dense":
            return sla.solve(K.toarray(), rhs, assume_a="sym" if linalg.is_symmetric(K) else "gen")
        if self.linear_solver == "spsolve":
            return spla.spsolve(K.tocsc(), rhs)
        return spla.splu(K.tocsc()).solve(rhs)

    def solve(self, model, settings: SolveSettings | None = None) -> Equilibrium:
        """Static equilibrium by the shared Newton driver (:class:`exutorso.solvers.newton.NewtonSolver`)
        on this engine's own residual, tangent and state update (:class:`ReferenceProblem`):
        plain Newton (a direct solve of the tangent every iteration, ``linear_solver``), the
        potential's Armijo line search (``line_search = False``: full steps), equal load
        steps that are not cut (a failed step ends the solve, diagnosed)."""
        settings = settings or SolveSettings()
        if settings.load_steps < 1 or settings.max_iterations < 0:
            raise ValueError(f"reference engine: load_steps = {settings.load_steps} must be >= 1 and "
                             f"max_iterations = {settings.max_iterations} >= 0")
        t0 = time.perf_counter()
        sysm = self.build(model)
        s = sysm.rest_state() if settings.q0 is None else sysm.state_from_coordinates(settings.q0)
        tm = {"engine_build_s": time.perf_counter() - t0}
        free = sysm.free
        contact = sysm.contact
        problem = ReferenceProblem(sysm, self._solve_linear)
        options = newton.NewtonOptions(abs_tol=settings.abs_tol, rel_tol=settings.rel_tol,
                                       max_iterations=settings.max_iterations,
                                       line_search="energy" if self.line_search else "none", reuse=False,
                                       adaptive=False)
        t_solve = time.perf_counter()
        out = newton.NewtonSolver(options).solve(problem, s, settings.load_steps, warm=settings.q0 is not None)
        tm["solve_s"] = time.perf_counter() - t_solve
        tm.update(out.pop("timings"))
        s, ok = out.pop("x"), out["converged"]
        held = out.pop("preconditioner", None)
        if held is not None:
            held.release()
        out.pop("final_tangent", None)
        ta = time.perf_counter()
        g_final = sysm.gradient(s, 1.0)  # the residual at the full load (reactions)
        tm["assemble_s"] = time.perf_counter() - ta
        reactions = [
            {"bone": model.bone_names[b], "dof": ["ux", "uy", "uz", "mx", "my", "mz"][c], "value": float(g_final[6 * b + c])}
            for b, c in sysm.reaction_dofs()
        ]
        # per load step: the residual norms, step lengths and step norms of its iterations
        log: dict = {"residuals": [], "step_lengths": [], "step_norms": []}
        for h in out["history"]:
            if h["iteration"] == 0:
                log["residuals"].append([h["residual"]])
                log["step_lengths"].append([])
                log["step_norms"].append([])
            else:
                log["residuals"][-1].append(h["residual"])
                log["step_lengths"][-1].append(h["step_length"])
                log["step_norms"][-1].append(h["step_norm"])
        extra = {}
        if contact is not None:
            extra = {"brace_pose": (s.bp.copy(), s.bR.copy()), "contact_points": sysm.pair_points(s),
                     "contact_history": contact.copy_history(), "strap_tension_N": float(contact.strap_tension)}
        return Equilibrium(
            q=sysm.coordinates(s),
            position=s.pos.copy(),
            rotation=s.rot.copy(),
            nodes=sysm.nodes(s) if model.tissue is not None else None,
            reactions=reactions,
            converged=ok,
            newton_iterations=out.pop("iterations"),
            residual_norm=float(np.linalg.norm(g_final[free])),
            timings=tm,
            engine={"backend": self.name, **log, **out, "gradient": g_final, "free": free, "state": s,
                    "system": sysm, **extra},
        )

    def linearize(self, model, eq: Equilibrium, par):
        """:class:`exutorso.solvers.linearization.Linearization` on the free increments at ``eq``:
        tangent ``K``, ``dg/dxi`` and ``dz/ddelta`` (rotations as global increments).

        With a contact brace, the brace is held where it is (``sensitivity.brace =
        "in_contact"``): its increments are eliminated, the contact pairs keep their
        stiffness on the skin nodes (with the friction history the contact model holds,
        which the caller sets to the equilibrium's)."""
        from exutorso.solvers.linearization import Linearization, current_ratios

        system = ReferenceSystem(model)
        s = _state_of(system, eq)
        f = system.free
        if system.contact is not None:
            f = f[f < system.nt]
            K = system.hessian(s)[f][:, f].tocsr()
            G = system.gradient_dparams(s, par, current_ratios(model, par))[f]
            Z = system.feature_jacobian(s)[:, f].tocsr()
            return Linearization(K=K, G=G, Z=Z, free=f)
        K = system.tangent_free(s)
        G = system.gradient_dparams(s, par, current_ratios(model, par))[f]
        Z = system.feature_jacobian(s)[:, f].tocsr()
        return Linearization(K=K, G=G, Z=Z, free=f)
