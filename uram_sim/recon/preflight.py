"""Does a reconstructor answer a dataset's grid? Asked before a benchmark or an episode spends time.

A reconstructor with trained weights answers the grid it was trained on: the Bayesian UNet and
Spectrum Surveying read the altitude layers as channels, so the shipped weights (4 layers of
50 × 50 cells of ``uram-150``) fail inside torch on a dataset with other layers, with an error
about tensor sizes that names neither the reconstructor nor the dataset. The check turns that
into one that does, and says how to get weights for the dataset.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.recon.belief import Observation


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


def check_answers_grid(spec: str, reconstructor: Any, observation: Observation, dataset: str) -> Any:
    """One call of ``reconstructor`` on ``observation`` (of dataset ``dataset``'s grid); its belief.

    Raises:
        ValueError: the call failed, or its belief is not on the observation's grid; the message
            names the reconstructor, the dataset's grid and how to train weights for it.
    """
    grid = observation.grid
    layers, (rows, cols) = len(grid.layer_heights_m), grid.shape
    where = (
        f"reconstructor {spec!r} on dataset {dataset!r}, whose grid is {layers} altitude layers "
        f"({', '.join(f'{h:g}' for h in grid.layer_heights_m)} m) of {rows} × {cols} cells"
    )
    fix = (
        "trained weights answer only the grid they were trained on: train them on this dataset "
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
