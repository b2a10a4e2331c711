"""Progress bars for the long steps of a run (load steps and Newton iterations, the
finite-difference check, the Fig. 4 validation, the stages of ``exutorso run``).

Bars are drawn by tqdm on standard error, and only when it is a terminal: they stay
silent when the output is redirected or piped, when the environment variable ``CI`` is
set (to anything but ``""``, ``0`` or ``false``), and at the quiet level
(``exutorso --quiet``). The level is process-wide: :func:`set_level` with ``QUIET``,
``NORMAL`` (the default) or ``VERBOSE``; the command line sets it from ``--quiet`` /
``--verbose``. Modules import this one cheaply (it does not import the figure code).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

QUIET, NORMAL, VERBOSE = 0, 1, 2
_level = NORMAL
T = TypeVar("T")


def set_level(level: int) -> None:
    """Set the feedback level: ``QUIET`` (0), ``NORMAL`` (1) or ``VERBOSE`` (2)."""
    global _level
    if level not in (QUIET, NORMAL, VERBOSE):
        raise ValueError(f"progress level must be one of 0 (quiet), 1 (normal), 2 (verbose), got {level!r}")
    _level = level


def level() -> int:
    return _level


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def enabled() -> bool:
    """Whether bars are drawn: not quiet, standard error is a terminal, not under CI."""
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stream
        tty = False
    return _level >= NORMAL and tty and not in_ci()


def bar(total: float | None, desc: str, unit: str = "it", leave: bool = False, **kw: Any):
    """A tqdm bar (a no-op one when :func:`enabled` is false) with counts and elapsed time."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=leave, disable=not enabled(), file=sys.stderr,
                dynamic_ncols=True, **kw)


def iterate(items: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Iterate over ``items`` with a bar."""
    items = list(items) if total is None else items
    with bar(total if total is not None else len(items), desc, unit) as b:
        for x in items:
            yield x
            b.update(1)


class LoadSteps:
    """The bar of a static solve: load factor in per cent, Newton iterations and residual."""

    def __init__(self, desc: str = "equilibrium") -> None:
        self._bar = bar(100.0, desc, unit="%", bar_format="{desc}: {percentage:3.0f}% of the load |{bar}| "
                        "{elapsed} {postfix}")
        self._iterations = 0

    def update(self, load_factor: float, iterations: int, residual: float) -> None:
        """After a load step: the load factor reached (0..1), its Newton iterations, its residual."""
        self._iterations += iterations
        self._bar.n = 100.0 * load_factor
        self._bar.set_postfix_str(f"newton {self._iterations}, residual {residual:.2e}", refresh=True)

    def iteration(self, rec: dict) -> None:
        """After a Newton iteration (its history record): the phase, the iterations so far,
        the residual and, with a contact brace, the pairs in contact, the slipping share and
        the force target's error."""
        self._iterations += 1
        self._bar.n = 100.0 * rec.get("load_factor", 0.0)
        parts = [rec.get("phase", "put-on" if "active_pairs" in rec else "load").replace("_", " "),
                 f"newton {self._iterations}", f"residual {rec['residual']:.2e}"]
        if "active_pairs" in rec:
            parts.append(f"contact {rec['active_pairs']} pairs, {100 * rec['slip_fraction']:.0f} % slipping")
        if "force_error_N" in rec:
            parts.append(f"force error {rec['force_error_N']:+.2e} N")
        self._bar.set_postfix_str(", ".join(parts), refresh=True)

    def steps_done(self, load_factor: float, residual: float) -> None:
        """After a load step whose iterations were shown by :meth:`iteration`."""
        self._bar.n = 100.0 * load_factor
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


class stage:
    """A step without counts (building the model, writing the report): on a terminal its
    name while it runs and its elapsed time when done; silent otherwise.

        with progress.stage("building the model"):
            model = build(case)
    """

    def __init__(self, desc: str) -> None:
        self.desc = desc

    def __enter__(self) -> "stage":
        import time

        self._t0 = time.perf_counter()
        if enabled():
            sys.stderr.write(f"{self.desc} ...\r")
            sys.stderr.flush()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        import time

        if enabled():
            dt = time.perf_counter() - self._t0
            sys.stderr.write(f"{self.desc}: {'done' if exc_type is None else 'failed'} in {dt:.1f} s\n")
            sys.stderr.flush()
