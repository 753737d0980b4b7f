"""Session 36's experiment: a deep ensemble of Bayesian UNets, the equal mixture of the beliefs
of several trained weights on the same observation.

GP-DKL gained 0.0015 at 2 % i.i.d. from a mixture of five members trained from different seeds
(``agents/gp_dkl/card.md``). This asks whether the UNet gains as much from a mixture of its
trained weights: by default the shipped ones (session 17, multipliers 1/1/2/8/8) and those
they replaced (session 9, 1/2/4/8/8, ``agents/bayes_unet/model.pt`` at commit 0d6a90d; write
them out with ``git show 0d6a90d:agents/bayes_unet/model.pt > runs/unet-session-9.pt``). Each
member makes its S = 10 passes; the mixture's mean is their mean and the members' spread adds
to the epistemic variance (:func:`~uram_sim.recon.gp_dkl.mix_beliefs`). The members were
calibrated with their own η, so each member's η·aleatoric is its noise in the mixture (η = 1).

The offline benchmark scores the mixture beside the shipped UNet and the plain GP on the same
masks (``paired.csv``). The numbers are in ``agents/bayes_unet/card.md``.

    .venv/bin/python scripts/recon_unet_ensemble.py --max-maps 60 --gp \\
        --members agents/bayes_unet/model.pt,runs/unet-session-9.pt --out-dir docs/bench/recon-unet-ensemble
"""

from __future__ import annotations

from pathlib import Path

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.bayes_unet import BayesUNetReconstructor
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.gp_dkl import mix_beliefs
from uram_sim.recon.registry import register_reconstructor


class UNetEnsemble:
    """The equal mixture of the beliefs of the UNets whose weights are ``members``, member ``k``
    seeded from ``seed + k``."""

    name = "bayes_unet_ensemble"

    def __init__(self, members: list[Path], seed: int = 0) -> None:
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two weights files, got {[str(p) for p in members]}")
        self.unets = [BayesUNetReconstructor(path) for path in members]
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart every member's MC-dropout masks, member ``k`` from ``seed + k``."""
        for k, unet in enumerate(self.unets):
            unet.seed(seed + k)

    def reconstruct(self, observation: Observation) -> Belief:
        beliefs = [unet.reconstruct(observation) for unet in self.unets]
        # η folded into each member's noise: the members were calibrated each with its own
        noise = [Belief(b.mean, b.epistemic_var, b.eta * b.aleatoric_var, eta=1.0) for b in beliefs]
        return mix_beliefs(noise)


def register_ensemble(members: list[Path]) -> str:
    """Register ``bayes_unet_ensemble`` over ``members``; its name."""
    missing = [str(p) for p in members if not p.is_file()]
    if missing:
        raise SystemExit(f"--members: no file {', '.join(missing)}; see this script's docstring for the weights")

    def ensemble(seed: int = 0) -> UNetEnsemble:
        return UNetEnsemble(members, seed)

    register_reconstructor(UNetEnsemble.name)(ensemble)
    return UNetEnsemble.name


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument(
        "--members",
        required=True,
        help="weights files of the UNets to mix, comma-separated (the first is scored alone too)",
    )
    parser.add_argument("--gp", action="store_true", help="score the plain GP on the same masks too")
    args = parser.parse_args()
    members = [Path(p) for p in args.members.split(",")]
    specs = [f"bayes_unet@{members[0]}", register_ensemble(members)] + (["gp"] if args.gp else [])
    cfg = OfflineBenchConfig.headline(args.dataset, specs, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
