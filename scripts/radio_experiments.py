"""Measurements behind the dataset card's choices: materials and diffuse reflection.

Run: ``.venv/bin/python scripts/radio_experiments.py [--samples 2e6] [--out FILE.md]``.
On a few uram-150 scenes (real and procedural), with the same transmitters and rays:

- **materials**: concrete walls + brick roofs (the dataset's choice) against all-concrete:
  mean and RMS difference [dB] on valid cells both reach, and the no-ray fractions;
- **diffuse reflection** on against off: the no-ray fraction ("holes"), the half-budget
  run-to-run RMS (noise) and the cost.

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


def _scenes(manifest: dict, count: int) -> list[dict]:
    real = [s for s in manifest["scenes"] if s["source"].startswith("sionna:")]
    proc = [s for s in manifest["scenes"] if s["source"].startswith("procedural:")]
    return (real[: (count + 1) // 2] + proc[: count // 2])[:count]


def _stats(gain: np.ndarray, valid: np.ndarray) -> float:
    return float(np.mean(~np.isfinite(gain[:, valid]))) if valid.any() else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--tx", type=int, default=2)
    parser.add_argument("--samples", type=float, default=2e6)
    parser.add_argument("--out")
    args = parser.parse_args()
    folder = DATASETS_DIR / args.dataset
    manifest = load_manifest(folder)
    grid = grid_from_doc(manifest["grid"])
    base = replace(RadioConfig(**manifest["config"]["radio"]), samples_per_tx=int(args.samples), runs=2)
    variants = {
        "concrete walls, brick roofs": base,
        "all concrete": replace(base, materials="concrete"),
        "with diffuse reflection (scattering coefficient 0.3)": replace(
            base, diffuse_reflection=True, scattering_coefficient=0.3
        ),
    }
    results: dict[str, list] = {k: [] for k in variants}
    for name, cfg in variants.items():
        tracer = SionnaTracer(cfg)
        for s in _scenes(manifest, args.scenes):
            city = load_city(folder / s["city"])
            pos = np.array([t["position_m"] for t in s["transmitters"][: args.tx]])
            t0 = time.perf_counter()
            r = tracer.trace(city, pos, grid, seed=s["seed"])
            results[name].append((s, city, r, time.perf_counter() - t0))
    lines = [
        f"## Experiments ({args.scenes} scenes × {args.tx} transmitters, {args.samples:.0e} rays each, 2 runs)",
        "",
    ]
    lines += [
        "| variant | no-ray cells % | half-budget RMS dB (median) | seconds per scene "
        "| vs dataset choice: mean / RMS dB |",
        "|---|---|---|---|---|",
    ]
    ref = results["concrete walls, brick roofs"]
    for name, rows in results.items():
        holes, noise, secs, diffs = [], [], [], []
        for (_, city, r, sec), (_, _, r0, _) in zip(rows, ref, strict=True):
            valid = valid_cells(city, grid)
            holes.append(_stats(r.gain_db, valid))
            noise.extend(r.convergence["rms_db_half"])
            secs.append(sec)
            both = np.isfinite(r.gain_db) & np.isfinite(r0.gain_db) & valid[None]
            diffs.append(r.gain_db[both] - r0.gain_db[both])  # only where both reached: −inf − −inf is NaN
        d = np.concatenate(diffs)
        cmp = "–" if name == "concrete walls, brick roofs" else f"{d.mean():+.2f} / {np.sqrt(np.mean(d**2)):.2f}"
        lines.append(f"| {name} | {100 * np.mean(holes):.2f} | {np.median(noise):.2f} | {np.mean(secs):.0f} | {cmp} |")
    lines += ["", "Differences between variants include the run-to-run noise of both (see the RMS column)."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
