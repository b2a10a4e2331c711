"""Running a study on Dask.

Every run is a task on ``dask.distributed``: by default on a ``LocalCluster`` of one
worker process per core, or on an existing cluster given by its
scheduler address (``--scheduler`` / ``study.scheduler``) or as a ``Client``.
Results come back to the client as they finish and are written at once, one record per
run, atomically, in ``OUT/runs/`` (``<id>.json`` and, for a successful run, its feature
arrays ``<id>.npz``). That is what makes a study resumable: a re-run loads the records
of the runs it already has (same id: same case, ratios and analysis) and submits only
the others (and, with ``retry_failed``, the failed ones). A run that fails is recorded
with its error; a worker that dies is recorded as the failure of its run. Where the runs
depend on a first run (:func:`exutorso.study.plans.needs_base`: a tolerance check's base
run, a nested convergence sequence's default mesh) the study has two phases: the runs that
do not, then the others. A LocalCluster's workers share the machine's cores: each has
``threads_per_worker`` task threads, and each of those ``cores // (n_workers *
threads_per_worker)`` threads for its linear algebra (MKL, OpenMP; at least one: one at the
default of one worker per core, all of them for a single worker, as a run on its own has).

At the end the records of the design are gathered into ``table.parquet``,
``features.nc`` and the analyses (:mod:`exutorso.study.tables`,
:mod:`exutorso.study.analysis`), with ``study.json`` (provenance, counts, timings,
analysis) and ``study.resolved.toml``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..case import dumps_toml
from ..results import write_json, write_npz, write_text
from . import analysis, plans, tables
from .spec import Study, StudyError
from .worker import execute


#: How long a study waits for a Dask scheduler (``scheduler``) to answer before it gives up.
SCHEDULER_TIMEOUT = "30s"
#: The environment variables of the linear algebra libraries' thread counts (a LocalCluster's
#: workers get their share of the cores in them).
BLAS_THREADS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class SchedulerUnreachable(StudyError, ConnectionError):
    """The study names a Dask scheduler that does not answer: bad input (exit 2), and a
    :class:`ConnectionError` for code that catches those."""


@dataclass
class StudyResult:
    """A finished study: its records (in the plan's order), the analysis and the folder;
    ``reused``: the ids of the runs read back from the folder (a resumed study)."""

    study: Study
    records: list[dict[str, Any]]
    analysis: dict[str, Any]
    summary: dict[str, Any]
    out_dir: Path
    reused: frozenset[str] = frozenset()

    @property
    def counts(self) -> dict[str, int]:
        return self.summary["counts"]


class RecordStore:
    """``OUT/runs/<id>.json`` (+ ``.npz``): one record per finished run."""

    def __init__(self, out_dir: Path):
        self.dir = out_dir / "runs"
        self.dir.mkdir(parents=True, exist_ok=True)

    def get(self, run_id: str) -> dict[str, Any] | None:
        p = self.dir / f"{run_id}.json"
        if not p.is_file():
            return None
        rec = json.loads(p.read_text())
        a = self.dir / f"{run_id}.npz"
        if rec.get("status") == "ok" and a.is_file():
            with np.load(a) as z:
                rec["arrays"] = {k: z[k] for k in z.files}
        return rec

    def put(self, rec: dict[str, Any]) -> None:
        arrays = rec.get("arrays")
        if arrays is not None:
            write_npz(self.dir / f"{rec['id']}.npz", **arrays)
        write_json(self.dir / f"{rec['id']}.json", {k: v for k, v in rec.items() if k != "arrays"})


class _Progress:
    """A progress bar (tqdm) on a terminal: done, failed, remaining; silent otherwise."""

    def __init__(self, total: int, show: bool | None):
        show = sys.stderr.isatty() if show is None else show
        self.bar = None
        self.failed = 0
        if show and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="run", file=sys.stderr, dynamic_ncols=True)
            self._post()

    def _post(self):
        self.bar.set_postfix_str(f"failed {self.failed}, remaining {self.bar.total - self.bar.n}")

    def update(self, rec: dict[str, Any]) -> None:
        self.failed += rec["status"] != "ok"
        if self.bar is not None:
            self.bar.update(1)
            self._post()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _client(study: Study, scheduler: str | None, n_workers: int | None, client):
    """(client, cluster description, close function)."""
    from dask.distributed import Client, LocalCluster

    if client is not None:
        return client, {"kind": "client", "scheduler": client.scheduler.address}, lambda: None
    address = scheduler if scheduler is not None else study.data["scheduler"]
    if address:
        try:
            c = Client(address, timeout=SCHEDULER_TIMEOUT)
        except OSError as exc:
            raise SchedulerUnreachable(f"no Dask scheduler at {address!r} ({exc}); start one (dask scheduler) or "
                                       "give another address (scheduler = ... in the study, --scheduler)") from None
        return c, {"kind": "existing", "scheduler": address}, c.close
    cores = os.cpu_count() or 1
    n = n_workers or study.data["n_workers"] or cores
    blas = max(1, cores // (n * study.data["threads_per_worker"]))
    # in each worker process before it loads the solver's libraries (Dask's default is 1)
    cluster = LocalCluster(n_workers=n, threads_per_worker=study.data["threads_per_worker"], processes=True,
                           dashboard_address=":0", env={k: str(blas) for k in BLAS_THREADS})
    c = Client(cluster)

    def close():
        c.close()
        cluster.close()

    return c, {"kind": "LocalCluster", "scheduler": cluster.scheduler_address, "blas_threads": blas}, close


def _placement(client, todo: list[dict[str, Any]]) -> list[list[str] | None]:
    """Preferred worker per task: with at least as many models as workers, the runs of
    one model go to one worker (built once there); otherwise anywhere (each worker builds
    each model once)."""
    from .worker import model_key

    workers = sorted(client.scheduler_info().get("workers", {}))
    keys = list(dict.fromkeys(model_key(t["case"]) for t in todo))
    if len(workers) < 2 or len(keys) < len(workers):
        return [None] * len(todo)
    where = {k: [workers[i % len(workers)]] for i, k in enumerate(keys)}
    return [where[model_key(t["case"])] for t in todo]


def _submit(client, todo: list[dict[str, Any]], store: RecordStore, progress: _Progress) -> list[dict[str, Any]]:
    from dask.distributed import as_completed

    if not todo:
        return []
    # a task that keeps its run directory writes it beside its record (OUT/runs/<id>/)
    todo = [{**t, "run_dir": str(store.dir / t["id"])} if t.get("keep_run") else t for t in todo]
    futures = [client.submit(execute, t, key=f"exutorso-run-{t['id']}", pure=False, priority=t.get("priority", 0),
                             **({"workers": w, "allow_other_workers": True} if w else {}))
               for t, w in zip(todo, _placement(client, todo))]
    by_key = {f.key: t for f, t in zip(futures, todo)}
    done = []
    for fut in as_completed(futures):
        t = by_key[fut.key]
        try:
            rec = fut.result()
        except Exception as exc:  # noqa: BLE001 - e.g. the worker died (KilledWorker): the run failed
            rec = {"id": t["id"], "index": t["index"], "group": t["group"], "values": t["values"],
                   "params": t["params"], "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                   "timings_s": {}}
        store.put(rec)
        progress.update(rec)
        done.append(rec)
        fut.release()
    return done


def _phase(client, tasks: list[dict[str, Any]], store: RecordStore, retry_failed: bool, show: bool | None,
           counts: dict[str, int], reused: set[str]) -> list[dict[str, Any]]:
    have = {t["id"]: store.get(t["id"]) for t in tasks}
    todo = [t for t in tasks if have[t["id"]] is None or (retry_failed and have[t["id"]]["status"] != "ok")]
    counts["reused"] += len(tasks) - len(todo)
    reused.update(set(have) - {t["id"] for t in todo})
    progress = _Progress(len(todo), show)
    try:
        fresh = {r["id"]: r for r in _submit(client, todo, store, progress)}
    finally:
        progress.close()
    counts["run"] += len(fresh)
    return [fresh.get(t["id"]) or have[t["id"]] for t in tasks]


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for p in ("exudyn", "numpy", "scipy", "dask", "distributed", "SALib", "pyarrow", "xarray", "pandas"):
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = "not installed"
    return out


def run_study(study: Study, out_dir: str | Path, scheduler: str | None = None, n_workers: int | None = None,
              client=None, retry_failed: bool = False, progress: bool | None = None) -> StudyResult:
    """Run (or resume) a study and write its folder ``out_dir``.

    scheduler    : address of an existing Dask scheduler (default: ``study.scheduler``;
                   empty: a LocalCluster of ``n_workers`` processes, default one per core)
    client       : an existing ``dask.distributed.Client`` (overrides both)
    retry_failed : also re-run the runs recorded as failed
    progress     : progress bar (default: when stderr is a terminal)
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "study.resolved.toml", dumps_toml(study.data))
    write_text(out / "case.resolved.toml", dumps_toml(study.case.data))
    store = RecordStore(out)
    counts = {"reused": 0, "run": 0}
    reused: set[str] = set()
    c, cluster, close = _client(study, scheduler, n_workers, client)
    try:
        cluster["n_workers"] = len(c.scheduler_info().get("workers", {}))
        task_list = plans.tasks(study)
        records = _phase(c, task_list, store, retry_failed, progress, counts, reused)
        if plans.needs_base(study):  # the runs that depend on the first one (records[0])
            first = {r["id"]: r for r in records}
            task_list = plans.tasks(study, base_record=records[0])
            rest = _phase(c, [t for t in task_list if t["id"] not in first], store, retry_failed, progress, counts,
                          reused)
            more = {r["id"]: r for r in rest}
            records = [first[t["id"]] if t["id"] in first else more[t["id"]] for t in task_list]
    finally:
        close()
    t_runs = time.perf_counter() - t_start
    tab = tables.write(out, study, records)
    ana = analysis.analyse(study, records, tab)
    analysis.write(out, study, ana)
    n_ok = sum(r["status"] == "ok" for r in records)
    summary = {
        "exutorso_version": __version__,
        "packages": _versions(),
        "study": study.data,
        "study_file": str(study.path) if study.path else "",
        "plugins": next((r["plugins"] for r in records if r.get("plugins")), {}),
        "cluster": cluster,
        "counts": {"runs": len(records), "ok": n_ok, "failed": len(records) - n_ok, **counts},
        "failed": [{"id": r["id"], "error": r["error"]} for r in records if r["status"] != "ok"],
        "timings_s": {"runs": t_runs, "total": time.perf_counter() - t_start},
        "files": {"table": "table.parquet", "features": "features.nc", "runs": "runs/"},
        "analysis": ana,
        "resolved_case": study.case.data,
    }
    write_json(out / "study.json", summary)
    return StudyResult(study=study, records=records, analysis=ana, summary=summary, out_dir=out,
                       reused=frozenset(reused))
