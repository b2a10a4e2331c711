"""The plugins' options as tables and as the documentation's reference, read from their
schemas (:class:`exutorso.contracts.Option`).

:func:`option_table` is what ``exutorso plugins NAME`` prints; :func:`reference` is
``docs/plugins-reference.md`` (``exutorso plugins --markdown > docs/plugins-reference.md``
writes it, and a test fails when the committed file differs from it). Both show, per
option, its name, default, unit, what is valid and its description.
"""

from __future__ import annotations

import json
import math
from typing import Any

from . import registry
from .case import _PLUGIN_SLOTS as SLOTS  # kind -> (the case table naming the plugin, its key)
from .contracts import option_schema

#: the kinds in the order of the data path (case file -> subject -> model -> loads -> solve)
ORDER = ("subject", "joint_law", "material", "load", "support", "engine")
TITLES = {"subject": "Subjects", "joint_law": "Joint laws", "material": "Tissue materials",
          "load": "Load scenarios", "support": "Support sets", "engine": "Engine backends"}
#: how a default of None (the plugin chooses) is shown
UNSET = "(unset)"
#: the reference, relative to the repository
REFERENCE_PATH = "docs/plugins-reference.md"


def value_text(v: Any) -> str:
    """A value as a case file writes it (TOML): ``250.0``, ``"auto"``, ``[2.0, 1.0]``,
    ``true``; ``None`` is ``(unset)``."""
    if v is None:
        return UNSET
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if v != v else ("inf" if v > 0 else "-inf")
        return repr(v) if 1e-4 <= abs(v) < 1e6 or v == 0 else f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(value_text(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return str(v)


def option_rows(cls: type) -> list[dict[str, str]]:
    """One row per option of a plugin class: ``option``, ``default``, ``unit``, ``valid``,
    ``description`` (all text)."""
    return [{"option": key, "default": value_text(opt.default), "unit": opt.unit, "valid": opt.valid(),
             "description": opt.description} for key, opt in option_schema(cls).items()]


def _heading(kind: str, name: str, cls: type) -> str:
    return f"{kind} plugin {name!r} {cls.version}: {registry.description(cls)}".rstrip(": ")


def option_table(kind: str, name: str) -> str:
    """The options of one plugin as a text table (``exutorso plugins NAME``)."""
    cls = registry.get(kind, name)
    table, _ = SLOTS[kind]
    rows = option_rows(cls)
    head = f"{_heading(kind, name, cls)}\n(case file: [{table}] {SLOTS[kind][1]} = \"{name}\", options in {table}.options)"
    if not rows:
        return head + "\n  no options\n"
    cols = ("option", "default", "unit", "valid", "description")
    width = [max(len(c), *(len(r[c]) for r in rows)) for c in cols]

    def fmt(cells):
        return "  " + "  ".join(c.ljust(w) for c, w in zip(cells, width)).rstrip()

    lines = [head, fmt(cols), fmt(["-" * w for w in width])]
    lines += [fmt([r[c] for c in cols]) for r in rows]
    return "\n".join(lines) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _code(text: str) -> str:
    return f"`{text}`" if text else ""


def builtin(kind: str) -> list[str]:
    """Names of the plugins of a kind that this distribution (exutorso) declares."""
    return [n for n in registry.available(kind) if registry.distribution(kind, n) == "exutorso"]


def reference(names: dict[str, list[str]] | None = None) -> str:
    """The option reference (markdown) of the plugins ``names`` (kind -> names; default:
    the built-in plugins), in the order of the data path."""
    names = names if names is not None else {k: builtin(k) for k in ORDER}
    out = ["# Plugin reference", "",
           "Every option of every built-in plugin: its default, unit, what is valid and what it is.",
           "This file is generated from the plugins' option schemas (`exutorso plugins --markdown >",
           "docs/plugins-reference.md`; a test fails when it is out of date): edit the schema in the",
           "plugin, not this file. `exutorso plugins NAME` prints the same table for any registered",
           "plugin, plugin files included.", "",
           "A case file picks one plugin per slot by name and sets its options in the slot's table, for",
           "example `[load] scenario = \"three_point_brace\"` with `options = { total_N = 200.0 }` (on the",
           "command line `--set load.options.total_N=200`). An option the case does not set takes its",
           "default. An unknown option or a value of the wrong type is refused when the case is read, a",
           "value not among the valid ones or outside the range when the plugin is made (the model is",
           "built); the message names the case file, the key, the plugin, the value and what is valid.", ""]
    for kind in ORDER:
        if not names.get(kind):
            continue
        table, key = SLOTS[kind]
        out += [f"## {TITLES[kind]}", "", f"Chosen by `{table}.{key}`; options in `{table}.options`.", ""]
        for name in names[kind]:
            cls = registry.get(kind, name)
            out += [f"### `{name}` ({cls.version})", "", registry.description(cls) or "(no description)", ""]
            rows = option_rows(cls)
            if rows:
                out += ["| option | default | unit | valid | description |", "|---|---|---|---|---|"]
                out += [f"| `{r['option']}` | {_code(_cell(r['default'])) if r['default'] != UNSET else UNSET} | "
                        f"{_cell(r['unit'])} | {_cell(r['valid'])} | {_cell(r['description'])} |" for r in rows]
            else:
                out.append("No options.")
            params = getattr(cls, "parameters", None) or {}
            if params:
                prefix = {"joint_law": "law.", "load": "load.", "material": ""}.get(kind)
                cells = []
                for p, s in params.items():
                    unit = f" [{s['unit']}]"
                    if s.get("differentiable", True) and prefix is not None:
                        cells.append(f"`{prefix}{p}`{unit}")
                    else:
                        cells.append(f"`{p}`{unit} (swept, no derivative)")
                out += ["", "Sensitivity parameters: " + ", ".join(cells) + "."]
            out.append("")
    return "\n".join(out).rstrip("\n") + "\n"
