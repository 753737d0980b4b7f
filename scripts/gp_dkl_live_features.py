"""Session 34's experiment: GP-DKL pretrained so that its features stay alive.

The GP-DKL weights shipped until session 34 had a saturated feature CNN: its tanh output was −1
on every cell of every held-out map, so φ was one constant and the kernel its Matérn on x, y, z
alone. They were pretrained by one map per Adam step at 0.01; that gradient lets φ's spread
swing between 0.002 and 0.5 over a run, and where the last steps leave it is chance.

This script pretrains with :func:`~uram_sim.recon.gp_dkl.pretrain_gp_dkl` at
``--maps-per-step`` maps per step and ``--learning-rate`` (the defaults are the recipe since
session 34), reports φ's spread on the held-out maps beside that of ``--reference`` (the weights
shipped before), and scores both and the GP on the headline settings (``paired.csv``). The
numbers are in ``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_live_features.py --reference OLD/model.pt --max-maps 60 --out-dir runs/dkl-live
"""

from __future__ import annotations

from pathlib import Path

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.gp_dkl import DKLConfig, GPDKLReconstructor, feature_spread, pretrain_gp_dkl, save_gp_dkl
from uram_sim.recon.train import load_maps


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, help="GP-DKL weights to compare with (model.pt)")
    parser.add_argument("--maps-per-step", type=int, default=DKLConfig.maps_per_step)
    parser.add_argument("--learning-rate", type=float, default=DKLConfig.learning_rate)
    parser.add_argument("--steps", type=int, default=DKLConfig.steps)
    parser.add_argument("--seed", type=int, default=DKLConfig.seed)
    args = parser.parse_args()
    train, grid = load_maps(args.dataset, ("train",))
    held_out, _ = load_maps(args.dataset, ("eval",))
    config = DKLConfig(
        steps=args.steps, maps_per_step=args.maps_per_step, learning_rate=args.learning_rate, seed=args.seed
    )
    model = pretrain_gp_dkl(train, grid, config, progress=True)
    weights = Path(args.out_dir) / "model.pt"
    save_gp_dkl(model, weights, {"dataset": args.dataset, "train_maps": len(train.target), "steps": args.steps})
    reference = GPDKLReconstructor(args.reference).model
    spread, reference_spread = feature_spread(model, held_out.height), feature_spread(reference, held_out.height)
    print(f"φ's spread on the held-out maps: {spread:.3f} (the reference's {reference_spread:.3f})")
    names = (f"gp_dkl@{weights}", f"gp_dkl@{args.reference}", "gp")
    run_and_report(OfflineBenchConfig.headline(args.dataset, names, args.max_maps), args.out_dir)


if __name__ == "__main__":
    main()
