"""``geometry.npz`` of a run folder: what the figures and the ParaView export draw, so
that ``exutorso report`` needs no model build and no solve.

Arrays (SI units, rest geometry unless named ``*_loaded``):

    bone_names (n_bones,) str, bone_kinds (n_bones,) str
    com_rest (n_bones, 3) [m]           centres of mass at rest
    position (n_bones, 3) [m]           centres of mass at equilibrium
    rotation (n_bones, 3, 3) [-]        bone rotations relative to rest at equilibrium
    bone_vertices (nv, 3) [m]           every bone surface, stacked; bone_faces (nf, 3) into it
    bone_vertex_bone (nv,) int          the bone of each vertex
    vertebra_index (17,) int            bone index of T1..L5
    endplate_sup, endplate_inf (17, 3)  unit endplate normals at rest (cranial)
    load_bone (m,) int, load_point (m, 3) [m], load_force (m, 3) [N]   point forces on bones
    with soft tissue: nodes_rest, nodes_loaded (n, 3) [m], tets (t, 4), skin_faces (f, 3)
                      into the nodes, node_bone (n,) (-1 free)
    skin_vertices (k, 3), skin_faces_surface (g, 3): the subject's skin surface when there is
                      no tissue mesh (not deformed: no tissue, no skin motion)

A bone point ``X`` at rest is at ``position[b] + rotation[b] @ (X - com_rest[b])`` loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..results import write_npz


def geometry_arrays(model, eq) -> dict[str, np.ndarray]:
    """The arrays of ``geometry.npz`` for a model and its equilibrium."""
    subj = model.subject
    verts, faces, owner = [], [], []
    off = 0
    for i, name in enumerate(model.bone_names):
        mesh = subj.bone(name).mesh
        verts.append(np.asarray(mesh.vertices, float))
        faces.append(np.asarray(mesh.faces, np.int64) + off)
        owner.append(np.full(len(mesh.vertices), i, np.int64))
        off += len(mesh.vertices)
    L = model.loads
    out = {
        "bone_names": np.array(model.bone_names, dtype=str),
        "bone_kinds": np.array(model.bone_kinds, dtype=str),
        "com_rest": np.asarray(model.com, float),
        "position": np.asarray(eq.position, float),
        "rotation": np.asarray(eq.rotation, float),
        "bone_vertices": np.concatenate(verts),
        "bone_faces": np.concatenate(faces),
        "bone_vertex_bone": np.concatenate(owner),
        "vertebra_index": np.asarray(model.vertebrae, np.int64),
        "endplate_sup": np.asarray(model.endplate_sup, float),
        "endplate_inf": np.asarray(model.endplate_inf, float),
        "load_bone": np.asarray(L.bone, np.int64),
        "load_point": np.asarray(L.bone_point, float).reshape(-1, 3),
        "load_force": np.asarray(L.bone_force, float).reshape(-1, 3),
    }
    if model.tissue is not None and eq.nodes is not None:
        m = model.tissue.mesh
        out.update(nodes_rest=np.asarray(m.nodes, float), nodes_loaded=np.asarray(eq.nodes, float),
                   tets=np.asarray(m.tets, np.int64), skin_faces=np.asarray(m.skin_faces, np.int64),
                   node_bone=np.asarray(m.bone, np.int64))
    elif subj.skin is not None:
        out.update(skin_vertices=np.asarray(subj.skin.vertices, float),
                   skin_faces_surface=np.asarray(subj.skin.faces, np.int64))
    return out


def write_geometry(out_dir: str | Path, model, eq) -> Path:
    path = Path(out_dir) / "geometry.npz"
    write_npz(path, **geometry_arrays(model, eq))
    return path


def solver_history(eq) -> list[dict]:
    """Load steps of a solve for ``result.json``: ``[{'load_factor', 'iterations', 'residual',
    'converged', 'residual_history'}]`` (residual norms [N, N*m] of each Newton iterate; a
    contact brace's force-target phase has ``phase = 'force_target'`` and its tensions).
    The Exudyn backend records one entry per load-step attempt, the reference backend one
    per load step."""
    e = eq.engine or {}
    if e.get("steps"):
        return [{k: s[k] for k in ("load_factor", "iterations", "residual", "converged", "residual_history", "phase",
                                   "strap_tension_from_N", "strap_tension_N")
                 if k in s} for s in e["steps"]]
    if e.get("residuals"):  # reference backend: one residual list per (equal) load step
        hs = e["residuals"]
        n = len(hs)
        return [{"load_factor": (i + 1) / n, "iterations": len(h) - 1, "residual": float(h[-1]),
                 "converged": bool(eq.converged or i < n - 1), "residual_history": [float(v) for v in h]}
                for i, h in enumerate(hs)]
    return []
