"""Sparse symmetric linear solves for the Newton loop and the sensitivity solves.

One entry point, :func:`factorize`, factorises a sparse symmetric matrix ``K``
``(n, n)`` (the free-coordinate tangent of the torso; positive definite at a stable
equilibrium, possibly indefinite during Newton iterations) once and returns a
:class:`Factorization` whose ``solve(b)`` takes ``b`` of shape ``(n,)`` or ``(n, m)``
and returns ``x`` of the same shape, in the units of ``b`` divided by those of ``K``.

Solvers (``solver=`` by name, or ``"auto"``):

* ``"pardiso"``: Intel MKL PARDISO through ``pypardiso`` (optional extra ``fast``),
  upper triangle only, multithreaded: first as positive definite (``mtype=2``, a
  Cholesky ``L L^T``), and where that fails (a non-positive pivot: the matrix is not
  positive definite) in symmetric indefinite mode (``mtype=-2``, Bunch-Kaufman
  pivoting with perturbation, iterative refinement), which a :class:`Solver` then keeps;
* ``"cholmod"``: SuiteSparse CHOLMOD supernodal Cholesky through ``scikit-sparse``
  (needs the system library ``libsuitesparse-dev`` to build); positive definite only
  (a non-positive-definite matrix falls through to the next solver);
* ``"superlu"``: ``scipy.sparse.linalg.splu`` with the ``MMD_AT_PLUS_A`` ordering
  (symmetric mode): always available, the fallback;
* ``"dense"``: LAPACK LU of the dense matrix (tests and tiny systems only).

:class:`Solver` does the same for a sequence of matrices with one sparsity pattern (the
Newton tangents): the ordering and symbolic analysis are computed once and reused.

``"auto"`` tries, in the order of :data:`AUTO_ORDER` (chosen by measurement on the
torso tangents, see ``benchmarks/README.md``), every solver that is installed and uses
the first that factorises ``K`` without error. The returned object records which solver
ran, which were skipped and why (``Factorization.info``), so a missing optional package
is never a crash, only a slower run with an informative record.

This module does not import Exudyn.
"""

from __future__ import annotations

import importlib.util
import time
import warnings
from typing import Any, Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .krylov import gmres, pcg, pcg_block  # noqa: F401  (importable from here as before)

#: Order in which ``solver="auto"`` tries the solvers (fastest first, by measurement).
AUTO_ORDER: tuple[str, ...] = ("pardiso", "cholmod", "superlu")

#: Every solver name :func:`factorize` accepts (besides ``"auto"``).
SOLVERS: tuple[str, ...] = ("pardiso", "cholmod", "superlu", "dense")

#: Solver names that were removed, and what to use instead.
REMOVED: dict[str, str] = {
    "superlu_colamd": "SuperLU with the COLAMD ordering, the former default, was removed; use 'superlu' "
                      "(SuperLU with the MMD_AT_PLUS_A ordering) or 'auto'",
}

#: Factorisation precisions :class:`Solver` accepts. ``"single"`` (PARDISO only; the
#: other solvers factorise in double precision) halves the factor's memory traffic and is
#: meant for preconditioners: its solves are accurate to about ``1e-7 cond(K)``.
PRECISIONS: tuple[str, ...] = ("double", "single")

#: Names forced unavailable (tests simulate missing optional packages with this).
DISABLED: set[str] = set()

_PACKAGE = {"pardiso": "pypardiso", "cholmod": "sksparse"}


class LinalgError(RuntimeError):
    """No requested solver could factorise the matrix."""


def _check_name(name: str, auto: bool = True) -> None:
    """``ValueError`` for a solver name :func:`factorize` does not take (``auto``: ``"auto"`` is
    one it takes), saying what to use instead of a removed one."""
    if name in REMOVED:
        raise ValueError(f"linear solver {name!r}: {REMOVED[name]}")
    if name not in SOLVERS and not (auto and name == "auto"):
        raise ValueError(f"linear solver {name!r}; valid: 'auto', " + ", ".join(repr(s) for s in SOLVERS))


def why_unavailable(name: str) -> str | None:
    """``None`` if solver ``name`` can be used here, else the reason (a sentence)."""
    _check_name(name, auto=False)
    if name in DISABLED:
        return f"{name} disabled (exutorso.solvers.linalg.DISABLED)"
    pkg = _PACKAGE.get(name)
    if pkg is not None and importlib.util.find_spec(pkg) is None:
        extra = " (pip install pypardiso, where the mkl wheels exist: x86_64 Linux and 64-bit Windows, where it comes with exutorso)" if name == "pardiso" else (
            " (needs libsuitesparse-dev; pip install 'scikit-sparse<0.5')")
        return f"{name}: python package {pkg!r} not installed{extra}"
    if name == "pardiso":
        try:
            _pardiso_solver()
        except Exception as e:  # MKL runtime missing, ...
            return f"pardiso: {type(e).__name__}: {e}"
    if name == "cholmod":
        try:
            from sksparse import cholmod  # noqa: F401
        except Exception as e:
            return f"cholmod: {type(e).__name__}: {e}"
    return None


def available() -> dict[str, str | None]:
    """``{solver: None or reason it is unavailable}`` for every solver."""
    return {s: why_unavailable(s) for s in SOLVERS}


class Factorization:
    """A factorised ``K``.

    solve(b) : b ``(n,)`` or ``(n, m)`` -> x of the same shape with ``K x = b``
    solver   : name of the solver that ran
    info     : {'solver', 'requested', 'n', 'nnz', 'factorize_s', 'skipped': [[name, reason], ...],
               'inertia'}; ``inertia`` is ``{'positive', 'negative'}`` (eigenvalue counts of
               ``K``, Sylvester's law on the factor's ``D``) when the solver knows it: PARDISO
               (a Cholesky factor, or ``iparm[21]``, ``iparm[22]`` of its Bunch-Kaufman
               ``L D L^T``, when no pivot had to be perturbed; ``info['factor_type']``
               says which: ``"LL^T"`` or ``"LDL^T"``), CHOLMOD (a
               Cholesky factor exists only for a positive definite ``K``) and ``dense``
               (an LDL^T); ``None`` for SuperLU
    """

    def __init__(self, solver: str, solve: Callable[[np.ndarray], np.ndarray], n: int, info: dict[str, Any],
                 release: Callable[[], None] | None = None):
        self.solver = solver
        self._solve = solve
        self.n = n
        self.info = info
        self._release = release
        self.shape = (n, n)

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=float)
        if b.shape[0] != self.n:
            raise ValueError(f"linalg.solve: b has {b.shape[0]} rows, K is {self.n} x {self.n}")
        if b.ndim not in (1, 2):
            raise ValueError(f"linalg.solve: b must be (n,) or (n, m), got shape {b.shape}")
        if b.ndim == 2 and b.shape[1] == 0:
            return np.zeros_like(b)
        x = self._solve(np.ascontiguousarray(b) if b.ndim == 1 else np.asfortranarray(b))
        return np.asarray(x).reshape(b.shape)

    def release(self) -> None:
        """Free the solver's memory now (otherwise on garbage collection)."""
        if self._release is not None:
            self._release()
            self._release = None

    def __del__(self):
        try:
            self.release()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"Factorization({self.solver}, n={self.n}, {self.info.get('factorize_s', 0):.3g} s)"


# --------------------------------------------------------------- the solvers
#: MKL PARDISO matrix types: real symmetric positive definite (Cholesky ``L L^T``) and real
#: symmetric indefinite (Bunch-Kaufman ``L D L^T``). The positive definite one is tried first:
#: on the torso tangents (positive definite at and near a stable equilibrium) it factorises
#: 7 % faster and solves 18 % faster than the indefinite one with the same fill (one
#: single-precision factorisation / solve at 213k tets: 1.83 s / 54 ms against 1.96 s /
#: 66 ms; at the default mesh 23 ms / 1.8 ms against 28 ms / 2.2 ms), and its success is the
#: proof of positive definiteness that the stability checks need.
PARDISO_SPD, PARDISO_INDEFINITE = 2, -2


class _NotPositiveDefinite(RuntimeError):
    """PARDISO's Cholesky met a non-positive pivot (error -4 with ``mtype = 2``)."""


def _pardiso_solver(mtype: int = PARDISO_INDEFINITE):
    """A ``PyPardisoSolver(mtype)``; the MKL runtime is located once per process
    (pypardiso otherwise searches ``sys.prefix`` on every construction, ~0.1 s)."""
    import os

    # Intel OpenMP threads spin for 200 ms after each parallel region by default and then
    # steal the cores from the Python/numpy work between factorisations (measured on 2
    # cores: 10.0 s -> 5.0 s for the default-mesh equilibrium); must be set before MKL's
    # OpenMP runtime starts, an explicit user setting wins
    os.environ.setdefault("KMP_BLOCKTIME", "0")
    from pypardiso import PyPardisoSolver

    ps = PyPardisoSolver(mtype=mtype)
    if "PYPARDISO_MKL_RT" not in os.environ and getattr(ps.libmkl, "_name", None):
        os.environ["PYPARDISO_MKL_RT"] = ps.libmkl._name
    return ps


def _same_pattern(cache: dict, A: sp.csr_matrix) -> bool:
    return ("indptr" in cache and np.array_equal(cache["indptr"], A.indptr)
            and np.array_equal(cache["indices"], A.indices))


def _pardiso_call(ps, phase: int, A: sp.csr_matrix, ia: np.ndarray, ja: np.ndarray, b: np.ndarray) -> np.ndarray:
    """One call of MKL's ``pardiso`` on the handle of ``ps`` (a ``PyPardisoSolver``),
    with the 1-based ``int32`` index arrays ``ia``/``ja`` of ``A`` converted once per
    factorisation (pypardiso converts them, and compares ``A`` with the factorised
    matrix, on every solve: ~10 % of a solve on the torso tangents). ``b``: ``(n,)`` or
    ``(n, m)``; returns ``x`` of the same shape (``A.dtype``: float64, or float32 for a
    single-precision factorisation)."""
    import ctypes

    bf = np.asfortranarray(b, dtype=A.dtype)
    x = np.zeros_like(bf)
    err = ctypes.c_int32(0)
    i32 = ctypes.POINTER(ctypes.c_int32)
    one = ctypes.c_int32(1)
    ps._mkl_pardiso(
        ps.pt.ctypes.data_as(ctypes.POINTER(ps._pt_type[0])), ctypes.byref(one), ctypes.byref(one),
        ctypes.byref(ctypes.c_int32(ps.mtype)), ctypes.byref(ctypes.c_int32(phase)),
        ctypes.byref(ctypes.c_int32(A.shape[0])), A.data.ctypes.data_as(ctypes.c_void_p),
        ia.ctypes.data_as(i32), ja.ctypes.data_as(i32), ps.perm.ctypes.data_as(i32),
        ctypes.byref(ctypes.c_int32(1 if bf.ndim == 1 else bf.shape[1])), ps.iparm.ctypes.data_as(i32),
        ctypes.byref(ctypes.c_int32(int(ps.msglvl))), bf.ctypes.data_as(ctypes.c_void_p),
        x.ctypes.data_as(ctypes.c_void_p), ctypes.byref(err))
    if err.value == -4 and ps.mtype == PARDISO_SPD:
        raise _NotPositiveDefinite(f"pardiso phase {phase}: not positive definite (error -4 with mtype 2)")
    if err.value != 0:
        raise RuntimeError(f"pardiso phase {phase}: error {err.value}")
    return np.ascontiguousarray(x)


def _upper(K: sp.csr_matrix, cache: dict | None) -> sp.csr_matrix:
    """The upper triangle of ``K`` (sorted CSR). With a cache, the selection of the
    entries is kept for the next ``K`` with the same ``indices``/``indptr`` arrays (as
    :class:`exutorso.mechanics.free_tangent.FreeTangent` returns them)."""
    held = cache.get("K_arrays") if cache is not None else None
    if held is not None and held[0] is K.indices and held[1] is K.indptr:
        sel, indices, indptr = cache["upper"]
        return sp.csr_matrix((np.ascontiguousarray(K.data[sel], dtype=np.float64), indices, indptr), shape=K.shape)
    if not K.has_sorted_indices:
        K = K.sorted_indices()
    rows = np.repeat(np.arange(K.shape[0]), np.diff(K.indptr))
    sel = np.flatnonzero(K.indices >= rows)
    indptr = np.zeros(K.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[sel], minlength=K.shape[0]), out=indptr[1:])
    A = sp.csr_matrix((np.ascontiguousarray(K.data[sel], dtype=np.float64), K.indices[sel], indptr), shape=K.shape)
    first = A.indices[np.minimum(A.indptr[:-1], max(A.nnz - 1, 0))] if A.nnz else None
    if A.nnz == 0 or np.any(np.diff(A.indptr) == 0) or np.any(first != np.arange(K.shape[0])):
        # MKL PARDISO needs every diagonal entry in the pattern (an empty row crashes it)
        raise ValueError("the sparsity pattern lacks diagonal entries (structurally singular for pardiso)")
    if cache is not None:
        cache.update(K_arrays=(K.indices, K.indptr), upper=(sel, A.indices, A.indptr))
    return A


def _mkl_threads(ps) -> int:
    """The number of threads MKL will use (``mkl_get_max_threads``); 1 if it cannot be asked."""
    try:
        return max(1, int(ps.libmkl.MKL_Get_Max_Threads()))
    except Exception:  # noqa: BLE001 - an MKL runtime without the service function
        return 1


def _pardiso_params(ps, single: bool, reproducible: bool = True) -> None:
    """Set every parameter of the handle (``iparm[0] = 1``): MKL's defaults for the
    handle's ``mtype`` (METIS ordering; for ``-2`` 1e-8 pivot perturbation and
    Bunch-Kaufman pivoting, no scaling or matching, iterative refinement when pivots were
    perturbed; for ``2`` no pivoting and 1e-7 perturbation), single precision
    on request (``iparm[27] = 1``), and PARDISO's conditional numerical reproducibility
    (``iparm[33]`` = the number of threads): with threads, the default mode sums in an order
    that depends on the thread timing, so two runs of one case differed in the last bits
    from Newton iteration 3 on; in CNR mode they are bit-identical for a fixed thread count
    (``tests/e2e/test_robustness.py``). CNR costs speed: it makes the solve phase sequential
    (measured on 2 cores at 213k tets, single precision: a solve 54 ms against 25 ms, a
    factorisation 1.87 s against 1.56 s). ``reproducible = False`` turns it off and uses the
    parallel forward/backward solve (``iparm[24] = 2``): faster, and two runs then differ in
    the last bits (the solves and factorisations are not deterministic: 2 distinct results
    in 60 factorisations of one matrix at the default mesh)."""
    ps.iparm[:] = 0
    ps.iparm[0] = 1    # parameters supplied
    ps.iparm[1] = 2    # nested dissection (METIS); the parallel one (3) would rule out CNR
    indefinite = ps.mtype == PARDISO_INDEFINITE
    ps.iparm[9] = 8 if indefinite else 7  # pivot perturbation 1e-8 (1e-7)
    ps.iparm[17] = -1  # report the factor's non-zeros
    ps.iparm[20] = 1 if indefinite else 0  # Bunch-Kaufman pivoting
    ps.iparm[27] = 1 if single else 0
    ps.iparm[24] = 0 if reproducible else 2  # parallel forward/backward solve (not in CNR mode)
    ps.iparm[33] = _mkl_threads(ps) if reproducible else 0  # CNR mode


def _pardiso_factor(A: sp.csr_matrix, cache: dict | None, precision: str, mtype: int, reproducible: bool = True):
    """Factorise ``A`` (the upper triangle, in the factor's precision) as ``mtype``; with a
    cache, the handle (ordering, symbolic analysis) is reused for the same pattern,
    precision and type. Returns ``(ps, ia, ja)``; raises :class:`_NotPositiveDefinite`."""
    if (cache is not None and "ps" in cache and cache.get("precision") == precision
            and cache["ps"].mtype == mtype and _same_pattern(cache, A)):
        ps, ia, ja = cache["ps"], cache["ia"], cache["ja"]
        _pardiso_call(ps, 22, A, ia, ja, np.zeros(A.shape[0], A.dtype))  # numerical factorisation only
        cache["reused"] = True
        return ps, ia, ja
    if cache is not None and "ps" in cache:
        cache.pop("ps").free_memory(everything=True)
    ps = _pardiso_solver(mtype)
    _pardiso_params(ps, precision == "single", reproducible)
    ia = (A.indptr + 1).astype(np.int32)
    ja = (A.indices + 1).astype(np.int32)
    try:
        _pardiso_call(ps, 12, A, ia, ja, np.zeros(A.shape[0], A.dtype))  # analysis + numerical factorisation
    except Exception:
        ps.free_memory(everything=True)
        raise
    if cache is not None:
        cache.update(ps=ps, ia=ia, ja=ja, indptr=A.indptr.copy(), indices=A.indices.copy(), reused=False,
                     precision=precision)
    return ps, ia, ja


def _pardiso(K: sp.csr_matrix, cache: dict | None = None, precision: str = "double", reproducible: bool = True):
    A = _upper(K, cache)
    single = precision == "single"
    if single:  # PARDISO reads the matrix and right-hand sides in the factor's precision
        A = sp.csr_matrix((A.data.astype(np.float32), A.indices, A.indptr), shape=A.shape)
    # Cholesky first; a matrix that is not positive definite is factorised as indefinite,
    # and a Solver (a Newton loop) that met one stays indefinite (a failed Cholesky costs
    # up to a factorisation). A cached Cholesky handle is freed by _pardiso_factor when it
    # makes the indefinite one.
    ps = None
    if cache is None or not cache.get("indefinite"):
        try:
            ps, ia, ja = _pardiso_factor(A, cache, precision, PARDISO_SPD, reproducible)
        except _NotPositiveDefinite:
            if cache is not None:
                cache["indefinite"] = True
    if ps is None:
        ps, ia, ja = _pardiso_factor(A, cache, precision, PARDISO_INDEFINITE, reproducible)

    if single:
        def solve(b):
            return _pardiso_call(ps, 33, A, ia, ja, np.asarray(b, dtype=np.float32)).astype(np.float64)
    else:
        def solve(b):
            return _pardiso_call(ps, 33, A, ia, ja, b)

    def release():
        ps.free_memory(everything=True)

    # the inertia: a Cholesky factor exists only for a positive definite matrix; for the
    # indefinite type MKL reports it after phase 22. Unknown when pivots were perturbed (a
    # (nearly) singular matrix: a zero pivot set to +-1e-8 of the largest would count as a sign)
    solve.factor_type = "LL^T" if ps.mtype == PARDISO_SPD else "LDL^T"
    if int(ps.iparm[13]) == 0:
        if ps.mtype == PARDISO_SPD:
            solve.inertia = {"positive": int(A.shape[0]), "negative": 0}
        else:
            solve.inertia = {"positive": int(ps.iparm[21]), "negative": int(ps.iparm[22])}
    return solve, (None if cache is not None else release)


def _cholmod(K: sp.csr_matrix, cache: dict | None = None):
    from sksparse import cholmod

    C = K.tocsc()
    C.sort_indices()
    with warnings.catch_warnings():
        # CHOLMOD reports a non-positive-definite matrix as a warning in some versions
        warnings.simplefilter("error", cholmod.CholmodWarning)
        if cache is not None and "factor" in cache and _same_pattern(cache, C):
            F = cache["factor"]
            F.cholesky_inplace(C)  # numerical factorisation with the cached symbolic one
            cache["reused"] = True
        else:
            F = cholmod.cholesky(C, mode="supernodal", ordering_method="default")
            if cache is not None:
                cache.update(factor=F, indptr=C.indptr.copy(), indices=C.indices.copy(), reused=False)

    def solve(b):
        return F(b)

    solve.inertia = {"positive": C.shape[0], "negative": 0}  # a Cholesky factor: positive definite
    return solve, None


def _superlu(K: sp.csr_matrix, cache: dict | None = None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.SparseEfficiencyWarning)
        lu = spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1, options={"SymmetricMode": True})
    return lu.solve, None


def _dense(K: sp.csr_matrix, cache: dict | None = None):
    A = K.toarray()
    lu = sla.lu_factor(A)

    def solve(b):
        return sla.lu_solve(lu, b)

    if np.allclose(A, A.T, rtol=0.0, atol=1e-12 * max(float(np.abs(A).max()), 1e-300)):
        d = np.linalg.eigvalsh(sla.ldl(A)[1])  # D of L D L^T (1x1 and 2x2 blocks): the inertia of A
        solve.inertia = {"positive": int(np.sum(d > 0)), "negative": int(np.sum(d < 0))}
    return solve, None


_FACTOR = {
    "pardiso": _pardiso,
    "cholmod": _cholmod,
    "superlu": _superlu,
    "dense": _dense,
}


def factorize(K, solver: str = "auto") -> Factorization:
    """Factorise the sparse symmetric ``K`` ``(n, n)`` with ``solver`` (a name or
    ``"auto"``; see the module docstring).

    A named solver that is not installed, or that fails on ``K`` (e.g. CHOLMOD on an
    indefinite matrix), falls back along :data:`AUTO_ORDER` to ``"superlu"``; the
    record of what ran and why is ``Factorization.info``. Raises :class:`LinalgError`
    if nothing could factorise ``K`` (e.g. it is singular) and ``ValueError`` for an
    unknown name or a non-square ``K``.
    """
    return _factorize(K, solver, None)


class Solver:
    """Repeated factorisations of matrices with one sparsity pattern (Newton loops).

    ``Solver(name).factorize(K)`` is :func:`factorize`, except that the fill-reducing
    ordering and symbolic analysis of PARDISO (phase 11) and CHOLMOD (``analyze``) are
    computed once and reused while the pattern of ``K`` stays the same; only the
    numerical factorisation is redone. A solver holds one factorisation at a time: the
    :class:`Factorization` a call returns is valid until the next call.
    ``info['reused_analysis']`` says whether the analysis was reused.
    ``reproducible = False`` gives up PARDISO's bit-for-bit reproducibility for speed (see
    :func:`_pardiso_params`; the other solvers are deterministic either way).
    """

    def __init__(self, solver: str = "auto", precision: str = "double", reproducible: bool = True):
        _check_name(solver)
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r}; valid: " + ", ".join(repr(p) for p in PRECISIONS))
        self.solver = solver
        self.precision = precision
        self.reproducible = bool(reproducible)
        self._cache: dict[str, dict] = {}

    def factorize(self, K) -> Factorization:
        return _factorize(K, self.solver, self._cache, self.precision, self.reproducible)

    def close(self) -> None:
        """Free the cached factorisations."""
        for c in self._cache.values():
            if "ps" in c:
                c["ps"].free_memory(everything=True)
        self._cache.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


class HeldFactor:
    """The last factorisation of a :class:`Solver`, kept alive with the solver that holds
    it (e.g. the Newton loop's last preconditioner, reused by the sensitivity solves).

    solve(b) : as :meth:`Factorization.solve` (an approximate ``K^-1 b`` for a nearby ``K``)
    n, info  : size and record of the factorisation (``info['precision']``: ``"single"``
               or ``"double"``)
    release(): frees it now (else with the object)."""

    def __init__(self, solver: Solver, factor: Factorization):
        self._solver = solver
        self.factor = factor
        self.n = factor.n
        self.info = factor.info

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._solver is None:
            raise RuntimeError("linalg.HeldFactor: the factorisation was released")
        return self.factor.solve(b)

    def refactorize(self, K) -> "HeldFactor":
        """Factorise ``K`` (same pattern: the solver's ordering and analysis are reused) in
        the held factor's precision, in place of the held factorisation."""
        if self._solver is None:
            raise RuntimeError("linalg.HeldFactor: the factorisation was released")
        self.factor = self._solver.factorize(K)
        self.n, self.info = self.factor.n, self.factor.info
        return self

    def release(self) -> None:
        if self._solver is not None:
            self._solver.close()
            self._solver = None

    def __del__(self):
        try:
            self.release()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"HeldFactor({self.info.get('solver')}, {self.info.get('precision')}, n={self.n})"


def _factorize(K, solver: str, caches: dict | None, precision: str = "double",
               reproducible: bool = True) -> Factorization:
    _check_name(solver)
    if not (sp.issparse(K) and K.format == "csr" and K.dtype == np.float64):
        K = sp.csr_matrix(K, dtype=float)  # (a CSR float matrix is kept: its pattern arrays identify it)
    if K.shape[0] != K.shape[1]:
        raise ValueError(f"linalg.factorize: K must be square, got {K.shape}")
    n = K.shape[0]
    order = list(AUTO_ORDER) if solver == "auto" else [solver] + [s for s in AUTO_ORDER if s != solver]
    skipped: list[list[str]] = []
    for name in order:
        why = why_unavailable(name)
        if why is not None:
            skipped.append([name, why])
            continue
        cache = None if caches is None else caches.setdefault(name, {})
        t0 = time.perf_counter()
        try:
            if name == "pardiso":
                solve, release = _pardiso(K, cache, precision, reproducible)
            else:
                solve, release = _FACTOR[name](K, cache)
        except Exception as e:  # a solver-specific failure: try the next one
            if cache is not None:
                if "ps" in cache:
                    cache["ps"].free_memory(everything=True)
                cache.clear()
            skipped.append([name, f"{name} failed: {type(e).__name__}: {e}"])
            continue
        info = {"solver": name, "requested": solver, "n": n, "nnz": int(K.nnz),
                "factorize_s": time.perf_counter() - t0, "skipped": skipped,
                "reused_analysis": bool(cache.get("reused", False)) if cache is not None else False,
                "precision": precision if name == "pardiso" else "double",
                "inertia": getattr(solve, "inertia", None)}
        if name == "pardiso":
            info["factor_type"] = solve.factor_type
            info["reproducible"] = bool(reproducible)
        return Factorization(name, solve, n, info, release)
    raise LinalgError(f"linalg.factorize: no solver could factorise the {n} x {n} matrix: "
                      + "; ".join(r for _, r in skipped))


def is_symmetric(K, rtol: float = 1e-12) -> bool:
    """True when the sparse ``K`` equals its transpose to ``rtol`` of its largest entry."""
    K = sp.csr_matrix(K)
    if K.nnz == 0:
        return True
    return bool(abs(K - K.T).max() <= rtol * abs(K).max())


def solve_unsymmetric(K, b: np.ndarray) -> np.ndarray:
    """``K^-1 b`` for a sparse non-symmetric ``K`` by SuperLU (the direct fallback of
    :func:`~exutorso.solvers.krylov.gmres`); raises :class:`LinalgError` when ``K`` is singular."""
    try:
        return spla.splu(sp.csc_matrix(K)).solve(np.asarray(b, dtype=float))
    except RuntimeError as err:
        raise LinalgError(f"superlu (unsymmetric): {err}") from err


def solve(K, b: np.ndarray, solver: str = "auto") -> np.ndarray:
    """``K^-1 b`` with one factorisation (``b`` ``(n,)`` or ``(n, m)``)."""
    F = factorize(K, solver)
    try:
        return F.solve(b)
    finally:
        F.release()
