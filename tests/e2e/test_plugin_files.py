"""Plugin files: a third-party-style plugin of each kind, written into a temporary folder,
is discovered (case key plugins.paths, --plugin-path, EXUTORSO_PLUGIN_PATH), validated,
used from a case file and recorded in the result's provenance; broken ones are refused
with the file and the missing member named."""

import json
import sys
import textwrap

import pytest

import exutorso as et
from exutorso import registry, testing
from exutorso.case import CaseError, load_case
from exutorso.cli import main

PLUGINS = {
    "my_law.py": '''
        """A softer linear law (third-party style)."""
        import numpy as np

        class SoftLinear:
            """Linear joints at 90 % of the given stiffness."""
            kind = "joint_law"
            name = "tp_soft_linear"
            version = "1.2.3"
            options = {"factor": 0.9}

            def __init__(self, factor=0.9):
                self.f = factor

            def energy(self, u, k):
                return 0.5 * self.f * np.sum(k * u * u, axis=-1)

            def wrench(self, u, k):
                return self.f * k * u

            def tangent(self, u, k):
                H = np.zeros(u.shape + (6,), dtype=np.result_type(u, k))
                H[:, range(6), range(6)] = self.f * k
                return H

            def wrench_dk(self, u, k):
                D = np.zeros(u.shape + (6,), dtype=np.result_type(u, k))
                D[:, range(6), range(6)] = self.f * u
                return D
    ''',
    "my_material.py": '''
        from exutorso_plugins.materials.neo_hookean import NeoHookean

        class TPNeoHookean(NeoHookean):
            """Neo-Hookean, re-registered by a third party."""
            kind = "material"
            name = "tp_neo_hookean"
            version = "0.0.1"
    ''',
    "my_load.py": '''
        import numpy as np
        from exutorso.mechanics.loads import Loads

        class ApexPush:
            """One lateral push on the T9 vertebra."""
            kind = "load"
            name = "tp_apex_push"
            version = "0.1"
            options = {"force_N": 20.0}

            def __init__(self, force_N=20.0):
                self.f = force_N

            def build(self, context):
                b = context.bone_names.index("T9")
                return Loads(bone=np.array([b]), bone_point=context.com[[b]],
                             bone_force=np.array([[-self.f, 0.0, 0.0]]), info={"total_N": self.f})
    ''',
    "my_supports.py": '''
        class SacrumClamp:
            """T1 fixed laterally and antero-posteriorly, pelvis clamped."""
            kind = "support"
            name = "tp_clamp"
            version = "0.2"
            options = {}

            def fixed(self, bone_names):
                return {"T1": {"translation": ["x", "z"], "rotation": []},
                        "pelvis": {"translation": ["x", "y", "z"], "rotation": ["x", "y", "z"]}}
    ''',
    "my_engine.py": '''
        from exutorso_plugins.engines.reference import ReferenceEngine

        class TPEngine(ReferenceEngine):
            """The reference solver under another name."""
            kind = "engine"
            name = "tp_engine"
            version = "9.9"
    ''',
    "my_subject.py": '''
        from exutorso_plugins.subjects.synthetic import SyntheticSubject

        class TPSubject(SyntheticSubject):
            """The synthetic adolescent, from a plugin file."""
            kind = "subject"
            name = "tp_subject"
            version = "0.3"
    ''',
    "_helper.py": "raise RuntimeError('files starting with _ are not plugin files')\n",
}

CASE = '''
name = "third_party"
[plugins]
paths = ["{folder}"]
[subject]
source = "tp_subject"
options = {{ preset = "scoliosis" }}
[joints]
law = "tp_soft_linear"
options = {{ factor = 0.8 }}
[tissue]
enabled = true
material = "tp_neo_hookean"
n_tets = 2000
[supports]
variant = "tp_clamp"
[load]
scenario = "tp_apex_push"
[solve]
backend = "tp_engine"
'''


def _write_plugins(folder, files):
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(textwrap.dedent(text))
    return folder


@pytest.fixture
def plugin_dir(tmp_path):
    folder = _write_plugins(tmp_path / "my_plugins", PLUGINS)
    yield folder
    registry.unload_path(folder)


def test_third_party_plugins_of_every_kind_run_from_a_case(plugin_dir, tmp_path):
    path_before = list(sys.path)
    case_file = tmp_path / "c.toml"
    case_file.write_text(CASE.format(folder="my_plugins"))  # relative to the case file
    case = load_case(case_file)
    assert sys.path == path_before  # imported without changing sys.path
    for kind, name in [("joint_law", "tp_soft_linear"), ("material", "tp_neo_hookean"), ("load", "tp_apex_push"),
                       ("support", "tp_clamp"), ("engine", "tp_engine"), ("subject", "tp_subject")]:
        assert registry.origin(kind, name).startswith(f"file {plugin_dir}")
    run = et.run(case, out_dir=tmp_path / "out")
    assert run.summary["solver"]["converged"]
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    expected = {"joint_law": ("tp_soft_linear", "my_law.py"), "material": ("tp_neo_hookean", "my_material.py"),
                "load": ("tp_apex_push", "my_load.py"), "support": ("tp_clamp", "my_supports.py"),
                "engine": ("tp_engine", "my_engine.py"), "subject": ("tp_subject", "my_subject.py")}
    for kind, (name, file) in expected.items():
        rec = res["plugins"][kind]
        assert rec["name"] == name and rec["origin"] == f"file {plugin_dir / file}", rec
    assert res["plugins"]["joint_law"]["version"] == "1.2.3"
    assert res["supports"]["variant"] == "tp_clamp"
    assert res["supports"]["fixed"]["pelvis"]["rotation"] == ["x", "y", "z"]
    assert res["resolved_case"]["joints"]["options"] == {"factor": 0.8}
    # the plugins used here pass their contract suites too
    testing.check_joint_law(testing.instance("joint_law", "tp_soft_linear"))
    testing.check_material(testing.instance("material", "tp_neo_hookean"))
    testing.check_support(testing.instance("support", "tp_clamp"))
    testing.check_load_balance(run.model, run.equilibrium)
    # the law really is used: 0.8 of the stiffness gives larger displacements than the linear law
    lin = et.run(case.with_overrides({"joints.law": "linear_axis_angle", "joints.options": {}}))
    assert (run.summary["spine"]["max_vertebra_displacement_mm"]
            > lin.summary["spine"]["max_vertebra_displacement_mm"] * 1.05)


def test_plugin_path_from_cli_and_environment(plugin_dir, monkeypatch, capsys):
    assert main(["plugins", "--plugin-path", str(plugin_dir)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "tp_soft_linear" in ln)
    assert "joint_law" in line and "1.2.3" in line and "my_law.py" in line and "Linear joints at 90 %" in line
    assert main(["plugins", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["support"]["tp_clamp"]["version"] == "0.2"
    assert data["joint_law"]["linear_axis_angle"]["options"] == {}
    registry.unload_path(plugin_dir)
    assert "tp_clamp" not in registry.available("support")
    monkeypatch.setenv(registry.ENV_VAR, str(plugin_dir))
    assert "tp_clamp" in registry.available("support")


BROKEN = {
    "missing": ('''
        class NoDk:
            kind = "joint_law"
            name = "tp_no_dk"
            version = "0"
            options = {}
            def energy(self, u, k): return 0
            def wrench(self, u, k): return 0
            def tangent(self, u, k): return 0
    ''', "wrench_dk"),
    "signature": ('''
        class Bad:
            kind = "joint_law"
            name = "tp_bad_sig"
            version = "0"
            options = {}
            def energy(self, u, k): return 0
            def wrench(self, u): return 0
            def tangent(self, u, k): return 0
            def wrench_dk(self, u, k): return 0
    ''', "wrench"),
    "no_version": ('''
        class NoVersion:
            kind = "support"
            name = "tp_no_version"
            options = {}
            def fixed(self, bone_names): return {}
    ''', "version"),
    "bad_kind": ('''
        class Odd:
            kind = "brace"
            name = "tp_odd"
            version = "0"
            options = {}
    ''', "brace"),
    "no_kind": ('''
        class Forgot:
            name = "tp_forgot"
            version = "0"
            options = {}
            def fixed(self, bone_names): return {}
    ''', "kind"),
    "import_error": ("import not_a_module_anywhere\n", "not_a_module_anywhere"),
    "param_fields": ('''
        from exutorso_plugins.joints.bilinear import BilinearAsymmetric

        class NoUnit(BilinearAsymmetric):
            kind = "joint_law"
            name = "tp_no_unit"
            parameters = {"asymmetry_alpha": {"default": 0.17, "range": [0, 1], "description": "r"}}
    ''', "unit"),
    "param_method": ('''
        from exutorso_plugins.joints.linear import LinearAxisAngle

        class NoDerivative(LinearAxisAngle):
            kind = "joint_law"
            name = "tp_no_derivative"
            parameters = {"c": {"unit": "-", "default": 1.0, "range": [0, 2], "description": "c"}}
            def param_values(self): return {"c": 1.0}
            def with_param_values(self, **v): return self
    ''', "wrench_dparams"),
}


@pytest.mark.parametrize("what", sorted(BROKEN))
def test_broken_plugin_names_file_and_member(tmp_path, what, capsys):
    text, member = BROKEN[what]
    folder = _write_plugins(tmp_path / "broken", {f"{what}.py": text})
    case_file = tmp_path / "c.toml"
    case_file.write_text('[plugins]\npaths = ["broken"]\n')
    with pytest.raises(CaseError) as e:
        load_case(case_file)
    msg = str(e.value)
    assert str(folder / f"{what}.py") in msg and member in msg, msg
    assert main(["plugins", "--plugin-path", str(folder)]) == 2
    err = capsys.readouterr().err
    assert str(folder / f"{what}.py") in err and member in err
    registry.unload_path(folder)


def test_missing_folder_and_duplicate_name(tmp_path, plugin_dir):
    case_file = tmp_path / "c.toml"
    case_file.write_text('[plugins]\npaths = ["nowhere"]\n')
    with pytest.raises(CaseError, match="plugins.paths.*nowhere"):
        load_case(case_file)
    registry.load_path(plugin_dir)
    other = _write_plugins(tmp_path / "other", {"dup.py": PLUGINS["my_supports.py"]})
    with pytest.raises(registry.PluginError, match="tp_clamp.*already taken.*my_supports.py"):
        registry.load_path(other)
    registry.unload_path(other)
    clash = _write_plugins(tmp_path / "clash", {"paper.py": PLUGINS["my_supports.py"].replace("tp_clamp", "paper")})
    with pytest.raises(registry.PluginError, match="'paper' is already taken.*entry point"):
        registry.load_path(clash)
    registry.unload_path(clash)
