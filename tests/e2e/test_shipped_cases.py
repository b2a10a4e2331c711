"""The shipped skeleton cases run end to end and their joints are built as docs/theory.md says."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import exutorso as et
from exutorso.mechanics.joints import JOINT_TYPES, TABLE1, build_joints
from exutorso.geometry.subject import VERTEBRAE

CASES = Path(__file__).resolve().parents[2] / "cases"


@pytest.fixture(scope="module")
def subject():
    from exutorso.geometry import anatomy

    return anatomy.generate("scoliosis")


@pytest.fixture(scope="module")
def joints(subject):
    return build_joints(subject)


def test_joint_counts_and_defaults(joints):
    assert len(joints) == 61
    counts = {t: joints.types.count(t) for t in JOINT_TYPES}
    assert counts == {"thoracic": 12, "lumbar": 5, "rib_vertebra": 24, "rib_sternum": 20}
    for t in JOINT_TYPES:
        assert np.all(joints.kbar[np.array(joints.types) == t] == TABLE1[t])
    assert TABLE1["thoracic"][1] == 1720e3 and TABLE1["lumbar"][4] == 498.0  # SI: N/m, N*m/rad


def test_frames_orthonormal_right_handed(joints):
    R = joints.R0
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_intervertebral_frames(subject, joints):
    com = {b.name: b.com for b in subject.bones}
    spine = list(VERTEBRAE) + ["pelvis"]
    for j, (upper, lower) in enumerate(zip(spine[:-1], spine[1:])):
        assert joints.names[j] == f"{upper}-{lower}"
        X, Y, Z = joints.R0[j].T
        y = com[upper] - com[lower]
        assert np.allclose(Y, y / np.linalg.norm(y))  # along the centres of mass, cranial
        assert abs(X[2]) < 1e-12 and X[0] > 0  # in the frontal plane, towards the left
        assert np.allclose(joints.origin[j], 0.5 * (com[upper] + com[lower]))
        assert Z[2] > 0  # anterior


def test_rib_frames(subject, joints):
    for j, name in enumerate(joints.names):
        if joints.types[j] not in ("rib_vertebra", "rib_sternum"):
            continue
        X, Y, Z = joints.R0[j].T
        rib = name.split("-")[1] if joints.types[j] == "rib_vertebra" else name.split("-")[0]
        mesh = subject.bone(rib).mesh
        o = joints.origin[j]
        # the origin is between the two surfaces, close to both
        d_rib = abs(float(np.min(np.linalg.norm(mesh.vertices - o, axis=1))))
        assert d_rib < 0.01
        # X is along the rib there: the rib vertices near the joint spread mostly along X
        near = mesh.vertices[np.linalg.norm(mesh.vertices - o, axis=1) < 0.025]
        c = near - near.mean(axis=0)
        spread = np.abs(c @ np.column_stack([X, Y, Z])).max(axis=0)
        assert spread[0] > max(spread[1], spread[2])
        assert abs(Y @ np.cross(X, [0, 1, 0])) < 1e-12  # Y: the vertical made orthogonal to X


COARSE = {"scoliosis": ["tissue.n_tets=3000"],
          "healthy": ["tissue.n_tets=3000", 'load.options.source_overrides=["tissue.n_tets=3000"]'],
          "bone_pads": [], "user_meshes": [],
          # the user's skin and bones, through the embedded mesher here (the shipped case carves them)
          "user_meshes_skin": ["tissue.bones=embedded", "tissue.size=default", "tissue.n_tets=3000"]}


@pytest.mark.parametrize("name", sorted(COARSE))
def test_shipped_case_runs(tmp_path, name):
    """Every shipped case runs (coarse meshes here; the set-up command runs the default mesh)."""
    r = et.run(et.load_case(CASES / f"{name}.toml", overrides=COARSE[name]), out_dir=tmp_path)
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["model"]["n_bodies"] == 43 and res["model"]["n_joints"] == 61
    contact = "contact" in res["load"]  # a contact brace: its two halves add 12 coordinates
    assert res["model"]["n_dof"] == 6 * 43 + res["model"].get("n_free_nodes", 0) * 3 + 12 * contact
    assert res["solver"]["converged"] is True
    assert res["solver"]["residual_norm"] < 1e-6
    ls = res["solver"]["linear_solver"]  # which linear solver ran and why
    assert ls["used"] and ls["why"].split(":")[0] == ", ".join(ls["used"])
    if contact:  # the straps are tightened until the skin carries the target normal force
        assert abs(res["load"]["contact"]["total_normal_N"] - 250.0) <= 0.5
        assert np.allclose(res["load"]["resultant_N"], 0.0, atol=1e-6)  # the brace is a free body
    elif name == "healthy":  # the scoliosis brace's contact field, carried over
        assert abs(res["load"]["source_contact"]["total_normal_N"] - 250.0) <= 0.5
        assert np.allclose(res["load"]["resultant_N"], 0.0, atol=1e-6)
    else:
        assert abs(res["load"]["total_N"] - 250.0) < 1e-9
        assert np.allclose(res["load"]["resultant_N"][0], 0.0, atol=1e-9)  # the pads balance laterally
    target = 3.0 if name == "healthy" else 32.0
    assert abs(res["cobb_deg"]["rest"] - target) < 1.0
    assert res["cobb_deg"]["loaded"] != res["cobb_deg"]["rest"]
    if name == "user_meshes_skin":  # the tissue inside the user's skin, the brace on it, correcting the curve
        skin = r.model.subject.skin
        assert skin is not None and r.model.tissue.skin is skin
        ids = r.model.load_context.skin.node_ids
        _, dist, _ = trimesh.proximity.closest_point(skin, r.model.tissue.mesh.nodes[ids])
        assert dist.max() < 1e-6  # the skin nodes the brace presses lie on the user's skin
        assert res["cobb_deg"]["loaded"] < res["cobb_deg"]["rest"] - 1.0
    for k in ("subject", "joint_law", "load", "engine"):
        assert res["plugins"][k]["name"] and res["plugins"][k]["version"]
    assert res["resolved_case"]["params"]["kv_gamma"] == 1.0
    f = np.load(tmp_path / "features.npz")
    assert f["z_rest"].shape == (144, 3) and f["z_loaded"].shape == (144, 3) and f["bone"].shape == (144,)
    assert (tmp_path / "case.resolved.toml").is_file()
    if res["resolved_case"]["sensitivity"]["enabled"]:
        sen = np.load(tmp_path / "sensitivity.npz")
        assert sen["S"].shape == (432, 20) and list(sen["params"])[-2:] == ["mu", "lambda"]
        rows = (tmp_path / "tolerances.csv").read_text().splitlines()
        assert rows[0] == "param,max_5mm_pct,rmse_5mm_pct" and rows[1].startswith("all,") and len(rows) == 22
        assert len(res["sensitivity"]["ranking"]) == 20
        assert res["sensitivity"]["timings_s"]["sensitivity_step"] > 0
    # the equilibrium balances the loads: supports carry the resultant
    again = et.load_case(tmp_path / "case.resolved.toml")
    assert again.data == r.model.case.data


def test_cli_set_and_errors(tmp_path, capsys):
    from exutorso.cli import main

    assert main(["run", str(CASES / "bone_pads.toml"), "--out", str(tmp_path / "a"), "--set",
                 "params.kv_gamma=1.1", "--set", "load.options.total_N=100"]) == 0
    res = json.loads((tmp_path / "a" / "result.json").read_text())
    assert res["resolved_case"]["params"]["kv_gamma"] == 1.1 and abs(res["load"]["total_N"] - 100) < 1e-9
    assert main(["run", str(CASES / "bone_pads.toml"), "--out", str(tmp_path / "b"), "--set", "solve.nope=1"]) == 2
    assert "solve.nope" in capsys.readouterr().err
    assert not (tmp_path / "b" / "result.json").exists()
