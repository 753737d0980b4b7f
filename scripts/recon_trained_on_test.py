"""The Bayesian UNet's recipe trained on the test fields themselves: a bound on the issue's bar.

The issue asks the UNet for 0.6 × the plain GP's RMSE at 2 % i.i.d. with full geometry. This
diagnostic trains the shipped recipe on the benchmark's own fields (the dataset's ``rl`` and
``eval`` splits, every transmitter), so that at test time the network has seen every field it
is scored on, and only the masks and the scanner noise are new. What it scores then bounds
what this network reaches from these samples: if even it stays far from the bar, no more
training data of the same kind will close the gap. Nothing here ships.

Every scene is trained on (no validation hold-out); η is fitted on the training fields. Then
score it with the benchmark, whose draws do not depend on the reconstructors compared:

    .venv/bin/python scripts/recon_trained_on_test.py --epochs 600 --out-dir runs/unet-test-fields
    .venv/bin/uram-sim bench recon --reconstructors bayes_unet@runs/unet-test-fields/model.pt,bayes_unet \\
        --max-maps 60 --iid 0.02 --flight-km 1 --geometry 1 --out-dir docs/bench/recon-trained-on-test
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from uram_sim.recon.train import TrainConfig, load_maps, train_bayes_unet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--epochs", type=int, default=600, help="275 test fields: 600 epochs take about 33 min")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out-dir", default="runs/unet-test-fields")
    args = parser.parse_args()
    maps = load_maps(args.dataset, splits=("rl", "eval"))
    print(f"training on {len(maps[0].target)} test fields", flush=True)
    cfg = TrainConfig(
        dataset=args.dataset, out_dir=args.out_dir, epochs=args.epochs, val_fraction=0.0, threads=args.threads
    )
    cfg = replace(cfg, unet=replace(cfg.unet, layers=maps[0].target.shape[1]))  # the dataset's altitude layers
    start = time.perf_counter()
    stats = train_bayes_unet(cfg, maps=maps)
    print(json.dumps(stats | {"seconds": round(time.perf_counter() - start)}, indent=1, default=float))


if __name__ == "__main__":
    main()
