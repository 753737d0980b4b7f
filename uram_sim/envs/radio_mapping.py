"""The active radio-mapping environment (paper §II and §IV)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from uram_sim.city.cityfile import load_city
from uram_sim.city.grid import GridSpec
from uram_sim.mapping.heightmap import HeightMapFusion
from uram_sim.mapping.measurements import rasterize_measurements
from uram_sim.mapping.occupancy import OccupancyMap, VoxelGrid
from uram_sim.mapping.surfaces import frame_surfaces
from uram_sim.planning.planners import PlannerInput
from uram_sim.planning.prm import PRMConfig, sample_candidates, way_back
from uram_sim.radio.dataset import dataset_dir, load_manifest, start_position
from uram_sim.radio.field import CLIP_DB, grid_from_doc, load_shard, normalize_gain_db, valid_cells
from uram_sim.radio.scanner import Measurements, ScannerConfig, SpectrumScanner
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import make_reconstructor
from uram_sim.sim.camera import make_depth_camera
from uram_sim.sim.flight import DroneSim, Outcome, TrackerConfig, Trajectory
from uram_sim.sim.scene import DepthCameraConfig, SceneConfig, compile_scene

# the SeedSequence key that separates the reconstructor's seed from the episode's own draws
RECONSTRUCTOR_STREAM = 0x7EC0


@dataclass(frozen=True)
class RadioMappingConfig:
    """Settings of :class:`RadioMappingEnv`.

    Attributes:
        dataset: Dataset name or folder.
        split: Scenes episodes are drawn from (``"rl"`` for policy training, ``"eval"`` for
            the closed-loop episodes of the manifest, ``"train"``).
        budget_km: Travel budget of an episode [km] (paper: 1, 2, 4).
        candidates: m, candidates per decision step.
        radius_m: R, the kinematic radius of the dynamic PRM [m].
        altitude_band_m: Where candidates may lie [m].
        speed_mps: Cruise speed [m/s].
        flight_mode: ``"mujoco"`` (the quadrotor flies each segment under its controller) or
            ``"kinematic"`` (an ideal straight line at constant speed, for ablations).
        reconstructor: Registered reconstructor name.
        reconstructor_kwargs: Its arguments (``samples`` is S for the Bayesian UNet).
        reward_alpha: α, weight of the relative reduction of Σ while budget remains.
        reward_beta: β, weight of the terminal penalty on Σ (relative to the first Σ).
        crash_penalty: Reward of a step that crashes.
        invalid_action_penalty: Reward of choosing an invalid candidate (the drone stays).
        scanner: The spectrum scanner.
        camera: The depth camera (frames when the view moved ``min_move_m``).
        voxel_m: Occupancy voxel edge [m].
        margin_m: Safety margin of the PRM's segment check [m].
        start_altitude_m: Altitude of start positions drawn for non-eval splits [m].
    """

    dataset: str = "uram-150"
    split: str = "rl"
    budget_km: float = 1.0
    candidates: int = 16
    radius_m: float = 50.0
    altitude_band_m: tuple[float, float] = (10.0, 40.0)
    speed_mps: float = 10.0
    flight_mode: str = "mujoco"
    reconstructor: str = "bayes_unet"
    reconstructor_kwargs: dict[str, Any] = field(default_factory=dict)
    reward_alpha: float = 1.0
    reward_beta: float = 1.0
    crash_penalty: float = 1.0
    invalid_action_penalty: float = 0.1
    scanner: ScannerConfig = field(default_factory=ScannerConfig)
    camera: DepthCameraConfig = field(default_factory=lambda: DepthCameraConfig(rate_hz=5.0, min_move_m=8.0))
    voxel_m: float = 2.0
    margin_m: float = 1.5
    start_altitude_m: float = 20.0

    def __post_init__(self) -> None:
        if self.flight_mode not in ("mujoco", "kinematic"):
            raise ValueError(f"flight_mode must be 'mujoco' or 'kinematic', got {self.flight_mode!r}")
        if not self.budget_km > 0:
            raise ValueError(f"budget_km must be positive, got {self.budget_km!r}")


@dataclass
class _Scene:
    entry: dict[str, Any]
    city: Any
    sim_scene: Any
    valid: np.ndarray
    shard: Any


@lru_cache(maxsize=32)
def _compiled(folder: str, scene_id: str, camera: DepthCameraConfig) -> tuple[Any, Any, np.ndarray]:
    manifest = load_manifest(folder)
    entry = next(s for s in manifest["scenes"] if s["id"] == scene_id)
    city = load_city(f"{folder}/{entry['city']}")
    grid = grid_from_doc(manifest["grid"])
    return city, compile_scene(city, config=scene_config(camera)), valid_cells(city, grid)


def scene_config(camera: DepthCameraConfig) -> SceneConfig:
    """The MuJoCo scene settings the environment flies in (physics step, camera)."""
    return SceneConfig(camera=camera)


class RadioMappingEnv(gym.Env):
    """## Description

    A quadrotor maps the 3D radio field of one transmitter over a 200 m × 200 m city it
    does not know. At every decision step it is offered m candidate waypoints from a
    dynamic probabilistic roadmap (drawn in the known-free space around it), flies to the
    chosen one in MuJoCo, samples the ray-traced field along the path it actually flew,
    fuses what its nadir depth camera saw, and updates its belief (mean and uncertainty)
    with a frozen Stage I reconstructor. The episode ends when the travel budget is spent.

    ## Action Space

    ``Discrete(m)``: the index of a candidate. Invalid candidates are masked
    (``action_masks()``); choosing one costs ``invalid_action_penalty`` and the drone stays.

    ## Observation Space

    ``Dict``:

    - ``uncertainty``: ``(layers, H, W)`` float32, the belief's uncertainty U divided by the
      prior variance 1/12 (so an unknown cell is about 1).
    - ``agent``: ``(4,)``: remaining budget / budget, x / width, y / depth, z / top of the band.
    - ``candidates``: ``(m, 6)``: ``[x, y, z]`` normalised like the agent's position, the
      belief mean P̄ and uncertainty U (normalised like ``uncertainty``) at the candidate, valid.

    ## Rewards

    With Σ_k the summed uncertainty over valid cells after step k: ``α · (Σ_{k−1} − Σ_k) /
    Σ_{k−1}`` while budget remains, and ``−β · Σ_k / Σ_0`` at the step that ends the
    episode, by exhausting the budget or by leaving no valid candidate (paper Eq. reward; so
    ending stuck early never pays). A crash gives ``−crash_penalty`` and ends the episode.
    An action outside ``0..m−1`` raises ``ValueError``.

    ## Episode End

    Terminated when the budget is spent (the last segment is cut at the remaining budget, so
    no episode exceeds it), on a crash, or when no candidate is valid (``info["stuck"]``; a
    step taken then ends the episode where it is). Before ending stuck the drone takes one
    more depth frame where it is and the candidates are drawn again (``info["looks_again"]``
    counts these frames); if that shows it no way on either, the point it came from is its
    one candidate (``info["ways_back"]`` counts these steps). A drawn start whose first view offers no
    valid candidate is drawn again, up to 10 times.

    ## Arguments

    ``gymnasium.make("uram_sim/RadioMapping-v0", config=RadioMappingConfig(...))``; see
    :class:`RadioMappingConfig`. ``reset(options={"episode": "e012"})`` replays a fixed
    closed-loop episode of the manifest (split ``"eval"``).

    ## Version History

    - v0: first version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, config: RadioMappingConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or RadioMappingConfig()
        self.folder = dataset_dir(cfg.dataset)
        self.manifest = load_manifest(self.folder)
        self.grid: GridSpec = grid_from_doc(self.manifest["grid"])
        self.scenes = [s for s in self.manifest["scenes"] if s["split"] == cfg.split and s.get("sha256")]
        if not self.scenes:
            raise ValueError(f"dataset {cfg.dataset!r} has no built scene in split {cfg.split!r}")
        self.episodes = [e for e in self.manifest["episodes"] if any(s["id"] == e["scene"] for s in self.scenes)]
        self.reconstructor = make_reconstructor(cfg.reconstructor, **cfg.reconstructor_kwargs)
        self.prm = PRMConfig(
            candidates=cfg.candidates, radius_m=cfg.radius_m, altitude_band_m=cfg.altitude_band_m, margin_m=cfg.margin_m
        )
        self.tracker = TrackerConfig(max_speed_mps=cfg.speed_mps)
        layers = len(self.grid.layer_heights_m)
        m = cfg.candidates
        self.observation_space = spaces.Dict(
            {
                "uncertainty": spaces.Box(0.0, np.inf, (layers, *self.grid.shape), np.float32),
                "agent": spaces.Box(-np.inf, np.inf, (4,), np.float32),
                "candidates": spaces.Box(-np.inf, np.inf, (m, 6), np.float32),
            }
        )
        self.action_space = spaces.Discrete(m)
        self._sim: DroneSim | None = None
        self.timings: dict[str, float] = dict.fromkeys(("flight", "camera", "scanner", "fusion", "belief", "prm"), 0.0)

    # --- episode life cycle ------------------------------------------------------------

    def _load(self, scene_id: str) -> _Scene:
        city, sim_scene, valid = _compiled(str(self.folder), scene_id, self.config.camera)
        entry = next(s for s in self.scenes if s["id"] == scene_id)
        return _Scene(entry, city, sim_scene, valid, load_shard(self.folder / entry["shard"], entry["sha256"]))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        rng = self.np_random
        reseed = getattr(self.reconstructor, "seed", None)
        if callable(reseed):
            # from the episode's seed without drawing from ``rng``, so the episode's other draws
            # (start, scanner noise, candidates) stay what they were; unseeded resets draw one
            reseed(
                int(np.random.SeedSequence([seed, RECONSTRUCTOR_STREAM]).generate_state(1)[0])
                if seed is not None
                else int(rng.integers(2**31 - 1))
            )
        options = options or {}
        episode_id = options.get("episode")
        if episode_id is not None:
            ep = next((e for e in self.episodes if e["id"] == episode_id), None)
            if ep is None:
                raise ValueError(
                    f"no episode {episode_id!r} among the {len(self.episodes)} closed-loop episodes of split "
                    f"{self.config.split!r} ({self.episodes[0]['id']} to {self.episodes[-1]['id']}); the manifest "
                    "lists them under 'episodes'"
                    if self.episodes
                    else f"no episode {episode_id!r}: split {self.config.split!r} has no fixed closed-loop episodes "
                    "(the manifest's 'episodes' are on the eval split); leave the episode out to draw one from "
                    "the split's scenes, seeded by the reset's seed (the CLI's --seed)"
                )
            scene_id, tx, start = ep["scene"], ep["tx"], np.array(ep["start_m"], float)
        else:
            entry = self.scenes[int(rng.integers(len(self.scenes)))]
            scene_id, tx = entry["id"], int(rng.integers(entry["tx_done"]))
            start = None
        self.scene = self._load(scene_id)
        self.tx, self.episode_id = tx, episode_id
        field = self.scene.shard.field(tx)
        self.truth = normalize_gain_db(field.gain_db).astype(np.float32)
        self.scanner = SpectrumScanner(
            field, self.config.scanner, self.scene.valid, np.random.default_rng(int(rng.integers(2**31 - 1)))
        )
        # a drawn start is drawn again (up to 10 times) where the first view offers no safe candidate
        for _ in range(10 if start is None else 1):
            here = start
            if here is None:
                here = np.array(
                    start_position(self.scene.city, int(rng.integers(2**31 - 1)), self.config.start_altitude_m)
                )
            self._begin_at(here)
            if self.candidates.valid.any():
                break
        self.samples.append(self.scanner.sample(np.array([0.0, 1e-6]), np.stack([here, here])))
        self._update_belief()
        self.sigma0 = self.sigma
        return self._observe(), self._info()

    def _begin_at(self, start: np.ndarray) -> None:
        """Put the drone at ``start`` with an empty map, take its first depth frame and draw candidates."""
        if self._sim is not None:
            self._sim.close()
        sim_scene = self.scene.sim_scene
        self._sim = DroneSim(sim_scene, self.tracker, camera=make_depth_camera(sim_scene, self.config.camera))
        self._sim.reset(start)
        self.heights = HeightMapFusion(self.grid)
        self.occupancy = OccupancyMap(
            VoxelGrid.covering(self.scene.city.extent_m, self.config.altitude_band_m[1] + 40, self.config.voxel_m)
        )
        self.samples: list[Measurements] = []
        self.budget_left_m = self.config.budget_km * 1000.0
        self.flown_m, self.steps, self.crashed = 0.0, 0, False
        self.looks_again = 0  # depth frames taken because the candidates ran out
        self.ways_back = 0  # decision steps whose one candidate was the point the drone came from
        self.came_from_m: np.ndarray | None = None
        self.last_trajectory = Trajectory.empty()
        self.occupancy.mark_visited(start[None])
        self._fuse([self._sim.look()])
        self._new_candidates()

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    # --- one decision step -------------------------------------------------------------

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        a = int(action)
        if not 0 <= a < len(self.candidates.valid):
            raise ValueError(
                f"action {action!r} is not a candidate's index; pick one in 0..{len(self.candidates.valid) - 1}"
            )
        if not self.candidates.valid.any():  # nowhere known to be safe to go: the episode ends here
            return self._observation, self._final_reward(), True, False, self._info(stuck=True)
        if not self.candidates.valid[a]:
            return self._observation, -self.config.invalid_action_penalty, False, False, self._info(invalid_action=True)
        sim = self._sim
        t0, cam0 = time.perf_counter(), sim.camera_seconds
        start = sim.position_m
        target = self.candidates.points_m[a].copy()
        length = float(np.linalg.norm(target - start))
        if length > self.budget_left_m:  # the last segment is cut at the remaining budget
            target = start + (target - start) * (self.budget_left_m / length)
        crash_with = None
        if self.config.flight_mode == "mujoco":
            result = sim.fly_to(target)
            traj, frames, outcome, crash_with = result.trajectory, result.frames, result.outcome, result.crash_with
        else:
            traj, frames, outcome = self._fly_kinematic(start, target)
        t1 = time.perf_counter()
        self.timings["camera"] += sim.camera_seconds - cam0
        self.timings["flight"] += (t1 - t0) - (sim.camera_seconds - cam0)
        traj = _cut(traj, self.budget_left_m)
        self.last_trajectory = traj
        self.came_from_m = start
        flown = traj.distance_m
        self.flown_m += flown
        self.budget_left_m = max(0.0, self.budget_left_m - flown)
        if self.budget_left_m < 1e-6:  # rounding of the cut segment's length
            self.budget_left_m = 0.0
        self.samples.append(self.scanner.sample(traj.t_s, traj.pos_m))
        t2 = time.perf_counter()
        self.occupancy.mark_visited(traj.pos_m)
        self._fuse(frames)
        t3 = time.perf_counter()
        prev = self.sigma
        self._update_belief()
        t4 = time.perf_counter()
        self.timings["fusion"] += t3 - t2
        self.timings["belief"] += t4 - t3
        self.timings["scanner"] += t2 - t1
        self.steps += 1
        if outcome is Outcome.CRASHED:
            self.crashed = True
            return self._observe(), -self.config.crash_penalty, True, False, self._info(crash_with=crash_with)
        exhausted = self.budget_left_m == 0.0
        t5 = time.perf_counter()
        self._new_candidates()
        self.timings["prm"] += time.perf_counter() - t5
        if not exhausted and not self.candidates.valid.any():
            self._look_again()
        if not exhausted and not self.candidates.valid.any():
            self.candidates = way_back(self._sim.position_m, self.came_from_m, self.occupancy, self.prm)
            self.ways_back += int(self.candidates.valid.any())
        stuck = not exhausted and not self.candidates.valid.any()
        if exhausted or stuck:
            reward = self._final_reward()
        else:
            reward = self.config.reward_alpha * (prev - self.sigma) / max(prev, 1e-12)
        return self._observe(), float(reward), bool(exhausted or stuck), False, self._info(stuck=stuck)

    def _final_reward(self) -> float:
        """The paper's terminal term, −β·Σ_K (here relative to Σ_0), on every ending but a crash:
        an episode that ends stuck (no safe candidate) with budget left is charged for what it
        left unknown, as one that spent its budget is, so ending early never pays."""
        return -self.config.reward_beta * self.sigma / max(self.sigma0, 1e-12)

    @property
    def position_m(self) -> np.ndarray:
        """The drone's position [m] (3,)."""
        return self._sim.position_m.copy()

    def planner_input(self) -> PlannerInput:
        """The current state as the non-learned planners see it."""
        return PlannerInput(
            self._sim.position_m,
            self.candidates.points_m.copy(),
            self.candidates.valid.copy(),
            self.belief.mean,
            self.belief.uncertainty,
            self.grid,
            self.budget_left_m,
            occupancy=self.occupancy,
            prm_radius_m=self.config.radius_m,
            altitude_band_m=self.config.altitude_band_m,
            observation=self._observation,
        )

    def action_masks(self) -> np.ndarray:
        """Which candidates may be chosen (for maskable algorithms)."""
        return self.candidates.valid.copy()

    # --- internals ---------------------------------------------------------------------

    def _fly_kinematic(self, start: np.ndarray, target: np.ndarray) -> tuple[Trajectory, list, Outcome]:
        sim = self._sim
        length = float(np.linalg.norm(target - start))
        duration = length / self.config.speed_mps
        t0 = sim.time_s
        n = max(2, math.ceil(duration * self.tracker.record_hz) + 1)
        t = np.linspace(0.0, duration, n)
        pos = start + (target - start) * (t / max(duration, 1e-9))[:, None]
        vel = np.tile((target - start) / max(duration, 1e-9), (n, 1))
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        frames = []
        cam = self.config.camera
        step_m = max(cam.min_move_m, self.config.speed_mps / cam.rate_hz)
        for s in np.arange(step_m, length + 1e-9, step_m):
            sim.data.qpos[0:3] = start + (target - start) * (s / length)
            mujoco.mj_forward(sim.model, sim.data)
            frames.append(sim.camera.capture(sim.data, t0 + s / self.config.speed_mps))
        sim.reset(target)
        sim.data.time = t0 + duration
        return Trajectory(t0 + t, pos, vel, quat), frames, Outcome.ARRIVED

    def _fuse(self, frames: list) -> None:
        for f in frames:
            surf = frame_surfaces(f)
            self.heights.fuse(surf)
            self.occupancy.fuse(surf, range_m=self.config.camera.range_m)

    def _update_belief(self) -> None:
        samples = Measurements.concatenate(self.samples)
        grid_obs = rasterize_measurements(samples, self.grid)
        self.observation = Observation.from_gain_db(
            self.grid, grid_obs.mean_db, grid_obs.count, self.heights.height_m, self.heights.observed
        )
        self.belief: Belief = self.reconstructor.reconstruct(self.observation)
        self.sigma = self.belief.total_uncertainty(self.scene.valid)

    def _look_again(self) -> None:
        """Take a depth frame where the drone is, update the belief and draw the candidates again.

        The camera frames only every ``min_move_m``, so a short step can leave the drone where
        it knows no safe way on; a hovering drone would look before giving up."""
        cam0 = self._sim.camera_seconds
        frame = self._sim.look()
        self.timings["camera"] += self._sim.camera_seconds - cam0
        t1 = time.perf_counter()
        self._fuse([frame])
        t2 = time.perf_counter()
        self._update_belief()
        t3 = time.perf_counter()
        self._new_candidates()
        self.timings["fusion"] += t2 - t1
        self.timings["belief"] += t3 - t2
        self.timings["prm"] += time.perf_counter() - t3
        self.looks_again += 1

    def _new_candidates(self) -> None:
        self.candidates = sample_candidates(
            self._sim.position_m, self.occupancy, self.scene.city.extent_m, self.prm, self.np_random
        )

    def _observe(self) -> dict[str, np.ndarray]:
        """The observation of the current state, kept until the state changes (the planners
        read it through :meth:`planner_input` without computing it again)."""
        self._observation = self._obs()
        return self._observation

    def _obs(self) -> dict[str, np.ndarray]:
        x0, y0, x1, y1 = self.scene.city.extent_m
        top = self.config.altitude_band_m[1]
        scale = np.array([x1 - x0, y1 - y0, top])
        origin = np.array([x0, y0, 0.0])
        prior = 1.0 / 12.0
        pos = (self._sim.position_m - origin) / scale
        c = self.candidates.points_m
        mean_at = self.grid.interpolate(self.belief.mean, c)
        u_at = self.grid.interpolate(self.belief.uncertainty, c) / prior
        rows = np.column_stack([(c - origin) / scale, mean_at, u_at, self.candidates.valid.astype(float)])
        rows[~self.candidates.valid, :5] = 0.0
        return {
            "uncertainty": (self.belief.uncertainty / prior).astype(np.float32),
            "agent": np.array([self.budget_left_m / (self.config.budget_km * 1000.0), *pos], dtype=np.float32),
            "candidates": rows.astype(np.float32),
        }

    def _info(self, **extra: Any) -> dict[str, Any]:
        err = (self.belief.mean - self.truth)[self.scene.valid]
        rmse = float(np.sqrt(np.mean(err**2)))
        return {
            "rmse": rmse,
            "rmse_db": rmse * CLIP_DB,
            "sigma": self.sigma,
            "distance_m": self.flown_m,
            "budget_left_m": self.budget_left_m,
            "steps": self.steps,
            "looks_again": self.looks_again,
            "ways_back": self.ways_back,
            "crashed": self.crashed,
            "scene": self.scene.entry["id"],
            **extra,
        }


def _cut(traj: Trajectory, max_distance_m: float) -> Trajectory:
    """The trajectory up to the point where its flown length reaches ``max_distance_m``."""
    if len(traj) < 2:
        return traj
    seg = np.linalg.norm(np.diff(traj.pos_m, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= max_distance_m:
        return traj
    k = int(np.searchsorted(cum, max_distance_m))
    frac = (max_distance_m - cum[k - 1]) / max(seg[k - 1], 1e-12)
    end = traj.pos_m[k - 1] + frac * (traj.pos_m[k] - traj.pos_m[k - 1])
    t_end = traj.t_s[k - 1] + frac * (traj.t_s[k] - traj.t_s[k - 1])
    return Trajectory(
        np.append(traj.t_s[:k], t_end),
        np.vstack([traj.pos_m[:k], end]),
        np.vstack([traj.vel_mps[:k], traj.vel_mps[k]]),
        np.vstack([traj.quat_wxyz[:k], traj.quat_wxyz[k]]),
    )
