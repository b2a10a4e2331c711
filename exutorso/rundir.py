"""A run's output folder, written as a whole or not at all.

``with RunDirectory("runs/x", overwrite=False) as stage: ...`` gives a private staging
folder ``runs/.x.partial-<pid>`` beside the target; the run writes every file there.
On success the staging folder replaces ``runs/x`` in one rename (with ``overwrite``,
the older run is first moved aside and then deleted, so old and new files never mix).
On any error, Ctrl-C or SIGTERM the staging folder is deleted and ``runs/x`` (absent, or
an older run) is left as it was: nothing that looks like a complete result appears.

* An existing, non-empty ``runs/x`` is refused (:class:`OutputError`) before any work,
  unless ``overwrite``.
* Two runs into one folder cannot corrupt each other: the first holds an exclusive
  ``fcntl`` lock on ``runs/.x.lock`` (released by the kernel if the process dies), the
  second is refused at once, naming the first one's process id. If the lock file is
  deleted during a run (letting a second run in), the second leaves the first's staging
  folder alone and the first refuses to publish its result (:class:`OutputError`, the
  staging folder kept), so the folder never holds a mix.
* :func:`install_signal_handlers` turns SIGTERM (and SIGINT) into :class:`Interrupted`,
  so the same clean-up runs; :data:`interrupted` records which signal arrived (Exudyn
  wraps an exception raised inside a user function, so callers check it).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import sys
from pathlib import Path


def _alive(pid: str) -> bool:
    """Whether a process of this id (a staging folder's suffix) still runs on this machine."""
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


class OutputError(RuntimeError):
    """The output folder cannot be used (it holds an older run, or another run writes it)."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (``signal_name``: 'SIGINT' or 'SIGTERM')."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


#: The name of the signal that interrupted this process, or "" (set by the handlers).
interrupted = {"signal": ""}


def _handler(signum, frame):  # pragma: no cover - exercised through subprocess tests
    name = signal.Signals(signum).name
    interrupted["signal"] = name
    raise Interrupted(name)


def _unraisable(hook):
    """An ``sys.unraisablehook`` that stays silent about :class:`Interrupted`: raised inside
    a C callback (the R-tree queries of the mesh tools call back into Python), it cannot
    propagate and Python would print it as "Exception ignored ... Traceback"; the signal is
    in :data:`interrupted` all the same and :func:`check_interrupted` acts on it."""
    def silent(u):
        if not isinstance(u.exc_value, Interrupted):
            hook(u)
    silent.previous = hook
    return silent


def install_signal_handlers() -> dict:
    """SIGINT and SIGTERM raise :class:`Interrupted` (main thread only); returns the
    previous handlers (for :func:`restore_signal_handlers`)."""
    interrupted["signal"] = ""
    try:
        previous = {sig: signal.signal(sig, _handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread: signals stay with the caller
        return {}
    sys.unraisablehook = _unraisable(sys.unraisablehook)
    return previous


def restore_signal_handlers(previous: dict) -> None:
    """Put the handlers back; a signal that arrives now, after the run ended, is ignored
    (the run's outcome is already decided and reported)."""
    if previous and hasattr(sys.unraisablehook, "previous"):
        sys.unraisablehook = sys.unraisablehook.previous
    for sig, h in previous.items():
        try:
            signal.signal(sig, h)
        except Interrupted:
            signal.signal(sig, h)


def check_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal arrived (its exception may have been wrapped)."""
    if interrupted["signal"]:
        raise Interrupted(interrupted["signal"])


class RunDirectory:
    """Context manager: the staging folder of a run into ``path`` (see the module docstring).

    path      : the result folder
    overwrite : replace an existing non-empty folder (as a whole) instead of refusing
    """

    def __init__(self, path: str | Path, overwrite: bool = False):
        self.path = Path(path)
        self.overwrite = overwrite
        self.name = self.path.resolve().name      # (also for "." or "runs/x/")
        self.parent = self.path.resolve().parent
        self.lock_path = self.parent / f".{self.name}.lock"
        self.stage: Path | None = None
        self._lock = None

    def _acquire(self) -> None:
        self.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.lock_path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            pid = f.read().strip() or "?"
            f.close()
            raise OutputError(f"{self.path}: another exutorso run (process {pid}) is writing to this folder; "
                              "wait for it to finish or choose another --out") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._lock = f

    def _release(self) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    def __enter__(self) -> Path:
        self._acquire()
        try:
            p = self.parent / self.name
            if p.exists() and not p.is_dir():
                raise OutputError(f"{self.path} exists and is not a folder; choose another --out")
            if p.is_dir() and any(p.iterdir()) and not self.overwrite:
                what = "an older run (result.json)" if (p / "result.json").exists() else "files"
                raise OutputError(f"{self.path} already holds {what}; pass --overwrite to replace the whole folder, "
                                  "or choose another --out (old and new files are never mixed)")
            # we hold the lock: a staging folder left beside the target is from a killed run,
            # unless its process still lives (the lock file was deleted under a running run)
            for old in self.parent.glob(f".{p.name}.partial-*"):
                if not _alive(old.name.rsplit("-", 1)[-1]):
                    shutil.rmtree(old, ignore_errors=True)
            self.stage = self.parent / f".{p.name}.partial-{os.getpid()}"
            self.stage.mkdir()
        except BaseException:
            self._release()
            raise
        return self.stage

    def _lock_is_ours(self) -> bool:
        """The lock file at its path is still the one this run locked (not deleted or
        replaced during the run, which would have let a second run in)."""
        try:
            st = os.stat(self.lock_path)
        except FileNotFoundError:
            return False
        own = os.fstat(self._lock.fileno())
        return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)

    def commit(self) -> None:
        """Move the staging folder into place (the older run, if any, is removed)."""
        target = self.parent / self.name
        if self._lock is not None and not self._lock_is_ours():
            raise OutputError(f"{self.path}: the lock file {self.lock_path} was deleted or "
                              "replaced during this run, so another run may be writing this folder; this run's "
                              f"result is left unpublished in {self.stage}")
        aside = None
        if target.exists():
            aside = self.parent / f".{self.name}.old-{os.getpid()}"
            os.replace(target, aside)
        os.replace(self.stage, target)
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                try:
                    check_interrupted()  # a signal whose exception was swallowed: still no result
                except BaseException:
                    shutil.rmtree(self.stage, ignore_errors=True)
                    raise
                self.commit()  # an OutputError here keeps the staging folder: it is a whole result
            elif self.stage is not None:
                shutil.rmtree(self.stage, ignore_errors=True)
        finally:
            self._release()
