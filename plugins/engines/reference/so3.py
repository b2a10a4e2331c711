r"""The SO(3) maps of the reference engine (the rotations of its bones and brace halves).

``hat(v)`` is the skew matrix ``[v]x`` (``[v]x w = v x w``); the exponential map is
Rodrigues' formula

    Exp(phi) = I + sin|phi| [n]x + (1 - cos|phi|) [n]x^2,      n = phi / |phi|

(series below ``|phi| = 1e-4``), ``Log`` its inverse with the angle in ``[0, pi]``, and the
inverse right Jacobian

    Jr^-1(theta) = I + 1/2 [theta]x + (1/|theta|^2 - (1 + cos|theta|)/(2 |theta| sin|theta|)) [theta]x^2

(series ``1/12 + |theta|^2/720 + |theta|^4/30240`` for the last coefficient below
``|theta| = 0.03``), so that ``Log(Exp(theta) Exp(w)) = theta + Jr^-1(theta) w + O(|w|^2)``.
"""

from __future__ import annotations

import numpy as np

_SERIES = 0.03  # rad, below: series for the Jr^-1 coefficient


def hat(v: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` skew matrix ``[v]x`` of ``v : (..., 3)`` (``[v]x w = v x w``)."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrix ``Exp(phi)`` of rotation vectors ``phi : (..., 3)`` [rad]."""
    phi = np.asarray(phi, float)
    a2 = np.einsum("...i,...i->...", phi, phi)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    s = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - a2 / 24.0 + a2 * a2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(phi)
    return np.eye(3) + s[..., None, None] * K + c[..., None, None] * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """``(..., 3)`` rotation vector ``Log(R)`` [rad], angle in ``[0, pi]``, of ``R : (..., 3, 3)``.

    Angle from ``atan2(|vee(R - R^T)|/2, (tr R - 1)/2)`` (accurate at all angles); axis
    from the skew part, except within 1e-3 rad of ``pi``, where it comes from the
    symmetric part ``(R + R^T)/2 - cos I = (1 - cos) n n^T`` (sign from the skew part).
    """
    R = np.asarray(R, float)
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    ang = np.arctan2(s, c)
    small = s < 1e-7
    fac = np.where(small & (c > 0), 1.0 + ang * ang / 6.0, ang / np.where(s > 0, s, 1.0))
    out = fac[..., None] * v
    near_pi = (ang > np.pi - 1e-3)
    if np.any(near_pi):
        Rn = R[near_pi]
        cn = c[near_pi]
        S = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        i = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        col = S[np.arange(len(i)), :, i]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.sign(np.einsum("ni,ni->n", n, v[near_pi]))
        sign = np.where(sign == 0, 1.0, sign)
        out[near_pi] = (sign * ang[near_pi])[:, None] * n
    return out


def jr_inv(theta: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` inverse right Jacobian of SO(3) at rotation vectors ``theta : (..., 3)``.

    ``Log(Exp(theta) Exp(w)) = theta + Jr^-1(theta) w + O(|w|^2)``.
    """
    theta = np.asarray(theta, float)
    a2 = np.einsum("...i,...i->...", theta, theta)
    a = np.sqrt(a2)
    small = a < _SERIES
    safe = np.where(small, 1.0, a)
    closed = 1.0 / (safe * safe) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe))
    coef = np.where(small, 1.0 / 12.0 + a2 / 720.0 + a2 * a2 / 30240.0, closed)
    K = hat(theta)
    return np.eye(3) + 0.5 * K + coef[..., None, None] * (K @ K)


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", M, v)


def _T(M: np.ndarray) -> np.ndarray:
    return np.swapaxes(M, -1, -2)


def _exp_geometric(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` second derivative of ``f . Exp(phi) v`` in ``phi`` at 0:
    ``1/2 (v f^T + f v^T) - (f . v) I``, for ``v, f : (n, 3)``."""
    vf = v[:, :, None] * f[:, None, :]
    return 0.5 * (vf + _T(vf)) - np.einsum("ni,ni->n", v, f)[:, None, None] * np.eye(3)
