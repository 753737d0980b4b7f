"""The depth camera, and what the drone knows from it: height map and occupancy."""

import numpy as np
import pytest
from shapely.geometry import box

from uram_sim.city import Building, City, GridSpec, ProceduralCityConfig, generate_city
from uram_sim.mapping.heightmap import HeightMapFusion
from uram_sim.mapping.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap, VoxelGrid
from uram_sim.mapping.surfaces import frame_surfaces
from uram_sim.sim.camera import GLDepthCamera, RayCastDepthCamera, make_depth_camera
from uram_sim.sim.flight import DroneSim
from uram_sim.sim.scene import BUILDING_GEOM_PREFIX, DepthCameraConfig, compile_scene


@pytest.fixture(scope="module")
def downtown():
    return compile_scene(generate_city(ProceduralCityConfig(style="downtown", seed=3)))


def test_scene_has_a_box_geom_per_cuboid(downtown):
    m = downtown.model
    names = [m.geom(i).name for i in range(m.ngeom)]
    assert sum(n.startswith(BUILDING_GEOM_PREFIX) for n in names) == len(downtown.boxes)
    assert "ground" in names and {m.cam(i).name for i in range(m.ncam)} == {"depth", "chase", "topdown"}
    assert downtown.geom_building_id(int(downtown.building_geom_ids[0])) == downtown.boxes[0].building_id


def test_gl_and_raycast_depth_agree_to_below_a_centimetre(downtown):
    sim = DroneSim(downtown, camera=False)
    gl, rc = (
        GLDepthCamera(downtown, downtown.config.camera),
        RayCastDepthCamera(downtown, downtown.config.camera),
    )
    diffs = []
    try:
        for p in [(100, 100, 60), (40, 60, 35), (150, 150, 80)]:
            sim.reset(p)
            a, b = gl.capture(sim.data, 0.0), rc.capture(sim.data, 0.0)
            assert (np.isfinite(a.depth_m) == np.isfinite(b.depth_m)).mean() > 0.99
            ok = np.isfinite(a.depth_m) & np.isfinite(b.depth_m)
            diffs.append(np.abs(a.depth_m - b.depth_m)[ok])
    finally:
        gl.close()
        gl.close()  # closing twice is harmless
    assert np.median(np.concatenate(diffs)) < 0.01


def test_nadir_depth_over_flat_ground_is_the_altitude():
    scene = compile_scene(City("flat", (0, 0, 100, 100), ()))
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    sim.reset((50, 50, 25))
    frame = sim.camera.capture(sim.data, 0.0)
    camera_height = frame.position_m[2]
    assert np.allclose(frame.depth_m, camera_height, atol=1e-4)  # z-depth, not ray length
    pts, _ = frame.points_world()
    # the footprint on the ground is 2·z·tan(ψ/2) wide
    width = pts[:, 0].max() - pts[:, 0].min()
    assert width == pytest.approx(2 * camera_height * np.tan(np.radians(45)) * (63 / 64), rel=0.01)


def test_explicit_gl_backend_errors_clearly_when_mujoco_uses_another(monkeypatch, downtown):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # mujoco was imported with egl
    with pytest.raises(RuntimeError, match="MUJOCO_GL"):
        make_depth_camera(downtown, DepthCameraConfig(backend="gl"))
    with pytest.warns(RuntimeWarning, match="ray-cast"):
        cam = make_depth_camera(downtown, DepthCameraConfig(backend="auto", resolution=(128, 128)))
    assert isinstance(cam, RayCastDepthCamera)
    assert isinstance(make_depth_camera(downtown, DepthCameraConfig(backend="auto")), RayCastDepthCamera)


def test_fused_height_map_matches_the_truth_away_from_edges_and_depth_backends_agree():
    from uram_sim.bench.flight_checks import perception

    figures = perception()
    assert figures["observed_fraction"] > 0.8 and figures["interior_observed_cells"] > 500
    assert figures["height_within_0.5m"] >= 0.95
    assert figures["gl_vs_raycast_median_cm"] < 1.0


def test_observed_area_grows_with_altitude():
    scene = compile_scene(City("flat", (0, 0, 200, 200), ()))
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    areas = []
    for z in (10.0, 20.0, 40.0):
        sim.reset((100, 100, z))
        fusion = HeightMapFusion(GridSpec(cell_m=2.0, shape=(100, 100)))
        fusion.fuse(sim.camera.capture(sim.data, 0.0))
        areas.append(fusion.observed.sum() * 4.0)
    # a nadir camera with ψ = 90° sees a square of side 2·z·tan 45° (cells of 2 m straddle its edge)
    for z, area in zip((10.0, 20.0, 40.0), areas, strict=True):
        assert (2 * z - 4) ** 2 <= area <= (2 * z + 4) ** 2
    assert areas[0] < areas[1] < areas[2]


def test_space_above_a_wall_hit_stays_unknown():
    # a 60 m tower beside a drone at 20 m: the nadir camera sees its wall, not its roof
    city = City("tower", (0, 0, 100, 100), (Building("tower", box(55, 30, 75, 70), height_m=60),))
    scene = compile_scene(city)
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    sim.reset((40, 50, 20))
    frame = sim.camera.capture(sim.data, 0.0)
    surf = frame_surfaces(frame)
    not_top = surf.points_m[surf.hit & ~surf.top]
    on_wall = not_top[:, 0] > 54.9
    assert on_wall.sum() > 50
    assert (not_top[~on_wall][:, 2] < 0.1).all()  # the rest: ground pixels at the wall's foot
    occ = OccupancyMap(VoxelGrid.covering(city.extent_m, 80.0))
    occ.fuse(frame, range_m=150)
    g = occ.grid
    ix = int((65 - g.origin_m[0]) / g.voxel_m)
    iy = int((50 - g.origin_m[1]) / g.voxel_m)
    column = occ.state[ix, iy]
    assert (column[int(25 / g.voxel_m) :] == UNKNOWN).all()  # above the wall hits: never seen
    assert not (column == FREE).any()
    # the wall face is occupied, the street in front of it free, the roof never seen
    assert (occ.state[int(55.5 / g.voxel_m), iy, : int(18 / g.voxel_m)] == OCCUPIED).any()
    assert occ.state[int(45 / g.voxel_m), iy, int(10 / g.voxel_m)] == FREE
    assert not occ.segment_is_free(np.array([40, 50, 20]), np.array([70, 50, 20]))
    assert occ.segment_is_free(np.array([40, 50, 15]), np.array([40, 60, 10]))
    assert not occ.segment_is_free(np.array([45, 50, 15]), np.array([53.5, 50, 15]))  # within the margin
    # tall column over seen ground is free above the drone (2.5D), the tower's is not
    assert occ.segment_is_free(np.array([40, 50, 15]), np.array([40, 50, 45]))
    assert not occ.segment_is_free(np.array([45, 50, 45]), np.array([65, 50, 45]))
    # a drone that finds itself within the margin of the wall may leave it, never approach it
    near_wall = np.array([[53.0, 50.0, 15.0]] * 2)
    away, toward = np.array([[40.0, 50.0, 15.0]]), np.array([[56.0, 50.0, 15.0]])
    targets = np.vstack([away, toward])
    assert not occ.segments_are_free(near_wall, targets, 1.5).any()
    assert occ.segments_are_free(near_wall, targets, 1.5, escape_m=4.0).tolist() == [True, False]


def test_where_the_drone_has_been_is_free_unless_an_obstacle_was_seen_there():
    city = City("tower", (0, 0, 100, 100), (Building("tower", box(55, 30, 75, 70), height_m=60),))
    scene = compile_scene(city)
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    sim.reset((40, 50, 20))
    occ = OccupancyMap(VoxelGrid.covering(city.extent_m, 80.0))
    occ.fuse(sim.camera.capture(sim.data, 0.0), range_m=150)
    g = occ.grid

    def state_at(p):
        i = np.floor((np.asarray(p, float) - g.origin_m) / g.voxel_m).astype(int)
        return occ.state[tuple(i)]

    iz = np.flatnonzero(occ.state[int(55.5 / g.voxel_m), int(50 / g.voxel_m)] == OCCUPIED)[0]
    wall = (55.5, 50.0, (iz + 0.5) * g.voxel_m)  # a voxel of the wall face
    assert state_at((65.0, 50.0, 40.0)) == UNKNOWN and state_at(wall) == OCCUPIED  # above the wall hits
    # a path sampled far apart (two points 30 m apart) frees every voxel between them
    occ.mark_visited(np.array([[65.0, 20.0, 40.0], [65.0, 50.0, 40.0]]))
    for y in np.arange(20.0, 50.0, 1.0):
        assert state_at((65.0, y, 40.0)) == FREE
    assert state_at((65.0, 50.0, 44.0)) == UNKNOWN  # only where the centre passed
    occ.mark_visited(np.array([wall]))
    assert state_at(wall) == OCCUPIED  # occupied wins (rule 3)


def test_accepted_segments_in_a_dense_tile_never_crash():
    from uram_sim.bench.flight_checks import safety

    figures = safety(segments=100, seed=1)
    assert figures["built_fraction"] > 0.45  # dense
    assert figures["accepted"] == 100 and figures["crashed"] == 0
