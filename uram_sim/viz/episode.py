"""One closed-loop episode to an MP4: the MuJoCo chase view beside truth, belief mean and
uncertainty per layer, with the flown path, the step's candidates and the chosen waypoint.

The episode is flown first (keeping its history); the video replays the recorded
trajectory afterwards, so the decision loop never pays for RGB rendering. The map panels
are drawn once per decision step with matplotlib; only the drone's marker moves between
them. The video ends on the episode's end, held: the final belief, its RMSE and the whole
flown path.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.envs.rollout import EpisodeResult
from uram_sim.fileio import atomic_path, atomic_write_bytes
from uram_sim.sim.flight import Trajectory
from uram_sim.sim.scene import CHASE_CAMERA, SimScene
from uram_sim.viz.video import add_path


@dataclass(frozen=True)
class EpisodeVideoConfig:
    """Settings of the episode video.

    Attributes:
        fps: Video frames per second.
        speedup: Simulated seconds per video second.
        chase_px: ``(height, width)`` of the chase view [pixels].
        panel_px: Height of the map panels [pixels] (their width follows the layer count).
        end_hold_s: Video seconds that hold the episode's end: the final belief, its RMSE and
            the whole flown path (the poster is this frame).
    """

    fps: int = 10
    speedup: float = 8.0
    chase_px: tuple[int, int] = (480, 480)
    panel_px: int = 480
    end_hold_s: float = 2.0


@dataclass(frozen=True)
class PanelState:
    """What the map panels show for one stretch of the video.

    Attributes:
        title: The panels' heading.
        mean: Belief mean shown (layers, H, W); ``uncertainty`` its U.
        candidates_xy: The step's valid candidates [m] (m, 2), or ``None`` at the end.
        chosen_xy: The chosen waypoint [m] (2,), or ``None`` at the end.
        flown_steps: How many steps' paths are drawn (the steps before this one).
    """

    title: str
    mean: np.ndarray
    uncertainty: np.ndarray
    candidates_xy: np.ndarray | None
    chosen_xy: np.ndarray | None
    flown_steps: int


def panel_states(result: EpisodeResult) -> list[PanelState]:
    """One state per decision step, with the belief and budget the step was chosen from, then
    one for the episode's end: the final belief, whose RMSE is the episode's."""
    states = []
    mean, unc = result.start_mean, result.start_uncertainty
    rmse, budget_left_m = result.rmse_per_step[0], result.budget_km * 1000.0
    for k, step in enumerate(result.history):
        states.append(
            PanelState(
                f"{result.planner} / {result.reconstructor}, step {step.step}: RMSE {rmse:.4f}, "
                f"budget left {budget_left_m:.0f} m",
                mean,
                unc,
                step.candidates_m[step.valid, :2],
                step.candidates_m[step.chosen, :2],
                k,
            )
        )
        mean, unc, rmse, budget_left_m = step.mean, step.uncertainty, step.rmse, step.budget_left_m
    states.append(
        PanelState(
            f"{result.planner} / {result.reconstructor}, end after {result.steps} steps: RMSE {result.rmse:.4f}, "
            f"{result.distance_m:.0f} m flown, budget left {budget_left_m:.0f} m"
            + (", crashed" if result.crashed else ", stuck" if result.stuck else ""),
            mean,
            unc,
            None,
            None,
            len(result.history),
        )
    )
    return states


def _panels(
    truth: np.ndarray,
    mean: np.ndarray,
    uncertainty: np.ndarray,
    grid: GridSpec,
    path_xy: np.ndarray,
    candidates_xy: np.ndarray | None,
    chosen_xy: np.ndarray | None,
    title: str,
    height_px: int,
    u_max: float,
) -> tuple[np.ndarray, list[tuple[plt.Axes, np.ndarray]]]:
    """The 3 × layers panel image and, per axes, the affine map from world xy [m] to pixels."""
    layers = truth.shape[0]
    dpi = 100
    fig, axes = plt.subplots(
        3, layers, figsize=(1.25 * layers * height_px / 3 / dpi, height_px / dpi), dpi=dpi, squeeze=False
    )
    x0, y0, x1, y1 = grid.extent_m
    extent = (x0, x1, y0, y1)
    rows = (
        ("truth", truth, "viridis", (0, 1)),
        ("mean", mean, "viridis", (0, 1)),
        ("U", uncertainty, "magma", (0, u_max)),
    )
    for i, (name, maps, cmap, (lo, hi)) in enumerate(rows):
        for k in range(layers):
            ax = axes[i][k]
            ax.imshow(maps[k], origin="lower", extent=extent, cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
            if len(path_xy):
                ax.plot(path_xy[:, 0], path_xy[:, 1], color="white", lw=0.8)
            if i > 0 and candidates_xy is not None and len(candidates_xy):
                ax.plot(candidates_xy[:, 0], candidates_xy[:, 1], ".", color="cyan", ms=2)
            if i > 0 and chosen_xy is not None:
                ax.plot(chosen_xy[0], chosen_xy[1], "*", color="red", ms=6)
            ax.set_xlim(x0, x1)
            ax.set_ylim(y0, y1)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"z = {grid.layer_heights_m[k]:g} m", fontsize=7)
            if k == 0:
                ax.set_ylabel(name, fontsize=7)
    fig.suptitle(title, fontsize=7)
    fig.tight_layout(pad=0.3, rect=(0, 0, 1, 0.95))
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    h = image.shape[0]
    maps = []
    for ax in axes.ravel():
        # world (x, y) → display pixels (origin bottom-left) → image rows/cols
        a = ax.transData.transform(np.array([[x0, y0], [x1, y1]]))
        maps.append((ax, np.array([a[0, 0], a[1, 0], h - a[0, 1], h - a[1, 1]])))
    plt.close(fig)
    return image, maps


def uncertainty_scale(start_uncertainty: np.ndarray) -> float:
    """Top of the uncertainty colour scale: the 99th percentile of U before the first step (a
    few extreme cells saturate instead of darkening every other one)."""
    return float(max(np.percentile(start_uncertainty, 99), 1e-6))


def _dot(image: np.ndarray, maps: list, grid: GridSpec, xy: np.ndarray, color: tuple[int, int, int]) -> None:
    x0, y0, x1, y1 = grid.extent_m
    for _, (c0, c1, r0, r1) in maps:
        c = round(c0 + (xy[0] - x0) / (x1 - x0) * (c1 - c0))
        r = round(r0 + (xy[1] - y0) / (y1 - y0) * (r1 - r0))
        image[max(0, r - 2) : r + 3, max(0, c - 2) : c + 3] = color


def _compose(chase: np.ndarray, panel: np.ndarray) -> np.ndarray:
    """Side by side on white, padded to multiples of 16 pixels (what H.264 encoders want)."""
    h = -(-max(chase.shape[0], panel.shape[0]) // 16) * 16
    w = -(-(chase.shape[1] + panel.shape[1]) // 16) * 16
    frame = np.full((h, w, 3), 255, np.uint8)
    frame[: chase.shape[0], : chase.shape[1]] = chase
    frame[: panel.shape[0], chase.shape[1] : chase.shape[1] + panel.shape[1]] = panel
    return frame


def _flown_points(result: EpisodeResult, flown: Trajectory) -> list[int]:
    """How many points of ``flown`` (the whole path) the first k steps flew, for k = 0 … steps."""
    counts, end = [0], 0
    for step in result.history:
        if len(step.trajectory):
            end = int(np.searchsorted(flown.t_s, step.trajectory.t_s[-1], side="right"))
        counts.append(end)
    return counts


def _state_panels(
    state: PanelState, path_xy: np.ndarray, truth: np.ndarray, grid: GridSpec, cfg: EpisodeVideoConfig, u_max: float
) -> tuple[np.ndarray, list]:
    return _panels(
        truth,
        state.mean,
        state.uncertainty,
        grid,
        path_xy,
        state.candidates_xy,
        state.chosen_xy,
        state.title,
        cfg.panel_px,
        u_max,
    )


def _chase_view(
    renderer: mujoco.Renderer,
    data: mujoco.MjData,
    flown: Trajectory,
    pos_m: np.ndarray,
    quat_wxyz: np.ndarray,
    t_s: float,
) -> None:
    """Pose the drone and set the chase camera's scene, with the last 15 s of the flown path
    (older lines clutter the view); the caller adds its own lines and renders."""
    data.qpos[0:3] = pos_m
    data.qpos[3:7] = quat_wxyz
    mujoco.mj_forward(renderer.model, data)
    renderer.update_scene(data, camera=CHASE_CAMERA)
    i0 = int(np.searchsorted(flown.t_s, t_s - 15.0))
    j = int(np.searchsorted(flown.t_s, t_s, side="right"))
    add_path(renderer.scene, flown.pos_m[i0:j:5], (0.1, 0.9, 1.0, 1.0), 2.0)


def write_episode_video(
    scene: SimScene,
    result: EpisodeResult,
    truth: np.ndarray,
    grid: GridSpec,
    path: str | os.PathLike[str],
    config: EpisodeVideoConfig | None = None,
    poster_path: str | os.PathLike[str] | None = None,
) -> Path:
    """Render an episode flown with ``keep_history=True`` to an MP4 (H.264), written atomically.

    Args:
        scene: The compiled scene the episode flew in.
        result: The episode, with its history.
        truth: The normalised true field (layers, H, W).
        grid: The field's grid.
        path: Output ``.mp4``.
        config: Frame rate, speed-up and sizes.
        poster_path: Also write the last frame, the episode's end, here as a PNG (a picture of
            the episode).

    Raises:
        ValueError: the episode has no history (fly it with ``keep_history=True``).
    """
    cfg = config or EpisodeVideoConfig()
    if not result.history or result.start_mean is None or result.start_uncertainty is None:
        raise ValueError("the episode has no history to render; run it with run_episode(..., keep_history=True)")
    u_max = uncertainty_scale(result.start_uncertainty)
    data = mujoco.MjData(scene.model)
    ch, cw = cfg.chase_px
    renderer = mujoco.Renderer(scene.model, ch, cw)
    flown = Trajectory.concatenate([h.trajectory for h in result.history])
    out = Path(path)
    last_frame = np.zeros((16, 16, 3), np.uint8)
    try:
        with atomic_path(out) as tmp:
            writer = imageio.get_writer(
                tmp, fps=cfg.fps, codec="libx264", pixelformat="yuv420p", macro_block_size=16, ffmpeg_log_level="error"
            )
            try:
                states = panel_states(result)
                flown_points = _flown_points(result, flown)
                dt = cfg.speedup / cfg.fps
                for step, state in zip(result.history, states, strict=False):
                    traj = step.trajectory
                    if len(traj) == 0:
                        continue
                    path_xy = flown.pos_m[: flown_points[state.flown_steps], :2]
                    panel, maps = _state_panels(state, path_xy, truth, grid, cfg, u_max)
                    times = np.arange(traj.t_s[0], traj.t_s[-1] + 1e-9, dt)
                    for t in times if len(times) else traj.t_s[:1]:
                        i = int(np.clip(np.searchsorted(traj.t_s, t), 0, len(traj) - 1))
                        _chase_view(renderer, data, flown, traj.pos_m[i], traj.quat_wxyz[i], t)
                        add_path(
                            renderer.scene,
                            np.array([traj.pos_m[i], step.candidates_m[step.chosen]]),
                            (1, 0.2, 0.2, 1),
                            2,
                        )
                        chase = renderer.render().copy()
                        frame_panel = panel.copy()
                        _dot(frame_panel, maps, grid, traj.pos_m[i, :2], (255, 40, 40))
                        last_frame = _compose(chase, frame_panel)
                        writer.append_data(last_frame)
                if len(flown):
                    # the end, held: the final belief beside the drone where it stopped
                    panel, maps = _state_panels(states[-1], flown.pos_m[:, :2], truth, grid, cfg, u_max)
                    _chase_view(renderer, data, flown, flown.pos_m[-1], flown.quat_wxyz[-1], flown.t_s[-1])
                    frame_panel = panel.copy()
                    _dot(frame_panel, maps, grid, flown.pos_m[-1, :2], (255, 40, 40))
                    last_frame = _compose(renderer.render().copy(), frame_panel)
                    for _ in range(round(cfg.end_hold_s * cfg.fps)):
                        writer.append_data(last_frame)
            finally:
                writer.close()
    finally:
        renderer.close()
    if poster_path is not None:
        buffer = io.BytesIO()
        imageio.imwrite(buffer, last_frame, format="png")
        atomic_write_bytes(poster_path, buffer.getvalue())
    return out


def belief_png(
    truth: np.ndarray, mean: np.ndarray, uncertainty: np.ndarray, grid: GridSpec, path_xy: np.ndarray
) -> bytes:
    """A PNG of the final truth / mean / uncertainty panels with the flown path (for summaries)."""
    image, _ = _panels(truth, mean, uncertainty, grid, path_xy, None, None, "", 480, uncertainty_scale(uncertainty))
    buffer = io.BytesIO()
    imageio.imwrite(buffer, image, format="png")
    return buffer.getvalue()
