"""What an engine returns, and the quantities derived from an equilibrium."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..geometry.features import axial_rotation, cobb_angle
from ..geometry.subject import VERTEBRAE


@dataclass
class SolveSettings:
    """Settings of a static solve (from the case's ``[solve]`` table).

    q0 : (ndof,) optional initial state (the engine's generalized coordinates, e.g.
         ``Equilibrium.q`` of a nearby solve of the same model geometry): a warm start.
         An engine that uses it starts its Newton loop there and tries the full load in
         one step; ``None`` starts from rest.
    """

    load_steps: int = 2
    rel_tol: float = 1e-10
    abs_tol: float = 1e-9
    max_iterations: int = 30
    options: dict[str, Any] = field(default_factory=dict)
    #: initial coordinates in the engine's own layout (a warm start), or None for the rest state
    q0: Any = None

    @classmethod
    def from_case(cls, case) -> "SolveSettings":
        s = case.data["solve"]
        return cls(s["load_steps"], s["rel_tol"], s["abs_tol"], s["max_iterations"], dict(s["options"]))


@dataclass
class Equilibrium:
    """A static equilibrium.

    q              : (ndof,) generalized coordinates of the engine (see its docs)
    position       : (n_bones, 3) centres of mass [m]
    rotation       : (n_bones, 3, 3) bone rotations relative to rest
    nodes          : (n_nodes, 3) tissue node positions [m], or None
    reactions      : list of {'bone', 'dof', 'value'} support reactions (generalized forces) [N, N*m]
    converged, newton_iterations, residual_norm : solver outcome (residual in N, N*m)
    timings        : seconds per phase
    engine         : extra engine-specific data (not serialised)
    """

    q: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    nodes: np.ndarray | None
    reactions: list[dict[str, Any]]
    converged: bool
    newton_iterations: int
    residual_norm: float
    timings: dict[str, float]
    engine: dict[str, Any] = field(default_factory=dict)


def rest_state(model) -> Equilibrium:
    """The rest configuration as an Equilibrium-like record (for rest features)."""
    nb = model.n_bones
    return Equilibrium(
        q=np.zeros(model.n_dof),
        position=model.com.copy(),
        rotation=np.broadcast_to(np.eye(3), (nb, 3, 3)).copy(),
        nodes=None if model.tissue is None else np.array(model.tissue.mesh.nodes),
        reactions=[],
        converged=True,
        newton_iterations=0,
        residual_norm=0.0,
        timings={},
    )


def feature_points(model, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``(n_corners, 3)`` OBB corners moved rigidly with their bones [m]."""
    F = model.features
    return position[F.bone_index] + np.einsum("nij,nj->ni", rotation[F.bone_index], F.local)


def spine_angles(model, rotation: np.ndarray) -> dict[str, Any]:
    """Cobb angle (frontal), end vertebrae and apical axial rotation for bone rotations."""
    R = rotation[model.vertebrae]
    sup = np.einsum("nij,nj->ni", R, model.endplate_sup)
    inf = np.einsum("nij,nj->ni", R, model.endplate_inf)
    cobb, upper, lower = cobb_angle(sup, inf, VERTEBRAE)
    frames = R @ model.vertebra_frames
    rot = [axial_rotation(f) for f in frames]
    i0, i1 = VERTEBRAE.index(upper), VERTEBRAE.index(lower)
    seg = range(min(i0, i1), max(i0, i1) + 1)
    apex = max(seg, key=lambda i: abs(rot[i]))
    return {
        "cobb_deg": cobb,
        "upper_end": upper,
        "lower_end": lower,
        "axial_rotation_deg": dict(zip(VERTEBRAE, rot)),
        "apical_vertebra": VERTEBRAE[apex],
        "apical_axial_rotation_deg": rot[apex],
    }
