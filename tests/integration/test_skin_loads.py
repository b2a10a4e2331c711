"""Skin load scenarios: what the case asks is what is applied; transfers preserve force."""

from pathlib import Path

import numpy as np
import pytest

import exutorso as et
from exutorso.mechanics.loads import LoadContext, SkinInfo
from exutorso.geometry.mesh import skin_nodes_and_normals

CASES = Path(__file__).resolve().parents[2] / "cases"
COARSE = ["tissue.n_tets=2000", "sensitivity.enabled=false"]


@pytest.fixture(scope="module")
def scol():
    return et.build(et.load_case(CASES / "scoliosis_pads.toml", overrides=COARSE))


def _context(model, base_dir):
    ids, normals, areas = skin_nodes_and_normals(model.tissue.mesh)
    skin = SkinInfo(node_ids=ids, points=model.tissue.mesh.nodes[ids], normals=normals, areas=areas)
    return LoadContext(subject=model.subject, bone_names=model.bone_names, com=model.com, skin=skin,
                       n_nodes=len(model.tissue.mesh.nodes), base_dir=base_dir)


def _pads(loads):
    return {p["pad"]: p for p in loads.info["pads"]}


def test_three_point_brace_totals(scol):
    L = scol.loads
    pads = _pads(L)
    assert np.isclose(sum(p["force_N"] for p in pads.values()), 250.0, rtol=1e-12)
    assert abs(L.total_force()[0]) < 1e-9  # laterally balanced
    # the reported pad resultants are the applied forces
    assert np.allclose(sum(np.array(p["resultant_N"]) for p in pads.values()), L.total_force(), atol=1e-9)
    # main pad pushes from the convex (right, -X) side towards the left, counter pads the other way
    assert pads["main"]["side"] == "right" and pads["main"]["resultant_N"][0] > 0
    assert pads["upper"]["resultant_N"][0] < 0 and pads["lower"]["resultant_N"][0] < 0
    # pressure acts along the inward normal only on skin nodes
    ctx = _context(scol, CASES)
    f = L.node_force[ctx.skin.node_ids]
    loaded = np.linalg.norm(f, axis=1) > 0
    assert np.all(np.einsum("ij,ij->i", f[loaded], ctx.skin.normals[loaded]) < 0)
    interior = np.setdiff1d(np.arange(len(L.node_force)), ctx.skin.node_ids)
    assert np.all(L.node_force[interior] == 0)


def test_unbalanced_brace_keeps_the_ratio(scol):
    from exutorso_plugins.loads.skin_brace import SkinThreePointBrace

    L = SkinThreePointBrace(total_N=180.0, ratio=[2.0, 1.0, 1.0], balance="none").build(_context(scol, CASES))
    f = np.array([p["force_N"] for p in L.info["pads"]])
    assert np.allclose(f, [90.0, 45.0, 45.0])
    for p in L.info["pads"]:
        assert np.isclose(np.linalg.norm(p["resultant_N"]), p["force_N"])


def test_force_file_round_trip_preserves_force_and_moment(scol, tmp_path):
    from exutorso_plugins.loads.force_file import ForceFile

    L = scol.loads
    ids = np.flatnonzero(np.linalg.norm(L.node_force, axis=1) > 0)
    pts, frc = scol.tissue.mesh.nodes[ids], L.node_force[ids]
    np.savez(tmp_path / "f.npz", points=pts, forces=frc)
    np.savetxt(tmp_path / "f.csv", np.column_stack([pts * 1e3, frc]), delimiter=",", header="x,y,z,fx,fy,fz",
               comments="")
    ctx = _context(scol, tmp_path)
    X = scol.tissue.mesh.nodes
    o = scol.com[scol.bone_names.index("pelvis")]
    for kw in ({"path": "f.npz"}, {"path": "f.csv", "units": "mm"}):
        L2 = ForceFile(**kw).build(ctx)
        assert np.allclose(L2.node_force, L.node_force, atol=1e-9)
        assert np.allclose(L2.total_force(), L.total_force(), atol=1e-9)
        assert np.allclose(L2.total_moment(o, X), L.total_moment(o, X), atol=1e-9)
    np.savez(tmp_path / "far.npz", points=pts + [0.0, 0.0, 0.05], forces=frc)
    with pytest.raises(ValueError, match="farther than"):
        ForceFile(path="far.npz").build(ctx)
    with pytest.raises(ValueError, match="does not exist"):
        ForceFile(path="nope.npz").build(ctx)


def test_transfer_preserves_total_force(scol):
    from exutorso_plugins.loads.transfer import transfer_forces

    healthy = et.build(et.load_case(CASES / "healthy.toml", overrides=COARSE + ["load.scenario=none", "load.options={}"]))
    ids = np.flatnonzero(np.linalg.norm(scol.loads.node_force, axis=1) > 0)
    ctx = _context(healthy, CASES)
    src_skin = scol.tissue.mesh.nodes[skin_nodes_and_normals(scol.tissue.mesh)[0]]
    f = transfer_forces(scol.tissue.mesh.nodes[ids], scol.loads.node_force[ids], src_skin, scol.bone_names, scol.com,
                        ctx.skin.points, healthy.bone_names, healthy.com)
    assert np.allclose(f.sum(axis=0), scol.loads.node_force.sum(axis=0), atol=1e-9)
    # each pad lands at the same anatomical place: the loaded area's mean level and side agree
    from exutorso.geometry.skinmap import skin_coordinates

    for sub, pts, ff, ring in ((scol, scol.tissue.mesh.nodes[ids], scol.loads.node_force[ids], src_skin),
                               (healthy, ctx.skin.points, f, ctx.skin.points)):
        lv, ang = skin_coordinates(pts, sub.bone_names, sub.com, skin_points=ring)
        right = ff[:, 0] > 0  # the main pad pushes +X
        w = np.linalg.norm(ff[right], axis=1)
        sub.main_level = float(np.sum(lv[right] * w) / w.sum())
    assert abs(scol.main_level - healthy.main_level) < 0.5


def test_transfer_in_the_skin_frame(scol):
    """``directions = "skin_frame"``: a force carried to its own skin (k = 1) comes back
    unchanged; carried to the healthy skin, each force keeps its magnitude and its normal
    (pressure) and tangential parts relative to the skin it lands on, and the frames are
    orthonormal and right-handed."""
    from exutorso_plugins.loads.transfer import skin_frames, transfer_forces

    ids, normals, _ = skin_nodes_and_normals(scol.tissue.mesh)
    pts = scol.tissue.mesh.nodes[ids]
    rng = np.random.default_rng(3)
    f = rng.normal(size=(len(ids), 3))
    F = skin_frames(normals)
    assert np.allclose(np.einsum("nij,nkj->nik", F, F), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(F), 1.0) and np.allclose(F[:, 0], normals)
    same = transfer_forces(pts, f, pts, scol.bone_names, scol.com, pts, scol.bone_names, scol.com, k=1,
                           src_normals=normals, dst_normals=normals)
    assert np.allclose(same, f, atol=1e-12)

    healthy = et.build(et.load_case(CASES / "healthy.toml", overrides=COARSE + ["load.scenario=none", "load.options={}"]))
    ctx = _context(healthy, CASES)
    load = np.flatnonzero(np.linalg.norm(scol.loads.node_force[ids], axis=1) > 0)
    fs = scol.loads.node_force[ids][load]
    one = transfer_forces(pts[load], fs, pts, scol.bone_names, scol.com, ctx.skin.points, healthy.bone_names,
                          healthy.com, k=1, src_normals=normals[load], dst_normals=ctx.skin.normals)
    hit = np.linalg.norm(one, axis=1) > 0
    for i in range(0, len(load), max(1, len(load) // 8)):  # one force at a time, split over k = 4 nodes
        part = transfer_forces(pts[load[i:i + 1]], fs[i:i + 1], pts, scol.bone_names, scol.com, ctx.skin.points,
                               healthy.bone_names, healthy.com, k=4, src_normals=normals[load[i:i + 1]],
                               dst_normals=ctx.skin.normals)
        assert np.isclose(np.linalg.norm(part, axis=1).sum(), np.linalg.norm(fs[i]), rtol=1e-12)
    pn_src = np.einsum("ij,ij->i", fs, normals[load]).sum()
    pn_dst = np.einsum("ij,ij->i", one[hit], ctx.skin.normals[hit]).sum()
    assert np.isclose(pn_src, pn_dst, rtol=1e-12)  # the pads push into the skin by the same total
    glob = transfer_forces(pts[load], fs, pts, scol.bone_names, scol.com, ctx.skin.points, healthy.bone_names,
                           healthy.com, k=1)
    assert not np.allclose(glob, one)  # the two readings differ on another skin
    with pytest.raises(ValueError, match="directions"):
        from exutorso_plugins.loads.transfer import TransferredField

        TransferredField(source_case="scoliosis.toml", directions="local")


def test_skin_scenarios_need_tissue():
    with pytest.raises(et.CaseError, match="tissue"):
        et.build(et.load_case(CASES / "scoliosis_pads.toml", overrides=["tissue.enabled=false"]))


def test_user_skin_mesh(tmp_path):
    """A skin given as a mesh file (here the synthetic skin exported to PLY in mm) is meshed the same way."""
    from exutorso.geometry import anatomy
    from exutorso.geometry.mesh import synthetic_skin

    skin = synthetic_skin(anatomy.generate("scoliosis"))
    skin.apply_scale(1e3).export(tmp_path / "skin.ply")
    case = et.load_case(CASES / "scoliosis_pads.toml", overrides=COARSE + [f"tissue.skin={tmp_path / 'skin.ply'}",
                                                                      "tissue.skin_units=mm"])
    m = et.build(case)
    q = m.tissue.mesh.quality
    assert q["n_inverted"] == 0 and q["n_degenerate"] == 0 and q["min_radius_ratio"] >= 0.1
    assert abs(q["skin_volume"] - skin.volume * 1e-9) < 1e-9
    bad = et.load_case(CASES / "scoliosis_pads.toml", overrides=COARSE + [f"tissue.skin={tmp_path / 'skin.ply'}"])
    with pytest.raises(et.CaseError, match="skin_units"):
        et.build(bad)  # read as metres, the skin is 1000 times too large


def test_pads_follow_the_main_curve_for_a_thoracic_and_a_lumbar_curve(scol):
    """The default pads (counter levels 0) follow the main curve: for Lenke 1 they are the
    fixed levels of version 0.1 (3 and 15) and the same forces; for Lenke 5 the main pad goes
    to the thoracolumbar apex on the convex (left) side, the counter pads to the right."""
    from exutorso_plugins.loads.skin_brace import SkinThreePointBrace

    kw = dict(main_size_m=[0.14, 0.16], upper_size_m=[0.12, 0.14], lower_size_m=[0.12, 0.16])
    auto = SkinThreePointBrace(**kw).build(_context(scol, CASES))
    fixed = SkinThreePointBrace(upper_level=3.0, lower_level=15.0, **kw).build(_context(scol, CASES))
    assert auto.info["curve"]["type"] == "thoracic" and auto.info["apex"] == "T8"
    assert [p["level"] for p in auto.info["pads"]] == [8.0, 3.0, 15.0]
    assert np.array_equal(auto.node_force, fixed.node_force)

    l5 = et.build(et.load_case(CASES / "lenke5_pads.toml", overrides=COARSE))
    info = l5.loads.info
    assert info["curve"]["type"] == "thoracolumbar/lumbar"
    assert (info["curve"]["upper_end"], info["curve"]["lower_end"]) == ("T10", "L3")
    assert info["convex_side"] == "left" and info["apex"] == info["curve"]["apex"]
    pads = _pads(l5.loads)
    apex_level = 1.0 + ["T1", "T2", "T3", "T4", "T5", "T6", "T7", "T8", "T9", "T10", "T11", "T12",
                        "L1", "L2", "L3", "L4", "L5"].index(info["apex"])
    assert apex_level >= 12.0  # thoracolumbar, not the compensating thoracic curve
    assert pads["main"]["level"] == apex_level and pads["main"]["side"] == "left"
    assert (pads["upper"]["level"], pads["lower"]["level"]) == (8.0, 18.0)  # T10 - 2, L3 + 3
    assert pads["upper"]["side"] == pads["lower"]["side"] == "right"
    # left convex: the main pad pushes towards -X, the counter pads towards +X, balanced
    assert pads["main"]["resultant_N"][0] < 0 < pads["lower"]["resultant_N"][0]
    assert abs(l5.loads.total_force()[0]) < 1e-9
    # a lumbar apex given by name, with its counter pads from the curve
    ctx = _context(l5, CASES)
    L3 = SkinThreePointBrace(apex="L3", **kw).build(ctx)
    assert _pads(L3)["main"]["level"] == 15.0 and L3.info["apex"] == "L3"
    assert np.isclose(sum(p["force_N"] for p in L3.info["pads"]), 250.0, rtol=1e-12)


@pytest.mark.parametrize("opts, words", [
    ({"apex": "L7"}, ["apex = 'L7'", "'T1'", "'L5'", "''"]),
    ({"apex": "t8"}, ["apex = 't8'", "'T12', 'L1'"]),
    ({"lower_level": 21.0}, ["lower_level = 21.0", "[0.5, 20]", "0 to place it"]),
    ({"upper_level": 0.2}, ["upper_level = 0.2", "[0.5, 20]"]),
    ({"upper_offset": 12.0}, ["upper_offset = 12.0", "[-8, 8]"]),
])
def test_bad_pad_placement_is_refused_with_the_key(opts, words):
    from exutorso_plugins.loads.skin_brace import SkinThreePointBrace

    with pytest.raises(ValueError) as err:
        SkinThreePointBrace(**opts)
    for w in words:
        assert w in str(err.value)


def test_bad_apex_in_a_case_names_the_file():
    from exutorso.registry import PluginOptionError

    with pytest.raises(PluginOptionError) as err:
        et.build(et.load_case(CASES / "lenke5_pads.toml", overrides=COARSE + ["load.options.apex=L7"]))
    msg = str(err.value)
    assert "lenke5_pads.toml" in msg and "load.options.apex = 'L7'" in msg and "'L5'" in msg
