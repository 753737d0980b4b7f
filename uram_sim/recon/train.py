"""Training the Bayesian UNet (paper Algorithm 1), readable top to bottom.

Each minibatch draws fresh masks: a sparse radio mask (i.i.d. cells, or a flight-shaped
one with probability ``trajectory_mask_prob``) whose keep rate follows the masking-ratio
curriculum (linear from 0.8 to 0.98 over the epochs, so from 20 % to 2 % of the cells),
and a block-wise geometric mask. The loss is the heteroscedastic NLL over valid cells.
After training, η (the weight of the aleatoric variance in U) is calibrated on the
validation scenes (the Gaussian intervals of U covering the errors at every level) and
stored with the weights; :func:`recalibrate` fits it again for a trained model.

Checkpoints are written atomically after every epoch; ``resume=True`` continues from the
last one. ``log.csv`` gets one row per epoch, and ``tensorboard/`` the same curves
(:func:`~uram_sim.training_log.write_training_log`).
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from uram_sim.city.cityfile import load_city
from uram_sim.city.cuboids import cuboid_city
from uram_sim.city.raster import rasterize_city
from uram_sim.fileio import atomic_write_text
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import grid_from_doc, load_shard, normalize_gain_db, valid_cells
from uram_sim.radio.scanner import ScannerConfig
from uram_sim.recon.belief import HEIGHT_SCALE_M, calibration_error, interval_coverage
from uram_sim.recon.free_space import FreeSpaceConfig
from uram_sim.recon.masks import (
    block_geometry_mask,
    iid_radio_mask,
    log_uniform,
    scanner_readings,
    trajectory_radio_mask,
)
from uram_sim.recon.storage import load_training_checkpoint, save_torch, training_checkpoint
from uram_sim.recon.unet import BayesianUNet, UNetConfig, gaussian_nll
from uram_sim.training_log import write_training_log

# validation and η use the offline benchmark's headline settings (``../shared/BENCHMARK.md``)
VALIDATION_KEEP = 0.02
VALIDATION_FLIGHT_KM = 1.0


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``uram-sim train recon`` (the paper's Table of training hyperparameters as defaults).

    Attributes:
        dataset: Dataset name or folder.
        out_dir: Where the agent goes (``model.pt``, ``checkpoint.pt``, ``log.csv``, ``tensorboard/``,
            ``train_config.json``).
        epochs: Training epochs.
        batch_size: Maps per minibatch.
        learning_rate: Adam's initial step; cosine annealing to 0.
        mask_ratio: Masking-ratio curriculum, linear from the first to the second value.
        trajectory_mask_prob: Share of minibatch maps with a flight-shaped radio mask.
        trajectory_keep_min: A flight-shaped mask observes a share of the valid cells drawn
            log-uniformly between this and the curriculum's keep rate, so the network also sees
            the short, local flights a closed-loop episode starts with (and is unsure far from them).
        iid_keep_min: With a value, an i.i.d. mask likewise observes a share drawn
            log-uniformly between this and the curriculum's keep rate; ``None`` (the default, and
            the paper's) observes the curriculum's rate. With ``trajectory_mask_prob=0`` and the
            same value as ``trajectory_keep_min``, a run trains on the mix's sampling densities
            without its flight shapes: without it, an i.i.d.-only run never sees fewer than the
            curriculum's last 2 % and failed on 1 km flights (0.289 RMSE against 0.092).
        geometry_patch: Side of the geometric mask's patches [cells].
        geometry_keep: Range of p_g, the keep probability of a patch.
        input_noise_db: Gaussian noise on observed radio values, as the scanner adds [dB].
        floor_share: Share of the minibatch maps whose observed values are censored at
            ``floor_gain_db``, as the scanner reports every reading below its sensitivity at
            the floor. A closed-loop episode's samples always are; the offline benchmark's are
            with ``--floor-db``. 0 trains as before session 9 (uncensored).
        floor_gain_db: The scanner's floor in path gain [dB]: its sensitivity (−120 dBm,
            :class:`uram_sim.radio.scanner.ScannerConfig`) at the datasets' 0 dBm transmit power.
        nll_beta: β of the β-NLL (0: the paper's plain heteroscedastic NLL); see ``gaussian_nll``.
        augment: Rotate (by multiples of 90°) and mirror each training map at random; the
            physics does not change under these symmetries of the square scene.
        val_fraction: Share of the training scenes held out for validation and η.
        train_scenes: Train on this many of the scenes left after the hold-out, drawn by the
            seed (``None``: all of them). For data-scaling studies: the validation scenes
            stay the same whatever the count.
        unet: Architecture.
        eval_samples: MC-dropout passes S at inference.
        threads: Torch CPU threads.
        seed: Seed of the split, the masks and the initialisation.
    """

    dataset: str = "uram-150"
    out_dir: str = "agents/bayes_unet"
    epochs: int = 150
    batch_size: int = 64
    learning_rate: float = 1e-3
    mask_ratio: tuple[float, float] = (0.8, 0.98)
    trajectory_mask_prob: float = 0.5
    trajectory_keep_min: float = 0.002
    iid_keep_min: float | None = None
    geometry_patch: int = 5
    geometry_keep: tuple[float, float] = (0.0, 1.0)
    input_noise_db: float = 2.0
    floor_share: float = 0.5
    floor_gain_db: float = ScannerConfig().sensitivity_dbm  # at 0 dBm transmit power
    nll_beta: float = 0.5
    augment: bool = True
    val_fraction: float = 0.1
    train_scenes: int | None = None
    unet: UNetConfig = field(default_factory=UNetConfig)
    eval_samples: int = 10
    threads: int = 2
    seed: int = 0


@dataclass
class MapSet:
    """Training maps in memory: targets and valid cells ``(N, L, H, W)``, heights ``(N, H, W)``,
    and each map's transmitter ``(N, 3)`` [m] in the map's frame (the grid's south-west corner
    at the ground is the origin; networks never see it, diagnostics do).

    ``extra`` ``(N, C, H, W)``, if set, are channels :func:`make_inputs` appends to each map's
    network input (under the map's symmetry), for a UNet with ``extra_inputs = C``.
    """

    target: np.ndarray
    valid: np.ndarray
    height: np.ndarray
    scene: list[str]
    transmitter_m: np.ndarray
    extra: np.ndarray | None = None


def load_maps(
    dataset: str, splits: tuple[str, ...] = ("train",), scenes: list[str] | None = None
) -> tuple[MapSet, Any]:
    """Every built field of the given splits, normalised, with the scene's height map."""
    folder = dataset_dir(dataset)
    manifest = load_manifest(folder)
    grid = grid_from_doc(manifest["grid"])
    targets, valids, heights, ids, txs = [], [], [], [], []
    origin = np.array([*grid.origin_m, 0.0])
    for s in manifest["scenes"]:
        if s["split"] not in splits or not s.get("sha256") or (scenes is not None and s["id"] not in scenes):
            continue
        city = load_city(folder / s["city"])
        height = rasterize_city(cuboid_city(city).boxes, grid).height_m
        valid = valid_cells(city, grid)
        fields = load_shard(folder / s["shard"], s["sha256"])
        for t in range(fields.num_tx):
            targets.append(normalize_gain_db(fields.gain_db[t]).astype(np.float32))
            valids.append(valid)
            heights.append(height)
            ids.append(s["id"])
            txs.append(fields.tx_positions_m[t] - origin)
    if not targets:
        raise ValueError(f"dataset {dataset!r} has no built fields in {splits}; build it with `uram-sim dataset build`")
    return MapSet(np.stack(targets), np.stack(valids), np.stack(heights), ids, np.stack(txs)), grid


def _symmetry(a: np.ndarray, k: int, flip: bool) -> np.ndarray:
    """``a`` (…, H, W) rotated by ``k`` quarter turns and mirrored left-right if ``flip``."""
    a = np.rot90(a, k, axes=(-2, -1))
    return np.ascontiguousarray(a[..., ::-1] if flip else a)


def make_inputs(
    maps: MapSet,
    idx: np.ndarray,
    keep: float,
    cfg: TrainConfig,
    grid: Any,
    rng: np.random.Generator,
    augment: bool = False,
    flight_km: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A minibatch: network inputs, targets and valid masks for the maps ``idx`` (each under a
    random symmetry of the square when ``augment``). With ``flight_km``, flight-shaped masks
    are flights of that length (as in the offline benchmark) instead of the training draw."""
    n_layers = maps.target.shape[1]
    xs, targets, valids = [], [], []
    for i in idx:
        target, valid, height = maps.target[i], maps.valid[i], maps.height[i]
        extra = maps.extra[i] if maps.extra is not None else np.zeros((0, *height.shape), np.float32)
        if augment:
            k, flip = int(rng.integers(4)), bool(rng.integers(2))
            target, valid, height, extra = (_symmetry(a, k, flip) for a in (target, valid, height, extra))
        if rng.random() >= cfg.trajectory_mask_prob:
            share = keep if cfg.iid_keep_min is None else log_uniform(min(cfg.iid_keep_min, keep), keep, rng)
            radio_mask = iid_radio_mask(valid, share, rng)
        elif flight_km is not None:
            radio_mask = trajectory_radio_mask(valid, grid, 1.0, rng, max_length_m=1000.0 * flight_km)
        else:
            share = log_uniform(min(cfg.trajectory_keep_min, keep), keep, rng)
            radio_mask = trajectory_radio_mask(valid, grid, share, rng)
        censored = cfg.floor_share > 0 and rng.random() < cfg.floor_share
        readings = scanner_readings(target, cfg.input_noise_db, rng, cfg.floor_gain_db if censored else None)
        radio = np.where(radio_mask, readings, 0.0)
        geo = block_geometry_mask(grid.shape, cfg.geometry_patch, rng.uniform(*cfg.geometry_keep), rng)
        xs.append(
            np.concatenate(
                [radio, radio_mask, (np.where(geo, height, 0) / HEIGHT_SCALE_M)[None], geo[None], extra]
            ).astype(np.float32)
        )
        targets.append(target)
        valids.append(valid)
    x = torch.from_numpy(np.stack(xs))
    assert x.shape[1] == 2 * n_layers + 2 + (0 if maps.extra is None else maps.extra.shape[1])
    return x, torch.from_numpy(np.stack(targets)), torch.from_numpy(np.stack(valids).astype(np.float32))


def curriculum_keep(mask_ratio: tuple[float, float], epoch: int, epochs: int) -> float:
    """Share of the cells observed at ``epoch`` (0-based) of ``epochs``: the masking ratio
    rises linearly from ``mask_ratio[0]`` to ``mask_ratio[1]`` (paper Algorithm 1)."""
    return 1.0 - (mask_ratio[0] + (mask_ratio[1] - mask_ratio[0]) * epoch / max(1, epochs - 1))


def _draw_scenes(scenes: list[str], count: int, seed: int) -> set[str]:
    """``count`` of the distinct scene ids, drawn by ``seed``."""
    return set(np.random.default_rng(seed).permutation(sorted(set(scenes)))[:count].tolist())


def _in(maps: MapSet, scenes: set[str]) -> np.ndarray:
    return np.array([s in scenes for s in maps.scene])


def split_validation(maps: MapSet, fraction: float, seed: int) -> tuple[MapSet, MapSet]:
    """Training and validation maps, split by scene (a share ``fraction`` of the scenes held out)."""
    unique = len(set(maps.scene))
    n_val = max(1, round(fraction * unique)) if unique > 1 and fraction > 0 else 0
    is_val = _in(maps, _draw_scenes(maps.scene, n_val, seed))
    train, val = _subset(maps, ~is_val), _subset(maps, is_val)
    if len(train.target) == 0:
        raise ValueError(f"no training maps left after holding out {fraction:.0%} of the scenes; lower val_fraction")
    return train, val


def keep_scenes(maps: MapSet, count: int, seed: int) -> MapSet:
    """The maps of ``count`` of the scenes, drawn by ``seed``."""
    unique = len(set(maps.scene))
    if not 1 <= count <= unique:
        raise ValueError(f"train_scenes={count}: pick between 1 and the {unique} training scenes there are")
    return _subset(maps, _in(maps, _draw_scenes(maps.scene, count, seed)))


def _subset(maps: MapSet, keep: np.ndarray) -> MapSet:
    return MapSet(
        maps.target[keep],
        maps.valid[keep],
        maps.height[keep],
        [s for s, k in zip(maps.scene, keep, strict=True) if k],
        maps.transmitter_m[keep],
        None if maps.extra is None else maps.extra[keep],
    )


ETA_GRID = np.exp(np.linspace(math.log(1e-3), math.log(100), 121))


def fit_eta(err2: np.ndarray, epistemic: np.ndarray, aleatoric: np.ndarray) -> float:
    """η for ``U = epistemic + η·aleatoric``: the value on :data:`ETA_GRID` whose Gaussian
    intervals mean ± z·√U best cover the squared errors ``err2`` at every level (the lowest
    :func:`calibration_error`).

    Not the NLL's optimum: the errors have heavier tails than a Gaussian, so the η that
    minimises the NLL widens the central intervals past their level (on the validation scenes
    of the session-9 UNet, its 90 % interval covered 92.4 % and the calibration error was
    0.058; at this criterion's η, 87.3 % and 0.007).
    """
    errors = [calibration_error(np.sqrt(err2 / (epistemic + eta * aleatoric))) for eta in ETA_GRID]
    return float(ETA_GRID[int(np.argmin(errors))])


@torch.no_grad()
def calibrate_eta(
    model: BayesianUNet, maps: MapSet, cfg: TrainConfig, grid: Any, keep: float = VALIDATION_KEEP, seed: int = 1
) -> tuple[float, dict[str, float]]:
    """η fitted (:func:`fit_eta`) on validation errors (the validation settings: half the maps
    at ``keep`` i.i.d., half through a 1 km flight), with the resulting statistics."""
    rng = np.random.default_rng(seed)
    errs, epi, ale = [], [], []
    headline = with_validation_masks(cfg)
    for i in range(len(maps.target)):
        x, target, valid = make_inputs(maps, np.array([i]), keep, headline, grid, rng, flight_km=VALIDATION_FLIGHT_KM)
        mean, e, a = model.predict(x[0], cfg.eval_samples)
        v = valid[0].bool()
        errs.append(((mean - target[0]) ** 2)[v].numpy())
        epi.append(e[v].numpy())
        ale.append(a[v].numpy())
    err2, epi_v, ale_v = np.concatenate(errs), np.concatenate(epi), np.concatenate(ale)
    eta = fit_eta(err2, epi_v, ale_v)
    z = np.sqrt(err2 / (epi_v + eta * ale_v))
    stats = {
        "eta": eta,
        "val_rmse": float(np.sqrt(err2.mean())),
        "coverage90": interval_coverage(z, 0.9),
        "coverage50": interval_coverage(z, 0.5),
        "ece": calibration_error(z),
    }
    return eta, stats


def recalibrate(model_path: str | Path, threads: int = 2) -> dict[str, Any]:
    """Fit η of a trained ``model.pt`` again on its validation scenes (the training config
    stored with it fixes the dataset, split, masks and seed) and rewrite it in place,
    atomically; the weights are untouched. Returns the new statistics."""
    from uram_sim.recon.bayes_unet import load_model

    torch.set_num_threads(threads)
    model, record = load_model(model_path)
    if "train_config" not in record:
        raise ValueError(f"{model_path}: no training config stored with the weights; train it again to calibrate it")
    cfg = train_config_from_doc(record["train_config"])
    maps, grid = load_maps(cfg.dataset)
    train, val = split_validation(maps, cfg.val_fraction, cfg.seed)
    eta, stats = calibrate_eta(model, val if len(val.target) else train, cfg, grid)
    kept = {k: v for k, v in record.get("stats", {}).items() if k not in stats}
    save_model(model, Path(model_path), eta, cfg, stats | kept)
    return stats | kept


def train_bayes_unet(
    cfg: TrainConfig, resume: bool = True, progress: bool = True, maps: tuple[MapSet, Any] | None = None
) -> dict[str, Any]:
    """Train (or continue training) the Bayesian UNet; returns the final statistics.

    ``maps``: the training maps and grid, if not the dataset's training split as
    :func:`load_maps` gives it (diagnostics that add ``extra`` channels pass their own)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    maps, grid = maps if maps is not None else load_maps(cfg.dataset)
    if maps.target.shape[1] != cfg.unet.layers:
        raise ValueError(f"the dataset has {maps.target.shape[1]} layers, UNetConfig.layers is {cfg.unet.layers}")
    extra = 0 if maps.extra is None else maps.extra.shape[1]
    if extra != cfg.unet.extra_inputs:
        raise ValueError(f"the maps carry {extra} extra channels, UNetConfig.extra_inputs is {cfg.unet.extra_inputs}")
    cfg = with_dataset_geometry(cfg, grid)
    train, val = split_validation(maps, cfg.val_fraction, cfg.seed)
    if cfg.train_scenes is not None:
        train = keep_scenes(train, cfg.train_scenes, cfg.seed)
    model = BayesianUNet(cfg.unet).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    steps_per_epoch = max(1, math.ceil(len(train.target) / cfg.batch_size))
    total_steps = cfg.epochs * steps_per_epoch
    start_epoch, rng = 0, np.random.default_rng(cfg.seed)
    ckpt_path = out / "checkpoint.pt"
    settings = _resume_settings(cfg, len(maps.target))
    if resume and ckpt_path.is_file():
        ckpt = load_training_checkpoint(ckpt_path, settings)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch, rng = ckpt["epoch"], ckpt["rng"]
    atomic_write_text(out / "train_config.json", json.dumps(_config_doc(cfg), indent=1) + "\n")
    log_path = out / "log.csv"
    rows = _read_log(log_path)[:start_epoch]
    t_start = time.perf_counter()
    for epoch in tqdm(
        range(start_epoch, cfg.epochs), desc="train recon", disable=not progress, initial=start_epoch, total=cfg.epochs
    ):
        keep = curriculum_keep(cfg.mask_ratio, epoch, cfg.epochs)
        model.train()
        order = rng.permutation(len(train.target))
        losses = []
        for b in range(steps_per_epoch):
            # cosine annealing from the global step, so a resumed run continues the same schedule
            step = epoch * steps_per_epoch + b
            for group in opt.param_groups:
                group["lr"] = 0.5 * cfg.learning_rate * (1 + math.cos(math.pi * step / total_steps))
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            x, target, valid = make_inputs(train, idx, keep, cfg, grid, rng, augment=cfg.augment)
            mean, logvar = model(x.contiguous(memory_format=torch.channels_last))
            loss = gaussian_nll(mean, logvar, target, valid, beta=cfg.nll_beta)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        row = {
            "epoch": epoch + 1,
            "keep": round(keep, 4),
            "train_nll": float(np.mean(losses)),
            "lr": opt.param_groups[0]["lr"],
            "seconds": round(time.perf_counter() - t_start, 1),
        }
        if len(val.target):
            row |= _validate(model, val, cfg, grid)
        rows.append(row)
        write_training_log(out, rows)
        save_torch(
            training_checkpoint(
                settings,
                model=model.state_dict(),
                optimizer=opt.state_dict(),
                epoch=epoch + 1,
                rng=rng,
            ),
            ckpt_path,
        )
    eta, stats = calibrate_eta(model, val if len(val.target) else train, cfg, grid)
    save_model(
        model,
        out / "model.pt",
        eta,
        cfg,
        stats | {"train_maps": len(train.target), "val_maps": len(val.target), "epochs": cfg.epochs},
    )
    return stats


def with_dataset_geometry(cfg: TrainConfig, grid: Any) -> TrainConfig:
    """``cfg`` with the free-space prior (if any) set to the dataset's cells, layers and carrier."""
    prior = cfg.unet.free_space
    if prior is None:
        return cfg
    return replace(cfg, unet=replace(cfg.unet, free_space=free_space_for_dataset(prior, cfg.dataset, grid)))


def free_space_for_dataset(prior: FreeSpaceConfig, dataset: str, grid: Any) -> FreeSpaceConfig:
    """``prior`` at the dataset's cells, layers and carrier."""
    frequency = load_manifest(dataset_dir(dataset))["config"]["radio"]["frequency_hz"]
    return replace(
        prior,
        cell_m=float(grid.cell_m),
        layer_heights_m=tuple(map(float, grid.layer_heights_m)),
        frequency_hz=float(frequency),
    )


def validation_inputs(val: MapSet, cfg: TrainConfig, grid: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The validation minibatch at the offline benchmark's headline settings, whatever the
    curriculum's rate: half the maps at 2 % i.i.d., half through a 1 km flight, with the
    same masks every epoch (a fixed seed)."""
    rng = np.random.default_rng(12345)
    idx = np.arange(len(val.target))
    return make_inputs(val, idx, VALIDATION_KEEP, with_validation_masks(cfg), grid, rng, flight_km=VALIDATION_FLIGHT_KM)


def with_validation_masks(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with the validation's mask mix, whatever the training's: half i.i.d. at the
    given rate, half flights. Before, a run with ``trajectory_mask_prob=0`` was validated, and
    its η fitted, on i.i.d. masks alone."""
    return replace(cfg, trajectory_mask_prob=0.5, iid_keep_min=None)


def masked_rmse(mean: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """RMSE over the valid cells."""
    return float((((mean - target) ** 2 * valid).sum() / valid.sum()).sqrt())


@torch.no_grad()
def _validate(model: BayesianUNet, val: MapSet, cfg: TrainConfig, grid: Any) -> dict[str, float]:
    model.eval()
    x, target, valid = validation_inputs(val, cfg, grid)
    mean, logvar = model(x)
    return {"val_nll": float(gaussian_nll(mean, logvar, target, valid)), "val_rmse": masked_rmse(mean, target, valid)}


def _config_doc(cfg: TrainConfig) -> dict[str, Any]:
    return asdict(cfg)


def _resume_settings(cfg: TrainConfig, maps: int) -> dict[str, Any]:
    """What a checkpoint may only be resumed under: every setting that shapes the run, and the
    number of maps, which changes the split when a dataset grows. Not where it is written, on
    how many threads, or for how many epochs: more epochs extend a finished run (its cosine
    schedule and curriculum stretched from the checkpoint's step on)."""
    ignored = ("out_dir", "threads", "epochs")
    return {k: v for k, v in _config_doc(cfg).items() if k not in ignored} | {"maps": maps}


def train_config_from_doc(doc: dict[str, Any]) -> TrainConfig:
    """The :class:`TrainConfig` a ``train_config.json`` (or a model's stored copy) describes;
    settings added since it was written take their defaults, except ``floor_share``: a
    config without it was trained uncensored."""
    fields = {
        k: tuple(v) if isinstance(v, list) else v
        for k, v in doc.items()
        if k in TrainConfig.__dataclass_fields__ and k != "unet"
    }
    return TrainConfig(**({"floor_share": 0.0} | fields), unet=UNetConfig.from_doc(doc["unet"]))


def _read_log(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [dict(r) for r in csv.DictReader(f)]


def save_model(model: BayesianUNet, path: Path, eta: float, cfg: TrainConfig, stats: dict[str, Any]) -> None:
    """Weights, architecture, η and the training statistics in one file (atomically)."""
    save_torch(
        {
            "state_dict": model.state_dict(),
            "unet": asdict(cfg.unet),
            "eta": eta,
            "samples": cfg.eval_samples,
            "stats": stats,
            "train_config": _config_doc(cfg),
        },
        path,
    )
