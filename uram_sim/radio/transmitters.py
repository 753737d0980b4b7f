"""Transmitter positions: 25 candidates per scene, reproducible from the scene seed.

The candidates mix rooftop-mounted transmitters (a 3 m mast on a roof, at least 2 m from
the roof edge) and street-level ones (2–6 m above the ground, at least 3 m from every
building). A building here is its footprint together with its cuboid boxes, which the ray
tracer and the physics are built from. The k-th candidate is rooftop when ``k % 5`` is 1
or 3, so every prefix of the list keeps the same mix (2 in 5 rooftop): a build that
computes the first N candidates is extended, not redone, by a later build with more. No transmitter is within 1 m of a
reconstruction layer (a slice at the transmitter's own height is poorly sampled).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, box

from uram_sim.city.cuboids import cuboid_city, ground_taken
from uram_sim.city.model import City

CANDIDATES_PER_SCENE = 25


@dataclass(frozen=True)
class TransmitterConfig:
    """How candidates are placed.

    Attributes:
        count: Candidates per scene.
        mast_m: Least height of a rooftop mast above the roof [m] (drawn up to 2 m more).
        street_height_m: Range of street-level heights [m].
        street_clearance_m: Least distance from a street-level transmitter to a building [m].
        roof_margin_m: Least distance from a rooftop transmitter to its roof's edge [m].
        edge_margin_m: Least distance from any transmitter to the scene's edge [m].
        layer_clearance_m: Least vertical distance to a reconstruction layer [m].
    """

    count: int = CANDIDATES_PER_SCENE
    mast_m: float = 3.0
    street_height_m: tuple[float, float] = (2.0, 6.0)
    street_clearance_m: float = 3.0
    roof_margin_m: float = 2.0
    edge_margin_m: float = 10.0
    layer_clearance_m: float = 1.0


@dataclass(frozen=True)
class Transmitter:
    """A transmitter candidate: position [m] and kind (``"rooftop"`` or ``"street"``)."""

    position_m: tuple[float, float, float]
    kind: str


def _is_rooftop(k: int) -> bool:
    return k % 5 in (1, 3)


def place_transmitters(
    city: City, seed: int, layer_heights_m: tuple[float, ...], config: TransmitterConfig | None = None
) -> list[Transmitter]:
    """The candidate transmitters of a scene, in their fixed order.

    Args:
        city: The scene.
        seed: The scene seed; the same seed gives the same list.
        layer_heights_m: Reconstruction layers to keep clear of [m].
        config: Placement settings.
    """
    cfg = config or TransmitterConfig()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E57]))
    x0, y0, x1, y1 = city.extent_m
    m = cfg.edge_margin_m
    inner = box(x0 + m, y0 + m, x1 - m, y1 - m)
    # the buildings as the radio mesh and the physics have them: their cuboid boxes, which can
    # reach past a footprint (a courtyard block's one box fills the yard), and the footprints
    cuboids = cuboid_city(city)
    boxes = cuboids.plan_by_building()
    taken = ground_taken(city, cuboids)
    blocked = shapely.union_all([f.buffer(cfg.street_clearance_m) for f in taken]) if taken else None
    streets = inner.difference(blocked) if blocked is not None else inner
    roofs = []
    for b in city.buildings:
        if b.id not in boxes:
            continue
        core = boxes[b.id].buffer(-cfg.roof_margin_m).intersection(inner)
        if core.area > 4.0:
            roofs.append((core, b.height_m))
    weights = np.array([r[0].area for r in roofs], dtype=float)
    out: list[Transmitter] = []
    k = 0
    while len(out) < cfg.count:
        want_roof = _is_rooftop(k) and len(roofs) > 0
        for _ in range(10_000):
            if want_roof:
                core, roof_h = roofs[int(rng.choice(len(roofs), p=weights / weights.sum()))]
                region, z = core, roof_h + float(rng.uniform(cfg.mast_m, cfg.mast_m + 2.0))
            else:
                region, z = streets, float(rng.uniform(*cfg.street_height_m))
            if region.is_empty:
                raise RuntimeError(f"city {city.name!r}: no free street area for a street-level transmitter")
            bx0, by0, bx1, by1 = region.bounds
            x, y = float(rng.uniform(bx0, bx1)), float(rng.uniform(by0, by1))
            if (
                region.contains(Point(x, y))
                and all(abs(z - h) >= cfg.layer_clearance_m for h in layer_heights_m)
                and cuboids.box_holding((x, y, z)) is None  # a taller neighbour's box can reach over a roof
            ):
                out.append(Transmitter((round(x, 3), round(y, 3), round(z, 3)), "rooftop" if want_roof else "street"))
                break
        else:
            raise RuntimeError(
                f"city {city.name!r}: could not place transmitter #{k} ({'rooftop' if want_roof else 'street'})"
            )
        k += 1
    return out


def transmitters_inside_buildings(city: City, positions_m: Iterable[Sequence[float]]) -> dict[int, str]:
    """The transmitters (by index) that sit inside a building's cuboid boxes, with the
    building's id: the ray tracer would trace them from within a closed box."""
    cub = cuboid_city(city)
    out = {}
    for k, p in enumerate(positions_m):
        holder = cub.box_holding(p)
        if holder is not None:
            out[k] = holder.building_id
    return out
