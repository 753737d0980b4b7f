"""Cuboid approximation: each footprint becomes one or a few oriented boxes.

The paper approximates buildings as cuboids, and MuJoCo collides meshes as convex
hulls, so boxes are also what physics needs. For each footprint we pick a dominant
orientation, rasterise the footprint in that frame, and cover it greedily with the
largest axis-aligned rectangles of inside cells (non-overlapping), keeping the fewest
boxes that reach the target IoU. A single minimum rotated rectangle is also tried, as
it is the better one-box answer for nearly rectangular footprints.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from uram_sim.city.model import Building, City


@dataclass(frozen=True)
class Box:
    """An oriented box: a rectangle in plan, extruded between two heights.

    Attributes:
        center_xy_m: Plan centre ``(x, y)`` [m].
        size_xy_m: Edge lengths ``(along yaw, across yaw)`` [m].
        yaw_rad: Rotation of the first edge from the x axis (counter-clockwise) [rad].
        z_min_m: Bottom height [m].
        z_max_m: Top height [m].
        building_id: Id of the building it approximates.
    """

    center_xy_m: tuple[float, float]
    size_xy_m: tuple[float, float]
    yaw_rad: float
    z_min_m: float
    z_max_m: float
    building_id: str

    @property
    def polygon(self) -> Polygon:
        """The box's plan rectangle [m]."""
        cx, cy = self.center_xy_m
        hx, hy = self.size_xy_m[0] / 2, self.size_xy_m[1] / 2
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Polygon(
            [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
        )

    @property
    def center_m(self) -> tuple[float, float, float]:
        """3D centre ``(x, y, z)`` [m]."""
        return (*self.center_xy_m, 0.5 * (self.z_min_m + self.z_max_m))

    @property
    def half_size_m(self) -> tuple[float, float, float]:
        """Half edge lengths ``(along yaw, across yaw, vertical)`` [m] (MuJoCo's box size)."""
        return (self.size_xy_m[0] / 2, self.size_xy_m[1] / 2, 0.5 * (self.z_max_m - self.z_min_m))


@dataclass(frozen=True)
class CuboidConfig:
    """Settings of the cuboid approximation.

    Attributes:
        max_boxes: Most boxes per building.
        target_iou: Stop adding boxes once the union reaches this IoU with the footprint.
        raster_cells: Cells along the longer side of the footprint's raster in the box frame.
        min_box_edge_m: Boxes thinner than this are not added [m].
    """

    max_boxes: int = 4
    target_iou: float = 0.92
    raster_cells: int = 64
    min_box_edge_m: float = 1.0

    def __post_init__(self) -> None:
        if self.max_boxes < 1:
            raise ValueError(f"max_boxes must be >= 1, got {self.max_boxes}")
        if not 0 < self.target_iou <= 1:
            raise ValueError(f"target_iou must be in (0, 1], got {self.target_iou}")


def iou(a: shapely.Geometry, b: shapely.Geometry) -> float:
    """Intersection over union of two plan shapes."""
    union = a.union(b).area
    return float(a.intersection(b).area / union) if union > 0 else 0.0


def _candidate_angles(poly: Polygon) -> list[float]:
    """Orientations to try [rad]: the minimum rectangle's and the length-weighted edge mode."""
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)
    e = rect[1] - rect[0]
    angles = [math.atan2(e[1], e[0]) % (math.pi / 2)]
    ring = np.asarray(poly.exterior.coords)
    d = np.diff(ring, axis=0)
    lengths = np.hypot(d[:, 0], d[:, 1])
    if lengths.sum() > 0:
        theta = np.arctan2(d[:, 1], d[:, 0]) % (math.pi / 2)
        # circular mean on the 90°-periodic circle, weighted by edge length
        z = np.sum(lengths * np.exp(4j * theta))
        mode = (np.angle(z) / 4) % (math.pi / 2)
        if min(abs(mode - angles[0]), math.pi / 2 - abs(mode - angles[0])) > math.radians(1):
            angles.append(float(mode))
    return angles


def _largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int, int]:
    """Largest all-True axis-aligned rectangle of ``mask``: ``(area, r0, r1, c0, c1)``, half-open."""
    rows, cols = mask.shape
    # run[r, c]: consecutive True cells ending at row r in column c
    run = np.zeros(mask.shape, dtype=np.int32)
    acc = np.zeros(cols, dtype=np.int32)
    for r in range(rows):
        acc = np.where(mask[r], acc + 1, 0)
        run[r] = acc
    best = (0, 0, 0, 0, 0)
    window_min = run.copy()
    for width in range(1, cols + 1):
        if width > 1:
            window_min = np.minimum(window_min[:, :-1], run[:, width - 1 :])
        area = window_min * width
        flat = int(np.argmax(area))
        r, c = divmod(flat, area.shape[1])
        if area[r, c] > best[0]:
            height = int(window_min[r, c])
            best = (int(area[r, c]), r - height + 1, r + 1, c, c + width)
        if window_min.max() * cols <= best[0]:
            break
    return best


def _greedy_boxes(poly: Polygon, angle: float, cfg: CuboidConfig) -> list[Polygon]:
    """Non-overlapping rectangles covering ``poly`` in the frame rotated by ``angle``."""
    local = shapely.affinity.rotate(poly, -angle, origin=(0, 0), use_radians=True)
    x0, y0, x1, y1 = local.bounds
    cell = max(x1 - x0, y1 - y0) / cfg.raster_cells
    nx, ny = max(1, math.ceil((x1 - x0) / cell)), max(1, math.ceil((y1 - y0) / cell))
    xs = x0 + (np.arange(nx) + 0.5) * cell
    ys = y0 + (np.arange(ny) + 0.5) * cell
    gx, gy = np.meshgrid(xs, ys)
    inside = shapely.contains_xy(local, gx, gy)
    rects: list[Polygon] = []
    min_cells = cfg.min_box_edge_m / cell
    for _ in range(cfg.max_boxes):
        area, r0, r1, c0, c1 = _largest_rectangle(inside)
        if area == 0 or min(r1 - r0, c1 - c0) < min_cells:
            break
        inside[r0:r1, c0:c1] = False
        rect = shapely.geometry.box(x0 + c0 * cell, y0 + r0 * cell, x0 + c1 * cell, y0 + r1 * cell)
        rects.append(shapely.affinity.rotate(rect, angle, origin=(0, 0), use_radians=True))
    return rects


def _box_from_rect(rect: Polygon, building: Building) -> Box:
    xy = np.asarray(rect.exterior.coords)[:4]
    e0, e1 = xy[1] - xy[0], xy[2] - xy[1]
    centre = xy.mean(axis=0)
    return Box(
        center_xy_m=(float(centre[0]), float(centre[1])),
        size_xy_m=(float(np.hypot(*e0)), float(np.hypot(*e1))),
        yaw_rad=float(math.atan2(e0[1], e0[0])),
        z_min_m=building.min_height_m,
        z_max_m=building.height_m,
        building_id=building.id,
    )


def boxes_for_building(building: Building, config: CuboidConfig | None = None) -> tuple[Box, ...]:
    """The cuboid approximation of one building (1 to ``max_boxes`` boxes)."""
    cfg = config or CuboidConfig()
    fp = building.footprint
    best: tuple[float, int, list[Polygon]] = (-1.0, 0, [])
    candidates: list[list[Polygon]] = [[fp.minimum_rotated_rectangle]]
    for angle in _candidate_angles(fp):
        rects = _greedy_boxes(fp, angle, cfg)
        candidates.extend(rects[:k] for k in range(1, len(rects) + 1))
    for rects in candidates:
        if not rects:
            continue
        score = iou(shapely.union_all(rects), fp)
        reached = score >= cfg.target_iou
        # prefer: reaching the target with fewer boxes, then higher IoU
        key = (1.0 if reached else 0.0, -len(rects) if reached else score, score)
        if best[0] < 0 or key > best[1]:
            best = (score, key, rects)  # type: ignore[assignment]
    return tuple(_box_from_rect(r, building) for r in best[2])


@dataclass(frozen=True)
class CuboidCity:
    """A city's cuboid approximation with its fidelity.

    Attributes:
        boxes: All boxes of all buildings.
        iou_by_building: Plan IoU of each building's boxes against its footprint.
    """

    boxes: tuple[Box, ...]
    iou_by_building: dict[str, float]

    @property
    def mean_iou(self) -> float:
        """Mean plan IoU over buildings (NaN for no buildings)."""
        v = list(self.iou_by_building.values())
        return float(np.mean(v)) if v else math.nan

    @property
    def worst_iou(self) -> float:
        """Worst plan IoU over buildings (NaN for no buildings)."""
        v = list(self.iou_by_building.values())
        return float(np.min(v)) if v else math.nan

    def plan_by_building(self) -> dict[str, shapely.Geometry]:
        """Each building's boxes in plan (their union) [m]: the ground the radio mesh and the
        physics take, which reaches past the footprint where the boxes miss its shape (an
        L-shape's notch, a courtyard)."""
        by_building: dict[str, list[Polygon]] = {}
        for b in self.boxes:
            by_building.setdefault(b.building_id, []).append(b.polygon)
        return {k: shapely.union_all(v) for k, v in by_building.items()}

    def box_holding(self, point_m: Sequence[float]) -> Box | None:
        """The box that holds the point ``(x, y, z)`` [m] (its faces included), if any."""
        x, y, z = (float(v) for v in point_m)
        p = shapely.Point(x, y)
        for b in self.boxes:
            if b.z_min_m <= z <= b.z_max_m and b.polygon.intersects(p):
                return b
        return None


def boxes_iou(boxes: Sequence[Box], footprint: Polygon) -> float:
    """Plan IoU of the union of ``boxes`` against ``footprint``."""
    return iou(shapely.union_all([b.polygon for b in boxes]), footprint)


def cuboid_city(city: City | Iterable[Building], config: CuboidConfig | None = None) -> CuboidCity:
    """The cuboid approximation of every building of ``city``."""
    buildings = city.buildings if isinstance(city, City) else tuple(city)
    boxes: list[Box] = []
    scores: dict[str, float] = {}
    for b in buildings:
        bb = boxes_for_building(b, config)
        boxes.extend(bb)
        scores[b.id] = boxes_iou(bb, b.footprint)
    return CuboidCity(tuple(boxes), scores)


def ground_taken(city: City, cuboids: CuboidCity | None = None) -> list[shapely.Geometry]:
    """Per building of ``city``, the ground it takes in plan [m]: its footprint and its cuboid
    boxes (``cuboids``, by default the default approximation), which the radio mesh and the
    physics are built from and which can reach past the footprint."""
    plans = (cuboids or cuboid_city(city)).plan_by_building()
    return [b.footprint.union(plans[b.id]) if b.id in plans else b.footprint for b in city.buildings]
