"""The reference engine's state: a configuration of the bones, the free tissue nodes and the
brace's halves (the contact terms and the system both read it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class State:
    """A configuration: bone positions ``pos (nb, 3)`` [m], rotations ``rot (nb, 3, 3)``,
    free tissue node positions ``xf (n_free, 3)`` [m] and, with a contact brace, the
    reference points ``bp (2, 3)`` [m] and rotations ``bR (2, 3, 3)`` of its halves."""

    pos: np.ndarray
    rot: np.ndarray
    xf: np.ndarray
    bp: np.ndarray | None = None
    bR: np.ndarray | None = None
