"""The offline reconstruction benchmark (``../shared/BENCHMARK.md``, "Offline reconstruction benchmark").

Every test-split field (the RL and evaluation scenes, every transmitter built) is observed
through each radio mask — i.i.d. at 0.5, 1, 2, 5 % of the valid cells, and flight-shaped
(random polylines of exactly 1, 2, 4 km flown at 10 Hz and 10 m/s, clear of the buildings:
:func:`~uram_sim.recon.masks.flight_path`) — with 2 dB scanner noise, and
with 0, 50 or 100 % of the height map visible (block-wise, as in training). For each
reconstructor and setting the benchmark records RMSE over the valid cells of all layers
(normalised and dB; no-ray cells count at the 150 dB clip) and per layer, calibration
(coverage of the 50 / 90 / 95 % Gaussian intervals of mean ± √U, expected calibration
error over 10 levels, Spearman correlation of U with the squared error) and the latency
of one belief update (the median of ``latency_repeats`` timed calls), beside the machine's
float32 matrix-product throughput read before each field
(:func:`~uram_sim.bench.machine.gemm_gflops`), so that latencies measured on machines
of different speed can be told apart.

Each field draws each setting's masks and noise from a seed of its own (of the field and
the setting's values, :func:`setting_rngs`), and with an output folder its rows are stored as
soon as it is done, so an interrupted run continues where it stopped
(:func:`run_offline_benchmark`).
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import random
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as sps

from uram_sim.bench.machine import gemm_gflops
from uram_sim.bench.paired import paired_differences
from uram_sim.fileio import JsonLinesStore, atomic_write_bytes, atomic_write_csv, atomic_write_text, file_sha256
from uram_sim.preflight import check_answers_grid
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import CLIP_DB
from uram_sim.recon.belief import Observation, calibration_error, interval_coverage
from uram_sim.recon.masks import block_geometry_mask, iid_radio_mask, scanner_readings, trajectory_radio_mask
from uram_sim.recon.registry import RECONSTRUCTORS, make_reconstructor, reconstructor_weights_file
from uram_sim.recon.train import MapSet, load_maps
from uram_sim.registry import source_digest
from uram_sim.settings import changed_settings

BENCHMARK_SPLITS = ("rl", "eval")  # the test split: its Stage II scenes and its evaluation scenes


@dataclass(frozen=True)
class OfflineBenchConfig:
    """Settings of ``uram-sim bench recon``.

    Attributes:
        dataset: Dataset name or folder.
        reconstructors: Registered names to compare.
        iid_fractions: Shares of valid cells observed i.i.d.
        trajectory_km: Lengths of the flight-shaped masks [km].
        geometry_visible: Shares of the height map visible.
        noise_db: Scanner noise on observed values [dB].
        floor_gain_db: Censor observed values at this path gain [dB], as the scanner reports
            readings below its sensitivity (−120 dB: the closed loop's scanner); ``None``, the
            benchmark's protocol, does not.
        max_maps: Use at most this many test fields, spread evenly over the field list so
            every test scene is represented (``None``: all).
        seed: Seed of the masks.
        latency_repeats: Timed calls per field, setting and reconstructor; a row's latency is
            their median, so a moment of preemption by the host does not count as the
            reconstructor's (single calls of the same S = 10 update ranged from 11.6 to 42 ms
            within one run on a 2-core VM). The calls after the scored one go to a copy of the
            reconstructor, and every scored call starts from a seed of its own, so the beliefs
            scored are those of a run with one call.
    """

    dataset: str = "uram-150"
    reconstructors: tuple[str, ...] = ("bayes_unet", "gp", "idw")
    iid_fractions: tuple[float, ...] = (0.005, 0.01, 0.02, 0.05)
    trajectory_km: tuple[float, ...] = (1.0, 2.0, 4.0)
    geometry_visible: tuple[float, ...] = (0.0, 0.5, 1.0)
    noise_db: float = 2.0
    floor_gain_db: float | None = None
    max_maps: int | None = None
    seed: int = 0
    latency_repeats: int = 1

    def __post_init__(self) -> None:
        if self.latency_repeats < 1:
            raise ValueError(f"latency_repeats must be at least 1, got {self.latency_repeats}")
        for name, low_open in (("iid_fractions", True), ("geometry_visible", False)):
            bad = [v for v in getattr(self, name) if not (0 < v <= 1 if low_open else 0 <= v <= 1)]
            if bad:
                raise ValueError(
                    f"{name} holds {bad}: each must be a share in {'(0, 1]' if low_open else '[0, 1]'} "
                    "(0.02 for 2 %, not 2)"
                )
        if any(not km > 0 for km in self.trajectory_km):
            raise ValueError(f"trajectory_km must be positive, got {self.trajectory_km}")

    @classmethod
    def headline(cls, dataset: str, reconstructors: Sequence[str], max_maps: int | None) -> OfflineBenchConfig:
        """The issue's headline settings alone: 2 % i.i.d. and 1 km flights with the whole
        height map visible (``--iid 0.02 --flight-km 1 --geometry 1``), as the experiments run."""
        return cls(
            dataset=dataset,
            reconstructors=tuple(reconstructors),
            max_maps=max_maps,
            iid_fractions=(0.02,),
            trajectory_km=(1.0,),
            geometry_visible=(1.0,),
        )


def belief_metrics(mean: np.ndarray, uncertainty: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """RMSE (normalised, dB, per layer) and calibration of one belief against the truth."""
    if mean.shape != truth.shape or uncertainty.shape != truth.shape:
        raise ValueError(
            f"the belief's mean {mean.shape} and uncertainty {uncertainty.shape} must have the "
            f"truth's shape {truth.shape} (layers, rows, columns); check the reconstructor's Belief"
        )
    err = (mean - truth)[valid]
    u = np.maximum(uncertainty[valid], 1e-12)
    rmse = float(np.sqrt(np.mean(err**2)))
    z = np.abs(err) / np.sqrt(u)
    # a rank correlation with a constant is undefined (a flat uncertainty, such as a prior's)
    ranked = len(err) > 2 and np.ptp(u) > 0 and np.ptp(err**2) > 0
    rho = sps.spearmanr(u, err**2).statistic if ranked else np.nan
    out = {
        "rmse": rmse,
        "rmse_db": rmse * CLIP_DB,
        "coverage50": interval_coverage(z, 0.5),
        "coverage90": interval_coverage(z, 0.9),
        "coverage95": interval_coverage(z, 0.95),
        "ece": calibration_error(z),
        "spearman": float(rho),
    }
    for k in range(truth.shape[0]):
        e = (mean[k] - truth[k])[valid[k]]
        out[f"rmse_layer{k}"] = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
    return out


def _settings(cfg: OfflineBenchConfig) -> list[tuple[str, float, float]]:
    out = []
    for g in cfg.geometry_visible:
        out += [("iid", f, g) for f in cfg.iid_fractions]
        out += [("trajectory", km, g) for km in cfg.trajectory_km]
    return out


def benchmark_fields(total: int, limit: int | None) -> list[int]:
    """Indices of the fields to use: all, or ``limit`` of them evenly spaced (the list is in
    scene order, so the first ``limit`` would cover one or two scenes only)."""
    if limit is None or limit >= total:
        return list(range(total))
    if limit < 1:
        raise ValueError(f"max_maps={limit}: use at least 1 field, or None for all")
    return sorted(set(np.rint(np.linspace(0, total - 1, limit)).astype(int).tolist()))


def observe_field(
    maps: MapSet,
    grid: Any,
    i: int,
    setting: tuple[str, float, float],
    cfg: OfflineBenchConfig,
    rngs: tuple[np.random.Generator, np.random.Generator] | None = None,
) -> tuple[Observation, np.ndarray]:
    """The observation of field ``i`` under one setting ``(mask kind, amount, geometry share)``
    and the radio mask it observes. ``rngs`` draw the radio mask and noise, then the geometry
    mask (default: the benchmark's, :func:`setting_rngs`)."""
    kind, amount, geo_share = setting
    radio_rng, geometry_rng = rngs if rngs is not None else setting_rngs(cfg.seed, i, setting)
    truth, valid, height = maps.target[i], maps.valid[i], maps.height[i]
    if kind == "iid":
        mask = iid_radio_mask(valid, amount, radio_rng)
    else:
        mask = trajectory_radio_mask(valid, grid, 1.0, radio_rng, max_length_m=amount * 1000.0, height_m=height)
    values = scanner_readings(truth, cfg.noise_db, radio_rng, cfg.floor_gain_db)
    if 0 < geo_share < 1:
        geo = block_geometry_mask(grid.shape, 5, geo_share, geometry_rng)
    else:
        geo = np.full(grid.shape, geo_share >= 1)
    obs = Observation(
        grid,
        np.where(mask, values, 0).astype(np.float32),
        mask.astype(np.int32),
        np.where(geo, height, 0).astype(np.float32),
        geo,
    )
    return obs, mask


def headline_experiment_parser(description: str) -> argparse.ArgumentParser:
    """The arguments of a script that scores a variant at :meth:`OfflineBenchConfig.headline`'s
    settings: ``--dataset``, ``--max-maps`` (60) and ``--out-dir``; the script adds its own."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--max-maps", type=int, default=60, help="test fields, spread over the scenes")
    parser.add_argument("--out-dir", required=True)
    return parser


def warm_up(reconstructors: dict[str, Any], maps: MapSet, grid: Any, i: int, cfg: OfflineBenchConfig) -> None:
    """One untimed call of each reconstructor (by spec) on field ``i``: a cold call (allocator,
    kernel selection) took 30 ms against 18 ms warm for the Bayesian UNet. Every scored
    observation and call draws from a seed of its own, so the benchmark's rows do not depend
    on it. A reconstructor that cannot answer the dataset's grid stops the run here, before
    any field is scored (:func:`~uram_sim.preflight.check_answers_grid`)."""
    obs, _ = observe_field(maps, grid, i, ("iid", 0.02, 1.0), cfg)
    for spec, rec in reconstructors.items():
        check_answers_grid(spec, rec, obs, cfg.dataset)


def timing_twin(name: str, reconstructor: Any) -> Any:
    """A copy of a reconstructor for the repeated timing calls, which must not move the
    scored reconstructor's random state."""
    try:
        return copy.deepcopy(reconstructor)
    except Exception as err:  # a user's reconstructor may hold what cannot be copied
        raise ValueError(
            f"reconstructor {name!r} cannot be copied for repeated timing ({err}); "
            f"time it with one call per field (latency_repeats=1, `--latency-repeats 1`)"
        ) from err


def timed_update(reconstructor: Any, observation: Observation) -> tuple[Any, float]:
    """The belief of one update and its wall time [s]."""
    t0 = time.perf_counter()
    belief = reconstructor.reconstruct(observation)
    return belief, time.perf_counter() - t0


def timed_calls(reconstructor: Any, observation: Observation, calls: int) -> list[float]:
    """Seconds of each of ``calls`` belief updates. They may move the global random states:
    every scored call starts from a seed of its own (:func:`seed_reconstructor`)."""
    return [timed_update(reconstructor, observation)[1] for _ in range(calls)]


def run_offline_benchmark(
    cfg: OfflineBenchConfig, progress: Callable[[str], None] = print, store_dir: str | Path | None = None
) -> list[dict[str, Any]]:
    """One row per (field, setting, reconstructor).

    Every field draws each setting's masks and noise from a seed of its own
    (:func:`setting_rngs`), and every reconstructor's call on it starts from one too
    (:func:`call_seed`), so a field's rows do not depend on which fields, settings or
    reconstructors the run holds beside it. With ``store_dir``, each finished field's
    rows are appended to ``store_dir/fields.jsonl`` at once, and a run that finds them there
    (made under the same settings, weights and code: ``fields.stamp.json``) continues after
    them with the rows an uninterrupted run gives (latencies aside).

    Raises:
        ValueError: ``store_dir`` holds fields of a run with other settings, weights or code.
    """
    maps, grid = load_maps(cfg.dataset, splits=BENCHMARK_SPLITS)
    picked = benchmark_fields(len(maps.target), cfg.max_maps)
    recs = {name: make_reconstructor(name) for name in cfg.reconstructors}
    store = None
    done_rows: dict[int, list[dict[str, Any]]] = {}
    if store_dir is not None:
        store = JsonLinesStore(Path(store_dir) / "fields.jsonl")
        _check_store_stamp(Path(store_dir), benchmark_stamp(cfg), bool(store.rows()))
        store.repair()
        done_rows = {int(f["field"]): f["rows"] for f in store.rows()}
        if done_rows:
            progress(f"offline benchmark: {len(done_rows)} of {len(picked)} fields already in {store.path}")

    warm_up(recs, maps, grid, picked[0], cfg)
    twins = {name: timing_twin(name, rec) for name, rec in recs.items()} if cfg.latency_repeats > 1 else {}
    rows = []
    for done, i in enumerate(picked, start=1):
        if i in done_rows:
            rows += done_rows[i]
            continue
        field_rows = []
        truth, valid = maps.target[i], maps.valid[i]
        machine_gflops = gemm_gflops()
        for setting in _settings(cfg):
            kind, amount, geo_share = setting
            obs, mask = observe_field(maps, grid, i, setting, cfg)
            for name, rec in recs.items():
                seed_reconstructor(rec, call_seed(cfg.seed, i, setting, name))
                belief, first_s = timed_update(rec, obs)
                seconds = [first_s]
                if name in twins:
                    seconds += timed_calls(twins[name], obs, cfg.latency_repeats - 1)
                m = belief_metrics(belief.mean, belief.uncertainty, truth, valid)
                field_rows.append(
                    {
                        "map": i,
                        "scene": maps.scene[i],
                        "mask": kind,
                        "amount": amount,
                        "geometry_visible": geo_share,
                        "reconstructor": name,
                        "observed_cells": int(mask.sum()),
                        "latency_ms": float(np.median(seconds)) * 1e3,
                        "machine_gflops": machine_gflops,
                        **m,
                    }
                )
        if store is not None:
            store.append({"field": i, "rows": field_rows})
        rows += field_rows
        progress(f"offline benchmark: field {done}/{len(picked)}")
    return rows


def setting_key(setting: tuple[str, float, float]) -> int:
    """A setting ``(mask kind, amount, geometry share)`` as a number to seed from: of its
    values, not of its place in the run's list."""
    kind, amount, geo_share = setting
    return zlib.crc32(f"{kind}|{float(amount)!r}|{float(geo_share)!r}".encode())


def setting_rngs(seed: int, field: int, setting: tuple[str, float, float]) -> tuple[np.random.Generator, ...]:
    """The generators of field ``field``'s draws under ``setting``: the radio mask and scanner
    noise from one seeded by the mask kind and amount, the geometry mask from one seeded by the
    share visible. Seeded by values, not by places in the run's list, a field gets the same draws
    whichever other settings the run holds (``--iid 0.02`` alone pairs field by field with the
    whole protocol), and the geometry sweep's settings observe the same radio samples, so what
    the height map is worth is measured paired."""
    kind, amount, geo_share = setting

    def generator(key: str) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([seed, field, zlib.crc32(key.encode())]))

    return generator(f"{kind}|{float(amount)!r}"), generator(f"geometry|{float(geo_share)!r}")


def call_seed(seed: int, field: int, setting: tuple[str, float, float], reconstructor: str) -> int:
    """The seed a reconstructor's call starts from: of the benchmark's seed, the field's index,
    the setting (:func:`setting_key`) and the reconstructor's name (not its place in the list)."""
    key = zlib.crc32(reconstructor.encode())
    return int(np.random.SeedSequence([seed, field, setting_key(setting), key]).generate_state(1)[0])


def seed_reconstructor(reconstructor: Any, seed: int) -> None:
    """Start Python's, NumPy's and torch's global random states from ``seed``, and the
    reconstructor's own through its ``seed(int)`` method where it has one (the Bayesian UNet's
    MC-dropout masks). A reconstructor with a random state of its own and no such method is
    scored as it is, so its rows depend on the calls before."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (a user's reconstructor may draw from it)
    torch.manual_seed(seed)
    own = getattr(reconstructor, "seed", None)
    if callable(own):
        own(seed)


def benchmark_stamp(cfg: OfflineBenchConfig) -> dict[str, Any]:
    """What a stored field's rows were made under: the settings, each reconstructor's weights
    (SHA-256) and code (:meth:`~uram_sim.registry.Registry.code_digest`), the code of the
    benchmark and its masks, and the built scenes the fields come from (their shards' SHA-256,
    in the manifest's order): a stored field is known by its place among the built fields, so a
    scene built or traced further since would give its place to another field."""
    parts = {}
    for name in cfg.reconstructors:
        weights = reconstructor_weights_file(name)
        parts[name] = {
            "code": RECONSTRUCTORS.code_digest(name),
            "weights": file_sha256(weights) if weights is not None else None,
        }
    config = json.loads(json.dumps(asdict(cfg)))  # the types the file holds
    return {
        "config": config,
        "reconstructors": parts,
        "benchmark_code": source_digest(__name__, skip=(RECONSTRUCTORS.loader,)),
        "fields": {
            s["id"]: s["sha256"]
            for s in load_manifest(dataset_dir(cfg.dataset))["scenes"]
            if s["split"] in BENCHMARK_SPLITS and s.get("sha256")
        },
    }


def _check_store_stamp(store_dir: Path, stamp: dict[str, Any], has_fields: bool) -> None:
    """Write the stamp for a new store; refuse to add to one made under another, or to one
    whose stamp is gone."""
    path = store_dir / "fields.stamp.json"
    if has_fields and not path.is_file():
        raise ValueError(
            f"{store_dir}/fields.jsonl holds benchmarked fields but {path.name} is missing, so what they were made "
            f"under is unknown; give this run another --out-dir, or delete {store_dir}/fields.jsonl to benchmark "
            "every field again"
        )
    if has_fields:
        before = json.loads(path.read_text(encoding="utf-8"))
        changed = changed_settings(before, stamp)
        if changed:
            detail = [f"{k}: " + ", ".join(changed_settings(before.get(k, {}), stamp.get(k, {}))) for k in changed]
            raise ValueError(
                f"{store_dir}/fields.jsonl holds fields benchmarked under other settings ({'; '.join(detail)}); "
                f"give this run another --out-dir, or delete {store_dir}/fields.jsonl to benchmark every field again"
            )
        return
    atomic_write_text(path, json.dumps(stamp, indent=1) + "\n")


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Means per (reconstructor, mask, amount, geometry)."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["reconstructor"], r["mask"], r["amount"], r["geometry_visible"])].append(r)
    keys = ("rmse", "rmse_db", "coverage50", "coverage90", "coverage95", "ece", "spearman")
    keys += ("latency_ms", "machine_gflops", *layer_keys(rows))
    out = []
    for (rec, mask, amount, geo), rs in sorted(groups.items()):
        out.append(
            {
                "reconstructor": rec,
                "mask": mask,
                "amount": amount,
                "geometry_visible": geo,
                "fields": len(rs),
                **{k: _nan_mean([r.get(k, np.nan) for r in rs]) for k in keys},
            }
        )
    return out


def layer_keys(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The per-layer RMSE columns of the rows (``rmse_layer0`` … from the lowest layer up)."""
    layers = {int(k.removeprefix("rmse_layer")) for r in rows for k in r if k.startswith("rmse_layer")}
    return [f"rmse_layer{k}" for k in sorted(layers)]


def _nan_mean(values: Sequence[float]) -> float:
    """The mean of the values that are numbers; NaN if none is (a column that rows written
    by an older version lack, such as ``machine_gflops``)."""
    finite = [v for v in values if not np.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _setting(row: dict[str, Any]) -> str:
    """The mask, amount and geometry cells of a table row."""
    amount = f"{100 * row['amount']:g} %" if row["mask"] == "iid" else f"{row['amount']:g} km"
    return f"{row['mask']} | {amount} | {100 * row['geometry_visible']:.0f} %"


def _markdown(header: Sequence[str], body: Iterable[str]) -> str:
    """A Markdown table: the header's cells, then one line per body row (its cells, joined)."""
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *(f"| {r} |" for r in body)])


def markdown_table(summary: Sequence[dict[str, Any]]) -> str:
    header = ("reconstructor", "mask", "amount", "geometry", "RMSE", "RMSE dB", "cov 50", "cov 90", "cov 95", "ECE")
    return _markdown(
        (*header, "Spearman", "ms", "machine GFLOP/s"),
        (
            f"{s['reconstructor']} | {_setting(s)} | {s['rmse']:.4f} | {s['rmse_db']:.2f} | {s['coverage50']:.3f} | "
            f"{s['coverage90']:.3f} | {s['coverage95']:.3f} | {s['ece']:.3f} | {s['spearman']:.3f} | "
            f"{s['latency_ms']:.1f} | {s['machine_gflops']:.0f}"
            for s in summary
        ),
    )


def altitude_table(summary: Sequence[dict[str, Any]], layer_heights_m: Sequence[float] | None = None) -> str:
    """Normalised RMSE per altitude layer (each the mean over the fields of that layer's RMSE),
    one row per reconstructor and setting; columns headed by the layers' heights when given."""
    keys = layer_keys(summary)
    names = [f"{h:g} m" for h in layer_heights_m] if layer_heights_m else [f"layer {k}" for k in range(len(keys))]
    if len(names) != len(keys):
        raise ValueError(f"{len(names)} layer heights {list(layer_heights_m or [])} for {len(keys)} layers of RMSE")
    return _markdown(
        ("reconstructor", "mask", "amount", "geometry", *names),
        (f"{s['reconstructor']} | {_setting(s)} | " + " | ".join(f"{s[k]:.4f}" for k in keys) for s in summary),
    )


def paired_against(rows: Sequence[dict[str, Any]], reference: str) -> list[dict[str, Any]]:
    """Per setting and reconstructor ≠ ``reference``: RMSE(reconstructor) − RMSE(reference)
    over the fields both were scored on (the same masks), mean and 95 % CI over the fields and
    over their scenes."""
    return paired_differences(
        rows,
        group=("mask", "amount", "geometry_visible"),
        arm="reconstructor",
        unit="map",
        reference=reference,
        count_key="fields",
        cluster="scene",
    )


def paired_by_geometry(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per reconstructor and radio mask: RMSE with each share of the height map visible −
    RMSE with the least of it the run holds, over the same fields. A field observes the same
    radio samples under every share (:func:`setting_rngs`), so this is what the height map is
    worth to the reconstructor, paired; empty for a run of one share."""
    shares = {r["geometry_visible"] for r in rows}
    if len(shares) < 2:
        return []
    return paired_differences(
        rows,
        group=("reconstructor", "mask", "amount"),
        arm="geometry_visible",
        unit="map",
        reference=min(shares),
        count_key="fields",
        cluster="scene",
    )


def paired_table(paired: Sequence[dict[str, Any]]) -> str:
    return _markdown(
        (
            "mask",
            "amount",
            "geometry",
            "reconstructor",
            "fields",
            "RMSE − RMSE(reference), mean ± 95 % CI",
            "95 % CI over scenes",
            "fields where the reference is better",
        ),
        (
            f"{_setting(p)} | {p['reconstructor']} | {p['fields']} | {p['rmse_diff_mean']:+.4f} ± "
            f"{p['rmse_diff_ci95']:.4f} | ± {p['rmse_diff_ci95_by_cluster']:.4f} ({p['clusters']}) | "
            f"{100 * p['reference_better_share']:.0f} %"
            for p in paired
        ),
    )


def write_outputs(
    rows: Sequence[dict[str, Any]], out_dir: str | Path, layer_heights_m: Sequence[float] | None = None
) -> list[Path]:
    """``rows.csv``, ``summary.csv``, ``paired.csv``, ``geometry_paired.csv`` (with several
    shares of the height map: :func:`paired_by_geometry`), ``summary.md`` (the means, the RMSE
    per altitude, every reconstructor paired against the first one benchmarked, then each
    share of the height map paired against the least),
    ``rmse_vs_sampling.png`` and ``rmse_per_altitude.png`` (atomically). ``layer_heights_m``
    [m] heads the altitude columns (``None``: the layers' indices)."""
    out = Path(out_dir)
    summary = summarize(rows)
    reference = rows[0]["reconstructor"] if rows else ""
    paired = paired_against(rows, reference)
    by_geometry = paired_by_geometry(rows)
    paths = []
    tables = [("rows.csv", rows), ("summary.csv", summary), ("paired.csv", paired)]
    for name, data in tables + ([("geometry_paired.csv", by_geometry)] if by_geometry else []):
        atomic_write_csv(out / name, data)
        paths.append(out / name)
    text = markdown_table(summary) + "\n"
    if layer_keys(summary):
        text += "\n## RMSE per altitude (normalised)\n\n" + altitude_table(summary, layer_heights_m) + "\n"
    if paired:
        text += f"\n## Paired against `{reference}` (same fields and masks)\n\n" + paired_table(paired) + "\n"
    if by_geometry:
        least = f"{100 * by_geometry[0]['reference']:.0f} %"
        text += (
            f"\n## What the height map is worth: each share visible against {least} "
            "(same fields and radio samples)\n\n" + paired_table(by_geometry) + "\n"
        )
    atomic_write_text(out / "summary.md", text)
    paths.append(out / "summary.md")
    for name, figure in (
        ("rmse_vs_sampling.png", _sampling_figure(summary)),
        ("rmse_per_altitude.png", _altitude_figure(summary, layer_heights_m)),
    ):
        if figure is not None:
            atomic_write_bytes(out / name, figure)
            paths.append(out / name)
    return paths


def _png(fig: Any) -> bytes:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _sampling_figure(summary: Sequence[dict[str, Any]]) -> bytes:
    """RMSE against the share of cells observed i.i.d., full geometry, one line per reconstructor."""
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    for rec in sorted({s["reconstructor"] for s in summary}):
        pts = sorted(
            (s["amount"], s["rmse"])
            for s in summary
            if s["reconstructor"] == rec and s["mask"] == "iid" and s["geometry_visible"] == 1.0
        )
        if pts:
            ax.plot([100 * a for a, _ in pts], [r for _, r in pts], marker="o", label=rec)
    ax.set_xlabel("observed cells (i.i.d.) [%]")
    ax.set_ylabel("RMSE (normalised)")
    ax.set_title("Offline reconstruction, full geometry")
    ax.grid(alpha=0.3)
    ax.legend()
    return _png(fig)


def _altitude_figure(summary: Sequence[dict[str, Any]], layer_heights_m: Sequence[float] | None) -> bytes | None:
    """RMSE per altitude layer, one panel per mask at the most geometry benchmarked, one line
    per reconstructor; ``None`` without per-layer columns."""
    keys = layer_keys(summary)
    if not keys or not summary:
        return None
    geometry = max(s["geometry_visible"] for s in summary)
    settings = sorted({(s["mask"], s["amount"]) for s in summary if s["geometry_visible"] == geometry})
    altitudes = list(layer_heights_m) if layer_heights_m else list(range(len(keys)))
    fig, axes = _pyplot().subplots(1, len(settings), figsize=(3 * len(settings), 3.4), sharey=True, squeeze=False)
    cells = {(s["reconstructor"], s["mask"], s["amount"], s["geometry_visible"]): s for s in summary}
    for ax, (mask, amount) in zip(axes[0], settings, strict=True):
        for rec in sorted({s["reconstructor"] for s in summary}):
            cell = cells.get((rec, mask, amount, geometry))
            if cell is not None:
                ax.plot(altitudes, [cell[k] for k in keys], marker="o", label=rec)
        ax.set_title(f"{100 * amount:g} % i.i.d." if mask == "iid" else f"{amount:g} km flight")
        ax.set_xlabel("altitude [m]" if layer_heights_m else "layer")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"RMSE (normalised), {100 * geometry:.0f} % geometry")
    axes[0][-1].legend(fontsize=8)
    return _png(fig)


def run_and_report(
    cfg: OfflineBenchConfig,
    out_dir: str | Path,
    store_dir: str | Path | None = None,
    progress: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """:func:`run_offline_benchmark`, then its table printed and :func:`write_outputs` to
    ``out_dir`` with the dataset's altitudes (what ``uram-sim bench recon`` and the experiment
    scripts run); the rows."""
    rows = run_offline_benchmark(cfg, progress=progress, store_dir=store_dir)
    progress(markdown_table(summarize(rows)))
    heights = load_manifest(dataset_dir(cfg.dataset))["grid"]["layer_heights_m"]
    for path in write_outputs(rows, out_dir, heights):
        progress(f"wrote {path}")
    return rows
