"""The free-coordinate tangent of a :class:`~exutorso.mechanics.assembly.RxyzAssembly`,
assembled directly into one fixed sparse pattern (:class:`FreeTangent`): what the Newton
loop factorises every iteration and the sensitivity solves reuse. It equals
``RxyzAssembly.hessian(q, t)[free][:, free]`` to rounding (``tests/integration/test_free_tangent.py``),
from the assembly's element matrices, without its sparse products.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class FreeTangent:
    """The free-coordinate tangent ``hessian(q, t)[free][:, free]`` of a
    :class:`~exutorso.mechanics.assembly.RxyzAssembly` (``asm``), assembled directly into one
    fixed CSR pattern.

    ``RxyzAssembly.hessian`` forms ``T^T K_x T`` by two sparse products and the Newton
    loop then drops the support rows and columns by fancy indexing; both sort and copy
    millions of entries per iteration. Here the pattern of the free tangent and, for
    every contribution, the position of each of its entries in that pattern are computed
    once, so an assembly is a batched evaluation plus one ``bincount``:

    * tissue node pairs ``(r, c)`` sharing a tetrahedron (4 or 10 nodes) carry the ``3 x 3`` block
      ``K_rc`` of ``K_x``; with ``B_r = dx_r/dq`` (``I`` on a free node, the ``3 x 6``
      rigid map ``[I, -[A r]_x G]`` of its bone on an attached node) the pair adds
      ``B_r^T K_rc B_c`` (free-free ``3 x 3``, bone-free ``6 x 3``, free-bone ``3 x 6``,
      bone-bone ``6 x 6``);
    * the bone-bone part (joints, dead loads on bones, and the geometric terms of the
      tissue and skin loads) is summed densely (``6 nb`` square) and enters the pattern
      as the ``6 x 6`` blocks of the bone pairs that interact: each bone with itself,
      the joints' parent-child pairs and the pairs sharing a tetrahedron. (A dense bone
      block in the pattern makes every bone a neighbour of every other one; the
      fill-reducing ordering then does worse: measured 1.6x slower factorisations.)

    ``free`` are the coordinates not fixed by the supports. The returned matrices share
    ``indices``/``indptr`` (the same arrays on every call: linear solvers detect the
    unchanged pattern by identity) and own their ``data``.
    """

    def __init__(self, asm):
        self.asm = asm
        n, nbd = asm.ndof, asm.nbd
        self.free = np.setdiff1d(np.arange(n), asm.fixed_dofs())
        fmap = np.full(n, -1, dtype=np.int64)
        fmap[self.free] = np.arange(len(self.free))
        self.n = nf = len(self.free)
        rows, cols = [], []
        # bone pairs with a 6 x 6 block: each bone with itself (loads, geometric terms),
        # the joints' parent-child pairs and the pairs sharing a tetrahedron (added below)
        J = asm.model.joints
        nb = asm.nb
        bpairs = [np.arange(nb) * (nb + 1), J.parent * nb + J.child, J.child * nb + J.parent]
        self._tissue = asm.model.tissue is not None
        self._Ke = None  # element stiffness buffer, reused
        if self._tissue:
            tis = asm.model.tissue
            el = tis.elements
            nn = el.n_nodes
            t = el.tets
            k = t.shape[1]                                  # nodes per element (4: tet4, 10: tet10)
            self._n_el_dof = 3 * k
            key = np.repeat(t, k, axis=1).ravel() * nn + np.tile(t, (1, k)).ravel()   # (e, a, b)
            uniq, inv = np.unique(key, return_inverse=True)
            pr, pc = np.divmod(uniq, nn)
            i3 = np.arange(3)
            # element entry (e, a, i, b, k) -> pair block entry 9 p + 3 i + k
            pair = inv.reshape(-1, k, k)
            self._pair_scatter = (9 * pair[:, :, None, :, None] + 3 * i3[None, None, :, None, None]
                                  + i3[None, None, None, None, :]).ravel()
            self._n_pairs = len(uniq)
            att = np.full(nn, -1, dtype=np.int64)
            att[asm.t_att] = np.arange(len(asm.t_att))
            fidx = np.full(nn, -1, dtype=np.int64)
            fidx[asm.t_free] = np.arange(asm.nf)
            ar, ac = att[pr] >= 0, att[pc] >= 0
            self._groups = {}
            for name, m in (("ff", ~ar & ~ac), ("af", ar & ~ac), ("fa", ~ar & ac), ("aa", ar & ac)):
                p = np.flatnonzero(m)
                # dof indices of each side: (len(p), 3) for a free node, (len(p), 6) for a bone
                dr = (6 * asm.t_bone[att[pr[p]]][:, None] + np.arange(6) if name[0] == "a"
                      else nbd + 3 * fidx[pr[p]][:, None] + i3)
                dc = (6 * asm.t_bone[att[pc[p]]][:, None] + np.arange(6) if name[1] == "a"
                      else nbd + 3 * fidx[pc[p]][:, None] + i3)
                self._groups[name] = (p, att[pr[p]], att[pc[p]])
                if name == "aa":  # summed into the dense bone block first
                    self._aa_index = (dr[:, :, None] * nbd + dc[:, None, :]).ravel()
                    bpairs.append(asm.t_bone[att[pr[p]]] * nb + asm.t_bone[att[pc[p]]])
                    continue
                rows.append(np.broadcast_to(dr[:, :, None], (len(p), dr.shape[1], dc.shape[1])).ravel())
                cols.append(np.broadcast_to(dc[:, None, :], (len(p), dr.shape[1], dc.shape[1])).ravel())
        self._contact = asm.contact is not None
        b1, b2 = np.divmod(np.unique(np.concatenate(bpairs)), nb)
        i6 = np.arange(6)
        rb = np.broadcast_to((6 * b1[:, None, None] + i6[None, :, None]), (len(b1), 6, 6)).ravel()
        cb = np.broadcast_to((6 * b2[:, None, None] + i6[None, None, :]), (len(b1), 6, 6)).ravel()
        self._bone_entries = rb * nbd + cb          # entries of the dense bone block in the pattern
        self._bone_outside = np.ones(nbd * nbd, dtype=bool)
        self._bone_outside[self._bone_entries] = False
        rows.insert(0, rb)
        cols.insert(0, cb)
        if self._contact:
            cr, cc = asm.contact_entries()
            rows.append(cr)
            cols.append(cc)
        r = fmap[np.concatenate(rows)]
        c = fmap[np.concatenate(cols)]
        keep = (r >= 0) & (c >= 0)
        key = r[keep] * nf + c[keep]
        uniq, inv = np.unique(key, return_inverse=True)
        self._keep = keep
        self._pos = inv
        self._nnz = len(uniq)
        ur, uc = np.divmod(uniq, nf)
        self.indptr = np.zeros(nf + 1, dtype=np.int32)
        np.cumsum(np.bincount(ur, minlength=nf), out=self.indptr[1:])
        self.indices = uc.astype(np.int32)

    def __call__(self, q, t: float = 1.0) -> sp.csr_matrix:
        """``(n_free, n_free)`` CSR, equal to ``asm.hessian(q, t)[free][:, free]`` to rounding."""
        asm, nbd = self.asm, self.asm.nbd
        D = (asm.joints_stiffness(q) + t * asm.bone_load_stiffness(q)).toarray()
        parts = [D.ravel()[self._bone_entries]]
        if self._tissue:
            m = asm.model
            el = m.tissue.elements
            x = asm.tissue_positions(q)
            if self._Ke is None:
                self._Ke = np.empty((el.n_tets, self._n_el_dof, self._n_el_dof))
            Ke = el.element_stiffness(x, m.mu, m.lam, out=self._Ke)
            Kp = np.bincount(self._pair_scatter, weights=Ke.ravel(), minlength=9 * self._n_pairs)
            Kp = Kp.reshape(-1, 3, 3)
            B = asm.attachment_maps(q)
            p, a, _ = self._groups["ff"]
            ff = Kp[p]
            p, a, _ = self._groups["af"]
            af = np.swapaxes(B[a], 1, 2) @ Kp[p]
            p, _, b = self._groups["fa"]
            fa = Kp[p] @ B[b]
            p, a, b = self._groups["aa"]
            aa = np.swapaxes(B[a], 1, 2) @ Kp[p] @ B[b]
            D += np.bincount(self._aa_index, weights=aa.ravel(), minlength=nbd * nbd).reshape(nbd, nbd)
            f = el.forces(x, m.mu, m.lam) - t * asm.node_f
            geo = asm._tissue_geometric(f, q).tocoo()
            np.add.at(D, (geo.row, geo.col), geo.data)
            parts = [D.ravel()[self._bone_entries], ff.ravel(), af.ravel(), fa.ravel()]
        if self._contact:
            Ke, Kl = asm.contact_element_matrices(q, t)
            parts += [Ke.ravel(), Kl.ravel()]
        if np.any(D.ravel()[self._bone_outside]):  # a coupling the pattern does not have: never dropped
            raise RuntimeError("FreeTangent: bone-bone entries outside the pattern of interacting bone pairs")
        vals = np.concatenate(parts)[self._keep]
        data = np.bincount(self._pos, weights=vals, minlength=self._nnz)
        return self._csr(data)

    def _csr(self, data) -> sp.csr_matrix:
        K = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
        K.indices, K.indptr = self.indices, self.indptr  # (scipy wraps them in views)
        K.has_sorted_indices = True
        return K

    def frozen(self, K: sp.csr_matrix, q, t: float = 1.0) -> sp.csr_matrix:
        """``K`` (this tangent at ``q``) with its Coulomb contact part replaced by the frozen
        Tresca one (:meth:`RxyzAssembly.contact_element_matrices_frozen`): symmetric. ``K``
        itself without a Coulomb contact brace."""
        C = self.asm.contact
        if not self._contact or not C.coulomb:
            return K
        Ke1, Kl1 = self.asm.contact_element_matrices(q, t)
        Ke2, Kl2 = self.asm.contact_element_matrices_frozen(q, t)
        nc = Ke1.size + Kl1.size
        if not hasattr(self, "_cpos"):
            kept_index = np.cumsum(self._keep) - 1
            tail = self._keep[-nc:]
            self._cpos = (tail, self._pos[kept_index[-nc:][tail]])
        tail, pos = self._cpos
        d = np.concatenate([(Ke2 - Ke1).ravel(), (Kl2 - Kl1).ravel()])[tail]
        return self._csr(K.data + np.bincount(pos, weights=d, minlength=self._nnz))
