"""Comparing a run's settings with the ones a stored record was made under (a checkpoint, a
``train_config.json``, a benchmark store's stamp), so a resumed run names what changed."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def changed_settings(before: Mapping[str, Any], now: Mapping[str, Any], ignored: Iterable[str] = ()) -> list[str]:
    """The keys, sorted, whose values differ between ``before`` and ``now`` (a key missing on
    one side differs), leaving out ``ignored``."""
    skip = set(ignored)
    return sorted(k for k in before.keys() | now.keys() if k not in skip and before.get(k) != now.get(k))
