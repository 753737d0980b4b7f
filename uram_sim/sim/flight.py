"""Flying the quadrotor in MuJoCo: waypoint tracking along straight segments.

:class:`DroneSim` owns one ``MjData`` of a compiled scene. ``fly_to`` flies one straight
segment (a PRM edge) from rest to rest under a trapezoidal speed profile, with the
geometric controller running at a fixed rate inside the physics loop, and returns the
flown trajectory, the depth frames taken on the way and an outcome: arrived, timed out
or crashed (any contact between the drone and the city or ground). A crash is an
outcome, not an exception.
"""

from __future__ import annotations

import csv
import enum
import io
import itertools
import math
import os
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from uram_sim.fileio import atomic_write_text
from uram_sim.sim.camera import DepthCamera, DepthFrame, make_depth_camera
from uram_sim.sim.controller import ControllerGains, GeometricController
from uram_sim.sim.scene import SimScene


class Outcome(enum.Enum):
    """How a flight ended."""

    ARRIVED = "arrived"
    TIMED_OUT = "timed_out"
    CRASHED = "crashed"


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of the waypoint tracker.

    Attributes:
        max_speed_mps: Cruise speed along a segment [m/s].
        max_accel_mps2: Acceleration of the speed profile [m/s²].
        control_hz: Rate of the controller inside the physics loop [Hz] (100–500).
        record_hz: Rate of the recorded trajectory [Hz].
        arrival_tolerance_m: Arrived when within this distance of the waypoint [m] ...
        arrival_speed_mps: ... and slower than this [m/s].
        timeout_margin_s: A segment times out this long after its profile ends [s].
        yaw_rad: Heading held during flight [rad] (the depth camera is gimbal-stabilised).
    """

    max_speed_mps: float = 10.0
    max_accel_mps2: float = 4.0
    control_hz: float = 100.0
    record_hz: float = 50.0
    arrival_tolerance_m: float = 0.3
    arrival_speed_mps: float = 0.5
    timeout_margin_s: float = 10.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if not (self.max_speed_mps > 0 and self.max_accel_mps2 > 0):
            raise ValueError(
                f"max_speed_mps and max_accel_mps2 must be positive, got "
                f"{self.max_speed_mps!r}, {self.max_accel_mps2!r}"
            )
        if not 100 <= self.control_hz <= 500:
            raise ValueError(f"control_hz must be in [100, 500] Hz, got {self.control_hz!r}")
        if not 0 < self.record_hz <= self.control_hz:
            raise ValueError(f"record_hz must be in (0, control_hz], got {self.record_hz!r}")


@dataclass(frozen=True)
class SpeedProfile:
    """Trapezoidal (or triangular) rest-to-rest profile along a straight segment."""

    start_m: np.ndarray
    direction: np.ndarray
    length_m: float
    v_peak_mps: float
    accel_mps2: float
    t_accel_s: float
    t_cruise_s: float

    @classmethod
    def between(cls, start: np.ndarray, end: np.ndarray, v_max: float, a_max: float) -> SpeedProfile:
        delta = np.asarray(end, float) - np.asarray(start, float)
        length = float(np.linalg.norm(delta))
        direction = delta / length if length > 1e-9 else np.zeros(3)
        if length >= v_max**2 / a_max:
            t_acc, v_peak = v_max / a_max, v_max
            t_cruise = (length - v_max**2 / a_max) / v_max
        else:
            t_acc = math.sqrt(length / a_max)
            v_peak, t_cruise = a_max * t_acc, 0.0
        return cls(np.asarray(start, float), direction, length, v_peak, a_max, t_acc, t_cruise)

    @property
    def duration_s(self) -> float:
        return 2 * self.t_accel_s + self.t_cruise_s

    def at(self, t: float) -> tuple[float, float, float]:
        """Arc length [m], speed [m/s] and acceleration [m/s²] at time ``t`` [s]."""
        ta, tc, a, v = self.t_accel_s, self.t_cruise_s, self.accel_mps2, self.v_peak_mps
        if t <= 0:
            return 0.0, 0.0, 0.0
        if t < ta:
            return 0.5 * a * t * t, a * t, a
        if t < ta + tc:
            return 0.5 * a * ta * ta + v * (t - ta), v, 0.0
        if t < 2 * ta + tc:
            td = 2 * ta + tc - t
            return self.length_m - 0.5 * a * td * td, a * td, -a
        return self.length_m, 0.0, 0.0


@dataclass
class Trajectory:
    """The flown trajectory at a fixed rate.

    Attributes:
        t_s: Time [s] (N,). pos_m: position [m] (N, 3). vel_mps: velocity [m/s] (N, 3).
        quat_wxyz: Attitude quaternion (N, 4), body to world.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    quat_wxyz: np.ndarray

    COLUMNS = ("t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz")

    @classmethod
    def empty(cls) -> Trajectory:
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))

    @classmethod
    def concatenate(cls, parts: list[Trajectory]) -> Trajectory:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        # consecutive segments share their boundary sample; keep it once
        keep = [slice(None)] + [slice(1 if p.t_s[0] <= q.t_s[-1] else 0, None) for q, p in itertools.pairwise(parts)]
        fields = ("t_s", "pos_m", "vel_mps", "quat_wxyz")
        return cls(*(np.concatenate([getattr(p, f)[k] for p, k in zip(parts, keep, strict=True)]) for f in fields))

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def distance_m(self) -> float:
        """Length of the flown path [m]."""
        return float(np.linalg.norm(np.diff(self.pos_m, axis=0), axis=1).sum()) if len(self) > 1 else 0.0

    def to_csv(self, path: str | os.PathLike[str]) -> None:
        """Write ``t,x,y,z,vx,vy,vz,qw,qx,qy,qz`` to ``path`` (atomically)."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.COLUMNS)
        rows = np.column_stack([self.t_s, self.pos_m, self.vel_mps, self.quat_wxyz])
        writer.writerows([f"{v:.6f}" for v in row] for row in rows)
        atomic_write_text(path, buffer.getvalue())


@dataclass
class FlightResult:
    """What one flight (one or more segments) gave.

    Attributes:
        outcome: Arrived, timed out or crashed.
        trajectory: The flown trajectory.
        frames: Depth frames taken on the way.
        crash_with: What the drone hit ("ground", a building id), or ``None``.
        sim_time_s: Simulated time of the flight [s].
        wall_time_s: Wall-clock time it took [s].
    """

    outcome: Outcome
    trajectory: Trajectory
    frames: list[DepthFrame] = field(default_factory=list)
    crash_with: str | None = None
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0

    @property
    def distance_m(self) -> float:
        return self.trajectory.distance_m

    def summary(self) -> dict[str, object]:
        """JSON-ready summary."""
        return {
            "outcome": self.outcome.value,
            "distance_m": round(self.distance_m, 3),
            "sim_time_s": round(self.sim_time_s, 4),
            "wall_time_s": round(self.wall_time_s, 4),
            "real_time_factor": round(self.sim_time_s / self.wall_time_s, 2) if self.wall_time_s > 0 else None,
            "crash_with": self.crash_with,
            "depth_frames": len(self.frames),
            "final_position_m": [round(float(v), 4) for v in self.trajectory.pos_m[-1]]
            if len(self.trajectory)
            else None,
        }


class DroneSim:
    """One quadrotor flying in one compiled scene.

    Args:
        scene: The compiled scene.
        tracker: Tracker settings.
        gains: Controller gains.
        camera: A depth camera, ``None`` to make the scene's default one, or ``False`` for no camera.
    """

    def __init__(
        self,
        scene: SimScene,
        tracker: TrackerConfig | None = None,
        gains: ControllerGains | None = None,
        camera: DepthCamera | bool | None = None,
    ) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(scene.model)
        self.tracker = tracker or TrackerConfig()
        self.params = scene.params
        self.controller = GeometricController(self.params, gains)
        self.camera: DepthCamera | None = None
        if camera is None or camera is True:
            self.camera = make_depth_camera(scene)
        elif camera is not False:
            self.camera = camera
        dt = self.model.opt.timestep
        self._substeps = max(1, round(1.0 / (self.tracker.control_hz * dt)))
        self.control_dt_s = self._substeps * dt
        self._record_every = max(1, round(self.tracker.control_hz / self.tracker.record_hz))
        self._frame_period_s = 1.0 / scene.config.camera.rate_hz
        self._next_frame_s = 0.0
        self._min_move_m = scene.config.camera.min_move_m
        self.camera_seconds = 0.0  # wall time spent capturing depth frames, for benchmarks
        self._last_frame_at: np.ndarray | None = None
        self._rot = np.empty(9)
        self._drag = self.params.linear_drag_nspm
        self._body = scene.drone_body_id

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def position_m(self) -> np.ndarray:
        return self.data.qpos[0:3].copy()

    @property
    def velocity_mps(self) -> np.ndarray:
        return self.data.qvel[0:3].copy()

    def reset(self, position_m: tuple[float, float, float] | np.ndarray, yaw_rad: float | None = None) -> None:
        """Place the drone at rest at ``position_m``, rotors at hover thrust, time 0."""
        mujoco.mj_resetData(self.model, self.data)
        yaw = self.tracker.yaw_rad if yaw_rad is None else yaw_rad
        self.data.qpos[0:3] = position_m
        self.data.qpos[3:7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        self.data.act[:] = self.params.hover_thrust_n
        self.data.ctrl[:] = self.params.hover_thrust_n
        mujoco.mj_forward(self.model, self.data)
        self._next_frame_s = 0.0
        self._last_frame_at = None

    def _moved_enough(self) -> bool:
        if self._min_move_m <= 0 or self._last_frame_at is None:
            return True
        # the camera's own pose, as a frame records it (MuJoCo's poses are those of the state
        # before the last step's integration, one step behind ``qpos``)
        d = self.data.cam_xpos[self.scene.depth_camera_id] - self._last_frame_at
        return float(d @ d) >= self._min_move_m**2

    def close(self) -> None:
        """Close the depth camera's renderer."""
        if self.camera is not None:
            self.camera.close()

    def __enter__(self) -> DroneSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _contact(self) -> str | None:
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            other = c.geom2 if self.model.geom_bodyid[c.geom1] == self._body else c.geom1
            if self.model.geom_bodyid[other] == self._body:
                continue
            return self.scene.geom_building_id(int(other)) or "ground"
        return None

    def _run(
        self, target: np.ndarray, profile: SpeedProfile | None, max_time_s: float, stop_on_arrival: bool
    ) -> FlightResult:
        """The control loop: follow ``profile`` (or hold ``target``) until arrival, timeout or crash."""
        m, d, ctrl_fn = self.model, self.data, self.controller.thrusts
        qpos, qvel, ctrl, xfrc = d.qpos, d.qvel, d.ctrl, d.xfrc_applied[self._body]
        rot, drag, sub = self._rot, self._drag, self._substeps
        tol, tol_v, yaw = (
            self.tracker.arrival_tolerance_m,
            self.tracker.arrival_speed_mps,
            self.tracker.yaw_rad,
        )
        n_max = math.ceil(max_time_s / self.control_dt_s)
        n_rec = n_max // self._record_every + 2
        rec_t, rec = np.empty(n_rec), np.empty((n_rec, 10))
        k_rec = 0
        frames: list[DepthFrame] = []
        t0, wall0 = d.time, time.perf_counter()
        outcome, crash_with = Outcome.TIMED_OUT, None
        start = profile.start_m if profile is not None else target
        direction = profile.direction if profile is not None else np.zeros(3)
        end_time = profile.duration_s if profile is not None else 0.0

        def record() -> None:
            nonlocal k_rec
            rec_t[k_rec] = d.time
            rec[k_rec, 0:3], rec[k_rec, 3:6], rec[k_rec, 6:10] = qpos[0:3], qvel[0:3], qpos[3:7]
            k_rec += 1

        record()
        hold = target.tolist()
        sx0, sy0, sz0 = start.tolist()
        ux, uy, uz = direction.tolist()
        zero = (0.0, 0.0, 0.0)
        for k in range(n_max):
            t = d.time - t0
            if profile is not None and t < end_time:
                s, v, a = profile.at(t)
                pos_ref = (sx0 + ux * s, sy0 + uy * s, sz0 + uz * s)
                vel_ref, acc_ref = (ux * v, uy * v, uz * v), (ux * a, uy * a, uz * a)
            else:
                pos_ref, vel_ref, acc_ref = hold, zero, zero
            mujoco.mju_quat2Mat(rot, qpos[3:7])
            q, w = qpos.tolist(), qvel.tolist()
            ctrl[:] = ctrl_fn(q[0:3], w[0:3], rot.tolist(), w[3:6], pos_ref, vel_ref, acc_ref, yaw)
            xfrc[0:3] = qvel[0:3] * -drag
            mujoco.mj_step(m, d, sub)
            if d.ncon:
                crash_with = self._contact()
                if crash_with is not None:
                    outcome = Outcome.CRASHED
                    record()
                    break
            if self.camera is not None and d.time >= self._next_frame_s - 1e-9 and self._moved_enough():
                c0 = time.perf_counter()
                frames.append(self.camera.capture(d, float(d.time)))
                self.camera_seconds += time.perf_counter() - c0
                self._last_frame_at = frames[-1].position_m.copy()
                self._next_frame_s += self._frame_period_s * max(
                    1, math.floor((d.time - self._next_frame_s) / self._frame_period_s) + 1
                )
            if (k + 1) % self._record_every == 0:
                record()
            if stop_on_arrival and t >= end_time:
                dx, dy, dz = qpos[0] - target[0], qpos[1] - target[1], qpos[2] - target[2]
                if dx * dx + dy * dy + dz * dz < tol * tol and qvel[0] ** 2 + qvel[1] ** 2 + qvel[2] ** 2 < tol_v**2:
                    outcome = Outcome.ARRIVED
                    if (k + 1) % self._record_every:
                        record()
                    break
        else:
            if not stop_on_arrival:
                outcome = Outcome.ARRIVED
        traj = Trajectory(
            rec_t[:k_rec].copy(), rec[:k_rec, 0:3].copy(), rec[:k_rec, 3:6].copy(), rec[:k_rec, 6:10].copy()
        )
        return FlightResult(outcome, traj, frames, crash_with, float(d.time - t0), time.perf_counter() - wall0)

    def look(self) -> DepthFrame:
        """Take one depth frame now, where the drone is (counted like the frames taken in flight,
        so the next one in flight comes after ``min_move_m`` more)."""
        if self.camera is None:
            raise ValueError("this DroneSim has no depth camera; construct it with camera=True to take frames")
        c0 = time.perf_counter()
        frame = self.camera.capture(self.data, float(self.data.time))
        self.camera_seconds += time.perf_counter() - c0
        self._last_frame_at = frame.position_m.copy()
        return frame

    def fly_to(self, waypoint_m: tuple[float, float, float] | np.ndarray) -> FlightResult:
        """Fly a straight segment from the current position to ``waypoint_m`` and stop there."""
        target = np.asarray(waypoint_m, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ValueError(f"waypoint must be three finite coordinates [m], got {waypoint_m!r}")
        profile = SpeedProfile.between(
            self.data.qpos[0:3].copy(), target, self.tracker.max_speed_mps, self.tracker.max_accel_mps2
        )
        return self._run(target, profile, profile.duration_s + self.tracker.timeout_margin_s, True)

    def hover(self, duration_s: float) -> FlightResult:
        """Hold the current position for ``duration_s`` [s]."""
        return self._run(self.data.qpos[0:3].copy(), None, duration_s, False)

    def fly_waypoints(self, waypoints_m: list[tuple[float, float, float]] | np.ndarray) -> FlightResult:
        """Fly the segments through ``waypoints_m`` one after another; stops at the first failure."""
        parts: list[FlightResult] = []
        for wp in waypoints_m:
            parts.append(self.fly_to(wp))
            if parts[-1].outcome is not Outcome.ARRIVED:
                break
        if not parts:
            raise ValueError("fly_waypoints needs at least one waypoint")
        return FlightResult(
            parts[-1].outcome,
            Trajectory.concatenate([p.trajectory for p in parts]),
            [f for p in parts for f in p.frames],
            parts[-1].crash_with,
            sum(p.sim_time_s for p in parts),
            sum(p.wall_time_s for p in parts),
        )


def distance_to_segment(points_m: np.ndarray, a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """Distance [m] of each point ``(N, 3)`` to the segment from ``a_m`` to ``b_m``."""
    a, b = np.asarray(a_m, float), np.asarray(b_m, float)
    length = float(np.linalg.norm(b - a))
    u = (b - a) / max(length, 1e-12)
    t = np.clip((np.asarray(points_m) - a) @ u, 0, length)
    return np.linalg.norm(points_m - (a + t[:, None] * u), axis=1)


def boustrophedon(
    extent_m: tuple[float, float, float, float], altitude_m: float, spacing_m: float, margin_m: float = 10.0
) -> list[tuple[float, float, float]]:
    """A lawnmower route: lanes along x, ``spacing_m`` apart in y, ``margin_m`` inside the extent."""
    x0, y0, x1, y1 = extent_m
    route = []
    for i, y in enumerate(np.arange(y0 + margin_m, y1 - margin_m + 1e-9, spacing_m)):
        xs = (x0 + margin_m, x1 - margin_m) if i % 2 == 0 else (x1 - margin_m, x0 + margin_m)
        route += [(float(xs[0]), float(y), float(altitude_m)), (float(xs[1]), float(y), float(altitude_m))]
    return route
