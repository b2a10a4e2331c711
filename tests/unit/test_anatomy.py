"""Synthetic anatomy generator, the synthetic and meshes subject plugins."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from exutorso.geometry import anatomy
from exutorso.geometry.features import axial_rotation, cobb_angle, frontal_tilt, sagittal_angle
from exutorso.geometry.subject import RIBS, VERTEBRAE
from exutorso_plugins.subjects.meshes import MeshSubject, load_landmarks, write_example
from exutorso_plugins.subjects.synthetic import SyntheticSubject

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "cases" / "user_meshes_example"
NAMES = list(VERTEBRAE) + ["pelvis", "sternum"] + list(RIBS)


@pytest.fixture(scope="module")
def scol():
    t0 = time.perf_counter()
    s = anatomy.generate("scoliosis")
    s.meta["_time"] = time.perf_counter() - t0
    return s


@pytest.fixture(scope="module")
def healthy():
    return anatomy.generate("healthy")


def _normals(s):
    sup = np.array([s.endplates[v][0] for v in VERTEBRAE])
    inf = np.array([s.endplates[v][1] for v in VERTEBRAE])
    return sup, inf


def test_bones_names_and_kinds(scol):
    assert scol.names == NAMES and len(NAMES) == 17 + 2 + 24
    kinds = {b.name: b.kind for b in scol.bones}
    assert all(kinds[v] == "vertebra" for v in VERTEBRAE)
    assert kinds["pelvis"] == "pelvis" and kinds["sternum"] == "sternum"
    assert all(kinds[r] == "rib" for r in RIBS)
    assert scol.skin is None
    assert scol.rib_heads == {r: f"T{int(r[5:])}" for r in RIBS}


@pytest.mark.parametrize("fixture", ["scol", "healthy"])
def test_meshes_closed_and_com(fixture, request):
    s = request.getfixturevalue(fixture)
    for b in s.bones:
        assert b.mesh.is_watertight, b.name
        assert b.mesh.volume > 0, b.name
        assert b.com.shape == (3,) and b.com.dtype == np.float64
        np.testing.assert_allclose(b.com, b.mesh.center_mass, atol=1e-12)
        lo, hi = b.mesh.bounds
        assert np.all(b.com > lo) and np.all(b.com < hi), b.name
    # volume = sum of shell volumes: shells are disjoint and outward
    for name in ("T8", "pelvis", "sternum", "rib_L6"):
        m = s.bone(name).mesh
        shells = m.split(only_watertight=False)
        assert all(sh.volume > 0 for sh in shells)
        assert sum(sh.volume for sh in shells) == pytest.approx(m.volume, rel=1e-9)
    # plausible volumes [m^3]: vertebra bodies of a teenager are a few cm^3
    assert 3e-6 < s.bone("T6").mesh.volume < 3e-5
    assert 1e-5 < s.bone("L3").mesh.volume < 6e-5


def test_spine_layout(scol, healthy):
    for s in (scol, healthy):
        y = np.array([s.bone(v).com[1] for v in VERTEBRAE])
        assert np.all(np.diff(y) < 0), "vertebrae must be ordered cranio-caudally"
        assert s.bone("pelvis").com[1] < s.bone("L5").com[1]
        # T1-S1 length 40-45 cm (docs/anatomy.md, "Trunk dimensions and skin profiles");
        # straight distance somewhat shorter
        assert 0.40 <= s.meta["t1_s1_arc_length"] <= 0.45
        assert 0.36 <= s.meta["t1_s1_distance"] <= 0.45
        # body sizes scaled from the table (age_scale 0.9)
        assert s.meta["body_width"]["L5"] == pytest.approx(0.9 * 47.3e-3)
        assert s.meta["disc_height_below"]["L4"] == pytest.approx(0.9 * 12.7e-3)
    # L5 sits on the L5-S1 disc (8.8 mm x 0.9, Busscher) above the S1 endplate (origin);
    # the disc is lordotic, so its posterior part is thinner
    disc = scol.meta["disc_height_below"]["L5"]
    assert np.linalg.norm(scol.meta["disc_centres"]["L5-S1"]) == pytest.approx(disc / 2, rel=1e-9)
    pel = scol.bone("pelvis").mesh
    _, d, _ = trimesh.proximity.closest_point(pel, scol.bone("L5").mesh.vertices)
    assert 0.002 < d.min() < disc
    assert not pel.contains(scol.bone("L5").mesh.vertices).any()
    # hip (crest) breadth from hip_breadth - 2 hip_tissue
    ext = pel.bounds[1, 0] - pel.bounds[0, 0]
    assert ext == pytest.approx(0.30 - 0.06, rel=0.05)


def test_scoliosis_cobb_and_ends(scol):
    sup, inf = _normals(scol)
    cobb, up, lo = cobb_angle(sup, inf, VERTEBRAE)
    assert abs(cobb - 32.0) < 0.1
    assert up in ("T4", "T5", "T6", "T7") and lo in ("T11", "T12", "L1")
    assert scol.meta["cobb_deg"] == pytest.approx(cobb)
    # convex right: apex displaced to -X relative to the end vertebrae
    c = {v: scol.bone(v).com for v in VERTEBRAE}
    mid = 0.5 * (c[up][0] + c[lo][0])
    assert c["T8"][0] - mid < -0.01 and c["T9"][0] - mid < -0.01
    # compensating lumbar curve: smaller, other direction of tilt change
    lum = list(range(VERTEBRAE.index(lo), 17))
    lc = cobb_angle(sup[lum], inf[lum], [VERTEBRAE[i] for i in lum])
    assert 15.0 < lc[0] < cobb
    t = np.degrees(frontal_tilt(sup))
    assert t[VERTEBRAE.index(up)] > 0 > t[VERTEBRAE.index(lo)]


def test_axial_rotation(scol, healthy):
    rots = {v: axial_rotation(scol.frames[v]) for v in VERTEBRAE}
    apical = max(rots, key=lambda v: abs(rots[v]))
    assert apical in ("T8", "T9")
    assert 10.0 <= abs(rots[apical]) <= 15.0
    assert rots[apical] == pytest.approx(-12.0, abs=0.01)  # convex right: body turns to -X
    # no vertebral rotation is applied at T1 and L5; the projected (Stokes) angle of a tilted
    # frame is still a few degrees
    assert abs(rots["T1"]) < 5.0 and abs(rots["L5"]) < 2.0
    hr = max(abs(axial_rotation(healthy.frames[v])) for v in VERTEBRAE)
    assert 0.5 < hr < 1.5
    # the rib hump: on the convex (right, -X) side the rib angles lie more posterior
    zr = scol.bone("rib_R8").mesh.vertices[:, 2].min()
    zl = scol.bone("rib_L8").mesh.vertices[:, 2].min()
    assert zr < zl - 0.003
    hz = healthy.bone("rib_R8").mesh.vertices[:, 2].min() - healthy.bone("rib_L8").mesh.vertices[:, 2].min()
    assert abs(hz) < abs(zr - zl) / 3


def test_healthy_cobb_and_sagittal(healthy, scol):
    sup, inf = _normals(healthy)
    cobb, _, _ = cobb_angle(sup, inf, VERTEBRAE)
    assert abs(cobb - 3.0) < 0.1
    i = {v: VERTEBRAE.index(v) for v in ("T4", "T12", "L1")}
    for s in (healthy, scol):
        sup, inf = _normals(s)
        tk = sagittal_angle(sup[i["T4"]], inf[i["T12"]])
        ll = sagittal_angle(sup[i["L1"]], np.array(s.meta["s1_normal"]))
        assert tk == pytest.approx(40.0, abs=0.5) and ll == pytest.approx(48.0, abs=0.5)
        assert 20.0 < s.meta["sacral_slope_deg"] < 45.0
        # kyphosis: mid-thoracic bodies posterior of T1 and T12; lordosis: L3 anterior
        z = {v: s.bone(v).com[2] for v in ("T1", "T8", "T12", "L3", "L5")}
        assert z["T8"] < z["T1"] and z["T8"] < z["T12"] and z["L3"] > z["T12"]


@pytest.mark.parametrize("target", [20.0, 45.0])
def test_cobb_override(target):
    s = anatomy.generate("scoliosis", cobb_deg=target)
    sup, inf = _normals(s)
    assert abs(cobb_angle(sup, inf, VERTEBRAE)[0] - target) < 0.1
    assert all(b.mesh.is_watertight for b in s.bones)


def test_wedge_and_other_overrides():
    s = anatomy.generate("scoliosis", wedge_fraction=0.4, convex_side="left", apex="T9", axial_rotation_deg=15.0)
    sup, inf = _normals(s)
    cobb, up, lo = cobb_angle(sup, inf, VERTEBRAE)
    assert abs(cobb - 32.0) < 0.1
    assert np.abs(np.degrees(frontal_tilt(sup) - frontal_tilt(inf))).max() > 0.5  # wedged bodies
    rots = [axial_rotation(s.frames[v]) for v in VERTEBRAE]
    assert max(rots) == pytest.approx(15.0, abs=0.01)  # convex left: turns to +X
    assert s.meta["apical_vertebra"] == "T9"


def test_frames_orthonormal_right_handed(scol):
    for v in VERTEBRAE:
        f = scol.frames[v]
        np.testing.assert_allclose(f.T @ f, np.eye(3), atol=1e-12)
        assert np.linalg.det(f) == pytest.approx(1.0)
        np.testing.assert_allclose(np.cross(f[:, 0], f[:, 1]), f[:, 2], atol=1e-12)
        sup, inf = scol.endplates[v]
        assert np.linalg.norm(sup) == pytest.approx(1.0) and sup[1] > 0
        np.testing.assert_allclose(sup, f[:, 1], atol=1e-12)  # no wedge by default


def test_cobb_function_on_analytic_curve():
    # tilt psi(i) = A cos(pi i / (n-1)) over 9 vertebrae: max difference between the ends = 2A
    n, A = 9, math.radians(14.0)
    i = np.arange(n)
    psi = A * np.cos(np.pi * i / (n - 1))
    theta = np.radians(np.linspace(20, -10, n))  # sagittal tilt must not matter
    nrm = np.stack([np.tan(psi), np.ones(n), np.tan(theta)], 1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    names = [f"V{k}" for k in range(n)]
    cobb, up, lo = cobb_angle(nrm, nrm, names)
    assert cobb == pytest.approx(28.0, abs=1e-9)
    assert (up, lo) == ("V0", "V8")
    # two curves: the larger one is reported
    psi2 = np.radians([0, 10, 0, -10, 0, 6, 0])
    n2 = np.stack([np.sin(psi2), np.cos(psi2), np.zeros(7)], 1)
    assert cobb_angle(n2, n2, [f"W{k}" for k in range(7)]) == (pytest.approx(20.0), "W1", "W3")


def _surface_gap(a: trimesh.Trimesh, b: trimesh.Trimesh, near: np.ndarray, radius: float) -> float:
    """Smallest vertex-to-surface distance between a and b, over vertices within radius of near."""
    va = a.vertices[np.linalg.norm(a.vertices - near, axis=1) < radius]
    vb = b.vertices[np.linalg.norm(b.vertices - near, axis=1) < radius]
    d1 = trimesh.proximity.closest_point(b, va)[1].min()
    d2 = trimesh.proximity.closest_point(a, vb)[1].min() if len(vb) else np.inf
    assert not b.contains(va).any() and (len(vb) == 0 or not a.contains(vb).any())
    return float(min(d1, d2))


def test_rib_heads_near_their_vertebra(scol):
    for r in RIBS:
        rib = scol.bone(r).mesh
        v = scol.bone(scol.rib_heads[r]).mesh
        gap = _surface_gap(rib, v, scol.bone(scol.rib_heads[r]).com, 0.06)
        assert 0.001 < gap < 0.006, (r, gap)
        # the head end of the rib is the part nearest the vertebra (within ~2 cm of its body)
        head = rib.vertices[:12].mean(axis=0)
        assert np.linalg.norm(head - np.array(scol.meta["body_centres"][scol.rib_heads[r]])) < 0.03


def test_ribs_do_not_intersect_each_other(scol):
    for side in "LR":
        for i in range(1, 12):
            a, b = scol.bone(f"rib_{side}{i}").mesh, scol.bone(f"rib_{side}{i + 1}").mesh
            assert not b.contains(a.vertices).any() and not a.contains(b.vertices).any(), (side, i)


def test_rib_anterior_ends_and_sternum(scol):
    st = scol.bone("sternum").mesh
    for r in RIBS:
        k = int(r[5:])
        end = scol.bone(r).mesh.vertices[-1]  # centre of the anterior end cap
        d = trimesh.proximity.closest_point(st, end[None])[1][0]
        if k <= 10:
            assert d < 0.008, (r, d)  # cartilage starts cartilage_gap (4 mm) beyond the rib end
        else:
            assert d > 0.015, (r, d)  # floating ribs
    # rib geometry: anterior end of rib i lies several cm below its head (ribs 2-10)
    for k in range(2, 11):
        v = scol.bone(f"rib_L{k}").mesh.vertices
        assert v[-1, 1] < v[0, 1] - 0.02
    lengths = [scol.meta["ribs"]["length"][f"rib_L{k}"] for k in range(1, 13)]
    # table order (longest rib 6; at 14 years rib 5-7 after the EOS growth rates)
    assert int(np.argmax(lengths)) + 1 in (5, 6, 7)
    assert np.all(np.diff(lengths[:5]) > 0) and np.all(np.diff(lengths[7:]) < 0)
    # sternum: midline, anterior, at the height of ribs 1-7
    sb = st.split(only_watertight=False)
    plates = [m for m in sb if m.extents[0] > 0.01 and abs(m.center_mass[0]) < 1e-9]
    assert len(plates) == 3
    top = max(m.bounds[1, 1] for m in plates)
    bottom = min(m.bounds[0, 1] for m in plates)
    assert 0.12 < top - bottom < 0.16
    assert scol.bone("T2").com[1] > top > scol.bone("T4").com[1]
    # cage breadth inside the 26 cm chest breadth
    assert 0.20 < scol.meta["ribcage_breadth"] < 0.26


def test_bad_overrides():
    with pytest.raises(ValueError, match="cobb_degs.*valid parameters"):
        anatomy.generate("scoliosis", cobb_degs=30)
    with pytest.raises(ValueError, match="preset"):
        anatomy.generate("kyphosis")
    with pytest.raises(ValueError, match="cobb_deg"):
        anatomy.generate("scoliosis", cobb_deg=-3)
    with pytest.raises(ValueError, match="apex"):
        anatomy.generate("scoliosis", apex="X9")
    with pytest.raises(ValueError, match="upper_end < apex"):
        anatomy.generate("scoliosis", apex="T4")


def test_synthetic_plugin():
    p = SyntheticSubject(preset="healthy", cobb_deg=5.0)
    s = p.build(Path("."))
    sup, inf = _normals(s)
    assert abs(cobb_angle(sup, inf, VERTEBRAE)[0] - 5.0) < 0.1
    assert set(anatomy.DEFAULTS["scoliosis"]) <= set(SyntheticSubject.options)
    with pytest.raises(ValueError, match="convex_side"):
        SyntheticSubject(convex_side="up")
    with pytest.raises(ValueError, match="preset"):
        SyntheticSubject(preset="nope")
    with pytest.raises(ValueError, match="unknown option"):
        SyntheticSubject(bogus=1)


def test_meshes_roundtrip_exact(scol, tmp_path):
    path = write_example(scol, tmp_path / "ex", units="mm", binary=False)
    s = MeshSubject(landmarks="ex/landmarks.toml").build(tmp_path)
    assert s.names == scol.names
    for a, b in zip(s.bones, scol.bones):
        assert a.kind == b.kind
        np.testing.assert_allclose(a.com, b.com, rtol=0, atol=1e-9)
    for v in VERTEBRAE:
        np.testing.assert_allclose(s.frames[v], scol.frames[v], atol=1e-12)
        np.testing.assert_allclose(s.endplates[v][0], scol.endplates[v][0], atol=1e-12)
    assert s.rib_heads == scol.rib_heads
    assert path.name == "landmarks.toml"


def test_shipped_example(scol):
    s = load_landmarks(EXAMPLE / "landmarks.toml")
    for a, b in zip(s.bones, scol.bones):
        np.testing.assert_allclose(a.com, b.com, rtol=0, atol=1e-6)  # float32 STL


def test_meshes_estimates_frames_without_landmarks(tmp_path, scol):
    write_example(scol, tmp_path, units="m", binary=True)
    text = (tmp_path / "landmarks.toml").read_text().splitlines()
    text = [ln for ln in text if not ln.startswith(("superior_normal", "inferior_normal", "anterior", "[ribs]", "rib_"))]
    (tmp_path / "landmarks.toml").write_text("\n".join(text) + "\n")
    s = load_landmarks(tmp_path / "landmarks.toml")
    for v in ("T8", "L3"):
        f = s.frames[v]
        np.testing.assert_allclose(f.T @ f, np.eye(3), atol=1e-9)
        # OBB estimate: axial within ~25 deg of the true axial direction
        assert f[:, 1] @ scol.frames[v][:, 1] > math.cos(math.radians(25))
        # the OBB axis closest to +Z is only a rough anterior estimate (documented)
        assert f[2, 2] > 0.5
    assert s.rib_heads["rib_R7"] == "T7"


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "landmarks.toml"
    p.write_text(body)
    return p


def test_meshes_bad_files(tmp_path, scol):
    lm = write_example(scol, tmp_path, units="mm", binary=True)
    good = lm.read_text()
    with pytest.raises(ValueError, match="unknown key.*colour"):
        load_landmarks(_write(tmp_path, 'colour = "red"\n' + good))
    with pytest.raises(ValueError, match=r"landmarks.toml.*units"):
        load_landmarks(_write(tmp_path, good.replace('units = "mm"', 'units = "inch"')))
    with pytest.raises(ValueError, match=r"missing bone.*'T3'"):
        a = good.index("[bones.T3]")
        load_landmarks(_write(tmp_path, good[:a] + good[good.index("[bones.T4]"):]))
    with pytest.raises(ValueError, match=r"bones.T5.*unknown key.*normal_sup"):
        load_landmarks(_write(tmp_path, good.replace('[bones.T5]\nmesh = "T5.stl"',
                                                     '[bones.T5]\nmesh = "T5.stl"\nnormal_sup = [0, 1, 0]')))
    # an open mesh
    m = scol.bone("T4").mesh.copy()
    m.update_faces(np.arange(len(m.faces) - 3))
    m.export(tmp_path / "T4_open.stl")
    with pytest.raises(ValueError, match=r"T4_open.stl.*open surface"):
        load_landmarks(_write(tmp_path, good.replace('mesh = "T4.stl"', 'mesh = "T4_open.stl"')))
    with pytest.raises(ValueError, match=r"T4_missing.stl.*not found"):
        load_landmarks(_write(tmp_path, good.replace('mesh = "T4.stl"', 'mesh = "T4_missing.stl"')))
    with pytest.raises(ValueError, match=r"\[ribs\] rib_L3.*not a vertebra"):
        load_landmarks(_write(tmp_path, good.replace('rib_L3 = "T3"', 'rib_L3 = "C7"')))
    with pytest.raises(ValueError, match="landmarks"):
        MeshSubject(landmarks="")


def test_lenke5_preset_main_curve_is_thoracolumbar_convex_left():
    s = anatomy.generate("lenke5", cobb_deg=35.0)
    sup, inf = _normals(s)
    cobb, up, lo = cobb_angle(sup, inf, VERTEBRAE)
    assert abs(cobb - 35.0) < 0.1 and (up, lo) == ("T10", "L3")
    c = {v: s.bone(v).com for v in VERTEBRAE}
    assert c["L1"][0] - 0.5 * (c[up][0] + c[lo][0]) > 0.005  # apex displaced to +X: convex left
    # the compensating thoracic curve above it is half as large
    tho = list(range(0, VERTEBRAE.index(up) + 1))
    assert cobb_angle(sup[tho], inf[tho], [VERTEBRAE[i] for i in tho])[0] == pytest.approx(17.5, abs=0.5)
