"""Subject source ``meshes``: the user's own bone meshes plus a small landmark file.

Option ``landmarks``: path of a TOML file (relative to the case's base directory). Mesh
paths inside it are relative to the landmark file. Format::

    units = "mm"                 # "mm" or "m": units of the meshes and of nothing else
    skin = "skin.stl"            # optional closed torso skin surface

    [bones.T1]                   # one table per bone: T1..T12, L1..L5, pelvis, sternum,
    mesh = "T1.stl"              # rib_L1..rib_L12, rib_R1..rib_R12 (all required)
    superior_normal = [0.0, 1.0, 0.0]   # vertebrae only, optional: cranial unit normals of
    inferior_normal = [0.0, 1.0, 0.0]   # the endplates (direction only, any length)
    anterior = [0.0, 0.0, 1.0]          # vertebrae only, optional: anterior direction

    [bones.pelvis]
    mesh = "pelvis.stl"

    [ribs]                       # optional: rib -> vertebra it articulates with
    rib_L1 = "T1"                # (default rib_Xi -> Ti)

Frame: X = subject's left, Y = cranial, Z = anterior. When normals are missing, the
vertebra's axial direction is the axis of its oriented bounding box (OBB) closest to +Y
(signed to point cranially) and both endplate normals equal it; with only one normal
given, the other equals it. When ``anterior`` is missing it is the OBB axis closest to +Z;
it is made orthogonal to the axial direction in every case. COMs are those of a
homogeneous solid.

Every mesh file is read and repaired by :func:`exutorso.geometry.repair.read_surface`
(duplicate vertices merged, degenerate and duplicate faces removed, the winding made
consistent, holes of at most 1 % of the surface's area filled, parts turned outward; what
was repaired goes to the subject's ``meta["repairs"]`` and to result.json,
``model.surface_repairs``). A bone may be several closed parts that overlap; the skin must
be one closed part, and every bone must lie inside it without crossing it
(:func:`exutorso.geometry.repair.check_bones_in_skin`).

Validation is strict: unknown keys, missing bones, unreadable meshes and what the repair
cannot fix (an open surface, a self-intersecting one, a bone outside or crossing the skin)
raise ``ValueError`` naming the file, the key and the defect (exit code 2 from the command line).

:func:`write_example` exports any :class:`~exutorso.geometry.subject.Subject` in this format (used
to build ``cases/user_meshes_example`` from the synthetic subject).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import trimesh

from exutorso.contracts import Configurable, Option
from exutorso.geometry.subject import RIBS, VERTEBRAE, Bone, Subject

BONE_NAMES = tuple(VERTEBRAE) + ("pelvis", "sternum") + tuple(RIBS)
_TOP_KEYS = {"units", "skin", "bones", "ribs"}
_VERT_KEYS = {"mesh", "superior_normal", "inferior_normal", "anterior"}
_UNITS = {"mm": 1e-3, "m": 1.0}


def _kind(name: str) -> str:
    if name in VERTEBRAE:
        return "vertebra"
    if name.startswith("rib_"):
        return "rib"
    return name


def _vec(val: Any, where: str) -> np.ndarray:
    if (not isinstance(val, list) or len(val) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in val)):
        raise ValueError(f"{where}: expected a list of 3 numbers, got {val!r}")
    v = np.asarray(val, dtype=float)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{where}: vector {val!r} has zero or invalid length")
    return v / n


def _load_mesh(path: Path, scale: float, where: str, repairs: dict, *, skin: bool = False) -> trimesh.Trimesh:
    """The repaired closed surface of one mesh file (exutorso.geometry.repair), its repairs
    recorded in ``repairs`` under the file's path."""
    from exutorso.geometry.repair import read_surface

    mesh, rec = read_surface(path, scale, where, one_part=skin)
    if rec:
        repairs[str(path)] = rec
    return mesh


def _obb_axes(mesh: trimesh.Trimesh) -> np.ndarray:
    T = np.asarray(mesh.bounding_box_oriented.primitive.transform, dtype=float)
    return T[:3, :3]


class MeshSubject(Configurable):
    """The user's own bone meshes plus a small landmark file."""

    kind: ClassVar[str] = "subject"
    name: ClassVar[str] = "meshes"
    version: ClassVar[str] = "0.1.0"
    options: ClassVar[dict[str, Option]] = {
        "landmarks": Option("", "the landmark file (TOML: units, the bone meshes, optional endplate normals), "
                            "relative to the case file; required"),
    }
    #: none: the geometry is the mesh files (a study varies subjects by giving other files)
    parameters: ClassVar[dict[str, dict]] = {}

    def configure(self, landmarks: str) -> None:
        lm = landmarks
        if not lm:
            raise ValueError("meshes subject: option 'landmarks' must name a landmark TOML file (see the "
                             "exutorso_plugins.subjects.meshes docstring for the format)")
        self.landmarks = lm

    def build(self, base_dir: Path | str | None = None) -> Subject:
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        path = Path(self.landmarks)
        if not path.is_absolute():
            path = base / path
        return load_landmarks(path)


def load_landmarks(path: Path | str) -> Subject:
    """Read a landmark file (format in the module docstring) into a Subject."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"meshes subject: landmark file {str(path)!r} not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML: {e}") from None
    f = str(path)
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ValueError(f"{f}: unknown key(s) {unknown}; valid top-level keys: {sorted(_TOP_KEYS)}")
    units = data.get("units")
    if units not in _UNITS:
        raise ValueError(f"{f}: 'units' must be one of {sorted(_UNITS)}, got {units!r}")
    scale = _UNITS[units]
    bones_t = data.get("bones")
    if not isinstance(bones_t, dict):
        raise ValueError(f"{f}: missing [bones.<name>] tables; bones: {list(BONE_NAMES)}")
    extra = sorted(set(bones_t) - set(BONE_NAMES))
    if extra:
        raise ValueError(f"{f}: unknown bone(s) {extra}; valid bones: {list(BONE_NAMES)}")
    missing = [b for b in BONE_NAMES if b not in bones_t]
    if missing:
        raise ValueError(f"{f}: missing bone table(s) {missing}")
    root = path.parent
    bones, endplates, frames, repairs, files = [], {}, {}, {}, {}
    for name in BONE_NAMES:
        spec = bones_t[name]
        where = f"{f} [bones.{name}]"
        if not isinstance(spec, dict):
            raise ValueError(f"{where}: expected a table with 'mesh' = \"file\"")
        allowed = _VERT_KEYS if name in VERTEBRAE else {"mesh"}
        bad = sorted(set(spec) - allowed)
        if bad:
            raise ValueError(f"{where}: unknown key(s) {bad}; valid: {sorted(allowed)}")
        if not isinstance(spec.get("mesh"), str):
            raise ValueError(f"{where}: 'mesh' (a file path relative to the landmark file) is required")
        mesh = _load_mesh(root / spec["mesh"], scale, f"{where} mesh", repairs)
        bones.append(Bone(name=name, kind=_kind(name), mesh=mesh, com=np.asarray(mesh.center_mass, dtype=float)))
        files[name] = f"{where} mesh {str(root / spec['mesh'])!r}"
        if name in VERTEBRAE:
            sup = _vec(spec["superior_normal"], f"{where} superior_normal") if "superior_normal" in spec else None
            inf = _vec(spec["inferior_normal"], f"{where} inferior_normal") if "inferior_normal" in spec else None
            axes = None
            if sup is None and inf is None:
                axes = _obb_axes(mesh)
                k = int(np.argmax(np.abs(axes[1, :])))
                sup = inf = axes[:, k] * np.sign(axes[1, k])
            sup = inf if sup is None else sup
            inf = sup if inf is None else inf
            for v, key in ((sup, "superior_normal"), (inf, "inferior_normal")):
                if v[1] <= 0:
                    raise ValueError(f"{where} {key}: must point cranially (+Y), got {v.tolist()}")
            axial = sup + inf
            axial /= np.linalg.norm(axial)
            if "anterior" in spec:
                ant = _vec(spec["anterior"], f"{where} anterior")
            else:
                axes = _obb_axes(mesh) if axes is None else axes
                k = int(np.argmax(np.abs(axes[2, :])))
                ant = axes[:, k] * np.sign(axes[2, k])
            ant = ant - (ant @ axial) * axial
            if np.linalg.norm(ant) < 1e-6:
                raise ValueError(f"{where} anterior: parallel to the axial direction")
            ant /= np.linalg.norm(ant)
            lat = np.cross(axial, ant)
            endplates[name] = (sup, inf)
            frames[name] = np.stack([lat, axial, ant], axis=1)
    ribs_t = data.get("ribs", {})
    if not isinstance(ribs_t, dict):
        raise ValueError(f"{f}: [ribs] must be a table rib_Xi = \"Tj\"")
    bad = sorted(set(ribs_t) - set(RIBS))
    if bad:
        raise ValueError(f"{f} [ribs]: unknown rib(s) {bad}; valid: {list(RIBS)}")
    rib_heads = {}
    for r in RIBS:
        v = ribs_t.get(r, f"T{int(r[5:])}")
        if v not in VERTEBRAE:
            raise ValueError(f"{f} [ribs] {r}: {v!r} is not a vertebra; valid: {list(VERTEBRAE)}")
        rib_heads[r] = v
    skin = None
    if "skin" in data:
        if not isinstance(data["skin"], str):
            raise ValueError(f"{f}: 'skin' must be a mesh file path")
        skin = _load_mesh(root / data["skin"], scale, f"{f} skin", repairs, skin=True)
        from exutorso.geometry.repair import check_bones_in_skin

        check_bones_in_skin(skin, [(files[b.name], b.mesh) for b in bones], f"{f} skin {str(root / data['skin'])!r}")
    meta = {"source": "meshes", "landmarks": str(path), "units": units}
    if repairs:
        meta["repairs"] = repairs
    return Subject(name=f"meshes:{path.stem}", bones=bones, endplates=endplates, frames=frames,
                   rib_heads=rib_heads, skin=skin,
                   meta=meta)


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def write_example(subject: Subject, directory: Path | str, units: str = "mm", binary: bool = True,
                  skin: trimesh.Trimesh | None = None) -> Path:
    """Export a subject's bones as STL files plus ``landmarks.toml``; returns the TOML path.

    binary=True writes compact float32 STL (COMs then agree to about 1e-7 m); binary=False
    writes ASCII STL with full float64 precision. ``skin`` (else the subject's skin, if it
    has one) is written as ``skin.stl`` and named by the landmark file's ``skin`` key.
    """
    if units not in _UNITS:
        raise ValueError(f"write_example: units must be one of {sorted(_UNITS)}, got {units!r}")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    k = 1.0 / _UNITS[units]
    skin = subject.skin if skin is None else skin
    what = "bones and skin" if skin is not None else "bones"
    lines = [f"# {what} of subject {subject.name!r} exported by exutorso_plugins.subjects.meshes.write_example",
             f'units = "{units}"']

    def export(m: trimesh.Trimesh, fn: str) -> None:
        m = m.copy()
        m.vertices = m.vertices * k
        data = trimesh.exchange.stl.export_stl(m) if binary else trimesh.exchange.stl.export_stl_ascii(m).encode()
        (d / fn).write_bytes(data)

    if skin is not None:
        export(skin, "skin.stl")
        lines.append('skin = "skin.stl"')
    lines.append("")
    for b in subject.bones:
        fn = f"{b.name}.stl"
        export(b.mesh, fn)
        lines.append(f"[bones.{b.name}]")
        lines.append(f'mesh = "{fn}"')
        if b.name in subject.endplates:
            sup, inf = subject.endplates[b.name]
            lines.append(f"superior_normal = {_fmt(sup)}")
            lines.append(f"inferior_normal = {_fmt(inf)}")
            lines.append(f"anterior = {_fmt(subject.frames[b.name][:, 2])}")
        lines.append("")
    lines.append("[ribs]")
    lines += [f'{r} = "{v}"' for r, v in subject.rib_heads.items()]
    out = d / "landmarks.toml"
    out.write_text("\n".join(lines) + "\n")
    return out
