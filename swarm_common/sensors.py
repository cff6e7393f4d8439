"""Gas sensors on the UAV body (the paper's Fig. 4) and their noise (Section 5.3)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from missions import schema
from swarm_common.arrays import FloatArray, frozen_array, points_array
from swarm_common.plume import GaussianPlume, IntermittentPlume, Plume


def _unit_rows(directions: list[tuple[float, float, float]]) -> FloatArray:
    arr = np.array(directions, dtype=np.float64)
    unit: FloatArray = arr / np.linalg.norm(arr, axis=1, keepdims=True)
    return unit


def _edges12() -> FloatArray:
    """The 12 cube-edge directions (±1,±1,0), (±1,0,±1), (0,±1,±1)."""
    dirs: list[tuple[float, float, float]] = []
    for zero_axis in (2, 1, 0):
        for a, b in itertools.product((1.0, -1.0), repeat=2):
            d = [a, b]
            d.insert(zero_axis, 0.0)
            dirs.append((d[0], d[1], d[2]))
    return _unit_rows(dirs)


def _faces6() -> FloatArray:
    return np.vstack([np.eye(3), -np.eye(3)])


def _corners8() -> FloatArray:
    return _unit_rows([(a, b, c) for a, b, c in itertools.product((1.0, -1.0), repeat=3)])


def sensor_offsets(cfg: schema.Sensors) -> FloatArray:
    """(k, 3) sensor positions (east, north, up) relative to the body centre, metres.

    edges12, faces6 and corners8 are unit directions times ``body_radius``; custom is
    ``cfg.offsets`` as given.
    """
    if cfg.layout == "custom":
        if cfg.offsets is None:
            raise ValueError("sensors.offsets: layout custom needs offsets")
        return frozen_array(cfg.offsets, (None, 3), "sensors.offsets")
    layouts = {"edges12": _edges12, "faces6": _faces6, "corners8": _corners8}
    return frozen_array(layouts[cfg.layout]() * cfg.body_radius, (None, 3), "sensor_offsets")


def body_spread(
    plume: Plume, source: npt.ArrayLike, offsets: npt.ArrayLike, distance: float
) -> float:
    """Max - min of the true readings of a body ``distance`` metres from ``source`` (3,).

    The body is at the source's height, displaced horizontally: downwind for a Gaussian
    plume and for an intermittent one in wind, east otherwise (the isotropic field looks
    the same in every direction).
    """
    centre = frozen_array(source, (3,), "source")
    offs = points_array(offsets, 3, "offsets")
    direction = np.array([1.0, 0.0, 0.0])
    if isinstance(plume, GaussianPlume):
        direction[:2] = plume.downwind
    elif isinstance(plume, IntermittentPlume) and plume.wind_speed > 0:
        direction[:2] = plume.wind / plume.wind_speed
    readings = plume.concentration(centre + distance * direction + offs)
    return float(readings.max() - readings.min())


def noise_std(
    cfg: schema.Sensors, plume: Plume, source: npt.ArrayLike, offsets: npt.ArrayLike
) -> float:
    """Standard deviation of the reading noise, concentration units.

    sqrt(noise_variance), times the body spread at ``noise_reference_distance`` from
    ``source`` when ``noise_units`` is body_spread (so the paper's 0-0.6 sweep means the
    same for any plume strength).
    """
    std = math.sqrt(cfg.noise_variance)
    if cfg.noise_units == "body_spread":
        std *= body_spread(plume, source, offsets, cfg.noise_reference_distance)
    return std


DETECTION_NOISE_SIGMAS = 3.0
"""The automatic detection level is this many standard deviations of the mean reading..."""
DETECTION_ARRIVAL_FRACTION = 1e-3
"""...and at least this share of the arrival level (still air, no noise: the plume's edge)."""


def detection_level(cfg: schema.Sensors, noise_std: float, arrival: float) -> float:
    """Mean reading above which a UAV has detected gas: ``cfg.detection_threshold``, or
    auto: the larger of 3 standard deviations of the mean of the readings' noise and 1/1000
    of the ``arrival`` level."""
    if cfg.detection_threshold != "auto":
        return float(cfg.detection_threshold)
    n_sensors = sensor_offsets(cfg).shape[0]
    return max(
        DETECTION_NOISE_SIGMAS * noise_std / math.sqrt(n_sensors),
        DETECTION_ARRIVAL_FRACTION * arrival,
    )


@dataclass(frozen=True, eq=False)
class GasSensors:
    """k gas sensors fixed to each body, with additive zero-mean Gaussian noise."""

    offsets: FloatArray
    """(k, 3) sensor offsets from the body centre (east, north, up), metres."""
    noise_std: float
    """Standard deviation of the noise on every reading, concentration units."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "offsets", frozen_array(self.offsets, (None, 3), "offsets"))
        if not self.noise_std >= 0:
            raise ValueError(f"GasSensors.noise_std: must be >= 0, got {self.noise_std}")

    @property
    def n_sensors(self) -> int:
        """k."""
        return int(self.offsets.shape[0])

    def read(self, plume: Plume, positions: npt.ArrayLike, rng: np.random.Generator) -> FloatArray:
        """Noisy readings of bodies at (n, 3) ENU positions: (n, k).

        Noise is drawn even when ``noise_std`` is 0, so the generator's stream (and all
        that follows from it) does not depend on the noise level. An intermittent plume is
        sampled (hits), the others read their mean concentration.
        """
        pos = points_array(positions, 3, "positions")
        n, k = pos.shape[0], self.n_sensors
        points = (pos[:, None, :] + self.offsets[None, :, :]).reshape(n * k, 3)
        if isinstance(plume, IntermittentPlume):
            truth = plume.sample(points, rng).reshape(n, k)
        else:
            truth = plume.concentration(points).reshape(n, k)
        noisy: FloatArray = truth + self.noise_std * rng.standard_normal((n, k))
        return noisy
