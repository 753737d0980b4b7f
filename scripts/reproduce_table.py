"""Regenerate a closed-loop table of the README: run (or resume) `uram-sim bench
closed-loop` with the given settings, then replace the block between the README's table
markers with the resulting table and the command that made it.

    .venv/bin/python scripts/reproduce_table.py --scenes 35 --tx-per-scene 1

Every argument is passed to `uram-sim bench closed-loop` as it is, except
``--readme-block NAME``: the README block to replace, between ``<!-- closed-loop-table-NAME -->``
and ``<!-- /closed-loop-table-NAME -->`` (default: the main table, ``<!-- closed-loop-table -->``).
Without benchmark arguments it runs the block's own "Made with" command again, so

    .venv/bin/python scripts/reproduce_table.py --readme-block search

flies (or, where the store has them, reuses) the episodes of the table as it stands.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from pathlib import Path

from uram_sim.cli import main as cli_main
from uram_sim.fileio import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]


def markers(block: str | None) -> tuple[str, str]:
    """The README's begin and end markers of a table block."""
    name = "closed-loop-table" + (f"-{block}" if block else "")
    return f"<!-- {name} -->", f"<!-- /{name} -->"


def made_with(block_text: str) -> list[str] | None:
    """The benchmark arguments of a block's "Made with `… bench closed-loop ARGS`" line."""
    found = re.search(r"Made with `[^`]*?bench closed-loop([^`]*)`", block_text)
    return shlex.split(found.group(1)) if found else None


def main(argv: list[str]) -> int:
    own = argparse.ArgumentParser(add_help=False)
    own.add_argument("--readme-block", default=None)
    ns, argv = own.parse_known_args(argv)  # the rest goes to the benchmark as it is
    block = ns.readme_block
    begin, end = markers(block)
    readme = ROOT / "README.md"
    text = readme.read_text(encoding="utf-8")
    if begin not in text or end not in text:
        # checked before the run, so hours of episodes are not flown for nothing
        print(f"README.md has no {begin} … {end} block to replace; add the two markers first", file=sys.stderr)
        return 2
    if not argv:
        argv = made_with(text.split(begin, 1)[1].split(end, 1)[0])
        if argv is None:
            message = f"the README's {begin} block has no 'Made with' command; pass the benchmark's arguments"
            print(message, file=sys.stderr)
            return 2
        print("settings of the block:", shlex.join(argv))
    store = argparse.ArgumentParser(add_help=False)
    store.add_argument("--out-dir", default="bench-closed-loop")
    out_dir = store.parse_known_args(argv)[0].out_dir
    status = cli_main(["bench", "closed-loop", *argv])
    if status != 0:
        return status
    table = (Path(out_dir) / "table.md").read_text(encoding="utf-8")
    body = table.split("\n", 1)[1].strip()  # without the report's own heading
    body = body.replace("\n## ", "\n### ")  # its sections sit under the README's section
    command = shlex.join([".venv/bin/uram-sim", "bench", "closed-loop", *argv])
    new_block = (
        f"{begin}\nMade with `{command}` (`scripts/reproduce_table.py` passes its arguments on).\n\n{body}\n{end}"
    )
    text = readme.read_text(encoding="utf-8")  # again: it may have been edited during the run
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    atomic_write_text(readme, head + new_block + tail)
    print(f"updated {readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
