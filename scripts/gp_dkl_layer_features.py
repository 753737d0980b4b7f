"""Session 32's experiment: GP-DKL with deep features that depend on the altitude layer.

The shipped kernel's features φ come from the 2-D height map, so they weigh the same at 10 m,
where the buildings shape the field, and at 40 m, where it is close to free space. Two
variants make them depend on the layer, each pretrained by the shipped objective (the GP
marginal likelihood of random cells of the training maps):

- ``layers``: the feature CNN emits F features per layer, and a cell takes its layer's;
- ``gain``: the shipped features times a gain per layer, fine-tuned from the shipped weights.

The kernel reads a cell's layer from its height input, so the shipped reconstructor
conditions on the samples unchanged. The offline benchmark scores the variant beside the
shipped GP-DKL on the same masks (``paired.csv``: the shipped one minus the variant). The
numbers are in ``agents/gp_dkl/card.md``; neither variant was adopted.

    .venv/bin/python scripts/gp_dkl_layer_features.py --mode layers --max-maps 60 --out-dir runs/dkl-layers
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon import gp_dkl
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch, save_torch
from uram_sim.recon.train import load_maps

# the pretraining of session 32's figures; since session 34 the default averages 8 maps per step
SESSION_32_RECIPE = {"maps_per_step": 1, "learning_rate": 0.01}

MODES = ("layers", "gain")


class LayerKernel(gp_dkl.DeepKernel):
    """The deep kernel on ``[φ of the cell's layer, x, y, z]``, from inputs ``[φ of every layer
    (or one φ), x, y, z]`` (:func:`uram_sim.recon.gp_dkl._inputs`' layout)."""

    def __init__(self, features: int, layer_heights_m: list[float], mode: str) -> None:
        super().__init__(features)
        self.features, self.mode = features, mode
        self.register_buffer("z_of_layer", torch.tensor(layer_heights_m) / 50.0)  # _inputs' z unit
        self.gain = nn.Parameter(torch.ones(len(layer_heights_m)))

    def _own_layer(self, x: torch.Tensor) -> torch.Tensor:
        layer = (x[:, -1:] - self.z_of_layer.to(x.dtype)).abs().argmin(1)
        if self.mode == "gain":
            phi = x[:, : self.features] * self.gain.to(x.dtype)[layer, None]
        else:
            per_layer = x[:, :-3].reshape(len(x), len(self.z_of_layer), self.features)
            phi = per_layer[torch.arange(len(x)), layer]
        return torch.cat([phi, x[:, -3:]], dim=1)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return super().forward(self._own_layer(a), self._own_layer(b))


def layered_model(mode: str, layer_heights_m: list[float]) -> gp_dkl.GPDKL:
    """The shipped GP-DKL's architecture with :class:`LayerKernel` (and, for ``layers``, a CNN
    with a feature set per layer); ``gain`` starts from the shipped weights' first member (the
    card's figures from the weights before session 34, whose features were saturated)."""
    cfg = gp_dkl.DKLConfig()
    model = gp_dkl.GPDKL(cfg)
    if mode == "layers":
        model.cnn = gp_dkl.FeatureCNN(cfg.features * len(layer_heights_m), cfg.width)
    else:
        model.load_state_dict(gp_dkl.gp_dkl_members(gp_dkl.DEFAULT_MODEL)[0]["state_dict"])
    kernel = LayerKernel(cfg.features, layer_heights_m, mode)
    kernel.load_state_dict(model.kernel.state_dict(), strict=False)
    model.kernel = kernel
    return model


def pretrain(dataset: str, mode: str, steps: int, out: Path) -> Path:
    """Pretrain a variant as ``uram-sim train gp-dkl`` did in session 32 (one map per step at
    0.01: :data:`SESSION_32_RECIPE`), and save it beside its mode."""
    maps, grid = load_maps(dataset)
    cfg = replace(gp_dkl.DKLConfig(steps=steps), **SESSION_32_RECIPE)
    torch.manual_seed(cfg.seed)
    model = layered_model(mode, list(grid.layer_heights_m))
    gp_dkl.pretrain_gp_dkl(maps, grid, cfg, progress=True, model=model)
    record = {"state_dict": model.state_dict(), "mode": mode, "layer_heights_m": list(grid.layer_heights_m)}
    save_torch(record | {"mean_prior": model.mean_prior}, out)
    if mode == "gain":
        print("gains per layer:", np.round(model.kernel.gain.detach().numpy(), 3))
    return out


@register_reconstructor("gp_dkl_layers", weights_arg="model_path")
class LayerFeaturesReconstructor(gp_dkl.GPDKLReconstructor):
    """The shipped reconstructor, conditioning under a variant's kernel."""

    name = "gp_dkl_layers"

    def __init__(self, model_path: str | Path) -> None:
        super().__init__()  # the shipped settings; the model and kernel are replaced below
        record = load_torch(model_path, what="layer-feature GP-DKL", fix="pretrain it with this script")
        self.model = layered_model(record["mode"], record["layer_heights_m"])
        self.model.load_state_dict(record["state_dict"])
        self.model.mean_prior = record["mean_prior"]
        self.model.eval()
        self._kernel = copy.deepcopy(self.model.kernel).double()


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=MODES, required=True)
    parser.add_argument("--steps", type=int, default=gp_dkl.DKLConfig().steps, help="pretraining steps")
    args = parser.parse_args()
    out = Path(args.out_dir)
    weights = pretrain(args.dataset, args.mode, args.steps, out / f"model-{args.mode}.pt")
    cfg = OfflineBenchConfig.headline(args.dataset, (f"gp_dkl_layers@{weights}", "gp_dkl"), args.max_maps)
    run_and_report(cfg, out)


if __name__ == "__main__":
    main()
