"""The field-test analogue of paper §VI-D, on the test split.

From the same initial samples (a seeded random flight of ``--initial-m`` metres), the
Bayesian UNet's belief picks the most uncertain places and one batch trajectory visits
them without replanning (`field_tour`); a lawnmower of the same length (`field_lawnmower`)
is the reference. Both fly in MuJoCo through the closed-loop benchmark (so the run is
resumable and lands in its store), and this script adds the comparison the paper reports:
the RMSE after the initial samples and after each refinement.

    .venv/bin/python scripts/field_test.py --refine-m 400 --out-dir bench-field-test
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from uram_sim.bench.closed_loop import ClosedLoopConfig, run_closed_loop
from uram_sim.envs.radio_mapping import RadioMappingConfig
from uram_sim.fileio import JsonLinesStore, atomic_write_text


def initial_rmse(row: dict, initial_m: float) -> float:
    """RMSE at the first decision step that ends at or beyond ``initial_m`` of flight."""
    for rmse, dist in zip(row["rmse_per_step"], row["distance_per_step_m"], strict=True):
        if dist >= initial_m:
            return float(rmse)
    return float(row["rmse"])


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--reconstructor", default="bayes_unet")
    parser.add_argument("--initial-m", type=float, default=200.0, help="initial random flight [m]")
    parser.add_argument("--refine-m", type=float, default=400.0, help="refinement flight [m] (paper: 385 m)")
    parser.add_argument("--scenes", type=int, help="first N evaluation scenes (default: all)")
    parser.add_argument("--tx-per-scene", type=int)
    parser.add_argument("--flight-mode", choices=("mujoco", "kinematic"), default="mujoco")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out-dir", default="bench-field-test")
    args = parser.parse_args(argv)
    budget_km = (args.initial_m + args.refine_m) / 1000.0
    cfg = ClosedLoopConfig(
        dataset=args.dataset,
        reconstructors=(args.reconstructor,),
        planners=("field_tour", "field_lawnmower"),
        budgets_km=(budget_km,),
        scenes=args.scenes,
        tx_per_scene=args.tx_per_scene,
        env=replace(RadioMappingConfig(), dataset=args.dataset, split="eval", flight_mode=args.flight_mode),
        out_dir=args.out_dir,
        workers=args.workers,
        planner_kwargs={p: {"initial_m": args.initial_m} for p in ("field_tour", "field_lawnmower")},
    )
    run_closed_loop(cfg)
    rows = JsonLinesStore(Path(args.out_dir) / "episodes.jsonl").rows()
    by = {(r["planner"], r["episode"]): r for r in rows if r["budget_km"] == budget_km}
    episodes = sorted({e for p, e in by if p == "field_tour"} & {e for p, e in by if p == "field_lawnmower"})
    if not episodes:
        print("no episode was flown by both planners", file=sys.stderr)
        return 2
    first = np.array([initial_rmse(by[("field_tour", e)], args.initial_m) for e in episodes])
    tour = np.array([by[("field_tour", e)]["rmse"] for e in episodes])
    mower = np.array([by[("field_lawnmower", e)]["rmse"] for e in episodes])
    summary = {
        "episodes": len(episodes),
        "initial_m": args.initial_m,
        "refine_m": args.refine_m,
        "rmse_initial": float(first.mean()),
        "rmse_tour": float(tour.mean()),
        "rmse_lawnmower": float(mower.mean()),
        "tour_better_share": float(np.mean(tour < mower)),
        "tour_vs_lawnmower_reduction": float(1 - tour.mean() / mower.mean()),
    }
    text = (
        "# Field-test analogue (paper §VI-D)\n\n"
        f"{len(episodes)} test episodes, {args.reconstructor}, {args.initial_m:g} m of random flight, then "
        f"{args.refine_m:g} m of refinement ({args.flight_mode} flight).\n\n"
        "| after | RMSE (normalised, mean) |\n|---|---|\n"
        f"| the initial samples | {summary['rmse_initial']:.4f} |\n"
        f"| the uncertainty tour | {summary['rmse_tour']:.4f} |\n"
        f"| a lawnmower of the same length | {summary['rmse_lawnmower']:.4f} |\n\n"
        f"The tour is better on {100 * summary['tour_better_share']:.0f} % of the episodes; its mean RMSE is "
        f"{100 * summary['tour_vs_lawnmower_reduction']:.1f} % below the lawnmower's.\n"
    )
    atomic_write_text(Path(args.out_dir) / "field_test.md", text)
    atomic_write_text(Path(args.out_dir) / "field_test.json", json.dumps(summary, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
