"""No external load: the rest pose must be an exact equilibrium."""

from __future__ import annotations

from exutorso.contracts import Configurable
from exutorso.mechanics.loads import LoadContext, Loads


class NoLoad(Configurable):
    kind = "load"
    name = "none"
    version = "0.1.0"
    options: dict = {}
    parameters: dict = {}

    def build(self, context: LoadContext) -> Loads:
        return Loads(info={"pads": []})
