"""The training logs: a CSV table and the same curves as TensorBoard scalars."""

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from uram_sim.training_log import write_training_log


def _scalars(folder):
    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(s.step, s.value) for s in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_the_events_hold_exactly_the_csvs_rows_after_a_resume(tmp_path):
    rows = [{"epoch": e, "keep": 0.25, "train_nll": 1.0 / e, "note": "warm-up" if e == 1 else ""} for e in (1, 2, 3)]
    csv_path, events = write_training_log(tmp_path, rows)
    assert csv_path.read_text().splitlines()[0] == "epoch,keep,train_nll,note"
    assert events.parent == tmp_path / "tensorboard" and "tfevents" in events.name
    assert _scalars(tmp_path / "tensorboard") == {
        "log/keep": [(1, 0.25), (2, 0.25), (3, 0.25)],
        "log/train_nll": [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3, rel=1e-6))],
    }  # text columns are not scalars
    # a resume from epoch 1's checkpoint: the rows as read back from the CSV (text), cut to
    # epoch 1, then epoch 2 again with another value
    resumed = [
        {"epoch": "1", "keep": "0.25", "train_nll": "1.0", "note": "warm-up"},
        {"epoch": 2, "keep": 0.25, "train_nll": 0.7},
    ]
    write_training_log(tmp_path, resumed)
    assert _scalars(tmp_path / "tensorboard")["log/train_nll"] == [(1, 1.0), (2, pytest.approx(0.7, rel=1e-6))]
    assert [p.name for p in (tmp_path / "tensorboard").iterdir()] == [events.name]  # nothing left over
    with pytest.raises(ValueError, match="no 'step' column"):
        write_training_log(tmp_path, rows, "progress.csv", step_key="step")
    with pytest.raises(ValueError, match="whole numbers"):
        write_training_log(tmp_path, [{"step": 1.5, "loss": 0.1}], "progress.csv", step_key="step")
    assert not (tmp_path / "progress.csv").exists()  # bad rows write nothing
