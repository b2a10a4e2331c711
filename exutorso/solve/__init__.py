"""Solving: equilibrium and its linearisation.

Data path: sparse factorisations (:mod:`~exutorso.solve.linalg`) -> the engine-neutral
equilibrium driver and its result (:mod:`~exutorso.solve.equilibrium`; failures
explained by :mod:`~exutorso.solve.diagnosis`) -> fitting the brace to its target force
(:mod:`~exutorso.solve.fitting`) -> the tangent and parameter derivatives at
equilibrium (:mod:`~exutorso.solve.linearization`).
"""
