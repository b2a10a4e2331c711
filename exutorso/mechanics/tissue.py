r"""Soft tissue as linear (Tet4) or quadratic (Tet10) tetrahedra, total Lagrangian,
engine-agnostic. The Tet4 element set is described here; :class:`Tet10Elements` (end of
the module, ``tissue.element = "tet10"``) has the same interface, with 10 nodes per
element and a 4-point Gauss rule.

A tet with rest nodes ``X_0..X_3`` [m] and current nodes ``x_0..x_3`` [m] has the
constant deformation gradient::

    Dm = [X_1 - X_0, X_2 - X_0, X_3 - X_0]      (3x3, columns)   rest edge matrix
    Ds = [x_1 - x_0, x_2 - x_0, x_3 - x_0]                        current edge matrix
    F  = Ds Dm^-1 = sum_a x_a (x) G_a,          G_a = dN_a/dX    (shape-function gradients)

with ``G_{1..3} = rows of Dm^-1`` and ``G_0 = -(G_1 + G_2 + G_3)``, and the rest volume
``V = det(Dm)/6``. For a material with energy density ``Psi(F)`` [J/m^3] (a
:class:`exutorso.contracts.TissueMaterial`) the element energy, internal nodal forces
and stiffness are (one-point integration is exact for Tet4)::

    E_e     = V Psi(F)                                                   [J]
    f_{a,i} = dE_e/dx_{a,i}              = V P_iJ G_aJ                   [N]
    K_{ai,bk} = d2E_e/dx_{a,i} dx_{b,k}  = V G_aJ C_iJkL G_bL            [N/m]

where ``P = dPsi/dF`` and ``C = dP/dF``. Parameter sensitivities of the forces use
``dP/dmu`` and ``dP/dlam`` the same way. Global degrees of freedom are ordered
``3*node + axis``.

**Orientation.** A tet whose node order gives ``det(Dm) < 0`` is, by default, reordered
(nodes 1 and 2 swapped, which changes nothing physical); the indices of the reordered
tets are in :attr:`TetElements.flipped` and :attr:`TetElements.tets` holds the
connectivity actually used. With ``orient="raise"`` such a tet is an error instead.
Degenerate tets (``|V| <= 1e-12 * l_max^3``, ``l_max`` the element's longest edge) are
always an error naming the element.

**Inverted deformed elements.** ``energy``, ``forces``, ``stiffness`` and
``forces_dparams`` raise :class:`InvertedElementError` (a :class:`ValueError`) listing
the elements with ``det F <= 0``, so that a Newton solver can catch it and shorten the
step.

**Assembly.** The CSR pattern of the ``(3n, 3n)`` stiffness and a scatter map from the
``(n_tets, 12, 12)`` element matrices into its ``data`` array are built once in
``__init__``; each call to :meth:`TetElements.stiffness` only computes element matrices
and sums them with :func:`numpy.bincount`. Element matrices are symmetrised before the
sum, so the assembled matrix is exactly symmetric.

**Performance.** Materials are called once per evaluation, batched over all tets;
the element matrices are two batched matrix products of the material tangent with the
shape-function gradients (no Python loop over elements). Measured on the 2-core
development machine (Kuhn-split box meshes, Neo-Hookean): ~20k tets, forces 11 ms and
stiffness 0.11 s; ~105k tets, forces 75 ms and stiffness 0.6 s (pattern build in
``__init__`` 0.7 s, once).
"""

from __future__ import annotations

import numpy as np

from ..geometry.tetmesh import (  # noqa: F401  (the tet10 numbering, shape functions and Gauss rule)
    TET10_EDGES, TET10_QUAD_POINTS, TET10_QUAD_WEIGHTS, tet10_connectivity, tet10_jacobians,
    tet10_scaled_jacobians, tet10_shape)
import scipy.sparse as sp

__all__ = ["InvertedElementError", "TetElements", "Tet10Elements", "element_pattern", "tet10_connectivity",
           "tet10_shape"]

_DEGENERATE_REL = 1e-12


#: Elements per block in :meth:`TetElements.element_stiffness`.
ELEMENT_BLOCK = 2048


class InvertedElementError(ValueError):
    """A deformed configuration has elements with ``det F <= 0``.

    Attributes
    ----------
    elements : (k,) int - indices of the offending tets (into :attr:`TetElements.tets`).
    min_J : float - the smallest ``det F`` found.
    """

    def __init__(self, elements: np.ndarray, min_J: float, n_tets: int):
        self.elements = np.asarray(elements)
        self.min_J = float(min_J)
        shown = ", ".join(str(int(e)) for e in self.elements[:10])
        more = " ..." if self.elements.size > 10 else ""
        super().__init__(
            f"{self.elements.size} of {n_tets} tet(s) inverted or collapsed (det F <= 0, "
            f"min det F = {self.min_J:.6g}); element index(es): {shown}{more}. "
            "Reduce the load step or check the boundary conditions."
        )


def _det3(A: np.ndarray) -> np.ndarray:
    """Determinant of ``A : (..., 3, 3)`` by cofactors, ``(...)``."""
    return (
        A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
        + A[..., 0, 1] * (A[..., 1, 2] * A[..., 2, 0] - A[..., 1, 0] * A[..., 2, 2])
        + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0])
    )


def _inv3(A: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Inverse of ``A : (..., 3, 3)`` given its determinant, by cofactors."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    r = 1.0 / det
    inv = np.empty(A.shape)
    inv[..., 0, 0] = (e * i - f * h) * r
    inv[..., 0, 1] = (c * h - b * i) * r
    inv[..., 0, 2] = (b * f - c * e) * r
    inv[..., 1, 0] = (f * g - d * i) * r
    inv[..., 1, 1] = (a * i - c * g) * r
    inv[..., 1, 2] = (c * d - a * f) * r
    inv[..., 2, 0] = (d * h - e * g) * r
    inv[..., 2, 1] = (b * g - a * h) * r
    inv[..., 2, 2] = (a * e - b * d) * r
    return inv


def element_pattern(elements: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """CSR pattern of a ``(3n, 3n)`` element-assembled matrix and the scatter map of the
    element matrices into its ``data``.

    ``elements : (m, k) int`` node indices of ``m`` elements with ``k`` nodes each. The
    node-level pattern (unique node pairs sharing an element) is built first; each node
    pair is a dense 3x3 block, so within dof row ``3r + i`` the columns of node row ``r``
    appear in order, each expanded to ``3c, 3c+1, 3c+2``. Returns ``(indptr, indices,
    nnz, scatter)`` with ``scatter : (m * 3k * 3k,)`` the data position of element entry
    ``Ke[e, 3a + i, 3b + c]`` in C order.
    """
    n, t = n_nodes, elements
    m, k = t.shape
    rows = np.repeat(t, k, axis=1).ravel()             # (m*k*k,) node a
    cols = np.tile(t, (1, k)).ravel()                  # node b
    key = rows * n + cols
    uniq, inv = np.unique(key, return_inverse=True)
    r = uniq // n
    c = uniq % n
    nptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(r, minlength=n), out=nptr[1:])
    deg = np.diff(nptr)                                # node-row lengths
    pos = np.arange(uniq.size) - nptr[r]               # position of pair in node row
    # dof row 3r+i starts at 9*nptr[r] + 3*i*deg[r]; block (r, c) at +3*pos, + k
    i3 = np.arange(3)
    indptr = np.empty(3 * n + 1, dtype=np.intp)
    indptr[:-1] = (9 * nptr[:-1, None] + 3 * i3[None, :] * deg[:, None]).ravel()
    indptr[-1] = 9 * uniq.size
    indices = np.empty(9 * uniq.size, dtype=np.intp)
    # entries of pair p, component (i, k) sit at base[p] + 3*i*deg[r] + k
    base = 9 * nptr[r] + 3 * pos
    off = 3 * i3[:, None] * deg[r][:, None, None] + i3[None, :]      # (pairs, 3i, 3k)
    indices[(base[:, None, None] + off).ravel()] = np.repeat(3 * c, 9) + np.tile(i3, 3 * uniq.size)
    # element scatter: Ke[e, a, i, b, k] -> data[base[inv] + 3*i*deg[r] + k]
    pair = inv.reshape(m, k, k)                        # [e, a, b]
    scatter = (
        base[pair][:, :, None, :, None]
        + 3 * i3[None, None, :, None, None] * deg[t][:, :, None, None, None]
        + i3[None, None, None, None, :]
    )
    return indptr, indices, int(9 * uniq.size), scatter.reshape(-1)


class _ElementSet:
    """What both element sets share: the position check, the assembly of element vectors
    (``self.dofs``) and of element matrices (``self.element_stiffness`` into the pattern of
    :func:`element_pattern`)."""

    def _check_x(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_nodes, 3):
            raise ValueError(f"x must have shape ({self.n_nodes}, 3), got {x.shape}")
        return x

    def _assemble_vector(self, fe: np.ndarray) -> np.ndarray:
        """Sum element vectors ``(n_tets, k, 3)`` into ``(n_nodes, 3)``."""
        out = np.bincount(self.dofs.ravel(), weights=fe.reshape(-1), minlength=3 * self.n_nodes)
        return out.reshape(self.n_nodes, 3)

    def stiffness(self, x: np.ndarray, mu: float, lam: float) -> sp.csr_matrix:
        """``(3n, 3n)`` tangent stiffness ``d2E/dx2`` [N/m] as CSR, dof order ``3*node + axis``, symmetric.

        The pattern is fixed (all node pairs sharing a tet, each a dense 3x3 block);
        entries may be numerically zero. The matrix owns fresh ``data`` but shares its
        ``indices``/``indptr`` arrays with every other call (do not modify them in place).
        """
        Ke = self.element_stiffness(x, mu, lam)
        data = np.bincount(self._scatter, weights=Ke.reshape(-1), minlength=self._nnz)
        N = 3 * self.n_nodes
        K = sp.csr_matrix((data, self._indices, self._indptr), shape=(N, N))
        K.has_sorted_indices = True
        return K


class TetElements(_ElementSet):
    """A set of linear tetrahedra sharing one hyperelastic material.

    Parameters
    ----------
    X : (n_nodes, 3) float - rest positions [m].
    tets : (n_tets, 4) int - node indices of each tet (any orientation, see ``orient``).
    material : TissueMaterial - e.g. ``exutorso_plugins.materials.neo_hookean.NeoHookean()``.
    orient : {"flip", "raise"} - what to do with a negatively oriented tet: reorder its
        nodes (default; indices recorded in :attr:`flipped`) or raise ``ValueError``.

    Attributes
    ----------
    n_nodes, n_tets : int
    X : (n_nodes, 3) float - rest positions [m].
    tets : (n_tets, 4) int - connectivity as used (positively oriented).
    flipped : (k,) int - indices of the input tets whose nodes 1 and 2 were swapped.
    rest_volumes : (n_tets,) float - rest volume of each tet [m^3], all > 0.
    volume : float - total rest volume [m^3].
    Dm_inv : (n_tets, 3, 3) float - inverse rest edge matrices [1/m].
    grad_N : (n_tets, 4, 3) float - shape-function gradients ``dN_a/dX`` [1/m].
    dofs : (n_tets, 12) int - global dofs ``3*node + axis`` of each tet.
    """

    def __init__(self, X: np.ndarray, tets: np.ndarray, material, *, orient: str = "flip"):
        X = np.asarray(X, dtype=float)
        tets = np.asarray(tets)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"X must have shape (n_nodes, 3), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError(f"X has non-finite coordinates at node(s) {np.flatnonzero(~np.isfinite(X).all(1))[:10].tolist()}")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] == 0:
            raise ValueError(f"tets must have shape (n_tets, 4) with n_tets >= 1, got {tets.shape}")
        if not np.issubdtype(tets.dtype, np.integer):
            raise ValueError(f"tets must be integer node indices, got dtype {tets.dtype}")
        if orient not in ("flip", "raise"):
            raise ValueError(f"orient must be 'flip' or 'raise', got {orient!r}")
        n_nodes = X.shape[0]
        bad = np.flatnonzero((tets < 0).any(1) | (tets >= n_nodes).any(1))
        if bad.size:
            raise ValueError(
                f"tet {int(bad[0])} has node index out of range [0, {n_nodes}): {tets[bad[0]].tolist()}"
                f" ({bad.size} such tet(s))"
            )
        tets = tets.astype(np.intp, copy=True)

        Dm = np.stack([X[tets[:, c]] - X[tets[:, 0]] for c in (1, 2, 3)], axis=-1)
        det = _det3(Dm)
        edges = X[tets[:, [1, 2, 3, 2, 3, 3]]] - X[tets[:, [0, 0, 0, 1, 1, 2]]]
        lmax = np.sqrt(np.max(np.einsum("nej,nej->ne", edges, edges), axis=1))
        degenerate = np.flatnonzero(np.abs(det) / 6.0 <= _DEGENERATE_REL * lmax**3)
        if degenerate.size:
            e = int(degenerate[0])
            raise ValueError(
                f"tet {e} (nodes {tets[e].tolist()}) is degenerate: volume {det[e] / 6.0:.3e} m^3 "
                f"with longest edge {lmax[e]:.3e} m ({degenerate.size} degenerate tet(s): "
                f"{degenerate[:10].tolist()}{' ...' if degenerate.size > 10 else ''})"
            )
        negative = np.flatnonzero(det < 0.0)
        if negative.size and orient == "raise":
            e = int(negative[0])
            raise ValueError(
                f"tet {e} (nodes {tets[e].tolist()}) is inverted: signed volume {det[e] / 6.0:.3e} m^3 "
                f"({negative.size} inverted tet(s): {negative[:10].tolist()}"
                f"{' ...' if negative.size > 10 else ''}); use orient='flip' to reorder them"
            )
        if negative.size:
            tets[negative] = tets[negative][:, [0, 2, 1, 3]]
            Dm[negative] = Dm[negative][:, :, [1, 0, 2]]
            det[negative] = -det[negative]

        self.material = material
        self.X = X
        self.tets = tets
        self.flipped = negative
        self.n_nodes = int(n_nodes)
        self.n_tets = int(tets.shape[0])
        self.rest_volumes = det / 6.0
        self.volume = float(self.rest_volumes.sum())
        self.Dm_inv = _inv3(Dm, det)
        G = np.empty((self.n_tets, 4, 3))
        G[:, 1:, :] = self.Dm_inv
        G[:, 0, :] = -self.Dm_inv.sum(axis=1)
        self.grad_N = G
        self._VG = self.rest_volumes[:, None, None] * G
        self._GT = np.ascontiguousarray(np.swapaxes(G, 1, 2))
        self.dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(self.n_tets, 12)
        self._build_pattern()

    # ------------------------------------------------------------------ pattern
    def _build_pattern(self) -> None:
        """CSR pattern of the (3n, 3n) stiffness and the element -> data scatter map
        (:func:`element_pattern`)."""
        self._indptr, self._indices, self._nnz, self._scatter = element_pattern(self.tets, self.n_nodes)

    # ------------------------------------------------------------------ kinematics
    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """``(n_tets, 3, 3)`` deformation gradient ``F = dx/dX`` [-] at positions ``x : (n_nodes, 3)`` [m]."""
        x = self._check_x(x)
        return np.swapaxes(x[self.tets], 1, 2) @ self.grad_N           # F_iJ = x_ai G_aJ

    def _F_checked(self, x: np.ndarray) -> np.ndarray:
        F = self.deformation_gradient(x)
        J = _det3(F)
        bad = ~(J > 0.0)
        if np.any(bad):
            raise InvertedElementError(np.flatnonzero(bad), np.nanmin(J), self.n_tets)
        return F

    def principal_stretches(self, x: np.ndarray) -> np.ndarray:
        """``(n_tets, 3)`` principal stretches (singular values of ``F``), ascending [-]."""
        F = self.deformation_gradient(x)
        return np.linalg.svd(F, compute_uv=False)[:, ::-1]

    # ------------------------------------------------------------------ energy and derivatives
    def energy(self, x: np.ndarray, mu: float, lam: float) -> float:
        """Total strain energy ``sum_e V_e Psi(F_e)`` [J] at ``x : (n_nodes, 3)`` [m]; ``mu``, ``lam`` [Pa]."""
        F = self._F_checked(x)
        return float(self.rest_volumes @ self.material.energy_density(F, mu, lam))

    def forces(self, x: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(n_nodes, 3)`` internal nodal forces ``dE/dx`` [N] (the residual sign: ``f_int - f_ext = 0``)."""
        F = self._F_checked(x)
        P = self.material.stress(F, mu, lam)
        return self._assemble_vector(self._VG @ np.swapaxes(P, 1, 2))   # V G_aJ P_iJ

    def forces_dparams(self, x: np.ndarray, mu: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """``(d forces/d mu, d forces/d lam)``, each ``(n_nodes, 3)`` [N/Pa]."""
        F = self._F_checked(x)
        dP_dmu, dP_dlam = self.material.stress_dparams(F, mu, lam)
        return (
            self._assemble_vector(self._VG @ np.swapaxes(dP_dmu, 1, 2)),
            self._assemble_vector(self._VG @ np.swapaxes(dP_dlam, 1, 2)),
        )

    def element_stiffness(self, x: np.ndarray, mu: float, lam: float, out: np.ndarray | None = None) -> np.ndarray:
        """``(n_tets, 12, 12)`` element stiffness matrices ``V G_aJ C_iJkL G_bL`` [N/m], local dof ``3a + i``.

        The material's closed form (its optional ``element_stiffness``, e.g. Neo-Hookean)
        when it has one; otherwise built from its ``tangent`` ``(n_tets, 3, 3, 3, 3)`` by two batched
        matrix products (first over ``J``, then over ``L``; measured faster than one
        optimised ``einsum``), then symmetrised so that ``Ke == Ke^T`` exactly. The
        elements are processed in blocks of :data:`ELEMENT_BLOCK` so that the
        intermediates stay in the CPU caches (measured 2x faster at 100k tets than whole
        arrays). ``out``: an ``(n_tets, 12, 12)`` float array to write into (reused
        buffers save the page faults of fresh large arrays).
        """
        F = self._F_checked(x)
        n = self.n_tets
        if out is None:
            out = np.empty((n, 12, 12))
        elif out.shape != (n, 12, 12) or out.dtype != np.float64:
            raise ValueError(f"out must be a float64 array of shape ({n}, 12, 12), got {out.dtype} {out.shape}")
        closed_form = getattr(self.material, "element_stiffness", None)
        for s in range(0, n, ELEMENT_BLOCK):
            e = slice(s, min(n, s + ELEMENT_BLOCK))
            m = e.stop - e.start
            if closed_form is not None:
                out[e] = closed_form(F[e], self.grad_N[e], self.rest_volumes[e], mu, lam)
                continue
            C = self.material.tangent(F[e], mu, lam)                        # (m, i, J, k, L)
            Ct = C.transpose(0, 2, 1, 3, 4).reshape(m, 3, 27)               # (m, J, ikL)
            A = (self._VG[e] @ Ct).reshape(m, 36, 3)                        # (m, aik, L)
            B = A @ self._GT[e]                                             # (m, aik, b)
            Ke = B.reshape(m, 4, 3, 3, 4).transpose(0, 1, 2, 4, 3).reshape(m, 12, 12)
            o = out[e]
            np.add(Ke, np.swapaxes(Ke, 1, 2), out=o)
            o *= 0.5
        return out


# ---------------------------------------------------------------------------------------------
# quadratic tetrahedra
# ---------------------------------------------------------------------------------------------

class Tet10Elements(_ElementSet):
    r"""Quadratic (10-node) isoparametric tetrahedra, sharing one hyperelastic material.

    Nodes ``0..3`` are the corners and ``4..9`` the mid-edge nodes of the edges
    :data:`TET10_EDGES`, at the edge midpoints (straight-sided) or moved onto a curved
    surface (:func:`exutorso.geometry.tetmesh.quadratic_mesh` with the skin). The rest
    geometry is interpolated like the displacement: with the natural coordinates ``xi``
    of the element, ``J_q = dX/dxi`` at Gauss point ``q``, ``dN_a/dX = dN_a/dxi J_q^-1``
    and the point's volume ``w_q det J_q / 6`` (for a straight-sided element ``det J = 6 V``
    and the gradients are those of the linear tet combined by the barycentric
    derivatives). ``F = sum_a x_a (x) dN_a/dX``; energy, forces and stiffness are
    integrated with the 4-point Gauss rule (degree 2: exact for the linear-elastic
    stiffness of a straight-sided element, whose integrand is quadratic)::

        E_e       = sum_q V_q Psi(F_q)                      V_q = w_q det J_q / 6
        f_{a,i}   = sum_q V_q P_iJ(F_q) dN_aJ(q)
        K_{ai,bk} = sum_q V_q dN_aJ(q) C_iJkL(F_q) dN_bL(q)

    with ``P`` and ``C`` from the material's ``stress`` and ``tangent``. The interface is
    that of :class:`TetElements` (``n_tets`` counts elements, ``tets`` is ``(m, 10)``,
    element matrices are ``(m, 30, 30)``, local dof ``3a + i``); deformation gradients
    and principal stretches are per quadrature point, ``(m, 4, ...)``. An element with
    ``det F <= 0`` at any quadrature point raises :class:`InvertedElementError`.

    Parameters
    ----------
    X : (n_nodes, 3) float - rest positions [m], mid-edge nodes included; an element whose
        ``det J`` is not positive at its nodes, centroid and Gauss points is refused.
    tets : (m, 10) int - connectivity; a negatively oriented element is reordered
        (corners 1 and 2 and the matching mid-edge nodes swapped, indices in
        :attr:`flipped`) or, with ``orient="raise"``, refused.
    material : TissueMaterial.
    """

    n_element_nodes = 10

    def __init__(self, X: np.ndarray, tets: np.ndarray, material, *, orient: str = "flip"):
        X = np.asarray(X, dtype=float)
        tets = np.asarray(tets)
        if tets.ndim != 2 or tets.shape[1] != 10 or tets.shape[0] == 0:
            raise ValueError(f"tets must have shape (n_tets, 10) with n_tets >= 1, got {tets.shape}")
        if not np.issubdtype(tets.dtype, np.integer):
            raise ValueError(f"tets must be integer node indices, got dtype {tets.dtype}")
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"X must have shape (n_nodes, 3), got {X.shape}")
        bad = np.flatnonzero((tets < 0).any(1) | (tets >= X.shape[0]).any(1))
        if bad.size:
            raise ValueError(f"tet {int(bad[0])} has node index out of range [0, {X.shape[0]}): "
                             f"{tets[bad[0]].tolist()} ({bad.size} such tet(s))")
        # the corner tets carry the orientation, volume and degeneracy checks
        lin = TetElements(X, tets[:, :4], material, orient=orient)
        tets = tets.astype(np.intp, copy=True)
        if lin.flipped.size:
            tets[lin.flipped] = tets[lin.flipped][:, [0, 2, 1, 3, 6, 5, 4, 7, 9, 8]]
        # isoparametric rest geometry: J_q = dX/dxi at each Gauss point (constant, 6 V, for
        # straight-sided elements); the element must have det J > 0 at its nodes and points
        J, dNdxi = tet10_jacobians(X, tets, TET10_QUAD_POINTS)                   # (m, q, 3, 3), (q, 10, 3)
        detJ = np.linalg.det(J)
        sj = tet10_scaled_jacobians(X, tets)
        bad = np.flatnonzero(sj.min(axis=1) <= 0.0)
        if bad.size:
            e = int(bad[0])
            raise ValueError(f"tet {e} (nodes {tets[e].tolist()}): curved element with a non-positive Jacobian "
                             f"(scaled det J down to {sj[e].min():.3g} at its nodes and Gauss points); move its "
                             f"mid-edge nodes towards the edge midpoints ({bad.size} such tet(s))")
        self.material = material
        self.X = X
        self.tets = tets
        self.flipped = lin.flipped
        self.n_nodes = int(X.shape[0])
        self.n_tets = int(tets.shape[0])
        #: smallest scaled Jacobian det J / (6 V_corner) of each element (1 when straight-sided)
        self.scaled_jacobian = sj.min(axis=1)
        self.corner_grad = lin.grad_N                                         # (m, 4, 3)
        G = np.einsum("qaK,mqKJ->mqaJ", dNdxi, np.linalg.inv(J))             # dN_a/dX_J, (m, q, 10, 3)
        self.grad_N = G
        wV = detJ / 6.0 * TET10_QUAD_WEIGHTS[None, :]                         # (m, q)
        self.quad_volumes = wV
        self.rest_volumes = wV.sum(axis=1)
        self.volume = float(self.rest_volumes.sum())
        self._wVG = wV[:, :, None, None] * G
        self.dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(self.n_tets, 30)
        self._closed_form = getattr(material, "element_stiffness", None)
        # the closed form sums the quadrature points itself (see exutorso.contracts.TissueMaterial)
        self._closed_form_sums = self._closed_form is not None and bool(
            getattr(material, "element_stiffness_quadrature", False))
        self._indptr, self._indices, self._nnz, self._scatter = element_pattern(self.tets, self.n_nodes)

    # ------------------------------------------------------------------ kinematics
    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """``(n_tets, 4, 3, 3)`` deformation gradient at the quadrature points [-]."""
        x = self._check_x(x)
        return np.swapaxes(x[self.tets], 1, 2)[:, None] @ self.grad_N          # F_iJ = x_ai G_aJ

    def _F_checked(self, x: np.ndarray) -> np.ndarray:
        F = self.deformation_gradient(x)
        J = _det3(F)
        bad = ~(J > 0.0)
        if np.any(bad):
            raise InvertedElementError(np.flatnonzero(bad.any(axis=1)), np.nanmin(J), self.n_tets)
        return F

    def principal_stretches(self, x: np.ndarray) -> np.ndarray:
        """``(n_tets * 4, 3)`` principal stretches at the quadrature points, ascending [-]."""
        F = self.deformation_gradient(x).reshape(-1, 3, 3)
        return np.linalg.svd(F, compute_uv=False)[:, ::-1]

    # ------------------------------------------------------------------ energy and derivatives
    def energy(self, x: np.ndarray, mu: float, lam: float) -> float:
        """Total strain energy ``sum_e V_e sum_q w_q Psi(F_eq)`` [J]."""
        F = self._F_checked(x)
        return float(np.sum(self.quad_volumes * self.material.energy_density(F, mu, lam)))

    def _nodal(self, P: np.ndarray) -> np.ndarray:
        """Element vectors ``sum_q wV dN_aJ P_iJ`` of stresses ``(m, q, 3, 3)``, assembled."""
        return self._assemble_vector((self._wVG @ np.swapaxes(P, -1, -2)).sum(axis=1))

    def forces(self, x: np.ndarray, mu: float, lam: float) -> np.ndarray:
        """``(n_nodes, 3)`` internal nodal forces ``dE/dx`` [N]."""
        F = self._F_checked(x)
        return self._nodal(self.material.stress(F, mu, lam))

    def forces_dparams(self, x: np.ndarray, mu: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """``(d forces/d mu, d forces/d lam)``, each ``(n_nodes, 3)`` [N/Pa]."""
        F = self._F_checked(x)
        dP_dmu, dP_dlam = self.material.stress_dparams(F, mu, lam)
        return self._nodal(dP_dmu), self._nodal(dP_dlam)

    def element_stiffness(self, x: np.ndarray, mu: float, lam: float, out: np.ndarray | None = None) -> np.ndarray:
        """``(n_tets, 30, 30)`` element stiffness matrices [N/m], local dof ``3a + i``, symmetric.

        Per quadrature point ``wV dN_aJ C_iJkL dN_bL``: the material's closed form (its
        optional ``element_stiffness``, called with the quadrature axis when the material
        sets ``element_stiffness_quadrature`` and sums the points itself, else with the
        quadrature points as elements of 10 nodes) when it has one, otherwise its ``tangent`` contracted with the gradients
        by two batched matrix products (as in :meth:`TetElements.element_stiffness`); the
        points are summed and the result symmetrised. Blocks of :data:`ELEMENT_BLOCK` / 4
        elements keep the intermediates small.
        """
        F = self._F_checked(x)
        n = self.n_tets
        if out is None:
            out = np.empty((n, 30, 30))
        elif out.shape != (n, 30, 30) or out.dtype != np.float64:
            raise ValueError(f"out must be a float64 array of shape ({n}, 30, 30), got {out.dtype} {out.shape}")
        nq = TET10_QUAD_WEIGHTS.size
        blk = max(1, ELEMENT_BLOCK // nq)
        for s in range(0, n, blk):
            e = slice(s, min(n, s + blk))
            m = e.stop - e.start
            Fq = F[e].reshape(m * nq, 3, 3)
            Gq = self.grad_N[e].reshape(m * nq, 10, 3)
            if self._closed_form_sums:
                Ke = self._closed_form(F[e], self.grad_N[e], self.quad_volumes[e], mu, lam)  # summed over q
            elif self._closed_form is not None:
                Ke = self._closed_form(Fq, Gq, self.quad_volumes[e].reshape(-1), mu, lam)
                Ke = Ke.reshape(m, nq, 30, 30).sum(axis=1)
            else:
                C = self.material.tangent(Fq, mu, lam)                                # (mq, i, J, k, L)
                Ct = C.transpose(0, 2, 1, 3, 4).reshape(m * nq, 3, 27)                 # (mq, J, ikL)
                A = (self._wVG[e].reshape(m * nq, 10, 3) @ Ct).reshape(m * nq, 90, 3)  # (mq, aik, L)
                B = A @ np.swapaxes(Gq, 1, 2)                                          # (mq, aik, b)
                Ke = B.reshape(m, nq, 10, 3, 3, 10).sum(axis=1).transpose(0, 1, 2, 4, 3).reshape(m, 30, 30)
            o = out[e]
            np.add(Ke, np.swapaxes(Ke, 1, 2), out=o)
            o *= 0.5
        return out
