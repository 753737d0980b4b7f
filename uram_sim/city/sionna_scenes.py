"""Real 3D city meshes shipped with ``sionna-rt`` (munich, florence, etoile, san_francisco).

Each scene is a Mitsuba XML file whose shapes are binary PLY meshes, one file per
building per material (``<name>-itu_marble.ply`` walls, ``<name>-itu_metal.ply`` roofs,
or ``-wall``/``-roof``). Buildings are grouped by that file stem: grouping by connected
mesh components would merge whole blocks, because neighbours share walls. The footprint
is the union of the plan projections of the non-vertical faces (roofs), the height is
the top of the roof above the building's base. The scenes were made from OpenStreetMap
data (© OpenStreetMap contributors, ODbL), so the attribution travels with the city.

Only the scene files are read; ``sionna.rt`` itself is not imported (it needs LLVM).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections import defaultdict
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from uram_sim.city.model import (
    OSM_ATTRIBUTION,
    Building,
    City,
    CityError,
    building_problem,
    footprint_pieces,
)

_MATERIAL_SUFFIX = re.compile(r"-(itu_[a-z_]+|wall|roof|[0-9a-f]{6})$")
_SNAP_M = 1e-3
_GROUND_NAMES = {"ground", "plane", "terrain"}
_PLY_TYPES = {
    "char": "i1",
    "uchar": "u1",
    "int8": "i1",
    "uint8": "u1",
    "short": "i2",
    "ushort": "u2",
    "int16": "i2",
    "uint16": "u2",
    "int": "i4",
    "uint": "u4",
    "int32": "i4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class SionnaImportSummary:
    """Counts of a sionna-rt scene import."""

    mesh_files: int
    groups: int
    buildings: int
    skipped_floating: int
    skipped_invalid: int

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        return [
            f"mesh files: {self.mesh_files} in {self.groups} building groups",
            f"buildings: {self.buildings} (skipped {self.skipped_floating} floating parts, "
            f"{self.skipped_invalid} invalid footprints)",
        ]


def sionna_scenes_dir() -> Path:
    """Folder of the scenes inside the installed ``sionna-rt`` package."""
    try:
        folder = Path(str(distribution("sionna-rt").locate_file("sionna/rt/scenes")))
    except PackageNotFoundError:
        raise CityError("sionna-rt is not installed; run `make setup` (it installs sionna-rt==2.2.0)") from None
    if not folder.is_dir():
        raise CityError(f"sionna-rt is installed but has no scenes folder at {folder}")
    return folder


def available_sionna_scenes() -> list[str]:
    """Names of the scenes shipped with sionna-rt (``<name>/<name>.xml``)."""
    return sorted(p.name for p in sionna_scenes_dir().iterdir() if (p / f"{p.name}.xml").is_file())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(N, 3)`` float64 [m] and triangles ``(M, 3)`` of a binary little-endian PLY."""
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise CityError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[data.index(b"\n", end) + 1 :]
    if "format binary_little_endian 1.0" not in header:
        raise CityError(f"{path}: only binary little-endian PLY is supported")
    elements: list[tuple[str, int, list[tuple[str, ...]]]] = []
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"]:
            elements[-1][2].append(tuple(words[1:]))
    offset = 0
    vertices = faces = None
    for name, count, props in elements:
        if name == "vertex":
            dtype = np.dtype([(p[-1], "<" + _PLY_TYPES[p[0]]) for p in props])
            rec = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            offset += dtype.itemsize * count
            vertices = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float64)
        elif name == "face":
            if len(props) != 1 or props[0][0] != "list":
                raise CityError(f"{path}: unsupported face layout {props}")
            n_type, i_type = "<" + _PLY_TYPES[props[0][1]], "<" + _PLY_TYPES[props[0][2]]
            dtype = np.dtype([("n", n_type), ("i", i_type, (3,))])
            rec = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            if count and not np.all(rec["n"] == 3):
                raise CityError(f"{path}: only triangle faces are supported")
            offset += dtype.itemsize * count
            faces = rec["i"].astype(np.int64)
        else:
            raise CityError(f"{path}: unsupported PLY element {name!r}")
    if vertices is None or faces is None:
        raise CityError(f"{path}: PLY without vertices or faces")
    return vertices, faces


def _scene_shapes(xml_path: Path) -> list[Path]:
    root = ET.parse(xml_path).getroot()
    files = []
    for shape in root.iter("shape"):
        for s in shape.iter("string"):
            if s.get("name") == "filename":
                files.append(xml_path.parent / s.get("value", ""))
    return files


def _footprint(vertices: np.ndarray, faces: np.ndarray) -> shapely.Geometry:
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    keep = (norm > 1e-9) & (np.abs(normal[:, 2]) > 1e-3 * np.maximum(norm, 1e-12))
    if not keep.any():
        return Polygon()
    rings = np.concatenate([tri[keep][:, :, :2], tri[keep][:, :1, :2]], axis=1)
    polys = shapely.polygons(rings)
    polys = polys[shapely.area(polys) > 1e-9]
    # snapping to a millimetre grid closes the numerical cracks between roof triangles and
    # keeps GEOS's overlay robust
    return shapely.union_all(polys, grid_size=_SNAP_M)


def _clean(poly: Polygon, min_hole_m2: float = 1.0) -> Polygon:
    holes = [h for h in poly.interiors if Polygon(h).area >= min_hole_m2]
    return Polygon(poly.exterior.coords, [h.coords for h in holes]).simplify(0.02)


def import_sionna_scene(
    name: str, min_building_area_m2: float = 4.0, floating_base_m: float = 2.0
) -> tuple[City, SionnaImportSummary]:
    """Import a city scene shipped with sionna-rt.

    Args:
        name: Scene name (``"munich"``, ``"florence"``, ``"etoile"``, ``"san_francisco"``).
        min_building_area_m2: Footprint pieces smaller than this are dropped [m²].
        floating_base_m: On flat-ground scenes, mesh groups whose lowest point is higher than
            this above the ground are detached parts (spires, roof ornaments) and dropped [m].

    Returns:
        ``(city, summary)``, with the origin at the south-west corner of the ground mesh.
    """
    scenes = sionna_scenes_dir()
    xml = scenes / name / f"{name}.xml"
    if not xml.is_file():
        raise CityError(f"sionna-rt has no scene {name!r}; available: {', '.join(available_sionna_scenes())}")
    files = _scene_shapes(xml)
    groups: dict[str, list[Path]] = defaultdict(list)
    ground: list[Path] = []
    for f in files:
        stem = _MATERIAL_SUFFIX.sub("", f.stem)
        (ground if stem.lower() in _GROUND_NAMES else groups[stem]).append(f)
    if not ground:
        raise CityError(f"{xml}: no ground mesh (expected one named ground, plane or terrain)")
    ground_v = np.concatenate([read_ply(f)[0] for f in ground])
    gx0, gy0 = ground_v[:, 0].min(), ground_v[:, 1].min()
    gx1, gy1 = ground_v[:, 0].max(), ground_v[:, 1].max()
    flat_ground = float(np.ptp(ground_v[:, 2])) < 1.0
    ground_z = float(np.median(ground_v[:, 2]))
    buildings: list[Building] = []
    floating = invalid = 0
    for stem in sorted(groups):
        meshes = [read_ply(f) for f in groups[stem]]
        verts = np.concatenate([v for v, _ in meshes])
        base, top = float(verts[:, 2].min()), float(verts[:, 2].max())
        if flat_ground and base - ground_z > floating_base_m:
            floating += 1
            continue
        fp = shapely.union_all([_footprint(v, f) for v, f in meshes], grid_size=_SNAP_M)
        fp = shapely.affinity.translate(fp, -gx0, -gy0)
        pieces = [_clean(p) for p in footprint_pieces(fp, min_building_area_m2)]
        materials = sorted({m.group(1) for f in groups[stem] if (m := _MATERIAL_SUFFIX.search(f.stem))})
        for k, piece in enumerate(pieces):
            b = Building(
                id=stem if len(pieces) == 1 else f"{stem}#{k}",
                footprint=piece,
                height_m=top - (ground_z if flat_ground else base),
                tags={"building": "yes", "sionna:mesh": stem, "sionna:materials": ";".join(materials)},
            )
            if building_problem(b):
                invalid += 1
                continue
            buildings.append(b)
    city = City(
        name=name,
        extent_m=(0.0, 0.0, float(gx1 - gx0), float(gy1 - gy0)),
        buildings=tuple(buildings),
        source=f"sionna:{name}",
        attribution=f"sionna-rt scene '{name}' (Apache-2.0), from OpenStreetMap data: {OSM_ATTRIBUTION}",
        metadata={
            "sionna_scene": name,
            "scene_offset_m": [float(gx0), float(gy0)],
            "ground_terrain": not flat_ground,
        },
    )
    city.validate()
    return city, SionnaImportSummary(len(files), len(groups), len(buildings), floating, invalid)
