"""Case files and the plugin registry: strict validation, overrides, round trips."""

import tomllib

import pytest

from exutorso import registry
from exutorso.case import CaseError, case_from_dict, dumps_toml, load_case
from exutorso.mechanics.params import GROUPED


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_are_filled(tmp_path):
    case = load_case(_write(tmp_path, 'name = "x"\n'))
    assert case.data["joints"]["law"] == "linear_axis_angle"
    assert set(case.data["params"]) == set(GROUPED) and all(v == 1.0 for v in case.data["params"].values())
    assert case.data["supports"] == {"variant": "paper", "options": {}}
    assert case.supports["T1"] == {"translation": ["x", "z"], "rotation": []}
    assert case.supports["pelvis"]["rotation"] == ["y", "z"]
    assert case.data["load"]["options"]["total_N"] == 250.0  # plugin defaults filled in
    assert case.data["base_dir"] == str(tmp_path.resolve())


def test_unknown_key_names_key_and_file(tmp_path):
    p = _write(tmp_path, "[solve]\nload_stepz = 3\n")
    with pytest.raises(CaseError) as e:
        load_case(p)
    assert "solve.load_stepz" in str(e.value) and str(p) in str(e.value) and "load_steps" in str(e.value)


def test_unknown_plugin_lists_available(tmp_path):
    p = _write(tmp_path, '[joints]\nlaw = "springy"\n')
    with pytest.raises(CaseError) as e:
        load_case(p)
    assert "springy" in str(e.value) and "linear_axis_angle" in str(e.value)


def test_unknown_plugin_option(tmp_path):
    p = _write(tmp_path, '[load]\nscenario = "bone_pads"\noptions = { totl_N = 3.0 }\n')
    with pytest.raises(CaseError, match="totl_N"):
        load_case(p)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[solve]\nload_steps = 'two'\n", "solve.load_steps must be int"),
        ("[params]\nkv_q = 1.0\n", "params.kv_q"),
        ("[params]\nkv_x = -1.0\n", "positive"),
        ("[supports.T1]\ntranslation = ['w']\n", "supports.T1.translation"),
        ("[supports.T1]\nrotation = ['x']\n", "two or three"),
        ("[tissue]\npoisson = 0.5\n", "poisson"),
        ("solve = 3\n", "solve must be a table"),
    ],
)
def test_bad_values(tmp_path, text, match):
    with pytest.raises(CaseError, match=match):
        load_case(_write(tmp_path, text))


def test_not_toml_and_missing(tmp_path):
    with pytest.raises(CaseError, match="not valid TOML"):
        load_case(_write(tmp_path, "name = \n"))
    with pytest.raises(CaseError, match="does not exist"):
        load_case(tmp_path / "nope.toml")


def test_overrides(tmp_path):
    p = _write(tmp_path, 'name = "x"\n')
    case = load_case(p, overrides=["params.kv_gamma=1.1", "solve.load_steps=3", "load.options.apex=T9",
                                   "tissue.enabled=true"])
    assert case.data["params"]["kv_gamma"] == 1.1
    assert case.data["solve"]["load_steps"] == 3
    assert case.data["load"]["options"]["apex"] == "T9"
    assert case.data["tissue"]["enabled"] is True
    with pytest.raises(CaseError, match="solve.nope"):
        load_case(p, overrides=["solve.nope=1"])
    with pytest.raises(CaseError, match="dotted.key=value"):
        load_case(p, overrides=["params.kv_x"])
    again = case.with_overrides(["params.mu=0.9"])
    assert again.data["params"]["mu"] == 0.9 and again.data["params"]["kv_gamma"] == 1.1


def test_resolved_case_round_trips(tmp_path):
    case = load_case(_write(tmp_path, 'name = "x"\n[params]\nkr_beta = 2.0\n'), overrides=["load.options.total_N=100"])
    text = dumps_toml(case.data)
    again = case_from_dict(tomllib.loads(text))
    assert again.data == case.data


def test_registry_lookup_and_errors():
    assert "linear_axis_angle" in registry.available("joint_law")
    assert "exudyn" in registry.available("engine")
    with pytest.raises(registry.PluginError, match="available"):
        registry.get("joint_law", "nope")
    with pytest.raises(registry.PluginError, match="unknown plugin kind"):
        registry.available("solver")


def test_runtime_registration_duplicates_and_validation():
    class Law:
        name = "test_law_xyz"
        version = "0"
        options = {}
        energy = wrench = tangent = wrench_dk = lambda self, u, k: None  # noqa: E731

    registry.register("joint_law", Law)
    try:
        assert registry.get("joint_law", "test_law_xyz") is Law
        with pytest.raises(registry.PluginError, match="already registered"):
            registry.register("joint_law", Law)
    finally:
        registry.unregister("joint_law", "test_law_xyz")

    class Dup(Law):
        name = "linear_axis_angle"

    with pytest.raises(registry.PluginError, match="already registered"):
        registry.register("joint_law", Dup)

    class Broken:
        name = "broken"
        version = "0"
        options = {}

    with pytest.raises(registry.PluginError, match="lacks the method"):
        registry.register("joint_law", Broken)


def test_plugins_never_import_the_engine():
    """Joint, material, load, subject and support plugins are pure physics, and the reference
    engine is independent of Exudyn: only the Exudyn backend imports exudyn."""
    import pathlib

    import exutorso
    import exutorso_plugins

    allowed = pathlib.Path(exutorso_plugins.__file__).parent / "engines" / "exudyn_engine"
    offenders = []
    for root in (pathlib.Path(exutorso_plugins.__file__).parent, pathlib.Path(exutorso.__file__).parent):
        for f in sorted(root.rglob("*.py")):
            text = f.read_text()
            if allowed not in f.parents and ("import exudyn" in text or "from exudyn" in text):
                offenders.append(str(f))
    assert offenders == []
