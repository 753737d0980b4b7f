"""The spectrum scanner: samples of the radio field along the path the drone actually flew.

At a fixed rate the scanner reads the field at the drone's position (trilinear
interpolation between cell centres and layers), adds Gaussian measurement noise [dB],
quantises the received power and censors it at a sensitivity floor. Every sample keeps
its time, 3D position and value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uram_sim.radio.field import RadioField


@dataclass(frozen=True)
class ScannerConfig:
    """Settings of the spectrum scanner.

    Attributes:
        rate_hz: Samples per second of flight [Hz].
        noise_std_db: Standard deviation of the measurement noise [dB]; 0 for none.
        quantization_db: Step of the reported power [dB]; 0 for none.
        sensitivity_dbm: Weakest power the scanner reports [dBm]; weaker readings are
            reported at this floor and flagged.
        no_ray_db: Path gain used for cells no ray reached when interpolating [dB].
    """

    rate_hz: float = 10.0
    noise_std_db: float = 2.0
    quantization_db: float = 1.0
    sensitivity_dbm: float = -120.0
    no_ray_db: float = -200.0

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        if self.noise_std_db < 0 or self.quantization_db < 0:
            raise ValueError(
                f"noise_std_db and quantization_db must be >= 0, got {self.noise_std_db!r}, {self.quantization_db!r}"
            )


@dataclass(frozen=True)
class Measurements:
    """Scanner samples.

    Attributes:
        t_s: Sample times [s] (N,).
        position_m: Sample positions [m] (N, 3).
        power_dbm: Reported received power [dBm] (N,).
        gain_db: Reported path gain [dB] = power − transmit power (N,).
        below_floor: True where the reading was censored at the sensitivity floor (N,).
    """

    t_s: np.ndarray
    position_m: np.ndarray
    power_dbm: np.ndarray
    gain_db: np.ndarray
    below_floor: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def empty(cls) -> Measurements:
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, bool))

    @classmethod
    def concatenate(cls, parts: list[Measurements]) -> Measurements:
        if not parts:
            return cls.empty()
        return cls(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("t_s", "position_m", "power_dbm", "gain_db", "below_floor")
            )
        )


def interpolate_field(
    field: RadioField, points_m: np.ndarray, valid: np.ndarray | None = None, no_ray_db: float = -200.0
) -> np.ndarray:
    """Path gain [dB] at ``points_m`` ``(N, 3)`` by trilinear interpolation (see
    :meth:`GridSpec.interpolate`); no-ray cells count as ``no_ray_db``."""
    values = np.where(np.isfinite(field.gain_db), field.gain_db, no_ray_db)
    return field.grid.interpolate(values, points_m, valid)


def sample_times(t_start_s: float, t_end_s: float, rate_hz: float) -> np.ndarray:
    """The scanner's clock ticks in ``[t_start_s, t_end_s)`` (multiples of ``1 / rate_hz``), so
    consecutive segments of one flight never sample the same instant twice."""
    k0 = math.ceil(t_start_s * rate_hz - 1e-9)
    k1 = math.ceil(t_end_s * rate_hz - 1e-9)
    return np.arange(k0, k1) / rate_hz


class SpectrumScanner:
    """Samples one field along flown trajectories.

    Args:
        field: The radio field of the transmitter being mapped.
        config: Scanner settings.
        valid: ``(layers, H, W)`` cells outside buildings (see :func:`uram_sim.radio.field.valid_cells`).
        rng: Source of the measurement noise.
    """

    def __init__(
        self,
        field: RadioField,
        config: ScannerConfig | None = None,
        valid: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.field = field
        self.config = config or ScannerConfig()
        self.valid = valid
        self.rng = rng or np.random.default_rng(0)
        self.tx_power_dbm = float(
            field.metadata.get("tx_power_dbm", field.metadata.get("radio", {}).get("tx_power_dbm", 0.0))
        )

    def true_gain_db(self, points_m: np.ndarray) -> np.ndarray:
        """Noise-free path gain [dB] at points ``(N, 3)``."""
        return interpolate_field(self.field, points_m, self.valid, self.config.no_ray_db)

    def sample(
        self, t_s: np.ndarray, pos_m: np.ndarray, t_start_s: float | None = None, t_end_s: float | None = None
    ) -> Measurements:
        """Samples along a trajectory given by times ``t_s`` (N,) and positions ``pos_m`` (N, 3).

        The scanner's ticks in ``[t_start_s, t_end_s)`` (default: the trajectory's span) are
        read at the linearly interpolated position.
        """
        t_s = np.asarray(t_s, dtype=float)
        pos_m = np.asarray(pos_m, dtype=float)
        if len(t_s) == 0:
            return Measurements.empty()
        cfg = self.config
        start = t_s[0] if t_start_s is None else t_start_s
        end = t_s[-1] + 1e-9 if t_end_s is None else t_end_s  # by default the last instant is sampled too
        ticks = sample_times(start, end, cfg.rate_hz)
        ticks = ticks[(ticks >= t_s[0] - 1e-9) & (ticks <= t_s[-1] + 1e-9)]
        points = np.column_stack([np.interp(ticks, t_s, pos_m[:, k]) for k in range(3)])
        power = self.tx_power_dbm + self.true_gain_db(points)
        if cfg.noise_std_db > 0:
            power = power + self.rng.normal(0.0, cfg.noise_std_db, size=len(power))
        if cfg.quantization_db > 0:
            power = np.round(power / cfg.quantization_db) * cfg.quantization_db
        below = power < cfg.sensitivity_dbm
        power = np.where(below, cfg.sensitivity_dbm, power)
        return Measurements(ticks, points, power, power - self.tx_power_dbm, below)
