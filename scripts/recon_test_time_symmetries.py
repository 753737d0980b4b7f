"""Session 27's experiment: spread the Bayesian UNet's S MC-dropout passes over the eight
symmetries of the square (test-time augmentation).

The UNet was trained on maps rotated by multiples of 90° and mirrored at random, so each of
its S = 10 passes can see the observation under another symmetry (pass k under symmetry
k mod 8) and be turned back before the passes are averaged: an ensemble over symmetries at
the cost of the same ten passes. The offline benchmark scores it beside the shipped
reconstructor on the same masks (``paired.csv``: the variant minus the shipped UNet). The
numbers are in ``agents/bayes_unet/card.md``; the variant was not adopted.

    .venv/bin/python scripts/recon_test_time_symmetries.py --max-maps 60 --out-dir docs/bench/recon-symmetries
"""

from __future__ import annotations

import numpy as np
import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.bayes_unet import BayesUNetReconstructor
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import register_reconstructor

SYMMETRIES = 8  # four rotations, each with and without a mirror


def to_symmetry(t: torch.Tensor, k: int) -> torch.Tensor:
    """``t`` ``(…, H, W)`` under symmetry ``k``: rotated by ``k mod 4`` quarter turns, then mirrored if ``k ≥ 4``."""
    t = torch.rot90(t, k % 4, dims=(-2, -1))
    return torch.flip(t, dims=(-1,)) if k >= 4 else t


def from_symmetry(t: torch.Tensor, k: int) -> torch.Tensor:
    """The inverse of :func:`to_symmetry`."""
    t = torch.flip(t, dims=(-1,)) if k >= 4 else t
    return torch.rot90(t, -(k % 4), dims=(-2, -1))


@register_reconstructor("bayes_unet_symmetries", weights_arg="model_path")
class SymmetryPassesReconstructor(BayesUNetReconstructor):
    """The shipped UNet with pass ``k`` of its S run on the observation under symmetry ``k mod 8``."""

    name = "bayes_unet_symmetries"

    def reconstruct(self, observation: Observation) -> Belief:
        net = self.model
        x = torch.from_numpy(observation.network_input())
        ks = [k % SYMMETRIES for k in range(self.samples)]
        net.eval()
        net.set_mc(True, self.generator)
        try:
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                filled = net._with_fill(x.unsqueeze(0))[0]
                batch = torch.stack([to_symmetry(filled, k) for k in ks]).contiguous(memory_format=torch.channels_last)
                mean, logvar = net._body(batch)  # the fills are made once, before the symmetries
        finally:
            net.set_mc(False)
        mean = torch.stack([from_symmetry(mean[i].float(), k) for i, k in enumerate(ks)])
        logvar = torch.stack([from_symmetry(logvar[i].float(), k) for i, k in enumerate(ks)])
        average = mean.mean(0)
        return Belief(
            average.numpy().astype(np.float32),
            (mean - average).square().mean(0).numpy().astype(np.float32),
            logvar.exp().mean(0).numpy().astype(np.float32),
            eta=self.eta,
        )


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--unet", help="the UNet's weights (default: the shipped ones)")
    args = parser.parse_args()
    specs = ("bayes_unet", "bayes_unet_symmetries")
    if args.unet:
        specs = tuple(f"{spec}@{args.unet}" for spec in specs)
    cfg = OfflineBenchConfig.headline(args.dataset, specs, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
