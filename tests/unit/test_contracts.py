"""The contract suites of exutorso.testing, run over every registered plugin, and checks
that the suites catch broken plugins."""

import numpy as np
import pytest

import exutorso as et
from exutorso import registry, testing


@testing.parametrize("joint_law")
def test_joint_law_contract(name):
    testing.check_plugin("joint_law", name)


@testing.parametrize("material")
def test_material_contract(name):
    testing.check_plugin("material", name)


@testing.parametrize("support")
def test_support_contract(name):
    testing.check_plugin("support", name)


ALL_PLUGINS = [(kind, name) for kind in registry.contracts.KINDS for name in registry.available(kind)]


@pytest.mark.parametrize("kind, name", ALL_PLUGINS, ids=[f"{k}-{n}" for k, n in ALL_PLUGINS])
def test_option_schema(kind, name):
    """Every plugin of every kind: its options are a valid, described schema, and values outside
    it are refused with the key, the value, the plugin and what is valid."""
    testing.check_options(kind, name)


@pytest.fixture(scope="module")
def coarse():
    """A coarse scoliosis model (2000 tets) to build loads on: its case and subject."""
    case = et.case_from_dict({"subject": {"options": {"preset": "scoliosis"}},
                              "tissue": {"enabled": True, "n_tets": 2000}, "load": {"scenario": "none"}})
    return case, et.build(case)


def _load_options(name, model, tmp_path):
    if name == "force_file":  # a few pushes on skin nodes, read back from a file
        from exutorso.geometry.mesh import skin_nodes_and_normals

        ids, normals, _ = skin_nodes_and_normals(model.tissue.mesh)
        pick = ids[:: max(1, len(ids) // 5)][:5]
        pts = model.tissue.mesh.nodes[pick]
        f = -10.0 * normals[:: max(1, len(ids) // 5)][:5]
        rows = ["x,y,z,fx,fy,fz"] + [",".join(f"{v:.17g}" for v in (*p, *g)) for p, g in zip(pts, f)]
        (tmp_path / "f.csv").write_text("\n".join(rows) + "\n")
        return {"path": str(tmp_path / "f.csv")}
    if name == "transfer":
        return {"source_case": str(et.case.Path(__file__).parents[2] / "cases" / "scoliosis_pads.toml"),
                "source_overrides": ["tissue.n_tets=2000", "sensitivity.enabled=false"]}
    return None


@testing.parametrize("load")
def test_load_contract_and_balance(name, coarse, tmp_path):
    case, base = coarse
    opts = _load_options(name, base, tmp_path)
    if opts is None:
        opts = dict(getattr(registry.get("load", name), "contract_options", {}))
    c = case.with_overrides({"load.scenario": name, "load.options": opts})
    model = et.pipeline.build_model(c, subject=base.subject)
    from exutorso.mechanics.loads import LoadContext, SkinInfo
    from exutorso.geometry.mesh import skin_nodes_and_normals

    ids, normals, areas = skin_nodes_and_normals(model.tissue.mesh)
    ctx = LoadContext(subject=model.subject, bone_names=model.bone_names, com=model.com,
                      skin=SkinInfo(ids, model.tissue.mesh.nodes[ids], normals, areas),
                      n_nodes=len(model.tissue.mesh.nodes), base_dir=c.base_dir, skin_surface=model.tissue.skin)
    scen = testing.instance("load", name, c.data["load"]["options"])
    testing.check_load(scen, ctx)
    testing.check_load_parameters(scen, ctx)  # df/dxi of the declared parameters against central differences
    testing.check_load_balance(model, et.solve(model))


# ---------------------------------------------------------------- the suites catch errors
class _WrongTangent:
    kind, name, version, options = "joint_law", "wrong_tangent", "0", {}

    def energy(self, u, k):
        return 0.5 * np.sum(k * u**2, axis=-1) + 0.1 * np.sum(k * u**4, axis=-1)

    def wrench(self, u, k):
        return k * u + 0.4 * k * u**3

    def tangent(self, u, k):  # forgets the cubic term's derivative
        H = np.zeros(u.shape + (6,))
        H[:, range(6), range(6)] = k
        return H

    def wrench_dk(self, u, k):
        D = np.zeros(u.shape + (6,))
        D[:, range(6), range(6)] = u + 0.4 * u**3
        return D


def test_joint_suite_catches_a_wrong_tangent():
    with pytest.raises(AssertionError, match="tangent"):
        testing.check_joint_law(_WrongTangent())


class _ShiftedWrench(_WrongTangent):
    name = "shifted"

    def energy(self, u, k):
        return 0.5 * np.sum(k * (u + 1e-3) ** 2, axis=-1) - 0.5 * np.sum(k * 1e-6, axis=-1)

    def wrench(self, u, k):
        return k * (u + 1e-3)


def test_joint_suite_catches_a_wrench_at_rest():
    with pytest.raises(AssertionError, match="zero displacement"):
        testing.check_joint_law(_ShiftedWrench())


class _NotObjective:
    kind, name, version, options = "material", "not_objective", "0", {}

    def energy_density(self, F, mu, lam):  # small-strain energy of the displacement gradient
        H = F - np.eye(3)
        eps = 0.5 * (H + np.swapaxes(H, -1, -2))
        return mu * np.einsum("...ij,...ij->...", eps, eps) + 0.5 * lam * np.trace(eps, axis1=-2, axis2=-1) ** 2

    def stress(self, F, mu, lam):
        H = F - np.eye(3)
        eps = 0.5 * (H + np.swapaxes(H, -1, -2))
        return 2 * mu * eps + lam * np.trace(eps, axis1=-2, axis2=-1)[..., None, None] * np.eye(3)

    def tangent(self, F, mu, lam):
        I = np.eye(3)
        C = mu * (np.einsum("ik,jl->ijkl", I, I) + np.einsum("il,jk->ijkl", I, I)) + lam * np.einsum("ij,kl->ijkl", I, I)
        return np.broadcast_to(C, F.shape[:-2] + (3, 3, 3, 3)).copy()

    def stress_dparams(self, F, mu, lam):
        return self.stress(F, 1.0, 0.0), self.stress(F, 0.0, 1.0)


def test_material_suite_catches_a_non_objective_law():
    with pytest.raises(AssertionError, match="objective"):
        testing.check_material(_NotObjective())


class _Floating:
    kind, name, version, options = "support", "floating", "0", {}

    def fixed(self, bone_names):  # the pelvis may still turn about the vertical through T1
        return {"T1": {"translation": ["x", "y", "z"], "rotation": []},
                "pelvis": {"translation": ["x", "z"], "rotation": []}}


def test_support_suite_catches_a_free_rigid_motion():
    with pytest.raises(AssertionError, match="rigid motion"):
        testing.check_support(_Floating())


def test_rigid_motion_rank_of_the_paper_set():
    names, com = testing.skeleton_layout()
    paper = testing.instance("support", "paper").fixed(names)
    assert testing.rigid_motion_rank(paper, names, com) == 6
    # with no rotation fixed, the two fixed points leave the turn about the line through them free
    loose = {**paper, "pelvis": {"translation": ["x", "y", "z"], "rotation": []}}
    assert testing.rigid_motion_rank(loose, names, com) < 6


def test_taylor_check_slopes():
    rng = np.random.default_rng(1)
    x, dx = rng.normal(size=3), rng.normal(size=3)
    slopes = testing.taylor_check(np.sin, lambda y: np.cos(y) * dx, x, dx, "sin")
    assert min(slopes) > 1.8
    with pytest.raises(AssertionError, match="h\\^2"):
        testing.taylor_check(np.sin, lambda y: 1.01 * np.cos(y) * dx, x, dx, "sin, wrong")
