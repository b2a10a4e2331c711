"""A brace force field carried from another subject's skin (the paper carries the
scoliotic subject's brace field to the healthy subject, docs/theory.md, "Loads and supports").

When the source case has a contact brace, its field is that of the contact solution (the
source is solved first, with its own engine backend). The source is another case file
(``source_case``, relative to this case file, with
``source_overrides`` such as ``["tissue.n_tets=5000"]`` applied): its model is built (subject, tissue mesh, load scenario) and its nodal skin forces are
carried to this model's skin through the anatomical correspondence of
:mod:`exutorso.geometry.skinmap`: skin points correspond where their vertebral level and angle
around the trunk agree. In the embedding ``(level * h, R cos(angle), R sin(angle))``
(``h`` the mean level height of this subject, ``R = radius_m``), each source force is
split over its ``k`` nearest target skin nodes with inverse-distance weights that sum
to one, so the total force is preserved exactly; each force keeps its direction. When
the source scenario has pads, each pad is carried separately, so every pad's resultant
(and hence the brace total) is preserved exactly too.

``directions`` says how a force's direction is carried:

* ``"global"`` (default): each force keeps its global direction, as above;
* ``"skin_frame"``: each force is carried in the local frame of the skin, its normal
  (pressure) part along the target skin's outward normal and its tangential (friction)
  parts along the target skin's cranial and circumferential directions (the frame is
  ``n``, ``t1`` = the cranial axis projected on the tangent plane, ``t2 = n x t1``, at the
  source point and at each target node). A push that is normal to the scoliotic skin stays
  normal to the healthy skin, whatever the trunk's rotation; each nodal force keeps its
  magnitude, so the sum of the magnitudes is preserved, but a pad's resultant is not.
  The paper does not say how its correspondence map carries directions; this is the
  other reading.

``scale`` multiplies the carried field; it is the scenario's sensitivity parameter
(``load.scale``: how accurately must the carried brace force be known). The field is
proportional to it, so its exact derivative is the unscaled field. The carried field is
computed once per model context and kept by the instance (and the copies that
``with_param_values`` makes), so changing the scale does not solve the source again.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from exutorso.contracts import Configurable, Option
from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads
from exutorso.geometry.skinmap import mean_level_spacing, skin_coordinates
from exutorso.geometry.skinmap import skin_frames as frames_of


def embed(level: np.ndarray, angle: np.ndarray, h: float, radius: float) -> np.ndarray:
    return np.column_stack([level * h, radius * np.cos(angle), radius * np.sin(angle)])


DIRECTIONS = ("global", "skin_frame")
def skin_frames(normals: np.ndarray) -> np.ndarray:
    """:func:`exutorso.geometry.skinmap.skin_frames` of the loaded skin points, refusing a
    horizontal patch with what to do instead."""
    try:
        return frames_of(normals)
    except ValueError as e:
        raise ValueError(f"transfer: {e}; directions = 'skin_frame' needs loaded skin that is not horizontal; "
                         "use directions = 'global'") from None


def transfer_forces(src_pts, src_f, src_skin, src_names, src_com, dst_pts, dst_names, dst_com, k=4, radius=0.1,
                    src_normals=None, dst_normals=None):
    """``(n_dst, 3)`` forces on the target skin points ``dst_pts`` (the whole target skin)
    from forces ``src_f`` at source points ``src_pts`` on the source skin ``src_skin``.
    With ``src_normals`` and ``dst_normals`` (outward unit normals at those points), each
    force is carried in the skin frame (:func:`skin_frames`) instead of keeping its global
    direction."""
    h = mean_level_spacing(dst_names, dst_com)
    sl, sa = skin_coordinates(src_pts, src_names, src_com, skin_points=src_skin)
    dl, da = skin_coordinates(dst_pts, dst_names, dst_com)
    loaded = np.flatnonzero(np.linalg.norm(src_f, axis=1) > 0)
    d, idx = cKDTree(embed(dl, da, h, radius)).query(embed(sl[loaded], sa[loaded], h, radius), k=k)
    d = np.atleast_2d(d).reshape(len(loaded), k)
    idx = np.atleast_2d(idx).reshape(len(loaded), k)
    w = 1.0 / np.maximum(d, 1e-9)
    w /= w.sum(axis=1, keepdims=True)
    out = np.zeros((len(dst_pts), 3))
    if src_normals is None:
        np.add.at(out, idx.ravel(), (w[:, :, None] * src_f[loaded][:, None, :]).reshape(-1, 3))
        return out
    local = np.einsum("nij,nj->ni", skin_frames(src_normals[loaded]), src_f[loaded])  # (l, 3) in [n, t1, t2]
    frames = skin_frames(dst_normals[idx.ravel()]).reshape(*idx.shape, 3, 3)  # (l, k, 3, 3), loaded nodes only
    carried = np.einsum("lkij,li->lkj", frames, local) * w[:, :, None]
    np.add.at(out, idx.ravel(), carried.reshape(-1, 3))
    return out


def _contact_field(src, path):
    """A source with a contact brace: its skin force field is the contact solution's, so the
    source is solved here (put on to its target force with its case's engine backend, as
    ``exutorso run`` does) and carried as a fixed field."""
    from exutorso import pipeline
    from exutorso.solvers import fitting

    eq = pipeline.solve(src)
    if not eq.converged:
        raise ValueError(f"transfer: the contact brace of the source case {path} did not reach equilibrium "
                         f"({eq.engine.get('message', '')})")
    summary = fitting.contact_state(src, eq)["summary"]
    return fitting.fixed_field_model(src, eq), {k: summary[k] for k in ("total_normal_N", "total_tangential_N",
                                                                          "strap_tension_N", "peak_pressure_kPa")}


class TransferredField(LinearInParameters, Configurable):
    """A brace force field carried from another case's skin through the anatomical correspondence."""

    kind = "load"
    name = "transfer"
    version = "0.2.0"
    options = {
        "source_case": Option("", "the case file whose skin forces are carried over, relative to this case file; "
                              "required"),
        "source_overrides": Option([], "overrides of the source case, e.g. [\"tissue.n_tets=5000\"]", item=str),
        "k": Option(4, "target skin nodes each source force is split over (inverse-distance weights)",
                    range=(1, None)),
        "radius_m": Option(0.1, "radius R of the embedding (level h, R cos(angle), R sin(angle)) of the skin "
                           "correspondence", unit="m", range=(0.0, None), bounds="()"),
        "scale": Option(1.0, "magnitude ratio of the carried field (every force times scale)", unit="-",
                        range=(0.0, 1e3)),
        "directions": Option("global", "how a force's direction is carried: 'global' keeps it, 'skin_frame' carries "
                             "it in the skin's local frame", choices=DIRECTIONS),
    }
    parameters = {"scale": options["scale"].parameter()}
    parameter_attributes = {"scale": "scale"}

    def configure(self, source_case, source_overrides, k, radius_m, scale, directions):
        if not source_case:
            raise ValueError("transfer: give 'source_case', the case file whose skin forces are carried over")
        self.directions = directions
        self.source, self.k, self.radius = source_case, int(k), float(radius_m)
        self.source_overrides = [str(o) for o in source_overrides]
        self.scale = float(scale)
        self._carried: list = []  # [(context, loads at scale 1)], shared with with_param_values copies

    def build(self, context: LoadContext) -> Loads:
        for ctx, base in self._carried:
            if ctx is context:
                break
        else:
            base = self._carry(context)
            self._carried[:] = [(context, base)]
        if self.scale == 1.0:
            return base
        s = self.scale
        info = {**base.info, "scale": s, "total_N": s * base.info["total_N"],
                "pads": [{**p, "resultant_N": [s * v for v in p["resultant_N"]], "force_N": s * p["force_N"]}
                         for p in base.info["pads"]]}
        return Loads(node_force=s * base.node_force, groups=dict(base.groups), info=info)

    def _carry(self, context: LoadContext) -> Loads:
        from exutorso.case import load_case
        from exutorso.model import build_model

        if context.skin is None:
            raise ValueError("transfer loads the skin: enable the soft tissue (tissue.enabled = true)")
        path = Path(context.base_dir) / self.source
        src = build_model(load_case(path, overrides=self.source_overrides + ["sensitivity.enabled=false"]))
        solved = None
        if src.contact is not None:
            src, solved = _contact_field(src, path)
        if src.tissue is None or src.loads.node_force is None:
            raise ValueError(f"transfer: the source case {path} has no skin forces (tissue off or a bone load)")
        nf = src.loads.node_force
        groups = src.loads.groups or {"field": np.flatnonzero(np.linalg.norm(nf, axis=1) > 0)}
        covered = np.concatenate(list(groups.values()))
        rest = np.setdiff1d(np.flatnonzero(np.linalg.norm(nf, axis=1) > 0), covered)
        if len(rest):
            groups = {**groups, "other": rest}
        from exutorso.geometry.mesh import skin_nodes_and_normals

        skin_ids, skin_normals, _ = skin_nodes_and_normals(src.tissue.mesh)
        src_skin = src.tissue.mesh.nodes[skin_ids]
        normal_of = np.full((len(src.tissue.mesh.nodes), 3), np.nan)
        normal_of[skin_ids] = skin_normals
        frame = self.directions == "skin_frame"
        node_force = np.zeros((context.n_nodes, 3))
        out_groups, pads = {}, []
        for name, ids in groups.items():
            if frame and np.isnan(normal_of[ids]).any():
                raise ValueError(f"transfer: directions = 'skin_frame' carries skin forces, but the source case "
                                 f"{path} loads {int(np.isnan(normal_of[ids]).any(axis=1).sum())} nodes off its skin")
            f = transfer_forces(src.tissue.mesh.nodes[ids], nf[ids], src_skin, src.bone_names, src.com,
                                context.skin.points, context.bone_names, context.com, self.k, self.radius,
                                src_normals=normal_of[ids] if frame else None,
                                dst_normals=context.skin.normals if frame else None)
            node_force[context.skin.node_ids] += f
            out_groups[name] = context.skin.node_ids[np.linalg.norm(f, axis=1) > 0]
            res = f.sum(axis=0)
            pads.append({"pad": name, "resultant_N": res.tolist(), "force_N": float(np.linalg.norm(res)),
                         "n_nodes": int(len(out_groups[name]))})
        info = {"source_case": str(path), "source_subject": src.subject.name, "pads": pads,
                "directions": self.directions,
                **({"source_contact": solved} if solved is not None else {}),
                # a contact field is self-equilibrated (the brace is a free body): its total is the
                # sum of the nodal force magnitudes, not of the (vanishing) resultants
                "total_N": (float(np.linalg.norm(node_force, axis=1).sum()) if solved is not None
                            else float(sum(p["force_N"] for p in pads))), "source_total_N": src.loads.total(),
                "source_resultant_N": src.loads.total_force().tolist()}
        return Loads(node_force=node_force, groups=out_groups, info=info)
