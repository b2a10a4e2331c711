"""Rotation utilities, vectorised and complex-analytic.

Every function here is built from operations that are analytic in their arguments
(products, sums, ``sin``/``cos``, ``sqrt`` of a sum of squares, power series), so the
same code accepts complex input. The assembly uses that to take exact directional
derivatives by the complex step (``f(x + i h e).imag / h``), which has no subtractive
cancellation and therefore no step-size dilemma.

Conventions: rotation matrices ``(..., 3, 3)``; ``skew(a) @ b == cross(a, b)``;
the rotation vector ``theta`` of ``R`` satisfies ``R = expm(skew(theta))``.
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-2  # below |theta|^2 of this, series expansions are used


def skew(a: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` cross-product matrix."""
    a = np.asarray(a)
    S = np.zeros(a.shape[:-1] + (3, 3), dtype=a.dtype)
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


def vee(M: np.ndarray) -> np.ndarray:
    """``(..., 3, 3) -> (..., 3)`` axial vector of the skew part: ``vee(skew(a)) == a``."""
    return 0.5 * np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1
    )


def rxyz(angles: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)``: ``A = Rx(a) Ry(b) Rz(c)`` (Exudyn's Rxyz node convention),
    written out entry by entry (the product of the three elementary rotations)."""
    angles = np.asarray(angles)
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    A = np.empty(angles.shape[:-1] + (3, 3), dtype=np.result_type(ca, sc))
    sasb, casb = sa * sb, ca * sb
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = cb * cc, -(cb * sc), sb
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = sasb * cc + ca * sc, ca * cc - sasb * sc, -(sa * cb)
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2] = sa * sc - casb * cc, casb * sc + sa * cc, ca * cb
    return A


def rxyz_G(angles: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)``: global angular velocity ``omega = G(angles) d(angles)/dt``
    for ``A = Rx Ry Rz``: columns ``e_x, Rx e_y, Rx Ry e_z``."""
    angles = np.asarray(angles)
    a, b = angles[..., 0], angles[..., 1]
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    G = np.zeros(angles.shape[:-1] + (3, 3), dtype=np.result_type(ca, sb))
    G[..., 0, 0] = 1.0
    G[..., 1, 1], G[..., 2, 1] = ca, sa
    G[..., 0, 2], G[..., 1, 2], G[..., 2, 2] = sb, -sa * cb, ca * cb
    return G


def _series_asin_over_x(w):
    """``asin(sqrt(w))/sqrt(w)`` as a power series in ``w`` (|w| small)."""
    return 1 + w / 6 + 3 * w**2 / 40 + 5 * w**3 / 112 + 35 * w**4 / 1152


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R`` (``(..., 3, 3) -> (..., 3)``), for rotation angles below 180 deg.

    With ``s = vee(R)`` (``|s| = sin(angle)``): ``theta = asin(|s|)/|s| * s`` below 90 deg
    (a power series near 0), ``theta = acos(c)/sin(acos(c)) * s`` with
    ``c = (tr R - 1)/2`` above; both written with ``sqrt(s.s)`` and ``acos`` so that they
    stay complex-analytic. Raises ``ValueError`` within 1e-6 of 180 deg, where the
    rotation vector is not a smooth function of ``R``.
    """
    R = np.asarray(R)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    if np.any(np.real(tr) < -1.0 + 1e-6):
        raise ValueError(
            f"log_so3: a rotation of (nearly) 180 deg (min trace {np.real(tr).min():.6f}); "
            "its rotation vector is undefined"
        )
    s = vee(R)
    w = np.sum(s * s, axis=-1)
    obtuse = np.real(tr) <= 1.0
    small = (np.abs(w) < _SMALL) & ~obtuse
    sq = np.sqrt(np.where(small | obtuse, 1.0, w))
    acute_g = np.arcsin(sq) / sq
    c = np.where(obtuse, (tr - 1) / 2, 0.0)
    phi = np.arccos(c)
    obtuse_g = phi / np.sin(np.where(obtuse, phi, 1.0))
    g = np.where(small, _series_asin_over_x(w), np.where(obtuse, obtuse_g, acute_g))
    return g[..., None] * s


def _series_beta(w):
    """``1/w - (1 + cos x)/(2 x sin x)`` with ``x = sqrt(w)``, as a series in ``w``."""
    return 1 / 12 + w / 720 + w**2 / 30240 + w**3 / 1209600


def jr_inv(theta: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SO(3): ``d theta = Jr^-1(theta) d psi`` for ``R -> R exp(skew(d psi))``.

    ``Jr^-1 = I + skew(theta)/2 + beta(|theta|^2) skew(theta)^2``.
    """
    theta = np.asarray(theta)
    w = np.sum(theta * theta, axis=-1)
    small = np.abs(w) < _SMALL
    ww = np.where(small, 1.0, w)
    x = np.sqrt(ww)
    beta_big = 1 / ww - (1 + np.cos(x)) / (2 * x * np.sin(x))
    beta = np.where(small, _series_beta(w), beta_big)
    S = skew(theta)
    eye = np.broadcast_to(np.eye(3), S.shape)
    return eye + 0.5 * S + beta[..., None, None] * (S @ S)


def expm_so3(theta: np.ndarray) -> np.ndarray:
    """Rodrigues' formula ``(..., 3) -> (..., 3, 3)``."""
    theta = np.asarray(theta, dtype=float)
    w = np.sum(theta * theta, axis=-1)
    x = np.sqrt(w)
    small = w < 1e-12
    xs = np.where(small, 1.0, x)
    a = np.where(small, 1 - w / 6, np.sin(xs) / xs)
    b = np.where(small, 0.5 - w / 24, (1 - np.cos(xs)) / np.where(small, 1.0, w))
    S = skew(theta)
    eye = np.broadcast_to(np.eye(3), S.shape)
    return eye + a[..., None, None] * S + b[..., None, None] * (S @ S)
