import math

import pytest
from shapely import affinity
from shapely.geometry import Polygon, box

from uram_sim.city import Building, ProceduralCityConfig, generate_city
from uram_sim.city.cuboids import CuboidConfig, boxes_for_building, boxes_iou, cuboid_city


def test_rotated_rectangle_is_one_exact_box():
    fp = affinity.rotate(box(0, 0, 30, 12), 27, origin=(0, 0))
    boxes = boxes_for_building(Building("r", fp, height_m=20, min_height_m=2))
    assert len(boxes) == 1
    (b,) = boxes
    # footprints live on a millimetre grid, so a rotated rectangle is exact to about 1e-4
    assert boxes_iou(boxes, fp) == pytest.approx(1, abs=1e-4)
    assert sorted(b.size_xy_m) == pytest.approx([12, 30], abs=1e-3)
    assert math.degrees(b.yaw_rad) % 90 == pytest.approx(27, abs=1e-3)
    assert (b.z_min_m, b.z_max_m) == (2, 20)
    assert b.half_size_m[2] == pytest.approx(9)


def test_l_and_courtyard_shapes_need_several_boxes():
    l_shape = Polygon([(0, 0), (30, 0), (30, 10), (10, 10), (10, 30), (0, 30)])
    l_boxes = boxes_for_building(Building("l", l_shape, height_m=10))
    assert len(l_boxes) == 2
    assert boxes_iou(l_boxes, l_shape) > 0.97
    ring = Polygon([(0, 0), (40, 0), (40, 40), (0, 40)], [[(10, 10), (10, 30), (30, 30), (30, 10)]])
    ring_boxes = boxes_for_building(Building("c", ring, height_m=10))
    assert len(ring_boxes) == 4
    assert boxes_iou(ring_boxes, ring) > 0.95
    # the boxes do not overlap: their areas add up to the union
    total = sum(b.size_xy_m[0] * b.size_xy_m[1] for b in ring_boxes)
    from shapely import union_all

    assert union_all([b.polygon for b in ring_boxes]).area == pytest.approx(total, rel=1e-3)


def test_fewer_boxes_when_the_target_is_reached():
    notch = Polygon([(0, 0), (40, 0), (40, 20), (38, 20), (38, 18), (0, 18)])  # a rectangle with a small tab
    loose = boxes_for_building(Building("n", notch, 9), CuboidConfig(target_iou=0.9))
    tight = boxes_for_building(Building("n", notch, 9), CuboidConfig(target_iou=0.999))
    assert len(loose) == 1 < len(tight)
    with pytest.raises(ValueError, match="max_boxes"):
        CuboidConfig(max_boxes=0)


def test_procedural_city_cuboids_are_faithful():
    city = generate_city(ProceduralCityConfig(style="midrise", seed=5))
    cub = cuboid_city(city)
    assert set(cub.iou_by_building) == {b.id for b in city.buildings}
    assert cub.mean_iou > 0.9
    assert all(1 <= sum(1 for b in cub.boxes if b.building_id == k) <= 4 for k in cub.iou_by_building)
