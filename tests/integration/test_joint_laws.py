"""Joint laws beyond the linear one: the exponential law, the laws' own sensitivity
parameters (law.<name>) against finite differences of the full solve in both engines,
and per-level and per-region stiffness keys."""

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.case import CaseError
from exutorso.mechanics.params import joint_ratio_matrix, parameterisation, select

CASES = Path(__file__).resolve().parents[2] / "cases"
SMALL = ["sensitivity.enabled=false", "load.options.total_N=100.0", "solve.load_steps=3"]


def test_exponential_law_stiffens_and_reduces_to_linear():
    from exutorso_plugins.joints.exponential import ExponentialStiffening
    from exutorso_plugins.joints.linear import LinearAxisAngle

    law, lin = ExponentialStiffening(), LinearAxisAngle()
    k = np.array([[2e5, 1e6, 2e5, 150.0, 140.0, 150.0]])
    u2 = np.array([[2e-3, 2e-3, 2e-3, 0.05, 0.05, 0.05]])
    np.testing.assert_allclose(np.diagonal(law.tangent(u2, k), axis1=1, axis2=2), 2 * k, rtol=1e-12)
    np.testing.assert_allclose(law.tangent(0 * u2, k), lin.tangent(0 * u2, k), rtol=1e-14)
    small = 1e-4 * u2
    np.testing.assert_allclose(law.wrench(small, k), lin.wrench(small, k), rtol=1e-8)
    off = ExponentialStiffening(doubling=[0.0] * 6)  # 0 on every axis: the linear law
    np.testing.assert_allclose(off.energy(u2, k), lin.energy(u2, k), rtol=1e-14)
    with pytest.raises(ValueError, match="doubling"):
        ExponentialStiffening(doubling=[1.0] * 5)


@pytest.mark.parametrize("backend", ["exudyn", "reference"])
@pytest.mark.parametrize("law, param", [("bilinear_asymmetric", "law.asymmetry_alpha"),
                                        ("exponential_stiffening", "law.doubling_gamma")])
def test_law_parameter_sensitivity_is_fd_of_the_full_solve(law, param, backend):
    case = et.load_case(CASES / "bone_pads.toml", overrides=SMALL + [f"joints.law={law}", f"solve.backend={backend}"])
    model = et.build(case)
    eq = et.solve(model)
    assert eq.converged
    sens = et.sensitivities(model, eq, params=[param], check_fd=True)
    assert sens["S"].params == [param]
    fd = sens["fd_check"]
    assert fd["passed"], fd
    col = sens["S"].S[:, 0]
    assert np.abs(col).max() > 1e-6  # a real, non-zero sensitivity (m per unit ratio)


def test_law_parameters_in_a_case():
    base = et.load_case(CASES / "bone_pads.toml", overrides=["joints.law=bilinear_asymmetric"])
    m = et.build(base.with_overrides(["params.law.asymmetry_alpha=2.0"]))
    assert m.joint_law.param_values()["asymmetry_alpha"] == pytest.approx(0.34)
    m2 = m.with_params({"law.asymmetry_alpha": 0.5})  # ratios apply to the case's options
    assert m2.joint_law.param_values()["asymmetry_alpha"] == pytest.approx(0.085)

    def build(case):
        return et.pipeline.build_model(case, subject=m.subject)

    with pytest.raises(CaseError, match="outside the valid range"):
        build(base.with_overrides(["params.law.asymmetry_alpha=10.0"]))
    with pytest.raises(CaseError, match="declares"):
        build(base.with_overrides(["params.law.stiffness=1.1"]))
    lin = et.load_case(CASES / "bone_pads.toml")
    with pytest.raises(CaseError, match="no parameters"):
        build(lin.with_overrides(["params.law.asymmetry_alpha=1.1"]))


def test_level_and_region_keys():
    names = ["T5-T6", "T6-T7", "T7-T8", "T8-T9", "L5-pelvis", "T6-rib_L6", "rib_L6-sternum"]
    types = ["thoracic"] * 4 + ["lumbar", "rib_vertebra", "rib_sternum"]
    assert select("k.T6..T8.beta", names, types) == [(1, 4), (2, 4)]
    assert select("k.L5..pelvis.rotation", names, types) == [(4, 3), (4, 4), (4, 5)]
    assert [j for j, _ in select("k.rib.x", names, types)] == [5, 6]
    assert len(select("k.intervertebral.all", names, types)) == 5 * 6
    m = joint_ratio_matrix({"kv_beta": 2.0, "k.T6..T8.all": 1.5, "k.T7-T8.beta": 3.0}, names, types)
    assert m[2, 4] == pytest.approx(2.0 * 1.5 * 3.0) and m[0, 4] == 2.0 and m[1, 0] == 1.5 and m[4, 0] == 1.0
    for bad, match in [("k.T8..T6.all", "spinal range"), ("k.T6..T8.twist", "axis"), ("k.neck.x", "selects no")]:
        with pytest.raises(KeyError, match=match):
            select(bad, names, types)
    par = parameterisation(names, types, "grouped", ["kv_beta", "k.T6..T8.beta"])
    assert par.names == ["kv_beta", "k.T6..T8.beta"] and par.B[:, 1].nnz == 2


def test_region_key_from_the_command_line(tmp_path):
    case = et.load_case(CASES / "bone_pads.toml", overrides=["params.k.T6..T10.all=2.0"])
    assert case.data["params"]["k.T6..T10.all"] == 2.0
    m = et.build(case)
    i = m.joints.names.index("T7-T8")
    assert np.allclose(m.k[i], 2.0 * m.joints.kbar[i])
    j = m.joints.names.index("T2-T3")
    assert np.allclose(m.k[j], m.joints.kbar[j])
