"""Paired comparisons: two arms (planners, reconstructors) scored on the same units (episodes,
fields), so their difference is judged per unit, with a Student-t 95 % confidence interval."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy import stats as sps


def ci95(values: np.ndarray) -> float:
    """Half-width of the 95 % confidence interval of the mean (NaN for fewer than 2 values)."""
    if len(values) < 2:
        return float("nan")
    return float(sps.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))


def paired_differences(
    rows: Iterable[dict[str, Any]],
    *,
    group: Sequence[str],
    arm: str,
    unit: str,
    reference: str,
    count_key: str = "pairs",
) -> list[dict[str, Any]]:
    """Per ``group`` and arm ≠ ``reference``: over the units (``unit`` values) both were scored
    on, each one's mean RMSE, the mean of RMSE(arm) − RMSE(reference), its 95 % CI, and the
    share of those units where the reference is better. ``group`` and ``arm`` name row fields."""
    by: dict[tuple, dict[Any, float]] = defaultdict(dict)
    for r in rows:
        by[(*(r[g] for g in group), r[arm])][r[unit]] = r["rmse"]
    out = []
    for key, per_unit in sorted(by.items()):
        *where, name = key
        ref = by.get((*where, reference))
        if name == reference or not ref:
            continue
        common = sorted(set(per_unit) & set(ref))
        if not common:
            continue
        d = np.array([per_unit[u] - ref[u] for u in common])
        out.append(
            {
                **dict(zip(group, where, strict=True)),
                arm: name,
                "reference": reference,
                count_key: len(common),
                "rmse_mean": float(np.mean([per_unit[u] for u in common])),
                "reference_rmse_mean": float(np.mean([ref[u] for u in common])),
                "rmse_diff_mean": float(d.mean()),
                "rmse_diff_ci95": ci95(d),
                "reference_better_share": float(np.mean(d > 0)),
            }
        )
    return out
