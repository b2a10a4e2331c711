"""Krylov solves for the Newton steps and the sensitivity solves, preconditioned with a
factorisation (:mod:`exutorso.solvers.linalg`) of a nearby or a single-precision matrix:
conjugate gradients for a symmetric ``K`` (:func:`pcg`; many right-hand sides at once,
:func:`pcg_block`), right-preconditioned GMRES for a non-symmetric one (:func:`gmres`, the
consistent tangent of Coulomb friction). Each returns ``None`` or a not-converged flag
instead of raising, so that the caller can fall back to a direct solve.

This module does not import Exudyn.
"""

from __future__ import annotations

from typing import Callable

import numpy as np


def pcg(K, b: np.ndarray, precondition: Callable[[np.ndarray], np.ndarray], eta: float,
        maxit: int) -> tuple[np.ndarray | None, int]:
    """Preconditioned conjugate gradients for ``K x = b`` (``K`` symmetric, sparse or
    anything with ``@``), ``precondition(r) ~ K^-1 r`` (e.g. the ``solve`` of a
    factorisation of a nearby or a single-precision ``K``), from ``x0 = 0`` to
    ``|K x - b| <= eta |b|`` (the recursively updated residual) in at most ``maxit``
    iterations. Returns ``(x, iterations)``; ``x`` is ``None`` when it does not get
    there, or when it meets non-positive curvature ``p^T K p <= 0`` (``K``, or the
    preconditioner, is then not positive definite)."""
    b = np.asarray(b, dtype=float)
    x = np.zeros_like(b)
    tol = eta * _norm(b)
    if tol == 0.0:
        return (x, 0) if not np.any(b) else (None, 0)
    r = b.copy()
    z = precondition(r)
    p = z.copy()
    rz = _dot(r, z)
    for k in range(1, maxit + 1):
        Kp = K @ p
        pKp = _dot(p, Kp)
        if not (pKp > 0.0 and rz > 0.0):
            return None, k
        a = rz / pKp
        x += a * p
        r -= a * Kp
        if _norm(r) <= tol:
            return x, k
        z = precondition(r)
        rz, rz_old = _dot(r, z), rz
        p *= rz / rz_old
        p += z
    return None, maxit


def gmres(K, b: np.ndarray, precondition: Callable[[np.ndarray], np.ndarray], eta: float,
          maxit: int) -> tuple[np.ndarray | None, int]:
    """Right-preconditioned GMRES (modified Gram-Schmidt, Givens rotations, no restart) for
    ``K x = b`` with a *non-symmetric* ``K`` (the consistent tangent of Coulomb friction),
    ``precondition(r) ~ K^-1 r`` (e.g. the symmetric factorisation of a nearby tangent:
    PARDISO's symmetric modes read the upper triangle), from ``x0 = 0`` to ``|K x - b| <=
    eta |b|`` (right preconditioning: the residual monitored is the true one, in exact
    arithmetic) in at most ``maxit`` iterations. Returns ``(x, iterations)``; ``x`` is
    ``None`` when it does not get there. The same contract as :func:`pcg`."""
    b = np.asarray(b, dtype=float)
    beta = _norm(b)
    if beta == 0.0:
        return np.zeros_like(b), 0
    n = len(b)
    V = np.empty((maxit + 1, n))
    Z = np.empty((maxit, n))
    H = np.zeros((maxit + 1, maxit))
    cs, sn = np.zeros(maxit), np.zeros(maxit)
    g = np.zeros(maxit + 1)
    g[0] = beta
    V[0] = b / beta
    for k in range(maxit):
        Z[k] = precondition(V[k])
        w = K @ Z[k]
        for j in range(k + 1):
            H[j, k] = _dot(w, V[j])
            w -= H[j, k] * V[j]
        H[k + 1, k] = _norm(w)
        breakdown = not H[k + 1, k] > 1e-300
        if not breakdown:
            V[k + 1] = w / H[k + 1, k]
        for j in range(k):
            hj = cs[j] * H[j, k] + sn[j] * H[j + 1, k]
            H[j + 1, k] = -sn[j] * H[j, k] + cs[j] * H[j + 1, k]
            H[j, k] = hj
        d = float(np.hypot(H[k, k], H[k + 1, k]))
        if d == 0.0:
            return None, k + 1
        cs[k], sn[k] = H[k, k] / d, H[k + 1, k] / d
        H[k, k], H[k + 1, k] = d, 0.0
        g[k + 1] = -sn[k] * g[k]
        g[k] = cs[k] * g[k]
        if abs(g[k + 1]) <= eta * beta or breakdown:
            y = np.zeros(k + 1)
            for i in range(k, -1, -1):  # back substitution
                y[i] = (g[i] - H[i, i + 1 : k + 1] @ y[i + 1 :]) / H[i, i]
            x = y @ Z[: k + 1]
            return (x, k + 1) if np.all(np.isfinite(x)) else (None, k + 1)
    return None, maxit


def _dot(u: np.ndarray, v: np.ndarray) -> float:
    """``u . v`` of two vectors without BLAS: a threaded BLAS (OpenBLAS, numpy's) keeps its
    threads spinning for a while after each call, and on 2 cores they then take the core
    that PARDISO's next parallel solve or factorisation needs (measured in PCG at 213k tets:
    57 ms per iteration with ``u @ v``, 35 ms without, when PARDISO solves in parallel)."""
    return float(np.einsum("i,i->", u, v))


def _norm(u: np.ndarray) -> float:
    return float(np.sqrt(_dot(u, u)))


def pcg_block(K, B: np.ndarray, precondition: Callable[[np.ndarray], np.ndarray], eta: float,
              maxit: int, predict_limit: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Conjugate gradients for ``K X = B`` with many right-hand sides at once: ``B``
    ``(n, m)``, one independent PCG per column (its own step lengths), the products
    ``K @ P`` and the preconditioner applications ``precondition(R)`` (``(n, k)`` ->
    ``(n, k)``, e.g. a factorisation's multi-right-hand-side ``solve``) done on all the
    columns still running at once. Each column stops at ``|K x - b| <= eta |b|`` (``eta`` a
    number or one per column; the
    recursively updated residual), on non-positive curvature, or after ``maxit``
    iterations. With ``predict_limit``, all columns stop after the second iteration when
    the mean residual reduction per iteration so far predicts more than ``predict_limit``
    iterations for one of them (the preconditioner is too poor to be worth keeping; the
    rule counts iterations, not seconds, so the result is reproducible).
    Returns ``(X, converged, iterations)``: ``X`` ``(n, m)``, ``converged``
    ``(m,)`` bool (columns that did not converge hold their last iterate), and the
    number of block iterations."""
    B = np.asarray(B, dtype=float)
    if B.ndim != 2:
        raise ValueError(f"linalg.pcg_block: B must be (n, m), got shape {B.shape}")
    n, m = B.shape
    X = np.zeros_like(B)
    tol = np.broadcast_to(np.asarray(eta, dtype=float), (m,)) * np.linalg.norm(B, axis=0)
    done = tol == 0.0
    ok = done & ~np.any(B, axis=0)
    act = np.flatnonzero(~done)
    if len(act) == 0:
        return X, ok, 0
    R = B[:, act].copy()
    r0 = np.linalg.norm(R, axis=0)
    Z = np.asarray(precondition(R)).reshape(R.shape)
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    it = 0
    for it in range(1, maxit + 1):
        KP = np.asarray(K @ P)
        pKp = np.einsum("ij,ij->j", P, KP)
        good = (pKp > 0.0) & (rz > 0.0)
        a = np.where(good, rz / np.where(good, pKp, 1.0), 0.0)
        X[:, act] += a * P
        R -= a * KP
        rn = np.linalg.norm(R, axis=0)
        conv = good & (rn <= tol[act])
        ok[act[conv]] = True
        keep = good & ~conv
        if not keep.any():
            return X, ok, it
        act, R, P, rz, r0 = act[keep], R[:, keep], P[:, keep], rz[keep], r0[keep]
        if predict_limit is not None and it == 2:
            rate = np.sqrt(rn[keep] / r0)  # mean reduction per iteration
            need = np.where(rate < 1.0, 2 + np.log(tol[act] / rn[keep]) / np.log(np.maximum(rate, 1e-300)), np.inf)
            if np.max(need) > predict_limit:
                return X, ok, it
        Z = np.asarray(precondition(np.ascontiguousarray(R))).reshape(R.shape)
        rz_new = np.einsum("ij,ij->j", R, Z)
        P = Z + (rz_new / rz) * P
        rz = rz_new
    return X, ok, it
