"""Does a reconstructor's total uncertainty Σ fall as a flight's samples come in?

A closed-loop episode starts from one sample, and the planners and the policy's reward
(``uram_sim.envs.radio_mapping``) act on Σ, the uncertainty summed over the valid cells. A
reconstructor whose Σ rises as it learns more gives them no signal. This diagnostic flies a
random flight over each of the offline benchmark's test fields (the benchmark's own,
:func:`uram_sim.recon.masks.flight_legs`: straight legs of 20–80 m at random altitudes,
sampled every metre as the scanner samples at 10 Hz and 10 m/s), and reconstructs from the
first n cells it visits, n = 1, 3, 10, 30, 100, 300. The readings are the benchmark's (2 dB
noise), censored at the scanner's sensitivity (−120 dB) as in closed loop.

Writes ``rows.csv`` (one row per field, n and reconstructor: Σ, RMSE, the 90 % interval's
coverage, Spearman) and ``summary.md`` (per reconstructor and n: the median and mean of
Σ(n)/Σ(1) over the fields, the share of fields whose Σ rose since the previous n, the mean
RMSE, and the 90 % interval's coverage, mean and worst over the fields), atomically. The
closed-loop reports' "Σ reduction" is one minus the ratio at the episode's end, median (mean).

    .venv/bin/python scripts/recon_uncertainty_vs_samples.py --reconstructors gp_att,bayes_unet \\
        --fields 24 --out-dir docs/bench/recon-gp-att/sigma-vs-samples
"""

from __future__ import annotations

import argparse

import numpy as np

from uram_sim.bench.recon_offline import OfflineBenchConfig, belief_metrics, benchmark_fields
from uram_sim.fileio import write_table_report
from uram_sim.radio.scanner import ScannerConfig
from uram_sim.recon.belief import Observation
from uram_sim.recon.masks import flight_prefix_masks, scanner_readings
from uram_sim.recon.registry import make_reconstructor
from uram_sim.recon.train import load_maps

COUNTS = (1, 3, 10, 30, 100, 300)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reconstructors", default="gp_att,bayes_unet", help="registry specs, comma-separated")
    ap.add_argument("--dataset", default="uram-150")
    ap.add_argument("--fields", type=int, default=24, help="the offline benchmark's first N test fields")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", required=True)
    args = ap.parse_args()

    maps, grid = load_maps(args.dataset, splits=("rl", "eval"))
    recs = {spec: make_reconstructor(spec) for spec in args.reconstructors.split(",")}
    rng = np.random.default_rng(args.seed)
    rows = []
    for done, i in enumerate(benchmark_fields(len(maps.target), args.fields), start=1):
        truth, valid = maps.target[i], maps.valid[i]
        readings = scanner_readings(truth, OfflineBenchConfig().noise_db, rng, ScannerConfig().sensitivity_dbm)
        for n, mask in zip(COUNTS, flight_prefix_masks(valid, grid, rng, COUNTS), strict=True):
            obs = Observation(
                grid,
                np.where(mask, readings, 0).astype(np.float32),
                mask.astype(np.int32),
                maps.height[i].astype(np.float32),
                np.ones(grid.shape, bool),
            )
            for spec, rec in recs.items():
                belief = rec.reconstruct(obs)
                metrics = belief_metrics(belief.mean, belief.uncertainty, truth, valid)
                rows.append(
                    {"map": i, "n": n, "reconstructor": spec, "sigma": belief.total_uncertainty(valid)}
                    | {k: metrics[k] for k in ("rmse", "coverage90", "spearman")}
                )
        print(f"field {done}/{args.fields}", flush=True)

    lines = [
        "| reconstructor | n | median Σ(n)/Σ(1) | mean Σ(n)/Σ(1) | fields where Σ rose since the previous n "
        "| mean RMSE | 90 % interval's coverage, mean (worst field) |",
        "|---|---|---|---|---|---|---|",
    ]
    for spec in recs:
        sigma = {(r["map"], r["n"]): r["sigma"] for r in rows if r["reconstructor"] == spec}
        fields = sorted({m for m, _ in sigma})
        for k, n in enumerate(COUNTS):
            ratios = [sigma[m, n] / sigma[m, 1] for m in fields]
            rose = "–" if k == 0 else f"{np.mean([sigma[m, n] > sigma[m, COUNTS[k - 1]] for m in fields]):.0%}"
            these = [r for r in rows if r["reconstructor"] == spec and r["n"] == n]
            rmse = np.mean([r["rmse"] for r in these])
            coverage = [r["coverage90"] for r in these]
            lines.append(
                f"| {spec} | {n} | {np.median(ratios):.2f} | {np.mean(ratios):.2f} | {rose} | {rmse:.4f} "
                f"| {np.mean(coverage):.0%} ({min(coverage):.0%}) |"
            )
    write_table_report(args.out_dir, "rows.csv", rows, lines)


if __name__ == "__main__":
    main()
