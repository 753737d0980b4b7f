"""Procedural OSM-style cities: street grid → blocks → lots → footprints with heights.

The generator imitates how real OpenStreetMap tiles look at the 200 m scale of the
paper: a (rotated, jittered) street grid cuts the scene into blocks, blocks are split
into lots by recursive bisection across their long axis, and each lot carries one
building (rectangle, L, U or perimeter block with a courtyard) set back from the lot
edge. District styles set block sizes, lot sizes, setbacks, shapes and the height
distribution. Every random choice comes from ``numpy.random.default_rng(seed)``, so a
seed gives the same city, byte for byte.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass

import numpy as np
from shapely.geometry import Polygon, box

from uram_sim.city.model import Building, City, footprint_pieces


@dataclass(frozen=True)
class DistrictStyle:
    """How one kind of district is laid out.

    Attributes:
        name: Style name.
        block_size_m: Range of block edge lengths between streets [m].
        street_width_m: Width of the streets between blocks [m].
        lot_area_m2: Lots are bisected until their area is below a value drawn in this range [m²].
        lot_min_edge_m: A lot is not split if a half would be narrower than this [m].
        setback_m: Range of the gap between lot edge and building [m].
        build_probability: Chance that a lot carries a building.
        shape_weights: Relative weights of ``rect``, ``L``, ``U`` and ``courtyard`` footprints.
        height_median_m: Median building height [m] (log-normal).
        height_sigma: Log-normal shape parameter of the height (dimensionless).
        height_range_m: Heights are clipped to this range [m].
        floor_height_m: Heights are whole storeys of this height [m].
    """

    name: str
    block_size_m: tuple[float, float]
    street_width_m: float
    lot_area_m2: tuple[float, float]
    lot_min_edge_m: float
    setback_m: tuple[float, float]
    build_probability: float
    shape_weights: dict[str, float]
    height_median_m: float
    height_sigma: float
    height_range_m: tuple[float, float]
    floor_height_m: float = 3.0


DISTRICT_STYLES: dict[str, DistrictStyle] = {
    "downtown": DistrictStyle(
        "downtown",
        block_size_m=(55, 95),
        street_width_m=16,
        lot_area_m2=(700, 2200),
        lot_min_edge_m=14,
        setback_m=(1.0, 3.0),
        build_probability=0.9,
        shape_weights={"rect": 0.4, "L": 0.2, "U": 0.1, "courtyard": 0.3},
        height_median_m=24,
        height_sigma=0.4,
        height_range_m=(9, 120),
    ),
    "midrise": DistrictStyle(
        "midrise",
        block_size_m=(50, 85),
        street_width_m=14,
        lot_area_m2=(350, 1100),
        lot_min_edge_m=11,
        setback_m=(0.5, 3.5),
        build_probability=0.9,
        shape_weights={"rect": 0.5, "L": 0.3, "U": 0.15, "courtyard": 0.05},
        height_median_m=16,
        height_sigma=0.3,
        height_range_m=(6, 45),
    ),
    "residential": DistrictStyle(
        "residential",
        block_size_m=(40, 75),
        street_width_m=10,
        lot_area_m2=(220, 520),
        lot_min_edge_m=10,
        setback_m=(1.5, 4),
        build_probability=0.9,
        shape_weights={"rect": 0.7, "L": 0.3, "U": 0.0, "courtyard": 0.0},
        height_median_m=8,
        height_sigma=0.3,
        height_range_m=(3, 18),
    ),
    "industrial": DistrictStyle(
        "industrial",
        block_size_m=(90, 150),
        street_width_m=18,
        lot_area_m2=(1500, 6000),
        lot_min_edge_m=25,
        setback_m=(5, 14),
        build_probability=0.75,
        shape_weights={"rect": 0.6, "L": 0.25, "U": 0.15, "courtyard": 0.0},
        height_median_m=10,
        height_sigma=0.35,
        height_range_m=(4, 30),
    ),
}
DISTRICT_STYLES["campus"] = DISTRICT_STYLES["industrial"]
MIXED = "mixed"  # blocks take downtown → midrise → residential with distance from a random centre
STYLE_NAMES = (*DISTRICT_STYLES, MIXED)


@dataclass(frozen=True)
class ProceduralCityConfig:
    """Settings of :func:`generate_city`.

    Attributes:
        style: A name of :data:`DISTRICT_STYLES` or ``"mixed"``.
        seed: Seed of every random choice.
        size_m: ``(width, depth)`` of the scene [m]; the paper's scenes are 200 m × 200 m.
        block_size_m: Override of the style's block size range [m].
        street_width_m: Override of the style's street width [m].
        jitter_m: Each block corner moves by up to this much, so blocks are not perfect rectangles [m].
        rotation_deg: Rotation of the street grid [deg]; ``None`` draws it from the seed.
        min_building_area_m2: Pieces smaller than this after clipping to the scene are dropped [m²].
        name: City name; ``None`` gives ``"<style>-<seed>"``.
    """

    style: str = "midrise"
    seed: int = 0
    size_m: tuple[float, float] = (200.0, 200.0)
    block_size_m: tuple[float, float] | None = None
    street_width_m: float | None = None
    jitter_m: float = 2.0
    rotation_deg: float | None = None
    min_building_area_m2: float = 15.0
    name: str | None = None

    def __post_init__(self) -> None:
        if self.style not in STYLE_NAMES:
            raise ValueError(f"unknown district style {self.style!r}; choose one of {', '.join(STYLE_NAMES)}")
        if not all(v > 0 for v in self.size_m):
            raise ValueError(f"size_m must be two positive lengths [m], got {self.size_m!r}")
        if self.block_size_m is not None and not 10 <= self.block_size_m[0] <= self.block_size_m[1]:
            raise ValueError(
                f"block_size_m must be a range (lo, hi) with 10 <= lo <= hi [m], got {self.block_size_m!r}"
            )
        if self.street_width_m is not None and self.street_width_m < 0:
            raise ValueError(f"street_width_m must be >= 0 [m], got {self.street_width_m!r}")
        if self.jitter_m < 0:
            raise ValueError(f"jitter_m must be >= 0 [m], got {self.jitter_m!r}")


def _street_lines(
    rng: np.random.Generator, start: float, stop: float, block: tuple[float, float], street: float
) -> list[float]:
    """Centre-line positions of parallel streets covering ``[start, stop]`` [m]."""
    lines = [start - rng.uniform(0, block[1])]
    while lines[-1] < stop:
        lines.append(lines[-1] + rng.uniform(*block) + street)
    return lines


def _blocks(
    rng: np.random.Generator, cfg: ProceduralCityConfig, style: DistrictStyle, rotation_rad: float
) -> list[Polygon]:
    """City blocks (in world metres) of the rotated, jittered street grid over the scene."""
    w, h = cfg.size_m
    half_diag = 0.5 * math.hypot(w, h)
    block = cfg.block_size_m or style.block_size_m
    street = style.street_width_m if cfg.street_width_m is None else cfg.street_width_m
    us = _street_lines(rng, -half_diag, half_diag, block, street)
    vs = _street_lines(rng, -half_diag, half_diag, block, street)
    scene = box(0, 0, w, h)
    cos, sin = math.cos(rotation_rad), math.sin(rotation_rad)
    blocks = []
    for u0, u1 in itertools.pairwise(us):
        for v0, v1 in itertools.pairwise(vs):
            corners = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], dtype=float)
            inset = street / 2 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])
            corners = corners + inset + rng.uniform(-cfg.jitter_m, cfg.jitter_m, size=(4, 2))
            world = np.column_stack(
                [
                    w / 2 + cos * corners[:, 0] - sin * corners[:, 1],
                    h / 2 + sin * corners[:, 0] + cos * corners[:, 1],
                ]
            )
            poly = Polygon(world)
            if poly.is_valid and poly.intersects(scene):
                blocks.append(poly)
    return blocks


def _split_lots(rng: np.random.Generator, poly: Polygon, style: DistrictStyle) -> list[Polygon]:
    """Recursively bisect ``poly`` across its long axis until lots are small enough."""
    target = rng.uniform(*style.lot_area_m2)
    rect = poly.minimum_rotated_rectangle
    xy = np.asarray(rect.exterior.coords)[:4]
    e0, e1 = xy[1] - xy[0], xy[2] - xy[1]
    long_edge, short_edge = (e0, e1) if np.linalg.norm(e0) >= np.linalg.norm(e1) else (e1, e0)
    long_len = float(np.linalg.norm(long_edge))
    if poly.area <= target or long_len / 2 < style.lot_min_edge_m:
        return [poly]
    t = rng.uniform(0.35, 0.65)
    axis = long_edge / long_len
    # the cut is perpendicular to the long axis, through the point at fraction t along it
    origin = xy[0] if np.allclose(long_edge, e0) else xy[1]
    cut_at = origin + axis * long_len * t
    normal = short_edge / max(float(np.linalg.norm(short_edge)), 1e-9)
    far = 4 * (long_len + float(np.linalg.norm(short_edge)))
    half = Polygon(
        [
            cut_at - normal * far,
            cut_at + normal * far,
            cut_at + normal * far - axis * far,
            cut_at - normal * far - axis * far,
        ]
    )
    lots = []
    for piece in (poly.intersection(half), poly.difference(half)):
        for part in footprint_pieces(piece):
            if part.area > 1.0:
                lots.extend(_split_lots(rng, part, style))
    return lots


def _frame(poly: Polygon) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Oriented frame of ``poly``'s minimum rotated rectangle: origin, unit axes, lengths."""
    xy = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    e0, e1 = xy[1] - xy[0], xy[3] - xy[0]
    l0, l1 = float(np.linalg.norm(e0)), float(np.linalg.norm(e1))
    return xy[0], e0 / max(l0, 1e-9), e1 / max(l1, 1e-9), l0, l1


def _frame_rect(
    origin: np.ndarray, a: np.ndarray, b: np.ndarray, s0: float, s1: float, t0: float, t1: float
) -> Polygon:
    """Rectangle ``[s0, s1] × [t0, t1]`` in the frame (origin, a, b)."""
    pts = [origin + a * s + b * t for s, t in ((s0, t0), (s1, t0), (s1, t1), (s0, t1))]
    return Polygon(pts)


def _shape_footprint(rng: np.random.Generator, lot: Polygon, style: DistrictStyle) -> Polygon | None:
    """The building footprint on ``lot``: set back, then shaped as rect / L / U / courtyard."""
    base = lot.buffer(-rng.uniform(*style.setback_m), join_style="mitre")
    parts = footprint_pieces(base)
    if not parts:
        return None
    base = max(parts, key=lambda p: p.area).simplify(0.05)
    names = list(style.shape_weights)
    weights = np.array([style.shape_weights[n] for n in names], dtype=float)
    shape = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    origin, a, b, la, lb = _frame(base)
    if min(la, lb) < 6:
        shape = "rect"
    if shape == "L":
        cut = _frame_rect(origin, a, b, la * rng.uniform(0.4, 0.65), la + 1, lb * rng.uniform(0.4, 0.65), lb + 1)
        if rng.random() < 0.5:  # mirror: cut the other corner
            cut = _frame_rect(origin, a, b, -1, la * rng.uniform(0.35, 0.6), lb * rng.uniform(0.4, 0.65), lb + 1)
        base = base.difference(cut)
    elif shape == "U":
        s0 = la * rng.uniform(0.28, 0.38)
        base = base.difference(_frame_rect(origin, a, b, s0, la - s0, lb * rng.uniform(0.4, 0.6), lb + 1))
    elif shape == "courtyard":
        depth = rng.uniform(8, 14)
        if min(la, lb) > 2 * depth + 8:
            hole = base.buffer(-depth, join_style="mitre")
            if isinstance(hole, Polygon) and not hole.is_empty:
                base = Polygon(base.exterior.coords, [hole.exterior.coords])
    parts = footprint_pieces(base)
    return max(parts, key=lambda p: p.area) if parts else None


def _height(rng: np.random.Generator, style: DistrictStyle) -> float:
    h = style.height_median_m * math.exp(style.height_sigma * rng.standard_normal())
    h = min(max(h, style.height_range_m[0]), style.height_range_m[1])
    return float(max(1, round(h / style.floor_height_m)) * style.floor_height_m)


def _mixed_style(rng: np.random.Generator, block: Polygon, centre: np.ndarray, radius: float) -> DistrictStyle:
    d = float(np.hypot(*(np.asarray(block.centroid.coords[0]) - centre))) / radius + rng.normal(0, 0.15)
    if d < 0.45:
        return DISTRICT_STYLES["downtown"]
    return DISTRICT_STYLES["midrise"] if d < 0.9 else DISTRICT_STYLES["residential"]


def generate_city(config: ProceduralCityConfig | None = None) -> City:
    """Generate a procedural OSM-style city.

    Args:
        config: Generator settings; ``None`` uses :class:`ProceduralCityConfig` defaults.

    Returns:
        A validated :class:`City` with extent ``(0, 0, width, depth)``.
    """
    cfg = config or ProceduralCityConfig()
    rng = np.random.default_rng(cfg.seed)
    w, h = cfg.size_m
    rotation_deg = float(rng.uniform(0, 90)) if cfg.rotation_deg is None else float(cfg.rotation_deg)
    grid_style = DISTRICT_STYLES["midrise" if cfg.style == MIXED else cfg.style]
    centre = rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h])
    scene = box(0, 0, w, h)
    buildings: list[Building] = []
    for block in _blocks(rng, cfg, grid_style, math.radians(rotation_deg)):
        style = _mixed_style(rng, block, centre, 0.5 * math.hypot(w, h)) if cfg.style == MIXED else grid_style
        for lot in _split_lots(rng, block, style):
            if rng.random() > style.build_probability:
                continue
            footprint = _shape_footprint(rng, lot, style)
            if footprint is None:
                continue
            height = _height(rng, style)
            for piece in footprint_pieces(footprint.intersection(scene), cfg.min_building_area_m2):
                buildings.append(
                    Building(
                        id=f"p{len(buildings)}",
                        footprint=piece,
                        height_m=height,
                        tags={
                            "building": "yes",
                            "district": style.name,
                            "building:levels": str(round(height / style.floor_height_m)),
                        },
                    )
                )
    settings = asdict(cfg) | {"rotation_deg": round(rotation_deg, 6)}
    city = City(
        name=cfg.name or f"{cfg.style}-{cfg.seed}",
        extent_m=(0.0, 0.0, float(w), float(h)),
        buildings=tuple(buildings),
        source=f"procedural:{cfg.style} seed={cfg.seed}",
        attribution="procedural (uram-sim); no third-party data",
        metadata={"generator": "uram_sim.city.procedural", "config": settings},
    )
    city.validate()
    return city


__all__ = ["DISTRICT_STYLES", "STYLE_NAMES", "DistrictStyle", "ProceduralCityConfig", "generate_city"]
