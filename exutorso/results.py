"""Result files of a run, written atomically.

``DIR/result.json``       summary: model sizes, load, Cobb angles, solver outcome, timings,
                          plugins (name, version), the resolved case
``DIR/features.npz``      ``z_rest``, ``z_loaded`` (n_corners, 3) [m], ``bone`` (n_corners,)
``DIR/case.resolved.toml`` the case with every default filled in (re-runnable as it is)
``DIR/failed_state.npz``  instead of ``features.npz`` when the solve did not reach
                          equilibrium: the last equilibrium on the load path (``q``,
                          ``load_factor``, ``z_last_equilibrium``), not a result

Each file is first written to a temporary file in ``DIR`` and then renamed, so a file
is either complete or absent; a failed run leaves no result file behind. The folder as a
whole is written through :class:`exutorso.rundir.RunDirectory` (staged, then renamed).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


def _umask() -> int:
    """The process's file-mode creation mask (read without changing it where the system
    tells it: ``os.umask`` alone sets it, and another thread could create a file meanwhile)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # as an ordinary open() would (mkstemp makes it 0600)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: Path, obj: dict) -> None:
    _atomic_write(Path(path), (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def npz_bytes(**arrays: np.ndarray) -> bytes:
    """The bytes of an ``.npz`` (as :func:`numpy.savez`, readable by :func:`numpy.load`)
    with fixed member timestamps, so the same arrays give the same file bit for bit."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
    return buf.getvalue()


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    _atomic_write(Path(path), npz_bytes(**arrays))


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    _atomic_write(Path(path), data)


def write_text(path: Path, text: str) -> None:
    _atomic_write(Path(path), text.encode())


def read_results(directory: str | Path) -> dict[str, Any]:
    """Read a run directory: ``{'result': dict, 'features': dict of arrays, ...}``."""
    d = Path(directory)
    rfile = d / "result.json"
    if not rfile.is_file():
        raise FileNotFoundError(f"{d} holds no result.json (not a run directory, or the run failed)")
    out: dict[str, Any] = {"result": json.loads(rfile.read_text())}
    for name in ("features", "sensitivity"):
        f = d / f"{name}.npz"
        if f.is_file():
            with np.load(f, allow_pickle=False) as z:
                out[name] = {k: z[k] for k in z.files}
    return out
