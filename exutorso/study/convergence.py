r"""Mesh convergence of a case: the same case at several tissue mesh sizes, the observed
order of convergence and a Richardson-extrapolated value of each quantity.

Data path: case -> (``tissue.n_tets`` overridden per size, or ``tissue.refine`` per level
of a nested sequence) -> :func:`exutorso.run` -> ``result.json`` quantities per mesh ->
:func:`richardson` on the three finest meshes -> table.

Cost. Per mesh the wall time of the equilibrium solve (``solve_s``), of the whole run
(``total_s``: mesh, model, solve, analysis) and the CPU time of the run (``cpu_s``, all
threads; on a shared machine the wall times depend on the load, the CPU time much less).

Mesh size. Meshes generated afresh for each target ``n_tets`` are not nested; a nested
sequence is one mesh refined uniformly (:mod:`exutorso.geometry.refine`, ``h`` halves per level).
Either way the size is measured on each mesh: ``h = (V / n_tets)^(1/3)`` with ``V``
the tissue volume at rest [m]. For a tet10 tissue the corner mesh is the same, so ``h``
is the same.

Order and extrapolation. For the three finest meshes ``h_1 > h_2 > h_3`` with values
``f_1, f_2, f_3`` and the model ``f_i = f* + C h_i^p``, the order ``p`` solves

    (f_1 - f_2) / (f_2 - f_3) = (h_1^p - h_2^p) / (h_2^p - h_3^p)

(one equation in ``p``; for a constant refinement ratio ``r`` it is the classical
``p = ln((f_1 - f_2)/(f_2 - f_3)) / ln r``), solved by Brent's method on
``[P_MIN, P_MAX]``; then ``C = (f_2 - f_3) / (h_2^p - h_3^p)`` and ``f* = f_3 - C h_3^p``.
The order cannot be estimated, and no extrapolated value is given, when

* the two differences have opposite signs (an oscillating sequence),
* one difference is zero and the other is not, or the ratio has no root on
  ``[P_MIN, P_MAX]`` (for example a sequence that converges more slowly than
  ``h^P_MIN`` or diverges),

and the reason is stated. When both differences are zero the sequence is converged
(``f* = f_3``, order undefined). The difference of each mesh from ``f*`` is relative
for displacements and contact totals and absolute (degrees) for the Cobb angle.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.optimize import brentq

__all__ = ["QUANTITIES", "Quantity", "richardson", "convergence_study", "format_table", "write_study"]

P_MIN = 0.05
P_MAX = 12.0


@dataclass(frozen=True)
class Quantity:
    """A scalar of ``result.json`` followed across meshes.

    key      : output name (column of the table)
    path     : dotted path in result.json
    relative : the difference from the extrapolation is relative (else absolute)
    target   : the tolerance the case's default mesh must meet (relative or absolute), or None
    unit     : unit of the value, for the table
    """

    key: str
    path: str
    relative: bool
    target: float | None
    unit: str


QUANTITIES: tuple[Quantity, ...] = (
    Quantity("max_vertebra_displacement_mm", "spine.max_vertebra_displacement_mm", True, 0.03, "mm"),
    Quantity("cobb_loaded_deg", "cobb_deg.loaded", False, 0.5, "deg"),
    Quantity("contact_total_normal_N", "load.contact.total_normal_N", True, None, "N"),
    Quantity("contact_peak_pressure_kPa", "load.contact.peak_pressure_kPa", True, None, "kPa"),
    Quantity("contact_area_m2", "load.contact.contact_area_m2", True, None, "m^2"),
)


def richardson(h: Sequence[float], f: Sequence[float]) -> dict[str, Any]:
    """Observed order and Richardson extrapolation from three meshes.

    Parameters
    ----------
    h : (3,) float - mesh sizes, any order, all distinct and > 0 [any length unit].
    f : (3,) float - the quantity on those meshes.

    Returns
    -------
    dict with ``order`` (float or None), ``extrapolated`` (float or None), ``status``
    (``"ok"``, ``"converged"``, ``"oscillating"`` or ``"no_order"``) and ``reason`` (str,
    empty when ``status == "ok"``).
    """
    h = np.asarray(h, dtype=float)
    f = np.asarray(f, dtype=float)
    if h.shape != (3,) or f.shape != (3,):
        raise ValueError(f"richardson: need three mesh sizes and three values, got {h.shape} and {f.shape}")
    if not (np.all(np.isfinite(h)) and np.all(h > 0)):
        raise ValueError(f"richardson: mesh sizes must be finite and > 0, got {h.tolist()}")
    if not np.all(np.isfinite(f)):
        return {"order": None, "extrapolated": None, "status": "no_order",
                "reason": f"non-finite value(s) {f.tolist()}"}
    o = np.argsort(-h)
    h, f = h[o], f[o]
    if np.any(np.diff(h) >= 0):
        raise ValueError(f"richardson: mesh sizes must be distinct, got {h.tolist()}")
    d12, d23 = f[0] - f[1], f[1] - f[2]
    scale = max(np.max(np.abs(f)), 1e-300)
    tiny = 1e-13 * scale
    if abs(d12) <= tiny and abs(d23) <= tiny:
        return {"order": None, "extrapolated": float(f[2]), "status": "converged",
                "reason": "the three values are equal"}
    if abs(d23) <= tiny or abs(d12) <= tiny:
        return {"order": None, "extrapolated": None, "status": "no_order",
                "reason": "one of the two differences is zero and the other is not"}
    if d12 * d23 < 0:
        return {"order": None, "extrapolated": None, "status": "oscillating",
                "reason": f"the differences change sign ({d12:+.4g}, {d23:+.4g}): oscillating sequence"}
    ratio = d12 / d23

    def g(p: float) -> float:
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - ratio

    g0, g1 = g(P_MIN), g(P_MAX)
    if g0 * g1 > 0:
        return {"order": None, "extrapolated": None, "status": "no_order",
                "reason": f"the difference ratio {ratio:.4g} gives no order in [{P_MIN}, {P_MAX}] "
                          "(converging too slowly, diverging, or not yet asymptotic)"}
    p = float(brentq(g, P_MIN, P_MAX, xtol=1e-12, rtol=1e-12))
    C = d23 / (h[1] ** p - h[2] ** p)
    return {"order": p, "extrapolated": float(f[2] - C * h[2] ** p), "status": "ok", "reason": ""}


#: Monte Carlo samples of :func:`ensemble_richardson`'s uncertainty.
ENSEMBLE_SAMPLES = 4000


def ensemble_richardson(h: Sequence[float], means: Sequence[float], se: Sequence[float], *,
                        samples: int = ENSEMBLE_SAMPLES, seed: int = 0) -> dict[str, Any]:
    """Richardson extrapolation of the means of several mesh realisations per size, with
    the uncertainty that the realisations' scatter leaves in it.

    ``h (3,)`` mesh sizes, ``means (3,)`` the mean of the quantity over the realisations of
    each size, ``se (3,)`` their standard errors (sample sd / sqrt(K)). Returns
    :func:`richardson` of the means, plus the spread of the extrapolation when each mean
    is redrawn from a normal distribution with its standard error (``samples`` draws,
    fixed ``seed``): ``valid_fraction`` (the draws that give an order), the sd and the
    16/50/84 percentiles of the extrapolated values of those draws (None when fewer than
    half of the draws give one), and ``draws`` (the valid extrapolated values, for the
    probability that a mesh is within a tolerance of the limit).
    """
    h = np.asarray(h, dtype=float)
    m = np.asarray(means, dtype=float)
    e = np.asarray(se, dtype=float)
    if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
        raise ValueError(f"ensemble_richardson: need three standard errors >= 0, got {e.tolist()}")
    out = dict(richardson(h, m))
    rng = np.random.default_rng(seed)
    draws = m + e * rng.standard_normal((int(samples), 3))
    ex = np.array([v for v in (richardson(h, d)["extrapolated"] for d in draws) if v is not None])
    frac = len(ex) / len(draws)
    out.update(standard_errors=e.tolist(), samples=int(samples), valid_fraction=frac)
    if frac >= 0.5:
        p16, p50, p84 = np.percentile(ex, [16, 50, 84])
        out.update(extrapolated_sd=float(ex.std(ddof=1)), extrapolated_p16=float(p16),
                   extrapolated_p50=float(p50), extrapolated_p84=float(p84), draws=ex)
    else:
        out.update(extrapolated_sd=None, extrapolated_p16=None, extrapolated_p50=None, extrapolated_p84=None,
                   draws=None)
    return out


def _lookup(result: dict, dotted: str) -> float | None:
    node: Any = result
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    if node is None or isinstance(node, bool) or not isinstance(node, (int, float)):
        return None
    return float(node)


@dataclass
class MeshRun:
    """One mesh of the study: requested and actual size, the quantities, run time."""

    n_tets_requested: int
    n_tets: int
    n_nodes: int
    n_dof: int
    h_m: float
    values: dict[str, float | None]
    converged: bool
    solve_s: float
    total_s: float
    cpu_s: float = math.nan
    is_default: bool = False
    refine: int = 0
    mesh_seed: int = 0
    #: why this mesh gave no result ("" when it did): the mesher or the solve failed; the
    #: study goes on without it (its values are None, it enters no analysis)
    failure: str = ""

    @property
    def key(self) -> int | str:
        """The mesh's name in the tables: its requested ``n_tets``, ``"<n>r<k>"`` for the
        ``k``-th uniform refinement of that mesh, each with ``"s<j>"`` appended when it was
        generated with a mesher seed ``j != 0`` (``tissue.mesh_seed``)."""
        key = self.n_tets_requested if self.refine == 0 else f"{self.n_tets_requested}r{self.refine}"
        return key if not self.mesh_seed else f"{key}s{self.mesh_seed}"


@dataclass
class Study:
    """The convergence table of a case (:func:`convergence_study`)."""

    case: str
    element: str
    default_n_tets: int
    runs: list[MeshRun]
    analysis: dict[str, dict[str, Any]] = field(default_factory=dict)
    nested: dict[str, Any] | None = None
    #: per quantity, the spread of the default mesh's realisations (``realisations``)
    realisations: dict[str, dict[str, Any]] | None = None

    @property
    def failed(self) -> list[MeshRun]:
        """The meshes that gave no result (:attr:`MeshRun.failure`)."""
        return [r for r in self.runs if r.failure]

    def rows(self) -> list[dict[str, Any]]:
        """One flat dict per mesh (the CSV rows), coarse to fine."""
        out = []
        for r in self.runs:
            row: dict[str, Any] = {"mesh": r.key, "n_tets_requested": r.n_tets_requested, "refine": r.refine,
                                   "mesh_seed": r.mesh_seed, "n_tets": r.n_tets,
                                   "n_nodes": r.n_nodes, "n_dof": r.n_dof, "h_mm": 1e3 * r.h_m,
                                   "default": r.is_default, "converged": r.converged,
                                   "solve_s": r.solve_s, "total_s": r.total_s, "cpu_s": r.cpu_s,
                                   "failure": r.failure}
            for q in QUANTITIES:
                a = self.analysis.get(q.key)
                if a is None:
                    continue
                row[q.key] = r.values[q.key]
                diff = a["difference"].get(r.key)
                row[f"{q.key}_diff{'_rel' if q.relative else ''}"] = diff
            out.append(row)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"case": self.case, "element": self.element, "default_n_tets": self.default_n_tets,
                "nested": self.nested, "meshes": self.rows(), "realisations": self.realisations,
                "failed_meshes": [{"mesh": r.key, "failure": r.failure} for r in self.failed],
                "quantities": {k: {kk: vv for kk, vv in v.items() if kk != "difference"} | {
                    "difference": {str(n): d for n, d in v["difference"].items()}}
                    for k, v in self.analysis.items()}}


def _analyse(runs: list[MeshRun]) -> dict[str, dict[str, Any]]:
    fine = sorted(runs, key=lambda r: -r.h_m)
    analysis: dict[str, dict[str, Any]] = {}
    for q in QUANTITIES:
        vals = [r.values[q.key] for r in runs]
        if all(v is None for v in vals):
            continue  # not in this case's results (e.g. no contact block)
        used = [r for r in fine if r.values[q.key] is not None][-3:]
        if len(used) < 3:
            rich = {"order": None, "extrapolated": None, "status": "no_order",
                    "reason": "fewer than three meshes have this quantity"}
        else:
            rich = richardson([r.h_m for r in used], [r.values[q.key] for r in used])
        ref = rich["extrapolated"]
        diff: dict[int | str, float | None] = {}
        for r in runs:
            v = r.values[q.key]
            if ref is None or v is None:
                diff[r.key] = None
            elif q.relative:
                diff[r.key] = (v - ref) / ref if ref != 0 else None
            else:
                diff[r.key] = v - ref
        default = next((r for r in runs if r.is_default), None)
        within = None
        if q.target is not None and default is not None and diff.get(default.key) is not None:
            within = bool(abs(diff[default.key]) <= q.target)
        analysis[q.key] = {**rich, "unit": q.unit, "relative": q.relative, "target": q.target,
                           "meshes_used": [r.key for r in used],
                           "default_within_target": within, "difference": diff}
    return analysis


def _analyse_ensemble(runs: list[MeshRun]) -> dict[str, dict[str, Any]]:
    """:func:`_analyse` for several realisations (mesher seeds) of each size: Richardson on
    the per-size means of the three finest sizes (:func:`ensemble_richardson`) and the
    per-size means and spreads (the meshes' differences from the limit are left to
    :func:`_compare_default`)."""
    sizes = sorted({r.n_tets_requested for r in runs})
    groups = {n: [r for r in runs if r.n_tets_requested == n] for n in sizes}
    analysis: dict[str, dict[str, Any]] = {}
    for q in QUANTITIES:
        if all(r.values[q.key] is None for r in runs):
            continue
        per = []
        for n in sizes:
            v = np.array([r.values[q.key] for r in groups[n] if r.values[q.key] is not None], float)
            hh = float(np.mean([r.h_m for r in groups[n]]))
            sd = float(v.std(ddof=1)) if len(v) > 1 else math.nan
            per.append({"n_tets_requested": n, "h_m": hh, "n": len(v), "seeds": [r.mesh_seed for r in groups[n]],
                        "mean": float(v.mean()) if len(v) else None, "sd": sd,
                        "sd_rel": sd / abs(float(v.mean())) if (q.relative and len(v) > 1 and v.mean()) else None,
                        "se": sd / math.sqrt(len(v)) if len(v) > 1 else math.nan})
        per.sort(key=lambda g: -g["h_m"])
        used = [g for g in per if g["mean"] is not None and g["n"] > 1][-3:]
        if len(used) < 3:
            rich = {"order": None, "extrapolated": None, "status": "no_order",
                    "reason": "fewer than three sizes have two or more realisations of this quantity"}
        else:
            rich = ensemble_richardson([g["h_m"] for g in used], [g["mean"] for g in used],
                                       [g["se"] for g in used])
        draws = rich.pop("draws", None)
        # the differences of the meshes from the limit: _compare_default, over every mesh
        analysis[q.key] = {**rich, "unit": q.unit, "relative": q.relative, "target": q.target,
                           "meshes_used": [f"{g['n_tets_requested']} (mean of {g['n']})" for g in used],
                           "sizes": per, "default_within_target": None, "difference": {}, "_draws": draws}
    return analysis


def _mesh_record(path: Path, case_text: str) -> MeshRun | None:
    """The :class:`MeshRun` stored in a run directory by an earlier study of the same case
    (its ``case.resolved.toml`` resolves, with today's defaults for keys added since, to the
    same case), or None."""
    import json
    import tomllib

    from ..case import dumps_toml, validate

    rec, toml = path / "convergence_mesh.json", path / "case.resolved.toml"
    if not (rec.is_file() and toml.is_file() and (path / "result.json").is_file()):
        return None
    text = toml.read_text()
    if text != case_text:
        try:  # an older run: a key added later (with its default) is the same case
            text = dumps_toml(validate(tomllib.loads(text), where=str(toml), path=toml).data)
        except Exception:  # noqa: BLE001 - a case that no longer validates is not the same case
            return None
        if text != case_text:
            return None
    return MeshRun(**json.loads(rec.read_text()))


def _solve_mesh(case, n: int, refine: int, overrides: dict[str, Any], is_default: bool, run_dir: Path | None,
                reuse: bool, progress: Callable[[str], None] | None, seed: int | None = None) -> tuple[MeshRun, Any]:
    """Run ``case`` on one mesh (``tissue.n_tets = n`` refined ``refine`` times); returns the
    row and the run (None when read back from ``run_dir``)."""
    from dataclasses import asdict

    from ..case import dumps_toml
    from ..results import write_json
    from .. import pipeline

    c = case.with_overrides({"tissue.n_tets": n, "tissue.refine": refine, **overrides,
                             **({} if seed is None else {"tissue.mesh_seed": seed})})
    seed = int(c.data["tissue"]["mesh_seed"])
    label = f"n_tets {n:>7d}" + (f" refined {refine}x" if refine else "") + (f" mesh seed {seed}" if seed else "")
    old = _mesh_record(run_dir, dumps_toml(c.data)) if (reuse and run_dir is not None) else None
    if old is not None:
        old.is_default = is_default
        if progress is not None:
            progress(f"{label} -> {old.n_tets} tets: read from {run_dir}")
        return old, None
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        run = pipeline.run(c, out_dir=run_dir)
    except RuntimeError as exc:  # the mesher gave up (repair did not converge, ...): this mesh only
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        mr = MeshRun(n_tets_requested=n, n_tets=0, n_nodes=0, n_dof=0, h_m=math.nan,
                     values={q.key: None for q in QUANTITIES}, converged=False, solve_s=math.nan, total_s=total,
                     cpu_s=cpu, is_default=is_default, refine=refine, mesh_seed=seed,
                     failure=f"{type(exc).__name__}: {exc}")
        if progress is not None:
            progress(f"{label} -> FAILED, left out of the study: {mr.failure}")
        return mr, None
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = run.summary
    el = run.model.tissue.elements
    volume = float(el.volume)
    mr = MeshRun(n_tets_requested=n, n_tets=int(el.n_tets), n_nodes=int(el.n_nodes),
                 n_dof=int(s["model"]["n_dof"]), h_m=(volume / el.n_tets) ** (1.0 / 3.0),
                 values={q.key: _lookup(s, q.path) for q in QUANTITIES},
                 converged=bool(run.equilibrium.converged),
                 solve_s=float(run.equilibrium.timings.get("solve_s", math.nan)), total_s=total,
                 cpu_s=cpu, is_default=is_default, refine=refine, mesh_seed=seed)
    if not mr.converged:  # no result of this mesh: the study goes on without it
        mr.values = {q.key: None for q in QUANTITIES}
        mr.failure = f"the equilibrium did not converge: {run.equilibrium.engine.get('message', '')}"
        if progress is not None:
            progress(f"{label} -> {mr.n_tets} tets: FAILED, left out of the study: {mr.failure}")
        return mr, run
    if run_dir is not None:
        write_json(run_dir / "convergence_mesh.json", asdict(mr))
    if progress is not None:
        progress(f"{label} -> {mr.n_tets} tets, {mr.n_dof} dof, h = {1e3 * mr.h_m:.2f} mm, "
                 f"solve {mr.solve_s:.1f} s, total {total:.1f} s (CPU {cpu:.1f} s)")
    return mr, run


def _compare_default(analysis: dict[str, dict[str, Any]], runs: list[MeshRun]) -> None:
    """Differences of the meshes outside the extrapolation (the default mesh) from it."""
    for r in runs:
        for q in QUANTITIES:
            a = analysis.get(q.key)
            if a is None:
                continue
            v, ref = r.values[q.key], a["extrapolated"]
            d = None if (v is None or ref is None) else ((v - ref) / ref if q.relative else v - ref)
            a["difference"][r.key] = d
            if q.target is not None and d is not None and r.is_default:
                a["default_within_target"] = bool(abs(d) <= q.target)
                draws = a.get("_draws")
                if draws is not None:  # an ensemble limit: how sure the verdict is
                    dd = (v - draws) / draws if q.relative else v - draws
                    a["default_probability_within_target"] = float(np.mean(np.abs(dd) <= q.target))


def _realisation_spread(analysis: dict[str, dict[str, Any]], runs: list[MeshRun]) -> dict[str, dict[str, Any]]:
    """Per quantity, the spread of the default mesh's realisations (the default mesh and the
    same size with other mesher seeds): mean, sample standard deviation (relative for
    relative quantities), range, their differences from the extrapolated value, and how
    many are within the target."""
    out: dict[str, dict[str, Any]] = {}
    for q in QUANTITIES:
        a = analysis.get(q.key)
        vals = [r.values[q.key] for r in runs if r.values[q.key] is not None]
        if a is None or len(vals) < 2:
            continue
        v = np.asarray(vals, float)
        mean, sd = float(v.mean()), float(v.std(ddof=1))
        diffs = [a["difference"].get(r.key) for r in runs]
        d = [x for x in diffs if x is not None]
        rec: dict[str, Any] = {"n": len(v), "seeds": [r.mesh_seed for r in runs], "values": vals, "mean": mean,
                               "sd": sd, "sd_rel": (sd / abs(mean)) if (q.relative and mean) else None,
                               "min": float(v.min()), "max": float(v.max()), "differences": diffs}
        if d:
            rec.update(mean_difference=float(np.mean(d)), max_abs_difference=float(np.max(np.abs(d))))
            if q.target is not None:
                rec["within_target"] = int(sum(abs(x) <= q.target for x in d))
        out[q.key] = rec
    return out


def _solve_row(case, n: int, seed: int, is_default: bool, run_dir: Path | None,
               reuse: bool) -> tuple[MeshRun, list[str]]:
    """:func:`_solve_mesh` without the run, with its progress messages (for a worker process)."""
    msgs: list[str] = []
    return _solve_mesh(case, n, 0, {}, is_default, run_dir, reuse, msgs.append, seed=seed)[0], msgs


def _solve_all(case, todo: list[tuple[int, int]], default: int, seed0: int, rdir, reuse: bool,
               progress: Callable[[str], None] | None, jobs: int, scheduler: str | None = None) -> list[MeshRun]:
    """The meshes ``todo`` (``(n_tets, mesh seed)``), ``jobs`` at a time (or on the Dask
    cluster at ``scheduler``), returned in that order."""
    args = [(n, sd, n == default and sd == seed0, rdir(n, 0, sd), reuse) for n, sd in todo]
    if scheduler:
        return _solve_on_cluster(case, args, scheduler, progress)
    if jobs == 1 or len(args) == 1:
        return [_solve_mesh(case, n, 0, {}, dflt, d, re, progress, seed=sd)[0] for n, sd, dflt, d, re in args]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(_solve_row, case, *a): i for i, a in enumerate(args)}
        return _gather(futs, as_completed, progress)


def _gather(futs: dict, as_completed, progress: Callable[[str], None] | None) -> list[MeshRun]:
    """The runs of the futures ``futs`` (future -> index into the study's meshes) as they
    complete (``as_completed`` of their executor), with each one's progress messages,
    returned in the study's order."""
    out: dict[int, MeshRun] = {}
    for f in as_completed(list(futs)):
        out[futs[f]], msgs = f.result()
        if progress is not None:
            for m in msgs:
                progress(m)
    return [out[i] for i in range(len(futs))]


SCHEDULER_TIMEOUT = "30s"
"""How long the study waits for a Dask scheduler to answer before it gives up."""


def _solve_on_cluster(case, args: list[tuple], scheduler: str, progress: Callable[[str], None] | None) -> list[MeshRun]:
    """Every mesh of ``args`` as one task on the Dask cluster at ``scheduler`` (its workers
    need this package and, for run directories, the file system of ``out_dir``); the
    largest meshes are submitted first, so that they do not come last on a busy cluster."""
    from dask.distributed import Client, as_completed

    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
    except OSError as exc:
        raise RuntimeError(f"convergence study: no Dask scheduler at {scheduler!r} ({exc})") from None
    try:
        order = sorted(range(len(args)), key=lambda i: -args[i][0])
        # pure=False: every submission its own task, never a result cached under the same key
        futs = {client.submit(_solve_row, case, *args[i], pure=False): i for i in order}
        return _gather(futs, as_completed, progress)
    finally:
        client.close()


def convergence_study(case, sizes: Sequence[int] | None = None, *, nested: int | None = None,
                      levels: Sequence[int] = (0, 1, 2), out_dir: str | Path | None = None,
                      progress: Callable[[str], None] | None = None, reuse: bool = False,
                      realisations: int = 1, seeds: int = 1, jobs: int = 1,
                      scheduler: str | None = None) -> Study:
    """Run ``case`` (an :class:`exutorso.Case`) on a sequence of tissue meshes and analyse
    the convergence.

    Two kinds of sequence:

    * ``sizes``: meshes generated afresh for each target ``tissue.n_tets`` (at least three
      distinct sizes). They are not nested, so their answers also carry the scatter of
      one mesh realisation against another.
    * ``nested = N``: one mesh generated for ``tissue.n_tets = N`` and refined uniformly
      ``levels`` times (each level 8x the tets, :mod:`exutorso.geometry.refine`): a nested
      sequence ``h, h/2, h/4``. Its bone samples are those of the case's default mesh
      (``tissue.bone_sample_spacing`` fixed to the default mesh's spacing unless the case
      sets it), so every mesh of the sequence discretises the same tissue-bone
      attachment as the default mesh, and the default mesh is compared with the
      extrapolated limit of the sequence.

    The case's own ``tissue.n_tets`` (its default mesh) is run as well; it is marked
    ``is_default`` and, in the ``sizes`` mode, enters the order and the extrapolation only
    if it is among the three finest asked-for meshes. With ``out_dir`` each mesh's run
    directory is written to ``out_dir/runs/n<N>`` (``n<N>r<k>`` for refined meshes; with
    the mesh's row in ``convergence_mesh.json``); with ``reuse`` as well, a mesh whose
    run directory holds the same resolved case (``case.resolved.toml``) from an earlier
    study is read back instead of solved again.

    ``realisations = K > 1`` also runs the default mesh's size with ``K - 1`` other mesher
    seeds (``tissue.mesh_seed`` = the case's seed + 1, + 2, ...): other realisations of
    the same mesh size, compared with the extrapolated value like the default mesh. The
    study then reports their spread (``Study.realisations``): how far one mesh of that
    size may be from the limit by the chance of its realisation.

    ``seeds = K > 1`` (with ``sizes``) runs every asked size with ``K`` mesher seeds (the
    case's seed, + 1, ...) and extrapolates the per-size means
    (:func:`ensemble_richardson`): the limit of the mesh ensemble, with the uncertainty
    the realisations' scatter leaves in it, and the probability that the default mesh is
    within the target of that limit (``default_probability_within_target``). ``jobs``
    runs that many meshes at once (separate processes; ``sizes`` mode); ``scheduler`` (a
    Dask scheduler address, ``sizes`` mode) runs every mesh as a task on that cluster
    instead, for ensembles of meshes larger than one machine solves in a session.
    """
    if not case.data["tissue"]["enabled"]:
        raise ValueError(f"{case.path or '<case>'}: tissue.enabled = false: there is no tissue mesh to refine")
    if (sizes is None) == (nested is None):
        raise ValueError("convergence study: give either mesh sizes or a nested base mesh size, not both")
    default = int(case.data["tissue"]["n_tets"])
    if int(case.data["tissue"].get("refine", 0)):
        raise ValueError(f"{case.path or '<case>'}: tissue.refine = {case.data['tissue']['refine']}: the study "
                         "sets the refinement itself; run it on the case without tissue.refine")

    for name, val in (("seeds", seeds), ("jobs", jobs)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"convergence study: {name} = {val!r} must be an integer >= 1")
    if seeds > 1 and realisations > 1:
        raise ValueError("convergence study: with seeds > 1 every size has its realisations; realisations "
                         "(the default size only) would repeat them")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler):
        raise ValueError(f"convergence study: scheduler = {scheduler!r} must be a Dask scheduler address "
                         "(e.g. 'tcp://10.0.0.5:8786')")
    if scheduler and jobs > 1:
        raise ValueError("convergence study: give jobs (local processes) or a scheduler (a Dask cluster), not both")
    if nested is not None and (seeds > 1 or jobs > 1 or scheduler):
        raise ValueError("convergence study: seeds, jobs and a scheduler work with mesh sizes (--sizes), not with a nested "
                         "sequence (run one nested study per base seed with --set tissue.mesh_seed=K)")
    if isinstance(realisations, bool) or not isinstance(realisations, int) or realisations < 1:
        raise ValueError(f"convergence study: realisations = {realisations!r} must be an integer >= 1 (the "
                         "default mesh and realisations - 1 other mesher seeds)")

    seed0 = int(case.data["tissue"]["mesh_seed"])

    def rdir(n: int, r: int = 0, seed: int = 0) -> Path | None:
        return None if out_dir is None else Path(out_dir) / "runs" / (
            f"n{n}" + (f"r{r}" if r else "") + (f"s{seed}" if seed else ""))

    nested_info = None
    if sizes is not None:
        sizes = [int(s) for s in sizes]
        if len(set(sizes)) < 3:
            raise ValueError(f"convergence study: give at least three distinct mesh sizes, got {sizes}")
        if min(sizes) < 100:
            raise ValueError(f"convergence study: mesh sizes must be >= 100 tets, got {sizes}")
        todo = [(n, seed0 + j) for n in sorted(set(sizes) | {default})
                for j in range(seeds if n in sizes else 1)]
        runs = _solve_all(case, todo, default, seed0, rdir, reuse, progress, jobs, scheduler)
        asked = [r for r in runs if r.n_tets_requested in sizes]
    else:
        levels = sorted({int(k) for k in levels})
        if len(levels) < 3 or levels[0] < 0 or levels[-1] > 4:
            raise ValueError(f"convergence study: give at least three distinct refinement levels in 0-4, got "
                             f"{list(levels)}")
        if int(nested) < 100:
            raise ValueError(f"convergence study: the nested base mesh needs >= 100 tets, got {nested}")
        dflt, run = _solve_mesh(case, default, 0, {}, True, rdir(default), reuse, progress)
        spacing = float(case.data["tissue"]["bone_sample_spacing"] or 0.0)
        if not spacing:
            from ..geometry.mesh import edge_for_tets
            if run is None:  # read back: the skin volume from the subject
                from ..model import build_model
                run_model = build_model(case)
                vol = float(run_model.tissue.skin.volume)
            else:
                vol = float(run.model.tissue.skin.volume)
            spacing = float(case.data["tissue"]["bone_sample_ratio"]) * edge_for_tets(vol, default)
        over = {"tissue.bone_sample_spacing": spacing, "tissue.bone_sample_ratio": 1.0}
        seq = [_solve_mesh(case, int(nested), k, over, False, rdir(int(nested), k), reuse, progress)[0]
               for k in levels]
        runs = [dflt, *seq]
        asked = seq
        nested_info = {"base_n_tets": int(nested), "levels": levels, "bone_sample_spacing_m": spacing}
    others = [_solve_mesh(case, default, 0, {}, False, rdir(default, 0, seed0 + j), reuse, progress,
                          seed=seed0 + j)[0] for j in range(1, realisations)]
    runs += others
    good = [r for r in asked if not r.failure]  # a failed mesh enters no analysis
    if seeds > 1:
        analysis = _analyse_ensemble(good)
        _compare_default(analysis, runs)
    else:
        analysis = _analyse(good)
        _compare_default(analysis, [r for r in runs if r not in asked])
    for a in analysis.values():
        a.pop("_draws", None)
    spread = None
    if others:
        spread = _realisation_spread(analysis, [r for r in [next(r for r in runs if r.is_default), *others]
                                                if not r.failure])
    return Study(case=str(case.data["name"]), element=str(case.data["tissue"].get("element", "tet4")),
                 default_n_tets=default, runs=runs, analysis=analysis, nested=nested_info, realisations=spread)


def format_table(study: Study) -> str:
    """A readable table of the study: one row per mesh, then order and extrapolation."""
    qs = [q for q in QUANTITIES if q.key in study.analysis]
    head = f"{'mesh':>9} {'actual':>8} {'dof':>8} {'h mm':>6} {'solve s':>8} {'CPU s':>7}"
    for q in qs:
        head += f" | {q.key + ' [' + q.unit + ']':>34} {'diff':>8}"
    lines = [f"case {study.case!r}, tissue element {study.element}, default mesh n_tets = {study.default_n_tets}"]
    if study.nested:
        lines.append(f"nested sequence: the mesh for n_tets = {study.nested['base_n_tets']} refined "
                     f"{study.nested['levels']} times (8x the tets each), bone samples at "
                     f"{1e3 * study.nested['bone_sample_spacing_m']:.2f} mm as in the default mesh")
    lines += [head, "-" * len(head)]
    for r in sorted(study.runs, key=lambda r: (math.isnan(r.h_m), -r.h_m if not math.isnan(r.h_m) else 0.0)):
        s = (f"{str(r.key):>9} {r.n_tets:>8d} {r.n_dof:>8d} {1e3 * r.h_m:>6.2f} {r.solve_s:>8.2f}"
             f" {r.cpu_s:>7.1f}")
        if r.failure:
            lines.append(s + f" | FAILED, left out: {r.failure[:200]}" + ("  <- default" if r.is_default else ""))
            continue
        for q in qs:
            v = r.values[q.key]
            d = study.analysis[q.key]["difference"].get(r.key)
            ds = "-" if d is None else (f"{100 * d:+.2f}%" if q.relative else f"{d:+.3f}")
            s += f" | {'-' if v is None else f'{v:.6g}':>34} {ds:>8}"
        lines.append(s + ("  <- default" if r.is_default else ""))
    lines.append("")
    if study.failed:
        lines.append(f"{len(study.failed)} of {len(study.runs)} meshes gave no result and are left out of the "
                     f"analysis: " + ", ".join(str(r.key) for r in study.failed))
    for q in qs:
        a = study.analysis[q.key]
        ex = "-" if a["extrapolated"] is None else f"{a['extrapolated']:.6g} {q.unit}"
        order = "cannot be estimated" if a["order"] is None else f"{a['order']:.2f}"
        line = f"{q.key}: observed order {order}, extrapolated {ex} (meshes {a['meshes_used']})"
        if a["reason"]:
            line += f"; {a['reason']}"
        if q.target is not None:
            tol = f"{100 * q.target:g} %" if q.relative else f"{q.target:g} {q.unit}"
            w = a["default_within_target"]
            line += (f"; default mesh within {tol}: " + ("unknown (no extrapolation)" if w is None
                                                          else ("yes" if w else "NO")))
            if a.get("default_probability_within_target") is not None:
                line += f" (probability {a['default_probability_within_target']:.2f} over the limit's uncertainty)"
        lines.append(line)
        if "sizes" in a:  # an ensemble study: the means per size and the limit's uncertainty
            parts = []
            for g in a["sizes"]:
                sd = "-" if not np.isfinite(g["sd"]) else (f"{100 * g['sd_rel']:.1f} %" if g["sd_rel"] is not None
                                                          else f"{g['sd']:.3g}")
                parts.append(f"{g['n_tets_requested']}: {g['mean']:.6g} (sd {sd}, n {g['n']})")
            lines.append(f"    means by size: " + "; ".join(parts))
            if a.get("extrapolated_sd") is not None:
                lines.append(f"    limit over the means' standard errors: sd {a['extrapolated_sd']:.3g} {q.unit}, "
                             f"16-84 % {a['extrapolated_p16']:.6g} - {a['extrapolated_p84']:.6g} {q.unit} "
                             f"({100 * a['valid_fraction']:.0f} % of {a['samples']} draws give an order)")
            elif "valid_fraction" in a:
                lines.append(f"    limit over the means' standard errors: only {100 * a['valid_fraction']:.0f} % of "
                             f"{a['samples']} draws give an order; no uncertainty band")
    for key, rec in (study.realisations or {}).items():
        q = next(q for q in QUANTITIES if q.key == key)
        sd = f"sd {100 * rec['sd_rel']:.1f} %" if rec.get("sd_rel") is not None else f"sd {rec['sd']:.3g} {q.unit}"
        line = (f"{key}: {rec['n']} realisations of the default mesh (mesh seeds {rec['seeds']}): mean "
                f"{rec['mean']:.6g} {q.unit}, {sd}, range {rec['min']:.6g} - {rec['max']:.6g}")
        if "mean_difference" in rec:
            md = f"{100 * rec['mean_difference']:+.2f} %" if q.relative else f"{rec['mean_difference']:+.3f} {q.unit}"
            line += f"; mean difference from the extrapolation {md}"
        if "within_target" in rec:
            line += f"; within the target: {rec['within_target']} of {rec['n']}"
        lines.append(line)
    return "\n".join(lines)


def write_study(study: Study, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``convergence.csv`` (one row per mesh) and ``convergence.json`` (rows, orders,
    extrapolations, targets) into ``out_dir``; returns both paths."""
    import csv
    import io

    from ..results import write_json, write_text

    out = Path(out_dir)
    rows = study.rows()
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    write_text(out / "convergence.csv", buf.getvalue())
    write_json(out / "convergence.json", study.to_dict())
    return out / "convergence.csv", out / "convergence.json"
