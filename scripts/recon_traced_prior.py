"""What a ray-traced prior from the transmitter the samples point to would score.

The second trace of a field, from its true transmitter through the scene's own city, scores
0.43 × the plain GP at 2 % i.i.d. (``scripts/truth_noise_floor.py``, session 38): physics
that knows the transmitter and the buildings beats the issue's bar (0.6 × the GP) by far,
where a UNet given the true position as free-space inputs reached 0.96 × (session 11). An
observation holds neither. This diagnostic takes the offline benchmark's observations
(``uram-sim bench recon --max-maps N --iid 0.02 --geometry 1`` observes the same cells with the
same noise), locates the transmitter from the samples with the free-space prior's search
(``uram_sim.recon.free_space.locate_transmitter``), refines the position by a pattern search
that traces candidates and keeps the one whose trace fits the samples best, and traces the
field from there with the dataset's own Sionna RT settings, through one of three cities:

- ``--city height-map`` (the default): what the observation shows, a box on each rectangle of
  observed 4 m cells of one roof height; cells inside those boxes, which no ray reaches, take
  the nearest outside cell's value;
- ``--city oriented``: the same height map, with each patch of one roof height fitted by oriented
  boxes (up to six, at any angle) that rasterise back to it, so that walls keep an angle the
  cells square off (:func:`city_from_oriented_boxes`; ``--scene-yaws`` adds a pass at the
  scene's prevailing yaws, ``--geometry-only`` scores the boxes against the scene's own in
  ``geometry.csv`` and ``geometry.md`` and traces nothing);
- ``--city true``: the scene's own city, which no observation holds (an upper bound);
  ``--perturb-shift-m`` and ``--perturb-rotate-deg`` move and turn each of its buildings at
  random first, which measures how exactly the walls must stand.

It scores, per position (``located``, and ``true`` for the bound):

- ``tracer[P]``: the trace itself as the mean;
- ``tracer[P]+affine``: ``a + b·trace`` fitted to the samples by least squares;
- ``tracer[P]+gp``: the affine trace plus a GP fitted by likelihood (``gp_ml``, as session 13
  kriged the UNet's residuals) to the samples' residuals, so the samples correct the trace
  around them;

beside the plain GP and the shipped UNet on the same observations. Writes ``rows.csv`` (one row
per field and predictor: RMSE, per-layer RMSE, the position error, seconds), one field's rows
at a time so that an interrupted run continues, and ``summary.md`` (mean over fields, the
ratio to the GP and the paired difference to it), atomically. On more than one Dr.Jit thread
the traces are not bit-reproducible (``docs/bench/radio-reproducibility/``), so a rerun moves
the figures a little; ``--drjit-threads 1`` makes it reproducible at half the speed on 2 cores.
Nothing here ships: a located, refined trace costs 30–40 s, where a belief update has 20 ms.

    .venv/bin/python scripts/recon_traced_prior.py --max-maps 12 --out-dir docs/bench/recon-traced-prior/height-map-city
    .venv/bin/python scripts/recon_traced_prior.py --max-maps 12 --city true \\
        --out-dir docs/bench/recon-traced-prior/scene-city
    .venv/bin/python scripts/recon_traced_prior.py --max-maps 12 --city oriented \\
        --out-dir docs/bench/recon-traced-prior/oriented-boxes
    .venv/bin/python scripts/recon_traced_prior.py --max-maps 12 --city true --positions true --refine-m '' \\
        --perturb-shift-m 1 --out-dir docs/bench/recon-traced-prior/scene-city-moved-1m-0deg
"""

from __future__ import annotations

import argparse
import csv
import inspect
import io
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import torch
from scipy import ndimage
from shapely import affinity
from shapely.geometry import Point, Polygon
from shapely.geometry import box as square

from uram_sim.bench.recon_offline import (
    OfflineBenchConfig,
    belief_metrics,
    benchmark_fields,
    call_seed,
    observe_field,
    seed_reconstructor,
)
from uram_sim.city.cityfile import load_city
from uram_sim.city.cuboids import Box, cuboid_city
from uram_sim.city.grid import GridSpec
from uram_sim.city.model import Building, City
from uram_sim.city.raster import rasterize_city
from uram_sim.fileio import atomic_write_text
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import normalize_gain_db
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer
from uram_sim.recon.belief import Observation
from uram_sim.recon.free_space import FreeSpaceConfig, locate_transmitter
from uram_sim.recon.registry import make_reconstructor
from uram_sim.recon.train import free_space_for_dataset, load_maps

SETTING = ("iid", 0.02, 1.0)  # the headline: 2 % i.i.d., full geometry
CITY_WORDS = {
    "height-map": "the city the height map shows",
    "oriented": "oriented boxes fitted to the height map",
    "true": "the scene's own city",
}
SEED_OFFSET = 2_000_003  # far from the build's seeds and from truth_noise_floor's
# rasterize_city's samples per cell edge, so that a fit is scored as the city rasterises
RASTER_SAMPLES = inspect.signature(rasterize_city).parameters["supersample"].default
YAWS_RAD = np.radians(np.arange(0.0, 90.0, 1.0))
BOX, CELL = "oriented box", "cell square"  # the "piece" tag of city_from_oriented_boxes' buildings
GROUND, LOWER = -1, -2  # kinds of the cells around a roof patch: the ground's, or a lower building's


def columns(layers: int) -> list[str]:
    return [
        "map",
        "scene",
        "tx",
        "split",
        "predictor",
        "rmse",
        *(f"rmse_layer{k}" for k in range(layers)),
        "tx_error_m",
        "s",
    ]


def field_sources(manifest: dict, scene_ids: list[str]) -> list[tuple[dict, int]]:
    """(scene, transmitter) of each loaded map, from the maps' scene ids: a scene's maps are
    its transmitters in order (:func:`~uram_sim.recon.train.load_maps`)."""
    scenes = {s["id"]: s for s in manifest["scenes"]}
    seen: dict[str, int] = {}
    out = []
    for sid in scene_ids:
        out.append((scenes[sid], seen.get(sid, 0)))
        seen[sid] = seen.get(sid, 0) + 1
    return out


def height_map_rectangles(height_m: np.ndarray) -> list[tuple[int, int, int, int, float]]:
    """``(row0, col0, row1, col1, height)`` rectangles (ends exclusive) that tile the cells of
    ``height_m`` above 0, each of one height: runs along a row, merged with the same run in the
    rows after."""
    open_runs: dict[tuple[int, int, float], int] = {}  # (col0, col1, height) -> first row
    out = []
    rows, _ = height_m.shape
    for r in range(rows + 1):
        runs = set()
        if r < rows:
            line = height_m[r]
            c = 0
            while c < len(line):
                if line[c] > 0:
                    e = c
                    while e + 1 < len(line) and line[e + 1] == line[c]:
                        e += 1
                    runs.add((c, e + 1, float(line[c])))
                    c = e + 1
                else:
                    c += 1
        for run in list(open_runs):
            if run not in runs:
                out.append((open_runs.pop(run), run[0], r, run[1], run[2]))
        for run in runs:
            open_runs.setdefault(run, r)
    return out


def city_from_height_map(height_m: np.ndarray, observed: np.ndarray, grid: Any, like: City) -> City:
    """The city an observation shows: a box on each rectangle of observed cells of one roof
    height, in the grid's frame, with ``like``'s name and extent. Rectangles, because the
    tracer meshes each building as its cuboid approximation (at most four boxes), which would
    blur a merged footprint."""
    x0, y0 = grid.origin_m
    c = grid.cell_m
    shown = np.where(observed, height_m, 0.0)
    buildings = [
        Building(f"h{k}", square(x0 + c0 * c, y0 + r0 * c, x0 + c1 * c, y0 + r1 * c), h)
        for k, (r0, c0, r1, c1, h) in enumerate(height_map_rectangles(shown))
    ]
    return like.with_buildings(buildings, source=f"height map of {like.name}")


def raster_samples(cells_rc: np.ndarray, grid: GridSpec) -> np.ndarray:
    """``(N, S, 2)`` the raster's sample points [m] in each cell ``(row, col)``."""
    x0, y0 = grid.origin_m
    c = grid.cell_m
    off = (np.arange(RASTER_SAMPLES) + 0.5) / RASTER_SAMPLES
    px = x0 + (cells_rc[:, 1, None, None] + off[None, None, :]) * c
    py = y0 + (cells_rc[:, 0, None, None] + off[None, :, None]) * c
    px, py = np.broadcast_arrays(px, py)
    return np.stack([px.reshape(len(cells_rc), -1), py.reshape(len(cells_rc), -1)], -1)


def roof_patches(height_m: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """Per 4-connected patch of one roof height: its cells, the cells around it (within two cells
    of its bounding box, not higher) with their kind, and the height."""
    out = []
    for h in np.unique(height_m[height_m > 0]):
        lab, n = ndimage.label(height_m == h)
        for k in range(1, n + 1):
            m = lab == k
            rows, cols = np.nonzero(m)
            near = np.zeros_like(m)
            near[max(0, rows.min() - 2) : rows.max() + 3, max(0, cols.min() - 2) : cols.max() + 3] = True
            around = np.argwhere(near & ~m & (height_m <= h))
            kind = np.where(height_m[tuple(around.T)] > 0, LOWER, GROUND)
            out.append((np.argwhere(m), around, kind, float(h)))
    return out


def box_hits(points: torch.Tensor, boxes: torch.Tensor, soft_m: float = 0.0) -> torch.Tensor:
    """Inside-ness ``(N, S, K)`` of ``points`` (torch ``(N, S, 2)``) in ``boxes`` (torch ``(K, 5)``:
    centre x, y, half sizes along and across yaw, yaw): 0/1, or a sigmoid over ``soft_m`` [m]."""
    cs, sn = torch.cos(boxes[:, 4]), torch.sin(boxes[:, 4])
    d = points[:, :, None, :] - boxes[None, None, :, :2]
    u = d[..., 0] * cs + d[..., 1] * sn
    v = -d[..., 0] * sn + d[..., 1] * cs
    if soft_m == 0:
        return ((boxes[:, 2] - u.abs() > 0) & (boxes[:, 3] - v.abs() > 0)).double()
    return torch.sigmoid((boxes[:, 2] - u.abs()) / soft_m) * torch.sigmoid((boxes[:, 3] - v.abs()) / soft_m)


def margins(points: torch.Tensor, want: torch.Tensor, boxes: torch.Tensor, soft_m: float = 0.0) -> torch.Tensor:
    """Per cell, how far the union of ``boxes`` is inside what the raster shows (> 0: it
    rasterises as shown): a patch cell (``want`` 1) half covered, a ground cell less than half,
    a lower building's cell touched at no sample."""
    union = 1 - torch.prod(1 - box_hits(points, boxes, soft_m), dim=2)
    return cell_margins(union.mean(1), union.max(1).values, want)


def cell_margins(cover: torch.Tensor, top: torch.Tensor, want: torch.Tensor) -> torch.Tensor:
    """:func:`margins` from each cell's covered share ``cover`` and its most covered sample
    ``top`` (along dimension 0, any shape after it)."""
    want = want.reshape(-1, *[1] * (cover.dim() - 1))
    return torch.where(want > 0, cover - 0.5, torch.where(want == GROUND, 0.5 - cover, 0.5 - top))


def box_around(points_xy: np.ndarray, yaw: float, pad_m: float) -> np.ndarray:
    """The box at ``yaw`` around ``points_xy`` (M, 2), each side ``pad_m`` past the outermost."""
    cs, sn = np.cos(yaw), np.sin(yaw)
    u = points_xy[:, 0] * cs + points_xy[:, 1] * sn
    v = -points_xy[:, 0] * sn + points_xy[:, 1] * cs
    uc, vc = (u.max() + u.min()) / 2, (v.max() + v.min()) / 2
    return np.array([uc * cs - vc * sn, uc * sn + vc * cs, np.ptp(u) / 2 + pad_m, np.ptp(v) / 2 + pad_m, yaw])


def best_box(
    centres_xy: np.ndarray, points: torch.Tensor, want: torch.Tensor, cell_m: float, yaws_rad: np.ndarray
) -> np.ndarray:
    """Of the boxes around ``centres_xy`` at each of ``yaws_rad`` (padded by 0, ¼ or ½ a cell), the
    one under which the fewest cells break what the raster shows."""
    cands = np.array([box_around(centres_xy, yaw, pad) for yaw in yaws_rad for pad in (0, cell_m / 4, cell_m / 2)])
    hits = box_hits(points, torch.tensor(cands))  # (cells, samples, candidates): each candidate alone
    broken = (cell_margins(hits.mean(1), hits.max(1).values, want) <= 0).sum(0)
    return cands[int(torch.argmin(broken))]


def refine(
    points: torch.Tensor, want: torch.Tensor, boxes: np.ndarray, turn: bool = True, steps: int = 150
) -> np.ndarray:
    """``boxes`` moved, sized and (with ``turn``) turned by Adam so that they rasterise as shown:
    a logistic loss on the cells' margins, the cells around the patch weighted 3 ×, so that the
    boxes err inwards, where a cell of its own can fill what they miss."""
    centre = torch.tensor(boxes[:, :2], requires_grad=True)
    log_half = torch.tensor(np.log(np.maximum(boxes[:, 2:4], 0.3)), requires_grad=True)
    yaw = torch.tensor(boxes[:, 4:], requires_grad=turn)
    weight = torch.where(want > 0, 1.0, 3.0)
    opt = torch.optim.Adam([centre, log_half] + ([yaw] if turn else []), lr=0.05)
    for _ in range(steps):
        b = torch.cat([centre, torch.exp(log_half), yaw], dim=1)
        loss = (weight * torch.nn.functional.softplus(-20 * margins(points, want, b, soft_m=0.25))).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return torch.cat([centre, torch.exp(log_half), yaw], dim=1).numpy()


def fit_patch(
    cells: np.ndarray,
    around: np.ndarray,
    kind: np.ndarray,
    grid: GridSpec,
    yaws_rad: np.ndarray = YAWS_RAD,
    turn: bool = True,
    max_boxes: int = 6,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Oriented boxes ``(K, 5)`` for one roof patch (:func:`roof_patches`) and the patch cells
    they leave uncovered, or ``None`` where they spill onto a cell around it. Greedy: each round
    puts a box on the largest connected piece of the cells still uncovered, at the yaw of
    ``yaws_rad`` (by default every degree) under which it breaks the fewest cells, and refines
    all the boxes together (turning them too, with ``turn``); it stops when at most one cell
    in twenty is uncovered, or at ``max_boxes``."""
    points = torch.tensor(raster_samples(np.concatenate([cells, around]), grid))
    want = torch.tensor(np.concatenate([np.ones(len(cells)), kind]).astype(float))
    centres_xy = np.stack([xy[tuple(cells.T)] for xy in grid.cell_centers()], -1)
    boxes = np.zeros((0, 5))
    missed = np.ones(len(cells), bool)
    n = len(cells)
    while missed.any() and len(boxes) < max_boxes:
        mask = np.zeros(grid.shape, bool)
        mask[tuple(cells[missed].T)] = True
        lab, count = ndimage.label(mask)
        piece = lab[tuple(cells.T)] == 1 + int(np.argmax(ndimage.sum(mask, lab, range(1, count + 1))))
        # the new box is placed on its piece alone: the patch's other cells neither count for it nor against it
        keep = np.concatenate([piece, np.ones(len(around), bool)])
        boxes = np.vstack([boxes, best_box(centres_xy[piece], points[keep], want[keep], grid.cell_m, yaws_rad)])
        boxes = refine(points, want, boxes, turn)
        m = margins(points, want, torch.tensor(boxes)).numpy()
        missed = m[:n] <= 0
        if missed.sum() <= n // 20:
            break
    if (m[n:] <= 0).any():
        return None
    return boxes, cells[missed]


def city_from_oriented_boxes(
    height_m: np.ndarray, observed: np.ndarray, grid: GridSpec, like: City, scene_yaws: bool = False
) -> City:
    """The city an observation shows, with the walls turned as its roofs suggest: per 4-connected
    patch of one observed roof height, up to six oriented boxes fitted so that they rasterise
    back to the patch (:func:`fit_patch`); the patch cells they miss, and every cell of a patch
    no boxes fit without spilling onto its neighbours, as cell squares. So the city rasterises
    to the height map as :func:`city_from_height_map`'s does, save where boxes and squares of one
    patch together cover a neighbour's cell, but a wall can stand at any angle.

    With ``scene_yaws``, a second pass fits each patch again with its boxes held at the
    scene's prevailing yaws (:func:`prevailing_yaws` of the first pass's boxes, ± 3° in 1°
    steps), and keeps that fit where it covers as many of the patch's cells: a street grid
    turns the buildings of a block, or of a whole procedural scene, alike, which one patch's
    few cells cannot show."""
    x0, y0 = grid.origin_m
    c = grid.cell_m
    patches = roof_patches(np.where(observed, height_m, 0.0))
    fits = [fit_patch(cells, around, kind, grid) for cells, around, kind, _ in patches]
    prevailing = prevailing_yaws(fits) if scene_yaws else np.zeros(0)  # none where no patch took boxes
    if len(prevailing):
        near = np.radians(np.arange(-3.0, 4.0))
        yaws = np.unique(np.round((prevailing[:, None] + near).ravel() % (np.pi / 2), 6))
        for k, (cells, around, kind, _) in enumerate(patches):
            again = fit_patch(cells, around, kind, grid, yaws, turn=False)
            if fit_quality(again, len(cells)) >= fit_quality(fits[k], len(cells)):
                fits[k] = again
    buildings = []
    for (cells, _, _, h), fit in zip(patches, fits, strict=True):
        rest = cells if fit is None else fit[1]
        pieces = [] if fit is None else [oriented_rectangle(*box) for box in fit[0]]
        pieces += [square(x0 + j * c, y0 + i * c, x0 + (j + 1) * c, y0 + (i + 1) * c) for i, j in rest]
        buildings += [
            Building(f"o{len(buildings) + k}", piece, h, tags={"piece": BOX if k < len(pieces) - len(rest) else CELL})
            for k, piece in enumerate(pieces)
        ]
    return like.with_buildings(buildings, source=f"oriented boxes fitted to the height map of {like.name}")


def oriented_boxes(city: City) -> list[Polygon]:
    """The plans of :func:`city_from_oriented_boxes`' oriented boxes, without its cell squares."""
    return [b.footprint for b in city.buildings if b.tags.get("piece") == BOX]


def fit_quality(fit: tuple[np.ndarray, np.ndarray] | None, cells: int) -> int:
    """How many of a patch's ``cells`` a :func:`fit_patch` result covers by boxes (0 for none)."""
    return 0 if fit is None else cells - len(fit[1])


def prevailing_yaws(fits: list[tuple[np.ndarray, np.ndarray] | None], share: float = 0.15) -> np.ndarray:
    """The yaws [rad, modulo 90°] at which at least ``share`` of the fitted boxes' plan area
    stands within ±2°: the peaks of the area's histogram in 1° bins, smoothed over 5 bins, each
    taken as the area-weighted mean of the boxes' yaws within 3° of it."""
    boxes = np.concatenate([f[0] for f in fits if f is not None] or [np.zeros((0, 5))])
    if not len(boxes):
        return np.zeros(0)
    degrees = np.degrees(boxes[:, 4]) % 90
    area = 4 * boxes[:, 2] * boxes[:, 3]
    histogram = np.histogram(degrees, bins=90, range=(0, 90), weights=area)[0]
    smooth = sum(np.roll(histogram, k) for k in range(-2, 3))
    peaks = (smooth >= np.roll(smooth, 1)) & (smooth > np.roll(smooth, -1)) & (smooth >= share * area.sum())
    out = []
    for peak in np.flatnonzero(peaks) + 0.5:
        off = (degrees - peak + 45) % 90 - 45  # signed, modulo 90°
        near = np.abs(off) <= 3
        out.append((peak + np.average(off[near], weights=area[near])) % 90)
    return np.radians(np.array(out))


def oriented_rectangle(cx: float, cy: float, half_along: float, half_across: float, yaw_rad: float) -> Polygon:
    """The plan rectangle of a box ``(centre x, y, half sizes along and across yaw, yaw)`` [m, rad]."""
    return affinity.translate(
        affinity.rotate(square(-half_along, -half_across, half_along, half_across), yaw_rad, (0, 0), True), cx, cy
    )


def off_grid_deg(angle_rad: float) -> float:
    """How far [deg, 0–45] walls at ``angle_rad`` stand from the nearest multiple of 90°."""
    off = np.degrees(angle_rad) % 90
    return float(min(off, 90 - off))


def yaw_off_deg(plan: Polygon, yaw_rad: float) -> float:
    """How far [deg, 0–45] the walls of the rectangle ``plan`` are turned from ``yaw_rad``, modulo 90°."""
    (x0, y0), (x1, y1) = np.asarray(plan.exterior.coords)[:2]
    return off_grid_deg(np.arctan2(y1 - y0, x1 - x0) - yaw_rad)


def fitted_geometry(city: City, scene_boxes: Sequence[Box], shown_height_m: np.ndarray, grid: GridSpec) -> dict:
    """How :func:`city_from_oriented_boxes`'s ``city`` stands against the scene's own boxes: the
    median yaw error of its oriented boxes (each against the scene box it overlaps most), the
    height map's (every box at 0°), the share of the built area in oriented boxes, and how many
    cells it rasterises otherwise than ``shown_height_m``."""
    tree = shapely.STRtree([b.polygon for b in scene_boxes])
    fitted = oriented_boxes(city)
    errors = []
    for plan in fitted:
        near = tree.query(plan)
        if len(near):
            best = max(near, key=lambda k: plan.intersection(scene_boxes[k].polygon).area)
            errors.append(yaw_off_deg(plan, scene_boxes[best].yaw_rad))
    built = sum(b.footprint.area for b in city.buildings)
    return {
        "oriented_boxes": len(fitted),
        "cell_squares": len(city.buildings) - len(fitted),
        "oriented_area_share": sum(f.area for f in fitted) / built if built else 0.0,
        "yaw_error_deg_median": float(np.median(errors)) if errors else float("nan"),
        "height_map_yaw_error_deg_median": float(np.median([off_grid_deg(b.yaw_rad) for b in scene_boxes])),
        "cells_off": int((rasterize_city(city, grid).height_m != shown_height_m).sum()),
    }


def perturbed_city(
    city: City, shift_m: float, rotate_deg: float, transmitter_m: np.ndarray, seed: int
) -> tuple[City, int]:
    """``city`` with each building moved by ``(dx, dy)`` drawn uniformly in ``±shift_m`` [m]
    and turned about its footprint's centroid by an angle drawn uniformly in ``±rotate_deg``
    [deg], so that its walls keep their shape but stand up to about ``shift_m`` from where
    they are. A building that would then hold the transmitter (``transmitter_m``, the city's
    frame, with half a metre to spare) stays where it is. Returns the city and how many
    buildings stayed."""
    if shift_m == 0 and rotate_deg == 0:
        return city, 0
    rng = np.random.default_rng(seed)
    tx = Point(transmitter_m[:2])
    moved, kept = [], 0
    for b in city.buildings:
        dx, dy = rng.uniform(-shift_m, shift_m, 2)
        angle = rng.uniform(-rotate_deg, rotate_deg)
        fp = affinity.translate(affinity.rotate(b.footprint, angle, origin="centroid"), dx, dy)
        if fp.buffer(0.5).contains(tx) and transmitter_m[2] < b.height_m + 0.5:
            fp, kept = b.footprint, kept + 1
        moved.append(replace(b, footprint=fp))
    return city.with_buildings(moved, source=f"{city.name}, each building moved ±{shift_m:g} m, ±{rotate_deg:g}°"), kept


def shown_heights(
    obs: Observation, city: City, cell_m: float | None
) -> tuple[tuple[GridSpec, np.ndarray, np.ndarray], np.ndarray]:
    """``((grid, roof heights, cells seen), heights at the observation's cell centres)`` of what
    a city is rebuilt from: the observation's height map, or with ``cell_m`` the scene's boxes
    rasterised at that cell size [m] (which no observation holds), all seen."""
    if not cell_m:
        return (obs.grid, obs.height_m, obs.height_observed), obs.height_m
    fine = fine_grid(obs.grid, cell_m)
    fine_height = rasterize_city(cuboid_city(city).boxes, fine).height_m
    return (fine, fine_height, np.ones(fine.shape, bool)), at_cell_centres(fine_height, fine, obs.grid)


def fine_grid(grid: GridSpec, cell_m: float) -> GridSpec:
    """``grid``'s extent in cells of ``cell_m`` [m] (which must divide the grid's cell)."""
    if cell_m <= 0 or abs(grid.cell_m / cell_m - round(grid.cell_m / cell_m)) > 1e-9:
        raise ValueError(f"--city-cell-m {cell_m:g}: give a cell that divides the grid's {grid.cell_m:g} m (2, 1, 0.5)")
    return GridSpec.covering(grid.extent_m, cell_m, grid.layer_heights_m)


def at_cell_centres(fine_values: np.ndarray, fine: GridSpec, grid: GridSpec) -> np.ndarray:
    """``fine_values`` on ``fine`` read at the centres of ``grid``'s cells."""
    k = round(grid.cell_m / fine.cell_m)
    return fine_values[k // 2 :: k, k // 2 :: k]


def fill_inside_buildings(prior: np.ndarray, height_m: np.ndarray, layer_heights_m: tuple[float, ...]) -> np.ndarray:
    """``prior`` ``(L, H, W)`` with each layer's cells inside a building of the height map (the
    height above the layer) set to the nearest cell's outside: a 4 m cell is a building cell
    when a footprint covers half of it, so a few per cent of the valid cells low down are inside
    the height map's city, and no ray reaches them there."""
    out = prior.copy()
    for k, z in enumerate(layer_heights_m):
        inside = height_m > z
        if inside.any() and not inside.all():
            _, (rows, cols) = ndimage.distance_transform_edt(inside, return_indices=True)
            out[k] = prior[k][rows, cols]
    return out


def affine_fit(prior: np.ndarray, obs: Observation) -> tuple[float, float, float]:
    """``(a, b, squared residual)`` of ``a + b·prior`` fitted to the observed cells by least squares."""
    seen = obs.radio_observed
    x, y = prior[seen], obs.radio[seen]
    (a, b), *_ = np.linalg.lstsq(np.stack([np.ones_like(x), x], axis=1), y, rcond=None)
    return float(a), float(b), float(np.sum((y - a - b * x) ** 2))


def refine_position(
    tracer: SionnaTracer,
    city: City,
    start_m: np.ndarray,
    obs: Observation,
    origin: np.ndarray,
    seed: int,
    steps_m: tuple[float, ...],
) -> np.ndarray:
    """From ``start_m`` (map frame), a pattern search: each round traces the 3 × 3 × 3
    positions ``step`` apart horizontally (half that vertically) around the best so far in one
    call, and keeps the one whose trace an affine map fits to the samples best."""
    best = np.asarray(start_m, float)
    heights = obs.height_m
    cell = obs.grid.cell_m
    rows, cols = heights.shape
    unit = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    for r, step in enumerate(steps_m):
        cands = best + unit * np.array([step, step, step / 2])
        i = np.clip((cands[:, 1] // cell).astype(int), 0, rows - 1)
        j = np.clip((cands[:, 0] // cell).astype(int), 0, cols - 1)
        cands = cands[(cands[:, 2] > 1.5) & (cands[:, 2] > heights[i, j] + 0.5)]
        if not len(cands):  # every candidate inside a building or at the ground: keep the position
            break
        gains = tracer.trace(city, cands + origin, obs.grid, seed=seed + r).gain_db
        best = cands[int(np.argmin([affine_fit(normalize_gain_db(g), obs)[2] for g in gains]))]
    return best


def affine_to_samples(prior: np.ndarray, obs: Observation) -> np.ndarray:
    """``a + b·prior`` fitted to the observed cells by least squares."""
    a, b, _ = affine_fit(prior, obs)
    return a + b * prior


def kriged(prior: np.ndarray, obs: Observation, residual_gp: Any) -> np.ndarray:
    """``prior`` plus a GP's mean fitted to the samples' residuals to it."""
    seen = obs.radio_observed
    residuals = replace(obs, radio=np.where(seen, obs.radio - prior, 0).astype(np.float32))
    return prior + residual_gp.reconstruct(residuals).mean


def scores(mean: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    m = belief_metrics(mean, np.ones_like(mean), truth, valid)
    return {k: m[k] for k in ("rmse", *(f"rmse_layer{k}" for k in range(len(truth))))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", default="uram-150")
    p.add_argument(
        "--max-maps", type=int, default=12, help="test fields, spread as `bench recon --max-maps` picks them"
    )
    p.add_argument("--rays", type=float, default=1e6, help="rays per trace (the dataset's own: 1e7 rl, 4e7 eval)")
    p.add_argument("--positions", default="located,true", help="comma-separated: located, true")
    p.add_argument(
        "--city",
        choices=("height-map", "oriented", "true"),
        default="height-map",
        help="trace through the city the observed height map shows (boxes on its cells), oriented boxes fitted "
        "to it, or the scene's own",
    )
    p.add_argument(
        "--city-cell-m",
        type=float,
        help="with --city height-map or oriented: rasterise the scene's boxes at this cell size [m] instead of "
        "taking the observation's height map (which no observation holds below the grid's cell; full geometry only)",
    )
    p.add_argument(
        "--scene-yaws",
        action="store_true",
        help="with --city oriented: fit each roof patch again at the scene's prevailing yaws, kept where as good",
    )
    p.add_argument(
        "--geometry-only",
        action="store_true",
        help="with --city oriented: fit the boxes and score them against the scene's own (geometry.csv, "
        "geometry.md), tracing nothing",
    )
    p.add_argument(
        "--perturb-shift-m",
        type=float,
        default=0.0,
        help="with --city true: move each building by up to this much in x and y [m], drawn from the scene's seed",
    )
    p.add_argument(
        "--perturb-rotate-deg",
        type=float,
        default=0.0,
        help="with --city true: turn each building about its centroid by up to this angle [deg]",
    )
    p.add_argument(
        "--refine-m",
        default="8,4,2",
        help="steps [m] of the trace-based pattern search after the located position ('' for none)",
    )
    p.add_argument("--refine-rays", type=float, default=2e5, help="rays per candidate of the pattern search")
    p.add_argument("--unet", default="bayes_unet", help="the UNet to score beside the GP (a reconstructor spec)")
    p.add_argument(
        "--drjit-threads",
        type=int,
        help="Dr.Jit threads for the traces (default: every core, whose traces are not bit-reproducible; 1 is)",
    )
    p.add_argument("--out-dir", required=True)
    args = p.parse_args(argv)
    positions = [v for v in args.positions.split(",") if v]
    if not positions or set(positions) - {"located", "true"}:
        p.error(f"--positions {args.positions!r}: give located, true or both")
    if args.geometry_only and args.city != "oriented":
        p.error(f"--geometry-only scores fitted oriented boxes: give --city oriented, not {args.city}")
    if args.scene_yaws and args.city != "oriented":
        p.error(f"--scene-yaws fits oriented boxes: give --city oriented, not {args.city}")
    if args.city_cell_m and args.city == "true":
        p.error(f"--city-cell-m {args.city_cell_m:g} rasterises the scene for --city height-map or oriented, not true")
    perturbing = args.perturb_shift_m > 0 or args.perturb_rotate_deg > 0
    if min(args.perturb_shift_m, args.perturb_rotate_deg) < 0:
        p.error("--perturb-shift-m and --perturb-rotate-deg: give sizes of 0 or more")
    if perturbing and (args.city != "true" or args.positions != "true"):
        p.error(
            "--perturb-shift-m / --perturb-rotate-deg move the scene's own buildings: give --city true --positions true"
        )
    try:
        steps_m = tuple(float(v) for v in args.refine_m.split(",") if v)
    except ValueError:
        p.error(f"--refine-m {args.refine_m!r}: give steps in metres separated by commas (8,4,2), or '' for none")
    if any(step <= 0 for step in steps_m):
        p.error(f"--refine-m {args.refine_m!r}: every step must be above 0 m")
    torch.manual_seed(0)

    folder = dataset_dir(args.dataset)
    manifest = load_manifest(folder)
    maps, grid = load_maps(args.dataset, splits=("rl", "eval"))
    index = field_sources(manifest, maps.scene)
    bench = OfflineBenchConfig(dataset=args.dataset, max_maps=args.max_maps)
    picked = benchmark_fields(len(maps.target), args.max_maps)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if args.geometry_only:  # no tracer, no reconstructor
        geometry = []
        for n, i in enumerate(picked, start=1):
            scene, _ = index[i]
            obs, _ = observe_field(maps, grid, i, SETTING, bench)
            city = load_city(folder / scene["city"])
            (shown_grid, height_m, observed), _ = shown_heights(obs, city, args.city_cell_m)
            fitted = city_from_oriented_boxes(height_m, observed, shown_grid, city, scene_yaws=args.scene_yaws)
            scene_boxes = cuboid_city(city).boxes
            geometry.append(
                {"map": i, "scene": scene["id"], "source": scene["source"]}
                | fitted_geometry(fitted, scene_boxes, np.where(observed, height_m, 0), shown_grid)
            )
            print(f"[{n}/{len(picked)}] field {i}: {geometry[-1]}", flush=True)
        write_geometry(out, geometry, args.scene_yaws, shown_grid.cell_m)
        return 0
    free_space = free_space_for_dataset(FreeSpaceConfig(), args.dataset, grid)
    radio = replace(RadioConfig(**manifest["config"]["radio"]), samples_per_tx=int(args.rays), runs=1)
    tracer = SionnaTracer(radio, threads=args.drjit_threads)
    searcher = SionnaTracer(
        replace(radio, samples_per_tx=int(args.refine_rays), tx_per_call=27), threads=args.drjit_threads
    )
    compared = {name: make_reconstructor(name) for name in ("gp", args.unet)}
    residual_gp = make_reconstructor("gp_ml")
    header = columns(len(grid.layer_heights_m))
    origin = np.array([*grid.origin_m, 0.0])

    table = out / "rows.csv"
    if table.is_file() and next(csv.reader(table.read_text().splitlines())) != header:
        raise ValueError(f"{table} has other columns than this script writes; give another --out-dir")
    done = {int(r["map"]) for r in csv.DictReader(table.read_text().splitlines())} if table.is_file() else set()
    if not table.is_file():
        with table.open("w", newline="") as f:
            csv.writer(f).writerow(header)
    for n, i in enumerate(picked, start=1):
        if i in done:
            continue
        scene, t = index[i]
        truth, valid = maps.target[i], maps.valid[i]
        obs, _ = observe_field(maps, grid, i, SETTING, bench)
        city = load_city(folder / scene["city"])
        (shown_grid, height_m, observed), inside_height_m = shown_heights(obs, city, args.city_cell_m)
        if args.city == "height-map":
            city = city_from_height_map(height_m, observed, shown_grid, city)
        elif args.city == "oriented":
            t_fit = time.perf_counter()
            city = city_from_oriented_boxes(height_m, observed, shown_grid, city, scene_yaws=args.scene_yaws)
            fitted = len(oriented_boxes(city))
            print(
                f"field {i}: {fitted} oriented boxes and {len(city.buildings) - fitted} cell squares fitted in "
                f"{time.perf_counter() - t_fit:.0f} s",
                flush=True,
            )
        elif perturbing:
            city, kept = perturbed_city(
                city,
                args.perturb_shift_m,
                args.perturb_rotate_deg,
                maps.transmitter_m[i] + origin,
                scene["seed"] + SEED_OFFSET + 7919 * t,
            )
            if kept:
                print(f"field {i}: {kept} building(s) left in place, the transmitter beside them", flush=True)
        base = {"map": i, "scene": scene["id"], "tx": t, "split": scene["split"]}
        rows = []
        for name, rec in compared.items():
            seed_reconstructor(rec, call_seed(bench.seed, i, SETTING, name))  # the benchmark's draws
            t0 = time.perf_counter()
            mean = rec.reconstruct(obs).mean
            rows.append(
                base
                | {"predictor": name, **scores(mean, truth, valid), "tx_error_m": "", "s": time.perf_counter() - t0}
            )
        for mode in positions:
            t0 = time.perf_counter()
            if mode == "true":
                tx = maps.transmitter_m[i]
            else:
                radio_t, mask_t = (torch.from_numpy(np.asarray(a)) for a in (obs.radio, obs.radio_observed))
                tx = locate_transmitter(radio_t, mask_t, torch.from_numpy(obs.height_m), free_space).numpy()
                if steps_m:
                    tx = refine_position(
                        searcher, city, tx, obs, origin, scene["seed"] + SEED_OFFSET + 100 * t, steps_m
                    )
            error_m = float(np.linalg.norm(tx - maps.transmitter_m[i]))
            gain_db = tracer.trace(city, (tx + origin)[None], grid, seed=scene["seed"] + SEED_OFFSET + t).gain_db[0]
            trace_s = time.perf_counter() - t0
            prior = normalize_gain_db(gain_db).astype(np.float32)
            if args.city in ("height-map", "oriented"):
                prior = fill_inside_buildings(prior, inside_height_m, grid.layer_heights_m)
            affine = affine_to_samples(prior, obs)
            t1 = time.perf_counter()
            with_gp = kriged(affine, obs, residual_gp)
            gp_s = time.perf_counter() - t1
            for suffix, mean, s in (
                ("", prior, trace_s),
                ("+affine", affine, trace_s),
                ("+gp", with_gp, trace_s + gp_s),
            ):
                rows.append(
                    base
                    | {
                        "predictor": f"tracer[{mode}]{suffix}",
                        **scores(mean, truth, valid),
                        "tx_error_m": error_m,
                        "s": s,
                    }
                )
        with table.open("a", newline="") as f:  # one field's rows at a time: a crash loses at most that field
            csv.DictWriter(f, header).writerows(rows)
        by = {r["predictor"]: r["rmse"] for r in rows}
        off = {r["predictor"]: r["tx_error_m"] for r in rows}
        print(
            f"[{n}/{len(picked)}] field {i} ({scene['id']} tx {t}): GP {by['gp']:.4f}, "
            + ", ".join(f"{k} {v:.4f}" for k, v in by.items() if k.startswith("tracer"))
            + (f" (located {off['tracer[located]']:.1f} m off)" if "located" in positions else ""),
            flush=True,
        )
    search = (
        f"refined by a trace-based pattern search of steps {args.refine_m} m at {args.refine_rays:.0e} rays a candidate"
        if steps_m
        else "as the free-space search gave it"
    )
    city_words = (
        f"the scene's boxes rasterised at {args.city_cell_m:g} m"
        + (", fitted by oriented boxes" if args.city == "oriented" else "")
        if args.city_cell_m
        else CITY_WORDS[args.city]
    ) + (", a second pass at the scene's prevailing yaws" if args.scene_yaws else "")
    if perturbing:
        city_words += (
            f", each building moved by up to ±{args.perturb_shift_m:g} m in x and y and turned by up to "
            f"±{args.perturb_rotate_deg:g}°"
        )
    how = f"traced through {city_words} at {args.rays:.0e} rays" + (
        f"; the located position {search}" if "located" in positions else ""
    )
    write_summary(out, picked, how, grid.layer_heights_m)
    return 0


def write_summary(out: Path, picked: list[int], how: str, layer_heights_m: tuple[float, ...]) -> None:
    rows = [r for r in csv.DictReader((out / "rows.csv").read_text().splitlines()) if int(r["map"]) in picked]
    by: dict[str, dict[int, dict[str, str]]] = {}
    for r in rows:
        by.setdefault(r["predictor"], {})[int(r["map"])] = r
    gp = by["gp"]
    lines = [
        "# A ray-traced prior from the located transmitter (2 % i.i.d., full geometry)\n",
        f"{len(gp)} test fields, the offline benchmark's observations (`scripts/recon_traced_prior.py`), {how}. "
        "Mean over fields; the paired difference to the GP is mean ± 95 % CI (1.96 standard errors).\n",
        "| predictor | fields | RMSE | ÷ GP | paired − GP | "
        + " / ".join(f"{h:g}" for h in layer_heights_m)
        + " m | position error m (median) | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    gp_mean = np.mean([float(r["rmse"]) for r in gp.values()])
    for name, fields in by.items():
        common = sorted(set(fields) & set(gp))
        e = np.array([float(fields[m]["rmse"]) for m in common])
        d = e - np.array([float(gp[m]["rmse"]) for m in common])
        ci = 1.96 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        layers = " / ".join(
            f"{np.mean([float(fields[m][f'rmse_layer{k}']) for m in common]):.4f}" for k in range(len(layer_heights_m))
        )
        errors = [float(fields[m]["tx_error_m"]) for m in common if fields[m]["tx_error_m"]]
        where = f"{np.median(errors):.1f}" if errors else "–"
        seconds = np.mean([float(fields[m]["s"]) for m in common])
        lines.append(
            f"| {name} | {len(common)} | {e.mean():.4f} | {e.mean() / gp_mean:.2f} | {d.mean():+.4f} ± {ci:.4f} | "
            f"{layers} | {where} | {seconds:.2f} |"
        )
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


def write_geometry(out: Path, rows: list[dict], scene_yaws: bool, cell_m: float) -> None:
    """``geometry.csv`` (a row a field, :func:`fitted_geometry`) and ``geometry.md`` (the same as a table)."""
    table = io.StringIO()
    writer = csv.DictWriter(table, list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(out / "geometry.csv", table.getvalue())
    how = "with a second pass at the scene's prevailing yaws" if scene_yaws else "one pass"
    md = [
        f"# Oriented boxes fitted to the {cell_m:g} m height map ({how}), against the scene's own boxes\n",
        "`scripts/recon_traced_prior.py --city oriented --geometry-only`. Yaw errors are modulo 90°, each fitted box "
        "against the scene box it overlaps most; the height map's boxes all stand at 0°.\n",
        "| field | source | yaw off, fitted boxes (median °) | yaw off, height map's boxes (median °) | "
        "oriented boxes | cell squares | built area in oriented boxes | cells rasterised otherwise |",
        "|---|---|---|---|---|---|---|---|",
    ]
    md += [
        f"| {r['map']} | {r['source']} | {r['yaw_error_deg_median']:.1f} | "
        f"{r['height_map_yaw_error_deg_median']:.1f} | "
        f"{r['oriented_boxes']} | {r['cell_squares']} | {r['oriented_area_share']:.2f} | {r['cells_off']} |"
        for r in rows
    ]
    atomic_write_text(out / "geometry.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    raise SystemExit(main())
