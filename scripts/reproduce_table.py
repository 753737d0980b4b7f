"""Regenerate the README's closed-loop table: run (or resume) `uram-sim bench closed-loop`
with the given settings, then replace the block between the README's table markers with
the resulting table and the command that made it.

    .venv/bin/python scripts/reproduce_table.py --scenes 35 --tx-per-scene 1

Every argument is passed to `uram-sim bench closed-loop` as it is.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from uram_sim.cli import main as cli_main
from uram_sim.fileio import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- closed-loop-table -->", "<!-- /closed-loop-table -->"


def main(argv: list[str]) -> int:
    out_dir = "bench-closed-loop"
    if "--out-dir" in argv:
        out_dir = argv[argv.index("--out-dir") + 1]
    status = cli_main(["bench", "closed-loop", *argv])
    if status != 0:
        return status
    table = (Path(out_dir) / "table.md").read_text(encoding="utf-8")
    body = table.split("\n", 1)[1].strip()  # without the report's own heading
    body = body.replace("\n## ", "\n### ")  # its sections sit under the README's section
    command = shlex.join([".venv/bin/uram-sim", "bench", "closed-loop", *argv])
    block = f"{BEGIN}\nMade with `{command}` (`scripts/reproduce_table.py` passes its arguments on).\n\n{body}\n{END}"
    readme = ROOT / "README.md"
    text = readme.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        print(f"README.md has no {BEGIN} … {END} block to replace", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    atomic_write_text(readme, head + block + tail)
    print(f"updated {readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
