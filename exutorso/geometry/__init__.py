"""Geometry: what the torso is, before any mechanics.

Data path: anatomy presets -> :mod:`~exutorso.geometry.subject` (bones, landmarks,
curves) -> skin surface and tetrahedral mesh (:mod:`~exutorso.geometry.mesh`, nested
refinement :mod:`~exutorso.geometry.refine`) -> anatomical skin coordinates
(:mod:`~exutorso.geometry.skinmap`) -> spine measures and feature points
(:mod:`~exutorso.geometry.features`: Cobb angles, bounding-box corners).
"""
