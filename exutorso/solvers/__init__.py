"""Solving: equilibrium and its linearisation.

Data path: sparse factorisations (:mod:`~exutorso.solvers.linalg`) and the Krylov solves
they precondition (:mod:`~exutorso.solvers.krylov`) -> the Newton driver every engine shares
(:mod:`~exutorso.solvers.newton`, over a static problem :mod:`~exutorso.solvers.problem`; its
linear solves :mod:`~exutorso.solvers.newton_linear`) -> the engine-neutral equilibrium
driver and its result (:mod:`~exutorso.solvers.equilibrium`; failures explained by
:mod:`~exutorso.solvers.diagnosis`) -> fitting the brace to its target force
(:mod:`~exutorso.solvers.fitting`) -> the tangent and parameter derivatives at
equilibrium (:mod:`~exutorso.solvers.linearization`).
"""
