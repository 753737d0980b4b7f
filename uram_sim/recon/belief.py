"""What a reconstructor sees (:class:`Observation`) and what it returns (:class:`Belief`).

Both live on the field's grid, in the paper's normalised unit (path loss clipped to
[0, 150] dB and scaled to [0, 1], 1 = no loss; see :func:`uram_sim.radio.field.normalize_gain_db`).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.radio.field import CLIP_DB, denormalize_to_gain_db, normalize_gain_db

HEIGHT_SCALE_M = 100.0  # heights enter networks divided by this

# the central Gaussian intervals over which calibration is judged, and their half-widths in σ
CALIBRATION_LEVELS = np.linspace(0.05, 0.95, 10)
_HALF_WIDTHS = np.array([statistics.NormalDist().inv_cdf(0.5 + c / 2) for c in CALIBRATION_LEVELS])


def interval_coverage(z: np.ndarray, level: float) -> float:
    """Share of the standardised errors ``z = |error| / √U`` inside the central ``level`` interval."""
    return float(np.mean(z <= statistics.NormalDist().inv_cdf(0.5 + level / 2)))


def calibration_error(z: np.ndarray) -> float:
    """Expected calibration error of standardised errors ``z = |error| / √U``: the mean, over
    :data:`CALIBRATION_LEVELS`, of |coverage of the central Gaussian interval − its level|."""
    z = np.sort(np.asarray(z, dtype=np.float64).ravel())
    covered = np.searchsorted(z, _HALF_WIDTHS, side="right") / max(len(z), 1)
    return float(np.mean(np.abs(covered - CALIBRATION_LEVELS)))


@dataclass(frozen=True)
class Observation:
    """Everything the drone knows at a decision step, rasterised.

    Attributes:
        grid: The grid.
        radio: ``(layers, H, W)`` mean measured value per cell, normalised; 0 where unobserved.
        radio_count: ``(layers, H, W)`` measurements per cell (0 = unobserved).
        height_m: ``(H, W)`` building height seen so far [m]; 0 where unobserved.
        height_observed: ``(H, W)`` True where the camera saw the cell's top.
    """

    grid: GridSpec
    radio: np.ndarray
    radio_count: np.ndarray
    height_m: np.ndarray
    height_observed: np.ndarray

    @classmethod
    def from_gain_db(
        cls,
        grid: GridSpec,
        mean_gain_db: np.ndarray,
        count: np.ndarray,
        height_m: np.ndarray,
        height_observed: np.ndarray,
    ) -> Observation:
        """From rasterised measurements in dB (NaN where unobserved, as the rasteriser gives them)."""
        observed = np.asarray(count) > 0
        radio = np.where(observed, normalize_gain_db(np.nan_to_num(mean_gain_db, nan=-CLIP_DB)), 0.0)
        return cls(
            grid,
            radio.astype(np.float32),
            np.asarray(count, dtype=np.int32),
            np.where(height_observed, height_m, 0.0).astype(np.float32),
            np.asarray(height_observed, bool),
        )

    @property
    def radio_observed(self) -> np.ndarray:
        return self.radio_count > 0

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observed cells as points: ``(N, 3)`` cell-centre positions [m], values ``(N,)`` and counts ``(N,)``."""
        layer, row, col = np.nonzero(self.radio_observed)
        x0, y0 = self.grid.origin_m
        c = self.grid.cell_m
        pts = np.column_stack(
            [x0 + (col + 0.5) * c, y0 + (row + 0.5) * c, np.asarray(self.grid.layer_heights_m)[layer]]
        )
        return pts, self.radio[layer, row, col].astype(np.float64), self.radio_count[layer, row, col]

    def network_input(self) -> np.ndarray:
        """``(2·layers + 2, H, W)`` float32: radio values, radio masks, height / 100 m, height mask."""
        return np.concatenate(
            [
                self.radio,
                self.radio_observed.astype(np.float32),
                (self.height_m / HEIGHT_SCALE_M)[None],
                self.height_observed[None].astype(np.float32),
            ]
        ).astype(np.float32)


@dataclass(frozen=True)
class Belief:
    """A reconstructor's posterior over the radio map.

    Attributes:
        mean: ``(layers, H, W)`` predicted value, normalised.
        epistemic_var: ``(layers, H, W)`` model uncertainty (spread over MC samples), normalised².
        aleatoric_var: ``(layers, H, W)`` predicted noise variance, normalised².
        eta: Weight of the aleatoric part in :attr:`uncertainty` (calibrated per reconstructor).
    """

    mean: np.ndarray
    epistemic_var: np.ndarray
    aleatoric_var: np.ndarray
    eta: float = 1.0

    @property
    def uncertainty(self) -> np.ndarray:
        """``U = epistemic + η · aleatoric`` (paper Eq. for U_k), normalised²."""
        return self.epistemic_var + self.eta * self.aleatoric_var

    @property
    def mean_gain_db(self) -> np.ndarray:
        """The mean as path gain [dB] (clipped at −150 dB)."""
        return denormalize_to_gain_db(self.mean)

    def total_uncertainty(self, valid: np.ndarray | None = None) -> float:
        """Σ: the summed uncertainty over (valid) cells."""
        u = self.uncertainty
        return float(u[valid].sum() if valid is not None else u.sum())
