"""No external load: the rest pose must be an exact equilibrium."""

from __future__ import annotations

from exutorso.mechanics.loads import LoadContext, Loads


class NoLoad:
    name = "none"
    version = "0.1.0"
    options: dict = {}
    parameters: dict = {}

    def __init__(self, **options):
        pass

    def build(self, context: LoadContext) -> Loads:
        return Loads(info={"pads": []})
