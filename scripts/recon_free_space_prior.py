"""How good the free-space prior is on a dataset's evaluation fields (on uram-150's: the figures of the
Bayesian UNet card).

For the true transmitter: the share of valid cells in line of sight, how far their ray-traced
gain is from the free-space gain, and how well the knife-edge loss orders the extra loss of
the shadowed cells. For the position located from noisy i.i.d. samples (2 dB, full
geometry): its error, the line-of-sight map's agreement with the true one, and the search's
time. Writes a Markdown table (atomically) and prints it.

    .venv/bin/python scripts/recon_free_space_prior.py --fields 60 --out docs/bench/free-space-prior/README.md
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from uram_sim.fileio import atomic_write_text
from uram_sim.radio.field import CLIP_DB
from uram_sim.recon.free_space import FreeSpaceConfig, free_space_maps, locate_transmitter
from uram_sim.recon.train import load_maps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--fields", type=int, default=60, help="evaluation fields, in manifest order")
    parser.add_argument("--keep", default="0.005,0.02,0.05", help="i.i.d. sampling shares to locate from")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="Markdown file to write")
    args = parser.parse_args()
    torch.set_num_threads(1)
    keeps = [float(k) for k in args.keep.split(",")]
    rng = np.random.default_rng(args.seed)
    truth_rows, located = [], {k: [] for k in keeps}
    maps, grid = load_maps(args.dataset, splits=("eval",))
    for i in range(min(args.fields, len(maps.target))):
        valid, height, tx = maps.valid[i], maps.height[i], maps.transmitter_m[i]
        gain = maps.target[i] * CLIP_DB - CLIP_DB  # no ray counts at the clip, as in the benchmark
        cfg = FreeSpaceConfig(cell_m=grid.cell_m, layer_heights_m=tuple(grid.layer_heights_m))
        h = torch.from_numpy(height)
        true = free_space_maps(torch.tensor(tx, dtype=torch.float32), h, gain.shape, cfg)
        visible = true.visible.numpy() > 0
        free_db = true.gain_db.numpy()
        los = valid & visible & (gain > -CLIP_DB)
        shadow = valid & ~visible & (gain > -CLIP_DB)
        extra_loss = (free_db - gain)[shadow]
        knife = true.knife_edge_db.numpy()[shadow]
        truth_rows.append(
            (
                (valid & visible).sum() / valid.sum(),
                np.sqrt(np.mean((gain - free_db)[los] ** 2)),
                np.corrcoef(extra_loss, knife)[0, 1] if len(knife) > 2 else np.nan,
            )
        )
        for keep in keeps:
            mask = valid & (rng.random(valid.shape) < keep)
            noisy = np.clip(maps.target[i] + rng.normal(0, 2.0 / CLIP_DB, valid.shape), 0, 1)
            radio = torch.from_numpy(np.where(mask, noisy, 0).astype(np.float32))
            t0 = time.perf_counter()
            estimate = locate_transmitter(radio, torch.from_numpy(mask), h, cfg)
            seconds = time.perf_counter() - t0
            prior = free_space_maps(estimate, h, gain.shape, cfg)
            agree = ((prior.visible.numpy() > 0) == visible)[valid].mean()
            located[keep].append((float(np.linalg.norm(estimate.numpy() - tx)), agree, seconds))
    t = np.array(truth_rows)
    lines = [
        f"# Free-space prior on {len(t)} {args.dataset} evaluation fields",
        "",
        f"- Valid cells in line of sight of the true transmitter: {100 * t[:, 0].mean():.1f} %.",
        f"- Ray-traced gain against free space on those cells (ray cells): RMS {np.median(t[:, 1]):.2f} dB "
        f"(median over fields; mean {t[:, 1].mean():.2f} dB).",
        f"- Shadowed cells: correlation of the extra loss over free space with the knife-edge loss "
        f"{np.nanmean(t[:, 2]):.2f} (mean over fields).",
        "",
        "| i.i.d. samples | position error m (median / p90) | line-of-sight agreement (mean / min) "
        "| search ms (median) |",
        "|---|---|---|---|",
    ]
    for keep, rows in located.items():
        r = np.array(rows)
        lines.append(
            f"| {100 * keep:g} % | {np.median(r[:, 0]):.1f} / {np.percentile(r[:, 0], 90):.1f} | "
            f"{100 * r[:, 1].mean():.1f} % / {100 * r[:, 1].min():.1f} % | {1000 * np.median(r[:, 2]):.1f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(Path(args.out), text)


if __name__ == "__main__":
    main()
