"""Plugin registry: one of N, by name, per kind.

Built-in plugins are declared in ``pyproject.toml`` under
``[project.entry-points."exutorso.<kind>"]`` exactly like third-party ones, and are
found through :mod:`importlib.metadata`. A name declared twice (by two distributions,
or by an entry point and :func:`register`) is an error; an unknown name lists the
available ones. Each plugin class is validated against its protocol in
:mod:`exutorso.contracts` when it is loaded.

Scripts may add plugins at run time with :func:`register` (for example a joint law
defined in a notebook); they then go through the same validation.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

from . import contracts
from .validation import closest

_PROTOCOLS = {
    "joint_law": contracts.JointLaw,
    "material": contracts.TissueMaterial,
    "load": contracts.LoadScenario,
    "engine": contracts.EngineBackend,
    "subject": contracts.SubjectSource,
}
_METHODS = {
    "joint_law": ("energy", "wrench", "tangent", "wrench_dk"),
    "material": ("energy_density", "stress", "tangent", "stress_dparams"),
    "load": ("build",),
    "engine": ("solve", "linearize"),
    "subject": ("build",),
}

_runtime: dict[str, dict[str, type]] = {k: {} for k in contracts.KINDS}
_cache: dict[str, dict[str, Any]] = {}


class PluginError(LookupError):
    """A plugin could not be found, loaded or validated."""


class PluginOptionError(PluginError, ValueError):
    """A plugin refused an option value (a :class:`ValueError` too, as the plugin raised)."""


def _check_kind(kind: str) -> None:
    if kind not in _PROTOCOLS:
        raise PluginError(f"unknown plugin kind {kind!r}; kinds are {list(contracts.KINDS)}")


def _declared(kind: str) -> dict[str, Any]:
    """Entry points of a kind, by name; duplicate names are an error."""
    if kind in _cache:
        return _cache[kind]
    found: dict[str, Any] = {}
    for ep in entry_points(group=f"exutorso.{kind}"):
        if ep.name in found and found[ep.name].value != ep.value:
            raise PluginError(
                f"{kind} plugin name {ep.name!r} is declared twice: {found[ep.name].value} and {ep.value}"
            )
        found[ep.name] = ep
    _cache[kind] = found
    return found


def validate(kind: str, cls: type) -> type:
    """Check a plugin class against the contract of its kind; return it."""
    _check_kind(kind)
    for attr in ("name", "version", "options"):
        if not hasattr(cls, attr):
            raise PluginError(f"{kind} plugin {cls!r} lacks the class attribute {attr!r}")
    if not isinstance(cls.options, dict):
        raise PluginError(f"{kind} plugin {cls.name!r}: 'options' must be a dict of defaults")
    for m in _METHODS[kind]:
        if not callable(getattr(cls, m, None)):
            raise PluginError(f"{kind} plugin {cls.name!r} lacks the method {m}() required by {kind}")
    return cls


def register(kind: str, cls: type) -> type:
    """Register a plugin class at run time (usable as a decorator with functools.partial)."""
    validate(kind, cls)
    if cls.name in _declared(kind) or cls.name in _runtime[kind]:
        raise PluginError(f"{kind} plugin {cls.name!r} is already registered")
    _runtime[kind][cls.name] = cls
    return cls


def unregister(kind: str, name: str) -> None:
    """Remove a plugin registered with :func:`register`."""
    _check_kind(kind)
    _runtime[kind].pop(name, None)


def available(kind: str) -> list[str]:
    """Sorted names of the plugins of a kind."""
    _check_kind(kind)
    return sorted(set(_declared(kind)) | set(_runtime[kind]))


def get(kind: str, name: str) -> type:
    """The plugin class registered under ``name`` for ``kind``."""
    _check_kind(kind)
    if name in _runtime[kind]:
        return _runtime[kind][name]
    eps = _declared(kind)
    if name not in eps:
        raise PluginError(f"no {kind} plugin named {name!r}{closest(name, available(kind))}; "
                          f"available: {available(kind)}")
    try:
        cls = eps[name].load()
    except Exception as exc:  # pragma: no cover - depends on a broken third-party plugin
        raise PluginError(f"{kind} plugin {name!r} ({eps[name].value}) failed to load: {exc}") from exc
    validate(kind, cls)
    if cls.name != name:
        raise PluginError(f"{kind} plugin declared as {name!r} calls itself {cls.name!r}")
    return cls


def resolve_options(kind: str, name: str, given: dict[str, Any] | None, where: str) -> dict[str, Any]:
    """The plugin's defaults updated with ``given``; unknown keys and wrong types are errors.

    ``where`` names the case file and table for error messages.
    """
    cls = get(kind, name)
    given = dict(given or {})
    out = dict(cls.options)
    for key, val in given.items():
        if key not in cls.options:
            raise PluginError(
                f"{where}: unknown option {key!r}{closest(key, cls.options)} for {kind} plugin {name!r}; "
                f"valid: {sorted(cls.options)}"
            )
        default = cls.options[key]
        if default is not None and not _type_ok(default, val):
            raise PluginError(
                f"{where}: option {key!r} of {kind} plugin {name!r} must be {type(default).__name__}, got {val!r}"
            )
        out[key] = val
    return out


def _type_ok(default: Any, val: Any) -> bool:
    if isinstance(default, bool):
        return isinstance(val, bool)
    if isinstance(default, float):
        return isinstance(val, (int, float)) and not isinstance(val, bool)
    if isinstance(default, int):
        return isinstance(val, int) and not isinstance(val, bool)
    return isinstance(val, type(default))


def create(kind: str, name: str, options: dict[str, Any] | None = None, where: str = "<script>") -> Any:
    """Instantiate a plugin with validated options."""
    opts = resolve_options(kind, name, options, where)
    try:
        return get(kind, name)(**opts)
    except ValueError as exc:  # an option value the plugin refuses: say where it came from
        raise PluginOptionError(f"{where}: {exc}") from None


def describe(obj: Any) -> dict[str, str]:
    """``{'name', 'version', 'class'}`` of a plugin instance, for result files."""
    cls = type(obj)
    return {"name": cls.name, "version": cls.version, "class": f"{cls.__module__}.{cls.__qualname__}"}
