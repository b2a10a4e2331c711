"""A user's skin and bones (the ``meshes`` subject) from the command line: each defect the
repair cannot fix is exit code 2 with one message naming the file and the defect, and a
small defect is repaired and recorded in result.json. The bones are the shipped example's
(cases/user_meshes_example/), the skins small boxes in millimetres."""

import json
import re
from pathlib import Path

import numpy as np
import trimesh

from exutorso.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "cases" / "user_meshes_example"
#: a box around the example's bones [mm] (they span x -140..140, y -140..470, z -110..120)
SKIN_BOX = dict(extents=[340.0, 660.0, 290.0], center=[0.0, 165.0, 5.0])


def _box(extents, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents, transform=trimesh.transformations.translation_matrix(center))


def _case(tmp_path: Path, skin: trimesh.Trimesh | None, name: str = "skin.stl", bones: dict | None = None) -> Path:
    """A case whose landmark file names the example's bones (``bones``: name -> mesh to put
    in that bone's place) and ``skin`` as ``name``."""
    text = (EXAMPLE / "landmarks.toml").read_text().replace('skin = "skin.stl"\n', "")
    text = re.sub(r'mesh = "(\w+)\.stl"', lambda m: f'mesh = "{EXAMPLE / m.group(1)}.stl"', text)
    for b, m in (bones or {}).items():
        m.export(tmp_path / f"{b}_user.stl")
        text = text.replace(f'mesh = "{EXAMPLE / b}.stl"', f'mesh = "{b}_user.stl"')
    if skin is not None:
        skin.export(tmp_path / name)
        text = text.replace('units = "mm"\n', f'units = "mm"\nskin = "{name}"\n')
    (tmp_path / "landmarks.toml").write_text(text)
    case = tmp_path / "case.toml"
    case.write_text('[subject]\nsource = "meshes"\noptions = { landmarks = "landmarks.toml" }\n')
    return case


def _refused(tmp_path, capsys, case: Path, *words: str) -> str:
    assert main(["run", str(case), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("error: ") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, f"{w!r} not in: {err}"
    assert not (tmp_path / "run").exists()
    return err


def test_open_skin(tmp_path, capsys):
    box = _box(**SKIN_BOX)
    side = np.flatnonzero(box.face_normals[:, 0] > 0.5)  # the two triangles of the left side
    open_box = trimesh.Trimesh(box.vertices, np.delete(box.faces, side, axis=0), process=False)
    _refused(tmp_path, capsys, _case(tmp_path, open_box, "skin_open.stl"), "skin_open.stl", "open surface",
             "too large to fill", "landmarks.toml")


def test_self_intersecting_skin(tmp_path, capsys):
    bar = _box([500.0, 100.0, 100.0], [0.0, 400.0, 0.0])  # through both sides of the skin box
    both = trimesh.util.concatenate([_box(**SKIN_BOX), bar])
    _refused(tmp_path, capsys, _case(tmp_path, both, "skin_crossed.stl"), "skin_crossed.stl",
             "self-intersecting surface")


def test_bone_outside_the_skin(tmp_path, capsys):
    out = _box([40.0, 30.0, 30.0], [160.0, 250.0, 0.0])  # T7 as a box through the skin's left side
    _refused(tmp_path, capsys, _case(tmp_path, _box(**SKIN_BOX), bones={"T7": out}), "T7_user.stl", "bones.T7",
             "bone outside the skin", "skin.stl")


def test_small_defects_repaired_and_recorded(tmp_path, capsys):
    skin = trimesh.load(EXAMPLE / "skin.stl")
    F = np.asarray(skin.faces).copy()
    F[100:110] = F[100:110, ::-1]  # ten faces turned over
    F = np.delete(F, [2000, 3000], axis=0)  # two holes of one triangle each
    case = _case(tmp_path, trimesh.Trimesh(skin.vertices, F, process=False), "skin_damaged.stl")
    assert main(["run", str(case), "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    rec = res["model"]["surface_repairs"]
    assert list(rec) == [str(tmp_path / "skin_damaged.stl")]
    rec = rec[str(tmp_path / "skin_damaged.stl")]
    assert rec["faces_reoriented"] == 10
    assert [h["edges"] for h in rec["holes_filled"]] == [3, 3]
    assert all(0 < h["area_mm2"] < 2000 for h in rec["holes_filled"])  # one skin triangle, ~20 mm a side
    line = next(ln for ln in out.splitlines() if ln.startswith("repaired  "))  # the run's summary says so too
    assert "skin_damaged.stl: " in line and "faces reoriented 10" in line and "holes filled 2" in line
