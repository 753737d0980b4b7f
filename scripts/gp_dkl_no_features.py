"""Session 34's ablation: what φ is worth to a GP-DKL.

``gp_dkl_no_features`` is a GP-DKL (``--weights``, the shipped one by default) with the
features' length scales of every member made so long that φ drops out: its pretrained Matérn on x, y, z
alone. The offline benchmark scores it beside the same GP-DKL on the same masks
(``paired.csv``); field for field equal rows mean its kernel does not use its features.
The numbers are in ``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_no_features.py --max-maps 60 --out-dir runs/dkl-no-features \
        --weights docs/bench/recon-gp-dkl/live-features/model-before-session-34.pt
"""

from __future__ import annotations

import math

import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.gp_dkl import DEFAULT_MODEL, GPDKLEnsembleReconstructor
from uram_sim.recon.registry import register_reconstructor

FEATURE_OFF_LENGTHSCALE = 1e6  # in φ's units (it lies in [−1, 1]): any two cells' features are alike


@register_reconstructor("gp_dkl_no_features", weights_arg="model_path")
def featureless_gp_dkl(model_path=DEFAULT_MODEL) -> GPDKLEnsembleReconstructor:
    """The GP-DKL of ``model_path`` with every member's kernel ignoring φ (its coordinates' part
    as pretrained), so that it pairs with ``gp_dkl@model_path`` member for member."""
    rec = GPDKLEnsembleReconstructor(model_path)
    rec.name = "gp_dkl_no_features"
    with torch.no_grad():
        for member in rec.members:
            member._kernel.log_lengthscale[:-3] = math.log(FEATURE_OFF_LENGTHSCALE)
    return rec


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--weights", default=str(DEFAULT_MODEL), help="the GP-DKL's model.pt (default: shipped)")
    args = parser.parse_args()
    names = (f"gp_dkl_no_features@{args.weights}", f"gp_dkl@{args.weights}")
    cfg = OfflineBenchConfig.headline(args.dataset, names, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
