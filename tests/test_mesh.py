import numpy as np
import pytest
import trimesh

from uram_sim.city.cuboids import boxes_for_building
from uram_sim.city.mesh import building_mesh, city_meshes, export_city_meshes
from uram_sim.city.sionna_scenes import read_ply


@pytest.mark.parametrize("geometry", ["boxes", "footprint"])
def test_one_closed_mesh_per_building(three_building_city, geometry):
    meshes = city_meshes(three_building_city, geometry)
    assert set(meshes) == {"ground", "building_a", "building_b", "building_c"}
    for name, mesh in meshes.items():
        if name == "ground":
            continue
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert len(mesh.split(only_watertight=False)) == 1  # one body with shared vertices
        # no duplicated vertex positions: edges between faces are shared
        assert len(np.unique(mesh.vertices.round(6), axis=0)) == len(mesh.vertices)


def test_footprint_mesh_volume_and_heights(three_building_city):
    b = three_building_city.buildings[1]  # the L from 3 m to 30 m
    mesh = building_mesh(b, "footprint")
    assert mesh.volume == pytest.approx(b.area_m2 * 27, rel=1e-6)
    assert mesh.bounds[0][2] == pytest.approx(3) and mesh.bounds[1][2] == pytest.approx(30)
    court = building_mesh(three_building_city.buildings[2], "footprint")
    assert court.volume == pytest.approx(three_building_city.buildings[2].area_m2 * 18, rel=1e-6)
    assert court.euler_number == 0  # a ring: genus one


def test_box_mesh_is_the_union_of_the_boxes(three_building_city):
    b = three_building_city.buildings[1]
    boxes = boxes_for_building(b)
    mesh = building_mesh(b, "boxes", boxes=boxes)
    plan = sum(x.size_xy_m[0] * x.size_xy_m[1] for x in boxes)
    assert mesh.volume == pytest.approx(plan * 27, rel=1e-6)


def test_export_formats(tmp_path, three_building_city):
    paths = export_city_meshes(three_building_city, tmp_path / "ply", "ply")
    assert sorted(p.name for p in paths) == [
        "building_a.ply",
        "building_b.ply",
        "building_c.ply",
        "ground.ply",
    ]
    v, f = read_ply(tmp_path / "ply" / "building_b.ply")  # our own reader reads what trimesh wrote
    loaded = trimesh.Trimesh(v, f, process=False)
    assert loaded.is_watertight
    (glb,) = export_city_meshes(three_building_city, tmp_path / "city.glb", "glb")
    assert set(trimesh.load(glb, force="scene").geometry) == {
        "ground",
        "building_a",
        "building_b",
        "building_c",
    }
    (obj,) = export_city_meshes(three_building_city, tmp_path / "city.obj", "obj")
    objects = [line.split()[1] for line in obj.read_text().splitlines() if line.startswith("o ")]
    assert sorted(objects) == ["building_a", "building_b", "building_c", "ground"]
    with pytest.raises(ValueError, match="mesh format"):
        export_city_meshes(three_building_city, tmp_path / "x.stl", "stl")
