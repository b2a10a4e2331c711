"""Analysis of an equilibrium: implicit sensitivities, their SVD and the tolerances
(:mod:`~exutorso.analysis.sensitivity`)."""
