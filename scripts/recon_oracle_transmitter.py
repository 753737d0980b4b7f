"""What the Bayesian UNet would score if it knew where the transmitter is.

Session 7's free-space prior (``uram_sim.recon.free_space``) located the transmitter from
the samples and did not pay. This diagnostic gives the network the prior from the *true*
transmitter, through the full height map: an upper bound on anything a better locator could
give, and a test of whether not knowing the position is what keeps the UNet from the
issue's bar (0.6 × the plain GP at 2 % i.i.d., full geometry). Nothing here ships.

``train``: the shipped recipe (``uram-sim train recon --epochs 200``, ``TrainConfig``'s
defaults otherwise) with 12 more input channels, the free-space gain, line of sight and
knife-edge loss of each layer (``UNetConfig.extra_inputs``), turned with each map's symmetry.

``eval``: the offline benchmark's fields and draws (``uram-sim bench recon --max-maps N
--iid 0.02 --flight-km 1 --geometry 1`` observes the same cells with the same noise), scored
for this UNet, the shipped one and the GP. Besides the benchmark's columns, each row has the
RMSE on three kinds of cell: in line of sight of the true transmitter (``rmse_los``), shadowed
but reached by a ray (``rmse_shadow``), and reached by none, at the 150 dB clip
(``rmse_noray``). Writes ``rows.csv``, ``summary.md`` (the benchmark's tables, then the
cell kinds) and the rest of the benchmark's outputs, atomically.

    .venv/bin/python scripts/recon_oracle_transmitter.py train --out-dir runs/unet-oracle
    .venv/bin/python scripts/recon_oracle_transmitter.py eval --model runs/unet-oracle/model.pt \\
        --max-maps 12 --out-dir docs/bench/recon-oracle-tx

``--geometry exact`` (both commands) gives the network the scene's own buildings instead of
the height map's 4 m cells: the prior is marched through the cuboid boxes rasterised at 1 m
and each channel averaged over a cell's sixteen 1 m cells (line of sight becomes the share
of the cell in sight), and four more channels hold each layer's share of the cell inside
the boxes that span its height (from 8 × 8 samples per cell), which place every wall within
the cell and so keep its orientation. With the true position it bounds what a UNet trained
on these maps could draw from perfect geometry and a perfect locator together.

``eval --fields fitted`` scores the training maps the network was fitted to instead of the
test fields (the scenes its trainer held out for validation left out), which tells a gap
between training and test maps from a fit that is as good on both.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uram_sim.bench.recon_offline import (
    OfflineBenchConfig,
    belief_metrics,
    benchmark_fields,
    observe_field,
    warm_up,
    write_outputs,
)
from uram_sim.city.cityfile import load_city
from uram_sim.city.cuboids import Box, cuboid_city
from uram_sim.city.grid import GridSpec
from uram_sim.city.raster import rasterize_city
from uram_sim.fileio import atomic_write_text
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.recon.bayes_unet import load_model
from uram_sim.recon.belief import Observation
from uram_sim.recon.free_space import FreeSpaceConfig, free_space_maps, locate_transmitter
from uram_sim.recon.registry import make_reconstructor
from uram_sim.recon.storage import load_torch, save_torch
from uram_sim.recon.train import (
    MapSet,
    TrainConfig,
    free_space_for_dataset,
    load_maps,
    make_inputs,
    split_validation,
    train_bayes_unet,
    validation_inputs,
)
from uram_sim.recon.unet import BayesianUNet, UNetConfig, prior_inputs

ORACLE = "oracle_tx_unet"
SETTINGS = (("iid", 0.02, 1.0), ("trajectory", 1.0, 1.0))  # the benchmark's order for these flags
CELL_KINDS = ("los", "shadow", "noray")
GEOMETRIES = ("height-map", "exact")
FINE_CELL_M = 1.0  # the exact geometry's raster: finer than any wall's offset within a 4 m cell matters


def prior_config(dataset: str, grid: Any) -> FreeSpaceConfig:
    """The free-space prior's settings at the dataset's cells, layers and carrier."""
    return free_space_for_dataset(FreeSpaceConfig(), dataset, grid)


def oracle_prior(
    maps: MapSet, i: int, cfg: FreeSpaceConfig, tx_m: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The network's prior channels ``(3L, H, W)`` of map ``i`` from its true transmitter (or
    ``tx_m`` [m], in the map's frame) through the full height map, and the line of sight
    ``(L, H, W)`` (bool)."""
    tx = torch.tensor(maps.transmitter_m[i] if tx_m is None else tx_m, dtype=torch.float32)
    prior = free_space_maps(tx, torch.from_numpy(maps.height[i]), tuple(maps.target[i].shape), cfg)
    return prior_inputs(prior).numpy(), prior.visible.numpy() > 0


def position(
    mode: str, maps: MapSet, i: int, obs: Observation, cfg: FreeSpaceConfig, seed: int, locator: Locator | None = None
) -> np.ndarray:
    """The transmitter position the network is given [m]: ``true``, ``located`` from the
    observation by the free-space prior's search, ``cnn`` by ``locator``, or ``jitterD``, the
    true one moved by D m in a random horizontal direction (drawn from ``seed``)."""
    true = maps.transmitter_m[i]
    if mode == "true":
        return true
    if mode == "cnn":
        if locator is None:
            raise ValueError("position 'cnn' needs --locator PATH (train one with the locator command)")
        return locator.locate(torch.from_numpy(obs.network_input()), cfg.cell_m)
    if mode == "located":
        radio, mask = (torch.from_numpy(np.asarray(a)) for a in (obs.radio, obs.radio_observed))
        return locate_transmitter(radio, mask, torch.from_numpy(obs.height_m), cfg).numpy()
    if mode.startswith("jitter"):
        angle = np.random.default_rng(seed).uniform(0, 2 * np.pi)
        return true + float(mode.removeprefix("jitter")) * np.array([np.cos(angle), np.sin(angle), 0.0])
    raise ValueError(f"position {mode!r}: use true, located, cnn or jitterD (D in m)")


class ExactGeometry:
    """The scenes' own cuboid boxes, and what :meth:`channels` needs of each scene, computed once."""

    def __init__(self, dataset: str, scenes: list[str], grid: Any) -> None:
        folder = dataset_dir(dataset)
        wanted = set(scenes)
        self.grid = grid
        self.factor = round(grid.cell_m / FINE_CELL_M)  # fine cells per cell edge, so a cell pools whole ones
        self.fine = GridSpec.covering(grid.extent_m, grid.cell_m / self.factor, grid.layer_heights_m)
        self.boxes: dict[str, list[Box]] = {
            s["id"]: cuboid_city(load_city(folder / s["city"])).boxes
            for s in load_manifest(folder)["scenes"]
            if s["id"] in wanted
        }
        self._scene: dict[str, tuple[torch.Tensor, np.ndarray]] = {}

    def scene(self, scene: str) -> tuple[torch.Tensor, np.ndarray]:
        """The 1 m height raster and ``(L, H, W)`` each layer's share of a cell inside the boxes."""
        if scene not in self._scene:
            boxes = self.boxes[scene]
            height = torch.from_numpy(rasterize_city(boxes, self.fine, supersample=1).height_m)
            inside = np.stack(
                [
                    rasterize_city([b for b in boxes if b.z_min_m <= h <= b.z_max_m], self.grid, supersample=8).coverage
                    for h in self.grid.layer_heights_m
                ]
            )
            self._scene[scene] = height, inside.astype(np.float32)
        return self._scene[scene]

    def channels(self, scene: str, tx_m: np.ndarray, cfg: FreeSpaceConfig) -> np.ndarray:
        """``(4L, H, W)``: the prior's 3L channels from ``tx_m`` [m, map frame] through the 1 m
        raster, each averaged over a cell's 1 m cells, then each layer's share of the cell inside."""
        height, inside = self.scene(scene)
        layers = len(self.grid.layer_heights_m)
        fine_cfg = replace(cfg, cell_m=self.fine.cell_m, march_steps=4 * cfg.march_steps)
        prior = free_space_maps(torch.tensor(tx_m, dtype=torch.float32), height, (layers, *self.fine.shape), fine_cfg)
        pooled = F.avg_pool2d(prior_inputs(prior), self.factor)
        return np.concatenate([pooled.numpy(), inside])


def extra_channels(
    maps: MapSet, i: int, cfg: FreeSpaceConfig, exact: ExactGeometry | None, tx_m: np.ndarray | None = None
) -> np.ndarray:
    """The network's extra channels of map ``i`` from its true transmitter (or ``tx_m``):
    through the height map (``exact`` None) or through the scene's own boxes."""
    if exact is None:
        return oracle_prior(maps, i, cfg, tx_m)[0]
    return exact.channels(maps.scene[i], maps.transmitter_m[i] if tx_m is None else tx_m, cfg)


def with_oracle_priors(maps: MapSet, cfg: FreeSpaceConfig, exact: ExactGeometry | None = None) -> MapSet:
    return replace(maps, extra=np.stack([extra_channels(maps, i, cfg, exact) for i in range(len(maps.target))]))


class Locator(BayesianUNet):
    """The UNet's body (fills, encoder, decoder) with two other heads: a logit per column of
    cells for "the transmitter is above this cell", and the transmitter's height [m] were it
    there. Trained on the training split's true positions; no dropout."""

    def __init__(self, layers: int) -> None:
        super().__init__(UNetConfig(layers=layers, dropout=0.0))
        width = self.config.width
        self.cell_head, self.height_head = nn.Conv2d(width, 1, 1), nn.Conv2d(width, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits ``(B, H, W)`` and heights ``(B, H, W)`` [m] for observations ``(B, 2L+2, H, W)``."""
        h = self.features(self._with_fill(x))
        return self.cell_head(h)[:, 0], F.softplus(self.height_head(h)[:, 0]) + 1.0

    @torch.no_grad()
    def locate(self, x: torch.Tensor, cell_m: float) -> np.ndarray:
        """The position [m] of one observation ``(2L+2, H, W)``: the probability-weighted
        centre of the 3 × 3 cells around the most likely one, at its height."""
        self.eval()
        logits, heights = (t[0] for t in self(x[None]))
        cols = logits.shape[-1]
        r, c = divmod(int(logits.argmax()), cols)
        r0, c0 = max(r - 1, 0), max(c - 1, 0)
        window = logits[r0 : r + 2, c0 : c + 2]
        w = torch.softmax(window.flatten(), 0).reshape(window.shape)
        rr, cc = torch.meshgrid(torch.arange(r0, r0 + w.shape[0]), torch.arange(c0, c0 + w.shape[1]), indexing="ij")
        y = float((w * (rr + 0.5)).sum()) * cell_m
        x_m = float((w * (cc + 0.5)).sum()) * cell_m
        return np.array([x_m, y, float(heights[r, c])])


def transmitter_targets(maps: MapSet, cell_m: float) -> np.ndarray:
    """``(N, 2, H, W)``: a one at each map's transmitter cell, and its height [m] there; as
    extra channels they turn with the map's symmetry."""
    n, _, rows, cols = maps.target.shape
    out = np.zeros((n, 2, rows, cols), np.float32)
    for i, (x, y, z) in enumerate(maps.transmitter_m):
        r, c = min(int(y // cell_m), rows - 1), min(int(x // cell_m), cols - 1)
        out[i, 0, r, c], out[i, 1, r, c] = 1.0, z
    return out


def train_locator(args: argparse.Namespace) -> None:
    """Train :class:`Locator` on the training split (the UNet's hold-out split off), with the
    UNet trainer's masks at a share of observed cells drawn for each minibatch."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    maps, grid = load_maps(args.dataset)
    maps = replace(maps, extra=transmitter_targets(maps, grid.cell_m))
    cfg = TrainConfig(dataset=args.dataset)
    train_maps, val_maps = split_validation(maps, cfg.val_fraction, cfg.seed)
    layers = maps.target.shape[1]
    model = Locator(layers).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    steps = math.ceil(len(train_maps.target) / cfg.batch_size)
    out = Path(args.out)
    for epoch in range(args.epochs):
        model.train()
        order, losses = rng.permutation(len(train_maps.target)), []
        for b in range(steps):
            for group in opt.param_groups:
                group["lr"] = 0.5e-3 * (1 + math.cos(math.pi * (epoch * steps + b) / (args.epochs * steps)))
            keep = math.exp(rng.uniform(math.log(0.005), math.log(0.05)))
            x, _, _ = make_inputs(
                train_maps, order[b * cfg.batch_size : (b + 1) * cfg.batch_size], keep, cfg, grid, rng, True
            )
            logits, heights = model(x[:, : 2 * layers + 2].contiguous(memory_format=torch.channels_last))
            onehot, height = x[:, 2 * layers + 2], x[:, 2 * layers + 3]
            target = onehot.flatten(1).argmax(1)
            true_h = (height * onehot).flatten(1).sum(1)
            loss = (
                F.cross_entropy(logits.flatten(1), target)
                + (torch.log(heights.flatten(1)[torch.arange(len(target)), target]) - torch.log(true_h.clamp_min(1.0)))
                .abs()
                .mean()
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        errors = locator_errors(model, val_maps, cfg, grid)
        print(
            f"locator epoch {epoch + 1}: loss {np.mean(losses):.3f}, validation error m median {np.median(errors):.1f}",
            flush=True,
        )
        save_torch({"state_dict": model.state_dict(), "layers": layers, "epoch": epoch + 1}, out)


def locator_errors(model: Locator, maps: MapSet, cfg: TrainConfig, grid: Any) -> np.ndarray:
    """Position errors [m] on ``maps`` through the validation masks (2 % i.i.d. and 1 km flights)."""
    x, _, _ = validation_inputs(maps, cfg, grid)
    layers = maps.target.shape[1]
    found = np.stack([model.locate(x[k, : 2 * layers + 2], grid.cell_m) for k in range(len(x))])
    return np.linalg.norm(found - maps.transmitter_m, axis=1)


def load_locator(path: str) -> Locator:
    """The transmitter locator ``locate`` wrote to ``path``."""
    record = load_torch(
        path, what="trained transmitter locator", fix=f"train one with `{Path(__file__).name} locator --out {path}`"
    )
    model = Locator(record["layers"])
    model.load_state_dict(record["state_dict"])
    return model.eval()


def exact_geometry(args: argparse.Namespace, maps: MapSet, grid: Any) -> ExactGeometry | None:
    return ExactGeometry(args.dataset, sorted(set(maps.scene)), grid) if args.geometry == "exact" else None


def train(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    maps, grid = load_maps(args.dataset)
    t0 = time.perf_counter()
    maps = with_oracle_priors(maps, prior_config(args.dataset, grid), exact_geometry(args, maps, grid))
    print(f"{len(maps.target)} maps' priors ({args.geometry}) in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = TrainConfig(
        dataset=args.dataset,
        out_dir=args.out_dir,
        epochs=args.epochs,
        threads=args.threads,
        unet=UNetConfig(layers=maps.target.shape[1], extra_inputs=maps.extra.shape[1]),
    )
    stats = train_bayes_unet(cfg, maps=(maps, grid))
    print(stats)


def cell_kind_rmse(mean: np.ndarray, truth: np.ndarray, valid: np.ndarray, visible: np.ndarray) -> dict[str, float]:
    """RMSE over the valid cells in line of sight, shadowed but reached, and never reached."""
    reached = truth > 0  # the normalised unit puts no ray (and anything below −150 dB) at 0
    kinds = {"los": visible & reached, "shadow": ~visible & reached, "noray": ~reached}
    out = {}
    for name, cells in kinds.items():
        e = (mean - truth)[valid & cells]
        out[f"rmse_{name}"] = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
        out[f"share_{name}"] = float((valid & cells).sum() / valid.sum())
    return out


def evaluate(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    bench = OfflineBenchConfig(dataset=args.dataset, max_maps=args.max_maps)
    oracle, record = load_model(args.model)
    if args.fields == "test":
        maps, grid = load_maps(args.dataset, splits=("rl", "eval"))
    else:  # fitted: the training maps, less the scenes its trainer held out for validation
        trained = record["train_config"]
        maps, grid = load_maps(args.dataset)
        maps = split_validation(maps, trained["val_fraction"], trained["seed"])[0]
    prior_cfg = prior_config(args.dataset, grid)
    eta, samples = float(record["eta"]), int(record["samples"])
    exact = exact_geometry(args, maps, grid)
    expected = 4 * len(grid.layer_heights_m) if exact else 3 * len(grid.layer_heights_m)
    if oracle.config.extra_inputs != expected:
        raise ValueError(
            f"{args.model} takes {oracle.config.extra_inputs} extra channels, --geometry {args.geometry} gives "
            f"{expected}: pass the --geometry it was trained with"
        )
    generator = torch.Generator().manual_seed(0)
    locator = load_locator(args.locator) if args.locator else None
    others = {name: make_reconstructor(name) for name in args.compare.split(",") if name}
    rows: list[dict[str, Any]] = []
    picked = benchmark_fields(len(maps.target), bench.max_maps)
    warm_up(others, maps, grid, picked[0], bench)  # as the benchmark does: the same dropout draws
    rng = np.random.default_rng(bench.seed)
    for done, i in enumerate(picked, start=1):
        truth, valid = maps.target[i], maps.valid[i]
        _, visible = oracle_prior(maps, i, prior_cfg)
        for setting in SETTINGS:
            obs, mask = observe_field(maps, grid, i, setting, bench, (rng, rng))  # the draws of its session (11)
            beliefs, tx_error_m = {}, {}
            for mode in args.positions.split(","):
                t0 = time.perf_counter()
                tx_m = position(mode, maps, i, obs, prior_cfg, seed=i, locator=locator)
                extra = extra_channels(maps, i, prior_cfg, exact, tx_m)
                x = torch.from_numpy(np.concatenate([obs.network_input(), extra]))
                mean, epistemic, aleatoric = (t.numpy() for t in oracle.predict(x, samples, generator=generator))
                name = f"{ORACLE}[{mode}]"
                beliefs[name] = (mean, epistemic + eta * aleatoric, time.perf_counter() - t0)
                tx_error_m[name] = float(np.linalg.norm(tx_m - maps.transmitter_m[i]))
            for name, rec in others.items():
                t0 = time.perf_counter()
                belief = rec.reconstruct(obs)
                beliefs[name] = (belief.mean, belief.uncertainty, time.perf_counter() - t0)
            for name, (m, u, seconds) in beliefs.items():
                rows.append(
                    {
                        "map": i,
                        "scene": maps.scene[i],
                        "mask": setting[0],
                        "amount": setting[1],
                        "geometry_visible": setting[2],
                        "reconstructor": name,
                        "observed_cells": int(mask.sum()),
                        "latency_ms": 1e3 * seconds,
                        **belief_metrics(m, u, truth, valid),
                        **cell_kind_rmse(m, truth, valid, visible),
                        "tx_error_m": tx_error_m.get(name, float("nan")),
                    }
                )
        print(f"oracle transmitter: field {done}/{len(picked)}", flush=True)
    out = Path(args.out_dir)
    write_outputs(rows, out, grid.layer_heights_m)
    summary = out / "summary.md"
    atomic_write_text(summary, summary.read_text() + "\n" + cell_kind_table(rows) + "\n")
    print(summary.read_text())


def cell_kind_table(rows: list[dict[str, Any]]) -> str:
    """Mean over fields of each cell kind's RMSE (and its share of the valid cells), per
    reconstructor and mask."""
    lines = [
        "## By kind of cell (mean over fields; share of the valid cells in brackets), and the position given",
        "",
        "| reconstructor | mask | " + " | ".join(CELL_KINDS) + " | position error m (median / p90) |",
        "|---|---|" + "---|" * (len(CELL_KINDS) + 1),
    ]
    for name in dict.fromkeys(r["reconstructor"] for r in rows):
        for kind, amount, _ in SETTINGS:
            sel = [r for r in rows if r["reconstructor"] == name and r["mask"] == kind and r["amount"] == amount]
            cells = []
            for k in CELL_KINDS:
                rmse, share = np.nanmean([r[f"rmse_{k}"] for r in sel]), np.mean([r[f"share_{k}"] for r in sel])
                cells.append(f"{rmse:.4f} ({100 * share:.0f} %)")
            errors = [r["tx_error_m"] for r in sel if not np.isnan(r["tx_error_m"])]
            cells.append(f"{np.median(errors):.1f} / {np.percentile(errors, 90):.1f}" if errors else "–")
            lines.append(f"| {name} | {kind} {amount:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--geometry", choices=GEOMETRIES, default="height-map", help="what the prior is marched through"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the UNet with the true transmitter's prior")
    t.add_argument("--out-dir", default="runs/unet-oracle")
    t.add_argument("--epochs", type=int, default=200)
    e = sub.add_parser("eval", help="score it beside the shipped reconstructors on the benchmark's masks")
    e.add_argument("--model", default="runs/unet-oracle/model.pt")
    e.add_argument("--compare", default="bayes_unet,gp", help="registered reconstructors to score beside it")
    e.add_argument("--locator", default=None, help="a trained locator for the position 'cnn'")
    e.add_argument("--max-maps", type=int, default=12)
    e.add_argument(
        "--fields",
        choices=("test", "fitted"),
        default="test",
        help="test: the benchmark's fields; fitted: the training maps it was fitted to",
    )
    e.add_argument(
        "--positions", default="true,located,jitter5,jitter10", help="transmitter positions to give it (see position)"
    )
    e.add_argument("--out-dir", default="docs/bench/recon-oracle-tx")
    lo = sub.add_parser("locator", help="train a CNN that locates the transmitter from an observation")
    lo.add_argument("--out", default="runs/tx-locator.pt")
    lo.add_argument("--epochs", type=int, default=60)
    args = parser.parse_args()
    {"train": train, "eval": evaluate, "locator": train_locator}[args.command](args)


if __name__ == "__main__":
    main()
