"""The free-space prior: Friis gain, line of sight through a height map, locating a transmitter."""

import math

import numpy as np
import pytest
import torch

from uram_sim.radio.field import normalize_gain_db
from uram_sim.recon import make_reconstructor
from uram_sim.recon.free_space import (
    FreeSpaceConfig,
    free_space_gain_db,
    free_space_maps,
    knife_edge_loss_db,
    line_of_sight,
    locate_transmitter,
)
from uram_sim.recon.train import TrainConfig, load_maps, train_bayes_unet
from uram_sim.recon.unet import UNetConfig

CFG = FreeSpaceConfig()  # 4 m cells, layers at 10–40 m, 2.4 GHz


def test_free_space_gain_is_friis():
    # 2.4 GHz: λ = 0.1249 m, so 100 m cost 20·log10(4π·100/λ) = 80.05 dB
    gain = free_space_gain_db(torch.tensor([100.0, 200.0, 0.2]), 2.4e9)
    assert gain[0].item() == pytest.approx(-80.05, abs=0.01)
    assert (gain[0] - gain[1]).item() == pytest.approx(20 * math.log10(2), abs=1e-4)
    assert gain[2].item() == pytest.approx(free_space_gain_db(torch.tensor(1.0), 2.4e9).item())  # 1 m floor


def test_line_of_sight_stops_at_a_building_between():
    height = torch.zeros(50, 50)
    height[:, 24:26] = 30.0  # a 30 m wall across the map at x = 96–104 m
    source = torch.tensor([[40.0, 100.0, 5.0]])
    points = torch.tensor([[160.0, 100.0, 10.0], [160.0, 100.0, 80.0], [60.0, 20.0, 10.0]])
    assert line_of_sight(height, source, points, CFG)[0].tolist() == [False, True, True]
    maps = free_space_maps(source[0], height, (4, 50, 50), CFG)
    assert maps.visible[:, :, :20].all() and not maps.visible[:, :, 30:].any()  # every layer is below the wall
    assert (maps.knife_edge_db[:, :, :20] == 0).all()
    # behind the wall the edge costs more the deeper the cell sits in its shadow: more at
    # 10 m than at 20 m, and beyond the 6 dB of a grazing edge
    behind = maps.knife_edge_db[:, 25, 40]
    assert behind[0] > behind[1] > 6.0


def test_knife_edge_loss_follows_itu_r_p526():
    loss = knife_edge_loss_db(torch.tensor([-1.0, 0.0, 1.0, 2.4]))
    assert loss[0] == 0 and loss[1].item() == pytest.approx(6.0, abs=0.1)
    assert loss[2].item() == pytest.approx(13.9, abs=0.2) and loss[3].item() == pytest.approx(
        13 + 20 * math.log10(2.4), abs=0.3
    )  # its large-ν asymptote


def _normalised(maps):
    return torch.from_numpy(normalize_gain_db(maps.gain_db.numpy()))


def _free_space_observation(tx, height, keep, noise_db, seed):
    shape = (4, 50, 50)
    truth = _normalised(free_space_maps(torch.tensor(tx), height, shape, CFG))
    rng = np.random.default_rng(seed)
    mask = torch.from_numpy(rng.random(shape) < keep)
    noisy = truth + torch.from_numpy(rng.normal(0, noise_db / 150.0, shape)).float()
    return truth, torch.where(mask, noisy.clamp(0, 1), 0.0), mask


@pytest.mark.parametrize("tx", [(83.0, 117.0, 4.0), (150.0, 30.0, 33.0)])
def test_a_transmitter_is_located_from_noisy_free_space_samples(tx):
    height = torch.zeros(50, 50)
    truth, radio, mask = _free_space_observation(tx, height, keep=0.02, noise_db=2.0, seed=1)
    estimate = locate_transmitter(radio, mask, height, CFG)
    assert float((estimate - torch.tensor(tx)).norm()) < 6.0
    prior = _normalised(free_space_maps(estimate, height, (4, 50, 50), CFG))
    assert float((prior - truth).square().mean().sqrt()) < 0.01  # 1.5 dB


def test_shadowed_samples_do_not_pull_the_estimate_when_the_height_map_explains_them():
    height = torch.zeros(50, 50)
    height[10:40, 20:23] = 45.0  # a tall slab east of the transmitter
    tx = (60.0, 100.0, 5.0)
    _, radio, mask = _free_space_observation(tx, height, keep=0.03, noise_db=2.0, seed=2)
    visible = free_space_maps(torch.tensor(tx), height, (4, 50, 50), CFG).visible
    shadowed = torch.where(visible > 0, radio, (radio - 25.0 / 150.0).clamp_min(0.0)) * mask  # 25 dB more loss
    estimate = locate_transmitter(shadowed, mask, height, CFG)
    assert float((estimate - torch.tensor(tx)).norm()) < 8.0


def test_no_samples_give_the_map_centre():
    estimate = locate_transmitter(torch.zeros(4, 50, 50), torch.zeros(4, 50, 50), torch.zeros(50, 50), CFG)
    assert estimate.tolist() == [100.0, 100.0, 10.0]


def test_a_unet_with_the_prior_trains_on_the_dataset_grid_and_loads_by_spec(tmp_path):
    cfg = TrainConfig(
        dataset="fixture",
        out_dir=str(tmp_path / "agent"),
        epochs=1,
        batch_size=4,
        unet=UNetConfig(layers=2, width=8, free_space=FreeSpaceConfig()),
        val_fraction=0.5,
    )
    train_bayes_unet(cfg, progress=False)
    rec = make_reconstructor(f"bayes_unet@{tmp_path / 'agent' / 'model.pt'}", samples=2)
    prior = rec.model.config.free_space
    assert prior.cell_m == 8.0 and prior.layer_heights_m == (10.0, 30.0)  # the fixture's grid, not the defaults
    maps = load_maps("fixture", splits=("eval",))[0]
    x = torch.zeros(6, 25, 25)
    x[:2] = torch.from_numpy(maps.target[0]) * torch.from_numpy(maps.valid[0])
    x[2:4] = torch.from_numpy(maps.valid[0]).float()
    mean, epistemic, aleatoric = rec.model.predict(x, 2)
    assert mean.shape == (2, 25, 25) and torch.isfinite(epistemic).all() and (aleatoric > 0).all()


def test_the_transmitter_of_a_real_field_is_located_and_its_line_of_sight_matches():
    maps, grid = load_maps("uram-150", splits=("eval",), scenes=["s002"])
    cfg = FreeSpaceConfig(cell_m=grid.cell_m, layer_heights_m=tuple(grid.layer_heights_m))
    rng = np.random.default_rng(0)
    errors, agreement = [], []
    for target, valid, height, tx in zip(maps.target, maps.valid, maps.height, maps.transmitter_m, strict=True):
        mask = valid & (rng.random(valid.shape) < 0.05)
        noisy = np.clip(target + rng.normal(0, 2 / 150, target.shape), 0, 1)
        h = torch.from_numpy(height)
        estimate = locate_transmitter(
            torch.from_numpy(np.where(mask, noisy, 0)).float(), torch.from_numpy(mask), h, cfg
        )
        errors.append(float(np.linalg.norm(estimate.numpy() - tx)))
        seen = free_space_maps(estimate, h, target.shape, cfg).visible.numpy() > 0
        truly = free_space_maps(torch.tensor(tx, dtype=torch.float32), h, target.shape, cfg).visible.numpy() > 0
        agreement.append((seen == truly)[valid].mean())
    # most positions are found, and one off along a street still sees the same cells; a
    # position on the wrong side of a block is the failure the network has to overrule
    assert len(errors) == 5 and np.median(errors) < 15.0 and np.median(agreement) > 0.9
