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

from .case import Case, CaseError, case_from_dict, load_case  # noqa: E402
from . import study as _study_package  # noqa: E402,F401  (loaded first: et.study below is the function)
from . import design as _design_module  # noqa: E402,F401  (likewise: et.design below is the function)
from .api import analyse, build, design, run, sensitivities, solve, study  # noqa: E402
from .results import read_results  # noqa: E402

__all__ = ["Case", "CaseError", "load_case", "case_from_dict", "build", "solve", "analyse", "sensitivities", "run", "design",
           "study", "read_results", "__version__"]
