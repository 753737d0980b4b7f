"""Stage I: observations, beliefs, the registry, the baselines and the Bayesian UNet."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import load_script

from uram_sim.city import GridSpec
from uram_sim.recon import Belief, Observation, available_reconstructors, make_reconstructor, register_reconstructor
from uram_sim.recon.belief import calibration_error
from uram_sim.recon.masks import block_geometry_mask, iid_radio_mask, scanner_readings, trajectory_radio_mask
from uram_sim.recon.train import (
    TrainConfig,
    fit_eta,
    keep_scenes,
    load_maps,
    recalibrate,
    train_bayes_unet,
    train_config_from_doc,
)
from uram_sim.recon.unet import (
    SCHEDULE_TRIALS,
    BayesianUNet,
    PassGroups,
    ScheduleTimer,
    SparseFill,
    UNetConfig,
    _dropout,
    gaussian_nll,
)

GRID = GridSpec(cell_m=8.0, shape=(25, 25), layer_heights_m=(10.0, 30.0))


@pytest.fixture(scope="module")
def fixture_maps():
    return load_maps("fixture", splits=("train", "rl", "eval"))[0]


def _observation(target, valid, keep, seed=0):
    rng = np.random.default_rng(seed)
    mask = iid_radio_mask(valid, keep, rng)
    return Observation(
        GRID,
        np.where(mask, target, 0).astype(np.float32),
        mask.astype(np.int32),
        np.zeros(GRID.shape, np.float32),
        np.zeros(GRID.shape, bool),
    )


def test_masks_keep_what_they_say():
    rng = np.random.default_rng(0)
    valid = np.ones((2, 25, 25), bool)
    valid[:, :5, :5] = False
    m = iid_radio_mask(valid, 0.1, rng)
    assert not m[~valid].any() and m.mean() == pytest.approx(0.1 * valid.mean(), abs=0.02)
    t = trajectory_radio_mask(valid, GRID, 0.05, rng)
    assert t.sum() >= 0.05 * valid.sum() and not t[~valid].any()
    g = block_geometry_mask((25, 25), 5, 0.5, rng)
    blocks = g.reshape(5, 5, 5, 5).transpose(0, 2, 1, 3).reshape(25, 25)
    assert set(np.unique(blocks.mean(axis=1))) <= {0.0, 1.0}  # whole patches


def test_flight_legs_are_the_flight_a_trajectory_mask_observes():
    from uram_sim.recon.masks import flight_legs

    valid = np.ones((2, 25, 25), bool)
    valid[:, :5, :5] = False
    legs = list(flight_legs(valid, GRID, np.random.default_rng(3), max_length_m=300.0))
    cells = np.concatenate(legs)
    assert valid[tuple(cells.T)].all()
    # samples a metre apart: consecutive cells of a leg are neighbours or the same cell
    for leg in legs:
        assert (np.abs(np.diff(leg[:, 1:], axis=0)) <= 1).all()
    flown = np.zeros(valid.shape, bool)
    flown[tuple(cells.T)] = True
    mask = trajectory_radio_mask(valid, GRID, 1.0, np.random.default_rng(3), max_length_m=300.0)
    assert np.array_equal(mask, flown)


def test_a_flight_is_exactly_its_length_and_keeps_clear_of_the_buildings():
    from uram_sim.recon.masks import flight_path

    height = np.zeros(GRID.shape)
    height[5:20, 5:20] = 25.0  # a block over most of the scene, below the top layer (30 m)
    for height_m in (None, height):
        legs = list(flight_path(GRID, np.random.default_rng(5), max_length_m=1000.0, height_m=height_m))
        flown = sum(float(np.linalg.norm(leg[-1] - leg[0])) for leg in legs)
        assert flown == pytest.approx(1000.0)  # the last leg is cut at the length
        pts = np.concatenate(legs)
        assert np.linalg.norm(np.diff(legs[0], axis=0), axis=1).max() <= 1.0 + 1e-9  # 10 Hz at 10 m/s
        row, col = (np.clip((pts[:, k] / GRID.cell_m).astype(int), 0, 24) for k in (1, 0))
        over_block = pts[:, 2] < height[row, col] + 2.0
        if height_m is None:
            assert over_block.any()  # a flight that ignores the buildings flies through them
        else:
            assert not over_block.any()
    with pytest.raises(ValueError, match="no start clear of the buildings"):
        next(flight_path(GRID, np.random.default_rng(0), height_m=np.full(GRID.shape, 40.0)))


def test_scanner_readings_are_noisy_and_censored_at_the_floor_as_the_scanner_reports_them(fixture_maps):
    from uram_sim.radio.field import RadioField
    from uram_sim.radio.scanner import ScannerConfig, SpectrumScanner
    from uram_sim.recon.train import make_inputs

    truth = np.linspace(0, 1, 2 * 30 * 30).reshape(2, 30, 30)
    plain = scanner_readings(truth, 2.0, np.random.default_rng(0))
    floored = scanner_readings(truth, 2.0, np.random.default_rng(0), floor_gain_db=-120.0)
    assert np.std(plain - truth) == pytest.approx(2.0 / 150, rel=0.1) and plain.min() >= 0
    assert floored.min() == pytest.approx(0.2)  # −120 dB of path gain, normalised
    assert np.array_equal(floored, np.maximum(plain, 0.2))  # the same noise: the floor draws nothing
    # the scanner's own floor, in path gain, is that value at the datasets' 0 dBm transmit power
    assert ScannerConfig().sensitivity_dbm == -120.0
    field_db = np.full((1, 4, 4), -140.0)
    grid = GridSpec(cell_m=10.0, shape=(4, 4), layer_heights_m=(10.0,))
    scan = SpectrumScanner(RadioField(field_db.astype(np.float32), grid, np.zeros(3)), ScannerConfig(noise_std_db=0))
    assert scan.sample(np.array([0.0, 1.0]), np.array([[15.0, 15.0, 10.0]] * 2)).gain_db.max() == -120.0
    # training censors the share of maps it is told to, and only those
    idx = np.repeat(np.arange(len(fixture_maps.target)), 4)
    layers = fixture_maps.target.shape[1]
    for share, expect in ((0.0, 0.0), (0.5, 0.5), (1.0, 1.0)):
        cfg = TrainConfig(dataset="fixture", floor_share=share, input_noise_db=0.0, trajectory_mask_prob=0.0)
        x, target, _ = make_inputs(fixture_maps, idx, 0.5, cfg, GRID, np.random.default_rng(0))
        radio, mask = x[:, :layers], x[:, layers : 2 * layers].bool()
        low = mask & (target < 0.19)
        censored = [bool((radio[i][low[i]] >= 0.2 - 1e-6).all()) for i in range(len(idx)) if low[i].any()]
        assert np.mean(censored) == pytest.approx(expect, abs=0.25)


def test_augmented_minibatches_keep_radio_targets_and_geometry_together(fixture_maps):
    from uram_sim.recon.train import make_inputs

    cfg = TrainConfig(
        dataset="fixture", input_noise_db=0.0, floor_share=0.0, geometry_keep=(1.0, 1.0), trajectory_mask_prob=0.0
    )
    idx = np.arange(len(fixture_maps.target))
    plain = make_inputs(fixture_maps, idx, 0.3, cfg, GRID, np.random.default_rng(0))
    turned = make_inputs(fixture_maps, idx, 0.3, cfg, GRID, np.random.default_rng(0), augment=True)
    layers = fixture_maps.target.shape[1]
    overlap = []
    for x, target, valid in (plain, turned):
        radio, mask = x[:, :layers], x[:, layers : 2 * layers].bool()
        assert torch.equal(radio[mask], target[mask]) and not mask[valid == 0].any()
        # how the height map lines up with the valid cells does not change under a symmetry
        built = x[:, 2 * layers] > 0
        overlap.append((built & (valid[:, 0] > 0)).sum(dim=(1, 2)).tolist())
    assert overlap[0] == overlap[1]
    assert not torch.equal(plain[1], turned[1])  # the symmetries were applied
    assert sorted(turned[1].flatten().tolist()) == pytest.approx(sorted(plain[1].flatten().tolist()))


def test_extra_channels_turn_with_their_map_and_train_a_unet_that_takes_them(tmp_path, fixture_maps):
    from uram_sim.recon.train import make_inputs

    # the targets themselves as the extra channels: under any symmetry they must still equal them
    maps = replace(fixture_maps, extra=fixture_maps.target * 2.0)
    cfg = TrainConfig(dataset="fixture", floor_share=0.0)
    idx = np.arange(len(maps.target))
    x, target, _ = make_inputs(maps, idx, 0.3, cfg, GRID, np.random.default_rng(0), augment=True)
    layers = maps.target.shape[1]
    assert x.shape[1] == 2 * layers + 2 + layers
    assert torch.equal(x[:, 2 * layers + 2 :], target * 2.0)
    assert not torch.equal(target, torch.from_numpy(maps.target))  # some maps were turned

    cfg = replace(cfg, out_dir=str(tmp_path / "agent"), epochs=1, batch_size=4, unet=UNetConfig(layers=2, width=8))
    with pytest.raises(ValueError, match="extra_inputs is 0"):
        train_bayes_unet(cfg, progress=False, maps=(maps, GRID))
    cfg = replace(cfg, unet=replace(cfg.unet, extra_inputs=layers))
    assert train_bayes_unet(cfg, progress=False, maps=(maps, GRID))["eta"] > 0
    with pytest.raises(ValueError, match="carry 0 extra channels"):
        train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "other")), progress=False)


def test_oracle_transmitter_prior_sees_from_the_true_transmitter_and_scores_cell_kinds(fixture_maps):
    oracle = load_script("recon_oracle_transmitter")
    cfg = oracle.prior_config("fixture", GRID)
    extra, visible = oracle.oracle_prior(fixture_maps, 0, cfg)
    layers = fixture_maps.target.shape[1]
    assert extra.shape == (3 * layers, *GRID.shape) and visible.shape == (layers, *GRID.shape)
    # the visible channel is the line of sight; where it is clear, a building's edge can at most
    # graze the path (J(0) = 6.0 dB, in 20 dB steps), and past the buildings it cuts it
    assert np.array_equal(extra[layers : 2 * layers] > 0, visible)
    assert extra[2 * layers :][visible].max() <= 6.03 / 20 < extra[2 * layers :][~visible].max()
    truth = np.array([[[0.5, 0.5, 0.0, 0.3]]])
    seen = np.array([[[True, False, False, False]]])
    rmse = oracle.cell_kind_rmse(truth + 0.1, truth, np.ones_like(seen), seen)
    assert rmse["rmse_los"] == pytest.approx(0.1) and rmse["share_shadow"] == pytest.approx(0.5)
    assert rmse["share_noray"] == pytest.approx(0.25)


def test_oracle_transmitter_exact_geometry_pools_a_finer_march_and_places_the_walls_within_cells(fixture_maps):
    oracle = load_script("recon_oracle_transmitter")
    cfg = oracle.prior_config("fixture", GRID)
    exact = oracle.ExactGeometry("fixture", [fixture_maps.scene[0]], GRID)
    assert exact.factor == 8 and exact.fine.shape == (200, 200)
    channels = oracle.extra_channels(fixture_maps, 0, cfg, exact)
    coarse, visible = oracle.oracle_prior(fixture_maps, 0, cfg)
    layers = fixture_maps.target.shape[1]
    assert channels.shape == (4 * layers, *GRID.shape)
    in_sight, inside = channels[layers : 2 * layers], channels[3 * layers :]
    # the same transmitter seen through finer walls: mostly the same cells in sight, but as a
    # share of each cell, and the walls cut cells into parts
    assert in_sight.min() >= 0 and in_sight.max() <= 1 and ((in_sight > 0) & (in_sight < 1)).any()
    assert ((in_sight > 0.5) == visible).mean() > 0.9
    gain_moved = np.abs(channels[:layers] - coarse[:layers])  # in 10 dB steps: the cell's mean against its centre's
    assert np.median(gain_moved) < 0.01 and gain_moved.max() < 0.25  # most near the transmitter
    assert ((inside > 0) & (inside < 1)).any()
    assert ((inside >= 0.5) == ~fixture_maps.valid[0]).mean() > 0.95  # a cell is valid where its centre is out


def test_kriging_residual_unet_starts_as_the_kriging_it_corrects(tmp_path, fixture_maps):
    from uram_sim.recon.baselines import GPHyperprior
    from uram_sim.recon.exact_gp import condition

    kriging = load_script("recon_kriging_residual")
    front = kriging.kriging_front("fixture")
    assert front.grid == GRID
    obs = _observation(fixture_maps.target[0], fixture_maps.valid[0], 0.05)
    radio, observed = torch.from_numpy(obs.radio), torch.from_numpy(obs.radio_observed)
    mean, var = (t[0] for t in front.posterior(radio[None], observed[None], variance=True))

    # the plain GP's conditioning, with its kernel at the hyperprior's medians written out here
    hp = GPHyperprior()
    scale = np.array(hp.lengthscale_m)
    pts, values, _ = obs.samples()
    cells = np.stack(np.meshgrid(*(np.arange(n) for n in obs.radio.shape), indexing="ij"), -1).reshape(-1, 3)
    xyz = np.column_stack([(cells[:, 2] + 0.5) * GRID.cell_m, (cells[:, 1] + 0.5) * GRID.cell_m])
    xyz = np.column_stack([xyz, np.array(GRID.layer_heights_m)[cells[:, 0]]])

    def kernel(a, b):
        r = np.sqrt(5) * np.linalg.norm((a[:, None] - b[None]) / scale, axis=-1)
        return hp.outputscale * (1 + r + r * r / 3) * np.exp(-r) + hp.mean_level_var

    k_train = torch.from_numpy(kernel(pts, pts) + hp.noise * np.eye(len(pts)))
    shift, latent = condition(
        k_train,
        torch.from_numpy(kernel(pts, xyz)),
        hp.outputscale + hp.mean_level_var,
        torch.from_numpy(values - hp.mean_level),
    )
    assert np.allclose(mean.numpy().ravel(), hp.mean_level + shift.numpy(), atol=1e-5)
    assert np.allclose(var.numpy().ravel(), latent.numpy(), atol=1e-5)
    batch = front.posterior(radio[None], observed[None])[0][0]
    assert torch.equal(batch, mean)
    # past max_points an evenly spaced subset is kriged: a sample outside it moves nothing
    few = replace(front, max_points=5)
    idx = torch.nonzero(observed.reshape(-1))[:, 0]
    unused = idx[1]  # linspace over 0 … n − 1 in 5 steps skips the second
    moved = radio.clone().reshape(-1)
    moved[unused] += 0.3
    moved = moved.reshape(radio.shape)
    assert torch.equal(few.posterior(moved[None], observed[None])[0], few.posterior(radio[None], observed[None])[0])

    # untrained, the network predicts the kriged map whatever its dropout draws
    net = kriging.KrigingResidualUNet(UNetConfig(layers=2, width=8), front)
    x = torch.from_numpy(obs.network_input())
    predicted, epistemic, _ = net.predict(x, samples=4)
    assert torch.allclose(predicted, batch.clamp(kriging.PRIOR_CLIP, 1 - kriging.PRIOR_CLIP), atol=1e-6)
    assert float(epistemic.max()) < 1e-10

    # the shipped trainer builds it while the substitution is open, and the shipped network after
    cfg = TrainConfig(
        dataset="fixture", out_dir=str(tmp_path / "agent"), epochs=1, batch_size=4, unet=UNetConfig(layers=2, width=8)
    )
    with kriging.trainer_builds(lambda config: kriging.KrigingResidualUNet(config, front)):
        assert train_bayes_unet(cfg, progress=False)["eta"] > 0
    from uram_sim.recon import train as trainer

    assert trainer.BayesianUNet is BayesianUNet
    loaded, record = kriging.load_kriging_unet(tmp_path / "agent" / "model.pt")
    assert record["unet"]["extra_inputs"] == 0 and loaded.config.extra_inputs == 2
    assert not torch.equal(loaded.mean_head.weight, torch.zeros_like(loaded.mean_head.weight))  # it trained


@pytest.mark.parametrize(
    "cfg",
    [
        TrainConfig(dataset="fixture", trajectory_mask_prob=1.0, trajectory_keep_min=0.01),
        TrainConfig(dataset="fixture", trajectory_mask_prob=0.0, iid_keep_min=0.01),
    ],
    ids=["flights", "iid"],
)
def test_sparse_masks_range_from_a_few_cells_to_the_curriculum_rate(fixture_maps, cfg):
    from uram_sim.recon.train import make_inputs

    idx = np.repeat(np.arange(len(fixture_maps.target)), 8)
    x, _, valid = make_inputs(fixture_maps, idx, 0.2, cfg, GRID, np.random.default_rng(0))
    layers = fixture_maps.target.shape[1]
    share = x[:, layers : 2 * layers].sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3))
    assert share.min() < 0.05 and share.max() > 0.1 and share.max() < 0.3


def test_validation_masks_do_not_follow_the_training_mix(fixture_maps):
    from uram_sim.recon.train import validation_inputs

    shipped = validation_inputs(fixture_maps, TrainConfig(dataset="fixture"), GRID)
    iid_only = validation_inputs(
        fixture_maps, TrainConfig(dataset="fixture", trajectory_mask_prob=0.0, iid_keep_min=0.002), GRID
    )
    for a, b in zip(shipped, iid_only, strict=True):
        assert torch.equal(a, b)


def test_iid_masks_keep_the_curriculum_rate_by_default(fixture_maps):
    from uram_sim.recon.train import make_inputs

    cfg = TrainConfig(dataset="fixture", trajectory_mask_prob=0.0)
    idx = np.repeat(np.arange(len(fixture_maps.target)), 4)
    x, _, valid = make_inputs(fixture_maps, idx, 0.2, cfg, GRID, np.random.default_rng(0))
    layers = fixture_maps.target.shape[1]
    share = x[:, layers : 2 * layers].sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3))
    assert share.min() > 0.15 and share.max() < 0.25


def test_beta_nll_rescales_the_mean_gradient_by_the_variance():
    from uram_sim.recon.unet import gaussian_nll

    target, valid = torch.zeros(1, 1, 1, 2), torch.ones(1, 1, 1, 2)
    logvar = torch.tensor([[[[0.0, math.log(4.0)]]]])
    for beta, expected in ((0.0, [1.0, 0.25]), (0.5, [1.0, 0.5]), (1.0, [1.0, 1.0])):
        mean = torch.ones(1, 1, 1, 2, requires_grad=True)
        gaussian_nll(mean, logvar, target, valid, beta=beta).backward()
        # d/dmean of the cell average: (mean − target) / σ² · σ^(2β) / cells
        assert mean.grad.flatten().tolist() == pytest.approx([e / 2 for e in expected])


def test_observation_network_input_and_belief():
    obs = Observation.from_gain_db(
        GRID, np.full((2, 25, 25), np.nan), np.zeros((2, 25, 25), int), np.full((25, 25), 12.0), np.ones((25, 25), bool)
    )
    x = obs.network_input()
    assert x.shape == (6, 25, 25) and x[4].max() == pytest.approx(0.12) and x[5].all()
    b = Belief(np.zeros((2, 3, 3)), np.ones((2, 3, 3)), np.full((2, 3, 3), 2.0), eta=0.5)
    assert np.allclose(b.uncertainty, 2.0) and b.total_uncertainty() == pytest.approx(36.0)
    assert np.allclose(b.mean_gain_db, -150.0)


def test_registry_lists_and_extends():
    assert {"idw", "gp", "bayes_unet"} <= set(available_reconstructors())

    @register_reconstructor("test-constant")
    class Constant:
        name = "test-constant"

        def reconstruct(self, obs):
            z = np.zeros(obs.radio.shape, np.float32)
            return Belief(z + 0.5, z, z)

    assert (
        make_reconstructor("test-constant")
        .reconstruct(_observation(np.zeros((2, 25, 25)), np.ones((2, 25, 25), bool), 0.1))
        .mean.mean()
        == 0.5
    )
    with pytest.raises(KeyError, match="no reconstructor named 'nope'"):
        make_reconstructor("nope")


@pytest.mark.parametrize("name", ["idw", "gp"])
def test_baselines_beat_the_prior_and_know_where_they_are_unsure(name, fixture_maps):
    rec = make_reconstructor(name)
    errs, prior_errs = [], []
    for i in range(len(fixture_maps.target)):
        target, valid = fixture_maps.target[i], fixture_maps.valid[i]
        belief = rec.reconstruct(_observation(target, valid, 0.05, seed=i))
        assert belief.mean.shape == target.shape and np.isfinite(belief.uncertainty).all()
        errs.append(np.sqrt(np.mean((belief.mean - target)[valid] ** 2)))
        prior_errs.append(np.sqrt(np.mean((target[valid] - target[valid].mean()) ** 2)))
        observed = _observation(target, valid, 0.05, seed=i).radio_observed
        assert belief.epistemic_var[observed].mean() < belief.epistemic_var[~observed & valid].mean()
    assert np.mean(errs) < np.mean(prior_errs)


@pytest.mark.parametrize("hyperprior", ["default", None])
def test_gp_belief_is_the_exact_posterior_of_its_fit(hyperprior, fixture_maps):
    """The GP's marginal-variance shortcut gives gpytorch's own predictive, with or without priors."""
    from uram_sim.recon.baselines import GP_INPUT_SCALE_M, GPHyperprior, GPReconstructor, cell_points, fit_gp

    prior = GPHyperprior() if hyperprior else None
    obs = _observation(fixture_maps.target[0], fixture_maps.valid[0], 0.04)
    belief = GPReconstructor(hyperprior=prior, fit_steps=20).reconstruct(obs)
    pts, values, _ = obs.samples()
    model = fit_gp(pts, values, prior, 20, 0.1)
    with torch.no_grad():
        post = model(torch.as_tensor(cell_points(obs) / GP_INPUT_SCALE_M, dtype=torch.float64))
    assert np.allclose(belief.mean.ravel(), post.mean.numpy(), atol=1e-5)
    assert np.allclose(belief.epistemic_var.ravel(), post.variance.numpy(), atol=1e-6)
    assert np.allclose(belief.aleatoric_var, float(model.likelihood.noise.detach()))


def test_gp_fits_many_samples_by_the_exact_likelihood():
    """Past gpytorch's 800-point Cholesky limit the fit would use random probe vectors and move
    with torch's seed; it stays exact, so two seeds fit the same hyperparameters."""
    from uram_sim.recon.baselines import GPHyperprior, fit_gp, gp_hyperparameters

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 500, (850, 3))
    values = 0.5 + 0.1 * np.sin(pts[:, 0] / 60) + 0.02 * rng.standard_normal(850)
    fits = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        fits.append(gp_hyperparameters(fit_gp(pts, values, GPHyperprior(), 3, 0.1)))
    assert fits[0] == fits[1]


def test_gp_hyperprior_keeps_a_flights_first_samples_from_making_it_sure(fixture_maps):
    """Three alike samples a cell apart: by likelihood alone the signal variance collapses and the
    GP is sure of the whole map; under the hyperprior it stays unsure away from them."""
    from uram_sim.recon.baselines import GPHyperprior, GPReconstructor

    target = fixture_maps.target[0]
    mask = np.zeros(target.shape, bool)
    mask[0, 12, 10:13] = True
    obs = Observation(
        GRID,
        np.where(mask, 0.4, 0).astype(np.float32),
        mask.astype(np.int32),
        np.zeros(GRID.shape, np.float32),
        np.zeros(GRID.shape, bool),
    )
    prior = GPHyperprior()
    far = np.zeros(target.shape, bool)
    far[1, :3, :3] = True  # 20 m up and 100 m away
    with_prior = GPReconstructor().reconstruct(obs)
    alone = GPReconstructor(hyperprior=None).reconstruct(obs)
    assert with_prior.epistemic_var[far].min() > 0.3 * (prior.outputscale + prior.mean_level_var)
    assert alone.epistemic_var[far].max() < 0.1 * with_prior.epistemic_var[far].min()
    # one sample conditions it too (by likelihood alone it needs two)
    one = mask & (np.arange(25)[None, None, :] == 10)
    single = replace(obs, radio_count=one.astype(np.int32), radio=np.where(one, 0.4, 0).astype(np.float32))
    b = GPReconstructor().reconstruct(single)
    assert b.epistemic_var[one][0] < 0.1 * b.epistemic_var[far].min() and abs(b.mean[one][0] - 0.4) < 0.02


def test_unet_shapes_mc_dropout_and_learning():
    torch.manual_seed(0)
    net = BayesianUNet(UNetConfig(layers=2, width=8))
    x = torch.rand(3, 6, 25, 25)
    mean, logvar = net(x)
    assert mean.shape == logvar.shape == (3, 2, 25, 25) and (mean >= 0).all() and (mean <= 1).all()
    m, epi, ale = net.predict(x[0], samples=10)
    assert m.shape == (2, 25, 25) and (epi > 0).any() and (ale > 0).all()
    net.eval()
    a, _ = net(x[:1])
    b, _ = net(x[:1])
    assert torch.equal(a, b)  # without MC, eval is deterministic
    target, valid = torch.rand(3, 2, 25, 25), torch.ones(3, 2, 25, 25)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    net.train()
    first = None
    for _ in range(40):
        loss = gaussian_nll(*net(x), target, valid)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first


def test_bf16_prediction_matches_float32_and_precision_is_checked(tmp_path):
    torch.manual_seed(0)
    net = BayesianUNet(UNetConfig(layers=2, width=8)).to(memory_format=torch.channels_last)
    x = torch.rand(6, 25, 25)
    torch.manual_seed(1)
    mean, _, aleatoric = net.predict(x, samples=8)
    torch.manual_seed(1)
    mean16, epistemic16, aleatoric16 = net.predict(x, samples=8, bf16=True)
    assert mean16.dtype == epistemic16.dtype == torch.float32  # the reduction stays in float32
    assert (mean16 - mean).abs().max() < 0.02 and (epistemic16 > 0).any()
    assert torch.allclose(aleatoric16, aleatoric, rtol=0.1)
    with pytest.raises(ValueError, match="precision must be one of"):
        make_reconstructor("bayes_unet", precision="fp16")


def test_mc_dropout_draws_from_the_reconstructors_own_seeded_generator(fixture_maps):
    rec = make_reconstructor("bayes_unet", samples=4)  # the shipped model, which has four layers
    target, valid = (np.tile(a[0], (2, 1, 1)) for a in (fixture_maps.target, fixture_maps.valid))
    obs = _observation(target, valid, 0.05)
    rec.seed(3)
    first = rec.reconstruct(obs)
    torch.manual_seed(123)
    global_state = torch.get_rng_state()
    torch.rand(1000)  # what other work in the process draws must not matter
    rec.seed(3)
    again = rec.reconstruct(obs)
    rec.seed(4)
    other = rec.reconstruct(obs)
    assert np.array_equal(first.mean, again.mean) and np.array_equal(first.epistemic_var, again.epistemic_var)
    assert not np.array_equal(first.mean, other.mean)
    torch.set_rng_state(global_state)
    rec.reconstruct(obs)
    assert torch.equal(torch.get_rng_state(), global_state)  # nor does it draw from torch's


@pytest.mark.parametrize("threads", [1, 2])
def test_the_pass_schedules_give_the_same_prediction(threads):
    """One batch of all the passes draws each group's masks from the group's own generator,
    so it predicts what the groups run apart predict (bit for bit on the machines measured)."""
    torch.manual_seed(0)
    net = BayesianUNet(UNetConfig(layers=2, width=8)).to(memory_format=torch.channels_last)
    x = torch.rand(6, 25, 25)
    x[2:4] = (torch.rand(2, 25, 25) < 0.05).float()
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        for samples in (5, 1):  # uneven groups (3 and 2 passes), and a single pass
            grouped, batched, auto = (
                net.predict(x, samples, generator=torch.Generator().manual_seed(3), schedule=schedule)
                for schedule in ("groups", "batch", "auto")
            )
            for a, b, c in zip(grouped, batched, auto, strict=True):
                assert torch.allclose(a, b, rtol=0, atol=1e-6) and torch.allclose(a, c, rtol=0, atol=1e-6)
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="schedule must be one of"):
        net.predict(x, 5, schedule="parallel")


def test_dropout_over_pass_groups_draws_each_groups_masks_from_its_generator():
    x = torch.rand(5, 4, 7, 7).add_(0.5).contiguous(memory_format=torch.channels_last)
    groups = PassGroups((3, 2), (torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)))
    together = _dropout(x, 0.1, groups)
    apart = [
        _dropout(x[:3], 0.1, torch.Generator().manual_seed(1)),
        _dropout(x[3:], 0.1, torch.Generator().manual_seed(2)),
    ]
    assert torch.equal(together, torch.cat(apart))
    with pytest.raises(ValueError, match="for a batch of 5"):
        _dropout(x, 0.1, PassGroups((3, 3), (*groups.generators, torch.Generator())))


def test_the_schedule_timer_times_both_schedules_then_keeps_the_faster():
    timer, key = ScheduleTimer(), (10, 2, False, (10, 50, 50))
    picked = []
    for _ in range(2 * SCHEDULE_TRIALS):
        picked.append(timer.pick(key))
        timer.record(key, picked[-1], 0.020 if picked[-1] == "groups" else 0.015)
    assert picked.count("groups") == picked.count("batch") == SCHEDULE_TRIALS
    assert timer.pick(key) == "batch"
    timer.record(key, "batch", 9.0)  # once both are timed, a slow call does not change the choice
    assert timer.pick(key) == "batch" and timer.pick((5, 1, False, (10, 50, 50))) == "groups"


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_fast_dropout_drops_its_rate_independently_and_keeps_the_expectation(layout):
    torch.manual_seed(0)
    x = torch.ones(8, 16, 25, 25).contiguous(memory_format=layout)
    y = _dropout(x, 0.1)
    dropped = (y == 0).float()
    assert abs(dropped.mean().item() - 0.1) < 0.005
    assert abs(y.mean().item() - 1.0) < 0.01
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1 / 0.9))
    # neighbours in memory (channels-last: adjacent channels) are not dropped together
    pairs = dropped.flatten(1)[:, :-1] * dropped.flatten(1)[:, 1:]
    assert abs(pairs.mean().item() - 0.01) < 0.003
    assert not torch.equal(y, _dropout(x, 0.1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_dropout_keeps_exactly_the_draws_at_or_above_its_threshold_in_and_out_of_place(dtype):
    """The keep factor, formed in float arithmetic, is the 16-bit integer comparison exactly
    (bfloat16 inputs included), and the in-place inference path gives the training path's output."""
    x = torch.rand(4, 8, 9, 9).add_(0.5).to(dtype).contiguous(memory_format=torch.channels_last)
    out_of_place = _dropout(x, 0.1, torch.Generator().manual_seed(1))
    with torch.no_grad():
        in_place = _dropout(x.clone(), 0.1, torch.Generator().manual_seed(1))
    assert out_of_place.dtype == in_place.dtype == dtype and torch.equal(in_place, out_of_place)
    n = x.numel()
    generator = torch.Generator().manual_seed(1)
    draws = torch.empty((n + 3) // 4, dtype=torch.int64).random_(-(2**63), None, generator=generator)
    kept = draws.view(torch.int16)[:n] >= round(0.1 * 65536) - 32768
    in_memory_order = in_place.permute(0, 2, 3, 1).reshape(-1)  # channels-last: channels vary fastest
    assert torch.equal(in_memory_order != 0, kept)
    expected = (x.float() * (1 / 0.9)).to(dtype).permute(0, 2, 3, 1).reshape(-1)
    assert torch.equal(in_memory_order[kept], expected[kept])


HEAP_PROBE = """
import ctypes, resource, sys
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
libc.memset.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t)
if sys.argv[1] == "reconstructor":
    from uram_sim.recon import make_reconstructor
    make_reconstructor("bayes_unet", samples=2)
SIZES = [megabytes << 20 for megabytes in (1, 24, 3, 12, 30, 6)]
def faults_of_one_round():  # live at once, then all freed: a forward pass's activations
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [libc.malloc(size) for size in SIZES]
    for block, size in zip(blocks, SIZES):
        libc.memset(block, 1, size)
    for block in blocks:
        libc.free(block)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
rounds = [faults_of_one_round() for _ in range(4)]
print(max(rounds[1:]))
"""


def test_a_reconstructor_keeps_freed_heap_for_the_next_prediction():
    """Blocks of 1–30 MB live at once, then freed, round after round: under glibc's defaults
    every round faults their pages in again; in a process that has constructed the Bayesian
    UNet reconstructor (:func:`~uram_sim.memory.retain_freed_heap`), only the first does.

    The allocator's behaviour is counted directly: a prediction's own faults vary from machine
    to machine (2176 per prediction by default and 3–11 retained here; 508 and 73 on the CI
    machine, where a ratio of 10 between them did not hold)."""
    import platform
    import subprocess
    import sys

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("the C library is not glibc")

    def steady_faults(mode: str) -> int:
        cmd = [sys.executable, "-c", HEAP_PROBE, mode]
        return int(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)

    assert steady_faults("reconstructor") <= 10 < steady_faults("default")


def test_sparse_fill_spreads_samples_and_reports_confidence():
    fill = SparseFill(layers=2, sigmas=(1.5, 6.0))
    radio, mask = torch.zeros(1, 2, 30, 30), torch.zeros(1, 2, 30, 30)
    radio[0, 0, 10, 10], mask[0, 0, 10, 10] = 0.4, 1.0
    radio[0, 1, 20, 20], mask[0, 1, 20, 20] = 0.2, 1.0
    out = fill(radio, mask)
    assert out.shape == (1, fill.out_channels, 30, 30) == (1, 12, 30, 30)
    # channels per scale: fills of layers 0, 1, pooled, then their confidences
    f0, f1, pooled, c0 = out[0, 0], out[0, 1], out[0, 2], out[0, 3]
    assert f0[10, 10] == pytest.approx(0.4) and f0[12, 9] == pytest.approx(0.4)  # one sample: its value around it
    assert f1[20, 20] == pytest.approx(0.2)
    assert pooled[10, 10] == pytest.approx(0.4, abs=1e-3)
    assert 0.2 < out[0, 8, 15, 15] < 0.4  # the wider scale's pooled fill: between the two layers' samples
    assert c0[10, 10] > c0[14, 14] > c0[25, 25] >= 0
    full = fill(torch.full((1, 2, 30, 30), 0.3), torch.ones(1, 2, 30, 30))
    assert torch.allclose(full[0, :3], torch.tensor(0.3), atol=1e-5)  # fully observed: the value itself
    assert full[0, 3, 15, 15] == pytest.approx(1.0, abs=1e-3) and full[0, 3, 0, 0] < 0.5  # confidence falls at the edge
    net = BayesianUNet(UNetConfig(layers=2, width=8, fill_sigmas=(2.0,)))
    mean, epistemic, _ = net.predict(torch.rand(6, 30, 30), samples=4)
    assert mean.shape == (2, 30, 30) and (epistemic > 0).any()


def test_an_interrupted_training_resumes_to_the_uninterrupted_weights(tmp_path, monkeypatch):
    """A run stopped after epoch 2 and resumed ends with the weights of one that ran through:
    the checkpoint carries torch's random state (training-time dropout draws from it) as well
    as the NumPy generator; and a checkpoint resumes only under the settings it was written with."""
    import uram_sim.recon.train as recon_train

    cfg = TrainConfig(dataset="fixture", epochs=3, batch_size=4, unet=UNetConfig(layers=2, width=8), val_fraction=0.5)
    train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "through")), progress=False)
    logged = recon_train.write_training_log

    def stop_at_epoch_3(out, rows):
        if len(rows) == 3:
            raise KeyboardInterrupt
        logged(out, rows)

    monkeypatch.setattr(recon_train, "write_training_log", stop_at_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "resumed")), progress=False)
    monkeypatch.setattr(recon_train, "write_training_log", logged)
    with pytest.raises(ValueError, match=r"batch_size: 4 then, 2 now.*--restart"):
        train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "resumed"), batch_size=2), progress=False)
    train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "resumed")), progress=False)
    checkpoint = (tmp_path / "resumed" / "checkpoint.pt").read_bytes()
    (tmp_path / "torn" / "checkpoint.pt").parent.mkdir()
    (tmp_path / "torn" / "checkpoint.pt").write_bytes(checkpoint[: len(checkpoint) // 2])
    with pytest.raises(ValueError, match=r"checkpoint.pt cannot be read as a training checkpoint .*--restart"):
        train_bayes_unet(replace(cfg, out_dir=str(tmp_path / "torn")), progress=False)
    through = torch.load(tmp_path / "through" / "model.pt", weights_only=False)["state_dict"]
    resumed = torch.load(tmp_path / "resumed" / "model.pt", weights_only=False)["state_dict"]
    assert through.keys() == resumed.keys()
    assert all(torch.equal(through[k], resumed[k]) for k in through)


@pytest.mark.parametrize("name", ["bayes_unet", "spectrum_surveying", "gp_dkl", "gp_att"])
@pytest.mark.parametrize("cut", ["half", "empty", "text"])
def test_weights_cut_short_or_of_another_kind_name_the_file_and_the_training_command(name, cut, tmp_path):
    from uram_sim.recon.registry import reconstructor_weights_file

    shipped = reconstructor_weights_file(name).read_bytes()
    broken = {
        "half": shipped[: len(shipped) // 2],
        "empty": b"",
        "text": b"version https://git-lfs.github.com/spec/v1\n",
    }
    (tmp_path / "model.pt").write_bytes(broken[cut])
    with pytest.raises(ValueError, match=r"model.pt cannot be read as a .*; (pre)?train .*`uram-sim train "):
        make_reconstructor(f"{name}@{tmp_path / 'model.pt'}")


def test_training_writes_the_agent_and_resumes(tmp_path):
    cfg = TrainConfig(
        dataset="fixture",
        out_dir=str(tmp_path / "agent"),
        epochs=2,
        batch_size=4,
        unet=UNetConfig(layers=2, width=8),
        val_fraction=0.5,
    )
    stats = train_bayes_unet(cfg, progress=False)
    assert stats["eta"] > 0 and 0 <= stats["coverage90"] <= 1
    out = tmp_path / "agent"
    assert {p.name for p in out.iterdir()} >= {
        "model.pt",
        "checkpoint.pt",
        "log.csv",
        "train_config.json",
        "tensorboard",
    }
    train_bayes_unet(replace(cfg, epochs=3), progress=False)
    rows = (out / "log.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[-1].startswith("3,")  # header + epochs 1..3, the third one resumed
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    assert [s.step for s in events.Scalars("log/val_rmse")] == [1, 2, 3]  # the CSV's curves, live in TensorBoard
    rec = make_reconstructor("bayes_unet", model_path=out / "model.pt", samples=4)
    maps = load_maps("fixture", splits=("eval",))[0]
    belief = rec.reconstruct(_observation(maps.target[0], maps.valid[0], 0.05))
    assert belief.mean.shape == (2, 25, 25) and belief.eta == pytest.approx(stats["eta"])
    with pytest.raises(FileNotFoundError, match="uram-sim train recon"):
        make_reconstructor("bayes_unet", model_path=tmp_path / "none.pt")
    # η fitted again from the stored config: the same validation masks, the same η, weights kept
    weights = torch.load(out / "model.pt", weights_only=False)["state_dict"]
    again = recalibrate(out / "model.pt", threads=1)
    record = torch.load(out / "model.pt", weights_only=False)
    assert again["eta"] == pytest.approx(stats["eta"]) and record["eta"] == pytest.approx(stats["eta"])
    assert all(torch.equal(weights[k], record["state_dict"][k]) for k in weights)
    assert train_config_from_doc(record["train_config"]) == replace(cfg, epochs=3)


def test_eta_is_fitted_to_cover_the_errors_at_every_level():
    rng = np.random.default_rng(0)
    epistemic, aleatoric = rng.uniform(0.5, 1.0, 20_000), rng.uniform(0.5, 2.0, 20_000)
    for eta in (0.3, 2.0):
        err2 = rng.normal(0.0, np.sqrt(epistemic + eta * aleatoric)) ** 2
        assert fit_eta(err2, epistemic, aleatoric) == pytest.approx(eta, rel=0.15)
    # the calibration error: 0 for Gaussian errors, large when the intervals are twice too wide
    z = np.abs(rng.normal(size=20_000))
    assert calibration_error(z) < 0.01 and calibration_error(z / 2) > 0.2


def test_a_scene_subset_keeps_whole_scenes(fixture_maps):
    scenes = sorted(set(fixture_maps.scene))
    kept = keep_scenes(fixture_maps, 2, seed=0)
    assert len(set(kept.scene)) == 2
    assert len(kept.target) == sum(s in set(kept.scene) for s in fixture_maps.scene)  # every map of a kept scene
    assert kept.scene == keep_scenes(fixture_maps, 2, seed=0).scene  # the seed decides
    with pytest.raises(ValueError, match=f"between 1 and the {len(scenes)} training scenes"):
        keep_scenes(fixture_maps, len(scenes) + 1, seed=0)


def test_offline_benchmark_writes_its_tables(tmp_path, capsys):
    from uram_sim.bench.recon_offline import belief_metrics, benchmark_fields
    from uram_sim.cli import main

    assert benchmark_fields(5, None) == benchmark_fields(5, 9) == [0, 1, 2, 3, 4]
    assert benchmark_fields(100, 4) == [0, 33, 66, 99]  # spread over the scenes, not the first ones
    with pytest.raises(ValueError, match="max_maps=0"):
        benchmark_fields(10, 0)

    truth = np.random.default_rng(0).random((2, 5, 5))
    valid = np.ones((2, 5, 5), bool)
    perfect = belief_metrics(truth, np.full_like(truth, 1e-4), truth, valid)
    assert perfect["rmse"] == 0 and perfect["coverage90"] == 1.0
    rng = np.random.default_rng(1)
    sigma = 0.05
    noisy = belief_metrics(truth + rng.normal(0, sigma, truth.shape), np.full_like(truth, sigma**2), truth, valid)
    assert noisy["rmse_db"] == pytest.approx(150 * noisy["rmse"])
    with pytest.raises(ValueError, match=r"mean \(5, 5\) .* truth's shape \(2, 5, 5\)"):
        belief_metrics(truth[0], truth[0], truth, valid)  # a belief of one layer
    from uram_sim.bench.recon_offline import OfflineBenchConfig

    with pytest.raises(ValueError, match=r"iid_fractions holds \[2.0\]: each must be a share in \(0, 1\]"):
        OfflineBenchConfig(iid_fractions=(0.02, 2.0))
    with pytest.raises(ValueError, match=r"geometry_visible holds \[50.0\]"):
        OfflineBenchConfig(geometry_visible=(50.0,))
    with pytest.raises(ValueError, match="trajectory_km must be positive"):
        OfflineBenchConfig(trajectory_km=(0.0,))
    assert OfflineBenchConfig(geometry_visible=(0.0, 1.0)).geometry_visible == (0.0, 1.0)
    assert (
        main(
            [
                "bench",
                "recon",
                "--dataset",
                "fixture",
                "--reconstructors",
                "idw",
                "--max-maps",
                "2",
                "--out-dir",
                str(tmp_path),
            ]
        )
        == 0
    )
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {
        "rows.csv",
        "summary.csv",
        "paired.csv",
        "geometry_paired.csv",  # the three shares of the height map, paired
        "summary.md",
        "rmse_vs_sampling.png",
        "rmse_per_altitude.png",
        "fields.jsonl",  # each field's rows as it was done, so that a rerun continues
        "fields.stamp.json",
    }
    table = (tmp_path / "summary.md").read_text()
    # 3 geometry shares × (4 i.i.d. + 3 flight masks), overall and per altitude, then 2 shares × 7 masks paired
    assert table.count("| idw |") == 2 * 21 + 2 * 7
    per_altitude = table[table.index("## RMSE per altitude") :].splitlines()
    assert per_altitude[2].endswith("| 10 m | 30 m |")  # the fixture's two layers, headed by their heights
    assert "machine GFLOP/s" in table.splitlines()[0]
    import csv

    with (tmp_path / "rows.csv").open() as f:
        speeds = {float(r["machine_gflops"]) for r in csv.DictReader(f)}
    assert len(speeds) == 2 and min(speeds) > 0.1  # read once per field, a real throughput
    from uram_sim.bench.recon_offline import summarize

    older = {"reconstructor": "idw", "mask": "iid", "amount": 0.02, "geometry_visible": 1.0, "map": 0}
    older |= dict.fromkeys(("rmse", "rmse_db", "coverage50", "coverage90", "coverage95", "ece", "spearman"), 0.1)
    (cell,) = summarize([older | {"latency_ms": 2.0}])  # a row written before the machine column
    assert cell["latency_ms"] == 2.0 and np.isnan(cell["machine_gflops"])
    from uram_sim.bench.recon_offline import altitude_table

    (cell,) = summarize(
        [older | {"rmse_layer0": 0.1, "rmse_layer1": 0.2}, older | {"rmse_layer0": 0.3, "rmse_layer1": 0.4}]
    )
    assert altitude_table([cell], [10.0, 30.0]).endswith("| idw | iid | 2 % | 100 % | 0.2000 | 0.3000 |")
    with pytest.raises(ValueError, match=r"1 layer heights \[10.0\] for 2 layers"):
        altitude_table([cell], [10.0])
    assert "Paired against" not in table  # one reconstructor: nothing to pair
    with (tmp_path / "geometry_paired.csv").open() as f:
        by_geometry = list(csv.DictReader(f))
    # IDW does not see the buildings, and each share observes the same radio samples: no difference
    assert len(by_geometry) == 2 * 7 and {float(r["rmse_diff_mean"]) for r in by_geometry} == {0.0}
    assert "What the height map is worth: each share visible against 0 %" in table

    from uram_sim.bench.paired import ci95, ci95_by_cluster
    from uram_sim.bench.recon_offline import paired_against

    # paired on the fields both were scored on; the other reconstructor is 0.01 worse on each
    setting = {"mask": "iid", "amount": 0.02, "geometry_visible": 1.0}
    scene = {m: f"s{m // 2}" for m in range(4)}  # two transmitters of each scene
    scored = [setting | {"map": m, "scene": scene[m], "reconstructor": "a", "rmse": 0.05 + 0.01 * m} for m in range(4)]
    scored += [
        setting | {"map": m, "scene": scene[m], "reconstructor": "b", "rmse": 0.06 + 0.01 * m + 1e-4 * (-1) ** m}
        for m in range(3)
    ]
    (pair,) = paired_against(scored, "a")
    assert pair["reconstructor"] == "b" and pair["fields"] == 3 and pair["reference_better_share"] == 1.0
    assert pair["rmse_diff_mean"] == pytest.approx(0.01 + 1e-4 / 3) and pair["rmse_diff_ci95"] < 0.001
    # over the scenes: the means 0.0100 and 0.0101 of two scenes, not three fields as if independent
    assert pair["clusters"] == 2
    assert pair["rmse_diff_ci95_by_cluster"] == pytest.approx(ci95(np.array([0.01, 0.0101])))
    assert ci95_by_cluster(np.array([1.0, 2.0, 4.0]), ["x", "y", "z"]) == pytest.approx(ci95(np.array([1.0, 2.0, 4.0])))
    # each arm's mean over the shared fields only (field 3 of "a" is not in it)
    assert pair["reference_rmse_mean"] == pytest.approx(0.06) and pair["rmse_mean"] == pytest.approx(0.07 + 1e-4 / 3)

    from uram_sim.bench.recon_offline import OfflineBenchConfig, run_offline_benchmark

    cfg = OfflineBenchConfig(
        dataset="fixture", reconstructors=("idw",), iid_fractions=(0.1,), trajectory_km=(), geometry_visible=(1.0,)
    )
    plain = run_offline_benchmark(cfg, progress=lambda _: None)
    floored = run_offline_benchmark(replace(cfg, floor_gain_db=-120.0), progress=lambda _: None)
    assert [r["observed_cells"] for r in plain] == [r["observed_cells"] for r in floored]  # the same masks
    assert [r["rmse"] for r in plain] != [r["rmse"] for r in floored]  # censored samples: other beliefs


def test_offline_benchmark_repeats_its_timing_without_moving_the_scores():
    from uram_sim.bench.recon_offline import OfflineBenchConfig, run_offline_benchmark

    calls = []

    @register_reconstructor("test-noisy")
    class Noisy:
        """Draws from its own generator and from NumPy's global one: a repeat on the scored
        object, or one that left the global state moved, would change every later belief."""

        name = "test-noisy"

        def __init__(self):
            self.rng = np.random.default_rng(0)

        def reconstruct(self, obs):
            calls.append(self)
            shape = obs.radio.shape
            mean = 0.4 + 0.05 * self.rng.random(shape) + 0.05 * np.random.random(shape)  # noqa: NPY002
            return Belief(mean.astype(np.float32), np.full(shape, 0.01, np.float32), np.zeros(shape, np.float32))

    cfg = OfflineBenchConfig(
        dataset="fixture",
        reconstructors=("test-noisy",),
        iid_fractions=(0.1,),
        trajectory_km=(),
        geometry_visible=(1.0,),
    )
    np.random.seed(1)  # noqa: NPY002
    once = run_offline_benchmark(cfg, progress=lambda _: None)
    calls_once = len(calls)
    np.random.seed(1)  # noqa: NPY002
    thrice = run_offline_benchmark(replace(cfg, latency_repeats=3), progress=lambda _: None)
    assert [r["rmse"] for r in thrice] == [r["rmse"] for r in once]
    scored = len(once)
    assert len(calls) - calls_once == 1 + 3 * scored  # the warm-up, then each row's three timed calls
    assert len(set(map(id, calls[calls_once:]))) == 2  # two of them on a copy
    assert all(r["latency_ms"] > 0 for r in thrice)

    with pytest.raises(ValueError, match="latency_repeats must be at least 1, got 0"):
        replace(cfg, latency_repeats=0)

    @register_reconstructor("test-uncopyable")
    class Uncopyable(Noisy):
        name = "test-uncopyable"

        def __deepcopy__(self, memo):
            raise TypeError("holds a live handle")

    with pytest.raises(ValueError, match=r"'test-uncopyable' cannot be copied.*--latency-repeats 1"):
        run_offline_benchmark(replace(cfg, reconstructors=("test-uncopyable",), latency_repeats=2), lambda _: None)


def test_an_interrupted_offline_benchmark_continues_with_the_rows_of_an_uninterrupted_one(tmp_path):
    from uram_sim.bench.recon_offline import OfflineBenchConfig, run_offline_benchmark

    @register_reconstructor("test-global-noise")
    class GlobalNoise:
        """Draws from NumPy's and torch's global random states, as MC dropout would."""

        name = "test-global-noise"

        def reconstruct(self, obs):
            shape = obs.radio.shape
            mean = 0.4 + 0.05 * np.random.random(shape) + 0.05 * torch.rand(shape).numpy()  # noqa: NPY002
            return Belief(mean.astype(np.float32), np.full(shape, 0.01, np.float32), np.zeros(shape, np.float32))

    cfg = OfflineBenchConfig(
        dataset="fixture",
        reconstructors=("test-global-noise", "idw"),
        iid_fractions=(0.05,),
        trajectory_km=(0.5,),
        geometry_visible=(0.5,),
        max_maps=3,
    )
    quiet = lambda _: None  # noqa: E731
    whole = run_offline_benchmark(cfg, quiet)

    class Interrupted(Exception):
        pass

    def stop_after_the_first_field(message):
        raise Interrupted(message)

    with pytest.raises(Interrupted):
        run_offline_benchmark(cfg, stop_after_the_first_field, store_dir=tmp_path)
    assert len((tmp_path / "fields.jsonl").read_text().splitlines()) == 1
    resumed = run_offline_benchmark(cfg, quiet, store_dir=tmp_path)

    def scores(rows):  # as JSON text, where NaN (the Spearman of a constant U) equals NaN
        return [json.dumps({k: v for k, v in r.items() if k not in ("latency_ms", "machine_gflops")}) for r in rows]

    assert len(resumed) == len(whole) == 3 * 2 * 2 and scores(resumed) == scores(whole)
    # a field's rows do not depend on the others benchmarked beside it
    alone = run_offline_benchmark(replace(cfg, reconstructors=("test-global-noise",)), quiet)
    assert scores(alone) == [r for r in scores(whole) if '"reconstructor": "test-global-noise"' in r]
    # nor on the other settings: a field's flights are the same without the i.i.d. masks drawn before them
    flights_alone = run_offline_benchmark(replace(cfg, iid_fractions=()), quiet)
    assert scores(flights_alone) == [r for r in scores(whole) if '"mask": "trajectory"' in r]
    # and the geometry sweep observes the same radio samples under each share of the height map
    from uram_sim.bench.recon_offline import observe_field

    maps, grid = load_maps("fixture", splits=("rl", "eval"))
    hidden, half, seen = (observe_field(maps, grid, 0, ("iid", 0.05, g), cfg)[0] for g in (0.0, 0.5, 1.0))
    assert np.array_equal(hidden.radio, seen.radio) and np.array_equal(half.radio_count, seen.radio_count)
    assert 0 < half.height_observed.mean() < 1 and seen.height_observed.all() and not hidden.height_observed.any()
    with pytest.raises(ValueError, match=r"other settings \(config: iid_fractions\).*another --out-dir"):
        run_offline_benchmark(replace(cfg, iid_fractions=(0.1,)), quiet, store_dir=tmp_path)
    # a store made before a scene was traced further: its fields' places may hold other fields now
    stamp_file = tmp_path / "fields.stamp.json"
    stamp = json.loads(stamp_file.read_text())
    retraced = sorted(stamp["fields"])[0]
    stamp["fields"][retraced] = "0" * 64
    stamp_file.write_text(json.dumps(stamp))
    with pytest.raises(ValueError, match=rf"other settings \(fields: {retraced}\)"):
        run_offline_benchmark(cfg, quiet, store_dir=tmp_path)
    stamp_file.unlink()
    with pytest.raises(ValueError, match=r"fields\.stamp\.json is missing"):
        run_offline_benchmark(cfg, quiet, store_dir=tmp_path)


def test_offline_benchmark_refuses_weights_trained_for_another_grid(tmp_path):
    from uram_sim.bench.recon_offline import OfflineBenchConfig, run_offline_benchmark

    cfg = OfflineBenchConfig(
        dataset="fixture", reconstructors=("idw", "spectrum_surveying"), trajectory_km=(), geometry_visible=(1.0,)
    )
    with pytest.raises(
        ValueError,
        match=r"reconstructor 'spectrum_surveying' on dataset 'fixture', whose grid is 2 altitude layers "
        r"\(10, 30 m\) of 25 × 25 cells failed .*--dataset fixture.*spectrum_surveying@<weights file>",
    ):
        run_offline_benchmark(cfg, progress=lambda _: None, store_dir=tmp_path)
    assert not (tmp_path / "fields.jsonl").exists() or not (tmp_path / "fields.jsonl").read_text()


def test_gp_dkl_base_kernel_script_holds_the_plain_gp_and_conditions_on_samples(fixture_maps):
    script = load_script("gp_dkl_base_kernel")  # registers "gp_dkl_base"; nothing else loads it
    rec = make_reconstructor("gp_dkl_base", fit_steps=3)
    kernel = script.MixedKernel(rec._kernel, rec.hp)
    x = torch.rand(5, kernel.deep.log_lengthscale.numel(), dtype=torch.float64)
    with torch.no_grad():
        kernel.logit_w.fill_(-50.0)  # w = 0: the plain GP's Matérn on x, y, z in metres
        xyz_m = x[:, -3:] * script.INPUT_UNIT_M
        assert torch.allclose(kernel.lengthscale_m(), torch.tensor(rec.hp.lengthscale_m, dtype=torch.float64))
        r = math.sqrt(5.0) * torch.cdist(xyz_m / kernel.lengthscale_m(), xyz_m / kernel.lengthscale_m())
        base = kernel.log_outputscale.exp() * (1 + r + r * r / 3) * torch.exp(-r)
        assert torch.allclose(kernel(x, x), base)
        kernel.logit_w.fill_(50.0)  # w = 1: the deep kernel's correlation, at the fitted signal
        deep = rec._kernel(x, x) / rec._kernel.log_outputscale.exp()
        assert torch.allclose(kernel(x, x), kernel.log_outputscale.exp() * deep)
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    belief = rec.reconstruct(_observation(target, valid, 0.05))
    assert belief.mean.shape == target.shape and np.isfinite(belief.mean).all()
    assert 0 < rec.last_fit["w"] < 1 and (belief.epistemic_var > 0).all()


def test_gp_dkl_model_average_script_mixes_the_two_gps_by_their_scores(fixture_maps):
    script = load_script("gp_dkl_model_average")  # registers "gp_avg_*"; nothing else loads it
    # the closed-form leave-one-out density equals conditioning on the other samples one by one
    rng = np.random.default_rng(0)
    a = torch.as_tensor(rng.normal(size=(6, 6)))
    k, r = a @ a.T + 0.5 * torch.eye(6, dtype=torch.float64), torch.as_tensor(rng.normal(size=6))
    evidence, loo = script.log_densities(k, r)
    brute = 0.0
    for i in range(6):
        rest = [j for j in range(6) if j != i]
        mean = k[i, rest] @ torch.linalg.solve(k[rest][:, rest], r[rest])
        var = k[i, i] - k[i, rest] @ torch.linalg.solve(k[rest][:, rest], k[rest, i])
        brute += float(torch.distributions.Normal(mean, var.sqrt()).log_prob(r[i]))
    assert loo == pytest.approx(brute, rel=1e-9)
    assert evidence == pytest.approx(float(torch.distributions.MultivariateNormal(torch.zeros(6), k).log_prob(r)))
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    obs = _observation(target, valid, 0.05)
    avg, loo_rec = make_reconstructor("gp_avg_avg"), make_reconstructor("gp_avg_loo")
    both = avg.dkl.reconstruct(obs), avg.gp.reconstruct(obs)
    mixed = avg.reconstruct(obs)
    assert np.allclose(mixed.mean, (both[0].mean + both[1].mean) / 2, atol=1e-6)
    # the mixture's spread holds both members' and the gap between their means
    gap = (both[0].mean.astype(np.float64) - both[1].mean) ** 2 / 4
    expected = (both[0].epistemic_var + both[1].epistemic_var) / 2 + gap
    assert np.allclose(mixed.epistemic_var, expected, rtol=1e-4, atol=1e-7)
    weighted = loo_rec.reconstruct(obs)
    w = loo_rec.last_weight_dkl
    assert 0 <= w <= 1 and np.allclose(weighted.mean, w * both[0].mean + (1 - w) * both[1].mean, atol=1e-6)


def test_gp_dkl_ensemble_size_script_mixes_the_first_members(fixture_maps):
    load_script("gp_dkl_ensemble_size")  # registers "gp_dkl_m<k>" and "gp_dkl_first<n>"
    obs = _observation(fixture_maps.target[0], fixture_maps.valid[0], 0.05)
    two = make_reconstructor("gp_dkl_first2")
    first, second = (make_reconstructor(f"gp_dkl_m{k}").reconstruct(obs) for k in (0, 1))
    assert len(two.members) == 2 and len(make_reconstructor("gp_dkl").members) > 2
    assert np.allclose(two.reconstruct(obs).mean, (first.mean + second.mean) / 2, atol=1e-6)


def test_gp_dkl_scale_refit_script_fits_only_the_kernels_scale(fixture_maps):
    load_script("gp_dkl_scale_refit")  # registers "gp_dkl_signal" and "gp_dkl_scale"
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    obs = _observation(target, valid, 0.05)
    for variant, fitted in (("signal", {"outputscale"}), ("scale", {"outputscale", "noise"})):
        rec = make_reconstructor(f"gp_dkl_{variant}", fit_steps=5)
        pretrained = {k: v.clone() for k, v in rec._kernel.state_dict().items()}
        belief = rec.reconstruct(obs)
        assert belief.mean.shape == target.shape and np.isfinite(belief.mean).all()
        assert set(rec.last_fit) == fitted
        for name, value in pretrained.items():  # the shipped kernel itself is left as it was
            assert torch.equal(rec._kernel.state_dict()[name], value)
        assert rec.last_fit["outputscale"] != pytest.approx(float(pretrained["log_outputscale"].exp()), rel=1e-6)


def test_gp_dkl_no_features_script_drops_phi_from_the_kernel():
    script = load_script("gp_dkl_no_features")  # registers "gp_dkl_no_features"
    featureless = make_reconstructor("gp_dkl_no_features")
    shipped = make_reconstructor("gp_dkl")
    assert len(featureless.members) == len(shipped.members) > 1
    for rec, member in zip(featureless.members, shipped.members, strict=True):
        f = rec.model.config.features
        x = torch.rand(4, f + 3, dtype=torch.float64)
        other_phi = torch.cat([-x[:, :f], x[:, f:]], dim=1)  # the same cells, other surroundings
        with torch.no_grad():
            assert torch.allclose(rec._kernel(x, x), rec._kernel(other_phi, other_phi), atol=1e-9)
            assert torch.equal(rec._kernel.log_lengthscale[-3:], member._kernel.log_lengthscale[-3:])
    assert script.FEATURE_OFF_LENGTHSCALE > 1e3


def test_gp_dkl_pretraining_averages_maps_and_the_feature_spread_tells_a_saturated_cnn(fixture_maps):
    from uram_sim.recon.gp_dkl import DKLConfig, feature_spread, pretrain_gp_dkl

    model = pretrain_gp_dkl(fixture_maps, GRID, DKLConfig(steps=3, cells_per_map=50, maps_per_step=2))
    assert model.mean_prior is not None and 0 < feature_spread(model, fixture_maps.height) < 1
    with torch.no_grad():
        model.cnn.net[-2].bias.fill_(-1e4)  # the tanh saturated on every cell: φ is one constant
    assert feature_spread(model, fixture_maps.height) == 0.0


@pytest.fixture(scope="module")
def layer_features_script():
    return load_script("gp_dkl_layer_features")  # once: it registers a reconstructor


@pytest.mark.parametrize("mode", ["layers", "gain"])
def test_gp_dkl_layer_features_script_pretrains_a_kernel_that_reads_each_cells_layer(
    mode, tmp_path, fixture_maps, layer_features_script
):
    from uram_sim.recon import gp_dkl

    path = layer_features_script.pretrain("fixture", mode, 5, tmp_path / "model.pt")
    rec = make_reconstructor(f"gp_dkl_layers@{path}")
    kernel = rec.model.kernel
    # two cells at the same place on the two layers: each is compared on its own layer's φ
    f = kernel.features
    phi = torch.rand(2, f * 2 if mode == "layers" else f)
    z = torch.tensor(GRID.layer_heights_m) / 50.0
    x = torch.cat([phi, torch.full((2, 2), 0.3), z[:, None]], dim=1)
    own = kernel._own_layer(x)
    if mode == "layers":
        assert torch.equal(own[0, :f], phi[0, :f]) and torch.equal(own[1, :f], phi[1, f:])
    else:
        assert torch.allclose(own[:, :f], phi * kernel.gain.detach()[:, None])
    plain = gp_dkl.DeepKernel(f)
    plain.load_state_dict(kernel.state_dict(), strict=False)
    assert torch.allclose(kernel(x, x).detach(), plain(own, own).detach())
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    belief = rec.reconstruct(_observation(target, valid, 0.05))
    assert belief.mean.shape == target.shape and np.isfinite(belief.mean).all()


def test_gp_dkl_pretrains_and_conditions_on_samples(tmp_path, fixture_maps):
    from uram_sim.recon.gp_dkl import DKLConfig, pretrain_gp_dkl, save_gp_dkl

    model = pretrain_gp_dkl(fixture_maps, GRID, DKLConfig(steps=30, cells_per_map=150))
    path = tmp_path / "gp_dkl.pt"
    save_gp_dkl(model, path)
    ensemble = make_reconstructor("gp_dkl", model_path=path)
    (rec,) = ensemble.members  # a file of one model is an ensemble of one
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    obs = _observation(target, valid, 0.05)
    belief = rec.reconstruct(obs)
    assert np.array_equal(ensemble.reconstruct(obs).mean, belief.mean)
    err = np.sqrt(np.mean((belief.mean - target)[valid] ** 2))
    assert err < np.sqrt(np.mean((target[valid] - target[valid].mean()) ** 2))
    assert belief.epistemic_var[obs.radio_observed].mean() < belief.epistemic_var[~obs.radio_observed & valid].mean()
    # the training maps' mean level is kept with the weights, and a map's own is integrated out
    level, level_var = rec.model.mean_prior
    levels = [t[v].mean() for t, v in zip(fixture_maps.target, fixture_maps.valid, strict=True)]
    assert level == pytest.approx(np.mean(levels)) and level_var == pytest.approx(np.var(levels))
    # the unknown mean level widens the belief where the samples say little about it, and
    # never past the prior's variance (the kernel's signal and the level's)
    from uram_sim.recon.gp_dkl import _inputs, gp_log_marginal, gp_posterior

    heights = torch.tensor(GRID.layer_heights_m, dtype=torch.float32)
    with torch.no_grad():
        phi = rec.model.features(obs.height_m, obs.height_observed)
        idx = [torch.from_numpy(a) for a in np.nonzero(obs.radio_observed)]
        x = _inputs(phi, *idx, heights, GRID.cell_m, GRID.shape).double()
        y = torch.from_numpy(obs.radio[obs.radio_observed]).double()
        kernel = rec.model.kernel.double()
        cells = [torch.from_numpy(a.ravel()) for a in np.indices(target.shape)]
        everywhere = _inputs(phi, *cells, heights, GRID.cell_m, GRID.shape).double()
        _, known = gp_posterior(kernel, x, y, everywhere, level)
        mean, unknown = gp_posterior(kernel, x, y, everywhere, level, level_var)
    assert (unknown >= known - 1e-9).all() and (unknown > known).any()
    assert (unknown <= kernel.log_outputscale.exp() + level_var + 1e-9).all()
    assert np.allclose(mean.numpy().reshape(target.shape), belief.mean, atol=1e-5)
    # one sample conditions it, and none leaves it at its own prior (the kernel's signal and the level's)
    one = np.zeros(target.shape, bool)
    one[tuple(np.argwhere(obs.radio_observed)[0])] = True
    single = rec.reconstruct(replace(obs, radio_count=one.astype(np.int32)))
    assert single.epistemic_var[one][0] < 0.5 * single.epistemic_var[valid & ~one].mean()
    none = rec.reconstruct(replace(obs, radio_count=np.zeros_like(obs.radio_count)))
    assert np.allclose(none.mean, level)
    assert np.allclose(none.epistemic_var, float(kernel.log_outputscale.exp().detach()) + level_var, rtol=1e-5)
    # the per-episode refit, still an option, raises the samples' marginal likelihood above
    # the pretrained kernel's
    refitting = make_reconstructor("gp_dkl", model_path=path, fit_steps=40).members[0]
    with torch.no_grad():
        refit = gp_log_marginal(refitting._episode_kernel(x, y), x, y)
        pretrained = gp_log_marginal(rec.model.kernel.double(), x, y)
    assert refit > pretrained
    assert np.isfinite(refitting.reconstruct(obs).mean).all()
    # weights saved before the mean level was kept name the command that makes new ones
    record = torch.load(path, weights_only=False)
    (entry,) = record["members"]
    torch.save(entry | {"stats": {}}, tmp_path / "single.pt")  # one model at the top level, as before session 35
    assert np.array_equal(
        make_reconstructor("gp_dkl", model_path=tmp_path / "single.pt").reconstruct(obs).mean, belief.mean
    )
    del entry["mean_prior"]
    torch.save(record, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="uram-sim train gp-dkl"):
        make_reconstructor("gp_dkl", model_path=tmp_path / "old.pt")
    torch.save({"unet": {}}, tmp_path / "other.pt")
    with pytest.raises(
        ValueError, match=r"other\.pt holds no GP-DKL weights; pretrain them with `uram-sim train gp-dkl`"
    ):
        make_reconstructor("gp_dkl", model_path=tmp_path / "other.pt")


def test_gp_dkl_is_the_equal_mixture_of_its_members(tmp_path, fixture_maps, monkeypatch):
    from uram_sim.recon import gp_dkl
    from uram_sim.recon.belief import Belief
    from uram_sim.recon.gp_dkl import DKLConfig, mix_beliefs, pretrain_gp_dkl, pretrain_gp_dkl_ensemble, save_gp_dkl
    from uram_sim.recon.storage import load_torch

    cfg = DKLConfig(steps=3, cells_per_map=50, maps_per_step=2, seed=4)
    members = pretrain_gp_dkl_ensemble(fixture_maps, GRID, cfg, members=2)
    # member k is the single model of seed + k
    single = pretrain_gp_dkl(fixture_maps, GRID, cfg)
    assert all(torch.equal(v, members[0].state_dict()[k]) for k, v in single.state_dict().items())
    assert [m.config.seed for m in members] == [4, 5]
    path = tmp_path / "ensemble.pt"
    save_gp_dkl(members, path)
    reads = []
    monkeypatch.setattr(gp_dkl, "load_torch", lambda *a, **k: reads.append(a) or load_torch(*a, **k))
    ensemble = make_reconstructor("gp_dkl", model_path=path)
    assert len(reads) == 1  # the weights file is read once for all its members
    target, valid = fixture_maps.target[0], fixture_maps.valid[0]
    obs = _observation(target, valid, 0.05)
    a, b = (m.reconstruct(obs) for m in ensemble.members)
    assert not np.allclose(a.mean, b.mean)  # other seeds, other kernels
    mixed = ensemble.reconstruct(obs)
    assert np.allclose(mixed.mean, (a.mean + b.mean) / 2, atol=1e-6)
    assert np.allclose(mixed.aleatoric_var, (a.aleatoric_var + b.aleatoric_var) / 2)
    # the members' disagreement is model uncertainty: the mixture is at least as unsure as its members on average
    spread = ((a.mean.astype(np.float64) - b.mean) / 2) ** 2
    assert np.allclose(mixed.epistemic_var, (a.epistemic_var + b.epistemic_var) / 2 + spread, rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="an ensemble of 0 members: give at least 1"):
        pretrain_gp_dkl_ensemble(fixture_maps, GRID, cfg, members=0)
    with pytest.raises(ValueError, match="holds 2 GP-DKL members: member 2 is not among them"):
        ensemble.members[0].__class__(path, member=2)
    with pytest.raises(ValueError, match="different η"):
        mix_beliefs([a, Belief(b.mean, b.epistemic_var, b.aleatoric_var, eta=0.5)])


def test_gp_att_trains_on_samples_alone_and_conditions_on_them(tmp_path, fixture_maps):
    from uram_sim.recon.gp_att import ATTConfig, save_gp_att, train_gp_att

    # the predictive's likelihood starts slower than the ELBO: at 600 steps it had not yet
    # learnt to attend on some seeds, at 1000 it has on every seed tried
    cfg = ATTConfig(
        dim=32, steps=1000, batch_size=8, targets_per_map=256, keep_range=(0.03, 0.1), learning_rate=2e-3, ml_samples=4
    )
    model, log = train_gp_att(fixture_maps, GRID, cfg)
    assert log[-1]["step"] == 1000 and log[-1]["loss"] < log[0]["loss"]
    path = tmp_path / "gp_att.pt"
    save_gp_att(model, path)
    rec = make_reconstructor("gp_att", model_path=path)
    errs, blind_errs = [], []
    for i in range(len(fixture_maps.target)):
        target, valid = fixture_maps.target[i], fixture_maps.valid[i]
        obs = _observation(target, valid, 0.05, seed=i)
        belief = rec.reconstruct(obs)
        assert belief.mean.shape == target.shape and (belief.uncertainty > 0).all()
        assert np.array_equal(belief.mean, rec.reconstruct(obs).mean)  # its own seeded draws of z
        errs.append(np.sqrt(np.mean((belief.mean - target)[valid] ** 2)))
        # what a model blind to the positions would say: the mean of the samples everywhere
        sample_mean = obs.radio[obs.radio_observed].mean()
        blind_errs.append(np.sqrt(np.mean((target[valid] - sample_mean) ** 2)))
    assert np.mean(errs) < np.mean(blind_errs)
    # it does not see the buildings: the same samples with and without the height map agree
    seen = replace(obs, height_m=fixture_maps.height[i], height_observed=np.ones(GRID.shape, bool))
    assert np.array_equal(rec.reconstruct(seen).mean, belief.mean)
    empty = replace(obs, radio=np.zeros_like(obs.radio), radio_count=np.zeros_like(obs.radio_count))
    assert np.isfinite(rec.reconstruct(empty).mean).all()
    with pytest.raises(FileNotFoundError, match="uram-sim train gp-att"):
        make_reconstructor("gp_att", model_path=tmp_path / "none.pt")


def test_gp_att_attention_tells_how_near_the_samples_are():
    from uram_sim.recon.gp_att import LaplaceAttention

    torch.manual_seed(0)
    attention = LaplaceAttention(8, 2)
    context = torch.tensor([[[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.9, 0.9, 0.0]]])
    h = torch.randn(1, 3, 8)
    targets = torch.tensor([[[0.0, 0.1, 0.0], [0.5, 0.0, 0.0], [-0.9, -0.9, 0.0]]])
    one = torch.tensor([[False, True, True]])
    view, near_one = attention(targets, context, h, one)
    assert view.shape == (1, 3, 8) and near_one.shape == (1, 3, 2)
    # nearness falls with the distance to the one sample, on every head
    assert (near_one[0, 0] > near_one[0, 1]).all() and (near_one[0, 1] > near_one[0, 2]).all()
    # a second sample close by raises it; to the short head (4 % of the map) a third one
    # far off adds nothing
    _, near_two = attention(targets, context, h, torch.tensor([[False, False, True]]))
    _, near_all = attention(targets, context, h, torch.tensor([[False, False, False]]))
    assert (near_two[0, 0] > near_one[0, 0]).all()
    assert torch.isclose(near_all[0, 0, 0], near_two[0, 0, 0], atol=1e-6)


def test_gp_att_ml_objective_scores_the_predictive_and_refuses_unknown_objectives():
    from uram_sim.recon.gp_att import ATTConfig, AttentiveNP, TrainingBatch, _nll, objective_elbo, objective_ml

    cfg = ATTConfig(dim=16, ml_samples=5)
    torch.manual_seed(0)
    model = AttentiveNP(cfg)
    context, targets = torch.rand(2, 3, 3) * 2 - 1, torch.rand(2, 4, 3) * 2 - 1
    c_val, t_val = torch.rand(2, 3), torch.rand(2, 4)
    c_pad = torch.tensor([[False, False, False], [False, True, True]])
    scored = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0]])
    ce, te = model.encode_position(context), model.encode_position(targets)
    batch = TrainingBatch(ce, c_val, c_pad, te, t_val, model.attend(ce, c_val, c_pad, te), scored)
    with torch.no_grad():
        model.decoder[0].weight[:, -cfg.latent :] = 0.0  # a decoder that ignores z
    # then the mixture over draws is one Gaussian per cell, whatever the draws
    mean, logvar = model.decode(te, batch.r, torch.zeros(2, cfg.latent))
    per_cell = ((_nll(t_val, mean, logvar) * scored).sum(1) / scored.sum(1)).mean()
    assert torch.isclose(objective_ml(model, cfg, batch), per_cell, atol=1e-5)
    # the ELBO adds the KL divergence of the posterior from the prior, which is never negative
    assert objective_elbo(model, cfg, batch) >= per_cell - 1e-5
    with pytest.raises(ValueError, match="objective"):
        ATTConfig(objective="map")


def test_gp_att_refuses_weights_of_another_network(tmp_path):
    from uram_sim.recon.gp_att import ATTConfig, AttentiveNP, save_gp_att

    model = AttentiveNP(ATTConfig(dim=16))
    model.decoder[0] = torch.nn.Linear(model.decoder[0].in_features - 4, 16)  # the decoder before nearness
    path = tmp_path / "old.pt"
    save_gp_att(model, path)
    with pytest.raises(ValueError, match="uram-sim train gp-att"):
        make_reconstructor("gp_att", model_path=path)


@pytest.mark.parametrize(
    ("loss", "sampling"), [("reference", "curriculum"), ("nll", "curriculum"), ("reference", "per_batch")]
)
def test_spectrum_surveying_trains_and_reconstructs(tmp_path, fixture_maps, loss, sampling):
    from uram_sim.recon.spectrum_surveying import (
        SpectrumSurveyingNet,
        SSConfig,
        save_spectrum_surveying,
        train_spectrum_surveying,
    )

    torch.manual_seed(0)
    net = SpectrumSurveyingNet(SSConfig(layers=2, width=4))
    mean, std = net(torch.rand(2, 4, 25, 25))
    assert mean.shape == std.shape == (2, 2, 25, 25) and (std > 0).all()
    assert not any("skip" in n for n, _ in net.named_modules())
    # the input reaches the output through all 26 convolutions at initialisation (with
    # torch's default initialisation the two maps differed by ~1e-9 and training collapsed)
    assert (mean[0] - mean[1]).abs().mean() > 1e-3
    cfg = SSConfig(layers=2, width=4, loss=loss, stages=((0.5, 2), (0.0, 1), (1.0, 1)), batch_size=4, sampling=sampling)
    with pytest.raises(ValueError, match="sampling must be one of"):
        SSConfig(sampling="per-epoch")
    out = tmp_path / "ss"
    tcfg = TrainConfig(batch_size=4)
    short = replace(cfg, stages=((0.5, 2), (0.0, 1), (1.0, 0)))
    train_spectrum_surveying(fixture_maps, GRID, short, train_cfg=tcfg, out_dir=out, val_fraction=0.5)
    with pytest.raises(ValueError, match=r"other settings.*--restart"):
        train_spectrum_surveying(fixture_maps, GRID, cfg, train_cfg=tcfg, out_dir=out, val_fraction=0.5)
    (out / "checkpoint.pt").unlink()
    _, full = train_spectrum_surveying(fixture_maps, GRID, cfg, train_cfg=tcfg, out_dir=out, val_fraction=0.5)
    # an interruption after epoch 2: the resumed run keeps epochs 1–2 and trains 3–4
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    torch.save({**ckpt, "log": ckpt["log"][:2]}, out / "checkpoint.pt")
    net, log = train_spectrum_surveying(fixture_maps, GRID, cfg, train_cfg=tcfg, out_dir=out, val_fraction=0.5)
    assert log[:2] == full[:2] and [r["epoch"] for r in log] == [1, 2, 3, 4]
    assert len((out / "log.csv").read_text().splitlines()) == 5
    assert [p.name for p in (out / "tensorboard").iterdir()] == ["events.out.tfevents.log"]
    assert len(log) == 4 and np.isfinite([r["loss"] for r in log]).all() and all("val_rmse" in r for r in log)
    save_spectrum_surveying(net, tmp_path / "ss.pt")
    belief = make_reconstructor("spectrum_surveying", model_path=tmp_path / "ss.pt").reconstruct(
        _observation(fixture_maps.target[0], fixture_maps.valid[0], 0.05)
    )
    assert belief.mean.shape == (2, 25, 25) and (belief.uncertainty > 0).all()


def test_predict_shares_the_stem_and_drops_out_in_place_as_plain_passes_would():
    """The S passes of ``predict`` (in groups, each with its generator seeded from the caller's;
    the stem's convolutions run once; dropout in place) give what the same groups of passes as
    plain batches give (dropout out of place) under the same masks, on one thread or two."""
    from uram_sim.recon.unet import PASS_GROUPS

    torch.manual_seed(0)
    net = BayesianUNet(UNetConfig(layers=2, width=8))
    x = torch.rand(6, 25, 25)
    x[2:4] = (torch.rand(2, 25, 25) < 0.05).float()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        mean, epistemic, aleatoric = net.predict(x, samples=5, generator=torch.Generator().manual_seed(3))
        torch.set_num_threads(1)
        alone = net.predict(x, samples=5, generator=torch.Generator().manual_seed(3))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip((mean, epistemic, aleatoric), alone, strict=True))
    seeds = torch.randint(0, 2**62, (PASS_GROUPS,), generator=torch.Generator().manual_seed(3)).tolist()
    net.eval()
    means, logvars = [], []
    with torch.enable_grad():
        inputs = net._with_fill(x[None])
        for count, seed in zip((3, 2), seeds, strict=True):
            net.set_mc(True, torch.Generator().manual_seed(seed))
            m, lv = net._body(inputs.expand(count, -1, -1, -1).contiguous(memory_format=torch.channels_last))
            means.append(m.detach())
            logvars.append(lv.detach())
    net.set_mc(False)
    reference = torch.cat(means)
    assert torch.allclose(mean, reference.mean(0), atol=1e-5)
    assert torch.allclose(epistemic, reference.var(0, unbiased=False), atol=1e-6) and (epistemic > 0).any()
    assert torch.allclose(aleatoric, torch.cat(logvars).exp().mean(0), rtol=1e-4)
