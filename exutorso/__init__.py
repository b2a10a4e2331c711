"""exutorso: computational scoliosis-brace design with Exudyn.

A passive torso model (vertebrae T1-L5, pelvis, sternum, 24 ribs on 6D spring joints,
optionally embedded in Neo-Hookean soft tissue) under brace loads, solved for static
equilibrium by the Exudyn multibody engine; with implicit parameter sensitivities.

The public API (see :mod:`exutorso.api`)::

    import exutorso as et
    case = et.load_case("cases/scoliosis.toml", overrides=["params.kv_gamma=1.1"])
    run = et.run(case, out_dir="runs/scoliosis")
"""

__version__ = "0.1.0"

import importlib as _importlib
import importlib.abc as _abc
import importlib.util as _util
import sys as _sys

# The package is laid out by layer (geometry, mechanics, solve, analysis, study, report,
# and the face: case, model, api, cli). The modules that used to sit flat in the package
# keep their old names: ``import exutorso.mesh`` is ``exutorso.geometry.mesh``, the same
# module object, so scripts, pickles and plugins written against the old names work.
MOVED_MODULES = {
    "anatomy": "geometry.anatomy", "subject": "geometry.subject", "mesh": "geometry.mesh",
    "refine": "geometry.refine", "skinmap": "geometry.skinmap", "features": "geometry.features",
    "rotations": "mechanics.rotations", "joints": "mechanics.joints", "params": "mechanics.params",
    "tissue": "mechanics.tissue", "regions": "mechanics.regions", "loads": "mechanics.loads",
    "assembly": "mechanics.assembly", "contact": "mechanics.contact", "brace": "mechanics.brace",
    "linalg": "solve.linalg", "equilibrium": "solve.equilibrium", "linearization": "solve.linearization",
    "fitting": "solve.fitting", "diagnosis": "solve.diagnosis", "loadpath": "solve.loadpath",
    "sensitivity": "analysis.sensitivity", "convergence": "study.convergence",
}


class _MovedModuleFinder(_abc.MetaPathFinder, _abc.Loader):
    """``exutorso.<old name>`` -> the module at its new place (see ``MOVED_MODULES``)."""

    def find_spec(self, fullname, path=None, target=None):
        head, _, tail = fullname.partition(".")
        if head == __name__ and tail in MOVED_MODULES:
            return _util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        module = _importlib.import_module(f"{__name__}.{MOVED_MODULES[spec.name.partition('.')[2]]}")
        spec.loader_state = module.__spec__     # the import system puts the alias spec on the module
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state  # its own spec back


if not any(isinstance(f, _MovedModuleFinder) for f in _sys.meta_path):
    _sys.meta_path.append(_MovedModuleFinder())

from .case import Case, CaseError, case_from_dict, load_case  # noqa: E402
from . import study as _study_package  # noqa: E402,F401  (loaded first: et.study below is the function)
from . import design as _design_module  # noqa: E402,F401  (likewise: et.design below is the function)
from .api import analyse, build, design, resolve, run, sensitivities, solve, study  # noqa: E402
from .results import read_results  # noqa: E402

__all__ = ["Case", "CaseError", "load_case", "case_from_dict", "build", "solve", "analyse", "sensitivities", "run",
           "resolve", "design",
           "study", "read_results", "__version__"]
