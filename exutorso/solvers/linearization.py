"""Linearization of an equilibrium for implicit sensitivities, in Rxyz coordinates.

At an equilibrium ``g(x, xi) = dPi/dx = f_int - f_ext = 0`` on the free coordinates
(supports eliminate the fixed ones, which is the same as the KKT system of the linear
coordinate constraints), the implicit function theorem gives

    dx/dxi = -K^-1 dg/dxi,      K = d2Pi/dx2 = -(df/dx)

and the features follow with ``S = dz/dx dx/dxi`` (docs/theory.md, "Sensitivities"). An engine
backend provides the three pieces in its own coordinates as a :class:`Linearization`;
:mod:`exutorso.analysis.sensitivity` combines them with one factorisation of ``K``.

Parameter derivatives are analytic: every joint energy is linear in its stiffness and
the Neo-Hookean energy is linear in ``mu`` and ``lambda``, so each column of ``dg/dxi``
is the part of the internal force that its parameter scales, assembled by the same code
as the force itself. A load scenario's own parameters (``load.<name>``) enter as
``-d(f_ext)/dxi``: the scenario's ``loads_dparams`` (dead loads, exact) mapped to the
engine's coordinates like the loads themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..mechanics.assembly import RxyzAssembly
from ..mechanics.free_tangent import FreeTangent
from ..mechanics.params import LOAD_PREFIX, Parameterisation
from ..mechanics.rotations import rxyz, rxyz_G, skew


@dataclass
class Linearization:
    """The pieces of ``S = -Z K^-1 G`` on the free coordinates.

    K    : (n_free, n_free) sparse symmetric tangent of the potential
    G    : (n_free, p) dense ``dg/dxi`` (gradient of the potential w.r.t. the ratios)
    Z    : (3 n_corners, n_free) sparse ``dz/dx``, row ``3 i + a`` for corner i, axis a
    free : (n_free,) indices of the free coordinates in the engine's coordinate vector
    """

    K: sp.csr_matrix
    G: np.ndarray
    Z: sp.csr_matrix
    free: np.ndarray


def current_ratios(model, par: Parameterisation) -> np.ndarray:
    """``(p,)`` current value of each parameter ratio of ``par`` in the model's case."""
    given = model.case.data["params"] if model.case is not None else {}
    return np.array([float(given.get(n, 1.0)) for n in par.names])


def dgradient_dparams(model, asm: RxyzAssembly, q: np.ndarray, par: Parameterisation) -> np.ndarray:
    """``(ndof, p)`` ``d(f_int)/dxi`` at ``q``: joint part from ``wrench_dk``, tissue part
    from the material's ``dP/dmu``, ``dP/dlambda``. ``dk/dxi = k / xi`` for the joint
    components a ratio multiplies (the stiffness is a product of ratios and defaults)."""
    xi = current_ratios(model, par)
    D = asm.joints_force_dk(q)  # (nj, 12, 6)
    # scale: dk[j,c]/dxi_p = k[j,c] / xi_p for members of p
    Bc = par.B.tocoo()
    G = np.zeros((asm.ndof, par.n))
    if Bc.nnz:
        j, c, p = Bc.row // 6, Bc.row % 6, Bc.col
        vals = D[j, :, c] * (model.k[j, c] / xi[p])[:, None]  # (nnz, 12)
        rows = asm.jdofs[j]  # (nnz, 12)
        np.add.at(G, (rows.ravel(), np.repeat(p, 12)), vals.ravel())
    if par.law:
        add_law_columns(model, G, par, xi, asm.jdofs, lambda names: asm.joints_force_dparams(q, names))
    if par.region:
        x = asm.tissue_positions(q)
        add_region_columns(model, G, par, xi, lambda f: asm._reduce(f, q), x)
    if par.load:
        add_load_columns(model, G, par, xi, lambda loads: asm.external_force(q, loads))
    if model.tissue is not None and np.any(par.T):
        fm, fl = asm.tissue_force_dparams(q)
        for t, (f, val) in enumerate(((fm, model.mu), (fl, model.lam))):
            for p in np.flatnonzero(par.T[t]):
                G[:, p] += f * (val / xi[p])
    return G


def add_law_columns(model, G: np.ndarray, par: Parameterisation, xi: np.ndarray, jdofs: np.ndarray,
                    force_dparams) -> None:
    """Add the columns of the joint law's own parameters to ``G`` (in place).

    ``force_dparams(names) -> (nj, 12, len(names))`` is the engine's joint force derivative
    by the parameters (its joint Jacobian applied to the law's ``wrench_dparams``); the
    ratio ``xi`` multiplies the value ``theta``, so ``dtheta/dxi = theta / xi``.
    """
    cols = sorted(par.law)
    names = [par.law[p] for p in cols]
    F = force_dparams(names)  # (nj, 12, m)
    values = model.joint_law.param_values()
    for i, p in enumerate(cols):
        np.add.at(G[:, p], jdofs.ravel(), (F[:, :, i] * (values[names[i]] / xi[p])).ravel())


def add_region_columns(model, G: np.ndarray, par: Parameterisation, xi: np.ndarray, reduce, x: np.ndarray) -> None:
    """Add the columns of tissue-region Lame ratios ``mu.<r>``, ``lambda.<r>`` to ``G`` (in place).

    ``reduce(f)`` maps nodal forces ``(n_nodes, 3)`` to the engine's coordinates; the ratio
    multiplies the region's scale ``s``, so ``ds/dxi = s / xi``.
    """
    el = model.tissue.elements
    for p, (r, which) in par.region.items():
        reg = el.regions[el.region_names.index(r)]
        s = reg.s_mu if which == "mu" else reg.s_lam
        G[:, p] += reduce(el.forces_dscale(x, model.mu, model.lam, r, which)) * (s / xi[p])


def add_load_columns(model, G: np.ndarray, par: Parameterisation, xi: np.ndarray, external_force) -> None:
    """Add the columns of the load scenario's own parameters ``load.<name>`` to ``G`` (in place).

    ``external_force(loads) -> (ndof,)`` is the engine's generalized force of dead loads (a
    :class:`~exutorso.mechanics.loads.Loads`) at the equilibrium. The scenario's
    ``loads_dparams`` gives ``d(loads)/dtheta``; the ratio multiplies the value ``theta``, so
    ``dtheta/dxi = theta / xi``, and ``g = f_int - f_ext`` gives the minus sign.
    """
    scen = model.load_scenario_now()
    if scen is None or model.load_context is None:
        raise ValueError(f"sensitivities: {[LOAD_PREFIX + n for n in par.load.values()]} are load parameters, "
                         "but the model keeps no load scenario (build it with exutorso.build)")
    cols = sorted(par.load)
    names = [par.load[p] for p in cols]
    dloads = scen.loads_dparams(model.load_context, names)
    if len(dloads) != len(names):
        raise ValueError(f"load scenario {type(scen).name!r}: loads_dparams gave {len(dloads)} derivatives for "
                         f"the {len(names)} parameters {names}")
    values = scen.param_values()
    for p, name, dL in zip(cols, names, dloads):
        G[:, p] -= external_force(dL) * (values[name] / xi[p])


def feature_jacobian(model, asm: RxyzAssembly, q: np.ndarray) -> sp.csr_matrix:
    """``(3 n_corners, ndof)`` ``dz/dq`` of the OBB corners (rigid with their bones)."""
    F = model.features
    qb = np.asarray(q)[: asm.nbd].reshape(asm.nb, 6)
    b = F.bone_index
    ang = qb[b, 3:]
    Ar = np.einsum("nij,nj->ni", rxyz(ang), F.local)
    blk = np.zeros((len(b), 3, 6))
    blk[:, :, :3] = np.eye(3)
    blk[:, :, 3:] = -skew(Ar) @ rxyz_G(ang)
    rows = np.repeat((3 * np.arange(len(b))[:, None] + np.arange(3))[:, :, None], 6, axis=2)
    cols = np.broadcast_to((6 * b[:, None] + np.arange(6))[:, None, :], rows.shape)
    return sp.csr_matrix((blk.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * len(b), asm.ndof))


def rxyz_linearization(model, q: np.ndarray, par: Parameterisation, tangent=None,
                       K: sp.csr_matrix | None = None) -> Linearization:
    """The linearization of an equilibrium ``q`` in Rxyz coordinates. ``tangent``: a
    :class:`~exutorso.mechanics.free_tangent.FreeTangent` of this model to reuse (else one is built);
    ``K``: its matrix at ``(q, 1)`` when already assembled (by the equilibrium's stability check)."""
    asm = tangent.asm if tangent is not None else RxyzAssembly(model)
    if tangent is None:
        tangent = FreeTangent(asm)
    free = tangent.free
    if K is None:
        K = tangent(q, 1.0)
    if asm.contact is not None:
        # a contact brace is held where it is (sensitivity.brace = "in_contact"): its coordinates
        # are fixed, the contact pairs keep their stiffness on the skin nodes
        keep = free < asm.brace0
        free = free[keep]
        K = K[keep][:, keep].tocsr()
    G = dgradient_dparams(model, asm, q, par)[free]
    Z = feature_jacobian(model, asm, q)[:, free].tocsr()
    return Linearization(K=K, G=G, Z=Z, free=free)
