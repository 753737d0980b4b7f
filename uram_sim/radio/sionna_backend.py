"""Sionna RT backend: city → Mitsuba scene → converged planar radio maps.

**Scene.** The ground is a rectangle of ITU very dry ground. Each building is the closed,
watertight union of its cuboid boxes (diffraction only finds edges between faces that
share vertices inside one mesh). One mesh has one material, so with the default
``"concrete_brick"`` materials each building mesh is cut by a horizontal plane
``roof_band_m`` below its roof into two open pieces: the walls (ITU concrete) and the roof
with the top band of the walls (ITU brick). The cut is flat, so its edges are free edges
that do not diffract (``edge_diffraction=False``), while the roof edges (inside the brick
piece) and the vertical corners (inside both) keep their wedges. Two closed meshes (a
body and a roof slab) would instead add a spurious diffracting edge at the seam.
``"concrete"`` keeps one closed all-concrete mesh per building, for comparison.

**Maps.** One planar ``RadioMapSolver`` call per layer (its mesh-surface branch loses most
first-order diffraction in sionna-rt 2.2.0). Rays leave each transmitter on a fixed
Fibonacci lattice and the solver's seed only changes diffraction sampling, so
independent runs rotate each transmitter by a random rotation (its pattern is
isotropic). The field is the mean linear gain over ``runs`` independent runs; the two
halves of the runs give the convergence figures (RMS dB difference and the fraction of
cells that have a ray in one half and not the other, at half the sample budget).
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from uram_sim.city.grid import GridSpec
from uram_sim.city.mesh import city_meshes, ground_mesh
from uram_sim.city.model import City
from uram_sim.fileio import atomic_write_bytes, atomic_write_text
from uram_sim.radio.field import valid_cells
from uram_sim.radio.llvm import import_sionna_rt

MATERIALS = {
    "concrete_brick": {"walls": "concrete", "roofs": "brick", "ground": "very_dry_ground"},
    "concrete": {"walls": "concrete", "roofs": "concrete", "ground": "very_dry_ground"},
}


@dataclass(frozen=True)
class RadioConfig:
    """Ray-tracing settings (the paper's Table "Ray Tracing Simulation Parameters" as defaults).

    Attributes:
        frequency_hz: Carrier frequency [Hz].
        tx_power_dbm: Transmit power [dBm] (metadata: path gain does not depend on it).
        max_depth: Most interactions per path.
        diffraction: First-order wedge diffraction.
        refraction: Transmission through walls.
        diffuse_reflection: Diffuse scattering.
        samples_per_tx: Rays per transmitter over all runs.
        runs: Independent runs (random lattice rotations) the samples are split into; at
            least 2 to measure convergence.
        materials: ``"concrete_brick"`` (concrete walls, brick roofs) or ``"concrete"``.
        roof_band_m: Height of the brick piece below the roof [m].
        tx_per_call: Transmitters traced together in one solver call.
        thickness_m: Material thickness for the ITU models [m].
        scattering_coefficient: Share of reflected energy scattered diffusely (0–1); only
            matters with ``diffuse_reflection`` (the ITU models themselves scatter nothing).
    """

    frequency_hz: float = 2.4e9
    tx_power_dbm: float = 0.0
    max_depth: int = 3
    diffraction: bool = True
    refraction: bool = False
    diffuse_reflection: bool = False
    samples_per_tx: int = 10_000_000
    runs: int = 2
    materials: str = "concrete_brick"
    roof_band_m: float = 0.3
    tx_per_call: int = 5
    thickness_m: float = 0.2
    scattering_coefficient: float = 0.0

    def __post_init__(self) -> None:
        if self.materials not in MATERIALS:
            raise ValueError(f"materials must be one of {', '.join(MATERIALS)}, got {self.materials!r}")
        if self.runs < 1 or self.samples_per_tx < self.runs:
            raise ValueError(f"need runs >= 1 and samples_per_tx >= runs, got {self.runs}, {self.samples_per_tx}")
        if self.tx_per_call < 1:
            raise ValueError(f"tx_per_call must be >= 1, got {self.tx_per_call}")


def _split_at(mesh: trimesh.Trimesh, z: float) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The parts of a closed mesh below and above the plane at height ``z`` (open, uncapped)."""
    below = trimesh.intersections.slice_mesh_plane(mesh, plane_normal=[0, 0, -1], plane_origin=[0, 0, z], cap=False)
    above = trimesh.intersections.slice_mesh_plane(mesh, plane_normal=[0, 0, 1], plane_origin=[0, 0, z], cap=False)
    for part in (below, above):
        part.merge_vertices()  # slicing duplicates vertices; diffraction needs faces that share them
    return below, above


def write_mitsuba_scene(city: City, folder: str | Path, config: RadioConfig | None = None) -> Path:
    """Write ``scene.xml`` and its PLY meshes into ``folder``; returns the XML path."""
    cfg = config or RadioConfig()
    mats = MATERIALS[cfg.materials]
    folder = Path(folder)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    shapes: list[tuple[str, str]] = []

    def add(name: str, mesh: trimesh.Trimesh, material: str) -> None:
        atomic_write_bytes(folder / "meshes" / f"{name}.ply", mesh.export(file_type="ply", encoding="binary"))
        shapes.append((name, material))

    x0, y0, x1, y1 = city.extent_m
    add("ground", ground_mesh(city.extent_m, margin_m=0.5 * max(x1 - x0, y1 - y0)), mats["ground"])
    by_id = {b.id: b for b in city.buildings}
    for k, (name, mesh) in enumerate(city_meshes(city, "boxes").items()):
        if name == "ground":
            continue
        b = by_id[name[len("building_") :]]
        if mats["roofs"] == mats["walls"]:
            add(f"b{k}", mesh, mats["walls"])
            continue
        band = min(cfg.roof_band_m, 0.5 * (b.height_m - b.min_height_m))
        walls, roof = _split_at(mesh, b.height_m - band)
        add(f"b{k}_walls", walls, mats["walls"])
        add(f"b{k}_roof", roof, mats["roofs"])
    bsdfs = "".join(
        f'<bsdf type="itu-radio-material" id="itu_{m}"><string name="type" value="{m}"/>'
        f'<float name="thickness" value="{cfg.thickness_m}"/>'
        f'<float name="scattering_coefficient" value="{cfg.scattering_coefficient}"/></bsdf>\n'
        for m in sorted(set(mats.values()))
    )
    body = "".join(
        f'<shape type="ply" id="{n}"><string name="filename" value="meshes/{n}.ply"/>'
        f'<ref id="itu_{m}" name="bsdf"/></shape>\n'
        for n, m in shapes
    )
    xml = folder / "scene.xml"
    atomic_write_text(xml, f'<scene version="2.1.0">\n{bsdfs}{body}</scene>\n')
    return xml


def random_rotation_ypr(rng: np.random.Generator) -> tuple[float, float, float]:
    """A uniformly random rotation as Sionna's (yaw, pitch, roll) [rad]."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return yaw, pitch, roll


@dataclass
class TraceResult:
    """Path gains of a scene's transmitters and how well they converged."""

    gain_db: np.ndarray  # (T, layers, H, W)
    convergence: dict[str, list[float]]
    seconds: float
    solver_seconds: float
    metadata: dict[str, Any]


def _to_db(linear: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.where(linear > 0, 10 * np.log10(np.maximum(linear, 1e-300)), -np.inf).astype(np.float32)


def convergence_figures(half_a: np.ndarray, half_b: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """RMS dB difference on valid cells that both halves reach, and the flip fraction of valid cells."""
    a, b = half_a[valid], half_b[valid]
    both = (a > 0) & (b > 0)
    rms = float(np.sqrt(np.mean((10 * np.log10(a[both]) - 10 * np.log10(b[both])) ** 2))) if both.any() else math.nan
    flips = float(np.mean((a > 0) != (b > 0))) if a.size else math.nan
    return rms, flips


class SionnaTracer:
    """Computes radio maps of cities with Sionna RT (kernels stay warm across scenes).

    Args:
        config: Ray-tracing settings.
        threads: Threads Dr.Jit runs the solver's kernels on while this tracer traces (``None``:
            as Dr.Jit is set, by default every core). On one thread a trace is the same bit for
            bit from its seed (on one machine and software); on more, the solver's parallel
            atomic writes order the wedges it found for diffraction as the threads happen to
            run, so the same seed may sample other diffraction points (on a uram-150 scene, 5
            transmitters at 1e6 rays: 0 to 199 cells reached in one trace and not the other,
            up to 55 dB apart where both were reached; without diffraction, 1e-5 dB apart, the
            order of atomic additions; ``scripts/radio_reproducibility.py``).
    """

    def __init__(self, config: RadioConfig | None = None, threads: int | None = None) -> None:
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be at least 1 (or None for Dr.Jit's own count), got {threads}")
        self.config = config or RadioConfig()
        self.threads = threads
        self.rt = import_sionna_rt()
        import drjit as dr
        import mitsuba as mi

        self.dr, self.mi = dr, mi
        self._solver = self.rt.RadioMapSolver()

    def _load(self, city: City, folder: Path):
        rt, cfg = self.rt, self.config
        scene = rt.load_scene(str(write_mitsuba_scene(city, folder, cfg)))
        scene.frequency = cfg.frequency_hz
        scene.tx_array = rt.PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
        scene.rx_array = rt.PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
        # ITU materials ignore a scattering coefficient given in the XML: set it on the objects
        for material in scene.radio_materials.values():
            material.scattering_coefficient = float(cfg.scattering_coefficient)
        return scene

    def solve_layer(self, scene, grid: GridSpec, z_m: float, samples: int, seed: int) -> np.ndarray:
        """One planar call: linear path gain ``(T, H, W)`` on ``grid`` at height ``z_m``."""
        mi, cfg = self.mi, self.config
        x0, y0, x1, y1 = grid.extent_m
        rm = self._solver(
            scene,
            center=mi.Point3f(float((x0 + x1) / 2), float((y0 + y1) / 2), float(z_m)),
            orientation=mi.Point3f(0.0, 0.0, 0.0),
            size=mi.Point2f(float(x1 - x0), float(y1 - y0)),
            cell_size=mi.Point2f(float(grid.cell_m), float(grid.cell_m)),
            samples_per_tx=int(samples),
            max_depth=cfg.max_depth,
            los=True,
            specular_reflection=True,
            diffuse_reflection=cfg.diffuse_reflection,
            refraction=cfg.refraction,
            diffraction=cfg.diffraction,
            edge_diffraction=False,
            seed=int(seed),
        )
        gain = np.asarray(rm.path_gain.numpy(), dtype=np.float64)
        centers = np.asarray(rm.cell_centers.numpy())  # (ny, nx, 3)
        if gain.shape[1:] != grid.shape:
            raise RuntimeError(f"Sionna returned a {gain.shape[1:]} map for a {grid.shape} grid")
        # our row 0 is the southern edge; follow Sionna's cell centres, whatever their order
        if centers[0, 0, 1] > centers[-1, 0, 1]:
            gain = gain[:, ::-1]
        if centers[0, 0, 0] > centers[0, -1, 0]:
            gain = gain[:, :, ::-1]
        return gain

    def trace(self, city: City, tx_positions_m: np.ndarray, grid: GridSpec, seed: int) -> TraceResult:
        """Converged path gain [dB] ``(T, layers, H, W)`` for the transmitters of one scene, on
        the tracer's ``threads`` (Dr.Jit's thread count is the process's: it is set back after)."""
        before = self.dr.thread_count()
        if self.threads is None or self.threads == before:
            return self._trace(city, tx_positions_m, grid, seed)
        self.dr.set_thread_count(self.threads)
        try:
            return self._trace(city, tx_positions_m, grid, seed)
        finally:
            self.dr.set_thread_count(before)

    def _trace(self, city: City, tx_positions_m: np.ndarray, grid: GridSpec, seed: int) -> TraceResult:
        cfg, mi, rt = self.config, self.mi, self.rt
        t_start = time.perf_counter()
        solver_s = 0.0
        tx_positions_m = np.asarray(tx_positions_m, dtype=float).reshape(-1, 3)
        n_tx, n_layers = len(tx_positions_m), len(grid.layer_heights_m)
        runs = np.zeros((cfg.runs, n_tx, n_layers, *grid.shape))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5105]))
        per_run = cfg.samples_per_tx // cfg.runs
        with tempfile.TemporaryDirectory(prefix="uram-radio-") as tmp:
            scene = self._load(city, Path(tmp))
            for start in range(0, n_tx, cfg.tx_per_call):
                batch = range(start, min(n_tx, start + cfg.tx_per_call))
                txs = []
                for i in batch:
                    p = tx_positions_m[i]
                    tx = rt.Transmitter(
                        f"tx{i}",
                        position=mi.Point3f(float(p[0]), float(p[1]), float(p[2])),
                        power_dbm=float(cfg.tx_power_dbm),
                    )
                    scene.add(tx)
                    txs.append(tx)
                for r in range(cfg.runs):
                    for tx in txs:
                        tx.orientation = mi.Point3f(*random_rotation_ypr(rng))
                    call_seed = int(rng.integers(0, 2**31 - 1))
                    for li, z in enumerate(grid.layer_heights_m):
                        t0 = time.perf_counter()
                        runs[r, batch.start : batch.stop, li] = self.solve_layer(scene, grid, z, per_run, call_seed)
                        solver_s += time.perf_counter() - t0
                for tx in txs:
                    scene.remove(tx.name)
        mean = runs.mean(axis=0)
        valid = valid_cells(city, grid)
        conv: dict[str, list[float]] = {"rms_db_half": [], "flip_fraction_half": []}
        if cfg.runs >= 2:
            a, b = runs[0::2].mean(axis=0), runs[1::2].mean(axis=0)
            for i in range(n_tx):
                rms, flips = convergence_figures(a[i], b[i], valid)
                conv["rms_db_half"].append(round(rms, 4))
                conv["flip_fraction_half"].append(round(flips, 6))
        meta = {
            "radio": asdict(self.config),
            "materials": MATERIALS[cfg.materials],
            "seed": int(seed),
            "software": {
                "sionna-rt": version("sionna-rt"),
                "mitsuba": version("mitsuba"),
                "drjit": version("drjit"),
            },
            "variant": mi.variant(),
            "drjit_threads": int(self.dr.thread_count()),
            "samples_per_run": int(per_run),
        }
        return TraceResult(_to_db(mean), conv, time.perf_counter() - t_start, solver_s, meta)
