"""Netgen for the carved mesher (:mod:`exutorso.geometry.carve`), in processes of its own:
its surface mesher (:func:`_surface_mesh`, in a forked process, because on some inputs it
aborts the process it runs in) and the steps that call it, each logged first (:func:`_stage`,
which the parent quotes if the mesher's child process dies) and with any Netgen error turned
into a :class:`~exutorso.geometry.carve_spec.CarveError` naming the step (:func:`_step`).
Netgen works in millimetres here (its tolerances are absolute).
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np
import trimesh

from .carve_spec import CarveError

#: Netgen STL parameters of the surface meshes: no extra refinement by the distance to
#: chart boundaries (on the rebuilt sternum at 4 mm it doubled the triangles, 22,590 against
#: 12,016). Switching off the refinement at short feature lines as well (``linelengthfac =
#: None``) made Netgen abort on the rebuilt sternum.
_STL_KW = dict(chartdistfac=None)


def _stage(what: str) -> None:
    """Say in the mesher's log which step runs (the parent quotes it if the child dies)."""
    print(f"@stage {what}", flush=True)


@contextlib.contextmanager
def _step(what: str):
    """A step that calls Netgen: logged first, and any error it raises becomes a
    :class:`CarveError` naming ``what``."""
    _stage(what)
    try:
        yield
    except CarveError:
        raise
    except Exception as exc:
        raise CarveError(f"{what}: Netgen failed ({type(exc).__name__}: {exc})") from None


def _netgen():
    import netgen.meshing as nm

    nm.SetMessageImportance(0)
    return nm


class _NetgenAborted(CarveError):
    """Netgen's surface mesher aborted the process it ran in (a forked one)."""


def _surface_mesh(V_mm: np.ndarray, F: np.ndarray, h_mm: float, what: str,
                  restrict: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Netgen's surface mesh of the closed surface ``(V_mm, F)`` (outward) at size ``h_mm``
    (smaller at the ``restrict`` points): ``(points (n, 3) mm, triangles (f, 3), outward)``.
    Netgen runs in a forked process: on some inputs its STL mesher aborts the process
    ("GetChartNr(-1) not possible"), which here raises :class:`_NetgenAborted`, so that the
    caller can try another contour."""
    import multiprocessing
    import pickle

    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)

    def run():
        try:
            out = _surface_mesh_here(V_mm, F, h_mm, what, restrict)
        except Exception as exc:  # a Netgen exception: sent back, raised in the parent
            out = CarveError(str(exc)) if not isinstance(exc, CarveError) else exc
        send.send_bytes(pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))
        send.close()
        os._exit(0)

    proc = ctx.Process(target=run)
    proc.start()
    send.close()
    try:
        data = recv.recv_bytes()
    except EOFError:
        data = None
    proc.join()
    if data is None:
        raise _NetgenAborted(f"{what}: Netgen aborted (exit code {proc.exitcode})")
    out = pickle.loads(data)
    if isinstance(out, Exception):
        raise out
    return out


def _surface_mesh_here(V_mm, F, h_mm, what, restrict):
    nm = _netgen()
    from netgen.stl import STLGeometry

    with tempfile.TemporaryDirectory() as d, _step(what):
        fn = os.path.join(d, "surface.stl")
        trimesh.Trimesh(V_mm, F, process=False).export(fn)
        geo = STLGeometry(fn)
        mp = nm.MeshingParameters(maxh=float(h_mm), grading=0.3, perfstepsend=nm.MeshingStep.MESHSURFACE)
        if restrict is not None:
            pts, hr = restrict
            for x in pts:
                mp.RestrictH(x=float(x[0]), y=float(x[1]), z=float(x[2]), h=float(hr))
        m = geo.GenerateMesh(mp, **_STL_KW)
        P = np.array(m.Coordinates(), dtype=float)
        T = np.array([[v.nr - 1 for v in e.vertices] for e in m.Elements2D()], dtype=np.int64)
    used = np.unique(T)
    remap = np.full(len(P), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    P, T = P[used], remap[T]
    s = trimesh.Trimesh(P, T, process=False)
    if not s.is_watertight:
        raise CarveError(f"{what}: Netgen's surface mesh is not closed")
    if s.volume < 0:
        T = T[:, ::-1]
    return P, T
