"""Mechanics: the forces of the model as functions of its coordinates, with exact tangents.

Data path: rotation parameterisation (:mod:`~exutorso.mechanics.rotations`) -> 6D
joints (:mod:`~exutorso.mechanics.joints`, ratios :mod:`~exutorso.mechanics.params`)
and soft tissue (:mod:`~exutorso.mechanics.tissue`, material regions
:mod:`~exutorso.mechanics.regions`) -> loads (:mod:`~exutorso.mechanics.loads`) and the
brace shell in contact (:mod:`~exutorso.mechanics.brace`,
:mod:`~exutorso.mechanics.contact`) -> the assembled residual and tangent
(:mod:`~exutorso.mechanics.assembly`; the free tangent in one fixed pattern,
:mod:`~exutorso.mechanics.free_tangent`) that every engine backend solves.
"""
