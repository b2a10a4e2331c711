"""Plugin registry: one of N, by name, per kind.

Built-in plugins are declared in ``pyproject.toml`` under
``[project.entry-points."exutorso.<kind>"]`` exactly like third-party ones, and are
found through :mod:`importlib.metadata`. Plugin *files* are found too: every ``*.py``
file (not starting with ``_``) in a folder named by ``--plugin-path``, by the case key
``plugins.paths`` or by the environment variable ``EXUTORSO_PLUGIN_PATH`` (folders
separated by ``os.pathsep``) is imported under a private module name, without changing
``sys.path``; each class defined there with a ``kind`` class attribute is a plugin of
that kind, named by its ``name``.

A name declared twice (by two distributions, two files, or an entry point and a file or
:func:`register`) is an error; an unknown name lists the available ones. Each plugin
class is validated against its protocol in :mod:`exutorso.contracts` when it is loaded:
class attributes, methods, that each method accepts the contract's arguments, and its
option schema (each :class:`~exutorso.contracts.Option` valid, its default included; a
:class:`~exutorso.contracts.Configurable` takes every option in ``configure``). A failure
names the plugin's origin (its file) and the missing member. A case's options are checked
against the schema by :func:`resolve_options`, with the case file's key in the message.

Scripts may add plugins at run time with :func:`register` (for example a joint law
defined in a notebook); they then go through the same validation.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import re
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from . import contracts
from .validation import closest

ENV_VAR = "EXUTORSO_PLUGIN_PATH"

_PROTOCOLS = {
    "joint_law": contracts.JointLaw,
    "material": contracts.TissueMaterial,
    "load": contracts.LoadScenario,
    "engine": contracts.EngineBackend,
    "subject": contracts.SubjectSource,
    "support": contracts.SupportSet,
}
_METHODS = {
    "joint_law": ("energy", "wrench", "tangent", "wrench_dk"),
    "material": ("energy_density", "stress", "tangent", "stress_dparams"),
    "load": ("build",),
    "engine": ("solve", "linearize"),
    "subject": ("build",),
    "support": ("fixed",),
}

_runtime: dict[str, dict[str, type]] = {k: {} for k in contracts.KINDS}
_cache: dict[str, dict[str, Any]] = {}
#: plugins from plugin files: kind -> name -> (class, file)
_files: dict[str, dict[str, tuple[type, Path]]] = {k: {} for k in contracts.KINDS}
#: plugin folders already scanned -> the files loaded from each
_folders: dict[Path, list[Path]] = {}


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


def _contract_arity(kind: str, method: str) -> list[str]:
    """Names of the arguments (after self) of a contract method."""
    sig = inspect.signature(getattr(_PROTOCOLS[kind], method))
    return [p for p in sig.parameters if p != "self"]


def validate(kind: str, cls: type, origin: str | None = None) -> type:
    """Check a plugin class against the contract of its kind; return it.

    ``origin`` (the plugin's file or entry point) is named in the error messages.
    """
    _check_kind(kind)
    label = f"{kind} plugin {getattr(cls, 'name', cls.__name__)!r}" + (f" ({origin})" if origin else "")
    if not isinstance(cls, type):
        raise PluginError(f"{label}: a plugin is a class, got {type(cls).__name__}")
    for attr in ("name", "version", "options"):
        if not hasattr(cls, attr):
            raise PluginError(f"{label} lacks the class attribute {attr!r} required of every plugin")
    if not isinstance(cls.name, str) or not cls.name:
        raise PluginError(f"{label}: 'name' must be a non-empty string")
    if not isinstance(cls.options, dict):
        raise PluginError(f"{label}: 'options' must be a dict name -> Option (or -> default)")
    for key, opt in cls.options.items():
        if isinstance(opt, contracts.Option):
            why = opt.declaration_problem()
            if why is not None:
                raise PluginError(f"{label}: option {key!r}: {why}")
    why = contracts.configure_problem(cls)
    if why is not None:
        raise PluginError(f"{label}: {why}")
    declared = getattr(cls, "kind", kind)
    if declared != kind:
        raise PluginError(f"{label} declares kind {declared!r} but is registered as a {kind} plugin")
    for m in _METHODS[kind]:
        meth = getattr(cls, m, None)
        want = _contract_arity(kind, m)
        contract = f"{m}(self, {', '.join(want)})"
        if not callable(meth):
            raise PluginError(f"{label} lacks the method {m}() required by {kind}: {contract}")
        try:
            sig = inspect.signature(meth)
        except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
            continue
        raw = inspect.getattr_static(cls, m, None)
        bound = isinstance(raw, (staticmethod, classmethod))  # no 'self' in the signature
        try:
            sig.bind(*want) if bound else sig.bind(None, *want)
        except TypeError:
            raise PluginError(
                f"{label}: method {m}{sig} does not match the {kind} contract {contract}"
            ) from None
    _validate_parameters(kind, cls, label)
    return cls


PARAMETER_FIELDS = contracts.PARAMETER_FIELDS
#: methods a plugin that declares (differentiable) parameters must have, by kind
_PARAMETER_METHODS = {"joint_law": ("param_values", "with_param_values", "wrench_dparams"),
                      "material": ("stress_dparams",),
                      "load": ("param_values", "with_param_values", "loads_dparams")}
#: arguments (after self) of those methods, checked against the plugin's signature
_PARAMETER_SIGNATURES = {("joint_law", "wrench_dparams"): ("u", "k"), ("load", "loads_dparams"): ("context", "names"),
                         ("joint_law", "param_values"): (), ("load", "param_values"): ()}
#: kinds whose parameters are never differentiable (the geometry changes with them)
_GEOMETRIC_KINDS = ("subject",)
#: kinds that declare no parameters, and why (the contracts say so too)
_NO_PARAMETERS = {"support": "a support set is a set of kinematic constraints, with nothing continuous to "
                             "differentiate by; compare variants instead (supports.variant)",
                  "engine": "an engine is a solver: its options change how an equilibrium is found, not which one"}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def _validate_parameters(kind: str, cls: type, label: str) -> None:
    """A plugin's declared parameters, for every kind: a dict name -> fields (:data:`PARAMETER_FIELDS`,
    typed, the default within the range), and for differentiable ones the methods that give
    their values and derivatives. ``label`` names the plugin, its class and its origin."""
    label = f"{label} (class {cls.__qualname__})"
    params = getattr(cls, "parameters", None)
    if params is None:
        return  # no declaration: no parameters (older third-party plugins)
    if not isinstance(params, dict):
        raise PluginError(f"{label}: 'parameters' must be a dict name -> {{{', '.join(PARAMETER_FIELDS)}}}, "
                          f"got {type(params).__name__}")
    if params and kind in _NO_PARAMETERS:
        raise PluginError(f"{label}: declares parameters {sorted(params)}, but {kind} plugins declare none "
                          f"(parameters = {{}}): {_NO_PARAMETERS[kind]}")
    differentiable = []
    for pname, spec in params.items():
        where = f"{label}: parameter {pname!r}"
        if not isinstance(pname, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", pname):
            raise PluginError(f"{label}: parameter name {pname!r} must be an identifier (letters, digits, '_'); "
                              "a case addresses it as a ratio '<prefix>.<name>'")
        if not isinstance(spec, dict):
            raise PluginError(f"{where}: the declaration must be a dict with {list(PARAMETER_FIELDS)}, "
                              f"got {type(spec).__name__}")
        missing = [f for f in PARAMETER_FIELDS if f not in spec]
        if missing:
            raise PluginError(f"{where} lacks {missing} (each parameter declares {list(PARAMETER_FIELDS)})")
        unknown = sorted(set(spec) - set(PARAMETER_FIELDS) - {"differentiable"})
        if unknown:
            raise PluginError(f"{where}: unknown field(s) {unknown}; valid: {list(PARAMETER_FIELDS)} and "
                              "'differentiable'")
        for f in ("unit", "description"):
            if not isinstance(spec[f], str):
                raise PluginError(f"{where}: field {f!r} must be a string, got {spec[f]!r}")
        if not _is_number(spec["default"]):
            raise PluginError(f"{where}: field 'default' must be a finite number, got {spec['default']!r}")
        rng = spec["range"]
        if (not isinstance(rng, (list, tuple)) or len(rng) != 2 or not all(_is_number(v) for v in rng)
                or rng[0] > rng[1]):
            raise PluginError(f"{where}: field 'range' must be [low, high] with low <= high, got {rng!r}")
        lo, hi = rng
        if not lo <= spec["default"] <= hi:
            raise PluginError(f"{where}: field 'default' = {spec['default']} is outside its range [{lo}, {hi}]")
        diff = spec.get("differentiable", True)
        if not isinstance(diff, bool):
            raise PluginError(f"{where}: field 'differentiable' must be true or false, got {diff!r}")
        if kind in _GEOMETRIC_KINDS and diff:
            raise PluginError(f"{where}: {kind} parameters change the geometry (the mesh), so they have no "
                              "derivative at a fixed mesh; declare 'differentiable': False (studies sweep them)")
        if diff:
            differentiable.append(pname)
    if not differentiable:
        return
    if kind not in _PARAMETER_METHODS:
        raise PluginError(f"{label}: declares differentiable parameters {differentiable}, but {kind} plugins have "
                          f"no parameter derivatives (only {sorted(_PARAMETER_METHODS)} do); mark them "
                          "'differentiable': False")
    for m in _PARAMETER_METHODS[kind]:
        meth = getattr(cls, m, None)
        if not callable(meth):
            raise PluginError(f"{label} declares parameters {differentiable} but lacks the method {m}()")
        want = _PARAMETER_SIGNATURES.get((kind, m))
        if want is None:
            continue
        raw = inspect.getattr_static(cls, m, None)
        bound = isinstance(raw, (staticmethod, classmethod))
        try:
            sig = inspect.signature(meth)
        except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
            continue
        try:
            sig.bind(*want) if bound else sig.bind(None, *want)
        except TypeError:
            raise PluginError(f"{label}: method {m}{sig} does not take the arguments "
                              f"{m}(self{''.join(', ' + a for a in want)})") from None


def register(kind: str, cls: type) -> type:
    """Register a plugin class at run time (usable as a decorator with functools.partial)."""
    validate(kind, cls, f"registered from {cls.__module__}")
    _load_env_paths()
    if cls.name in _declared(kind) or cls.name in _runtime[kind] or cls.name in _files[kind]:
        raise PluginError(f"{kind} plugin {cls.name!r} is already registered ({origin(kind, cls.name)})")
    _runtime[kind][cls.name] = cls
    return cls


def _module_name(path: Path) -> str:
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:10]
    stem = re.sub(r"\W", "_", path.stem)
    return f"exutorso_plugin_files.{stem}_{digest}"


def _import_file(path: Path) -> Any:
    """Import one plugin file under a private module name (``sys.path`` is not changed)."""
    name = _module_name(path)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PluginError(f"plugin file {path}: cannot be imported as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up here
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        sys.modules.pop(name, None)
        raise PluginError(f"plugin file {path} failed to import: {type(exc).__name__}: {exc}") from exc
    return module


def _plugin_classes(module: Any, path: Path) -> list[tuple[str, type]]:
    """``(kind, class)`` of every plugin class defined in a plugin file's module."""
    found = []
    for obj in vars(module).values():
        if not isinstance(obj, type) or obj.__module__ != module.__name__:
            continue
        kind = getattr(obj, "kind", None)
        if kind is None:
            if all(hasattr(obj, a) for a in ("name", "version", "options")):
                raise PluginError(f"plugin file {path}: class {obj.__name__} looks like a plugin but lacks the "
                                  f"class attribute 'kind'; set kind to one of {list(contracts.KINDS)}")
            continue
        if kind not in contracts.KINDS:
            raise PluginError(f"plugin file {path}: class {obj.__name__} declares kind {kind!r}; "
                              f"valid kinds: {list(contracts.KINDS)}")
        found.append((kind, obj))
    return found


def load_path(folder: str | Path, where: str = "--plugin-path") -> list[tuple[str, str]]:
    """Import every plugin file of a folder and register its plugins; return ``[(kind, name)]``.

    ``where`` says who named the folder, for the error messages. A folder already loaded is
    not loaded again. The classes are validated against their contracts; a failure names
    the file and the missing member.
    """
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise PluginError(f"{where}: plugin folder {folder} does not exist or is not a folder")
    folder = folder.resolve()
    if folder in _folders:
        return [(k, n) for k in contracts.KINDS for n, (_, f) in _files[k].items() if f in _folders[folder]]
    out: list[tuple[str, str]] = []
    loaded: list[Path] = []
    for path in sorted(folder.glob("*.py")):
        if path.name.startswith("_"):
            continue
        module = _import_file(path)
        for kind, cls in _plugin_classes(module, path):
            validate(kind, cls, f"file {path}")
            if cls.name in _declared(kind) or cls.name in _runtime[kind] or cls.name in _files[kind]:
                raise PluginError(f"plugin file {path}: {kind} plugin name {cls.name!r} is already taken "
                                  f"({origin(kind, cls.name)})")
            _files[kind][cls.name] = (cls, path)
            out.append((kind, cls.name))
        loaded.append(path)
    _folders[folder] = loaded
    return out


def unload_path(folder: str | Path) -> None:
    """Forget the plugins loaded from a folder (scripts and tests)."""
    folder = Path(folder).expanduser().resolve()
    files = _folders.pop(folder, [])
    for kind in contracts.KINDS:
        for name in [n for n, (_, f) in _files[kind].items() if f in files]:
            del _files[kind][name]
    for f in files:
        sys.modules.pop(_module_name(f), None)


def _load_env_paths() -> None:
    for part in os.environ.get(ENV_VAR, "").split(os.pathsep):
        if part.strip():
            load_path(part.strip(), where=f"environment variable {ENV_VAR}")


def origin(kind: str, name: str) -> str:
    """Where a plugin comes from: its entry point, its file, or a run-time registration."""
    if name in _runtime[kind]:
        return f"registered from {_runtime[kind][name].__module__}"
    if name in _files[kind]:
        return f"file {_files[kind][name][1]}"
    eps = _declared(kind)
    if name in eps:
        ep = eps[name]
        dist = getattr(ep, "dist", None)
        return f"entry point {ep.value}" + (f" ({dist.name} {dist.version})" if dist is not None else "")
    raise PluginError(f"no {kind} plugin named {name!r}; available: {available(kind)}")


def distribution(kind: str, name: str) -> str | None:
    """The name of the distribution whose entry point declares a plugin (``None`` for a
    plugin file or a run-time registration)."""
    if name in _runtime[kind] or name in _files[kind]:
        return None
    ep = _declared(kind).get(name)
    dist = getattr(ep, "dist", None) if ep is not None else None
    return dist.name if dist is not None else None


def unregister(kind: str, name: str) -> None:
    """Remove a plugin registered with :func:`register`."""
    _check_kind(kind)
    _runtime[kind].pop(name, None)


def available(kind: str) -> list[str]:
    """Sorted names of the plugins of a kind."""
    _check_kind(kind)
    _load_env_paths()
    return sorted(set(_declared(kind)) | set(_runtime[kind]) | set(_files[kind]))


def get(kind: str, name: str) -> type:
    """The plugin class registered under ``name`` for ``kind``."""
    _check_kind(kind)
    _load_env_paths()
    if name in _runtime[kind]:
        return _runtime[kind][name]
    if name in _files[kind]:
        return _files[kind][name][0]
    eps = _declared(kind)
    if name not in eps:
        raise PluginError(f"no {kind} plugin named {name!r}{closest(name, available(kind))}; "
                          f"available: {available(kind)}")
    try:
        cls = eps[name].load()
    except Exception as exc:  # pragma: no cover - depends on a broken third-party plugin
        raise PluginError(f"{kind} plugin {name!r} ({eps[name].value}) failed to load: {exc}") from exc
    validate(kind, cls, f"entry point {eps[name].value}")
    if cls.name != name:
        raise PluginError(f"{kind} plugin declared as {name!r} calls itself {cls.name!r}")
    return cls


def resolve_options(kind: str, name: str, given: dict[str, Any] | None, where: str,
                    prefix: str = "", values: bool = True) -> dict[str, Any]:
    """Every option of the plugin: its defaults updated with ``given``, each value checked
    against the plugin's schema (:class:`exutorso.contracts.Option`: type, allowed values,
    range; with ``values = False`` only the type, as a case file's options are checked when
    the case is read: the values are checked when the plugin is made, :func:`create`). An
    unknown key raises :class:`PluginError`, a refused value :class:`PluginOptionError`.

    ``where`` names the case file and table for error messages, ``prefix`` the case file's
    key of the options (``"load.options."``): a refused value is named by its full key.
    """
    cls = get(kind, name)
    schema = contracts.option_schema(cls)
    given = dict(given or {})
    out = contracts.option_defaults(cls)
    for key, val in given.items():
        if key not in schema:
            raise PluginError(
                f"{where}: unknown option {key!r}{closest(key, schema)} for {kind} plugin {name!r}; "
                f"valid: {sorted(schema)}"
            )
        why = schema[key].problem(val) if values else schema[key].type_problem(val)
        if why is not None:
            err = contracts.OptionError(f"{kind} plugin {name!r}", key, val, schema[key], why)
            raise PluginOptionError(f"{where}: {err.message(prefix + key if prefix else f'option {key}')}")
        out[key] = val
    return out


def type_ok(default: Any, val: Any) -> bool:
    """Whether ``val`` may replace the default ``default`` of a setting (a float accepts an
    int, a bool is not a number)."""
    return contracts.Option(default).type_problem(val) is None


def create(kind: str, name: str, options: dict[str, Any] | None = None, where: str = "<script>",
           prefix: str = "") -> Any:
    """Instantiate a plugin with every option, checked (:func:`resolve_options`)."""
    opts = resolve_options(kind, name, options, where, prefix)
    try:
        return get(kind, name)(**opts)
    except ValueError as exc:  # an option value the plugin refuses: say where it came from
        raise PluginOptionError(f"{where}: {exc}") from None


def describe(obj: Any, kind: str | None = None) -> dict[str, str]:
    """``{'name', 'version', 'class', 'origin'}`` of a plugin instance (or class), for result files.

    ``origin`` (with ``kind``) is the entry point or the plugin file the class came from.
    """
    cls = obj if isinstance(obj, type) else type(obj)
    out = {"name": cls.name, "version": cls.version, "class": f"{cls.__module__}.{cls.__qualname__}"}
    kind = kind or getattr(cls, "kind", None)
    if kind is not None:
        try:
            out["origin"] = origin(kind, cls.name)
        except PluginError:
            out["origin"] = f"module {cls.__module__}"
    return out


def description(cls: type) -> str:
    """One-line description of a plugin class: ``description`` or its docstring's first line."""
    text = (getattr(cls, "description", None) or cls.__doc__
            or getattr(sys.modules.get(cls.__module__), "__doc__", None) or "")
    for line in str(text).strip().splitlines():
        if line.strip():
            return line.strip()
    return ""
