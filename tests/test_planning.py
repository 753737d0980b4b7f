"""Stage II candidates (the dynamic PRM) and the non-learned planners."""

import numpy as np
import pytest
from shapely.geometry import box

from uram_sim.city import Building, City, GridSpec
from uram_sim.mapping.occupancy import OccupancyMap, VoxelGrid
from uram_sim.planning.planners import PlannerInput, make_planner
from uram_sim.planning.prm import PRMConfig, sample_candidates, way_back
from uram_sim.sim.camera import RayCastDepthCamera
from uram_sim.sim.flight import DroneSim
from uram_sim.sim.scene import compile_scene


@pytest.fixture(scope="module")
def seen_tower():
    city = City("tower", (0, 0, 200, 200), (Building("tower", box(90, 90, 110, 110), height_m=60.0),))
    scene = compile_scene(city)
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    frames = []
    for p in [(50, 50, 40), (150, 50, 40), (150, 150, 40), (50, 150, 40), (100, 40, 40), (50, 100, 40)]:
        sim.reset(p)
        frames.append(sim.camera.capture(sim.data, 0.0))
    occ = OccupancyMap(VoxelGrid.covering(city.extent_m, 80.0))
    occ.fuse_all(frames, range_m=150)
    return city, occ


def test_candidates_are_in_the_ball_the_band_and_known_free_space(seen_tower):
    city, occ = seen_tower
    cfg = PRMConfig(candidates=16, radius_m=50.0, altitude_band_m=(10.0, 40.0))
    pos = np.array([60.0, 100.0, 25.0])
    c = sample_candidates(pos, occ, city.extent_m, cfg, np.random.default_rng(0))
    assert c.points_m.shape == (16, 3) and c.valid.sum() >= 8
    p = c.points_m[c.valid]
    d = np.linalg.norm(p - pos, axis=1)
    assert (d <= 50 + 1e-9).all() and (d >= 5).all()
    assert ((p[:, 2] >= 10) & (p[:, 2] <= 40)).all()
    assert occ.segments_are_free(np.broadcast_to(pos, p.shape), p, 1.5).all()
    # none of them crosses the tower
    tower = box(90 - 1.5, 90 - 1.5, 110 + 1.5, 110 + 1.5)
    from shapely.geometry import LineString

    assert not any(LineString([pos[:2], q[:2]]).intersects(tower) for q in p)
    again = sample_candidates(pos, occ, city.extent_m, cfg, np.random.default_rng(0))
    assert np.array_equal(again.points_m, c.points_m)


def test_rows_that_cannot_be_filled_are_invalid():
    occ = OccupancyMap(VoxelGrid.covering((0, 0, 100, 100), 60.0))  # nothing seen: nothing is free
    c = sample_candidates(np.array([50.0, 50.0, 20.0]), occ, (0, 0, 100, 100), PRMConfig(), np.random.default_rng(0))
    assert not c.valid.any() and np.allclose(c.points_m, [50, 50, 20])


def _state(valid=None, u=None):
    grid = GridSpec(cell_m=10.0, shape=(10, 10), layer_heights_m=(10.0, 30.0))
    pos = np.array([50.0, 50.0, 20.0])
    cands = np.array([[80.0, 50.0, 20.0], [20.0, 50.0, 20.0], [50.0, 90.0, 20.0], [50.0, 55.0, 20.0]])
    u = np.zeros((2, 10, 10)) if u is None else u
    return PlannerInput(pos, cands, np.ones(4, bool) if valid is None else valid, np.zeros((2, 10, 10)), u, grid, 500.0)


def test_planners_never_choose_invalid_candidates():
    valid = np.array([False, True, False, True])
    for name in ("random", "greedy", "lawnmower"):
        planner = make_planner(name)
        planner.reset(1)
        for _ in range(10):
            assert valid[planner.choose(_state(valid))]
    with pytest.raises(ValueError, match="no valid candidate"):
        make_planner("greedy").choose(_state(np.zeros(4, bool)))
    with pytest.raises(KeyError, match="no planner named"):
        make_planner("teleport")


def test_greedy_goes_for_uncertainty_per_metre():
    u = np.zeros((2, 10, 10))
    u[:, 5, 0:3] = 1.0  # west of the drone (x 0..30 m, y ~55 m)
    assert make_planner("greedy").choose(_state(u=u)) == 1


def test_lawnmower_follows_its_lanes():
    planner = make_planner("lawnmower", spacing_m=20.0, altitude_m=20.0)
    planner.reset(0)
    first = planner.choose(_state())
    assert first in (1, 3)  # towards the lane end nearest (10, 50) or the west


def test_surrogate_removes_uncertainty_along_the_path():
    from uram_sim.planning.search import Surrogate, _densify

    grid = GridSpec(cell_m=10.0, shape=(10, 12), layer_heights_m=(10.0, 30.0))
    s = Surrogate()
    x, y = grid.cell_centers()
    cells = np.column_stack(
        [np.tile(x.ravel(), 2), np.tile(y.ravel(), 2), np.repeat(grid.layer_heights_m, x.size)]
    )  # layer-major, as the uncertainty is flattened
    u = np.ones(len(cells))
    after = s.apply(u, grid, np.array([[5.0, 55.0, 10.0], [95.0, 55.0, 10.0]]))
    near = (np.abs(cells[:, 1] - 55) < 1) & (cells[:, 2] == 10) & (cells[:, 0] < 95)
    far = np.abs(cells[:, 1] - 55) > 30
    assert after[near].max() < 0.5 and np.allclose(after[far], 1.0)
    # the box-wise update is the per-cell definition: every cell within 3ℓ (per axis) of a
    # measurement point is scaled by 1 − κ·exp(−d²/2ℓ²)
    rng = np.random.default_rng(0)
    u = rng.random(len(cells))
    path = np.array([[3.0, 7.0, 12.0], [60.0, 80.0, 25.0], [110.0, 20.0, 33.0]])
    expected = u.copy()
    for p in _densify(path, s.spacing_m):
        hit = np.abs(cells - p).max(axis=1) < 3 * s.length_m
        d2 = ((cells[hit] - p) ** 2).sum(axis=1)
        expected[hit] *= 1 - s.strength * np.exp(-d2 / (2 * s.length_m**2))
    np.testing.assert_allclose(s.apply(u, grid, path), expected, rtol=1e-12)


@pytest.mark.parametrize("name", ["cmaes", "mcts"])
def test_search_planners_pick_valid_candidates_towards_uncertainty(name, seen_tower):
    city, occ = seen_tower
    grid = GridSpec(cell_m=10.0, shape=(20, 20), layer_heights_m=(10.0, 30.0))
    pos = np.array([60.0, 60.0, 25.0])
    cands = sample_candidates(pos, occ, city.extent_m, PRMConfig(candidates=12), np.random.default_rng(0))
    u = np.full((2, 20, 20), 0.01)
    u[:, :8, :3] = 1.0  # uncertain strip in the west (x < 30 m, y < 80 m)
    state = PlannerInput(pos, cands.points_m, cands.valid, np.zeros((2, 20, 20)), u, grid, 300.0, occupancy=occ)
    planner = make_planner(name)
    planner.reset(0)
    a = planner.choose(state)
    assert cands.valid[a]
    west = cands.points_m[cands.valid][:, 0].min()
    assert cands.points_m[a, 0] < 60 and cands.points_m[a, 0] <= west + 25  # heads west


def test_rows_the_uniform_draws_miss_are_filled_from_the_known_safe_voxels(seen_tower):
    city, occ = seen_tower
    pos = np.array([60.0, 100.0, 25.0])
    few_draws = {"candidates": 16, "tries_per_candidate": 1}  # 16 uniform draws: many miss
    uniform = sample_candidates(
        pos, occ, city.extent_m, PRMConfig(**few_draws, fill_from_safe_voxels=False), np.random.default_rng(0)
    )
    filled = sample_candidates(pos, occ, city.extent_m, PRMConfig(**few_draws), np.random.default_rng(0))
    assert uniform.valid.sum() < 16 and filled.valid.all()
    # the uniform draws come first, unchanged; the fill obeys the same rules
    n = int(uniform.valid.sum())
    assert np.array_equal(filled.points_m[:n], uniform.points_m[:n])
    p = filled.points_m
    d = np.linalg.norm(p - pos, axis=1)
    assert (d <= 50 + 1e-9).all() and (d >= 5).all() and ((p[:, 2] >= 10) & (p[:, 2] <= 40)).all()
    assert occ.segments_are_free(np.broadcast_to(pos, p.shape), p, 1.5, 4.0).all()
    assert len(np.unique(p.round(6), axis=0)) == 16


def test_the_way_back_passes_where_the_check_from_its_far_end_let_the_drone_leave():
    # free space is a tube around the flown segment, only one voxel wide at the point the
    # drone left from: it could leave (within the escape distance) but not arrive there
    occ = OccupancyMap(VoxelGrid.covering((0, 0, 100, 100), 60.0))
    back, here = np.array([20.0, 51.0, 21.0]), np.array([44.0, 51.0, 21.0])
    offsets = [(dy, dz) for dy in (-4.0, -2.0, 0.0, 2.0, 4.0) for dz in (-4.0, -2.0, 0.0, 2.0, 4.0)]
    for dy, dz in offsets:
        occ.mark_visited(np.array([[back[0] + 3.0, back[1] + dy, back[2] + dz], [60.0, back[1] + dy, back[2] + dz]]))
    occ.mark_visited(np.array([back, back + np.array([4.0, 0.0, 0.0])]))
    cfg = PRMConfig()
    assert occ.segments_are_free(back[None], here[None], cfg.margin_m, cfg.escape_m)[0]  # the way it came
    assert not occ.segments_are_free(here[None], back[None], cfg.margin_m, cfg.escape_m)[0]  # reversed
    c = way_back(here, back, occ, cfg)
    assert c.valid.tolist() == [True] + [False] * (cfg.candidates - 1)
    assert np.array_equal(c.points_m[0], back) and np.allclose(c.points_m[1:], here)
    # a way back through space not known free is not offered
    nothing = way_back(here, back, OccupancyMap(occ.grid), cfg)
    assert not nothing.valid.any()
