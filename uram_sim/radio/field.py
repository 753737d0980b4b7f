"""Radio fields: path gain on a 3D grid, its views, and the shard file that stores them.

A :class:`RadioField` is the path gain [dB] from one transmitter on ``(layers, H, W)``
cells of a :class:`~uram_sim.city.grid.GridSpec`, ``-inf`` where no ray arrived.
A *shard* (``.npz``) holds all transmitters of one scene, quantised to 0.01 dB in int16
(``-32768`` = no ray), so a quantisation error is below 0.005 dB. Its SHA-256 is kept in
the dataset manifest and checked on load; writing is atomic.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.city.model import City
from uram_sim.city.raster import rasterize_city
from uram_sim.fileio import atomic_write_bytes, file_sha256

SHARD_FORMAT = "uram-sim.radio-shard"
SHARD_VERSION = 1
CENTI_DB = 100.0
NO_RAY = np.int16(-32768)
CLIP_DB = 150.0  # the paper's normalisation: path loss clipped to [0, 150] dB


class FieldFileError(ValueError):
    """A shard is missing, truncated, tampered with or of another version."""


@dataclass(frozen=True)
class RadioField:
    """Path gain from one transmitter on a 3D grid.

    Attributes:
        gain_db: ``(layers, H, W)`` float32 path gain [dB]; ``-inf`` where no ray arrived.
        grid: The grid (its ``layer_heights_m`` are the layers).
        tx_position_m: Transmitter position ``(x, y, z)`` [m].
        metadata: City id, transmitter power [dBm], frequency [Hz], materials, solver
            settings, samples, seed, software versions.
    """

    gain_db: np.ndarray
    grid: GridSpec
    tx_position_m: tuple[float, float, float]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        expected = (len(self.grid.layer_heights_m), *self.grid.shape)
        if self.gain_db.shape != expected:
            raise ValueError(f"gain_db has shape {self.gain_db.shape}, the grid needs {expected}")

    @property
    def has_ray(self) -> np.ndarray:
        """``(layers, H, W)`` True where a ray arrived."""
        return np.isfinite(self.gain_db)

    def normalized(self) -> np.ndarray:
        """The paper's view in [0, 1]: path loss clipped to [0, 150] dB, scaled so that
        **1 is no loss (0 dB) and 0 is 150 dB or more** (cells no ray reached count at the clip)."""
        return normalize_gain_db(self.gain_db)

    def valid_mask(self, city: City) -> np.ndarray:
        """``(layers, H, W)`` True for cells whose centre at the layer height is outside every
        building (the targets of reconstruction)."""
        return valid_cells(city, self.grid)


def normalize_gain_db(gain_db: np.ndarray) -> np.ndarray:
    """Path gain [dB] → the paper's normalised unit (1 = 0 dB loss, 0 = ≥150 dB loss or no ray)."""
    g = np.where(np.isfinite(gain_db), gain_db, -CLIP_DB)
    return (np.clip(g, -CLIP_DB, 0.0) + CLIP_DB) / CLIP_DB


def denormalize_to_gain_db(normalized: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalize_gain_db` on [0, 1] (the clip is not undone)."""
    return np.asarray(normalized) * CLIP_DB - CLIP_DB


def valid_cells(city: City, grid: GridSpec) -> np.ndarray:
    """``(layers, H, W)``: cell centre at each layer height lies outside the cuboid buildings
    (a raised building, ``min_height_m`` above the ground, leaves the layers under it open)."""
    from uram_sim.city.cuboids import cuboid_city

    boxes = cuboid_city(city).boxes
    out = np.ones((len(grid.layer_heights_m), *grid.shape), bool)
    for k, h in enumerate(grid.layer_heights_m):
        spanning = [b for b in boxes if b.z_min_m <= h <= b.z_max_m]
        if spanning:
            out[k] = ~rasterize_city(spanning, grid, supersample=1).mask  # the centre only
    return out


@dataclass(frozen=True)
class SceneFields:
    """All transmitters of one scene (the content of one shard).

    Attributes:
        scene_id: Scene identifier.
        grid: The grid.
        gain_db: ``(T, layers, H, W)`` path gain [dB] (``-inf`` = no ray).
        tx_positions_m: ``(T, 3)`` transmitter positions [m].
        tx_kinds: ``T`` labels (``"rooftop"``/``"street"``).
        convergence: Per transmitter: RMS dB difference and flip fraction between two
            independent half-budget estimates (see :mod:`uram_sim.radio.solver`).
        metadata: Solver settings, materials, versions, timing.
    """

    scene_id: str
    grid: GridSpec
    gain_db: np.ndarray
    tx_positions_m: np.ndarray
    tx_kinds: tuple[str, ...]
    convergence: dict[str, list[float]]
    metadata: dict[str, Any]

    @property
    def num_tx(self) -> int:
        return int(self.gain_db.shape[0])

    def field(self, tx: int) -> RadioField:
        """The field of transmitter ``tx``."""
        if not 0 <= tx < self.num_tx:
            raise IndexError(f"scene {self.scene_id!r} has {self.num_tx} transmitters, asked for #{tx}")
        pos = tuple(float(v) for v in self.tx_positions_m[tx])
        meta = dict(self.metadata) | {"scene_id": self.scene_id, "tx_index": tx, "tx_kind": self.tx_kinds[tx]}
        return RadioField(self.gain_db[tx].astype(np.float32), self.grid, pos, meta)  # type: ignore[arg-type]


def quantize_gain_db(gain_db: np.ndarray) -> np.ndarray:
    """float dB → int16 centi-dB with ``-32768`` for no ray."""
    finite = np.isfinite(gain_db)
    q = np.round(np.clip(np.where(finite, gain_db, 0.0), -327.67, 327.67) * CENTI_DB).astype(np.int16)
    q[~finite] = NO_RAY
    return q


def dequantize_gain_db(q: np.ndarray) -> np.ndarray:
    """int16 centi-dB → float32 dB with ``-inf`` for no ray."""
    out = q.astype(np.float32) / np.float32(CENTI_DB)
    out[q == NO_RAY] = -np.inf
    return out


def _grid_doc(grid: GridSpec) -> dict[str, Any]:
    return {
        "origin_m": list(grid.origin_m),
        "cell_m": grid.cell_m,
        "shape": list(grid.shape),
        "layer_heights_m": list(grid.layer_heights_m),
    }


def grid_from_doc(doc: dict[str, Any]) -> GridSpec:
    """A :class:`GridSpec` from its JSON form."""
    return GridSpec(
        tuple(doc["origin_m"]),
        float(doc["cell_m"]),
        tuple(doc["shape"]),  # type: ignore[arg-type]
        tuple(float(v) for v in doc["layer_heights_m"]),
    )


def shard_bytes(fields: SceneFields) -> bytes:
    """The shard file's bytes (deterministic for the same content)."""
    header = {
        "format": SHARD_FORMAT,
        "version": SHARD_VERSION,
        "scene_id": fields.scene_id,
        "grid": _grid_doc(fields.grid),
        "tx_kinds": list(fields.tx_kinds),
        "convergence": fields.convergence,
        "metadata": fields.metadata,
    }
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8),
        gain_cdb=quantize_gain_db(fields.gain_db),
        tx_positions_m=np.asarray(fields.tx_positions_m, dtype=np.float64),
    )
    return buffer.getvalue()


def save_shard(fields: SceneFields, path: str | os.PathLike[str]) -> str:
    """Write a shard atomically; returns its SHA-256 (hex)."""
    data = shard_bytes(fields)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_shard(path: str | os.PathLike[str], sha256: str | None = None) -> SceneFields:
    """Read a shard, checking its SHA-256 when given.

    Raises:
        FieldFileError: the file is missing, its checksum differs (truncated or tampered),
            it is not a shard, or it is of another version.
    """
    p = Path(path)
    if not p.is_file():
        raise FieldFileError(f"{p}: no such radio shard")
    if sha256 is not None:
        actual = file_sha256(p)
        if actual != sha256:
            raise FieldFileError(
                f"{p}: checksum mismatch (expected {sha256[:12]}…, file has {actual[:12]}…): the "
                "shard is truncated or was modified; rebuild it with `uram-sim dataset build` "
                "(finished shards are kept, this one is redone)"
            )
    try:
        with np.load(p, allow_pickle=False) as npz:
            header = json.loads(npz["header"].tobytes().decode())
            gain = dequantize_gain_db(npz["gain_cdb"])
            tx = np.asarray(npz["tx_positions_m"], dtype=np.float64)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise FieldFileError(f"{p}: corrupt radio shard ({type(err).__name__}: {err})") from None
    if header.get("format") != SHARD_FORMAT:
        raise FieldFileError(f"{p}: not a uram-sim radio shard")
    if header.get("version") != SHARD_VERSION:
        raise FieldFileError(
            f"{p}: shard version {header.get('version')!r} is not supported (this uram-sim reads "
            f"{SHARD_VERSION}); rebuild the dataset"
        )
    return SceneFields(
        header["scene_id"],
        grid_from_doc(header["grid"]),
        gain,
        tx,
        tuple(header["tx_kinds"]),
        header["convergence"],
        header["metadata"],
    )
