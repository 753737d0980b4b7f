"""A training run's log: a CSV table (one row per epoch or step), mirrored as TensorBoard scalars.

Every trainer keeps its log as a list of rows and writes it whole after each epoch (or
evaluation), so a run resumed from its checkpoint, which cuts the rows back to the
checkpoint's epoch, leaves no trace of the epochs it redoes. The TensorBoard events are
written the same way: regenerated from the rows into ``tensorboard/`` beside the CSV, then
moved into place, so ``tensorboard --logdir OUT_DIR`` shows exactly the CSV's curves, and a
crash mid-write leaves the previous file.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from uram_sim.fileio import atomic_write_csv

TENSORBOARD_DIR = "tensorboard"


def write_training_log(
    out_dir: str | os.PathLike[str],
    rows: Sequence[Mapping[str, Any]],
    csv_name: str = "log.csv",
    step_key: str = "epoch",
) -> tuple[Path, Path]:
    """Write ``rows`` to ``out_dir/csv_name`` and as TensorBoard scalars, both atomically.

    Each numeric column other than ``step_key`` becomes a scalar tagged ``<csv stem>/<column>``
    at the row's ``step_key`` (values read back from a CSV as text count as numbers too).
    Returns the CSV's and the event file's paths.

    Raises:
        ValueError: a row without ``step_key``, or whose step is not a whole number (then
            nothing is written).
    """
    scalars = [(_step(row, step_key), _numbers(row, step_key)) for row in rows]  # checked before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / csv_name
    atomic_write_csv(csv_path, rows)
    return csv_path, _write_events(out / TENSORBOARD_DIR, Path(csv_name).stem, scalars)


def _write_events(folder: Path, run: str, scalars: Sequence[tuple[int, dict[str, float]]]) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"events.out.tfevents.{run}"  # TensorBoard reads any file named *tfevents*
    with tempfile.TemporaryDirectory(dir=folder, prefix=".writing-") as scratch:
        writer = SummaryWriter(log_dir=scratch)
        for step, values in scalars:
            for column, value in values.items():
                writer.add_scalar(f"{run}/{column}", value, step)
        writer.close()
        (written,) = Path(scratch).glob("events.out.tfevents.*")
        written.replace(target)
    return target


def _step(row: Mapping[str, Any], step_key: str) -> int:
    if step_key not in row:
        raise ValueError(f"a log row has no {step_key!r} column (its columns: {', '.join(row)}); pass step_key")
    step = float(row[step_key])
    if not step.is_integer():
        raise ValueError(f"{step_key}={row[step_key]!r} in a log row: TensorBoard's steps are whole numbers")
    return int(step)


def _numbers(row: Mapping[str, Any], step_key: str) -> dict[str, float]:
    """The row's numeric cells but the step, as floats (text from a CSV included; NaN dropped)."""
    out = {}
    for column, value in row.items():
        if column == step_key or value is None or isinstance(value, bool):
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            continue
        if not math.isnan(number):
            out[column] = number
    return out
