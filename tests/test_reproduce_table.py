"""scripts/reproduce_table.py reads each README table's own settings back."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("reproduce_table", ROOT / "scripts" / "reproduce_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_readme_table_names_the_settings_it_was_made_with():
    script = _script()
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    for block in (None, "grid", "search"):
        begin, end = script.markers(block)
        assert begin in text and end in text, block
        args = script.made_with(text.split(begin, 1)[1].split(end, 1)[0])
        assert args is not None and "--out-dir" in args and "--planners" in args, block
    assert script.made_with("no command here") is None
    assert script.made_with("Made with `uram-sim bench closed-loop --budgets-km 1 --out-dir 'a b'`") == [
        "--budgets-km",
        "1",
        "--out-dir",
        "a b",
    ]
