"""The flight-and-perception checks of the flight issue, as functions that return figures.

``scripts/flight_figures.py`` prints them; ``tests/test_flight.py`` and
``tests/test_perception.py`` assert their thresholds on the same functions.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from uram_sim.city import City, GridSpec, ProceduralCityConfig, generate_city
from uram_sim.city.raster import rasterize_city
from uram_sim.city.sionna_scenes import import_sionna_scene
from uram_sim.city.tiling import tile_city
from uram_sim.mapping.heightmap import HeightMapFusion
from uram_sim.mapping.occupancy import OccupancyMap, VoxelGrid
from uram_sim.sim.camera import GLDepthCamera, RayCastDepthCamera
from uram_sim.sim.flight import DroneSim, Outcome, boustrophedon, distance_to_segment
from uram_sim.sim.scene import compile_scene


def tracking(seed: int = 7, segments: int = 20) -> dict[str, float]:
    """Random segments of 20–150 m at 10 m/s in an open 400 m scene, then 10 s of hover."""
    scene = compile_scene(City("open", (0, 0, 400, 400), ()))
    sim = DroneSim(scene, camera=False)
    sim.reset((200, 200, 40))
    rng = np.random.default_rng(seed)
    rms, arrival, peak = [], [], 0.0
    while len(rms) < segments:
        a = sim.position_m
        d = rng.normal(size=3)
        d[2] *= 0.3
        b = a + d / np.linalg.norm(d) * rng.uniform(20, 150)
        if not (20 < b[0] < 380 and 20 < b[1] < 380 and 10 < b[2] < 80):
            continue
        r = sim.fly_to(b)
        if r.outcome is not Outcome.ARRIVED:
            raise RuntimeError(f"segment {len(rms)} did not arrive: {r.outcome.value}")
        rms.append(float(np.sqrt(np.mean(distance_to_segment(r.trajectory.pos_m, a, b) ** 2))))
        arrival.append(float(np.linalg.norm(r.trajectory.pos_m[-1] - b)))
        peak = max(peak, float(np.linalg.norm(r.trajectory.vel_mps, axis=1).max()))
    start = sim.position_m
    drift = float(np.linalg.norm(sim.hover(10.0).trajectory.pos_m - start, axis=1).max())
    return {
        "segments": segments,
        "rms_mean_m": float(np.mean(rms)),
        "rms_max_m": max(rms),
        "arrival_max_m": max(arrival),
        "peak_speed_mps": peak,
        "hover_drift_10s_m": drift,
    }


def survey_frames(sim: DroneSim, altitude: float, spacing: float = 40.0) -> list:
    """The depth frames of a lawnmower survey of the scene at ``altitude`` [m]."""
    route = boustrophedon(sim.scene.city.extent_m, altitude, spacing)
    sim.reset(route[0])
    r = sim.fly_waypoints(route[1:])
    if r.outcome is not Outcome.ARRIVED:
        raise RuntimeError(f"survey did not arrive: {r.outcome.value}")
    return r.frames


def perception() -> dict[str, float]:
    """Height-map fusion from a survey of downtown-3 against the cuboid raster; GL vs ray-cast depth."""
    scene = compile_scene(generate_city(ProceduralCityConfig(style="downtown", seed=3)))
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    frames = survey_frames(sim, max(b.height_m for b in scene.city.buildings) + 15)
    grid = GridSpec()
    fusion = HeightMapFusion(grid)
    fusion.fuse_all(frames)
    truth = rasterize_city(scene.boxes, grid)
    interior = (ndimage.maximum_filter(truth.height_m, 3) - ndimage.minimum_filter(truth.height_m, 3)) < 1e-6
    cells = fusion.observed & interior
    within = float((np.abs(fusion.height_m - truth.height_m)[cells] <= 0.5).mean())
    gl = GLDepthCamera(scene, scene.config.camera)
    diffs = []
    try:
        for p in [(100, 100, 60), (40, 60, 35), (150, 150, 80), (60, 150, 45)]:
            sim.reset(p)
            a, b = gl.capture(sim.data, 0.0), sim.camera.capture(sim.data, 0.0)
            ok = np.isfinite(a.depth_m) & np.isfinite(b.depth_m)
            diffs.append(np.abs(a.depth_m - b.depth_m)[ok])
    finally:
        gl.close()
    d = np.concatenate(diffs)
    return {
        "observed_fraction": float(fusion.observed.mean()),
        "interior_observed_cells": int(cells.sum()),
        "height_within_0.5m": within,
        "gl_vs_raycast_median_cm": float(np.median(d) * 100),
        "gl_vs_raycast_p99_cm": float(np.percentile(d, 99) * 100),
    }


def safety(segments: int = 100, seed: int = 1) -> dict[str, float]:
    """Fly ``segments`` random segments the occupancy check accepts in the dense Munich tile r02_c03."""
    munich, _ = import_sionna_scene("munich")
    tile = next(t for t in tile_city(munich).tiles if t.name == "munich_r02_c03")
    scene = compile_scene(tile)
    sim = DroneSim(scene, camera=RayCastDepthCamera(scene, scene.config.camera))
    occ = OccupancyMap(VoxelGrid.covering(tile.extent_m, 120.0))
    occ.fuse_all(survey_frames(sim, max(b.height_m for b in tile.buildings) + 15), range_m=150)
    rng = np.random.default_rng(seed)
    tried = accepted = crashed = 0
    while accepted < segments:
        a = np.array([rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(10, 40)])
        d = rng.normal(size=3)
        d[2] *= 0.2
        b = a + d / np.linalg.norm(d) * rng.uniform(20, 100)
        tried += 1
        if not occ.segment_is_free(a, b, margin_m=1.5):
            continue
        accepted += 1
        sim.reset(a)
        crashed += sim.fly_to(b).outcome is not Outcome.ARRIVED
    built = sum(b.area_m2 for b in tile.buildings) / tile.area_m2
    return {
        "tile": tile.name,
        "built_fraction": built,
        "tried": tried,
        "accepted": accepted,
        "crashed": crashed,
    }
