"""One closed-loop episode to a Rerun recording (``.rrd``), written atomically.

Entities (world frame: local ENU metres):

- ``world/city/<building>``: the cuboid meshes (static), ``world/ground``;
- ``world/drone``: its pose over ``sim_time``; ``world/trajectory``: the path flown so far;
- ``world/measurements``: scanner samples as points coloured by path gain;
- ``world/candidates`` and ``world/chosen``: the step's candidates and the chosen waypoint;
- ``maps/truth/z<h>``, ``maps/mean/z<h>``, ``maps/uncertainty/z<h>``: per-layer images per step;
- ``metrics/sigma``, ``metrics/rmse``, ``metrics/budget_left_m``: scalars per step.

Open it with ``rerun FILE.rrd``; ``rerun rrd verify FILE.rrd`` checks it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps

from uram_sim.city.grid import GridSpec
from uram_sim.city.mesh import city_meshes
from uram_sim.city.model import City
from uram_sim.envs.rollout import EpisodeResult
from uram_sim.fileio import atomic_path
from uram_sim.viz.episode import uncertainty_scale


def _colorize(values: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    return (colormaps[cmap](scaled)[..., :3] * 255).astype(np.uint8)


def _image(layer: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    # rows of the grid go south → north; an image's first row is its top, so flip
    return _colorize(layer[::-1], lo, hi, cmap)


def write_episode_recording(
    city: City, result: EpisodeResult, truth: np.ndarray, grid: GridSpec, path: str | os.PathLike[str]
) -> Path:
    """Log an episode flown with ``keep_history=True`` to ``path`` (an ``.rrd``).

    Raises:
        ValueError: the episode has no history.
    """
    import rerun as rr

    if not result.history or result.start_mean is None or result.start_uncertainty is None:
        raise ValueError("the episode has no history to record; run it with run_episode(..., keep_history=True)")
    out = Path(path)
    u_max = uncertainty_scale(result.start_uncertainty)
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream("uram-sim", recording_id=f"{result.scene}-{result.planner}-{result.seed}")
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for name, mesh in city_meshes(city).items():
            rec.log(
                f"world/city/{name}",
                rr.Mesh3D(
                    vertex_positions=np.asarray(mesh.vertices, np.float32),
                    triangle_indices=np.asarray(mesh.faces, np.uint32),
                    vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
                    albedo_factor=[150, 150, 160, 255] if name != "ground" else [90, 110, 90, 255],
                ),
                static=True,
            )
        for k, z in enumerate(grid.layer_heights_m):
            rec.log(f"maps/truth/z{z:g}", rr.Image(_image(truth[k], 0, 1, "viridis")), static=True)

        def log_maps(mean: np.ndarray, unc: np.ndarray) -> None:
            for k, z in enumerate(grid.layer_heights_m):
                rec.log(f"maps/mean/z{z:g}", rr.Image(_image(mean[k], 0, 1, "viridis")))
                rec.log(f"maps/uncertainty/z{z:g}", rr.Image(_image(unc[k], 0, u_max, "magma")))

        rec.set_time("step", sequence=0)
        rec.set_time("sim_time", duration=0.0)
        rec.log("world/drone", rr.Transform3D(translation=result.start_m))
        rec.log("world/drone/body", rr.Boxes3D(half_sizes=[[0.3, 0.3, 0.08]], colors=[[230, 60, 60]]), static=True)
        log_maps(result.start_mean, result.start_uncertainty)
        rec.log("metrics/sigma", rr.Scalars(result.sigma_per_step[0]))
        rec.log("metrics/rmse", rr.Scalars(result.rmse_per_step[0]))
        rec.log("metrics/budget_left_m", rr.Scalars(result.budget_km * 1000.0))
        path_so_far = [np.asarray(result.start_m, float)[None]]
        all_pos, all_gain = np.zeros((0, 3)), np.zeros(0)
        for step in result.history:
            t0 = float(step.trajectory.t_s[0]) if len(step.trajectory) else 0.0
            rec.set_time("step", sequence=step.step - 1)
            rec.set_time("sim_time", duration=t0)
            rec.log("world/candidates", rr.Points3D(step.candidates_m[step.valid], radii=0.8, colors=[[0, 200, 255]]))
            rec.log(
                "world/chosen", rr.Points3D(step.candidates_m[step.chosen][None], radii=1.6, colors=[[255, 40, 40]])
            )
            traj = step.trajectory
            for i in range(0, len(traj), 5):  # the pose at 10 Hz of the recorded 50 Hz
                rec.set_time("sim_time", duration=float(traj.t_s[i]))
                w, x, y, z = traj.quat_wxyz[i]
                rec.log(
                    "world/drone",
                    rr.Transform3D(translation=traj.pos_m[i], quaternion=rr.Quaternion(xyzw=[x, y, z, w])),
                )
            if len(traj):
                rec.set_time("sim_time", duration=float(traj.t_s[-1]))
                path_so_far.append(traj.pos_m)
            rec.log("world/trajectory", rr.LineStrips3D([np.vstack(path_so_far)], radii=0.3, colors=[[30, 220, 255]]))
            all_pos = np.vstack([all_pos, step.sample_position_m])
            all_gain = np.concatenate([all_gain, step.sample_gain_db])
            if len(all_gain):
                finite = np.isfinite(all_gain)
                colors = _colorize(np.where(finite, all_gain, -150.0), -150.0, -40.0, "viridis")
                rec.log("world/measurements", rr.Points3D(all_pos, radii=0.5, colors=colors))
            rec.set_time("step", sequence=step.step)
            log_maps(step.mean, step.uncertainty)
            rec.log("metrics/sigma", rr.Scalars(step.sigma))
            rec.log("metrics/rmse", rr.Scalars(step.rmse))
            rec.log("metrics/budget_left_m", rr.Scalars(step.budget_left_m))
        rec.flush()
        rec.disconnect()
    return out
