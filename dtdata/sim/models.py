"""Compiled MuJoCo models for replay, without paying a full compile per episode.

Compiling a robosuite model is dominated by its collision meshes (convex hulls) and textures: ~60 ms for Lift,
against ~1 ms for the same model without them. robomimic demos of one task differ only in a few numbers
(Lift: the cube's size), so a model for a new demo is made from the base model compiled once: the new XML is
compiled *without* meshes and textures, every per-entity value that differs from the base's reduced compile is
written into the live model by name, and mj_setConst recomputes the derived constants.

That is only valid when the meshes are untouched and no changed body owns a mesh geom; `patch` returns False
otherwise and the caller compiles in full. The tests compare patched models with full compiles field by field.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

# per-entity arrays: MjModel field prefix -> (size attribute, mjtObj used for names)
_ENTITIES = {
    "body_": ("nbody", "mjOBJ_BODY"),
    "geom_": ("ngeom", "mjOBJ_GEOM"),
    "site_": ("nsite", "mjOBJ_SITE"),
    "jnt_": ("njnt", "mjOBJ_JOINT"),
    "actuator_": ("nu", "mjOBJ_ACTUATOR"),
    "cam_": ("ncam", "mjOBJ_CAMERA"),
    "light_": ("nlight", "mjOBJ_LIGHT"),
    "eq_": ("neq", "mjOBJ_EQUALITY"),
    "tendon_": ("ntendon", "mjOBJ_TENDON"),
}
# id fields that differ between the reduced and the full model because entities were removed
_ID_FIELDS = {"body_geomadr", "body_geomnum", "geom_dataid", "geom_matid", "body_bvhadr", "body_bvhnum",
              "geom_bodyid", "geom_type"}


def reduce_xml(xml: str) -> tuple[str, tuple]:
    """The XML without meshes, mesh geoms and textures, and a fingerprint of everything removed.

    Works on the XML text (ElementTree) rather than on an MjSpec: deleting spec elements one by one costs
    more than the compile it saves. A mesh geom whose type comes from a default class would stay and fail to
    compile without its mesh; `patch` then declines and the caller compiles in full.
    """
    root = ET.fromstring(xml)
    removed: list[tuple] = []
    for parent in root.iter():
        for child in list(parent):
            tag, attrib = child.tag, child.attrib
            if tag == "mesh" or tag == "texture" or (tag == "geom" and ("mesh" in attrib or attrib.get("type") == "mesh")):
                removed.append((parent.get("name", parent.tag), tag, tuple(sorted(_portable(attrib).items()))))
                parent.remove(child)
            elif tag == "material" and "texture" in attrib:
                removed.append((tag, attrib.get("name"), attrib.pop("texture")))
    compiler = tuple(sorted(a for c in root.iter("compiler") for a in c.attrib.items()))
    return ET.tostring(root, encoding="unicode"), (compiler, tuple(removed))


def _portable(attrib: dict[str, str]) -> dict[str, str]:
    """Asset paths as robosuite's edit_model_xml sees them: demos recorded on other machines still match."""
    out = dict(attrib)
    if "file" in out:
        out["file"] = out["file"].replace("\\", "/").rsplit("/robosuite/", 1)[-1]
    return out


def _names(model: Any, obj: str, n: int) -> list[str]:
    import mujoco

    kind = getattr(mujoco.mjtObj, obj)
    return [mujoco.mj_id2name(model, kind, i) or f"#{i}" for i in range(n)]


def _array_fields(model: Any) -> list[str]:
    return [f for f in dir(model) if not f.startswith("_") and isinstance(getattr(model, f, None), np.ndarray)]


class ModelPatcher:
    """Turns one live model into the model of another XML of the same structure, in place.

    Rows that differ from the base are written from the new XML's reduced compile; rows patched for an
    earlier XML but equal to the base now are written back, so the live model always equals a full compile
    of the last XML patched in. No copy of the (large, mesh-holding) model is made.
    """

    def __init__(self, base_xml: str, model: Any) -> None:
        import mujoco

        self.model = model
        self.current_xml = base_xml  # the XML whose full compile the live model equals
        reduced_xml, self.base_fp = reduce_xml(base_xml)
        try:
            self.base_reduced = mujoco.MjModel.from_xml_string(reduced_xml)
        except ValueError:  # bodies that weigh only through their meshes (Can's objects): no patching
            self.base_reduced = None
        self._touched: set[tuple[str, int, int]] = set()  # (field, reduced row, model row)
        if self.base_reduced is None:
            return
        self._index = {
            prefix: {name: i for i, name in enumerate(_names(model, obj, getattr(model, size)))}
            for prefix, (size, obj) in _ENTITIES.items()
        }
        self._reduced_names = {
            prefix: _names(self.base_reduced, obj, getattr(self.base_reduced, size))
            for prefix, (size, obj) in _ENTITIES.items()
        }
        self._mesh_bodies = {
            int(b) for b, t in zip(model.geom_bodyid, model.geom_type, strict=True) if t == mujoco.mjtGeom.mjGEOM_MESH
        }
        self._fields = [f for f in _array_fields(self.base_reduced)
                        if f.startswith(tuple(_ENTITIES)) and f not in _ID_FIELDS]
        self._bvh_touched: set[int] = set()

    def patch(self, xml: str) -> bool:
        """Make the live model the model of `xml`; False when that cannot be exact (then compile in full)."""
        import mujoco

        if xml == self.current_xml:  # robomimic Can demos all share one model
            return True
        if self.base_reduced is None:
            return False
        reduced_xml, fingerprint = reduce_xml(xml)
        if fingerprint != self.base_fp:
            return False
        try:
            reduced = mujoco.MjModel.from_xml_string(reduced_xml)
        except ValueError:
            return False
        if not self._same_layout(reduced) or not _same_options(reduced, self.base_reduced):
            return False
        for field in ("qpos0", "qpos_spring"):
            if not np.array_equal(getattr(reduced, field), getattr(self.base_reduced, field)):
                return False  # joints moved: dof-indexed data would need mapping too
        writes = self._rows_to_write(reduced)
        if writes is None:
            return False
        for field, r, i in writes:
            getattr(self.model, field)[i] = getattr(reduced, field)[r]
        self._touched |= {(f, r, i) for f, r, i in writes}
        self._patch_bvh(reduced, {i for f, _, i in writes if f.startswith("body_")})
        mujoco.mj_setConst(self.model, mujoco.MjData(self.model))
        self.current_xml = xml
        return True

    def _rows_to_write(self, reduced: Any) -> list[tuple[str, int, int]] | None:
        writes = set(self._touched)
        for field in self._fields:
            new, old = getattr(reduced, field), getattr(self.base_reduced, field)
            if new.shape != old.shape:
                return None
            if not new.size:
                continue
            prefix = next(p for p in _ENTITIES if field.startswith(p))
            for r in np.flatnonzero(np.any((new != old).reshape(len(new), -1), axis=1)):
                i = self._index[prefix].get(self._reduced_names[prefix][r])
                if i is None or (prefix == "body_" and i in self._mesh_bodies):
                    return None
                writes.add((field, int(r), i))
        return sorted(writes)

    def _patch_bvh(self, reduced: Any, bodies: set[int]) -> None:
        """Bounding-volume nodes of the patched bodies (mesh-free, so the reduced compile has the same ones)."""
        body_index = {i: r for r, i in ((r, self._index["body_"].get(n)) for r, n in
                                         enumerate(self._reduced_names["body_"])) if i is not None}
        for i in bodies | self._bvh_touched:
            r = body_index[i]
            a, n = self.model.body_bvhadr[i], self.model.body_bvhnum[i]
            ra, rn = reduced.body_bvhadr[r], reduced.body_bvhnum[r]
            if n == rn and n > 0:
                self.model.bvh_aabb[a : a + n] = reduced.bvh_aabb[ra : ra + rn]
        self._bvh_touched |= bodies

    def _same_layout(self, reduced: Any) -> bool:
        for prefix, (size, obj) in _ENTITIES.items():
            if getattr(reduced, size) != getattr(self.base_reduced, size):
                return False
            if _names(reduced, obj, getattr(reduced, size)) != self._reduced_names[prefix]:
                return False
        return reduced.nq == self.base_reduced.nq and reduced.nv == self.base_reduced.nv


def _same_options(a: Any, b: Any) -> bool:
    return (a.opt.timestep == b.opt.timestep and a.opt.integrator == b.opt.integrator
            and np.array_equal(a.opt.gravity, b.opt.gravity) and a.opt.cone == b.opt.cone)
