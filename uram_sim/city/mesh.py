"""Closed per-building meshes and the ground, for the ray tracer and for pictures.

The ray tracer finds diffraction edges only between faces that share vertices inside
one closed mesh, so every building becomes exactly one watertight mesh: the union
(manifold3d) of its cuboid boxes, or the extrusion of its footprint.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import manifold3d
import numpy as np
import trimesh

from uram_sim.city.cuboids import Box, boxes_for_building
from uram_sim.city.model import Building, City
from uram_sim.fileio import atomic_write_bytes

Geometry = Literal["boxes", "footprint"]
MESH_FORMATS = ("ply", "obj", "glb")


def _to_trimesh(m: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh = m.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    # manifold already shares vertices; trimesh merging would weld seam vertices into non-manifold edges
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)


def _box_manifold(box: Box) -> manifold3d.Manifold:
    sx, sy = box.size_xy_m
    cube = manifold3d.Manifold.cube((sx, sy, box.z_max_m - box.z_min_m), center=True)
    cx, cy, cz = box.center_m
    return cube.rotate((0.0, 0.0, math.degrees(box.yaw_rad))).translate((cx, cy, cz))


def _footprint_manifold(building: Building) -> manifold3d.Manifold:
    # Building keeps the exterior counter-clockwise and the holes clockwise, so the positive
    # fill rule (the only one manifold3d 4 has; 3.x defaults to it) leaves the courtyards empty
    fp = building.footprint
    rings = [np.asarray(fp.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in fp.interiors]
    section = manifold3d.CrossSection([r.astype(np.float64) for r in rings])
    body = manifold3d.Manifold.extrude(section, building.height_m - building.min_height_m)
    return body.translate((0.0, 0.0, building.min_height_m))


def building_mesh(
    building: Building, geometry: Geometry = "boxes", boxes: Sequence[Box] | None = None
) -> trimesh.Trimesh:
    """One closed, watertight mesh with shared vertices for ``building``.

    Args:
        building: The building.
        geometry: ``"boxes"``: union of its cuboid approximation (what physics and radio
            use); ``"footprint"``: its exact footprint extruded.
        boxes: Precomputed boxes of this building (for ``"boxes"``); computed if ``None``.
    """
    if geometry == "boxes":
        parts = [_box_manifold(b) for b in (boxes if boxes is not None else boxes_for_building(building))]
        body = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add) if len(parts) > 1 else parts[0]
    elif geometry == "footprint":
        body = _footprint_manifold(building)
    else:
        raise ValueError(f"geometry must be 'boxes' or 'footprint', got {geometry!r}")
    mesh = _to_trimesh(body)
    if not mesh.is_watertight:
        raise RuntimeError(f"building {building.id!r}: mesh is not watertight; report this building")
    return mesh


def ground_mesh(extent_m: tuple[float, float, float, float], margin_m: float = 0.0) -> trimesh.Trimesh:
    """The ground: a horizontal rectangle at z = 0 over ``extent_m`` (plus ``margin_m``), facing up."""
    x0, y0, x1, y1 = extent_m
    x0, y0, x1, y1 = x0 - margin_m, y0 - margin_m, x1 + margin_m, y1 + margin_m
    verts = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
    return trimesh.Trimesh(vertices=verts, faces=np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def city_meshes(city: City, geometry: Geometry = "boxes") -> dict[str, trimesh.Trimesh]:
    """``{"ground": ..., "building_<id>": ...}``: the ground and one closed mesh per building."""
    meshes = {"ground": ground_mesh(city.extent_m)}
    for b in city.buildings:
        meshes[f"building_{b.id}"] = building_mesh(b, geometry)
    return meshes


def _safe_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def export_city_meshes(
    city: City, out: str | os.PathLike[str], fmt: str = "ply", geometry: Geometry = "boxes"
) -> list[Path]:
    """Write the city's meshes.

    Args:
        city: The city.
        out: For ``"ply"`` a folder that receives one ``<name>.ply`` per mesh (the layout
            a Mitsuba/Sionna scene references); for ``"obj"``/``"glb"`` one scene file.
        fmt: ``"ply"``, ``"obj"`` or ``"glb"``.
        geometry: ``"boxes"`` or ``"footprint"`` (see :func:`building_mesh`).

    Returns:
        The paths written (each written atomically).
    """
    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh format must be one of {', '.join(MESH_FORMATS)}, got {fmt!r}")
    meshes = city_meshes(city, geometry)
    out = Path(out)
    if fmt == "ply":
        paths = []
        for name, mesh in meshes.items():
            path = out / f"{_safe_name(name)}.ply"
            atomic_write_bytes(path, mesh.export(file_type="ply", encoding="binary"))
            paths.append(path)
        return paths
    scene = trimesh.Scene()
    for name, mesh in meshes.items():
        scene.add_geometry(mesh, geom_name=_safe_name(name), node_name=_safe_name(name))
    data = scene.export(file_type=fmt)
    atomic_write_bytes(out, data if isinstance(data, bytes) else data.encode("utf-8"))
    return [out]
