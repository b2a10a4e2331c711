"""Energy, generalized forces and exact tangent of a :class:`~exutorso.model.Model` in
the generalized coordinates of Exudyn's ``NodeRigidBodyRxyz``.

Coordinates ``q`` (all displacements from the rest configuration):

* bone ``b``: ``q[6b:6b+3]`` translation of its centre of mass [m],
  ``q[6b+3:6b+6]`` Tait-Bryan angles ``(a, b, c)`` with ``A = Rx(a) Ry(b) Rz(c)`` [rad];
* free tissue node ``n`` (in the order of ``model.tissue.free``): ``q[6 nb + 3n : ...]`` [m].

Joints (docs/theory.md, "Joint law"): with ``M_p = R0^T A_p^T``,

    d     = M_p (p_c + A_c r_c - p_p - A_p r_p)
    theta = log(R0^T A_p^T A_c R0)

and, for global angular variations ``dphi = G(angles) d(angles)``,

    dd     = M_p (du_c - du_p) + M_p [p_c + A_c r_c - p_p]_x G_p da_p - M_p [A_c r_c]_x G_c da_c
    dtheta = Jr^-1(theta) R0^T A_c^T (G_c da_c - G_p da_p)

so ``du6 = B dq`` with ``B`` the ``(6, 12)`` joint Jacobian. The generalized joint
force is ``B^T w`` (``w`` the law's wrench) and the tangent
``B^T H B + d(B^T w)/dq |_(w fixed)``. The second, geometric term is computed by the
complex step (``rotations`` is complex-analytic), exact to rounding, so the tangent is
the exact, symmetric Hessian of the energy.

Soft tissue: attached nodes are at ``p_b + A_b r_i`` (exact rigid attachment, no
constraints); ``x = x(q)`` with ``dx = T dq``; forces ``T^T f`` and tangent
``T^T K_x T`` plus the geometric term of each bone, again by the complex step.

Dead loads at material points of bones have the potential ``-F . (p_b + A_b r)``; their
(geometric) load stiffness is included, so Newton's method converges quadratically.

The contact brace's pairs and links are terms of the same class, in its 12 brace
coordinates. One class of every force term, about 600 lines: the terms share the
coordinate maps (the bone poses, the attachment map ``T``, the contact pairs' local
coordinates) and the complex-step machinery. The free tangent in one fixed sparse pattern,
which the Newton loop factorises, is :class:`~exutorso.mechanics.free_tangent.FreeTangent`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .free_tangent import FreeTangent  # noqa: F401  (importable from here as before)
from .rotations import jr_inv, log_so3, rxyz, rxyz_G, skew

H_CS = 1e-30  # complex-step size


def _mv(M, v):
    return np.einsum("...ij,...j->...i", M, v)


class RxyzAssembly:
    """Vectorised assembly for one model (see the module docstring)."""

    def __init__(self, model):
        self.model = model
        self.nb = model.n_bones
        self.nbd = 6 * self.nb
        tis = model.tissue
        self.nf = len(tis.free) if tis is not None else 0
        self.ndof = self.nbd + 3 * self.nf
        J = model.joints
        self.jdofs = np.concatenate(
            [6 * J.parent[:, None] + np.arange(6), 6 * J.child[:, None] + np.arange(6)], axis=1
        )  # (nj, 12)
        L = model.loads
        self.load_bone = np.asarray(L.bone, dtype=int)
        self.load_r = np.asarray(L.bone_point, float) - model.com[self.load_bone] if len(L.bone) else np.zeros((0, 3))
        self.load_f = np.asarray(L.bone_force, float)
        if tis is not None:
            self._setup_tissue(tis)
        self.contact = model.contact
        if self.contact is not None:
            self._setup_contact(self.contact)

    # ------------------------------------------------------------------ bones
    def bone_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(nb, 3)`` and rotation matrices ``(nb, 3, 3)`` of the bones."""
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        return self.model.com + qb[:, :3], rxyz(qb[:, 3:])

    def fixed_dofs(self) -> np.ndarray:
        """Indices of the coordinates fixed by the supports (Rxyz coordinate constraints)."""
        out = []
        for s in self.model.supports:
            out += [6 * s.bone + a for a in s.translation] + [6 * s.bone + 3 + a for a in s.rotation]
        return np.array(sorted(out), dtype=int)

    # ----------------------------------------------------------------- joints
    def _joint_arrays(self, reps: int = 1):
        """The joints' ``parent, child, R0, r_p, r_c``, repeated ``reps`` times along the
        joints (for ``reps`` joint states at once)."""
        J = self.model.joints
        if reps == 1:
            return J.parent, J.child, J.R0, J.r_p, J.r_c
        return (np.tile(J.parent, reps), np.tile(J.child, reps), np.tile(J.R0, (reps, 1, 1)),
                np.tile(J.r_p, (reps, 1)), np.tile(J.r_c, (reps, 1)))

    def _joint_parts(self, qp, qc, reps: int = 1):
        parent, child, R0, r_p, r_c = self._joint_arrays(reps)
        pp = self.model.com[parent] + qp[:, :3]
        pc = self.model.com[child] + qc[:, :3]
        Ap, Ac = rxyz(qp[:, 3:]), rxyz(qc[:, 3:])
        R0T = np.swapaxes(R0, 1, 2)
        Mp = R0T @ np.swapaxes(Ap, 1, 2)
        Acrc = _mv(Ac, r_c)
        d = _mv(Mp, pc + Acrc - pp - _mv(Ap, r_p))
        theta = log_so3(Mp @ Ac @ R0)
        return pp, pc, Ap, Ac, Mp, Acrc, d, theta

    def joint_displacements(self, q: np.ndarray) -> np.ndarray:
        """``(nj, 6)`` joint displacements ``[d, theta]``."""
        qp, qc = self._split(q)
        *_, d, theta = self._joint_parts(qp, qc)
        return np.concatenate([d, theta], axis=1)

    def _split(self, q):
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        J = self.model.joints
        return qb[J.parent], qb[J.child]

    def _joint_B(self, qp, qc, reps: int = 1):
        """Joint displacements ``(n, 6)`` and their derivatives ``(n, 6, 12)`` in the joints'
        12 bone coordinates, at ``qp, qc`` (``(n, 6)``: one state of the joints, or ``reps``
        states of them one after the other, ``n = reps * n_joints``)."""
        pp, pc, Ap, Ac, Mp, Acrc, d, theta = self._joint_parts(qp, qc, reps)
        R0 = self._joint_arrays(reps)[2]
        Gp, Gc = rxyz_G(qp[:, 3:]), rxyz_G(qc[:, 3:])
        n = len(qp)
        B = np.zeros((n, 6, 12), dtype=np.result_type(qp, qc, float))
        B[:, :3, 0:3] = -Mp
        B[:, :3, 3:6] = Mp @ skew(pc + Acrc - pp) @ Gp
        B[:, :3, 6:9] = Mp
        B[:, :3, 9:12] = -Mp @ skew(Acrc) @ Gc
        Jt = jr_inv(theta) @ np.swapaxes(R0, 1, 2) @ np.swapaxes(Ac, 1, 2)
        B[:, 3:, 3:6] = -Jt @ Gp
        B[:, 3:, 9:12] = Jt @ Gc
        return np.concatenate([d, theta], axis=1), B

    def joints_energy(self, q, k=None) -> float:
        k = self.model.k if k is None else k
        return float(np.sum(self.model.joint_law.energy(self.joint_displacements(q), k)))

    def joints_force(self, q, k=None) -> np.ndarray:
        """``(6 nb,)`` ``dE_joints/dq``."""
        k = self.model.k if k is None else k
        qp, qc = self._split(q)
        u, B = self._joint_B(qp, qc)
        w = self.model.joint_law.wrench(u, k)
        Qe = np.einsum("nai,na->ni", B, w)
        return np.bincount(self.jdofs.ravel(), weights=Qe.ravel(), minlength=self.nbd)

    def joints_element_matrices(self, q, k=None) -> np.ndarray:
        """``(nj, 12, 12)`` exact joint Hessians in the joint's 12 bone coordinates."""
        k = self.model.k if k is None else k
        qp, qc = self._split(q)
        u, B = self._joint_B(qp, qc)
        law = self.model.joint_law
        w = law.wrench(u, k)
        H = law.tangent(u, k)
        Ke = np.einsum("nai,nab,nbj->nij", B, H, B)
        # the derivative of B^T w along each of the 12 coordinates by the complex step, the
        # 12 perturbed states of every joint in one evaluation
        nj = len(qp)
        qi = np.tile(np.concatenate([qp, qc], axis=1).astype(complex), (12, 1, 1))  # (12, nj, 12)
        qi[np.arange(12), :, np.arange(12)] += 1j * H_CS
        qi = qi.reshape(12 * nj, 12)
        _, Bc = self._joint_B(qi[:, :6], qi[:, 6:], reps=12)
        Ke += np.einsum("knai,na->nik", Bc.reshape(12, nj, 6, 12), w).imag / H_CS
        return Ke

    def joints_stiffness(self, q, k=None) -> sp.csr_matrix:
        """``(6 nb, 6 nb)`` sparse joint tangent ``d2E_joints/dq2``."""
        Ke = self.joints_element_matrices(q, k)
        rows = np.repeat(self.jdofs, 12, axis=1).ravel()
        cols = np.tile(self.jdofs, (1, 12)).ravel()
        return sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(self.nbd, self.nbd))

    def joints_force_dk(self, q, k=None) -> np.ndarray:
        """``(nj, 12, 6)``: ``d (joint force in its 12 coordinates) / d k[j, c]``."""
        k = self.model.k if k is None else k
        qp, qc = self._split(q)
        u, B = self._joint_B(qp, qc)
        D = self.model.joint_law.wrench_dk(u, k)
        return np.einsum("nai,nac->nic", B, D)

    def joints_force_dparams(self, q, names: list[str], k=None) -> np.ndarray:
        """``(nj, 12, len(names))``: ``d (joint force in its 12 coordinates) / d theta`` for
        the joint law's own parameters ``names`` (from its ``wrench_dparams``)."""
        k = self.model.k if k is None else k
        law = self.model.joint_law
        qp, qc = self._split(q)
        u, B = self._joint_B(qp, qc)
        W = law.wrench_dparams(u, k)
        cols = [list(law.parameters).index(n) for n in names]
        return np.einsum("nai,nap->nip", B, W[:, :, cols])

    # ------------------------------------------------------------ bone loads
    def _load_gen(self, ang):
        """Angular part ``G^T ((A r) x F)`` of the generalized load, for angles ``(m, 3)``."""
        Ar = _mv(rxyz(ang), self.load_r)
        return np.einsum("nji,nj->ni", rxyz_G(ang), np.cross(Ar, self.load_f))

    def bone_load_force(self, q) -> np.ndarray:
        """``(6 nb,)`` generalized dead load on the bones."""
        out = np.zeros(self.nbd)
        if not len(self.load_bone):
            return out
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        ang = qb[self.load_bone, 3:]
        for a in range(3):
            np.add.at(out, 6 * self.load_bone + a, self.load_f[:, a])
        g = self._load_gen(ang)
        for a in range(3):
            np.add.at(out, 6 * self.load_bone + 3 + a, g[:, a])
        return out

    def external_force(self, q, loads) -> np.ndarray:
        """``(ndof,)`` generalized force of other dead loads ``loads`` (a
        :class:`~exutorso.mechanics.loads.Loads`: points on bones and skin node forces) at ``q``;
        the parameter derivatives of a load scenario (``loads_dparams``) go through here."""
        out = np.zeros(self.ndof)
        bone = np.asarray(loads.bone, dtype=int)
        if len(bone):
            f = np.asarray(loads.bone_force, float)
            r = np.asarray(loads.bone_point, float) - self.model.com[bone]
            ang = np.asarray(q)[: self.nbd].reshape(self.nb, 6)[bone, 3:]
            g = np.einsum("nji,nj->ni", rxyz_G(ang), np.cross(_mv(rxyz(ang), r), f))
            for a in range(3):
                np.add.at(out, 6 * bone + a, f[:, a])
                np.add.at(out, 6 * bone + 3 + a, g[:, a])
        if loads.node_force is not None:
            if self.model.tissue is None:
                raise ValueError("external_force: node forces on a model without tissue")
            out += self._reduce(np.asarray(loads.node_force, float), q)
        return out

    def bone_load_stiffness(self, q) -> sp.csr_matrix:
        """``(6 nb, 6 nb)`` load stiffness ``-d(bone load)/dq`` (angle blocks only)."""
        if not len(self.load_bone):
            return sp.csr_matrix((self.nbd, self.nbd))
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        ang = qb[self.load_bone, 3:].astype(complex)
        blocks = np.zeros((len(self.load_bone), 3, 3))
        for i in range(3):
            a = ang.copy()
            a[:, i] += 1j * H_CS
            blocks[:, :, i] = -self._load_gen(a).imag / H_CS
        base = 6 * self.load_bone + 3
        rows = (base[:, None, None] + np.arange(3)[None, :, None] + 0 * np.arange(3)[None, None, :]).ravel()
        cols = (base[:, None, None] + 0 * np.arange(3)[None, :, None] + np.arange(3)[None, None, :]).ravel()
        return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(self.nbd, self.nbd))

    def bone_load_potential(self, q) -> float:
        if not len(self.load_bone):
            return 0.0
        p, A = self.bone_pose(q)
        x = p[self.load_bone] + _mv(A[self.load_bone], self.load_r)
        return float(-np.sum(self.load_f * x))

    # ----------------------------------------------------------------- tissue
    def _setup_tissue(self, tis):
        nn = len(tis.mesh.nodes)
        self.nn = nn
        self.t_free = tis.free
        self.t_att = tis.attached
        self.t_bone = tis.attached_bone
        self.t_r = tis.attached_local
        na = len(self.t_att)
        # T pattern: free node rows (identity), attached rows (3 x 6 blocks)
        fr = (3 * self.t_free[:, None] + np.arange(3)).ravel()
        fc = (self.nbd + 3 * np.arange(self.nf)[:, None] + np.arange(3)).ravel()
        ar = np.repeat(3 * self.t_att[:, None] + np.arange(3), 6, axis=1).reshape(na, 3, 6)
        ac = np.broadcast_to((6 * self.t_bone[:, None] + np.arange(6))[:, None, :], (na, 3, 6))
        self._T_rows = np.concatenate([fr, ar.ravel()])
        self._T_cols = np.concatenate([fc, ac.ravel()])
        self._T_nfree = len(fr)
        ext = self.model.loads.node_force
        self.node_f = np.zeros((nn, 3)) if ext is None else np.asarray(ext, float)

    def tissue_positions(self, q) -> np.ndarray:
        """``(n_nodes, 3)`` current tissue node positions."""
        tis = self.model.tissue
        x = np.array(tis.mesh.nodes, dtype=float)
        x[self.t_free] += np.asarray(q)[self.nbd : self.nbd + 3 * self.nf].reshape(self.nf, 3)
        p, A = self.bone_pose(q)
        x[self.t_att] = p[self.t_bone] + _mv(A[self.t_bone], self.t_r)
        return x

    def attachment_maps(self, q) -> np.ndarray:
        """``(n_att, 3, 6)`` ``dx/dq_bone`` of the attached tissue nodes: ``[I, -[A r]_x G]``."""
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        ang = qb[self.t_bone, 3:]
        Ar = _mv(rxyz(ang), self.t_r)
        blk = np.zeros((len(self.t_att), 3, 6))
        blk[:, :, :3] = np.eye(3)
        blk[:, :, 3:] = -skew(Ar) @ rxyz_G(ang)
        return blk

    def _T(self, q) -> sp.csr_matrix:
        data = np.concatenate([np.ones(self._T_nfree), self.attachment_maps(q).ravel()])
        return sp.csr_matrix((data, (self._T_rows, self._T_cols)), shape=(3 * self.nn, self.ndof))

    def _reduce(self, f_nodes, q) -> np.ndarray:
        """Generalized force ``T^T f`` for nodal forces ``(n_nodes, 3)``."""
        out = np.zeros(self.ndof)
        out[self.nbd : self.nbd + 3 * self.nf] = f_nodes[self.t_free].ravel()
        fa = f_nodes[self.t_att]
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        ang = qb[self.t_bone, 3:]
        Ar = _mv(rxyz(ang), self.t_r)
        mom = np.einsum("nji,nj->ni", rxyz_G(ang), np.cross(Ar, fa))
        for a in range(3):
            out[a : self.nbd : 6] += np.bincount(self.t_bone, fa[:, a], minlength=self.nb)
            out[3 + a : self.nbd : 6] += np.bincount(self.t_bone, mom[:, a], minlength=self.nb)
        return out

    def _tissue_geometric(self, f_nodes, q) -> sp.csr_matrix:
        """``d(T^T f)/dq`` at fixed ``f``: the bones' angle blocks."""
        fa = f_nodes[self.t_att]
        qb = np.asarray(q)[: self.nbd].reshape(self.nb, 6)
        ang = qb[:, 3:].astype(complex)
        blocks = np.zeros((self.nb, 3, 3))
        for i in range(3):
            a = ang.copy()
            a[:, i] += 1j * H_CS
            ab = a[self.t_bone]
            Ar = _mv(rxyz(ab), self.t_r)
            mom = np.einsum("nji,nj->ni", rxyz_G(ab), np.cross(Ar, fa))
            for c in range(3):
                blocks[:, c, i] = np.bincount(self.t_bone, mom[:, c].imag, minlength=self.nb) / H_CS
        base = 6 * np.arange(self.nb) + 3
        rows = np.repeat(base[:, None] + np.arange(3), 3, axis=1).ravel()
        cols = np.tile(base[:, None] + np.arange(3), (1, 3)).ravel()
        return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(self.ndof, self.ndof))

    def tissue_energy(self, q, mu=None, lam=None) -> float:
        m = self.model
        return float(m.tissue.elements.energy(self.tissue_positions(q), m.mu if mu is None else mu,
                                              m.lam if lam is None else lam))

    def tissue_force(self, q, mu=None, lam=None) -> np.ndarray:
        """``(ndof,)`` ``dE_tissue/dq``."""
        m = self.model
        f = m.tissue.elements.forces(self.tissue_positions(q), m.mu if mu is None else mu, m.lam if lam is None else lam)
        return self._reduce(f, q)

    def tissue_stiffness(self, q, mu=None, lam=None) -> sp.csr_matrix:
        """``(ndof, ndof)`` exact tangent of the tissue energy in ``q``."""
        m = self.model
        mu = m.mu if mu is None else mu
        lam = m.lam if lam is None else lam
        x = self.tissue_positions(q)
        Kx = m.tissue.elements.stiffness(x, mu, lam)
        f = m.tissue.elements.forces(x, mu, lam)
        T = self._T(q)
        return (T.T @ Kx @ T + self._tissue_geometric(f, q)).tocsr()

    def tissue_force_dparams(self, q) -> tuple[np.ndarray, np.ndarray]:
        """``d(dE_tissue/dq)/dmu`` and ``/dlambda``, each ``(ndof,)``."""
        m = self.model
        fm, fl = m.tissue.elements.forces_dparams(self.tissue_positions(q), m.mu, m.lam)
        return self._reduce(fm, q), self._reduce(fl, q)

    def node_load_force(self, q) -> np.ndarray:
        """``(ndof,)`` generalized dead load on tissue nodes."""
        if self.model.tissue is None:
            return np.zeros(self.ndof)
        return self._reduce(self.node_f, q)

    def node_load_stiffness(self, q) -> sp.csr_matrix:
        return -self._tissue_geometric(self.node_f, q)

    # ----------------------------------------------------------------- totals
    def _pad(self, v):
        if len(v) == self.ndof:
            return v
        out = np.zeros(self.ndof)
        out[: len(v)] = v
        return out

    def energy(self, q) -> float:
        """Total potential: joints + tissue - work of the dead loads [J]."""
        e = self.joints_energy(q) + self.bone_load_potential(q)
        if self.model.tissue is not None:
            x = self.tissue_positions(q)
            e += self.tissue_energy(q) - float(np.sum(self.node_f * x))
        if self.contact is not None:
            e += self.contact_energy(q, 1.0)
        return e

    def potential(self, q, t: float = 1.0, scale: bool = False):
        """Total potential at load factor ``t`` (dead loads scaled by ``t``, the contact brace
        put on to ``t``) [J]; its gradient is Exudyn's negative residual. ``scale = True``
        returns ``(potential, sum of the magnitudes of its terms)``, the size of its rounding
        errors relative to machine precision."""
        parts = [self.joints_energy(q), t * self.bone_load_potential(q)]
        if self.model.tissue is not None:
            x = self.tissue_positions(q)
            parts += [self.tissue_energy(q), -t * float(np.sum(self.node_f * x))]
        if self.contact is not None:
            C = self.contact
            parts += list(C.pair_energy(self.pair_points(q), t))
            parts += list(np.real(self._link_gen(self.brace_coordinates(q).ravel(), t, terms=True)))
        e = float(np.sum(parts))
        return (e, float(np.sum(np.abs(parts)))) if scale else e

    def gradient(self, q) -> np.ndarray:
        """``(ndof,)`` ``d(potential)/dq = f_int - f_ext``; zero at equilibrium."""
        g = self._pad(self.joints_force(q) - self.bone_load_force(q))
        if self.model.tissue is not None:
            g = g + self.tissue_force(q) - self.node_load_force(q)
        if self.contact is not None:
            g = g + self.contact_force(q, 1.0)
        return g

    def hessian(self, q, t: float = 1.0) -> sp.csr_matrix:
        """``(ndof, ndof)`` exact tangent of the potential (symmetric), with the dead loads
        scaled by the load factor ``t``."""
        Kb = (self.joints_stiffness(q) + t * self.bone_load_stiffness(q)).tocoo()
        K = sp.csr_matrix((Kb.data, (Kb.row, Kb.col)), shape=(self.ndof, self.ndof))
        if self.model.tissue is not None:
            K = K + self.tissue_stiffness(q) + t * self.node_load_stiffness(q)
        if self.contact is not None:
            K = K + self.contact_stiffness(q, t)
        return K.tocsr()

    # ---------------------------------------------------------------- contact
    def _setup_contact(self, C):
        """Brace halves: 6 Rxyz coordinates each after the tissue nodes; contact pairs act
        on (free skin node, half): 9 local coordinates."""
        if self.model.tissue is None:
            raise ValueError("a contact brace needs the soft tissue (tissue.enabled = true)")
        self.brace0 = self.ndof
        self.ndof += 12
        fidx = np.full(len(self.model.tissue.mesh.nodes), -1, dtype=np.int64)
        fidx[self.t_free] = np.arange(self.nf)
        fn = fidx[C.pair_node]
        if np.any(fn < 0):
            raise ValueError("contact brace: a skin node in contact is attached to a bone; skin nodes must be free")
        self.c_dofs = np.concatenate([self.nbd + 3 * fn[:, None] + np.arange(3),
                                      self.brace0 + 6 * C.pair_half[:, None] + np.arange(6)], axis=1)  # (P, 9)

    def brace_coordinates(self, q) -> np.ndarray:
        """``(2, 6)`` Rxyz coordinates of the brace halves."""
        return np.asarray(q)[self.brace0 : self.brace0 + 12].reshape(2, 6)

    def brace_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Reference points ``(2, 3)`` and rotations ``(2, 3, 3)`` of the brace halves."""
        qb = self.brace_coordinates(q)
        return self.contact.c0 + qb[:, :3], rxyz(qb[:, 3:])

    def _pair_local(self, q) -> np.ndarray:
        """``(P, 9)`` local coordinates of the contact pairs (node position, brace coordinates)."""
        C = self.contact
        X = self.model.tissue.mesh.nodes[C.pair_node]
        ql = np.asarray(q)[self.c_dofs]
        return np.concatenate([X + ql[:, :3], ql[:, 3:]], axis=1)

    def _pair_gen_subset(self, loc, s, idx):
        """:meth:`_pair_gen` of the pairs ``idx`` only."""
        C = self.contact
        sub = _PairView(C, idx)
        return self._pair_gen(loc, s, sub)

    def _pair_gen(self, loc, s, C=None):
        """``(P, 9)`` gradient of the pair energies in their local coordinates (complex-step safe)."""
        C = self.contact if C is None else C
        x, qb = loc[:, :3], loc[:, 3:]
        p = C.c0[C.pair_half] + qb[:, :3]
        A, G = rxyz(qb[:, 3:]), rxyz_G(qb[:, 3:])
        r = x - p
        y = np.einsum("nji,nj->ni", A, r) + C.c0[C.pair_half]
        Ag = _mv(A, C.pair_gradient(y, s))
        return np.concatenate([Ag, -Ag, np.einsum("nji,nj->ni", G, np.cross(Ag, r))], axis=1)

    def pair_points(self, q) -> np.ndarray:
        """``(P, 3)`` brace-frame coordinates ``y`` of the contact pairs."""
        C = self.contact
        loc = self._pair_local(q)
        p = C.c0[C.pair_half] + loc[:, 3:6]
        A = rxyz(loc[:, 6:])
        return np.einsum("nji,nj->ni", A, loc[:, :3] - p) + C.c0[C.pair_half]

    def _link_gen(self, qb, s, terms: bool = False):
        """Energy and ``(12,)`` gradient of the hinge, strap and positioning links in the
        brace coordinates ``qb (12,)`` (complex-step safe)."""
        C = self.contact
        L = C.links
        qb = qb.reshape(2, 6)
        A, G = rxyz(qb[:, 3:]), rxyz_G(qb[:, 3:])
        def point(body, X):
            b = np.maximum(body, 0)
            r = _mv(A[b], X - C.c0[b])
            x = C.c0[b] + qb[b, :3] + r
            return np.where((body >= 0)[:, None], x, X + 0 * r), r
        xa, ra = point(L.body_a, L.X_a)
        xb, rb = point(L.body_b, L.X_b)
        W, f = L.energy_and_force(xa - xb, s)
        if terms:
            return W
        g = np.zeros((2, 6), dtype=f.dtype)
        for body, rr, sign in ((L.body_a, ra, 1.0), (L.body_b, rb, -1.0)):
            for h in (0, 1):
                m = body == h
                if m.any():
                    g[h, :3] += sign * f[m].sum(axis=0)
                    g[h, 3:] += sign * G[h].T @ np.cross(rr[m], f[m]).sum(axis=0)
        return W.sum(), g.ravel()

    def contact_energy(self, q, s: float = 1.0) -> float:
        """Energy of the contact pairs and the brace links [J]."""
        C = self.contact
        return float(C.pair_energy(self.pair_points(q), s).sum() + np.real(self._link_gen(self.brace_coordinates(q).ravel(), s)[0]))

    def contact_force(self, q, s: float = 1.0) -> np.ndarray:
        """``(ndof,)`` gradient of the contact and link energy."""
        out = np.zeros(self.ndof)
        ge = self._pair_gen(self._pair_local(q), s)
        out += np.bincount(self.c_dofs.ravel(), weights=ge.ravel(), minlength=self.ndof)
        out[self.brace0 : self.brace0 + 12] += self._link_gen(self.brace_coordinates(q).ravel(), s)[1]
        return out

    def contact_element_matrices(self, q, s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Exact Hessians (complex step): ``(P, 9, 9)`` of the pairs, ``(12, 12)`` of the links."""
        loc = self._pair_local(q)
        # an open pair without friction (psi <= 0, threshold 0) has no energy near its state:
        # its Hessian is exactly zero
        C = self.contact
        psi, _ = C.level_set(self.pair_points(q), s)
        on = np.flatnonzero((psi > 0) | (C.threshold > 0))
        Ke = np.zeros((len(loc), 9, 9))
        lc = loc[on].astype(complex)
        for i in range(9):
            li = lc.copy()
            li[:, i] += 1j * H_CS
            Ke[on, :, i] = self._pair_gen_subset(li, s, on).imag / H_CS
        qb = self.brace_coordinates(q).ravel().astype(complex)
        Kl = np.empty((12, 12))
        for i in range(12):
            qi = qb.copy()
            qi[i] += 1j * H_CS
            Kl[:, i] = self._link_gen(qi, s)[1].imag / H_CS
        return Ke, Kl

    def normal_total(self, q, s: float = 1.0) -> tuple[float, np.ndarray]:
        """The total normal force of the contact pairs ``sum_i N_i`` [N] and its gradient
        ``(ndof,)`` in the coordinates (complex step in each pair's 9 local coordinates): the
        force target's equation and its row of the bordered Newton system."""
        C = self.contact
        loc = self._pair_local(q)
        half = C.pair_half

        def pair_N(lc, idx):
            h = half[idx]
            p = C.c0[h] + lc[:, 3:6]
            y = np.einsum("nji,nj->ni", rxyz(lc[:, 6:]), lc[:, :3] - p) + C.c0[h]
            return C.pair_normal_forces(y, s, idx)

        N = pair_N(loc, np.arange(len(loc)))
        dN = np.zeros((len(loc), 9))
        on = np.flatnonzero(N > 0)
        lc = loc[on].astype(complex)
        for i in range(9):
            li = lc.copy()
            li[:, i] += 1j * H_CS
            dN[on, i] = pair_N(li, on).imag / H_CS
        grad = np.bincount(self.c_dofs.ravel(), weights=dN.ravel(), minlength=self.ndof)
        return float(N.sum()), grad

    def strap_gradient(self, q, s: float = 1.0) -> np.ndarray:
        """``(ndof,)`` derivative of :meth:`contact_force` in the strap tension (per newton of
        the strap tension, each strap at its share): the strap forces are linear in it."""
        L = self.contact.links
        held = L.value.copy()
        qb = self.brace_coordinates(q).ravel()
        try:
            L.value = L.tensions(1.0)
            g1 = self._link_gen(qb, s)[1]
            L.value = L.tensions(0.0)
            g0 = self._link_gen(qb, s)[1]
        finally:
            L.value = held
        out = np.zeros(self.ndof)
        out[self.brace0 : self.brace0 + 12] = g1 - g0
        return out

    def contact_element_matrices_frozen(self, q, s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`contact_element_matrices` of the Tresca problem frozen at ``q`` (friction
        thresholds ``mu N`` and tangent planes held, :meth:`BraceContact.freeze`): symmetric,
        the Hessian of the line search's merit. With Coulomb friction it is the matrix whose
        inertia the stability checks count and the preconditioner of the Newton steps."""
        with self.contact.frozen_merit(self.pair_points(q), s):
            return self.contact_element_matrices(q, s)

    def contact_entries(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the contact tangent's entries (in :meth:`contact_element_matrices` order)."""
        d = self.c_dofs
        bd = self.brace0 + np.arange(12)
        rows = np.concatenate([np.repeat(d, 9, axis=1).ravel(), np.repeat(bd, 12)])
        cols = np.concatenate([np.tile(d, (1, 9)).ravel(), np.tile(bd, 12)])
        return rows, cols

    def contact_stiffness(self, q, s: float = 1.0) -> sp.csr_matrix:
        """``(ndof, ndof)`` exact tangent of the contact and link energy."""
        Ke, Kl = self.contact_element_matrices(q, s)
        rows, cols = self.contact_entries()
        return sp.csr_matrix((np.concatenate([Ke.ravel(), Kl.ravel()]), (rows, cols)), shape=(self.ndof, self.ndof))


class _PairView:
    """The contact pairs ``idx`` of a :class:`exutorso.mechanics.contact.BraceContact`, with the
    attributes :meth:`RxyzAssembly._pair_gen` uses."""

    def __init__(self, C, idx):
        self.C, self.idx = C, idx
        self.c0 = C.c0
        self.pair_half = C.pair_half[idx]

    def pair_gradient(self, y, s):
        return self.C.pair_gradient(y, s, self.idx)
