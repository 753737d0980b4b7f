"""Paired comparisons: two arms (planners, reconstructors) scored on the same units (episodes,
fields), so their difference is judged per unit, with a Student-t 95 % confidence interval.

Units that share a scene (its transmitters) are not independent draws: the same streets shape
every field of a scene. Beside the interval over units, :func:`ci95_by_cluster` gives the one
over scenes, each scene's units averaged first, which does not count a scene's transmitters
as independent evidence (the closed loop's scene intervals are 1.1-1.4 times its episode
ones)."""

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


def ci95_by_cluster(values: np.ndarray, clusters: Sequence[Any]) -> float:
    """Half-width of the 95 % confidence interval of the mean of ``values`` over their clusters:
    :func:`ci95` of the clusters' means (NaN for fewer than 2 clusters). With one value per
    cluster it is :func:`ci95`."""
    by: dict[Any, list[float]] = defaultdict(list)
    for v, c in zip(values, clusters, strict=True):
        by[c].append(float(v))
    return ci95(np.array([np.mean(v) for v in by.values()]))


def paired_differences(
    rows: Iterable[dict[str, Any]],
    *,
    group: Sequence[str],
    arm: str,
    unit: str,
    reference: str,
    count_key: str = "pairs",
    cluster: str | None = None,
) -> list[dict[str, Any]]:
    """Per ``group`` and arm ≠ ``reference``: over the units (``unit`` values) both were scored
    on, each one's mean RMSE, the mean of RMSE(arm) − RMSE(reference), its 95 % CI over the
    units and, given a ``cluster`` field, over its values (:func:`ci95_by_cluster`; without one
    every unit is its own cluster), and the share of those units where the reference is
    better. ``group``, ``arm`` and ``cluster`` name row fields."""
    by: dict[tuple, dict[Any, float]] = defaultdict(dict)
    cluster_of: dict[Any, Any] = {}
    for r in rows:
        by[(*(r[g] for g in group), r[arm])][r[unit]] = r["rmse"]
        cluster_of[r[unit]] = r[unit] if cluster is None else r[cluster]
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
                "clusters": len({cluster_of[u] for u in common}),
                "rmse_diff_ci95_by_cluster": ci95_by_cluster(d, [cluster_of[u] for u in common]),
                "reference_better_share": float(np.mean(d > 0)),
            }
        )
    return out
