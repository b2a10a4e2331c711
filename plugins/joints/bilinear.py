"""An asymmetric (bilinear) joint law: different stiffness for positive and negative
displacement along each joint axis.

    E = sum_a 1/2 k_a s_a(u_a) u_a^2,   s_a(u) = 1 + r_a  (u > 0),  1 - r_a  (u <= 0)

``r_a`` is the relative asymmetry per axis (option ``asymmetry``, six numbers in
``[0, 1)``); ``r = 0`` recovers the linear law. The paper's sources report flexion and
extension stiffness about 17 % off their average (METHOD.md section 2), i.e. ``r = 0.17``
on the flexion/extension axis. The energy is C1: the stiffness jumps at ``u = 0``, where
the tangent takes the mean value (exact for the energy's one-sided second derivatives on
either side).
"""

from __future__ import annotations

import numpy as np


class BilinearAsymmetric:
    name = "bilinear_asymmetric"
    version = "0.1.0"
    options = {"asymmetry": [0.17, 0.0, 0.0, 0.0, 0.0, 0.0]}

    def __init__(self, asymmetry=(0.17, 0.0, 0.0, 0.0, 0.0, 0.0)):
        r = np.asarray(asymmetry, dtype=float)
        if r.shape != (6,) or np.any(r < 0) or np.any(r >= 1):
            raise ValueError(f"bilinear_asymmetric: 'asymmetry' must be six numbers in [0, 1), got {asymmetry!r}")
        self.r = r

    def _s(self, u):
        ur = np.real(u)
        return np.where(ur > 0, 1 + self.r, np.where(ur < 0, 1 - self.r, 1.0))

    def energy(self, u, k):
        return 0.5 * np.sum(k * self._s(u) * u * u, axis=-1)

    def wrench(self, u, k):
        return k * self._s(u) * u

    def tangent(self, u, k):
        n = u.shape[0]
        H = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        H[:, idx, idx] = k * self._s(u)
        return H

    def wrench_dk(self, u, k):
        n = u.shape[0]
        D = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        D[:, idx, idx] = self._s(u) * u
        return D
