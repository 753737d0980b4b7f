"""Session 40's experiment: the Bayesian UNet as a correction to kriging.

Every combination of the UNet and the GP tried before put the two side by side or one after
the other (``agents/bayes_unet/card.md``, sessions 6 and 13): the GP kriging the UNet's
residuals, the UNet as the GP's prior, the mean of their means (0.97 × the GP at 2 % i.i.d.).
Here the network starts *as* the kriged map and learns only what to change in it: its mean is
``sigmoid(logit(kriged) + head)`` with the mean head's weights zero at the start, and the
kriged map is four more input channels. If the buildings in the height map tell the network
anything the samples' spatial correlation does not, it can only gain on the GP.

The kriging (:class:`KrigingFront`) is the plain GP's (``uram_sim.recon.baselines``, ARD
Matérn-5/2 over x, y and z, the map's mean level integrated out), at the medians of its
hyperprior instead of a fit to each episode: on the benchmark's 60 fields it scores 0.0585 at
2 % i.i.d. against the fitted GP's 0.0576 (0.1045 against 0.1080 on 1 km flights), in about
20 ms instead of 0.7–1 s, so it can run on every training map of every minibatch. Past
:data:`MAX_POINTS` observed cells it kriges an evenly spaced subset of them (the network still
sees every sample); at 2 % i.i.d. a field has 155–215.

``train``: the shipped recipe (``uram-sim train recon --epochs 200``, ``TrainConfig``'s
defaults otherwise) with this network; ``--std-input`` gives it the kriging's posterior spread
too (``sqrt(var / prior var)``, four more channels; in session 40 its validation RMSE fell 0.005
behind the mean-only run's, and it was stopped at epoch 121). ``eval``: the offline benchmark's headline
settings (2 % i.i.d. and 1 km flights, the whole height map, the benchmark's own masks) for it,
its mean taken from one pass with dropout off, the kriging alone (``kriging``, with its
posterior variance), the shipped UNet and the plain GP. The numbers are in
``docs/bench/recon-kriging-residual/README.md``.

    .venv/bin/python scripts/recon_kriging_residual.py train --out-dir runs/unet-kriging-s40
    .venv/bin/python scripts/recon_kriging_residual.py eval --model runs/unet-kriging-s40/model.pt \\
        --max-maps 60 --out-dir docs/bench/recon-kriging-residual/mean-input
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

import uram_sim.recon.train as unet_training
from uram_sim.bench.recon_offline import OfflineBenchConfig, run_and_report
from uram_sim.city.grid import GridSpec
from uram_sim.memory import retain_freed_heap
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import grid_from_doc
from uram_sim.recon.baselines import GPHyperprior, cell_points
from uram_sim.recon.bayes_unet import BayesUNetReconstructor
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch
from uram_sim.recon.train import TrainConfig, train_bayes_unet
from uram_sim.recon.unet import LOGVAR_RANGE, BayesianUNet, UNetConfig

MAX_POINTS = 256  # observed cells kriged at most: ~10 ms a map in float32, 64 maps a minibatch
PRIOR_CLIP = 0.005  # the kriged value's logit is taken within [clip, 1 − clip]


def _matern52_(r: torch.Tensor) -> torch.Tensor:
    """Matérn-5/2 of scaled distances ``r``, in place (the cross-covariance's 10,000 × N
    temporaries were most of a kriging's time)."""
    s = r.mul_(5**0.5)
    decay = torch.neg(s).exp_()
    return torch.addcmul(s, s, s, value=1 / 3).add_(1.0).mul_(decay)


@dataclass(frozen=True)
class KrigingFront:
    """Kriging of a map's samples under the plain GP's hyperprior medians.

    Attributes:
        grid: The maps' grid.
        hyperprior: Whose medians are the kernel's length scales, signal and noise variance,
            and whose mean level (its prior variance added to the kernel) is integrated out.
        max_points: Observed cells kriged at most (an evenly spaced subset past it).
    """

    grid: GridSpec
    hyperprior: GPHyperprior = field(default_factory=GPHyperprior)
    max_points: int = MAX_POINTS

    @functools.cached_property
    def cells(self) -> torch.Tensor:
        """``(L·H·W, 3)`` float64 cell centres in units of the length scales, in a map's ravel
        order (the plain GP's :func:`~uram_sim.recon.baselines.cell_points`)."""
        layers, (rows, cols) = len(self.grid.layer_heights_m), self.grid.shape
        blank = Observation(
            self.grid,
            np.zeros((layers, rows, cols), np.float32),
            np.zeros((layers, rows, cols), np.int32),
            np.zeros((rows, cols), np.float32),
            np.zeros((rows, cols), bool),
        )
        return torch.from_numpy(cell_points(blank) / np.asarray(self.hyperprior.lengthscale_m))

    def _solve(self, radio: torch.Tensor, observed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The kriged cells' points, the Cholesky factor of the samples' covariance and its
        solve against the samples' residuals, for one map ``(L, H, W)``."""
        hp = self.hyperprior
        idx = torch.nonzero(observed.reshape(-1) > 0)[:, 0]
        if len(idx) > self.max_points:
            idx = idx[torch.linspace(0, len(idx) - 1, self.max_points).round().long()]
        pts = self.cells[idx]
        k_train = hp.outputscale * _matern52_(torch.cdist(pts, pts)) + hp.mean_level_var
        k_train += hp.noise * torch.eye(len(idx), dtype=torch.float64)
        chol = torch.linalg.cholesky(k_train)
        residual = radio.reshape(-1)[idx].double() - hp.mean_level
        return pts, chol, torch.cholesky_solve(residual[:, None], chol)

    def cross(self, cells: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
        """``(cells, N)`` prior covariance of the cells with the samples, float32."""
        hp = self.hyperprior
        return _matern52_(torch.cdist(cells.float(), pts.float())).mul_(hp.outputscale).add_(hp.mean_level_var)

    @property
    def prior_var(self) -> float:
        """A cell's prior variance: the signal's and the mean level's (normalised units²)."""
        return self.hyperprior.outputscale + self.hyperprior.mean_level_var

    @torch.no_grad()
    def posterior(
        self, radio: torch.Tensor, observed: torch.Tensor, variance: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Kriged means ``(B, L, H, W)`` of maps ``radio`` observed where ``observed`` > 0 and,
        with ``variance``, their latent posterior variances (else ``None``), float32."""
        mean = torch.full(radio.shape, self.hyperprior.mean_level, dtype=torch.float32)
        var = torch.full(radio.shape, self.prior_var, dtype=torch.float32) if variance else None
        for b in range(radio.shape[0]):
            if not (observed[b] > 0).any():
                continue
            pts, chol, alpha = self._solve(radio[b], observed[b])
            k_cross = self.cross(self.cells, pts)
            mean[b] += (k_cross @ alpha.float()).reshape(radio.shape[1:])
            if var is not None:
                # float32: the variance is an input and a belief, not a solve to reuse
                v = torch.linalg.solve_triangular(chol.float(), k_cross.T, upper=False)
                var[b] = (self.prior_var - (v * v).sum(0)).clamp_min(1e-8).reshape(radio.shape[1:])
        return mean, var


class KrigingResidualUNet(BayesianUNet):
    """The Bayesian UNet whose mean is a correction to the kriged map: the kriged means are
    ``L`` more input channels (after the observation's, before the fills) and the mean is
    ``sigmoid(logit(kriged) + head)``, the mean head starting at zero, so the untrained
    network predicts the kriging. Takes the observation ``(B, 2L+2, H, W)`` as the shipped
    UNet does."""

    def __init__(self, config: UNetConfig, front: KrigingFront, std_input: bool = False) -> None:
        kriged = config.layers * (2 if std_input else 1)
        super().__init__(replace(config, extra_inputs=config.extra_inputs + kriged))
        self.front, self.std_input = front, std_input
        self._observation_channels = 2 * config.layers + 2 + config.extra_inputs
        torch.nn.init.zeros_(self.mean_head.weight)
        torch.nn.init.zeros_(self.mean_head.bias)

    def _with_fill(self, x: torch.Tensor) -> torch.Tensor:
        layers = self.config.layers
        mean, var = self.front.posterior(x[:, :layers], x[:, layers : 2 * layers], variance=self.std_input)
        parts = [x, mean.to(x.dtype)] + ([(var / self.front.prior_var).sqrt().to(x.dtype)] if var is not None else [])
        return super()._with_fill(torch.cat(parts, dim=1))

    def _body(
        self, x: torch.Tensor, passes: int | None = None, generator: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        layers, start = self.config.layers, self._observation_channels
        kriged = x[:, start : start + layers].float().clamp(PRIOR_CLIP, 1 - PRIOR_CLIP)
        h = self.features(x, passes, generator)
        mean = F.conv2d(h, self.mean_head.weight, self.mean_head.bias)
        logvar = F.conv2d(h, self.logvar_head.weight, self.logvar_head.bias)
        return torch.sigmoid(mean + torch.logit(kriged)), logvar.clamp(*LOGVAR_RANGE)


def kriging_front(dataset: str) -> KrigingFront:
    """The front end on the dataset's grid."""
    return front_on(grid_from_doc(load_manifest(dataset_dir(dataset))["grid"]))


@functools.lru_cache(maxsize=8)
def front_on(grid: GridSpec) -> KrigingFront:
    """The front end on ``grid``, one per grid, so that its cell centres are computed once."""
    return KrigingFront(grid)


@contextlib.contextmanager
def trainer_builds(network: Any) -> Iterator[None]:
    """While open, ``train_bayes_unet`` builds ``network(config)`` instead of the shipped
    ``BayesianUNet``. A hook in the trainer would move the code digest of every part that
    imports it (Spectrum Surveying's, whose closed-loop rows would then be flown again)."""
    shipped = unet_training.BayesianUNet
    unet_training.BayesianUNet = network
    try:
        yield
    finally:
        unet_training.BayesianUNet = shipped


def load_kriging_unet(path: str | Path) -> tuple[KrigingResidualUNet, dict]:
    """The network ``train`` wrote to ``path`` (its kriging on the grid of the dataset it was
    trained on) and its record (η, S, statistics)."""
    record = load_torch(path, what="kriging-residual UNet", fix=f"train one with `{Path(__file__).name} train`")
    config, front = UNetConfig.from_doc(record["unet"]), kriging_front(record["train_config"]["dataset"])
    # the trainer stores the shipped UNet's config; whether the kriged spread is an input shows in the stem
    stem_inputs = record["state_dict"]["stem.0.weight"].shape[1]
    for std_input in (False, True):
        model = KrigingResidualUNet(config, front, std_input)
        if model.stem[0].in_channels == stem_inputs:
            break
    else:
        raise ValueError(f"{path}: its stem takes {stem_inputs} channels, no KrigingResidualUNet of its config's")
    model.load_state_dict(record["state_dict"])
    return model.to(memory_format=torch.channels_last).eval(), record


class KrigingUNetReconstructor(BayesUNetReconstructor):
    """:class:`KrigingResidualUNet` behind the shipped UNet's interface (S passes, float32)."""

    name = "kriging_unet"

    def __init__(self, model_path: str | Path, seed: int = 0) -> None:
        self.schedule, self.bf16 = "auto", False
        retain_freed_heap()
        self.model, record = load_kriging_unet(model_path)
        self.eta, self.samples = float(record["eta"]), int(record.get("samples", 10))
        self.generator = torch.Generator()
        self.seed(seed)


class KrigingUNetDropoutOffMean(KrigingUNetReconstructor):
    """:class:`KrigingUNetReconstructor` whose mean is one pass with dropout off (the weights
    scaled as dropout trains them) instead of the mean of the S passes; the variances are the
    passes' as before. On the validation masks the dropout-off pass scored 0.0840 against 0.0881
    for the mean of ten; on the benchmark's 60 fields the two are within 0.0001. It kriges the
    observation twice (in the passes and in the pass with dropout off), so its latency is not
    the network's."""

    name = "kriging_unet_dropout_off"

    def reconstruct(self, observation: Observation) -> Belief:
        belief = super().reconstruct(observation)
        with torch.no_grad():
            mean, _ = self.model(torch.from_numpy(observation.network_input())[None])
        return replace(belief, mean=mean[0].numpy().astype(np.float32))


class KrigingReconstructor:
    """The front end alone: kriging at the hyperprior's medians, its posterior as the belief."""

    name = "kriging"

    def reconstruct(self, observation: Observation) -> Belief:
        front = front_on(observation.grid)
        radio, observed = (torch.from_numpy(np.asarray(a)) for a in (observation.radio, observation.radio_observed))
        mean, var = (t[0] for t in front.posterior(radio[None].float(), observed[None], variance=True))
        noise = np.full(radio.shape, front.hyperprior.noise, np.float32)
        return Belief(mean.numpy(), var.numpy(), noise)


def train(args: argparse.Namespace) -> None:
    front = kriging_front(args.dataset)
    cfg = TrainConfig(dataset=args.dataset, out_dir=args.out_dir, epochs=args.epochs, threads=args.threads)
    with trainer_builds(functools.partial(KrigingResidualUNet, front=front, std_input=args.std_input)):
        print(train_bayes_unet(cfg))


def evaluate(args: argparse.Namespace) -> None:
    if not Path(args.model).is_file():
        raise SystemExit(f"--model {args.model}: no such file; train one with `{Path(__file__).name} train`")
    register_reconstructor(KrigingUNetReconstructor.name, weights_arg="model_path")(KrigingUNetReconstructor)
    register_reconstructor(KrigingUNetDropoutOffMean.name, weights_arg="model_path")(KrigingUNetDropoutOffMean)
    register_reconstructor(KrigingReconstructor.name)(KrigingReconstructor)
    torch.set_num_threads(args.threads)
    specs = [f"kriging_unet@{args.model}", f"kriging_unet_dropout_off@{args.model}"]
    specs += [name for name in args.compare.split(",") if name]
    run_and_report(OfflineBenchConfig.headline(args.dataset, specs, args.max_maps), args.out_dir)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the kriging-residual UNet with the shipped recipe")
    t.add_argument("--dataset", default="uram-150")
    t.add_argument("--out-dir", default="runs/unet-kriging")
    t.add_argument("--epochs", type=int, default=200)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--std-input", action="store_true", help="give it the kriging's posterior spread too")
    e = sub.add_parser("eval", help="score it at the benchmark's headline settings beside the kriging, UNet and GP")
    e.add_argument("--dataset", default="uram-150")
    e.add_argument("--max-maps", type=int, default=60, help="test fields, spread over the scenes")
    e.add_argument("--out-dir", required=True)
    e.add_argument("--model", default="runs/unet-kriging/model.pt")
    e.add_argument("--compare", default="kriging,bayes_unet,gp", help="registered reconstructors to score beside it")
    e.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    {"train": train, "eval": evaluate}[args.command](args)


if __name__ == "__main__":
    main()
