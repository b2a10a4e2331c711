"""Support sets as plugins: supports.variant, bone tables over a variant, result.json."""

import json
from pathlib import Path

import pytest

import exutorso as et
from exutorso.case import CaseError, case_from_dict, dumps_toml, load_case

CASES = Path(__file__).resolve().parents[2] / "cases"


def test_variants_give_the_paper_tables():
    paper = case_from_dict({}).supports
    assert paper == {"T1": {"translation": ["x", "z"], "rotation": []},
                     "pelvis": {"translation": ["x", "y", "z"], "rotation": ["y", "z"]}}
    t1 = case_from_dict({"supports": {"variant": "t1_rotation_fixed"}}).supports
    assert t1["T1"]["rotation"] == ["x", "y", "z"] and t1["pelvis"] == paper["pelvis"]
    pf = case_from_dict({"supports": {"variant": "pelvis_fixed"}}).supports
    assert pf["pelvis"]["rotation"] == ["x", "y", "z"] and pf["T1"] == paper["T1"]


def test_bone_tables_replace_the_variants_entry():
    c = case_from_dict({"supports": {"variant": "pelvis_fixed", "T1": {"translation": ["x"]},
                                     "sternum": {"translation": ["z"]}}})
    assert c.supports["T1"] == {"translation": ["x"], "rotation": []}
    assert c.supports["pelvis"]["rotation"] == ["x", "y", "z"]
    assert c.supports["sternum"] == {"translation": ["z"], "rotation": []}
    # the resolved case keeps the variant and only the case's own bone tables: re-runnable,
    # and another variant set on it later is not shadowed by the first variant's tables
    again = case_from_dict(c.data).with_overrides({"supports.variant": "paper"})
    assert again.supports["pelvis"]["rotation"] == ["y", "z"] and again.supports["T1"]["translation"] == ["x"]
    assert "variant = \"pelvis_fixed\"" in dumps_toml(c.data)


def test_bad_variants(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[supports]\nvariant = "glued"\n')
    with pytest.raises(CaseError, match="glued.*pelvis_fixed"):
        load_case(p)
    p.write_text("[supports]\nvariant = 3\n")
    with pytest.raises(CaseError, match="supports.variant"):
        load_case(p)


def test_variant_is_used_and_recorded(tmp_path):
    runs = {}
    for v in ("paper", "pelvis_fixed"):
        case = load_case(CASES / "bone_pads.toml", overrides=[f"supports.variant={v}", "load.options.total_N=100.0"])
        runs[v] = et.run(case, out_dir=tmp_path / v)
        res = json.loads((tmp_path / v / "result.json").read_text())
        assert res["supports"]["variant"] == v and res["plugins"]["support"]["name"] == v
        assert res["model"]["n_constraints"] == (7 if v == "paper" else 8)
    rx = {r["dof"] for r in runs["pelvis_fixed"].summary["reactions"] if r["bone"] == "pelvis"}
    assert "a" in rx  # the pelvis' tilt now carries a reaction
    d0 = runs["paper"].summary["spine"]["vertebra_rms_corner_displacement_mm"]
    d1 = runs["pelvis_fixed"].summary["spine"]["vertebra_rms_corner_displacement_mm"]
    assert d1["L5"] < d0["L5"]  # clamping the pelvis stiffens the lower spine
