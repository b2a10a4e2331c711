"""What makes a ranking (exutorso.analysis.decomposition): each column of S split into the
vertebrae's translations, axial rotations and bending, and a skin field per vertebral level
with its moment about the spinal axis (and that moment removed, the resultants kept)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.analysis import decomposition as dec
from exutorso.solvers.equilibrium import feature_points

CASES = Path(__file__).resolve().parents[2] / "cases"


@pytest.fixture(scope="module")
def pads_run():
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=["tissue.n_tets=2500", "output.report=false"])
    return et.run(case)


def test_the_parts_of_each_column_add_up_to_the_column(pads_run):
    m, eq = pads_run.model, pads_run.equilibrium
    sens = et.sensitivities(m, eq)
    S = sens["S"]
    d = dec.column_parts(m, S.S, list(S.params), feature_points(m, eq.position, eq.rotation))
    assert d["rigid_fit_residual_mm"] < 1e-9  # the corners of a box move rigidly
    norms = np.linalg.norm(S.S, axis=0)
    for j, p in enumerate(S.params):
        part = d["per_parameter"][p]
        total = part["translation_mm"] ** 2 + part["axial_rotation_mm"] ** 2 + part["bending_mm"] ** 2
        assert total == pytest.approx((1e3 * norms[j]) ** 2, rel=1e-10, abs=1e-18)
        assert part["relative_weight"] == pytest.approx(norms[j] / norms.max())
    # written to result.json with the ranking it explains
    r = pads_run.summary["sensitivity"]
    assert set(r["decomposition"]["per_parameter"]) == set(r["ranking"])
    top = r["ranking"][0]
    assert r["decomposition"]["per_parameter"][top]["relative_weight"] == 1.0
    # axial rotation per bone, in degrees per 100 % change, for every vertebra and the pelvis
    assert len(r["decomposition"]["per_bone"]) == 18
    # a pure axial rotation of one box is all axial: check on a synthetic column
    lay = m.features
    z = feature_points(m, eq.position, eq.rotation)
    b = "T8"
    idx = np.flatnonzero(lay.bone_name == b)
    names, _, t = dec.spine_curve(m)
    r_b = z[idx] - z[idx].mean(axis=0)
    J = np.sum(r_b * r_b) * np.eye(3) - r_b.T @ r_b
    axis = np.linalg.eigh(J)[1]
    a = axis[:, np.argmax(np.abs(axis.T @ t[names.index(b)]))]
    col = np.zeros_like(z)
    col[idx] = np.cross(1e-3 * a, r_b)
    one = dec.column_parts(m, col.reshape(-1, 1), ["twist"], z)["per_parameter"]["twist"]
    assert one["translation_mm"] < 1e-9 and one["bending_mm"] < 1e-9 and one["axial_rotation_mm"] > 0
    assert one["axial_rotation_mm"] == pytest.approx(one["norm_mm"], rel=1e-12)


def test_field_levels_and_the_axial_moment_removed(pads_run):
    m = pads_run.model
    nf = m.loads.node_force
    lv = dec.field_levels(m, nf)
    assert [v["vertebra"] for v in lv][0] == "T1" and len(lv) == 17
    loaded = [v for v in lv if v["n_nodes"] > 0]
    assert sum(v["n_nodes"] for v in lv) == int(np.sum(np.linalg.norm(nf, axis=1) > 0))
    assert np.allclose(np.sum([v["force_N"] for v in lv], axis=0), nf.sum(axis=0), atol=1e-9)
    assert any(abs(v["axial_moment_Nm"]) > 1e-3 for v in loaded)
    nf2 = dec.without_axial_moment(m, nf)
    lv2 = dec.field_levels(m, nf2)
    for a, b in zip(lv, lv2):
        assert np.allclose(a["force_N"], b["force_N"], atol=1e-9)  # the same resultant per level
        if a["n_nodes"] >= 2:
            assert abs(b["axial_moment_Nm"]) < 1e-9  # no twist
        else:
            assert b["axial_moment_Nm"] == pytest.approx(a["axial_moment_Nm"])  # a single force keeps it
    assert pads_run.summary["load"]["levels"] == lv
