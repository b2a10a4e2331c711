r"""The reference engine backend: an independent Lie-group Newton solver (no Exudyn).

It solves the same static equilibrium as the Exudyn backend (docs/theory.md, "Bodies and
coordinates", "Joint law", "Soft tissue", "Loads and supports") with its own coordinates, kinematics, derivatives and linear algebra, calling the
very same plugin objects (joint law, tissue elements), so that a comparison of the two
backends tests the engines.

One module per job, each with its maths in its docstring:

* :mod:`.so3`: the SO(3) maps (``Exp``, ``Log``, the inverse right Jacobian);
* :mod:`.system`: the state and its increments, the total potential, its gradient and
  tangent (joints, tissue, dead loads), the supports and the reactions;
* :mod:`.contact`: the contact brace's terms of the potential in this backend's increments;
* :mod:`.engine`: the engine plugin (:class:`ReferenceEngine`): the Newton solve and the
  linearisation at an equilibrium.
"""

from .engine import ReferenceEngine, ReferenceProblem, tangent_free
from .so3 import exp_so3, hat, jr_inv, log_so3
from .system import ReferenceSystem, State, joint_displacements

__all__ = [
    "ReferenceEngine",
    "ReferenceProblem",
    "ReferenceSystem",
    "State",
    "hat",
    "exp_so3",
    "log_so3",
    "jr_inv",
    "joint_displacements",
    "tangent_free",
]
