"""The closed-loop benchmark (``../shared/BENCHMARK.md``): reconstructors × planners × budgets.

Every (planner, reconstructor, budget) cell flies the same fixed episodes of the dataset
manifest (evaluation scenes × transmitters, each with its start pose and seed), each one
in MuJoCo by default. One row per episode goes to ``episodes.jsonl`` as soon as the episode
ends, so an interrupted run continues where it stopped (a torn last line is ignored). Each
row keeps the SHA-256 of the trained weights its episode loaded and of the source code of its
reconstructor, its planner and the environment (:func:`task_provenance`), so a rerun after an
agent is retrained or its code changes flies again only that agent's episodes, and one after
the environment's code changes flies every episode again; a store refuses outright to mix
episodes flown with other environment, scene or planner settings. The reports are rewritten
from that store at the end:

- ``episodes.csv``: one row per episode;
- ``cells.csv`` and ``summary.json``: per cell, best / average / worst RMSE (normalised and
  dB), the mean's 95 % confidence interval, final Σ, the median and mean of 1 − Σ/Σ₀ and
  the episodes whose Σ rose, crashes, flown distance, steps;
- ``table.md``: the paper's Table "RMSE for Budgets, Planners, and Reconstructors", then
  paired differences against the reference planner (same episodes, per episode);
- ``rmse_vs_budget.png`` and ``rmse_vs_step.png`` (mean RMSE per decision step at the largest budget;
  an episode that has ended keeps its final RMSE).
"""

from __future__ import annotations

import io
import json
import math
import time
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uram_sim.bench.paired import ci95, ci95_by_cluster, paired_differences
from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv, scene_config
from uram_sim.envs.rollout import run_episode
from uram_sim.fileio import JsonLinesStore, atomic_write_bytes, atomic_write_csv, atomic_write_text, file_sha256
from uram_sim.parallel import run_tasks
from uram_sim.planning.planners import PLANNERS, make_planner
from uram_sim.preflight import check_answers_grid, check_planner_reads, empty_observation
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import CLIP_DB
from uram_sim.recon.registry import RECONSTRUCTORS, make_reconstructor, reconstructor_weights_file
from uram_sim.recon.unet import native_bf16
from uram_sim.registry import source_digest
from uram_sim.settings import changed_settings

EPISODE_RNG_VERSION = 2  # see the store stamp in :func:`run_closed_loop`

DISPLAY = {
    "ppo": "Proposed (PPO)",
    "cmaes": "CMA-ES",
    "mcts": "MCTS",
    "random": "Random",
    "greedy": "Greedy",
    "lawnmower": "Lawnmower",
    "bayes_unet": "Bayesian UNet",
    "spectrum_surveying": "Spectrum Surveying",
    "gp_dkl": "GP-DKL",
    "gp_att": "GP-ATT",
    "gp": "GP",
    "idw": "IDW",
}


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of ``uram-sim bench closed-loop``.

    Attributes:
        dataset: Dataset name or folder.
        reconstructors: Registered reconstructor names, or ``name@path`` specs for other
            weights (columns of the table).
        planners: Registered planner names (rows within a budget); the first is the reference
            of the paired comparisons.
        budgets_km: Travel budgets [km].
        scenes: Use the first this many evaluation scenes of the manifest (``None``: all).
        tx_per_scene: Use the first this many episodes of each scene (``None``: all).
        env: Every other setting of the environment (its dataset, split, budget and
            reconstructor are set per cell).
        out_dir: Where the store and the reports go.
        workers: Episodes in parallel in a local process pool.
        executor: ``"local"`` or ``"ray"``.
        threads: Torch threads per worker.
        planner_kwargs: Arguments per planner name (e.g. ``{"field_tour": {"initial_m": 300}}``).
    """

    dataset: str = "uram-150"
    reconstructors: tuple[str, ...] = ("bayes_unet", "spectrum_surveying", "gp_dkl")
    planners: tuple[str, ...] = ("ppo", "cmaes", "mcts", "random", "greedy")
    budgets_km: tuple[float, ...] = (1.0, 2.0, 4.0)
    scenes: int | None = None
    tx_per_scene: int | None = None
    env: RadioMappingConfig = field(default_factory=RadioMappingConfig)
    out_dir: str = "bench-closed-loop"
    workers: int = 2
    executor: str = "local"
    threads: int = 1
    planner_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, values in (
            ("reconstructors", self.reconstructors),
            ("planners", self.planners),
            ("budgets_km", self.budgets_km),
        ):
            if not values:
                raise ValueError(f"{name} is empty; name at least one")
        if any(not b > 0 for b in self.budgets_km):
            raise ValueError(f"budgets_km must be positive, got {self.budgets_km}")
        for name in ("scenes", "tx_per_scene"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} is {value}; give at least 1, or leave it out for all")


@dataclass(frozen=True)
class Task:
    """One episode of one cell."""

    episode: str
    seed: int
    planner: str
    reconstructor: str
    budget_km: float
    scene: str
    tx: int
    truth_sha256: str  # of the scene's shard: its fields are what the episode is scored against

    @property
    def key(self) -> str:
        return f"{self.episode}|{self.planner}|{self.reconstructor}|{self.budget_km:g}"


def episode_list(cfg: ClosedLoopConfig) -> list[dict[str, Any]]:
    """The manifest's closed-loop episodes on built evaluation scenes, limited as configured;
    each with its scene's shard checksum (``truth_sha256``)."""
    manifest = load_manifest(dataset_dir(cfg.dataset))
    built = {s["id"]: s["sha256"] for s in manifest["scenes"] if s["split"] == "eval" and s.get("sha256")}
    by_scene: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for ep in manifest["episodes"]:
        if ep["scene"] in built:
            by_scene[ep["scene"]].append(ep | {"truth_sha256": built[ep["scene"]]})
    if not by_scene:
        raise ValueError(
            f"dataset {cfg.dataset!r} has no built evaluation scene; build it with "
            "`uram-sim dataset build --splits eval`"
        )
    scenes = sorted(by_scene)[: cfg.scenes]
    return [ep for s in scenes for ep in by_scene[s][: cfg.tx_per_scene]]


def plan_tasks(cfg: ClosedLoopConfig) -> list[Task]:
    """Every (episode, planner, reconstructor, budget) the configuration asks for."""
    episodes = episode_list(cfg)
    return [
        Task(ep["id"], int(ep["seed"]), planner, recon, float(budget), ep["scene"], int(ep["tx"]), ep["truth_sha256"])
        for budget in cfg.budgets_km
        for recon in cfg.reconstructors
        for planner in cfg.planners
        for ep in episodes
    ]


# --- the resumable store ------------------------------------------------------------------


# --- one episode in a worker ----------------------------------------------------------------

_ENVS: dict[str, RadioMappingEnv] = {}
_PLANNERS: dict[str, Any] = {}


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def run_task(
    base: RadioMappingConfig, task: Task, threads: int, planner_kwargs: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Fly one task's episode (in a worker; environments and planners are cached per process)."""
    _init_worker(threads)
    cfg = replace(base, split="eval", budget_km=task.budget_km, reconstructor=task.reconstructor)
    key = repr(cfg)  # the whole config: a process may serve several runs
    if key not in _ENVS:
        _ENVS[key] = RadioMappingEnv(cfg)
    planner_key = f"{task.planner}|{planner_kwargs!r}"
    if planner_key not in _PLANNERS:
        _PLANNERS[planner_key] = make_planner(task.planner, **(planner_kwargs or {}))
    result = run_episode(_ENVS[key], _PLANNERS[planner_key], seed=task.seed, episode=task.episode)
    if len(_ENVS) > 8:  # keep a worker's memory bounded when a run has many cells
        _ENVS.pop(next(iter(_ENVS))).close()
    return {"key": task.key} | result.row() | {"planner": task.planner}  # the name the table is keyed by


def check_parts(tasks: Iterable[Task], env: RadioMappingConfig, planner_kwargs: dict[str, dict[str, Any]]) -> None:
    """Each reconstructor answers ``env``'s dataset's grid and each planner reads its
    observations (both built as the episodes build them), so a part trained for another grid
    stops the run before any episode is flown, with a message that names it
    (:mod:`uram_sim.preflight`), not inside a worker."""
    tasks = list(tasks)
    if not tasks:
        return
    probe = RadioMappingEnv(replace(env, split="eval", reconstructor="idw", reconstructor_kwargs={}))
    try:
        for spec in sorted({t.reconstructor for t in tasks}):
            reconstructor = make_reconstructor(spec, **env.reconstructor_kwargs)
            check_answers_grid(spec, reconstructor, empty_observation(probe.grid), env.dataset)
        for spec in sorted({t.planner for t in tasks}):
            planner = make_planner(spec, **planner_kwargs.get(spec, {}))
            check_planner_reads(spec, planner, probe.observation_space, env.dataset, probe.grid)
    finally:
        probe.close()


def task_provenance(
    task: Task,
    env: RadioMappingConfig,
    planner_kwargs: dict[str, Any],
    code: dict[tuple[str, str], str] | None = None,
) -> dict[str, str]:
    """What an episode of ``task`` ran: by role, the SHA-256 of the trained weights it loads
    (``reconstructor``, ``planner``; a part without weights has no entry), of the source
    code of its parts (``reconstructor_code``, ``planner_code``: :meth:`Registry.code_digest
    <uram_sim.registry.Registry.code_digest>`) and of the environment
    (``environment_code``: :func:`environment_code_digest`), and which episode it was (``episode``: scene,
    transmitter, seed and the checksum of the scene's fields, since a manifest's episode ids
    are numbered in order and name other episodes when the dataset changes). Each row of the
    store keeps these, so a retrained agent, a change to an agent's code or a rebuilt scene
    invalidates only the episodes it took part in, and a change to the environment's code
    invalidates all of them.

    ``code`` keeps the code digests by (role, name) across the tasks of one run, which share a
    handful of parts.

    Raises:
        FileNotFoundError: a weights file is missing; the message names the part.
    """
    files = {
        "reconstructor": reconstructor_weights_file(task.reconstructor, **env.reconstructor_kwargs),
        "planner": PLANNERS.weights_file(task.planner, **planner_kwargs),
    }
    digests = {"episode": f"{task.scene} tx {task.tx} seed {task.seed} fields {task.truth_sha256}"}
    for role, path in files.items():
        if path is None:
            continue
        if not path.is_file():
            part = task.reconstructor if role == "reconstructor" else task.planner
            raise FileNotFoundError(f"{part!r}: no weights at {path}; train them or fix the path")
        digests[role] = file_sha256(path)
    code = {} if code is None else code
    for role, registry, name in (
        ("reconstructor", RECONSTRUCTORS, task.reconstructor),
        ("planner", PLANNERS, task.planner),
    ):
        if (role, name) not in code:
            code[role, name] = registry.code_digest(name)
        digests[f"{role}_code"] = code[role, name]
    if ("environment", "") not in code:
        code["environment", ""] = environment_code_digest()
    digests["environment_code"] = code["environment", ""]
    return digests


def environment_code_digest() -> str:
    """SHA-256 over the code an episode runs besides its two parts: the rollout loop and the
    environment with all it imports (the PRM, occupancy and height-map fusion, the scanner,
    the flight and the camera). The registries' loaders are not followed, so the parts' own
    code stays in their own digests."""
    return source_digest("uram_sim.envs.rollout", skip=(PLANNERS.loader, RECONSTRUCTORS.loader))


def _check_stamp(out: Path, stamp: dict[str, Any], has_rows: bool) -> None:
    """Refuse to add to a store whose episodes were flown with other settings."""
    path = out / "config.json"
    if not has_rows or not path.is_file():
        return
    previous = json.loads(path.read_text(encoding="utf-8")).get("stamp")
    if previous is None:
        return
    now = json.loads(json.dumps(stamp, default=str))  # the types the file holds
    changed = changed_settings(previous, now)
    if changed:
        raise ValueError(
            f"{out}/ holds episodes flown with other {' and '.join(changed)} than this run's; "
            "give this run another --out-dir, or delete that folder to fly everything again"
        )


def _store_rows(
    rows: list[dict[str, Any]], provenance: dict[str, dict[str, str]]
) -> tuple[dict[str, dict[str, Any]], int]:
    """The store's rows still valid for this run's tasks, by key (the last one flown wins),
    and how many were flown with other weights, code or fields than the tasks run now. A row from
    before rows carried their provenance (session 14) counts as flown with other code."""
    valid: dict[str, dict[str, Any]] = {}
    stale = set()
    for row in rows:
        key = row["key"]
        if key not in provenance:
            continue
        if row.get("provenance") == provenance[key]:
            valid[key] = row
            stale.discard(key)
        elif key not in valid:
            stale.add(key)
    return valid, len(stale)


def run_closed_loop(cfg: ClosedLoopConfig, progress: bool = True) -> dict[str, Any]:
    """Fly every pending episode, then rewrite the reports; returns the summary.

    An episode is pending when the store has no row for it flown with the weights and code it
    runs now (:func:`task_provenance`): after one agent is retrained or its code changes, a
    rerun in the same folder flies again only the episodes that agent took part in.
    """
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = JsonLinesStore(out / "episodes.jsonl")
    store.repair()
    tasks = plan_tasks(cfg)
    env = replace(cfg.env, dataset=cfg.dataset)
    code: dict[tuple[str, str], str] = {}
    provenance = {t.key: task_provenance(t, env, cfg.planner_kwargs.get(t.planner, {}), code) for t in tasks}
    stamp = {
        "env": asdict(env),
        "scene": asdict(scene_config(env.camera)),
        "planner_kwargs": cfg.planner_kwargs,
        # the Bayesian UNet runs in bfloat16 where the CPU has it in hardware
        "native_bf16": native_bf16(),
        # 2: the reconstructor is reseeded from the episode's seed at reset; under 1 the MC
        # dropout drew from the worker's global generator, so an episode's result depended on
        # the episodes that worker had flown before it
        "episode_rng_version": EPISODE_RNG_VERSION,
    }
    stored = store.rows()
    _check_stamp(out, stamp, has_rows=bool(stored))
    valid, stale = _store_rows(stored, provenance)
    pending = [t for t in tasks if t.key not in valid]
    check_parts(pending, env, cfg.planner_kwargs)
    if stale and progress:
        print(
            f"closed loop: {stale} episodes in {out}/ were flown with other weights, code or fields; flying them again"
        )
    doc = asdict(cfg) | {"env": asdict(env), "stamp": stamp}
    atomic_write_text(out / "config.json", json.dumps(doc, indent=1, default=str) + "\n")
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(pending), desc="closed loop", disable=not progress)
    t0 = time.perf_counter()
    work = [(env, t, cfg.threads, cfg.planner_kwargs.get(t.planner, {})) for t in pending]
    for row in run_tasks(run_task, work, executor=cfg.executor, workers=cfg.workers):
        row["provenance"] = provenance[row["key"]]
        store.append(row)
        valid[row["key"]] = row
        bar.update(1)
        bar.set_postfix_str(f"{row['planner']}/{row['reconstructor']}/{row['budget_km']:g} km rmse {row['rmse']:.4f}")
    bar.close()
    rows = [valid[t.key] for t in tasks if t.key in valid]
    summary = write_reports(out, rows, cfg)
    summary["wall_s_this_run"] = round(time.perf_counter() - t0, 1)
    return summary


# --- reports ----------------------------------------------------------------------------------


def summarize(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (budget, planner, reconstructor): episodes, best / avg / worst RMSE and the rest."""
    cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["budget_km"], r["planner"], r["reconstructor"])].append(r)
    out = []
    for (budget, planner, recon), rs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2])):
        rmse = np.array([r["rmse"] for r in rs])
        scenes = [r["scene"] for r in rs]
        # the mean of the ratios is led by episodes that start from a tiny Σ₀; the median is not
        sigma_reduction = np.array([1 - r["sigma"] / max(r["sigma0"], 1e-12) for r in rs])
        out.append(
            {
                "budget_km": budget,
                "planner": planner,
                "reconstructor": recon,
                "episodes": len(rs),
                "rmse_best": float(rmse.min()),
                "rmse_avg": float(rmse.mean()),
                "rmse_worst": float(rmse.max()),
                "rmse_ci95": ci95(rmse),
                "scenes": len(set(scenes)),
                "rmse_ci95_by_scene": ci95_by_cluster(rmse, scenes),
                "rmse_db_avg": float(rmse.mean() * CLIP_DB),
                "rmse_db_best": float(rmse.min() * CLIP_DB),
                "rmse_db_worst": float(rmse.max() * CLIP_DB),
                "sigma_final_avg": float(np.mean([r["sigma"] for r in rs])),
                "sigma_reduction_avg": float(np.mean(sigma_reduction)),
                "sigma_reduction_median": float(np.median(sigma_reduction)),
                "sigma_rose": int(np.sum(sigma_reduction < 0)),
                "crashes": int(sum(r["crashed"] for r in rs)),
                "stuck": int(sum(r["stuck"] for r in rs)),
                "looks_again": int(sum(r.get("looks_again", 0) for r in rs)),
                "ways_back": int(sum(r.get("ways_back", 0) for r in rs)),
                "distance_m_avg": float(np.mean([r["distance_m"] for r in rs])),
                "distance_m_max": float(np.max([r["distance_m"] for r in rs])),
                "steps_avg": float(np.mean([r["steps"] for r in rs])),
                "wall_s_avg": float(np.mean([r["wall_s"] for r in rs])),
            }
        )
    return out


def markdown_table(cells: list[dict[str, Any]], planners: list[str], reconstructors: list[str]) -> str:
    """The paper's layout: a row per (budget, planner), best / avg / worst per reconstructor."""
    index = {(c["budget_km"], c["planner"], c["reconstructor"]): c for c in cells}
    budgets = sorted({c["budget_km"] for c in cells})
    head = (
        "| Budget | Planner | " + " | ".join(f"{DISPLAY.get(r, r)} best / avg / worst" for r in reconstructors) + " |"
    )
    lines = [head, "|---|---|" + "---|" * len(reconstructors)]
    for b in budgets:
        for p in planners:
            row = [f"B = {b:g} km", DISPLAY.get(p, p)]
            for r in reconstructors:
                c = index.get((b, p, r))
                row.append(
                    f"{c['rmse_best']:.4f} / **{c['rmse_avg']:.4f}** / {c['rmse_worst']:.4f}" if c is not None else "–"
                )
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_reports(out: Path, rows: list[dict[str, Any]], cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Rewrite every report from the store's rows; returns the summary."""
    cells = summarize(rows)
    planners = [p for p in cfg.planners if any(c["planner"] == p for c in cells)]
    recons = [r for r in cfg.reconstructors if any(c["reconstructor"] == r for c in cells)]
    paired = paired_differences(
        rows,
        group=("budget_km", "reconstructor"),
        arm="planner",
        unit="episode",
        reference=cfg.planners[0],
        count_key="episodes",
        cluster="scene",
    )
    flat = [{k: v for k, v in r.items() if not isinstance(v, (list, dict))} for r in rows]
    atomic_write_csv(out / "episodes.csv", flat)
    atomic_write_csv(out / "cells.csv", cells)
    summary = {
        "episodes": len(rows),
        "episodes_per_cell": sorted({c["episodes"] for c in cells}),
        "crashes": int(sum(r["crashed"] for r in rows)),
        "over_budget": int(sum(r["distance_m"] > r["budget_km"] * 1000 + 1e-6 for r in rows)),
        "cells": cells,
        "paired": paired,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    n = summary["episodes_per_cell"]
    text = [
        "# Closed-loop benchmark\n",
        f"Dataset `{cfg.dataset}`, flight mode `{cfg.env.flight_mode}`, {len(rows)} episodes "
        f"({'/'.join(map(str, n))} per cell). RMSE over the valid cells of all layers, normalised "
        f"(× {CLIP_DB:g} for dB); best / **avg** / worst over the cell's episodes.\n",
        markdown_table(cells, planners, recons),
        "\n## Per cell\n",
        "| budget km | planner | reconstructor | episodes | RMSE avg ± 95 % CI | 95 % CI over scenes | RMSE dB avg | "
        "final Σ | Σ reduction, median (mean) | episodes whose Σ rose | crashes | distance m (avg / max) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        text.append(
            f"| {c['budget_km']:g} | {c['planner']} | {c['reconstructor']} | {c['episodes']} | "
            f"{c['rmse_avg']:.4f} ± {c['rmse_ci95']:.4f} | ± {c['rmse_ci95_by_scene']:.4f} ({c['scenes']}) | "
            f"{c['rmse_db_avg']:.2f} | {c['sigma_final_avg']:.1f} | "
            f"{100 * c['sigma_reduction_median']:.1f} % ({100 * c['sigma_reduction_avg']:.1f} %) | "
            f"{c['sigma_rose']} | {c['crashes']} | "
            f"{c['distance_m_avg']:.0f} / {c['distance_m_max']:.0f} |"
        )
    if paired:
        text += [
            f"\n## Paired against `{cfg.planners[0]}` (same episodes)\n",
            "| budget km | reconstructor | planner | episodes | RMSE(planner) − RMSE(ref), mean ± 95 % CI | "
            "95 % CI over scenes | episodes where the reference is better |",
            "|---|---|---|---|---|---|---|",
        ]
        for p in paired:
            text.append(
                f"| {p['budget_km']:g} | {p['reconstructor']} | {p['planner']} | {p['episodes']} | "
                f"{p['rmse_diff_mean']:+.4f} ± {p['rmse_diff_ci95']:.4f} | ± {p['rmse_diff_ci95_by_cluster']:.4f} "
                f"({p['clusters']}) | {100 * p['reference_better_share']:.0f} % |"
            )
    atomic_write_text(out / "table.md", "\n".join(text) + "\n")
    _plot_budget(out / "rmse_vs_budget.png", cells, planners, recons)
    _plot_steps(out / "rmse_vs_step.png", rows, planners, recons)
    return summary


def _figure(n: int) -> tuple[Any, list[Any]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), squeeze=False)
    return fig, list(axes[0])


def _save_figure(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def _plot_budget(path: Path, cells: list[dict[str, Any]], planners: list[str], recons: list[str]) -> None:
    fig, axes = _figure(len(recons))
    for ax, r in zip(axes, recons, strict=True):
        for p in planners:
            cs = sorted(
                (c for c in cells if c["planner"] == p and c["reconstructor"] == r), key=lambda c: c["budget_km"]
            )
            if cs:
                ax.errorbar(
                    [c["budget_km"] for c in cs],
                    [c["rmse_avg"] for c in cs],
                    yerr=[0 if math.isnan(c["rmse_ci95"]) else c["rmse_ci95"] for c in cs],
                    marker="o",
                    capsize=3,
                    label=DISPLAY.get(p, p),
                )
        ax.set_title(DISPLAY.get(r, r))
        ax.set_xlabel("budget [km]")
        ax.set_ylabel("final RMSE (normalised)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    _save_figure(fig, path)


def _plot_steps(path: Path, rows: list[dict[str, Any]], planners: list[str], recons: list[str]) -> None:
    fig, axes = _figure(len(recons))
    budget = max(r["budget_km"] for r in rows)
    for ax, r in zip(axes, recons, strict=True):
        for p in planners:
            sel = [
                x["rmse_per_step"]
                for x in rows
                if x["planner"] == p and x["reconstructor"] == r and x["budget_km"] == budget
            ]
            if not sel:
                continue
            # an episode that has ended keeps its final RMSE for the later steps
            length = max(len(c) for c in sel)
            padded = np.array([c + [c[-1]] * (length - len(c)) for c in sel])
            ax.plot(np.arange(length), padded.mean(axis=0), label=DISPLAY.get(p, p))
        ax.set_title(f"{DISPLAY.get(r, r)}, B = {budget:g} km")
        ax.set_xlabel("decision step")
        ax.set_ylabel("RMSE (normalised), mean over episodes")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    _save_figure(fig, path)
