"""Measurements behind the dataset card's choices: materials, diffuse reflection, and how many
transmitters share a solver call.

Run: ``.venv/bin/python scripts/radio_experiments.py [--samples 2e6] [--variants a,b] [--out FILE.md]``.
On a few uram-150 scenes (real and procedural), with the same transmitters and rays:

- **materials** (``concrete``): concrete walls + brick roofs (the dataset's choice) against
  all-concrete: mean and RMS difference [dB] on valid cells both reach, and the no-ray fractions;
- **diffuse reflection** (``diffuse``) on against off: the no-ray fraction ("holes"), the
  half-budget run-to-run RMS (noise) and the cost;
- **each transmitter alone** (``alone``: ``tx_per_call`` 1) against the dataset's calls of
  ``tx_per_call`` transmitters: sionna-rt's radio-map solver draws a call's diffraction points
  over the wedges that any of its transmitters found, so a transmitter traced beside others
  spends most of its diffraction samples on wedges it does not light (run with ``--tx`` at
  least the dataset's ``tx_per_call``, 5, to see the dataset's case).

The reference variant (``bricks``, the dataset's choice) always runs.

The output is a Markdown section; with ``--out`` inside a dataset folder named
``experiments.md`` it is appended to that dataset's card by the builder.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from uram_sim.city import load_city
from uram_sim.fileio import atomic_write_text
from uram_sim.radio.dataset import DATASETS_DIR, load_manifest
from uram_sim.radio.field import grid_from_doc, valid_cells
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer

REFERENCE = "concrete walls, brick roofs"
VARIANT_KEYS = ("concrete", "diffuse", "alone")


def _variant_name(key: str, base: RadioConfig) -> str:
    return {
        "concrete": "all concrete",
        "diffuse": "with diffuse reflection (scattering coefficient 0.3)",
        "alone": f"each transmitter traced alone (the dataset's calls trace {base.tx_per_call} together)",
    }[key]


def _variant_config(key: str, base: RadioConfig) -> RadioConfig:
    return {
        "concrete": replace(base, materials="concrete"),
        "diffuse": replace(base, diffuse_reflection=True, scattering_coefficient=0.3),
        "alone": replace(base, tx_per_call=1),
    }[key]


def _scenes(manifest: dict, count: int) -> list[dict]:
    real = [s for s in manifest["scenes"] if s["source"].startswith("sionna:")]
    proc = [s for s in manifest["scenes"] if s["source"].startswith("procedural:")]
    return (real[: (count + 1) // 2] + proc[: count // 2])[:count]


def _no_ray_share(gain: np.ndarray, valid: np.ndarray) -> tuple[float, np.ndarray]:
    """Share of the valid cells no ray reached: over all layers, and per layer (NaN where a layer
    has no valid cell). ``gain``: (transmitters, layers, H, W) [dB]; ``valid``: (layers, H, W)."""
    missed = ~np.isfinite(gain)
    overall = float(np.mean(missed[:, valid])) if valid.any() else float("nan")
    per_layer = np.array([np.mean(missed[:, k, v]) if v.any() else np.nan for k, v in enumerate(valid)], dtype=float)
    return overall, per_layer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--tx", type=int, default=2)
    parser.add_argument("--samples", type=float, default=2e6)
    parser.add_argument(
        "--variants", default=",".join(VARIANT_KEYS), help=f"which to run beside bricks: {', '.join(VARIANT_KEYS)}"
    )
    parser.add_argument(
        "--drjit-threads",
        type=int,
        help="Dr.Jit threads for the traces (default: every core, whose traces are not bit-reproducible; 1 is)",
    )
    parser.add_argument("--out")
    args = parser.parse_args()
    chosen = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(chosen) - set(VARIANT_KEYS))
    if unknown:
        parser.error(f"--variants {','.join(unknown)}: no such variant; choose from {', '.join(VARIANT_KEYS)}")
    folder = DATASETS_DIR / args.dataset
    manifest = load_manifest(folder)
    grid = grid_from_doc(manifest["grid"])
    base = replace(RadioConfig(**manifest["config"]["radio"]), samples_per_tx=int(args.samples), runs=2)
    variants = {REFERENCE: base} | {
        _variant_name(key, base): _variant_config(key, base) for key in VARIANT_KEYS if key in chosen
    }
    results: dict[str, list] = {k: [] for k in variants}
    for name, cfg in variants.items():
        tracer = SionnaTracer(cfg, threads=args.drjit_threads)
        for s in _scenes(manifest, args.scenes):
            city = load_city(folder / s["city"])
            pos = np.array([t["position_m"] for t in s["transmitters"][: args.tx]])
            t0 = time.perf_counter()
            r = tracer.trace(city, pos, grid, seed=s["seed"])
            results[name].append((s, city, r, time.perf_counter() - t0))
            print(f"{name}: {s['id']} traced in {results[name][-1][3]:.0f} s", flush=True)
    lines = [
        f"## Experiments ({args.scenes} scenes × {args.tx} transmitters, {args.samples:.0e} rays each, 2 runs)",
        "",
    ]
    lines += [
        "| variant | no-ray cells % | no-ray cells % per layer "
        f"({' / '.join(f'{h:g}' for h in grid.layer_heights_m)} m) | half-budget RMS dB (median) "
        "| seconds per scene | vs dataset choice: mean / RMS dB |",
        "|---|---|---|---|---|---|",
    ]
    ref = results[REFERENCE]
    for name, rows in results.items():
        holes, holes_by_layer, noise, secs, diffs = [], [], [], [], []
        for (_, city, r, sec), (_, _, r0, _) in zip(rows, ref, strict=True):
            valid = valid_cells(city, grid)
            overall, per_layer = _no_ray_share(r.gain_db, valid)
            holes.append(overall)
            holes_by_layer.append(per_layer)
            noise.extend(r.convergence["rms_db_half"])
            secs.append(sec)
            both = np.isfinite(r.gain_db) & np.isfinite(r0.gain_db) & valid[None]
            diffs.append(r.gain_db[both] - r0.gain_db[both])  # only where both reached: −inf − −inf is NaN
        d = np.concatenate(diffs)
        cmp = "–" if name == REFERENCE else f"{d.mean():+.2f} / {np.sqrt(np.mean(d**2)):.2f}"
        per_layer = 100 * np.nanmean(holes_by_layer, axis=0)
        lines.append(
            f"| {name} | {100 * np.mean(holes):.2f} | {' / '.join(f'{v:.1f}' for v in per_layer)} "
            f"| {np.median(noise):.2f} | {np.mean(secs):.0f} | {cmp} |"
        )
    lines += ["", "Differences between variants include the run-to-run noise of both (see the RMS column)."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
