"""The downward range sensor: MuJoCo's ray cast plus the behaviour of a real sensor.

MuJoCo's own `rangefinder` sensor casts one exact ray along the site's z axis (its `noise`
attribute is never applied, and it returns -1 on a miss). A real sensor differs:
- its beam is a cone (the paper's IR sensor: 3 degrees) and it reports roughly the nearest
  surface inside it: we cast the axis plus a ring of rays on the cone's edge and take the
  nearest hit (`cone_directions`, cast by `twin.sim.Sim.cast_rays` with `mj_multiRay`,
  excluding the vehicle's own body);
- it has Gaussian noise, a minimum and maximum range outside which it reports nothing, and
  random dropouts (`apply_sensor_model`, a pure function of the exact distances and a
  Generator).

Readings outside the limits or dropped are NaN with valid=False.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RangefinderConfig:
    """A range sensor.

    sigma: Gaussian noise std of a reading, m (>= 0).
    cone_deg: full beam angle, degrees (>= 0; 0 casts the axis only).
    n_ring: rays on the cone's edge around the axis (>= 0; ignored for a zero cone).
    min_range, max_range: valid reading limits, m (0 <= min < max).
    dropout: probability that a reading is lost, [0, 1).
    rate_hz: readings a second of flight, Hz (> 0; 20 Hz, the low end of real downward
        rangefinders and lidars).
    name: label for logs.
    """

    sigma: float = 0.02
    cone_deg: float = 3.0
    n_ring: int = 6
    min_range: float = 0.05
    max_range: float = 10.0
    dropout: float = 0.01
    rate_hz: float = 20.0
    name: str = "laser"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"rangefinder sigma must be >= 0 m, got {self.sigma}")
        if not (np.isfinite(self.cone_deg) and 0 <= self.cone_deg < 90):
            raise ValueError(f"rangefinder cone must be in [0, 90) degrees, got {self.cone_deg}")
        if int(self.n_ring) != self.n_ring or self.n_ring < 0:
            raise ValueError(f"rangefinder n_ring must be a non-negative integer, "
                             f"got {self.n_ring}")
        if not (0 <= self.min_range < self.max_range and np.isfinite(self.max_range)):
            raise ValueError(f"rangefinder needs 0 <= min_range < max_range, got "
                             f"{self.min_range}, {self.max_range}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"rangefinder dropout must be in [0, 1), got {self.dropout}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rangefinder rate must be > 0 Hz, got {self.rate_hz}")

    @classmethod
    def laser(cls, **overrides: float) -> RangefinderConfig:
        """The default: a small time-of-flight / laser sensor, 2 cm noise, 0.05-10 m."""
        return cls(**overrides)

    @classmethod
    def ir(cls, **overrides: float) -> RangefinderConfig:
        """An infra-red triangulation sensor like the paper's (Sharp GP2Y0A710K-class):
        4 cm noise, 3 degree beam, 1-5.5 m, more dropouts."""
        params = dict(sigma=0.04, cone_deg=3.0, min_range=1.0, max_range=5.5, dropout=0.03,
                      name="ir")
        params.update(overrides)
        return cls(**params)


PRESETS = {"laser": RangefinderConfig.laser, "ir": RangefinderConfig.ir}


def cone_directions(config: RangefinderConfig) -> np.ndarray:
    """Unit ray directions in the sensor frame (+z is the axis): the axis first, then
    n_ring rays at half the cone angle, evenly around it. Shape (1 + n_ring, 3) (or (1, 3)
    for a zero cone)."""
    axis = np.array([[0.0, 0.0, 1.0]])
    if config.cone_deg == 0 or config.n_ring == 0:
        return axis
    half = np.radians(config.cone_deg) / 2
    phi = 2 * np.pi * np.arange(config.n_ring) / config.n_ring
    ring = np.column_stack([np.sin(half) * np.cos(phi), np.sin(half) * np.sin(phi),
                            np.full(config.n_ring, np.cos(half))])
    return np.vstack([axis, ring])


def nearest_hit(distances: np.ndarray) -> np.ndarray:
    """The nearest hit of each reading's rays: distances m, shape (..., n_rays), -1 for a
    miss -> shape (...), NaN where every ray missed."""
    d = np.where(np.asarray(distances) >= 0, distances, np.inf)
    near = d.min(axis=-1)
    return np.where(np.isfinite(near), near, np.nan)


@dataclass(frozen=True)
class RangeReading:
    """Sensor output. range_m: m, NaN where invalid; valid: bool; both shape (n,)."""

    range_m: np.ndarray
    valid: np.ndarray


def apply_sensor_model(distances: np.ndarray, config: RangefinderConfig,
                       rng: np.random.Generator) -> RangeReading:
    """Real-sensor readings from exact ray distances (m, shape (n, n_rays), -1 = miss).

    The same number of draws is taken whatever the distances (one normal and one uniform
    per reading), so a seed gives the same noise sequence on any terrain.
    """
    distances = np.atleast_2d(distances)
    return SensorNoise.draw(len(distances), config, rng).apply(distances, config)


@dataclass(frozen=True)
class SensorNoise:
    """The random part of n readings, drawn before they are taken, so that each can be
    modelled the moment it is (the twin's minimum-height failsafe reads them in flight) with
    the draws `apply_sensor_model` takes for all n at once.

    noise: m (n,). lost: dropped readings (n,).
    """

    noise: np.ndarray
    lost: np.ndarray

    @classmethod
    def draw(cls, n: int, config: RangefinderConfig, rng: np.random.Generator) -> SensorNoise:
        """n readings' draws: n normals, then n uniforms."""
        noise = rng.standard_normal(n) * config.sigma
        return cls(noise, rng.random(n) < config.dropout)

    def apply(self, distances: np.ndarray, config: RangefinderConfig,
              rows: slice = slice(None)) -> RangeReading:
        """The readings `rows` of the n, from their exact ray distances (m, (len(rows),
        n_rays), -1 = miss)."""
        exact = nearest_hit(np.atleast_2d(distances))
        measured = exact + self.noise[rows]
        valid = (np.isfinite(measured) & (exact >= config.min_range)
                 & (exact <= config.max_range) & ~self.lost[rows])
        return RangeReading(np.where(valid, measured, np.nan), valid)
