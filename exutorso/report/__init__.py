"""Results a modeller can look at, built from the files of a run folder.

    rundata.py   read a run folder (result.json, features.npz, geometry.npz, ...)
    geometry.py  write geometry.npz: bone and skin surfaces, tissue mesh, poses
    figures.py   the paper's Figs. 3-6, the pressure field, Table 2, convergence (matplotlib)
    html.py      the self-contained report.html of one run or a comparison of runs
    design.py    the report of a design folder (exutorso design): its figures and tables
    view3d.py    the report's interactive 3D view (glTF models, three.js, viewer.js)
    vtk.py       ParaView export via meshio (.vtu files and a .pvd collection)
    progress.py  progress bars on a terminal

``exutorso report DIR [DIR ...]`` and :func:`write_report` rebuild a report without
re-solving (a design folder's too). Importing this package is cheap; matplotlib and meshio load on use.
"""

from __future__ import annotations


def write_report(dirs, out=None, figures_dir=None):
    """Write the HTML report of one run folder or the comparison of several (see :mod:`.html`),
    or of a design folder, which holds ``design.json`` (see :mod:`.design`)."""
    from pathlib import Path

    from .design import is_design_folder, write_design_report
    from .html import write_report as _write

    dirs = [Path(d) for d in ([dirs] if isinstance(dirs, (str, Path)) else dirs)]
    designs = [d for d in dirs if is_design_folder(d)]
    if designs:
        if len(dirs) > 1:
            raise ValueError(f"report: {designs[0]} is a design folder (it holds design.json); report it alone "
                             f"(exutorso report {designs[0]}), or compare its runs: exutorso report "
                             f"{designs[0] / 'start'} {designs[0] / 'optimised'}")
        return write_design_report(dirs[0], out=out, figures_dir=figures_dir)
    return _write(dirs, out=out, figures_dir=figures_dir)


def write_vtk(run_dir, out_dir=None):
    """Write the ParaView files of a run folder (see :mod:`.vtk`)."""
    from .vtk import write_vtk as _write

    return _write(run_dir, out_dir=out_dir)
