"""The Exudyn engine backend.

Model in Exudyn 1.13.6 (each choice below measured on that version; the tests hold the checks):

* every bone is an ``ObjectRigidBody`` on a ``NodeRigidBodyRxyz`` with reference
  rotation I (coordinates: displacement and Tait-Bryan angles from rest; far from the
  Rxyz singularity at 90 deg);
* the 61 joints (and the dead loads at bone points) are one ``ObjectGenericODE2`` on
  all bone nodes, whose force and sparse-Jacobian user functions evaluate the joint-law
  plugin with the paper's exact law (translation in the joint frame, axis-angle
  rotation) and its exact tangent (:mod:`exutorso.mechanics.assembly`). Exudyn's
  ``ObjectConnectorRigidBodySpringDamper`` measures rotation with Tait-Bryan angles
  (non-intrinsic) or mixes translation into an SE(3) logarithm (intrinsic), and has a
  numerical, slightly unsymmetric Jacobian, so it is not used;
* the soft tissue is a second ``ObjectGenericODE2`` on all bone nodes and the free
  tissue ``NodePoint`` s; nodes sampled on bones are not Exudyn nodes, they sit at
  ``p_b + A_b r`` (exact rigid attachment, no Lagrange multipliers);
* supports are ``CoordinateConstraint`` s between a ground node and Rxyz coordinates
  (linear, with an exact constant Jacobian);
* loads are scaled by the load factor inside the user functions (Exudyn does not scale
  user-function forces), and the static solver runs ``load_steps`` steps with
  ``EigenSparse``.

The package: :mod:`~.system` (the Exudyn system and its residual), :mod:`~.driver` (the
static problem of the shared Newton driver and the solve on it), :mod:`~.engine` (the
plugin). Only this backend imports exudyn.
"""

from .driver import ETA_MAX, LINE_SEARCHES, MAX_CUTS, SHRINK_ALPHA, SHRINK_COUNT, STALL_WINDOW, ExudynProblem, newton_fast
from .engine import ExudynEngine
from .system import ExudynResidual, ExudynSystem

__all__ = ["ETA_MAX", "LINE_SEARCHES", "MAX_CUTS", "SHRINK_ALPHA", "SHRINK_COUNT", "STALL_WINDOW", "ExudynEngine",
           "ExudynProblem", "ExudynResidual", "ExudynSystem", "newton_fast"]
