"""The flight-and-perception figures: tracking, hover, height map, depth agreement, safety.

Run: ``.venv/bin/python scripts/flight_figures.py [--out flight_figures.md]``. Prints a
Markdown table (and writes it if ``--out`` is given). The checks live in
``uram_sim.bench.flight_checks``; the tests assert their thresholds on the same
functions. Speed is ``uram-sim bench sim``.
"""

from __future__ import annotations

import argparse

from uram_sim.bench.flight_checks import perception, safety, tracking
from uram_sim.fileio import atomic_write_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", help="also write the table to this Markdown file")
    args = parser.parse_args()
    rows = []
    for name, figures in (("tracking", tracking()), ("perception", perception()), ("safety", safety())):
        for key, value in figures.items():
            rows.append(
                f"| {name} | {key} | {value:.4g} |" if isinstance(value, float) else f"| {name} | {key} | {value} |"
            )
    table = "\n".join(["| check | figure | value |", "|---|---|---|", *rows])
    print(table)
    if args.out:
        atomic_write_text(args.out, table + "\n")


if __name__ == "__main__":
    main()
