"""Plugin options declared once, as a schema (exutorso.contracts.Option): what it accepts
and refuses, the messages, the plugins that still declare plain defaults, `exutorso plugins
NAME` and the generated reference docs/plugins-reference.md."""

import json
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso import plugin_docs, registry
from exutorso.case import CaseError, load_case
from exutorso.cli import main
from exutorso.contracts import Configurable, Option, OptionError

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("opt, good, bad, valid", [
    (Option(250.0, "f", unit="N", range=(0.0, None)), [0, 2.5, 1e9], [-1.0, True, "1", float("nan")], "a number >= 0"),
    (Option(30.0, "a", range=(0.0, 120.0), bounds="()"), [0.1, 119.9], [0.0, 120.0, float("inf")],
     "a number in (0, 120)"),
    (Option(30, "n", range=(2, None)), [2, 1000], [1, 2.0, True], "an integer >= 2"),
    (Option(True, "b"), [True, False], [1, "true"], "true or false"),
    (Option("auto", "s", choices=("auto", "left")), ["left"], ["up", 1, None], "'auto', 'left'"),
    (Option([0.1, 0.2], "size", length=2, range=(0.0, None), bounds="()"), [[1, 2], (0.3, 0.4)],
     [[0.1], [0.1, 0.0], [0.1, "x"], "0.1"], "a list of 2 numbers, each > 0"),
    (Option([6.0], "straps", length=(1, None)), [[1.0, 2.0]], [[]], "a non-empty list of numbers"),
    (Option([], "overrides", item=str), [[], ["a=1"]], [[1]], "a list of strings"),
    (Option(None, "unset", type=float, range=(0.0, 70.0)), [None, 3, 70.0], [71.0, "x"], "a number in [0, 70]"),
    (Option(None, "anything"), [None, "T8", 3], [], "see the description"),
])
def test_option_accepts_and_refuses(opt, good, bad, valid):
    assert opt.valid() == valid
    assert opt.declaration_problem() is None
    for v in good:
        assert opt.problem(v) is None, v
    for v in bad:
        assert opt.problem(v) is not None, v


def test_bad_declarations_are_found():
    assert "default" in Option(-1.0, "x", range=(0.0, None)).declaration_problem()
    assert "default" in Option("up", "x", choices=("left", "right")).declaration_problem()
    assert "bounds" in Option(1.0, "x", range=(0.0, 2.0), bounds="[[").declaration_problem()
    assert "low > high" in Option(1.0, "x", range=(2.0, 0.0)).declaration_problem()


class _Pad(Configurable):
    """A schema plugin for these tests."""

    kind = "load"
    name = "tp_schema_pad"
    version = "0"
    parameters: dict = {}
    options = {"force_N": Option(10.0, "push", unit="N", range=(0.0, None)),
               "side": Option("left", "which side", choices=("left", "right")),
               "size_m": Option([0.1, 0.1], "pad size [height, width]", unit="m", length=2, range=(0.0, None),
                                bounds="()")}

    def configure(self, force_N, side, size_m):
        if side == "right" and force_N > 100:
            raise ValueError(f"tp_schema_pad: force_N = {force_N} must be <= 100 on the right")
        self.force, self.side, self.size = float(force_N), side, list(size_m)

    def build(self, context):  # pragma: no cover - not solved here
        raise NotImplementedError


def test_configurable_fills_defaults_and_checks_direct_construction():
    p = _Pad()
    assert (p.force, p.side, p.size) == (10.0, "left", [0.1, 0.1])
    assert _Pad(force_N=3).force == 3.0
    with pytest.raises(OptionError) as e:
        _Pad(force_N=-2.0)
    assert e.value.key == "force_N"
    assert str(e.value) == "option force_N = -2.0 must be a number >= 0 (load plugin 'tp_schema_pad': push [N])"
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['forc_N'\] \(did you mean 'force_N'\?\)"):
        _Pad(forc_N=1.0)
    with pytest.raises(ValueError, match="must be <= 100 on the right"):  # what the schema cannot say
        _Pad(side="right", force_N=200.0)


def test_registry_names_the_case_key_plugin_value_and_what_is_valid():
    registry.register("load", _Pad)
    try:
        for given, words in [
            ({"force_N": -2.0}, ["c.toml [load]: load.options.force_N = -2.0 must be a number >= 0",
                                 "load plugin 'tp_schema_pad'", "push [N]"]),
            ({"side": "up"}, ["load.options.side = 'up'; valid: 'left', 'right'"]),
            ({"size_m": [0.1, 0.0]}, ["load.options.size_m = [0.1, 0.0] must be a list of 2 numbers, each > 0",
                                      "pad size [height, width] [m]"]),
            ({"force_N": "ten"}, ["load.options.force_N = 'ten' must be a number >= 0"]),
        ]:
            with pytest.raises(registry.PluginOptionError) as e:
                registry.resolve_options("load", "tp_schema_pad", given, "c.toml [load]", prefix="load.options.")
            for w in words:
                assert w in str(e.value), (w, str(e.value))
        # without a prefix the option is named as such; a refusal of the plugin's own says where
        with pytest.raises(registry.PluginOptionError, match=r"^s.py: option force_N = -2.0 must be"):
            registry.create("load", "tp_schema_pad", {"force_N": -2.0}, "s.py")
        with pytest.raises(registry.PluginOptionError, match=r"^s.py: tp_schema_pad: force_N = 200.0 must be <= 100"):
            registry.create("load", "tp_schema_pad", {"force_N": 200.0, "side": "right"}, "s.py")
        with pytest.raises(registry.PluginError, match="unknown option 'forc_N'.*did you mean 'force_N'"):
            registry.resolve_options("load", "tp_schema_pad", {"forc_N": 1.0}, "c.toml [load]")
    finally:
        registry.unregister("load", "tp_schema_pad")


def test_a_case_gets_the_type_checked_when_read_and_the_value_when_built(tmp_path):
    """The case file's key, the plugin, the value and what is valid: a wrong type when the
    case is read, a value outside the schema when the plugin is made (as before the schema)."""
    case = tmp_path / "c.toml"
    case.write_text('[load]\nscenario = "three_point_brace"\noptions = { balance = 3 }\n')
    with pytest.raises(CaseError) as e:
        load_case(case)
    msg = str(e.value)
    assert str(case) in msg and "[load]: load.options.balance = 3; valid: 'lateral', 'none'" in msg
    assert "load plugin 'three_point_brace'" in msg
    case.write_text('[solve]\noptions = { pcg_max_iterations = 2.5 }\n')
    with pytest.raises(CaseError, match=r"\[solve\]: solve.options.pcg_max_iterations = 2.5 must be an integer >= 2"):
        load_case(case)
    case.write_text('[subject]\noptions = { cobb_deg = 95.0 }\n[solve]\noptions = { pcg_max_iterations = 1 }\n')
    c = load_case(case)  # the values are the plugins' to check, when they are made
    with pytest.raises(registry.PluginOptionError,
                       match=r"c.toml \[subject\]: subject.options.cobb_deg = 95.0 must be a number in \[0, 80\] .*\[deg\]"):
        et.build(c)
    with pytest.raises(registry.PluginOptionError,
                       match=r"\[solve\]: solve.options.pcg_max_iterations = 1 must be an integer >= 2"):
        et.pipeline.engine_of(et.build(c.with_overrides({"subject.options": {}})))


def test_old_style_plugins_with_plain_defaults_keep_working():
    """A third-party plugin that declares ``options = {key: default}`` and its own ``__init__``
    (the older form): defaults filled in, the type of the default checked, the rest its own."""

    class OldLaw:
        name = "tp_old_style_law"
        version = "1"
        options = {"factor": 0.9, "scale_axes": [1.0, 1.0], "label": "x", "anything": None}

        def __init__(self, factor=0.9, scale_axes=(1.0, 1.0), label="x", anything=None):
            if not 0 < factor <= 1:
                raise ValueError(f"tp_old_style_law: factor = {factor} must be in (0, 1]")
            self.f, self.axes, self.label, self.anything = factor, scale_axes, label, anything

        def energy(self, u, k):
            return 0.5 * self.f * np.sum(k * u * u, axis=-1)

        def wrench(self, u, k):
            return self.f * k * u

        def tangent(self, u, k):
            H = np.zeros(u.shape + (6,))
            H[:, range(6), range(6)] = self.f * k
            return H

        def wrench_dk(self, u, k):
            D = np.zeros(u.shape + (6,))
            D[:, range(6), range(6)] = self.f * u
            return D

    registry.register("joint_law", OldLaw)
    try:
        law = registry.create("joint_law", "tp_old_style_law", {"factor": 1, "scale_axes": ["any", 3]})
        assert (law.f, law.axes, law.label, law.anything) == (1, ["any", 3], "x", None)  # list items are its own
        assert registry.resolve_options("joint_law", "tp_old_style_law", None, "w") == {
            "factor": 0.9, "scale_axes": [1.0, 1.0], "label": "x", "anything": None}
        assert registry.create("joint_law", "tp_old_style_law", {"anything": {"a": 1}}).anything == {"a": 1}
        for bad in ({"factor": "high"}, {"label": 3}, {"scale_axes": 1.0}):
            with pytest.raises(registry.PluginOptionError, match="option .* must be"):
                registry.create("joint_law", "tp_old_style_law", bad, "w")
        with pytest.raises(registry.PluginOptionError, match="^w: tp_old_style_law: factor = 2 must be in"):
            registry.create("joint_law", "tp_old_style_law", {"factor": 2}, "w")
        from exutorso import testing

        testing.check_options("joint_law", "tp_old_style_law")
        testing.check_joint_law(law)
    finally:
        registry.unregister("joint_law", "tp_old_style_law")


def test_registry_refuses_a_bad_schema_when_the_plugin_loads():
    class BadDefault(_Pad):
        name = "tp_bad_default"
        options = {**_Pad.options, "force_N": Option(-1.0, "push", unit="N", range=(0.0, None))}

    with pytest.raises(registry.PluginError, match="option 'force_N': its default -1.0 must be a number >= 0"):
        registry.register("load", BadDefault)

    class MissingOption(_Pad):
        name = "tp_missing_option"
        options = {**_Pad.options, "extra": Option(1.0, "one more")}

    with pytest.raises(registry.PluginError, match=r"configure\(.*\) does not take its options"):
        registry.register("load", MissingOption)


def test_sensitivity_parameters_derive_from_their_options():
    for kind, name, p in [("load", "bone_pads", "total_N"), ("load", "three_point_brace", "total_N"),
                          ("load", "force_file", "scale"), ("load", "transfer", "scale")]:
        cls = registry.get(kind, name)
        spec, opt = cls.parameters[p], cls.options[p]
        assert (spec["default"], spec["unit"], spec["description"]) == (opt.default, opt.unit, opt.description)
    law = registry.get("joint_law", "bilinear_asymmetric")
    assert [law.parameters[f"asymmetry_{a}"]["default"] for a in ("x", "y", "z", "alpha", "beta", "gamma")] == \
        law.options["asymmetry"].default


def test_plugins_command_prints_the_options(capsys):
    assert main(["plugins", "three_point_brace", "engine:reference"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("total_N"))
    assert "250.0" in line and " N " in line and "a number >= 0" in line and "total brace force" in line
    assert "'splu', 'spsolve', 'dense'" in out and "options in solve.options" in out
    assert main(["plugins", "three_point_brac"]) == 2
    assert "did you mean 'three_point_brace'" in capsys.readouterr().err
    assert main(["plugins", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    spec = data["load"]["contact_brace"]["option_specs"]["grid_nphi"]
    assert spec["default"] == 120 and spec["range"] == [24, 720] and spec["valid"] == "an integer in [24, 720]"
    assert data["load"]["contact_brace"]["options"]["grid_nphi"] == 120


def test_the_committed_reference_is_up_to_date():
    committed = (ROOT / plugin_docs.REFERENCE_PATH).read_text()
    assert committed == plugin_docs.reference(), (
        f"{plugin_docs.REFERENCE_PATH} is out of date with the plugins' option schemas; regenerate it with "
        f"`exutorso plugins --markdown > {plugin_docs.REFERENCE_PATH}`")
    for kind in plugin_docs.ORDER:  # every built-in plugin and each of its options is in it
        for name in plugin_docs.builtin(kind):
            assert f"### `{name}`" in committed
            for key in registry.get(kind, name).options:
                assert f"| `{key}` |" in committed
