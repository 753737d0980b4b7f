"""Pair the episodes of two closed-loop runs cell by cell: new − old RMSE on the episodes both flew.

    .venv/bin/python scripts/compare_closed_loop_stores.py docs/bench/closed-loop-main bench-closed-loop-v6 \
        --out-dir docs/bench/closed-loop-main/reflown

Each run is an ``episodes.csv`` or ``episodes.jsonl`` (a store of ``uram-sim bench
closed-loop``), or a folder holding one. A cell is a (budget, planner, reconstructor); an
episode is paired by its manifest id. After a change that should not move the results (a
faster implementation, a refactor), every difference should sit within its CI; after one
that should, this says by how much, on the same episodes.

``--pair-planner NEW=OLD`` pairs the new run's planner ``NEW`` with the old run's ``OLD``
instead of with its namesake: a candidate policy (``ppo@runs/x/model.zip``) against the shipped
one (``ppo``), or against another planner flown on the same episodes (``lawnmower``).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from uram_sim.bench.paired import paired_differences
from uram_sim.fileio import write_table_report

CELL = ("budget_km", "planner", "reconstructor")


def load_episodes(path: str | Path) -> list[dict[str, Any]]:
    """The episode rows of a run: its ``episodes.jsonl`` or ``episodes.csv``, or that file itself."""
    p = Path(path)
    if p.is_dir():
        found = [p / name for name in ("episodes.jsonl", "episodes.csv") if (p / name).is_file()]
        if not found:
            raise FileNotFoundError(f"{p}: no episodes.jsonl or episodes.csv in it; pass a closed-loop store or report")
        p = found[0]
    if p.suffix == ".jsonl":
        rows = [json.loads(line) for line in p.read_text(encoding="utf-8").splitlines() if line.strip()]
    elif p.suffix == ".csv":
        with p.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    else:
        raise ValueError(f"{p}: expected an episodes.jsonl or episodes.csv")
    return [{"episode": r["episode"], "rmse": float(r["rmse"]), **{k: r[k] for k in CELL}} for r in rows]


def pair_planners(new: list[dict[str, Any]], pairs: list[str]) -> list[dict[str, Any]]:
    """``new`` with each ``NEW=OLD`` of ``pairs`` applied: planner ``NEW`` renamed ``OLD``, its namesake dropped."""
    renames: dict[str, str] = {}
    for pair in pairs:
        new_name, sep, old_name = pair.partition("=")
        if not sep or not new_name or not old_name:
            raise ValueError(f"--pair-planner {pair!r}: expected NEW=OLD, e.g. ppo@runs/x/model.zip=ppo")
        renames[new_name] = old_name
    flown = {r["planner"] for r in new}
    missing = sorted(set(renames) - flown)
    if missing:
        raise ValueError(f"--pair-planner: the new run has no planner {missing}; it flew {sorted(flown)}")
    # a planner of the new run that keeps its name but is a target of a rename would pair twice
    targets = set(renames.values())
    return [
        {**r, "planner": renames.get(r["planner"], r["planner"])}
        for r in new
        if r["planner"] in renames or r["planner"] not in targets
    ]


def compare(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: episodes in both runs, each run's mean RMSE over them, new − old and its CI."""
    tagged = [
        {**r, "budget_km": float(r["budget_km"]), "run": run}
        for run, rows in (("old", old), ("new", new))
        for r in rows
    ]
    return [
        {
            **{k: d[k] for k in CELL},
            "episodes": d["episodes"],
            "rmse_old": d["reference_rmse_mean"],
            "rmse_new": d["rmse_mean"],
            "new_minus_old": d["rmse_diff_mean"],
            "ci95": d["rmse_diff_ci95"],
            "old_better_share": d["reference_better_share"],
        }
        for d in paired_differences(
            tagged, group=CELL, arm="run", unit="episode", reference="old", count_key="episodes"
        )
    ]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", help="the earlier run: a store, a report folder or its episodes file")
    ap.add_argument("new", help="the later run")
    ap.add_argument(
        "--pair-planner",
        action="append",
        default=[],
        metavar="NEW=OLD",
        help="pair the new run's planner NEW with the old run's OLD (repeatable)",
    )
    ap.add_argument("--out-dir", default=None, help="write summary.md and pairs.csv here (default: print only)")
    args = ap.parse_args(argv)
    try:
        new = pair_planners(load_episodes(args.new), args.pair_planner)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    rows = compare(load_episodes(args.old), new)
    if not rows:
        print("the two runs share no episode of any cell", file=sys.stderr)
        return 1
    lines = [
        f"New − old RMSE (normalised), paired by episode; old `{args.old}`, new `{args.new}`"
        + "".join(f"; new `{p.partition('=')[0]}` paired as `{p.partition('=')[2]}`" for p in args.pair_planner)
        + ".",
        "Each run's mean is over the paired episodes only.",
        "",
        "| budget km | planner | reconstructor | episodes | old | new | new − old, mean ± 95 % CI | old better |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['budget_km']:g} | {r['planner']} | {r['reconstructor']} | {r['episodes']} | {r['rmse_old']:.4f} | "
            f"{r['rmse_new']:.4f} | {r['new_minus_old']:+.4f} ± {r['ci95']:.4f} | {r['old_better_share']:.0%} |"
        )
    if args.out_dir:
        write_table_report(args.out_dir, "pairs.csv", rows, lines)
    else:
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
