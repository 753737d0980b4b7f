"""Session 36's experiment: adapt the Bayesian UNet to each episode's own samples before it
predicts (test-time training).

The plain GP fits its hyperparameters to every episode's samples; the UNet's weights are the
same for every field. Where the UNet loses to the GP, the upper layers, the field is smooth and
close to free space, and how smooth differs from field to field. This variant gives the UNet
the same chance: before each prediction it takes a few Adam steps on the episode alone, the
loss the UNet was trained with (β-NLL, β = 0.5, dropout on, a random symmetry of the square
per copy) on self-supervised copies of the observation. Each copy hides a random share of the
observed cells from the input, and the loss is taken on the hidden cells, against the readings
there: what the network must do for the unobserved cells, on cells whose values are known.
Then the adapted weights make the S = 10 passes, and the shipped weights are restored for the
next call. Each variant's Adam steps draw their masks from the reconstructor's seeded
generator, so a run is repeatable.

The offline benchmark scores each variant beside the shipped reconstructor on the same masks
(``paired.csv``: each variant minus the shipped UNet) and the plain GP. The numbers are in
``agents/bayes_unet/card.md``.

    .venv/bin/python scripts/recon_test_time_training.py --max-maps 60 --variants 20:1e-4,20:3e-4 \\
        --out-dir docs/bench/recon-test-time-training
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.bayes_unet import DEFAULT_MODEL, BayesUNetReconstructor
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.train import _symmetry
from uram_sim.recon.unet import gaussian_nll


@dataclass(frozen=True)
class Adaptation:
    """How the UNet is adapted to one episode.

    Attributes:
        steps: Adam steps per prediction.
        learning_rate: Adam's step size (training's started at 1e-3 and annealed to 0).
        copies: Self-supervised copies of the observation per step (the minibatch).
        hide_share: Share of the observed cells each copy hides from the input.
        hide: How: ``"cells"``, each observed cell on its own (like an i.i.d. mask), or
            ``"blocks"``, every observed cell of a random share of :data:`HIDE_BLOCK_CELLS`-cell
            square blocks (a stretch of a flight's path, not single cells between its
            neighbours along it).
        nll_beta: β of the β-NLL, as in training.
        part: What is adapted: ``"all"`` the weights, or ``"last"`` the last decoder stage
            and the two heads alone (fewer weights to fit to a few hundred samples).
    """

    steps: int = 20
    learning_rate: float = 1e-4
    copies: int = 8
    hide_share: float = 0.2
    nll_beta: float = 0.5
    part: str = "all"
    hide: str = "cells"

    def __post_init__(self) -> None:
        if self.part not in ADAPTED_PARTS:
            raise ValueError(f"part must be one of {ADAPTED_PARTS}, got {self.part!r}")
        if self.hide not in HIDE_MODES:
            raise ValueError(f"hide must be one of {HIDE_MODES}, got {self.hide!r}")
        if self.steps < 1 or self.copies < 1:
            raise ValueError(f"steps and copies must be at least 1, got {self.steps!r} and {self.copies!r}")
        if not 0 < self.hide_share < 1:
            raise ValueError(f"hide_share must lie in (0, 1), got {self.hide_share!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate!r}")

    def parameters(self, net: torch.nn.Module) -> list[torch.nn.Parameter]:
        """The weights of ``net`` (a :class:`~uram_sim.recon.unet.BayesianUNet`) that are adapted."""
        if self.part == "all":
            return list(net.parameters())
        return [p for m in (net.up[-1], net.mean_head, net.logvar_head) for p in m.parameters()]


ADAPTED_PARTS = ("all", "last")
HIDE_MODES = ("cells", "blocks")
HIDE_BLOCK_CELLS = 6  # side of a hidden block [cells], a few times the spacing of a flight's samples


def _hidden_cells(shape: tuple[int, ...], adaptation: Adaptation, generator: torch.Generator) -> torch.Tensor:
    """Which cells ``(layers, H, W)`` a copy hides: each with probability ``hide_share``, or with
    ``"blocks"`` each :data:`HIDE_BLOCK_CELLS`-square block of a grid at a random offset with that
    probability, through every layer."""
    if adaptation.hide == "cells":
        return torch.rand(shape, generator=generator) < adaptation.hide_share
    b = HIDE_BLOCK_CELLS
    h, w = shape[-2:]
    dy, dx = (int(v) for v in torch.randint(0, b, (2,), generator=generator))
    blocks = torch.rand((h + 2 * b) // b, (w + 2 * b) // b, generator=generator) < adaptation.hide_share
    cells = blocks.repeat_interleave(b, 0).repeat_interleave(b, 1)[dy : dy + h, dx : dx + w]
    return cells.expand(shape)


def self_supervised_batch(
    x: torch.Tensor, layers: int, adaptation: Adaptation, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``adaptation.copies`` inputs made from one observation ``x`` ``(C, H, W)``, each with a
    random share of its observed cells hidden and under a random symmetry of the square; their
    targets (the readings, ``(copies, layers, H, W)``) and the cells the loss is taken on (the
    hidden ones)."""
    observed = x[layers : 2 * layers] > 0
    inputs, targets, hidden_cells = [], [], []
    for _ in range(adaptation.copies):
        hidden = observed & _hidden_cells(observed.shape, adaptation, generator)
        copy_x = x.clone()
        copy_x[:layers][hidden] = 0.0
        copy_x[layers : 2 * layers][hidden] = 0.0
        k = int(torch.randint(0, 8, (1,), generator=generator))  # one of the square's 8 symmetries
        # training's augmentation, so the copies are turned as the training maps were
        inputs.append(_symmetry(copy_x.numpy(), k % 4, k >= 4))
        targets.append(_symmetry(x[:layers].numpy(), k % 4, k >= 4))
        hidden_cells.append(_symmetry(hidden.float().numpy(), k % 4, k >= 4))
    return (torch.from_numpy(np.stack(a)) for a in (inputs, targets, hidden_cells))


class EpisodeAdaptedUNet(BayesUNetReconstructor):
    """The shipped UNet, adapted to each episode's samples before it predicts (:class:`Adaptation`)."""

    adaptation = Adaptation()

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, **kwargs) -> None:
        super().__init__(model_path, **kwargs)
        self.shipped_state = copy.deepcopy(self.model.state_dict())

    def reconstruct(self, observation: Observation) -> Belief:
        net = self.model
        x = torch.from_numpy(observation.network_input())
        masks = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,), generator=self.generator)))
        try:
            if observation.radio_observed.any():  # else nothing to learn from: the shipped weights predict
                self._adapt(x, masks)
            return super().reconstruct(observation)
        finally:
            net.load_state_dict(self.shipped_state)  # whatever happened, the next call starts from them

    def _adapt(self, x: torch.Tensor, masks: torch.Generator) -> None:
        """:class:`Adaptation`'s Adam steps on copies of the network input ``x``, drawn from ``masks``."""
        net, cfg = self.model, self.adaptation
        optimizer = torch.optim.Adam(cfg.parameters(net), lr=cfg.learning_rate)
        net.train()
        net.set_mc(False, masks)  # training mode's dropout draws from ``masks``
        for _ in range(cfg.steps):
            inputs, targets, hidden = self_supervised_batch(x, net.config.layers, cfg, masks)
            mean, logvar = net(inputs.contiguous(memory_format=torch.channels_last))
            loss = gaussian_nll(mean, logvar, targets, hidden, beta=cfg.nll_beta)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        net.eval()


def register_variant(adaptation: Adaptation, index: int) -> str:
    """Register ``bayes_unet_ttt{index}``, the UNet adapted as ``adaptation`` says; its name."""
    name = f"bayes_unet_ttt{index}"
    variant = type(f"EpisodeAdaptedUNet{index}", (EpisodeAdaptedUNet,), {"adaptation": adaptation, "name": name})
    register_reconstructor(name, weights_arg="model_path")(variant)
    return name


def parse_variants(text: str) -> list[Adaptation]:
    """``"steps:lr[:part[:hide]],…"`` as :class:`Adaptation`\\ s."""
    variants = []
    for item in text.split(","):
        fields = item.split(":")
        try:
            if len(fields) not in (2, 3, 4):
                raise ValueError("two to four fields")
            part = fields[2] if len(fields) > 2 else "all"
            hide = fields[3] if len(fields) > 3 else "cells"
            variants.append(Adaptation(int(fields[0]), float(fields[1]), part=part, hide=hide))
        except ValueError as err:
            raise SystemExit(
                f"--variants: {item!r} is not STEPS:LEARNING_RATE[:PART[:HIDE]] ({err}); "
                "write e.g. 20:1e-4 or 50:1e-4:all:blocks"
            ) from err
    return variants


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--unet", help="the UNet's weights (default: the shipped ones)")
    parser.add_argument(
        "--variants",
        default="20:1e-4",
        help="STEPS:LEARNING_RATE[:PART[:HIDE]] of each variant, comma-separated (PART: all or last; HIDE: cells "
        "or blocks)",
    )
    parser.add_argument("--gp", action="store_true", help="score the plain GP on the same masks too")
    args = parser.parse_args()
    variants = parse_variants(args.variants)
    names = [register_variant(a, i) for i, a in enumerate(variants)]
    for name, a in zip(names, variants, strict=True):
        print(f"{name}: {a}")
    specs = ["bayes_unet", *names]
    if args.unet:
        specs = [f"{spec}@{args.unet}" for spec in specs]
    if args.gp:
        specs.append("gp")
    cfg = OfflineBenchConfig.headline(args.dataset, specs, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
