"""A joint law that stiffens with displacement: exponential, symmetric, C-infinity.

Per joint axis ``a`` (no coupling between axes, as in the paper's linear law):

    E_a(u) = k_a / b_a^2 (cosh(b_a u) - 1)
    w_a    = dE/du   = k_a / b_a sinh(b_a u)
    C_a    = d2E/du2 = k_a cosh(b_a u)

so ``k_a`` is the stiffness at zero displacement (the paper's Table 1 value times the
ratios), the moment-angle curve is of the exponential kind fitted to spinal motion
segments (a compliant neutral zone, then stiffening), and the tangent is ``2 k_a`` at
``|u| = u_2 = arccosh(2) / b_a``. The option ``doubling`` gives ``u_2`` per axis
(``[m, m, m, rad, rad, rad]``); ``0`` on an axis makes it linear there. The law is
smooth (C-infinity, so C^2), which keeps Newton quadratic and the implicit
sensitivities exact. ``wrench_dk = w / k`` because the energy is linear in ``k``.

Sensitivity parameters: the six ``doubling_<axis>`` displacements (``law.doubling_beta``
in a case), with ``d w / d u_2 = -(b / u_2) k (u cosh(b u) b - sinh(b u)) / b^2``.

The defaults (2 mm, 0.05 rad = 2.9 deg) are illustrative: the stiffness doubles within
a few degrees of segment rotation, as in motion-segment tests; calibrate them for a
study.
"""

from __future__ import annotations

import numpy as np

from exutorso.contracts import Configurable, Option

_ACOSH2 = float(np.arccosh(2.0))
AXES = ("x", "y", "z", "alpha", "beta", "gamma")
DOUBLING = Option([2e-3, 2e-3, 2e-3, 0.05, 0.05, 0.05],
                  "displacement at which the tangent doubles, per joint axis [x, y, z, alpha, beta, gamma] "
                  "(0: linear on that axis)", unit="m, m, m, rad, rad, rad", length=6, range=(0.0, None))


class ExponentialStiffening(Configurable):
    """Exponential (cosh) law: the stiffness grows with displacement, doubling at ``doubling``."""

    kind = "joint_law"
    name = "exponential_stiffening"
    version = "0.1.0"
    options = {"doubling": DOUBLING}
    parameters = {
        f"doubling_{a}": {"unit": "m" if i < 3 else "rad", "default": d, "range": [0.0, 1.0 if i < 3 else 3.0],
                          "description": f"displacement at which the tangent on axis {a} doubles (0: linear)"}
        for i, (a, d) in enumerate(zip(AXES, DOUBLING.default))
    }

    def configure(self, doubling):
        d = np.asarray(doubling, dtype=float)
        self.doubling = d
        self.b = np.where(d > 0, _ACOSH2 / np.where(d > 0, d, 1.0), 0.0)
        self._nl = self.b > 0
        self._bs = np.where(self._nl, self.b, 1.0)

    def param_values(self):
        return {f"doubling_{a}": float(d) for a, d in zip(AXES, self.doubling)}

    def with_param_values(self, **values):
        unknown = sorted(set(values) - set(self.parameters))
        if unknown:
            raise ValueError(f"exponential_stiffening: unknown parameter(s) {unknown}; valid: {list(self.parameters)}")
        vals = {**self.param_values(), **values}
        return type(self)(doubling=[vals[f"doubling_{a}"] for a in AXES])

    def wrench_dparams(self, u, k):
        n = u.shape[0]
        D = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        b, x = self._bs, self._bs * u
        dw_db = k * (u * np.cosh(x) * b - np.sinh(x)) / b**2
        db_dd = np.where(self._nl, -b / np.where(self._nl, self.doubling, 1.0), 0.0)
        D[:, idx, idx] = np.where(self._nl, dw_db * db_dd, 0.0)
        return D

    def energy(self, u, k):
        x = self._bs * u
        e = np.where(self._nl, k * (np.cosh(x) - 1.0) / self._bs**2, 0.5 * k * u * u)
        return np.sum(e, axis=-1)

    def _w_over_k(self, u):
        return np.where(self._nl, np.sinh(self._bs * u) / self._bs, u)

    def wrench(self, u, k):
        return k * self._w_over_k(u)

    def tangent(self, u, k):
        n = u.shape[0]
        H = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        H[:, idx, idx] = k * np.where(self._nl, np.cosh(self._bs * u), 1.0)
        return H

    def wrench_dk(self, u, k):
        n = u.shape[0]
        D = np.zeros((n, 6, 6), dtype=np.result_type(u, k))
        idx = np.arange(6)
        D[:, idx, idx] = self._w_over_k(u)
        return D
