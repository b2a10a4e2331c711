"""Studies: many runs of a case on Dask.

    study.toml  ->  spec (validated)  ->  plans (tasks)  ->  runner (Dask; worker: model
    reuse, warm start)  ->  records (OUT/runs/)  ->  tables (Parquet, NetCDF)  ->  analysis

``run_study(load_study("studies/sobol.toml"), "runs/sobol")`` or ``exutorso study
studies/sobol.toml --out runs/sobol``.
"""

from .runner import StudyResult, run_study
from .spec import Study, StudyError, load_study, study_from_dict
from .tables import read_table

__all__ = ["Study", "StudyError", "StudyResult", "load_study", "read_table", "run_study", "study_from_dict"]
