"""Parameters declared by plugins of every kind: the load scenarios' own sensitivity
parameters (load.<name>) against central finite differences of the full nonlinear solve in
both engines, a load plugin from a plugin file with its own parameter, the registry's
validation of every kind's declaration, and `exutorso plugins` showing them."""

import json
from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso import registry, testing
from exutorso.case import CaseError
from exutorso.mechanics.params import GROUPED

CASES = Path(__file__).resolve().parents[2] / "cases"
SMALL = ["sensitivity.enabled=false", "load.options.total_N=100.0", "solve.load_steps=3"]


@pytest.fixture(scope="module")
def bone_pads():
    """The tissue-free bone-pad case, solved by both engines."""
    out, subject = {}, None
    for backend in ("exudyn", "reference"):
        case = et.load_case(CASES / "bone_pads.toml", overrides=SMALL + [f"solve.backend={backend}"])
        model = et.pipeline.build_model(case, subject=subject)
        subject = model.subject
        eq = et.solve(model)
        assert eq.converged
        out[backend] = (model, eq)
    return out


@pytest.mark.parametrize("backend", ["exudyn", "reference"])
def test_load_parameter_is_fd_of_the_full_solve(bone_pads, backend):
    model, eq = bone_pads[backend]
    sens = et.sensitivities(model, eq, params=["load.total_N"], check_fd=True)
    assert sens["S"].params == ["load.total_N"]
    fd = sens["fd_check"]["params"]["load.total_N"]
    assert sens["fd_check"]["passed"], fd
    col = sens["S"].S[:, 0]
    assert np.abs(col).max() > 1e-3  # m per unit ratio: a 250 N brace moves the spine by millimetres
    assert fd["max_abs_error"] < 1e-5 * np.abs(col).max()


def test_engines_agree_and_the_default_20_are_unchanged(bone_pads):
    cols = {}
    for backend, (model, eq) in bone_pads.items():
        default = et.sensitivities(model, eq)
        assert default["S"].params == [n for n in GROUPED if n not in ("mu", "lambda")]  # no tissue here
        both = et.sensitivities(model, eq, params=["kv_beta", "load.total_N"])
        assert both["S"].params == ["kv_beta", "load.total_N"]
        i = default["S"].params.index("kv_beta")
        np.testing.assert_allclose(both["S"].S[:, 0], default["S"].S[:, i], rtol=1e-10, atol=1e-14)
        cols[backend] = both["S"].S[:, 1]
    scale = np.abs(cols["reference"]).max()
    assert np.abs(cols["exudyn"] - cols["reference"]).max() < 1e-8 * scale


def test_load_ratio_in_a_case(bone_pads):
    model, _ = bone_pads["reference"]
    m2 = et.pipeline.build_model(model.case.with_overrides(["params.load.total_N=1.5"]), subject=model.subject)
    assert m2.loads.total() == pytest.approx(150.0)
    np.testing.assert_allclose(m2.loads.bone_force, 1.5 * model.loads.bone_force, rtol=1e-14)
    m3 = m2.with_params({"load.total_N": 0.5})  # ratios apply to the case's options
    assert m3.loads.total() == pytest.approx(50.0)
    assert m3.load_scenario_now().param_values() == {"total_N": 50.0}
    with pytest.raises(CaseError, match="outside the valid range"):
        et.pipeline.build_model(model.case.with_overrides(["params.load.total_N=1000.0"]), subject=model.subject)
    with pytest.raises(CaseError, match="declares"):
        et.pipeline.build_model(model.case.with_overrides(["params.load.scale=1.1"]), subject=model.subject)
    with pytest.raises(ValueError, match="load scenario's"):
        et.sensitivities(model, bone_pads["reference"][1], params=["load.scale"])


# ------------------------------------------------------------ a load plugin from a file
PLUGIN = '''
import numpy as np
from exutorso.mechanics.loads import Loads


class SidePush:
    """One lateral point force on a bone, tilted by an angle towards anterior."""

    kind = "load"
    name = "side_push"
    version = "1.0"
    options = {"bone": "rib_R8", "force_N": 40.0, "tilt_deg": 30.0}
    parameters = {
        "force_N": {"unit": "N", "default": 40.0, "range": [0.0, 500.0], "description": "push magnitude"},
        "tilt_deg": {"unit": "deg", "default": 30.0, "range": [-80.0, 80.0],
                     "description": "push direction from lateral towards anterior"},
    }

    def __init__(self, bone="rib_R8", force_N=40.0, tilt_deg=30.0):
        self.bone, self.force, self.tilt = bone, float(force_N), float(tilt_deg)

    def param_values(self):
        return {"force_N": self.force, "tilt_deg": self.tilt}

    def with_param_values(self, **values):
        v = {**self.param_values(), **values}
        return SidePush(self.bone, v["force_N"], v["tilt_deg"])

    def _point(self, context):
        b = context.bone_names.index(self.bone)
        v = context.subject.bone(self.bone).mesh.vertices
        return b, v[np.argmin(v[:, 0])]

    def build(self, context):
        b, p = self._point(context)
        a = np.radians(self.tilt)
        f = self.force * np.array([np.cos(a), 0.0, np.sin(a)])
        return Loads(bone=np.array([b]), bone_point=p[None], bone_force=f[None], info={"total_N": self.force})

    def loads_dparams(self, context, names):
        b, p = self._point(context)
        a = np.radians(self.tilt)
        d = {"force_N": np.array([np.cos(a), 0.0, np.sin(a)]),
             "tilt_deg": self.force * np.radians(1.0) * np.array([-np.sin(a), 0.0, np.cos(a)])}
        return [Loads(bone=np.array([b]), bone_point=p[None], bone_force=d[n][None]) for n in names]
'''


@pytest.fixture
def plugin_folder(tmp_path):
    folder = tmp_path / "my_plugins"
    folder.mkdir()
    (folder / "side_push.py").write_text(PLUGIN)
    yield folder
    registry.unload_path(folder)


def test_a_load_plugin_file_brings_its_parameters_into_s(plugin_folder, bone_pads):
    model, _ = bone_pads["reference"]
    case = model.case.with_overrides({"plugins.paths": [str(plugin_folder)], "load.scenario": "side_push",
                                      "load.options": {}, "solve.backend": "reference"})
    m = et.pipeline.build_model(case, subject=model.subject)
    assert m.plugins["load"]["origin"].endswith("side_push.py")
    from exutorso.mechanics.loads import LoadContext

    ctx = LoadContext(subject=m.subject, bone_names=m.bone_names, com=m.com, skin=None, n_nodes=0, base_dir=".")
    rel = testing.check_load_parameters(m.load_scenario, ctx)
    assert set(rel) == {"force_N", "tilt_deg"} and max(rel.values()) < 1e-6
    eq = et.solve(m)
    assert eq.converged
    sens = et.sensitivities(m, eq, params=["kv_gamma", "load.force_N", "load.tilt_deg"], check_fd=True)
    assert sens["S"].params == ["kv_gamma", "load.force_N", "load.tilt_deg"]
    assert sens["fd_check"]["passed"], sens["fd_check"]
    assert np.abs(sens["S"].S[:, 2]).max() > 1e-5  # the tilt moves the spine too (a nonlinear parameter)


def test_the_suite_catches_a_wrong_load_derivative(plugin_folder, bone_pads):
    registry.load_path(plugin_folder)
    cls = registry.get("load", "side_push")

    class WrongTilt(cls):
        name = "wrong_tilt"

        def loads_dparams(self, context, names):  # forgets the degree -> radian factor
            out = super().loads_dparams(context, names)
            for n, L in zip(names, out):
                if n == "tilt_deg":
                    L.bone_force = L.bone_force / np.radians(1.0)
            return out

        def with_param_values(self, **values):
            v = {**self.param_values(), **values}
            return WrongTilt(self.bone, v["force_N"], v["tilt_deg"])

    model, _ = bone_pads["reference"]
    from exutorso.mechanics.loads import LoadContext

    ctx = LoadContext(subject=model.subject, bone_names=model.bone_names, com=model.com, skin=None, n_nodes=0,
                      base_dir=".")
    with pytest.raises(AssertionError, match="tilt_deg"):
        testing.check_load_parameters(WrongTilt(), ctx)


# ------------------------------------------------------------ declarations of every kind
def _plugin(kind, **attrs):
    base = {"name": "p", "version": "0", "options": {}}
    methods = {"load": ("build",), "support": ("fixed",), "engine": ("solve", "linearize"), "subject": ("build",)}
    args = {"build": lambda self, context: None, "fixed": lambda self, bone_names: {},
            "solve": lambda self, model, settings: None, "linearize": lambda self, model, equilibrium,
            parameterisation: None}
    if kind == "subject":
        args["build"] = lambda self, base_dir: None
    ns = {**base, **{m: args[m] for m in methods[kind]}, **attrs}
    return type("Decl", (), ns)


GOOD = {"unit": "N", "default": 1.0, "range": [0.0, 2.0], "description": "d"}


@pytest.mark.parametrize("kind, params, match", [
    ("support", {"stiff": GOOD}, "support plugins declare none"),
    ("engine", {"tol": GOOD}, "engine plugins declare none"),
    ("subject", {"cobb_deg": GOOD}, "differentiable': False"),
    ("load", {"f": {**GOOD, "range": [2.0, 3.0]}}, "outside its range"),
    ("load", {"f": {k: v for k, v in GOOD.items() if k != "unit"}}, r"lacks \['unit'\]"),
    ("load", {"f": {**GOOD, "unit": 3}}, "'unit' must be a string"),
    ("load", {"f": {**GOOD, "default": "big"}}, "'default' must be a finite number"),
    ("load", {"f": {**GOOD, "range": [1.0]}}, "'range' must be"),
    ("load", {"f": {**GOOD, "differentiable": "yes"}}, "'differentiable' must be"),
    ("load", {"f": {**GOOD, "colour": "red"}}, "unknown field"),
    ("load", {"a.b": GOOD}, "must be an identifier"),
    ("load", {"f": GOOD}, "lacks the method param_values"),
    ("load", ["f"], "must be a dict"),
])
def test_malformed_declarations_name_the_class_and_field(kind, params, match):
    cls = _plugin(kind, parameters=params)
    with pytest.raises(registry.PluginError, match=match) as err:
        registry.validate(kind, cls, "file /x/my_plugin.py")
    assert "/x/my_plugin.py" in str(err.value) and "class Decl" in str(err.value)


def test_wellformed_declarations_of_every_kind_pass():
    registry.validate("subject", _plugin("subject", parameters={"cobb_deg": {**GOOD, "differentiable": False}}))
    registry.validate("support", _plugin("support", parameters={}))
    registry.validate("engine", _plugin("engine"))  # absent: none
    bad = _plugin("load", parameters={"f": GOOD}, param_values=lambda self: {"f": 1.0},
                  with_param_values=lambda self, **v: self, loads_dparams=lambda self, context: [])
    with pytest.raises(registry.PluginError, match=r"loads_dparams.*context, names"):
        registry.validate("load", bad)
    for kind in ("joint_law", "material", "load", "engine", "subject", "support"):
        for name in registry.available(kind):
            assert isinstance(registry.get(kind, name).parameters, dict), (kind, name)


def test_plugins_command_shows_the_parameters(capsys):
    from exutorso.cli import main

    assert main(["plugins", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["load"]["three_point_brace"]["parameters"] == ["total_N"]
    assert out["load"]["three_point_brace"]["parameter_specs"]["total_N"]["unit"] == "N"
    cobb = out["subject"]["synthetic"]["parameter_specs"]["cobb_deg"]
    assert cobb["differentiable"] is False and cobb["range"] == [0.0, 80.0]
    assert out["support"]["paper"]["parameters"] == [] and out["engine"]["exudyn"]["parameters"] == []
    assert main(["plugins"]) == 0
    table = capsys.readouterr().out
    assert "total_N [N]" in table and "swept: cobb_deg [deg]" in table


def test_skin_pad_force_column_both_engines():
    """The pad brace on the skin (node forces through the tissue): the load.total_N column
    against central differences of the full solve (Exudyn backend) and the reference engine's
    column against it, on a coarse mesh."""
    cols, subject = {}, None
    for backend in ("exudyn", "reference"):
        case = et.load_case(CASES / "scoliosis_pads.toml", overrides=[
            "tissue.n_tets=2000", "sensitivity.enabled=false", "solve.load_steps=1", f"solve.backend={backend}"])
        model = et.pipeline.build_model(case, subject=subject)
        subject = model.subject
        eq = et.solve(model)
        assert eq.converged
        sens = et.sensitivities(model, eq, params=["load.total_N"], check_fd=backend == "exudyn")
        cols[backend] = sens["S"].S[:, 0]
        if backend == "exudyn":
            fd = sens["fd_check"]
            assert fd["passed"], fd
            assert fd["params"]["load.total_N"]["max_abs_error"] < 1e-4 * np.abs(cols[backend]).max()
    scale = np.abs(cols["reference"]).max()
    assert scale > 1e-3
    assert np.abs(cols["exudyn"] - cols["reference"]).max() < 1e-8 * scale
