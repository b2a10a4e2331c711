"""An asymmetric (bilinear) joint law: different stiffness for positive and negative
displacement along each joint axis.

    E = sum_a 1/2 k_a s_a(u_a) u_a^2,   s_a(u) = 1 + r_a  (u > 0),  1 - r_a  (u <= 0)

``r_a`` is the relative asymmetry per axis (option ``asymmetry``, six numbers in
``[0, 1)``); ``r = 0`` recovers the linear law. The paper's sources report flexion and
extension stiffness about 17 % off their average (docs/theory.md, "Joint law"), i.e. ``r = 0.17``
on the flexion/extension axis. The energy is C1: the stiffness jumps at ``u = 0``, where
the tangent takes the mean value (exact for the energy's one-sided second derivatives on
either side).

Sensitivity parameters: the six asymmetry ratios ``asymmetry_<axis>`` (``law.asymmetry_alpha``
in a case), with ``d w_a / d r_a = k_a |u_a|``. As ratios they multiply the current value,
so only the axes with a non-zero asymmetry have a sensitivity.
"""

from __future__ import annotations

import numpy as np

from exutorso.contracts import Configurable, Option

AXES = ("x", "y", "z", "alpha", "beta", "gamma")

#: the asymmetry ratios per joint axis; 0.17 on the flexion/extension axis (docs/theory.md, "Joint law")
ASYMMETRY = Option([0.0, 0.0, 0.0, 0.17, 0.0, 0.0],
                   "relative stiffness asymmetry r per joint axis [x, y, z, alpha, beta, gamma]: k (1 + r) for "
                   "positive, k (1 - r) for negative displacement", unit="-", length=6, range=(0.0, 1.0), bounds="[)")


class BilinearAsymmetric(Configurable):
    """An asymmetric (bilinear) joint law: stiffness ``k (1 + r)`` for positive, ``k (1 - r)`` for negative displacement."""

    kind = "joint_law"
    name = "bilinear_asymmetric"
    version = "0.2.0"
    options = {"asymmetry": ASYMMETRY}
    #: the six ratios of ``asymmetry`` (a parameter's range is closed: up to 0.99)
    parameters = {
        f"asymmetry_{a}": {"unit": "-", "default": d, "range": [0.0, 0.99],
                           "description": f"relative stiffness asymmetry on axis {a}"}
        for a, d in zip(AXES, ASYMMETRY.default)
    }

    def configure(self, asymmetry):
        self.r = np.asarray(asymmetry, dtype=float)

    def param_values(self):
        return {f"asymmetry_{a}": float(r) for a, r in zip(AXES, self.r)}

    def with_param_values(self, **values):
        vals = {**self.param_values(), **values}
        unknown = sorted(set(values) - set(self.parameters))
        if unknown:
            raise ValueError(f"bilinear_asymmetric: unknown parameter(s) {unknown}; valid: {list(self.parameters)}")
        return type(self)(asymmetry=[vals[f"asymmetry_{a}"] for a in AXES])

    def wrench_dparams(self, u, k):
        n = u.shape[0]
        D = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        ur = np.real(u)
        D[:, idx, idx] = k * np.where(ur > 0, 1.0, np.where(ur < 0, -1.0, 0.0)) * u
        return D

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
