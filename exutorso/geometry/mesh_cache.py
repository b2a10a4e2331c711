"""Tissue meshes cached on disk, keyed by everything they depend on.

A carved mesh (:mod:`~exutorso.geometry.carve`) takes a minute or more to make and is the
same, bit for bit, for the same input and library versions. It is stored once under
:func:`cache_dir` as ``<key>.npz`` (:func:`cache_key`: the skin's
and every bone's vertices and faces, the size field, the gap and the versions of Netgen,
scikit-image, gpytoolbox, NumPy, SciPy, trimesh and the pipeline), and every later run, study sample
or test with the same key loads it (well under a second). A file is written to a temporary
name and renamed, so a cache entry is whole or absent; two processes that make the same
mesh at once both write it, and the last rename wins with the same bytes.

The embedded mesh (the paper's, :func:`embedded_mesh_cached`) takes about a second at the
default size, and every run, test or study sample of the same subject at the same mesh
settings makes the same one; its key adds the source of the geometry package (so any change
to the mesher is a new key) to the inputs, the settings and the library versions.

``EXUTORSO_MESH_CACHE`` names the folder (default: ``$XDG_CACHE_HOME/exutorso/meshes``,
else ``~/.cache/exutorso/meshes``); ``EXUTORSO_MESH_CACHE=off`` turns the cache off.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def cache_dir() -> Path | None:
    """The cache folder, or ``None`` when ``EXUTORSO_MESH_CACHE=off``."""
    env = os.environ.get("EXUTORSO_MESH_CACHE", "")
    if env.lower() in ("off", "0", "none", "false"):
        return None
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "exutorso" / "meshes"


def _store(path: Path, arrays: dict[str, np.ndarray], rec: dict) -> None:
    """Write ``arrays`` to ``path`` whole or not at all (a temporary name, then a rename);
    a failure is logged and noted in ``rec``, never raised."""
    # written here, not by exutorso.results (its atomic writer is a layer above geometry)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem[:12]}-", suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as exc:  # a read-only or full disk costs the next run a mesh, nothing else
        if tmp is not None and os.path.exists(tmp):  # no half-written entry left behind
            os.unlink(tmp)
        log.warning("mesh cache: could not store %s (%s)", path, exc)
        rec["store_error"] = str(exc)


def _hash_geometry(h, skin, subject) -> None:
    """Feed ``h`` the skin's and every bone's vertices and faces (bit for bit) and the bones'
    names and kinds: the geometry every tissue mesh is made of."""
    for arr in (np.asarray(skin.vertices, dtype=np.float64), np.asarray(skin.faces, dtype=np.int64)):
        h.update(np.ascontiguousarray(arr).tobytes())
    for b in subject.bones:
        h.update(f"{b.name}|{b.kind}|".encode())
        h.update(np.ascontiguousarray(np.asarray(b.mesh.vertices, dtype=np.float64)).tobytes())
        h.update(np.ascontiguousarray(np.asarray(b.mesh.faces, dtype=np.int64)).tobytes())


def library_versions() -> dict[str, str]:
    """The versions of the libraries whose output the carved mesh depends on."""
    from importlib.metadata import version

    from .carve_spec import MESHER_VERSION

    out = {"exutorso.carve": MESHER_VERSION}
    for pkg in ("netgen-mesher", "scikit-image", "gpytoolbox", "numpy", "scipy", "trimesh"):
        try:
            out[pkg] = version(pkg)
        except Exception:  # not installed: the mesher will say so when it runs
            out[pkg] = "missing"
    return out


def cache_key(skin, subject, sizes, gap: float | None = None) -> str:
    """SHA-256 over everything the carved mesh depends on: the skin's and every bone's
    vertices and faces (bit for bit), the bones' names and kinds, the size field
    (:class:`~exutorso.geometry.carve_spec.MeshSizes`), the gap and the library versions."""
    import hashlib
    from dataclasses import asdict

    from .carve_spec import GAP_M

    h = hashlib.sha256()
    _hash_geometry(h, skin, subject)
    h.update(json.dumps({"sizes": asdict(sizes), "gap": GAP_M if gap is None else gap, "libs": library_versions()},
                        sort_keys=True).encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """SHA-256 of the geometry package's source: the embedded mesher's code, in its key (read
    once per process: the code that runs is the code that was imported)."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def embedded_key(skin, subject, settings: dict) -> str:
    """SHA-256 over everything the embedded mesh depends on: the skin's and every bone's
    vertices and faces (bit for bit), the bones' names and kinds, the mesher ``settings``
    (target edge, bone spacing, seed, skin spacing and relaxation, bond), the geometry
    package's source and the versions of NumPy, SciPy and trimesh."""
    import hashlib
    from importlib.metadata import version

    h = hashlib.sha256(b"embedded|")
    _hash_geometry(h, skin, subject)
    libs = {pkg: version(pkg) for pkg in ("numpy", "scipy", "trimesh")}
    h.update(json.dumps({"settings": settings, "libs": libs, "source": _source_digest()}, sort_keys=True,
                        default=float).encode())
    return h.hexdigest()


def _through_cache(key: str | None, make, pack, unpack):
    """``(value, record)``: ``unpack(npz)`` of the entry ``key`` when the cache holds it, else
    ``make()``, stored as ``pack(value)``. No cache folder or no key: made, not stored. A
    damaged entry is made again (and replaced), never used. The record says ``hit``, ``key``,
    ``path`` and ``load_s`` or ``make_s``."""
    import time

    folder = cache_dir()
    path = folder / f"{key}.npz" if (folder is not None and key is not None) else None
    t0 = time.perf_counter()
    if path is not None and path.exists():
        try:
            with np.load(path) as z:
                value = unpack(z)
            return value, {"hit": True, "key": key, "path": str(path), "load_s": time.perf_counter() - t0}
        except Exception as exc:  # a damaged entry is made again (and replaced), never used
            log.warning("mesh cache: %s is unreadable (%s); meshing again", path, exc)
    value = make()
    rec = {"hit": False, "key": key, "path": str(path) if path else None, "make_s": time.perf_counter() - t0}
    if path is not None:
        _store(path, pack(value), rec)
    return value, rec


def _tet_arrays(mesh) -> dict[str, np.ndarray]:
    """A :class:`~exutorso.geometry.tetmesh.TetMesh` as the arrays of a cache entry."""
    return dict(nodes=np.asarray(mesh.nodes, dtype=np.float64), tets=np.asarray(mesh.tets, dtype=np.int64),
                bone=np.asarray(mesh.bone, dtype=np.int64), skin_faces=np.asarray(mesh.skin_faces, dtype=np.int64),
                sample_node=np.asarray(mesh.sample_node, dtype=np.int64),
                quality=np.frombuffer(json.dumps(mesh.quality, sort_keys=True).encode(), dtype=np.uint8))


def _tet_mesh(z):
    """The :class:`~exutorso.geometry.tetmesh.TetMesh` of a cache entry (:func:`_tet_arrays`)."""
    from .tetmesh import TetMesh

    return TetMesh(nodes=z["nodes"], tets=z["tets"], bone=z["bone"], skin_faces=z["skin_faces"],
                   quality=json.loads(bytes(z["quality"]).decode()), sample_node=z["sample_node"])


def embedded_mesh_cached(skin, subject, settings: dict, make):
    """``(TetMesh, cache record)`` of the embedded mesh of ``subject`` in ``skin`` at
    ``settings``: loaded from the cache when its key (:func:`embedded_key`) is there, else
    ``make()`` and stored (:func:`_through_cache`; with the cache off, the record's key is
    None)."""
    key = embedded_key(skin, subject, settings) if cache_dir() is not None else None
    return _through_cache(key, make, _tet_arrays, _tet_mesh)


def _pack(mesh, surfaces) -> dict[str, np.ndarray]:
    sv = [np.asarray(s.vertices, dtype=np.float64) for s in surfaces]
    sf = [np.asarray(s.faces, dtype=np.int64) for s in surfaces]
    return dict(
        **_tet_arrays(mesh),
        surf_vertices=np.concatenate(sv) if sv else np.zeros((0, 3)),
        surf_faces=np.concatenate(sf) if sf else np.zeros((0, 3), dtype=np.int64),
        surf_nv=np.array([len(v) for v in sv], dtype=np.int64), surf_nf=np.array([len(f) for f in sf], dtype=np.int64),
        surf_index=np.array([s.index for s in surfaces], dtype=np.int64),
    )


def _unpack(z, names, kinds):
    from .carve import BoneSurface

    mesh = _tet_mesh(z)
    q = mesh.quality
    surfaces, ov, of = [], 0, 0
    for i, nv, nf in zip(z["surf_index"], z["surf_nv"], z["surf_nf"]):
        info = q.get("bone_surfaces", {}).get(names[i], {})
        surfaces.append(BoneSurface(int(i), names[i], kinds[i], z["surf_vertices"][ov:ov + nv],
                                    z["surf_faces"][of:of + nf], float(info.get("volume_ratio") or np.nan),
                                    float(info.get("time_s", 0.0)), int(info.get("passes", 1)),
                                    float(info.get("size_m", np.nan))))
        ov, of = ov + nv, of + nf
    return mesh, surfaces


def carved_mesh_cached(skin, subject, sizes, *, gap: float | None = None):
    """``(TetMesh, bone surfaces, cache record)`` of the carved mesh of ``subject`` in
    ``skin``: loaded from the cache when its key is there, else made
    (:func:`~exutorso.geometry.carve.carved_mesh`) and stored. The record says
    ``hit``, ``key``, ``path`` and ``load_s`` or ``make_s``."""
    from . import carve

    gap = carve.GAP_M if gap is None else gap
    names, kinds = [b.name for b in subject.bones], [b.kind for b in subject.bones]
    (mesh, surfaces), rec = _through_cache(cache_key(skin, subject, sizes, gap),
                                           lambda: carve.carved_mesh(skin, subject, sizes, gap=gap),
                                           lambda v: _pack(*v), lambda z: _unpack(z, names, kinds))
    return mesh, surfaces, rec
