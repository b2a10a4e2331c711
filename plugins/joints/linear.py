"""The paper's joint law: linear, anisotropic, decoupled in the joint frame.

    E = 1/2 d^T diag(k_x, k_y, k_z) d + 1/2 theta^T diag(k_alpha, k_beta, k_gamma) theta

with ``d`` the translation of the child attachment point in the joint frame and
``theta`` the rotation vector of the relative joint rotation (docs/theory.md, "Joint law").
Symmetric: the same stiffness in tension and compression, flexion and extension.
"""

from __future__ import annotations

import numpy as np

from exutorso.contracts import Configurable


class LinearAxisAngle(Configurable):
    kind = "joint_law"
    name = "linear_axis_angle"
    version = "0.1.0"
    options: dict = {}
    parameters: dict = {}  # only the stiffness k, which every law receives (kv_*, kr_*, ks_*, k.<...>)

    def energy(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        return 0.5 * np.sum(k * u * u, axis=-1)

    def wrench(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        return k * u

    def tangent(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        n = u.shape[0]
        H = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        H[:, idx, idx] = k
        return H

    def wrench_dk(self, u: np.ndarray, k: np.ndarray) -> np.ndarray:
        n = u.shape[0]
        D = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        D[:, idx, idx] = u
        return D
