"""MP4 of a flight: the chase camera with the flown path and the depth image inset.

The video is rendered after the flight by replaying the recorded trajectory, so the
flight loop itself never pays for RGB rendering.
"""

from __future__ import annotations

import os
from pathlib import Path

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import itertools

import mujoco
import numpy as np
from matplotlib import colormaps

from uram_sim.fileio import atomic_path
from uram_sim.sim.camera import DepthFrame
from uram_sim.sim.flight import Trajectory
from uram_sim.sim.scene import CHASE_CAMERA, SimScene


def colorize_depth(depth_m: np.ndarray, max_m: float | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 picture of a depth image (near bright, far dark, no return black)."""
    finite = np.isfinite(depth_m)
    top = max_m or (float(np.nanmax(depth_m)) if finite.any() else 1.0)
    scaled = np.clip(np.where(finite, depth_m, top) / max(top, 1e-6), 0, 1)
    rgb = (colormaps["magma"](1.0 - scaled)[..., :3] * 255).astype(np.uint8)
    rgb[~finite] = 0
    return rgb


def _inset(image: np.ndarray, picture: np.ndarray, size: int, margin: int = 10) -> None:
    """Paste ``picture`` (nearest-neighbour scaled to ``size``²) into the top-right corner."""
    h, w = picture.shape[:2]
    rows = np.arange(size) * h // size
    cols = np.arange(size) * w // size
    scaled = picture[rows][:, cols]
    image[margin - 2 : margin + size + 2, -margin - size - 2 : -margin + 2] = 255
    image[margin : margin + size, -margin - size : -margin] = scaled


def add_path(scene: mujoco.MjvScene, points: np.ndarray, rgba: tuple[float, ...], width: float) -> None:
    """Append a polyline ``(K, 3)`` [m] to a MuJoCo scene as line geoms (until the scene is full)."""
    for a, b in itertools.pairwise(points):
        if scene.ngeom >= scene.maxgeom:
            return
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            geom,
            mujoco.mjtGeom.mjGEOM_LINE,
            np.zeros(3),
            np.zeros(3),
            np.zeros(9),
            np.asarray(rgba, dtype=np.float32),
        )
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, width, a, b)
        scene.ngeom += 1


def write_flight_video(
    scene: SimScene,
    trajectory: Trajectory,
    frames: list[DepthFrame],
    path: str | os.PathLike[str],
    fps: int = 25,
    size: tuple[int, int] = (480, 640),
    waypoints_m: np.ndarray | None = None,
) -> Path:
    """Render the flight to an MP4 (H.264), written atomically.

    Args:
        scene: The compiled scene the flight ran in.
        trajectory: The flown trajectory.
        frames: The depth frames taken during the flight (the inset shows the latest one).
        path: Output ``.mp4``.
        fps: Frames per second of the video (real time: one second of flight per second).
        size: ``(height, width)`` of the video [pixels] (at most the model's offscreen size).
        waypoints_m: Waypoints to draw as a dashed reference, ``(K, 3)``.
    """
    if len(trajectory) == 0:
        raise ValueError("cannot make a video of an empty trajectory")
    model = scene.model
    data = mujoco.MjData(model)
    height, width = size
    times = np.arange(trajectory.t_s[0], trajectory.t_s[-1] + 1e-9, 1.0 / fps)
    frame_times = np.array([f.time_s for f in frames])
    renderer = mujoco.Renderer(model, height, width)
    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            writer = imageio.get_writer(
                tmp,
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=16,
                ffmpeg_log_level="error",
            )
            try:
                for t in times:
                    i = int(np.clip(np.searchsorted(trajectory.t_s, t), 0, len(trajectory) - 1))
                    data.qpos[0:3] = trajectory.pos_m[i]
                    data.qpos[3:7] = trajectory.quat_wxyz[i]
                    mujoco.mj_forward(model, data)
                    renderer.update_scene(data, camera=CHASE_CAMERA)
                    if waypoints_m is not None and len(waypoints_m) > 1:
                        add_path(renderer.scene, np.asarray(waypoints_m, float), (1.0, 1.0, 1.0, 0.6), 2.0)
                    add_path(renderer.scene, trajectory.pos_m[: i + 1 : 5], (0.1, 0.9, 1.0, 1.0), 4.0)
                    image = renderer.render().copy()
                    k = int(np.searchsorted(frame_times, t, side="right")) - 1
                    if k >= 0:
                        _inset(image, colorize_depth(frames[k].depth_m), size=min(height, width) // 3)
                    writer.append_data(image)
            finally:
                writer.close()
    finally:
        renderer.close()
    return out
