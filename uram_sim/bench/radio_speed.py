"""Speed of the dataset builder against raw ``RadioMapSolver`` calls, in one run on one scene.

Figures:
- builder seconds per scene (scene export, loading, all solver calls, convergence and
  validity, the shard) against the raw solver calls it made (overhead ratio, aim ≤ 1.2);
- seconds per scene with 25 transmitters traced one per call against all in one call, and
  what each gives for the same rays: the half-budget run-to-run RMS [dB] (median over the
  transmitters) and the share of valid cells no ray reached. A call spreads its diffraction
  samples over the wedges all its transmitters light, so the one call is faster and reaches
  fewer cells. The RMS is over the cells both halves reach, so it compares two settings only
  where their reach is alike.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.city.model import City
from uram_sim.radio.field import SceneFields, save_shard, valid_cells
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer
from uram_sim.radio.transmitters import place_transmitters


def run_radio_benchmark(
    city: City, samples_per_tx: int = 1_000_000, tx_count: int = 25, grid: GridSpec | None = None, seed: int = 0
) -> dict[str, Any]:
    """Measure the builder on ``city`` (see the module docstring); returns a JSON-ready dict."""
    grid = grid or GridSpec()
    txs = place_transmitters(city, seed, grid.layer_heights_m)[:tx_count]
    positions = np.array([t.position_m for t in txs])
    base = RadioConfig(samples_per_tx=samples_per_tx, runs=2)
    rows = []
    valid = valid_cells(city, grid)
    warm = SionnaTracer(replace(base, tx_per_call=tx_count))
    warm.trace(city, positions[:1], grid, seed)  # compile the kernels once, outside the timings
    for per_call in (tx_count, 1):
        tracer = SionnaTracer(replace(base, tx_per_call=per_call))
        t0 = time.perf_counter()
        result = tracer.trace(city, positions, grid, seed)
        with tempfile.TemporaryDirectory() as tmp:
            save_shard(
                SceneFields(
                    "bench",
                    grid,
                    result.gain_db,
                    positions,
                    tuple(t.kind for t in txs),
                    result.convergence,
                    result.metadata,
                ),
                Path(tmp) / "bench.npz",
            )
        total = time.perf_counter() - t0
        rows.append(
            {
                "tx_per_call": per_call,
                "scene_seconds": round(total, 2),
                "solver_seconds": round(result.solver_seconds, 2),
                "overhead_ratio": round(total / result.solver_seconds, 3),
                "rms_db_half_median": round(float(np.nanmedian(result.convergence["rms_db_half"])), 3),
                "no_ray_share": round(float(np.mean(~np.isfinite(result.gain_db[:, valid]))), 5),
            }
        )
    return {
        "city": city.name,
        "buildings": len(city.buildings),
        "transmitters": tx_count,
        "samples_per_tx": samples_per_tx,
        "runs": base.runs,
        "layers": list(grid.layer_heights_m),
        "rows": rows,
        "one_call_speedup": round(rows[1]["scene_seconds"] / rows[0]["scene_seconds"], 3),
    }


def radio_benchmark_markdown(result: dict[str, Any]) -> str:
    """The result as a Markdown table."""
    lines = [
        f"Scene {result['city']} ({result['buildings']} buildings), {result['transmitters']} transmitters, "
        f"{result['samples_per_tx']:.0e} rays each in {result['runs']} runs, layers {result['layers']} m.",
        "",
        "| transmitters per call | builder s per scene | raw solver calls s | builder / raw "
        "| half-budget RMS dB (median) | no-ray cells % |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['tx_per_call']} | {r['scene_seconds']} | {r['solver_seconds']} | {r['overhead_ratio']} "
            f"| {r['rms_db_half_median']:.2f} | {100 * r['no_ray_share']:.2f} |"
        )
    lines.append("")
    lines.append(
        f"All {result['transmitters']} transmitters in one call: {result['one_call_speedup']}x faster per scene "
        "than one per call, for the half-budget RMS and no-ray share above (each transmitter's diffraction "
        "samples are spread over the wedges all of the call's transmitters light)."
    )
    return "\n".join(lines)
