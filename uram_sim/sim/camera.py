"""The drone's depth camera: two backends that give the same metric z-depth.

``GLDepthCamera`` renders with MuJoCo's off-screen ``Renderer`` (EGL or OSMesa, chosen by
``MUJOCO_GL`` before ``mujoco`` is first imported; uram-sim sets ``egl`` if it is unset).
``RayCastDepthCamera`` casts one ray per pixel with ``mj_multiRay`` and needs no GL.
Both return z-depth along the optical axis [m], NaN where nothing is within range.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass

import mujoco
import mujoco.gl_context
import numpy as np

from uram_sim.sim.scene import COLLISION_GROUP, VISUAL_GROUP, DepthCameraConfig, SimScene

GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
}


@dataclass(frozen=True)
class DepthFrame:
    """One depth image and the camera pose it was taken from.

    Attributes:
        depth_m: ``(H, W)`` z-depth along the optical axis [m]; NaN = no return within range.
            Row 0 is the top of the image.
        position_m: Camera position in the world [m] (3,).
        rotation: Camera-to-world rotation (3, 3); columns are the camera's x (right),
            y (up) and z (backwards) axes.
        fov_deg: Vertical field of view [deg].
        time_s: Simulation time of the frame [s].
    """

    depth_m: np.ndarray
    position_m: np.ndarray
    rotation: np.ndarray
    fov_deg: float
    time_s: float

    def ray_directions(self) -> np.ndarray:
        """``(H, W, 3)`` camera-frame pixel directions scaled to unit z-depth (z = −1)."""
        return pixel_directions(self.depth_m.shape, self.fov_deg)

    def points_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World points [m] of the pixels with a return, ``(N, 3)``, and their ``(N,)`` flat pixel indices."""
        dirs = self.ray_directions().reshape(-1, 3)
        depth = self.depth_m.reshape(-1)
        valid = np.flatnonzero(np.isfinite(depth))
        pts_cam = dirs[valid] * depth[valid, None]
        return self.position_m + pts_cam @ self.rotation.T, valid


def pixel_directions(shape: tuple[int, int], fov_deg: float) -> np.ndarray:
    """Camera-frame directions through pixel centres with z = −1 (so ray length = z-depth), ``(H, W, 3)``."""
    h, w = shape
    tan_y = math.tan(math.radians(fov_deg) / 2)
    tan_x = tan_y * w / h
    u = (2 * (np.arange(w) + 0.5) / w - 1) * tan_x
    v = (1 - 2 * (np.arange(h) + 0.5) / h) * tan_y
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, -np.ones_like(uu)], axis=-1)


class DepthCamera:
    """Common interface: ``capture(data, time_s) -> DepthFrame`` and ``close()``."""

    name = "base"

    def __init__(self, scene: SimScene, config: DepthCameraConfig) -> None:
        self.scene = scene
        self.config = config

    def _pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        cid = self.scene.depth_camera_id
        return data.cam_xpos[cid].copy(), data.cam_xmat[cid].reshape(3, 3).copy()

    def capture(self, data: mujoco.MjData, time_s: float) -> DepthFrame:
        raise NotImplementedError

    def close(self) -> None:
        """Release resources (GL context); safe to call twice."""

    def __enter__(self) -> DepthCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RayCastDepthCamera(DepthCamera):
    """Depth by ray casting against the city and ground (``mj_multiRay``; no GL needed)."""

    name = "raycast"

    def __init__(self, scene: SimScene, config: DepthCameraConfig) -> None:
        super().__init__(scene, config)
        self._dirs_cam = pixel_directions(config.resolution, config.fov_deg).reshape(-1, 3)
        n = self._dirs_cam.shape[0]
        self._vec = np.empty(3 * n)
        self._geomid = np.empty(n, dtype=np.int32)
        self._dist = np.empty(n)
        self._groups = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # the city and ground only

    def capture(self, data: mujoco.MjData, time_s: float) -> DepthFrame:
        pos, rot = self._pose(data)
        np.matmul(self._dirs_cam, rot.T, out=self._vec.reshape(-1, 3))
        mujoco.mj_multiRay(
            self.scene.model,
            data,
            pos,
            self._vec,
            self._groups,
            1,
            self.scene.drone_body_id,
            self._geomid,
            self._dist,
            None,
            self._dist.size,
            self.config.range_m,
        )
        depth = self._dist.astype(np.float32).reshape(self.config.resolution)
        depth[(depth < 0) | (depth > self.config.range_m)] = np.nan
        return DepthFrame(depth, pos, rot, self.config.fov_deg, time_s)


class GLDepthCamera(DepthCamera):
    """Depth rendered by MuJoCo's off-screen ``Renderer`` (EGL or OSMesa)."""

    name = "gl"

    def __init__(self, scene: SimScene, config: DepthCameraConfig) -> None:
        super().__init__(scene, config)
        h, w = config.resolution
        backend = os.environ.get("MUJOCO_GL", "")
        loaded = mujoco.gl_context.GLContext.__module__.rsplit(".", 1)[-1]  # what mujoco picked at import
        if backend and loaded != backend.lower():
            raise RuntimeError(
                f"mujoco was imported before MUJOCO_GL={backend} was set and uses {loaded}; set MUJOCO_GL in "
                "the environment, or import uram_sim.sim before mujoco, or use backend='raycast'"
            )
        try:
            self._renderer = mujoco.Renderer(scene.model, h, w)
        except Exception as err:  # the GL stack raises many kinds of errors
            hint = GL_PACKAGES.get(backend.lower())
            fix = (
                f"install the Debian packages {hint} (make setup does, as root)"
                if hint
                else "set MUJOCO_GL=egl (libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0) or "
                "MUJOCO_GL=osmesa (libosmesa6) before mujoco is imported"
            )
            raise RuntimeError(
                f"GL depth rendering is unavailable with MUJOCO_GL={backend or '<unset>'} "
                f"({type(err).__name__}: {err}); {fix}, or use backend='raycast'"
            ) from err
        self._renderer.enable_depth_rendering()
        self._option = mujoco.MjvOption()
        self._option.geomgroup[VISUAL_GROUP] = 0  # the drone does not see itself
        self._option.geomgroup[COLLISION_GROUP] = 0

    def capture(self, data: mujoco.MjData, time_s: float) -> DepthFrame:
        pos, rot = self._pose(data)
        self._renderer.update_scene(data, camera=self.scene.depth_camera_id, scene_option=self._option)
        depth = np.asarray(self._renderer.render(), dtype=np.float32).copy()
        depth[depth > self.config.range_m] = np.nan
        return DepthFrame(depth, pos, rot, self.config.fov_deg, time_s)

    def close(self) -> None:
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None


RAYCAST_MAX_PIXELS = 96 * 96  # below this ray casting is the faster backend (uram-sim bench sim)


def make_depth_camera(scene: SimScene, config: DepthCameraConfig | None = None) -> DepthCamera:
    """The depth camera ``config.backend`` names.

    ``"auto"`` takes the faster backend for the resolution — ray casting up to 96 × 96
    pixels, GL above (falling back to ray casting, with a warning, if GL cannot start).

    Raises:
        RuntimeError: ``backend="gl"`` and GL cannot start; the message names the missing
            package or the ``MUJOCO_GL`` value to set.
    """
    cfg = config or scene.config.camera
    h, w = cfg.resolution
    if cfg.backend == "raycast" or (cfg.backend == "auto" and h * w <= RAYCAST_MAX_PIXELS):
        return RayCastDepthCamera(scene, cfg)
    try:
        return GLDepthCamera(scene, cfg)
    except RuntimeError as err:
        if cfg.backend == "gl":
            raise
        warnings.warn(f"{err}. Falling back to ray-cast depth.", RuntimeWarning, stacklevel=2)
        return RayCastDepthCamera(scene, cfg)
