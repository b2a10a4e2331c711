"""Joint topology, joint frames and default stiffness of the torso skeleton.

61 joints (docs/theory.md, "Joint law"; an interpretation): 17 intervertebral (T1-T2 ... L4-L5,
L5-pelvis), 24 rib-vertebra (rib i of each side with vertebra Ti), 20 rib-sternum (ribs
1-10 of each side; 11 and 12 float).

Frames (docs/theory.md, "Joint law"; bones have the identity rotation at rest, so a frame in the
parent's local axes equals the global one at rest):

* Intervertebral: parent = the caudal bone, child = the cranial one. Origin at the
  midpoint of the two centres of mass; Y along the line from the parent's to the
  child's centre of mass; X = Y x e_Z normalised (in the global frontal plane,
  orthogonal to Y, towards the subject's left); Z = X x Y (anterior).
* Rib-vertebra (parent vertebra, child rib) and rib-sternum (parent rib, child sternum
  with its costal cartilages): origin at the midpoint of the closest points of the two
  bones' surfaces; X along the rib's centre line there (first principal axis of the rib
  vertices within ``RIB_AXIS_RADIUS`` of the origin), pointing from the parent's side to
  the child's; Y the component of the global vertical orthogonal to X; Z = X x Y.

Default stiffness: Table 1 of the paper (Ignasiak et al. 2016 for the segments), in SI
(N/m, N*m/rad). Segments whose cranial vertebra is thoracic (T1-T2 ... T12-L1) use the
thoracic row, L1-L2 ... L5-pelvis the lumbar row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..geometry.subject import VERTEBRAE, Subject

COMPONENTS = ("x", "y", "z", "alpha", "beta", "gamma")
JOINT_TYPES = ("thoracic", "lumbar", "rib_vertebra", "rib_sternum")

#: Paper Table 1, translation kN/m and rotation N*m/rad, converted to N/m and N*m/rad.
TABLE1 = {
    "thoracic": np.array([262e3, 1720e3, 262e3, 154.0, 137.0, 154.0]),
    "lumbar": np.array([245e3, 1720e3, 245e3, 143.0, 498.0, 149.0]),
    "rib_vertebra": np.array([53.9e3, 123e3, 123e3, 9.7, 6.87, 6.87]),
    "rib_sternum": np.array([51.85e3, 8e3, 8e3, 9.7, 2.29, 2.29]),
}
#: Parameter-ratio group prefix of each joint type (docs/theory.md, "Joint law").
GROUP_PREFIX = {"thoracic": "kv", "lumbar": "kv", "rib_vertebra": "kr", "rib_sternum": "ks"}

RIB_AXIS_RADIUS = 0.025  # m
N_STERNAL_RIBS = 10


@dataclass
class JointSet:
    """All joints of a model, as arrays (one row per joint).

    names  : (n,) joint names, e.g. 'T1-T2', 'T1-rib_L1', 'rib_L1-sternum'
    types  : (n,) one of JOINT_TYPES
    parent : (n,) bone index of the parent
    child  : (n,) bone index of the child
    origin : (n, 3) joint origin at rest [m]
    R0     : (n, 3, 3) joint frame at rest (columns X, Y, Z), in the parent's frame
    r_p    : (n, 3) origin relative to the parent's centre of mass, parent frame [m]
    r_c    : (n, 3) origin relative to the child's centre of mass, child frame [m]
    kbar   : (n, 6) default stiffness [N/m, N*m/rad]
    """

    names: list[str]
    types: list[str]
    parent: np.ndarray
    child: np.ndarray
    origin: np.ndarray
    R0: np.ndarray
    r_p: np.ndarray
    r_c: np.ndarray
    kbar: np.ndarray

    def __len__(self) -> int:
        return len(self.names)


def _frame_from_xy(x: np.ndarray, y_hint: np.ndarray) -> np.ndarray:
    x = x / np.linalg.norm(x)
    y = y_hint - np.dot(y_hint, x) * x
    ny = np.linalg.norm(y)
    if ny < 1e-8:
        raise ValueError("joint frame: X axis is parallel to the vertical; cannot build the frame")
    y = y / ny
    z = np.cross(x, y)
    return np.column_stack([x, y, z])


def intervertebral_frame(com_parent: np.ndarray, com_child: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin and frame of an intervertebral joint (see the module docstring)."""
    y = com_child - com_parent
    ny = np.linalg.norm(y)
    if ny < 1e-6:
        raise ValueError("intervertebral joint: the two centres of mass coincide")
    y = y / ny
    x = np.cross(y, np.array([0.0, 0.0, 1.0]))
    nx = np.linalg.norm(x)
    if nx < 1e-8:
        raise ValueError("intervertebral joint: the centre line is antero-posterior; X is undefined")
    x = x / nx
    z = np.cross(x, y)
    return 0.5 * (com_parent + com_child), np.column_stack([x, y, z])


class _Surface:
    """Exact closest points on a triangle surface (:meth:`closest`).

    The closest point of a query lies no farther than its nearest vertex (distance ``d``),
    so a face that can hold it has its centroid within ``d + r`` (``r`` the face's
    circumradius about the centroid): such faces are found with a k-d tree of the face
    centroids, filtered by their own radius, and the point-triangle problem is solved on
    all of them at once (``trimesh.triangles.closest_point``). Exact, like
    ``trimesh.proximity.closest_point``, whose candidate search can miss the nearest face
    by a little (measured: 1.3 um on a capsule) and which rebuilds caches on every call."""

    def __init__(self, mesh: trimesh.Trimesh):
        from scipy.spatial import cKDTree

        self.v = np.array(mesh.vertices, dtype=float)
        self.tri = self.v[np.asarray(mesh.faces)]
        self.c = self.tri.mean(axis=1)
        self.r = np.linalg.norm(self.tri - self.c[:, None], axis=2).max(axis=1)
        self.vtree, self.ctree = cKDTree(self.v), cKDTree(self.c)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(points on the surface (n, 3), distances (n,))``."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        d_v, _ = self.vtree.query(p)
        qi, fi = [], []
        for i, near in enumerate(self.ctree.query_ball_point(p, d_v + self.r.max() * (1 + 1e-9))):
            near = np.asarray(near, dtype=np.int64)
            near = near[np.linalg.norm(self.c[near] - p[i], axis=1) <= (d_v[i] + self.r[near]) * (1 + 1e-9)]
            qi.append(np.full(len(near), i))
            fi.append(near)
        qi, fi = np.concatenate(qi), np.concatenate(fi)
        cp = trimesh.triangles.closest_point(self.tri[fi], p[qi])
        dist = np.linalg.norm(cp - p[qi], axis=1)
        order = np.lexsort((dist, qi))  # per query, the nearest first
        first = order[np.r_[True, qi[order][1:] != qi[order][:-1]]]
        return cp[first], dist[first]


def _surface(mesh) -> _Surface:
    return mesh if isinstance(mesh, _Surface) else _Surface(mesh)


def closest_surface_points(a, b, n_candidates: int = 24) -> tuple[np.ndarray, np.ndarray, float]:
    """Closest pair of points between two surfaces (``trimesh.Trimesh``, or :class:`_Surface`
    to reuse its trees): ``(point on a, point on b, distance)``.

    Candidates are the vertices of each mesh nearest to the other's vertices (k-d trees);
    they are projected exactly onto the other surface (:class:`_Surface`) and the best
    pair is refined by alternating projections.
    """
    sa, sb = _surface(a), _surface(b)
    best = None
    for src, dst, flip in ((sa, sb, False), (sb, sa, True)):
        d, _ = dst.vtree.query(src.v)
        cand = src.v[np.argsort(d)[:n_candidates]]
        proj, dist = dst.closest(cand)
        i = int(np.argmin(dist))
        pair = (proj[i], cand[i]) if flip else (cand[i], proj[i])
        if best is None or dist[i] < best[2]:
            best = (pair[0], pair[1], float(dist[i]))
    qa, qb, _ = best
    for _ in range(3):
        qa = sa.closest(np.asarray(qb)[None])[0][0]
        qb = sb.closest(np.asarray(qa)[None])[0][0]
    return np.asarray(qa), np.asarray(qb), float(np.linalg.norm(qa - qb))


def rib_frame(rib, other, rib_is_parent: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Origin, frame and surface gap of a rib joint (see the module docstring); ``rib`` and
    ``other``: ``trimesh.Trimesh`` or :class:`_Surface`."""
    rib = _surface(rib)
    qr, qo, gap = closest_surface_points(rib, other)
    origin = 0.5 * (qr + qo)
    v = rib.v
    near = v[np.linalg.norm(v - origin, axis=1) < RIB_AXIS_RADIUS]
    if len(near) < 6:
        raise ValueError(
            f"rib joint at {origin}: fewer than 6 rib vertices within {RIB_AXIS_RADIUS} m; refine the rib mesh"
        )
    c = near.mean(axis=0)
    _, _, vt = np.linalg.svd(near - c, full_matrices=False)
    x = vt[0]
    # towards the child: for a rib parent the child (sternum) lies beyond the rib end
    into_rib = c - origin
    if np.dot(x, into_rib) < 0:
        x = -x
    if rib_is_parent:
        x = -x
    return origin, _frame_from_xy(x, np.array([0.0, 1.0, 0.0])), gap


def build_joints(subject: Subject) -> JointSet:
    """The 61 joints of the paper's skeleton for a subject."""
    idx = {b.name: i for i, b in enumerate(subject.bones)}
    for name in list(VERTEBRAE) + ["pelvis", "sternum"]:
        if name not in idx:
            raise ValueError(f"subject {subject.name!r} lacks the bone {name!r}")
    com = np.array([b.com for b in subject.bones])
    names, types, par, chi, org, frames = [], [], [], [], [], []

    spine = list(VERTEBRAE) + ["pelvis"]
    for upper, lower in zip(spine[:-1], spine[1:]):
        p, c = idx[lower], idx[upper]
        o, R = intervertebral_frame(com[p], com[c])
        names.append(f"{upper}-{lower}")
        types.append("thoracic" if upper.startswith("T") else "lumbar")
        par.append(p), chi.append(c), org.append(o), frames.append(R)

    surfaces: dict[int, _Surface] = {}  # each bone's closest-point search, built once (a rib has two joints)

    def surf(i: int) -> _Surface:
        if i not in surfaces:
            surfaces[i] = _Surface(subject.bones[i].mesh)
        return surfaces[i]

    for side in ("L", "R"):
        for i in range(1, 13):
            rib = f"rib_{side}{i}"
            if rib not in idx:
                raise ValueError(f"subject {subject.name!r} lacks the bone {rib!r}")
            vert = subject.rib_heads.get(rib, f"T{i}")
            if vert not in idx:
                raise ValueError(f"subject {subject.name!r}: rib {rib!r} articulates with unknown bone {vert!r}")
            o, R, _ = rib_frame(surf(idx[rib]), surf(idx[vert]), rib_is_parent=False)
            names.append(f"{vert}-{rib}")
            types.append("rib_vertebra")
            par.append(idx[vert]), chi.append(idx[rib]), org.append(o), frames.append(R)
    for side in ("L", "R"):
        for i in range(1, N_STERNAL_RIBS + 1):
            rib = f"rib_{side}{i}"
            o, R, _ = rib_frame(surf(idx[rib]), surf(idx["sternum"]), rib_is_parent=True)
            names.append(f"{rib}-sternum")
            types.append("rib_sternum")
            par.append(idx[rib]), chi.append(idx["sternum"]), org.append(o), frames.append(R)

    par = np.array(par)
    chi = np.array(chi)
    org = np.array(org)
    return JointSet(
        names=names,
        types=types,
        parent=par,
        child=chi,
        origin=org,
        R0=np.array(frames),
        r_p=org - com[par],
        r_c=org - com[chi],
        kbar=np.array([TABLE1[t] for t in types]),
    )
