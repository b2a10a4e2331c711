"""Small models with known solutions, for tests, engine comparisons and examples.

These build :class:`~exutorso.model.Model` objects directly (no subject, no case), so
that a solver can be checked against closed forms: one bone on a 6D joint
(``u = K^-1 F`` for small loads), springs in series.
"""

from __future__ import annotations

import numpy as np

from .mechanics.joints import JointSet
from .mechanics.loads import Loads
from .model import Model, Support


def chain_model(
    coms: np.ndarray,
    origins: np.ndarray,
    frames: np.ndarray,
    k: np.ndarray,
    joint_law,
    load_points: np.ndarray | None = None,
    load_forces: np.ndarray | None = None,
    load_bones: np.ndarray | None = None,
) -> Model:
    """A chain of bones 0-1-...-n joined by 6D joints (parent i, child i+1), bone 0 fixed.

    coms    : (n_bones, 3) centres of mass [m]
    origins : (n_bones - 1, 3) joint origins [m]
    frames  : (n_bones - 1, 3, 3) joint frames (columns X, Y, Z)
    k       : (n_bones - 1, 6) stiffness [N/m, N*m/rad]
    loads   : dead point forces on bones (default: on the last bone)
    """
    coms = np.asarray(coms, float)
    nb = len(coms)
    parent = np.arange(nb - 1)
    child = parent + 1
    origins = np.asarray(origins, float)
    joints = JointSet(
        names=[f"J{i}" for i in range(nb - 1)],
        types=["thoracic"] * (nb - 1),
        parent=parent,
        child=child,
        origin=origins,
        R0=np.asarray(frames, float),
        r_p=origins - coms[parent],
        r_c=origins - coms[child],
        kbar=np.asarray(k, float),
    )
    loads = Loads()
    if load_forces is not None:
        lf = np.atleast_2d(np.asarray(load_forces, float))
        lp = np.atleast_2d(np.asarray(load_points, float))
        lb = np.full(len(lf), nb - 1) if load_bones is None else np.asarray(load_bones, int)
        loads = Loads(bone=lb, bone_point=lp, bone_force=lf)
    return Model(
        bone_names=[f"B{i}" for i in range(nb)],
        bone_kinds=["test"] * nb,
        com=coms,
        joints=joints,
        joint_law=joint_law,
        k=np.asarray(k, float).copy(),
        supports=[Support(bone=0, translation=(0, 1, 2), rotation=(0, 1, 2))],
        loads=loads,
    )


def random_frame(rng: np.random.Generator) -> np.ndarray:
    """A random proper rotation matrix."""
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q
