"""Do a run's parts fit its dataset? Asked before a benchmark or an episode spends time.

Trained parts answer the grid they were trained on. The Bayesian UNet and Spectrum Surveying
read the altitude layers as channels, so the shipped weights (4 layers of 50 × 50 cells of
``uram-150``) fail inside torch on a dataset with other layers, with an error about tensor
sizes that names neither the part nor the dataset; the PPO policy reads the environment's
observation (the uncertainty on the grid, the candidates), and stable-baselines3 refuses any
other shape. These checks turn that into an error that names the part, the dataset and how to
train the part for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.radio.dataset import dataset_dir, load_manifest
from uram_sim.radio.field import grid_from_doc
from uram_sim.recon.belief import Observation
from uram_sim.recon.registry import make_reconstructor


def empty_observation(grid: GridSpec) -> Observation:
    """An observation of ``grid`` with no radio sample and no height seen."""
    layers, (rows, cols) = len(grid.layer_heights_m), grid.shape
    return Observation(
        grid,
        np.zeros((layers, rows, cols), np.float32),
        np.zeros((layers, rows, cols), np.int32),
        np.zeros((rows, cols), np.float32),
        np.zeros((rows, cols), bool),
    )


def _grid_words(grid: GridSpec) -> str:
    layers, (rows, cols) = len(grid.layer_heights_m), grid.shape
    return f"{layers} altitude layers ({', '.join(f'{h:g}' for h in grid.layer_heights_m)} m) of {rows} × {cols} cells"


def check_answers_grid(spec: str, reconstructor: Any, observation: Observation, dataset: str) -> Any:
    """One call of ``reconstructor`` on ``observation`` (of dataset ``dataset``'s grid); its belief.

    Raises:
        ValueError: the call failed, or its belief is not on the observation's grid; the message
            names the reconstructor, the dataset's grid and how to train weights for it.
    """
    grid = observation.grid
    layers, (rows, cols) = len(grid.layer_heights_m), grid.shape
    where = f"reconstructor {spec!r} on dataset {dataset!r}, whose grid is {_grid_words(grid)}"
    fix = (
        "trained weights answer only the grid they were trained on; if these were trained on another, "
        "train them on this dataset "
        f"(`uram-sim train --help` lists the trainers, each with --dataset {dataset}) and pass "
        f"{spec.split('@')[0]}@<weights file>"
    )
    try:
        belief = reconstructor.reconstruct(observation)
    except Exception as err:
        raise ValueError(f"{where} failed ({type(err).__name__}: {err}); {fix}") from err
    if belief.mean.shape != (layers, rows, cols):
        raise ValueError(f"{where} answered a belief of shape {belief.mean.shape}; {fix}")
    return belief


def check_reconstructor_for_dataset(spec: str, dataset: str, **kwargs: Any) -> None:
    """:func:`check_answers_grid` for the reconstructor ``spec`` names, built with ``kwargs``, on
    an observation of dataset ``dataset``'s grid with no sample."""
    grid = grid_from_doc(load_manifest(dataset_dir(dataset))["grid"])
    check_answers_grid(spec, make_reconstructor(spec, **kwargs), empty_observation(grid), dataset)


def check_planner_reads(spec: str, planner: Any, observation_space: Any, dataset: str, grid: GridSpec) -> None:
    """A planner with a trained network (``planner.model.observation_space``: the PPO policy's)
    reads the observations of the environment whose ``observation_space`` is given; a planner
    without one reads any.

    Raises:
        ValueError: the shapes differ; the message names the planner, both shapes, the
            dataset's grid and how to train a policy for it.
    """
    trained = getattr(getattr(planner, "model", None), "observation_space", None)
    if trained is None:
        return
    shapes = {name: tuple(space.shape) for name, space in observation_space.spaces.items()}
    trained_shapes = {name: tuple(space.shape) for name, space in getattr(trained, "spaces", {}).items()}
    if shapes != trained_shapes:
        raise ValueError(
            f"planner {spec!r} was trained on observations {trained_shapes}, but dataset {dataset!r} (its grid is "
            f"{_grid_words(grid)}) with these settings gives {shapes}: the uncertainty is layers × rows × "
            "columns of the grid and the candidates are the environment's candidate count × 6; train a policy "
            f"for them (`uram-sim train policy --dataset {dataset}`) and pass {spec.split('@')[0]}@<model.zip>"
        )
