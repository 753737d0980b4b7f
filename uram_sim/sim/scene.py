"""City → MuJoCo model: ground, one box geom per cuboid, lights, cameras and the quadrotor.

Buildings go in as box geoms on the world body (MuJoCo collides meshes as convex hulls,
and one static body per building is ~6x slower). The ground is a plane whose render grid
spacing is large (a fine grid slows depth rendering 3-4x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from uram_sim.city.cuboids import Box, CuboidConfig, cuboid_city
from uram_sim.city.model import City
from uram_sim.sim.quadrotor import QuadrotorParams, quadrotor_spec

DEPTH_CAMERA = "depth"
CHASE_CAMERA = "chase"
TOPDOWN_CAMERA = "topdown"
DRONE_BODY = "quadrotor"
BUILDING_GEOM_PREFIX = "building:"
VISUAL_GROUP, COLLISION_GROUP = 2, 3  # the drone's geoms; the city is in group 0


@dataclass(frozen=True)
class DepthCameraConfig:
    """The drone's off-screen depth camera (gimbal-stabilised: it does not tilt with the drone).

    Attributes:
        pitch_deg: Angle of the optical axis below the horizon [deg]; 90 is nadir (the paper's).
        fov_deg: Aperture ψ_cam, the vertical field of view [deg].
        resolution: ``(height, width)`` [pixels].
        range_m: Depth beyond this is "no return" [m].
        rate_hz: Frames per second of simulated time while flying [Hz].
        backend: ``"auto"``, ``"gl"`` (MuJoCo ``Renderer``) or ``"raycast"`` (``mj_multiRay``).
        min_move_m: A frame is taken only once the drone has moved this far since the last
            one (and no faster than ``rate_hz``): the view has to change to be worth a frame [m].
    """

    pitch_deg: float = 90.0
    fov_deg: float = 90.0
    resolution: tuple[int, int] = (64, 64)
    range_m: float = 150.0
    rate_hz: float = 5.0
    backend: str = "auto"
    min_move_m: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.fov_deg < 170:
            raise ValueError(f"fov_deg must be in (0, 170) degrees, got {self.fov_deg!r}")
        if not 0 <= self.pitch_deg <= 90:
            raise ValueError(f"pitch_deg must be in [0, 90] degrees below the horizon, got {self.pitch_deg!r}")
        h, w = self.resolution
        if h < 2 or w < 2:
            raise ValueError(f"resolution must be at least (2, 2) pixels, got {self.resolution!r}")
        if not self.range_m > 0 or not self.rate_hz > 0:
            raise ValueError(f"range_m and rate_hz must be positive, got {self.range_m!r}, {self.rate_hz!r}")
        if self.backend not in ("auto", "gl", "raycast"):
            raise ValueError(f"backend must be 'auto', 'gl' or 'raycast', got {self.backend!r}")

    def camera_axes(self) -> np.ndarray:
        """``(3, 3)`` rotation whose columns are the camera's x (right), y (up), z (backwards)
        axes in the world frame; the drone's heading is world +x."""
        p = math.radians(self.pitch_deg)
        forward = np.array([math.cos(p), 0.0, -math.sin(p)])
        z = -forward
        x = np.array([0.0, -1.0, 0.0])
        y = np.cross(z, x)
        return np.column_stack([x, y, z])


@dataclass(frozen=True)
class SceneConfig:
    """Settings of :func:`compile_scene`.

    Attributes:
        timestep_s: Physics step [s]. 5 ms is two steps per control period at 100 Hz and a
            fifth of the motors' 25 ms lag. Against 2 ms it tracked the flight checks' 20
            random segments as closely (cross-track RMS 0.0159 against 0.0160 m, worst
            arrival 6 against 11 mm) in two thirds of the time.
        ground_margin_m: The ground plane extends this far beyond the city [m].
        ceiling_m: Top of the flyable space, used for depth range and camera clipping [m].
        chase_offset_m: Chase camera position relative to the drone, in the world frame [m].
        cuboids: Settings of the cuboid approximation of the buildings.
        camera: The depth camera.
    """

    timestep_s: float = 0.005
    ground_margin_m: float = 100.0
    ceiling_m: float = 150.0
    chase_offset_m: tuple[float, float, float] = (-5.0, -5.0, 3.0)
    cuboids: CuboidConfig = field(default_factory=CuboidConfig)
    camera: DepthCameraConfig = field(default_factory=DepthCameraConfig)


@dataclass
class SimScene:
    """A compiled scene and the ids the simulator needs."""

    model: mujoco.MjModel
    city: City
    params: QuadrotorParams
    boxes: tuple[Box, ...]
    drone_body_id: int
    depth_camera_id: int
    building_geom_ids: np.ndarray
    config: SceneConfig

    def geom_building_id(self, geom_id: int) -> str | None:
        """The building id of a city geom, or ``None`` for the ground and the drone."""
        name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or ""
        return name[len(BUILDING_GEOM_PREFIX) :].rsplit("/", 1)[0] if name.startswith(BUILDING_GEOM_PREFIX) else None


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _rotation_quat(rot: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).ravel())
    return q.tolist()


def compile_scene(city: City, params: QuadrotorParams | None = None, config: SceneConfig | None = None) -> SimScene:
    """Compile ``city`` and the quadrotor into a MuJoCo model.

    Args:
        city: The city (its buildings enter as their cuboid boxes).
        params: Quadrotor parameters; defaults if ``None``.
        config: Scene settings; defaults if ``None``.
    """
    params = params or QuadrotorParams()
    cfg = config or SceneConfig()
    spec = quadrotor_spec(params)
    spec.option.timestep = cfg.timestep_s
    x0, y0, x1, y1 = city.extent_m
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_w, half_h = (x1 - x0) / 2 + cfg.ground_margin_m, (y1 - y0) / 2 + cfg.ground_margin_m
    diag = math.hypot(2 * half_w, 2 * half_h)
    world = spec.worldbody

    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.7, 0.9],
        rgb2=[0.95, 0.97, 1.0],
        width=256,
        height=256,
    )
    spec.add_material(name="ground", rgba=[0.55, 0.58, 0.52, 1])
    spec.add_material(name="building", rgba=[0.78, 0.76, 0.72, 1])
    world.add_geom(
        name="ground",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[half_w, half_h, 20.0],
        pos=[cx, cy, 0],
        material="ground",
    )
    cub = cuboid_city(city, cfg.cuboids)
    counts: dict[str, int] = {}
    for box in cub.boxes:
        k = counts.get(box.building_id, 0)
        counts[box.building_id] = k + 1
        world.add_geom(
            name=f"{BUILDING_GEOM_PREFIX}{box.building_id}/{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(box.half_size_m),
            pos=list(box.center_m),
            quat=_yaw_quat(box.yaw_rad),
            material="building",
        )
    world.add_light(
        name="sun",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[cx, cy, 300],
        dir=[0.3, 0.2, -1],
        castshadow=0,
        diffuse=[0.8, 0.8, 0.8],
    )
    world.add_light(
        name="fill",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[cx, cy, 300],
        dir=[-0.3, -0.2, -1],
        castshadow=0,
        diffuse=[0.3, 0.3, 0.3],
    )
    top_height = 0.5 * max(x1 - x0, y1 - y0) / math.tan(math.radians(30)) + 60
    world.add_camera(name=TOPDOWN_CAMERA, pos=[cx, cy, top_height], fovy=60.0)
    body = spec.body(DRONE_BODY)
    ox, oy, oz = cfg.chase_offset_m
    look = -np.array([ox, oy, oz]) / math.hypot(ox, oy, oz)
    right = np.cross(look, [0, 0, 1])
    right /= np.linalg.norm(right)
    up = np.cross(right, look)
    body.add_camera(
        name=CHASE_CAMERA,
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
        pos=[ox, oy, oz],
        quat=_rotation_quat(np.column_stack([right, up, -look])),
        fovy=60.0,
    )
    cam = cfg.camera
    body.add_camera(
        name=DEPTH_CAMERA,
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACK,
        pos=[0, 0, -0.06],
        quat=_rotation_quat(cam.camera_axes()),
        fovy=cam.fov_deg,
    )
    # depth precision and clipping: znear/zfar are fractions of the model extent
    spec.stat.extent = diag
    spec.stat.center = [cx, cy, 0]
    spec.visual.map.znear = 0.05 / diag
    spec.visual.map.zfar = max(cam.range_m, cfg.ceiling_m + diag) * 1.5 / diag
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth = max(640, cam.resolution[1])
    spec.visual.global_.offheight = max(480, cam.resolution[0])
    model = spec.compile()
    geom_ids = np.array(
        [
            i
            for i in range(model.ngeom)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith(BUILDING_GEOM_PREFIX)
        ],
        dtype=np.int32,
    )
    return SimScene(
        model=model,
        city=city,
        params=params,
        boxes=cub.boxes,
        drone_body_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, DRONE_BODY),
        depth_camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, DEPTH_CAMERA),
        building_geom_ids=geom_ids,
        config=cfg,
    )
