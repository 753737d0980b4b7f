"""Speed of the flight loop, as ratios measured in one run on one scene.

Figures:
- raw physics: ``mj_step`` in C at hover thrust, the same number of steps as the flight;
- flight loop without the camera, and with the depth camera at its default rate, per
  backend: simulated seconds per wall second (real-time factor) and the ratio to raw
  ``mj_step``;
- depth frames per second per backend and resolution.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, replace

import mujoco
import numpy as np

from uram_sim.city.model import City
from uram_sim.sim.camera import GLDepthCamera, RayCastDepthCamera
from uram_sim.sim.flight import DroneSim, Outcome, TrackerConfig
from uram_sim.sim.scene import SceneConfig, SimScene, compile_scene

BACKENDS = {"gl": GLDepthCamera, "raycast": RayCastDepthCamera}


@dataclass(frozen=True)
class SimBenchConfig:
    """Settings of the simulation speed benchmark.

    Attributes:
        laps: Laps of the survey square flown per measurement.
        resolutions: Depth image sizes to time (square) [pixels].
        frames_per_resolution: Frames rendered per backend and resolution.
        repeats: Each flight measurement is repeated and the fastest kept (the machine is shared).
    """

    laps: int = 2
    resolutions: tuple[int, ...] = (32, 64, 128, 256)
    frames_per_resolution: int = 200
    repeats: int = 3


def _route(city: City) -> tuple[np.ndarray, list[np.ndarray]]:
    """A square over the city above its tallest building: start and waypoints [m]."""
    x0, y0, x1, y1 = city.extent_m
    z = max((b.height_m for b in city.buildings), default=0.0) + 15.0
    m = 0.15 * min(x1 - x0, y1 - y0)
    corners = [
        np.array(p) for p in ((x0 + m, y0 + m, z), (x1 - m, y0 + m, z), (x1 - m, y1 - m, z), (x0 + m, y1 - m, z))
    ]
    return corners[0], [*corners[1:], corners[0]]


def _fly(scene: SimScene, camera: object, laps: int, repeats: int) -> dict[str, float]:
    start, loop = _route(scene.city)
    best: dict[str, float] | None = None
    for _ in range(repeats):
        sim = DroneSim(scene, camera=camera)  # type: ignore[arg-type]
        sim.reset(start)
        steps0 = 0
        sim_s = wall_s = 0.0
        frames = 0
        for _ in range(laps):
            r = sim.fly_waypoints(loop)
            if r.outcome is not Outcome.ARRIVED:
                raise RuntimeError(f"benchmark flight did not arrive ({r.outcome.value}, hit {r.crash_with})")
            sim_s, wall_s, frames = sim_s + r.sim_time_s, wall_s + r.wall_time_s, frames + len(r.frames)
        steps0 = round(sim_s / scene.model.opt.timestep)
        result = {"sim_s": sim_s, "wall_s": wall_s, "rtf": sim_s / wall_s, "frames": frames, "steps": steps0}
        if best is None or result["rtf"] > best["rtf"]:
            best = result
    assert best is not None
    return best


def _raw_physics(scene: SimScene, steps: int, repeats: int) -> float:
    """Real-time factor of bare ``mj_step`` at hover thrust."""
    start, _ = _route(scene.city)
    best = 0.0
    for _ in range(repeats):
        data = mujoco.MjData(scene.model)
        data.qpos[0:3] = start
        data.ctrl[:] = scene.params.hover_thrust_n
        data.act[:] = scene.params.hover_thrust_n
        t0 = time.perf_counter()
        mujoco.mj_step(scene.model, data, steps)
        best = max(best, steps * scene.model.opt.timestep / (time.perf_counter() - t0))
    return best


def _frame_rates(city: City, base: SceneConfig, cfg: SimBenchConfig) -> list[dict[str, object]]:
    rows = []
    for res in cfg.resolutions:
        scene = compile_scene(city, config=replace(base, camera=replace(base.camera, resolution=(res, res))))
        start, _ = _route(city)
        data = mujoco.MjData(scene.model)
        data.qpos[0:3] = start
        mujoco.mj_forward(scene.model, data)
        for name, cls in BACKENDS.items():
            cam = cls(scene, scene.config.camera)
            try:
                cam.capture(data, 0.0)
                t0 = time.perf_counter()
                for _ in range(cfg.frames_per_resolution):
                    cam.capture(data, 0.0)
                fps = cfg.frames_per_resolution / (time.perf_counter() - t0)
            finally:
                cam.close()
            rows.append({"backend": name, "resolution": f"{res}x{res}", "frames_per_s": round(fps, 1)})
    return rows


def run_sim_benchmark(
    city: City, config: SimBenchConfig | None = None, scene_config: SceneConfig | None = None
) -> dict[str, object]:
    """Measure the flight loop on ``city`` (see the module docstring); returns a JSON-ready dict."""
    cfg = config or SimBenchConfig()
    base = scene_config or SceneConfig()
    t0 = time.perf_counter()
    scene = compile_scene(city, config=base)
    compile_s = time.perf_counter() - t0
    no_cam = _fly(scene, False, cfg.laps, cfg.repeats)
    raw = _raw_physics(scene, int(no_cam["steps"]), cfg.repeats)
    loops = [
        {
            "loop": "flight, no camera",
            **_rounded(no_cam),
            "ratio_to_raw_mj_step": round(no_cam["rtf"] / raw, 3),
        }
    ]
    for name, cls in BACKENDS.items():
        cam = cls(scene, scene.config.camera)
        try:
            r = _fly(scene, cam, cfg.laps, cfg.repeats)
        finally:
            cam.close()
        loops.append(
            {
                "loop": f"flight, {name} depth {base.camera.resolution[1]}x{base.camera.resolution[0]} "
                f"at {base.camera.rate_hz:g} Hz",
                **_rounded(r),
                "ratio_to_raw_mj_step": round(r["rtf"] / raw, 3),
            }
        )
    return {
        "city": city.name,
        "buildings": len(city.buildings),
        "boxes": len(scene.boxes),
        "compile_s": round(compile_s, 4),
        "timestep_s": scene.model.opt.timestep,
        "control_hz": TrackerConfig().control_hz,
        "camera": asdict(base.camera),
        "raw_mj_step_rtf": round(raw, 1),
        "loops": loops,
        "depth_frame_rates": _frame_rates(city, base, cfg),
        "machine": {
            "python": platform.python_version(),
            "mujoco": mujoco.__version__,
            "cpu": platform.processor() or platform.machine(),
        },
    }


def _rounded(r: dict[str, float]) -> dict[str, float]:
    return {
        "sim_s": round(r["sim_s"], 2),
        "wall_s": round(r["wall_s"], 3),
        "real_time_factor": round(r["rtf"], 1),
        "depth_frames": int(r["frames"]),
    }


def sim_benchmark_markdown(result: dict[str, object]) -> str:
    """The benchmark result as Markdown tables."""
    lines = [
        f"Scene {result['city']}: {result['buildings']} buildings as {result['boxes']} boxes, compiled in "
        f"{result['compile_s']} s; physics "
        f"{1 / float(result['timestep_s']):.0f} Hz, control {result['control_hz']:g} Hz; raw mj_step "
        f"{result['raw_mj_step_rtf']}x real time.",
        "",
        "| loop | sim s | wall s | real-time factor | ratio to raw mj_step | depth frames |",
        "|---|---|---|---|---|---|",
    ]
    for row in result["loops"]:  # type: ignore[union-attr]
        lines.append(
            f"| {row['loop']} | {row['sim_s']} | {row['wall_s']} | {row['real_time_factor']}x | "
            f"{row['ratio_to_raw_mj_step']} | {row['depth_frames']} |"
        )
    lines += ["", "| backend | resolution | depth frames/s |", "|---|---|---|"]
    for row in result["depth_frame_rates"]:  # type: ignore[union-attr]
        lines.append(f"| {row['backend']} | {row['resolution']} | {row['frames_per_s']} |")
    return "\n".join(lines)
