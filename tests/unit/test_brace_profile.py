"""The generated shell's pad profile: the plain cos^2 bump and the flat-topped pad (plateau)."""

import numpy as np
import pytest

from exutorso.design.problem import shell_slopes
from exutorso.mechanics.brace import Pad, pad_profile

HEIGHTS = np.linspace(0.6, 0.0, 17)  # T1 ... L5, 0.6 m to 0 (level 9 at 0.3 m)


def _line(pad: Pad, n: int = 200001):
    """The profile along the pad's height through its centre, and the heights."""
    Y = np.linspace(0.3 - 0.1, 0.3 + 0.1, n)
    return Y, pad_profile(Y, np.full_like(Y, pad.angle), 0.15, pad, HEIGHTS)


@pytest.mark.parametrize("plateau", [0.0, 0.3, 0.6])
def test_plateau_profile_is_flat_then_a_cos2_rim(plateau):
    a, d = 0.12, 0.02
    pad = Pad("main", 9.0, 0.0, (a, 0.16), d, plateau)
    Y, w = _line(pad)
    r = np.abs(Y - 0.3) / (a / 2)
    assert np.all(w[r <= plateau] == 1.0)
    assert np.all(w[r >= 1.0] == 0.0)
    rim = (r > plateau) & (r < 1)
    t = (r[rim] - plateau) / (1 - plateau)
    assert w[rim] == pytest.approx(np.cos(0.5 * np.pi * t) ** 2, abs=1e-12)
    # C1: the steepest incline of the shell, d |dw/dY|, is pi d / (a (1 - p)) (the rim is
    # 1 - p as wide), which the shell-slope measure bounds from above
    steepest = d * np.max(np.abs(np.diff(w) / np.diff(Y)))
    assert steepest == pytest.approx(np.pi * d / (a * (1 - plateau)), rel=1e-6)
    s = shell_slopes([{"pad": "main", "size_m": [a, 0.16], "depth_m": d, "plateau": plateau}])["slope_main"]
    assert steepest <= s <= steepest * 2 ** 0.125
    jumps = np.abs(np.diff(np.diff(w)))  # no kink: the slope changes by O(step^2) per step
    assert jumps.max() < 1e-6


def test_a_pad_without_plateau_is_the_plain_cos2_bump():
    pad = Pad("main", 9.0, 0.0, (0.12, 0.16), 0.02)
    Y, w = _line(pad, 2001)
    r = np.abs(Y - 0.3) / 0.06
    assert w == pytest.approx(np.where(r < 1, np.cos(0.5 * np.pi * r) ** 2, 0.0), abs=1e-15)
