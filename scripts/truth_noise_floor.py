"""How close to its ray-traced truth any reconstructor can get: the truth's own Monte Carlo noise.

Every field of the dataset is an average over a finite number of rays. This script traces
the offline benchmark's test fields again with Sionna RT, with the same ray budget and
settings but independent ray lattices (another seed), and compares the two in the
benchmark's own unit: normalised path gain over the valid cells of all layers, cells no ray
reached at the 150 dB clip.

For two independent estimates with the same budget, E[(a − b)²] = 2σ², where σ² is each
one's mean squared deviation from the infinite-ray field. The Monte Carlo noise is
independent of everything a reconstructor observes (bar the sampled cells themselves), so
a reconstructor's squared error against the stored truth is at least σ²: a prediction of
the infinite-ray field itself scores RMSE σ. The script reports σ per field and pooled, and
how much of it comes from "flips" (cells one trace reaches and the other does not).

    MUJOCO_GL=egl .venv/bin/python scripts/truth_noise_floor.py --max-maps 12 \\
        --out-dir docs/bench/truth-noise

Writes ``fields.csv`` (one row per field), ``summary.md`` and, per field, both traces in
dB (``traces/fieldNNN.npz``: ``stored`` and ``again``); rows are appended as each field is
traced, so an interrupted run continues.

``--trace-as built`` traces the field in one Sionna call with the transmitters it shared a
call with during the build. Sionna's radio-map solver spreads each transmitter's
diffraction samples over every wedge any transmitter of the call found, so a field traced
in a batch is noisier in diffraction shadow than one traced alone; ``built`` measures the
stored field's own noise, ``alone`` (the default) its distance to a better-sampled trace.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from uram_sim.bench.recon_offline import benchmark_fields
from uram_sim.city.cityfile import load_city
from uram_sim.fileio import atomic_write_bytes, atomic_write_text
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import CLIP_DB, grid_from_doc, load_shard, normalize_gain_db, valid_cells
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer

SEED_OFFSET = 1_000_003  # far from the seeds the dataset build used (scene seed + 1000 × done)
FIELDS = [
    "field",
    "scene",
    "tx",
    "split",
    "rays_per_tx",
    "runs",
    "valid_cells",
    "rmse_pair",
    "sigma",
    "sigma_db_reached",
    "flip_share",
    "flip_sq_share",
    "seconds",
]


def benchmark_field_index(manifest: dict, splits: tuple[str, ...] = ("rl", "eval")) -> list[tuple[dict, int]]:
    """(scene, transmitter) of every field in the order the offline benchmark loads them."""
    return [(s, t) for s in manifest["scenes"] if s["split"] in splits and s.get("sha256") for t in range(s["tx_done"])]


def compare(stored_db: np.ndarray, again_db: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """The two traces of one field compared on its valid cells (all layers)."""
    a = normalize_gain_db(stored_db)[valid]
    b = normalize_gain_db(again_db)[valid]
    sq = (a - b) ** 2
    reached_a, reached_b = np.isfinite(stored_db)[valid], np.isfinite(again_db)[valid]
    flips = reached_a != reached_b
    both = reached_a & reached_b
    pair = float(np.sqrt(sq.mean()))
    return {
        "valid_cells": int(a.size),
        "rmse_pair": pair,
        "sigma": pair / math.sqrt(2),
        "sigma_db_reached": float(
            np.sqrt(((stored_db[valid][both] - again_db[valid][both]) ** 2).mean()) / math.sqrt(2)
        ),
        "flip_share": float(flips.mean()),
        "flip_sq_share": float(sq[flips].sum() / max(sq.sum(), 1e-30)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", default="uram-150")
    p.add_argument(
        "--max-maps", type=int, default=12, help="test fields, spread as `bench recon --max-maps` picks them"
    )
    p.add_argument("--out-dir", default="docs/bench/truth-noise")
    p.add_argument(
        "--trace-as",
        choices=("alone", "built"),
        default="alone",
        help="trace the field's transmitter alone, or in one call with the transmitters it shared "
        "a Sionna call with when the dataset was built (the radio config's tx_per_call, the scene "
        "traced in one go): 'built' measures the stored field's own Monte Carlo noise",
    )
    p.add_argument("--only-split", choices=("rl", "eval"), help="of the picked fields, trace only this split's")
    p.add_argument(
        "--bench-rows",
        help="a `uram-sim bench recon` rows.csv on the same fields: the summary then gives each "
        "reconstructor's RMSE with the truth's noise taken out (√(RMSE² − σ²) per field)",
    )
    p.add_argument(
        "--drjit-threads",
        type=int,
        help="Dr.Jit threads for the traces (default: every core, whose traces are not bit-reproducible; 1 is)",
    )
    args = p.parse_args(argv)

    folder = dataset_dir(args.dataset)
    manifest = load_manifest(folder)
    grid = grid_from_doc(manifest["grid"])
    index = benchmark_field_index(manifest)
    picked = [i for i in benchmark_fields(len(index), args.max_maps) if args.only_split in (None, index[i][0]["split"])]
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "fields.csv"
    done = {int(r["field"]) for r in csv.DictReader(table.read_text().splitlines())} if table.is_file() else set()
    if not table.is_file():
        with table.open("w", newline="") as f:
            csv.writer(f).writerow(FIELDS)
    elif next(csv.reader(table.read_text().splitlines())) != FIELDS:
        raise ValueError(f"{table} has other columns than this script writes; give another --out-dir")
    (out / "traces").mkdir(exist_ok=True)
    tracers: dict[RadioConfig, SionnaTracer] = {}
    base = RadioConfig(**manifest["config"]["radio"])
    for n, i in enumerate(picked):
        if i in done:
            continue
        scene, t = index[i]
        radio = replace(base, samples_per_tx=scene["samples_per_tx"], runs=scene["runs"])
        if radio not in tracers:  # one per ray budget: Sionna's kernels stay warm across fields
            tracers[radio] = SionnaTracer(radio, threads=args.drjit_threads)
        city = load_city(folder / scene["city"])
        stored = load_shard(folder / scene["shard"], scene["sha256"])
        t0 = time.perf_counter()
        if args.trace_as == "built":  # the build traced each scene's transmitters tx_per_call at a time
            first = t - t % radio.tx_per_call
            last = min(first + radio.tx_per_call, stored.num_tx)
        else:
            first, last = t, t + 1
        seed = scene["seed"] + SEED_OFFSET + t
        again = tracers[radio].trace(city, stored.tx_positions_m[first:last], grid, seed=seed).gain_db[t - first]
        atomic_write_bytes(out / "traces" / f"field{i:03d}.npz", _npz(stored=stored.gain_db[t], again=again))
        row = {
            "field": i,
            "scene": scene["id"],
            "tx": t,
            "split": scene["split"],
            "rays_per_tx": scene["samples_per_tx"],
            "runs": scene["runs"],
        }
        row |= compare(stored.gain_db[t], again, valid_cells(city, grid))
        row["seconds"] = round(time.perf_counter() - t0, 1)
        with table.open("a", newline="") as f:  # one line per field, so a crash loses at most the field in flight
            csv.DictWriter(f, FIELDS).writerow(row)
        print(
            f"[{n + 1}/{len(picked)}] field {i} ({scene['id']} tx {t}, {scene['split']}): "
            f"σ {row['sigma']:.4f}, flips {row['flip_share']:.2%} of cells, {row['seconds']:.0f} s",
            flush=True,
        )
    write_summary(out, picked, args.trace_as, args.max_maps, args.bench_rows)
    return 0


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def write_summary(out: Path, picked: list[int], trace_as: str, max_maps: int, bench_rows: str | None = None) -> None:
    rows = [r for r in csv.DictReader((out / "fields.csv").read_text().splitlines()) if int(r["field"]) in picked]
    if not rows:
        print("no field traced", file=sys.stderr)
        return
    cells = np.array([float(r["valid_cells"]) for r in rows])
    sigma2 = np.array([float(r["sigma"]) ** 2 for r in rows])
    pooled = float(np.sqrt((sigma2 * cells).sum() / cells.sum()))
    per_field = float(np.sqrt(sigma2.mean()))
    lines = [
        "# The ray-traced truth's own noise\n",
        f"{len(rows)} test fields (of the offline benchmark's `--max-maps {max_maps}` pick), each traced again "
        "with the dataset's ray budget and settings and an independent seed (`scripts/truth_noise_floor.py "
        f"--trace-as {trace_as}`: the transmitter "
        + ("alone" if trace_as == "alone" else "in one call with those it shared a call with in the build")
        + f"). σ = RMSE(stored, again) / √2 in the benchmark's unit (normalised, × {CLIP_DB:g} for dB): "
        + (
            "each trace's RMS deviation from the infinite-ray field, as both come from the same process.\n"
            if trace_as == "built"
            else "the stored field is traced in a batch and this one alone, so σ mixes the stored field's "
            "noise with how much better a lone transmitter's diffraction is sampled.\n"
        ),
        f"- σ, mean over fields of σ² then the root: **{per_field:.4f}** ({per_field * CLIP_DB:.2f} dB); "
        f"pooled over cells: {pooled:.4f}.",
        f"- Cells one trace reaches and the other does not: {np.mean([float(r['flip_share']) for r in rows]):.2%} "
        f"of the valid cells, carrying {np.mean([float(r['flip_sq_share']) for r in rows]):.0%} of the squared "
        "difference.",
        f"- On cells both reach: σ = {np.mean([float(r['sigma_db_reached']) for r in rows]):.2f} dB "
        "(mean over fields).\n",
        "| field | scene | tx | split | rays | σ | σ dB (both reached) | flips | share of sq. diff. from flips | s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['field']} | {r['scene']} | {r['tx']} | {r['split']} | {float(r['rays_per_tx']):.0e} | "
            f"{float(r['sigma']):.4f} | {float(r['sigma_db_reached']):.2f} | {float(r['flip_share']):.2%} | "
            f"{float(r['flip_sq_share']):.0%} | {float(r['seconds']):.0f} |"
        )
    if bench_rows:
        lines += noise_removed(
            bench_rows,
            {int(r["field"]): float(r["sigma"]) for r in rows},
            {int(r["field"]): float(r["rmse_pair"]) for r in rows},
            trace_as,
        )
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    atomic_write_text(
        out / "summary.json",
        json.dumps({"fields": len(rows), "trace_as": trace_as, "sigma": per_field, "sigma_pooled": pooled}, indent=1)
        + "\n",
    )
    print(f"σ = {per_field:.4f} over {len(rows)} fields; {out / 'summary.md'}")


def noise_removed(
    bench_rows: str, sigma: dict[int, float], rmse_pair: dict[int, float] | None = None, trace_as: str = "alone"
) -> list[str]:
    """Markdown lines: each reconstructor's mean RMSE per benchmark setting over the traced
    fields, as scored and with each field's σ² taken out of its squared error.

    With ``rmse_pair`` (each field's RMSE between the stored truth and the second trace), also
    the second trace scored as a reconstructor would be: the ray tracer itself, told the
    transmitter's position and the whole city, against the plain GP and the issue's bar of
    0.6 × the GP on the same fields, per mask the rows score the GP on with the whole height map
    (the tracer sees the whole city whatever a setting shows the reconstructors)."""
    groups: dict[tuple[str, str, str, str], dict[int, float]] = {}
    with Path(bench_rows).open(encoding="utf-8") as f:
        scored = list(csv.DictReader(f))
    for r in scored:
        if int(r["map"]) in sigma:
            key = (r["mask"], r["amount"], r["geometry_visible"], r["reconstructor"])
            groups.setdefault(key, {})[int(r["map"])] = float(r["rmse"])
    if not groups:
        raise ValueError(f"{bench_rows} scores none of the traced fields; run `bench recon` with the same --max-maps")
    lines = [
        f"\n## RMSE with the truth's noise taken out (`{bench_rows}`)\n",
        "| mask | amount | geometry | reconstructor | fields | RMSE | √(RMSE² − σ²) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (mask, amount, geometry, rec), by_field in sorted(groups.items()):
        e = np.array(list(by_field.values()))
        s2 = np.array([sigma[i] ** 2 for i in by_field])
        lines.append(
            f"| {mask} | {float(amount):g} | {float(geometry):.0%} | {rec} | {len(e)} | {e.mean():.4f} | "
            f"{np.sqrt(np.maximum(e**2 - s2, 0)).mean():.4f} |"
        )
    gp_settings = {k[:2]: v for k, v in sorted(groups.items()) if k[3] == "gp" and float(k[2]) == 1.0}
    if rmse_pair is None or not gp_settings:
        return lines
    how = "alone" if trace_as == "alone" else "as the build traced it"
    lines += [
        "\n## The ray tracer told the transmitter, scored as a reconstructor\n",
        f"The second trace ({how}, the dataset's ray budget, another seed) is what a reconstructor "
        "that knew the transmitter's position and the whole city, and ran the dataset's own tracer, "
        "would predict. Its RMSE against the stored truth is each field's RMSE(stored, again); the "
        "mean over the same fields as the GP's:\n",
        "| mask | amount | fields | GP (whole height map) | 0.6 × GP (the issue's bar) | tracer | tracer ÷ GP |",
        "|---|---|---|---|---|---|---|",
    ]
    for (mask, amount), by_field in gp_settings.items():
        gp = np.mean(list(by_field.values()))
        tracer = np.mean([rmse_pair[i] for i in by_field])
        lines.append(
            f"| {mask} | {float(amount):g} | {len(by_field)} | {gp:.4f} | {0.6 * gp:.4f} | "
            f"{tracer:.4f} | {tracer / gp:.2f} |"
        )
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
