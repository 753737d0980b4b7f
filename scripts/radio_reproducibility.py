"""Session 37's measurements behind the ray tracer's ``threads``: is a trace the same from its
seed, and what does one Dr.Jit thread per worker cost?

Run: ``.venv/bin/python scripts/radio_reproducibility.py [--out FILE.md]`` (about 7 min on 2
cores, the machine otherwise idle). On one scene of a dataset (default uram-150's s000, its
first 5 transmitters, 1e6 rays in 2 runs):

- **same seed, twice**: the scene traced twice with one seed on Dr.Jit's every core, on one
  thread, and on every core without diffraction, on the idle machine; then on every core and
  on one thread again while ``--busy`` other processes spin (as other jobs, or workers that
  oversubscribe the cores, would): the cells reached in one trace and not the other, and the
  largest difference [dB] where both were reached. On every core the traces agree only when
  the threads happen to run as they did before;
- **speed**: the timing scenes (default s000 and s080, 5 transmitters each, 4e6 rays) traced
  by one process on every core, by one process on one thread, and by one local worker per
  scene on one thread each, side by side. Each process compiles its kernels on one
  transmitter first, outside the timings; the workers' figure is the slowest worker's.

The output is a Markdown section (printed, and written with ``--out``). The numbers are in the
README's "Radio fields" and uram-150's dataset card.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from uram_sim.city import load_city
from uram_sim.fileio import atomic_write_text
from uram_sim.parallel import run_tasks
from uram_sim.radio.dataset import DATASETS_DIR, load_manifest
from uram_sim.radio.field import grid_from_doc
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer


def _scene_inputs(dataset: str, scene_id: str, tx: int):
    folder = DATASETS_DIR / dataset
    manifest = load_manifest(folder)
    scene = next((s for s in manifest["scenes"] if s["id"] == scene_id), None)
    if scene is None:
        raise SystemExit(f"{dataset} has no scene {scene_id!r}; see `uram-sim dataset info {dataset}`")
    positions = np.array([t["position_m"] for t in scene["transmitters"][:tx]])
    return load_city(folder / scene["city"]), positions, grid_from_doc(manifest["grid"]), scene["seed"], manifest


def same_seed_twice(tracer: SionnaTracer, city, positions, grid, seed: int) -> tuple[int, float]:
    """Cells reached in one of two traces with ``seed`` and not the other; the largest difference
    [dB] where both reached."""
    a = tracer.trace(city, positions, grid, seed).gain_db
    b = tracer.trace(city, positions, grid, seed).gain_db
    both = np.isfinite(a) & np.isfinite(b)
    return int((np.isfinite(a) != np.isfinite(b)).sum()), float(np.abs(a[both] - b[both]).max(initial=0.0))


@contextmanager
def busy_cpus(count: int):
    """``count`` processes spinning on the CPUs while the block runs."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def timed_traces(dataset: str, scene_ids: tuple[str, ...], tx: int, samples: int, threads: int | None) -> float:
    """Seconds to trace ``scene_ids`` one after another on ``threads``, kernels compiled first."""
    city, positions, grid, seed, manifest = _scene_inputs(dataset, scene_ids[0], tx)
    radio = replace(RadioConfig(**manifest["config"]["radio"]), samples_per_tx=samples, runs=2)
    tracer = SionnaTracer(radio, threads)
    tracer.trace(city, positions[:1], grid, seed)  # compile the kernels, outside the timing
    t0 = time.perf_counter()
    for scene_id in scene_ids:
        city, positions, grid, seed, _ = _scene_inputs(dataset, scene_id, tx)
        tracer.trace(city, positions, grid, seed)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--scene", default="s000", help="the scene traced twice with one seed")
    parser.add_argument("--tx", type=int, default=5, help="transmitters of each scene")
    parser.add_argument("--samples", type=float, default=1e6, help="rays per transmitter of the same-seed traces")
    parser.add_argument(
        "--busy", type=int, default=os.cpu_count() or 1, help="spinning processes beside the busy traces"
    )
    parser.add_argument("--timing-scenes", default="s000,s080")
    parser.add_argument("--timing-samples", type=float, default=4e6)
    parser.add_argument("--out")
    args = parser.parse_args()
    city, positions, grid, seed, manifest = _scene_inputs(args.dataset, args.scene, args.tx)
    radio = replace(RadioConfig(**manifest["config"]["radio"]), samples_per_tx=int(args.samples), runs=2)
    lines = [
        f"## Same seed, twice ({args.dataset} {args.scene}, {len(positions)} transmitters, {args.samples:.0e} rays)",
        "",
        "| Dr.Jit threads | diffraction | other processes spinning | cells reached in one trace only "
        "| largest difference where both reached [dB] |",
        "|---|---|---|---|---|",
    ]
    for threads, diffraction, busy in (
        (None, True, 0),
        (1, True, 0),
        (None, False, 0),
        (None, True, args.busy),
        (1, True, args.busy),
    ):
        tracer = SionnaTracer(replace(radio, diffraction=diffraction), threads)
        with busy_cpus(busy):
            flips, largest = same_seed_twice(tracer, city, positions, grid, seed)
        shown = "every core" if threads is None else str(threads)
        lines.append(f"| {shown} | {'on' if diffraction else 'off'} | {busy} | {flips} | {largest:.3g} |")
        print(lines[-1], flush=True)
    scenes = tuple(args.timing_scenes.split(","))
    timing = (args.dataset, scenes, args.tx, int(args.timing_samples))
    every_core = timed_traces(*timing, threads=None)
    one_thread = timed_traces(*timing, threads=1)
    tasks = [(args.dataset, (s,), args.tx, int(args.timing_samples), 1) for s in scenes]
    side_by_side = max(run_tasks(timed_traces, tasks, workers=len(scenes)))
    lines += [
        "",
        f"## Speed ({', '.join(scenes)}: {args.tx} transmitters each, {args.timing_samples:.0e} rays)",
        "",
        "| how | seconds |",
        "|---|---|",
        f"| one process, every core | {every_core:.1f} |",
        f"| one process, one thread | {one_thread:.1f} |",
        f"| {len(scenes)} workers side by side, one thread each (the slowest) | {side_by_side:.1f} |",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
