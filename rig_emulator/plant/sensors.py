"""Encoders and strain gauges of the emulated rig.

Every random draw comes from an explicit ``numpy.random.Generator``. Draws are taken in blocks
with a fixed layout per sample, so a run is the same for a seed whether it is stepped one sample
at a time or in batches of any size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from estimator_core._jit import njit
from estimator_core.params import ParameterError
from rig_emulator.plant.faults import analog_fault, digital_faults_into, encoder_fault

N_NORMAL = 8  # per sample: 2 encoder noise, 3 gauge noise, 3 offset increments
N_UNIFORM = 12  # per sample: 3 outlier arrivals, 3 amplitudes, 3 signs, 3 durations
_BLOCK = 4096

# indices into the sensor parameter vector of :meth:`SensorParameters.as_array`
(SP_ENCODER_RESOLUTION, SP_ENCODER_SIGMA, SP_SIGMA_KAPPA, SP_OFFSET_STEP, SP_OUTLIER_PROBABILITY,
 SP_OUTLIER_MIN, SP_OUTLIER_MAX, SP_OUTLIER_MIN_SAMPLES, SP_OUTLIER_MAX_SAMPLES,
 SP_GAUGE_RESOLUTION) = range(10)


@dataclass(frozen=True)
class SensorParameters:
    """Sensor imperfections (SI units; curvature in 1/m)."""

    encoder_resolution: float = 1e-6  # m, quantisation step
    encoder_sigma: float = 1e-6  # m, white noise before quantisation
    sigma_kappa: float = 1e-3  # 1/m, gauge white noise
    offset_initial: float = 2e-3  # 1/m, initial zero offset ~ U(-a, a)
    offset_walk: float = 1e-3  # 1/m per sqrt(s), random-walk intensity of the offset
    outlier_rate: float = 2.0  # 1/s, Poisson rate per gauge
    outlier_min: float = 10.0  # amplitude range in units of sigma_kappa
    outlier_max: float = 30.0
    outlier_min_samples: int = 1
    outlier_max_samples: int = 4
    gauge_resolution: float = 1e-5  # 1/m, the gauge ADC's quantisation step (0.01 sigma_kappa)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"SensorParameters.{f.name} must be a finite number >= 0, "
                                     f"got {v!r}")
        if self.outlier_max < self.outlier_min:
            raise ParameterError("SensorParameters.outlier_max must be >= outlier_min")
        if not (isinstance(self.outlier_min_samples, int)
                and isinstance(self.outlier_max_samples, int)
                and 1 <= self.outlier_min_samples <= self.outlier_max_samples):
            raise ParameterError("outlier durations must be integers with "
                                 "1 <= outlier_min_samples <= outlier_max_samples")

    @classmethod
    def clean(cls) -> SensorParameters:
        """No noise, no quantisation, no offset, no outliers: exact readings."""
        return cls(encoder_resolution=0.0, encoder_sigma=0.0, sigma_kappa=0.0,
                   offset_initial=0.0, offset_walk=0.0, outlier_rate=0.0, gauge_resolution=0.0)

    @classmethod
    def profile(cls, name: str) -> SensorParameters:
        if name == "default":
            return cls()
        if name == "clean":
            return cls.clean()
        raise ParameterError(f"sensor profile must be 'default' or 'clean', got {name!r}")

    def as_array(self, T: float) -> np.ndarray:
        """The kernel's parameter vector (indices ``SP_*``): per sample, the offset's random-walk
        step sigma and the probability of an outlier arrival."""
        p = np.empty(10)
        p[SP_ENCODER_RESOLUTION] = self.encoder_resolution
        p[SP_ENCODER_SIGMA] = self.encoder_sigma
        p[SP_SIGMA_KAPPA] = self.sigma_kappa
        p[SP_OFFSET_STEP] = self.offset_walk * math.sqrt(T)
        p[SP_OUTLIER_PROBABILITY] = 1.0 - math.exp(-self.outlier_rate * T)
        p[SP_OUTLIER_MIN] = self.outlier_min
        p[SP_OUTLIER_MAX] = self.outlier_max
        p[SP_OUTLIER_MIN_SAMPLES] = float(self.outlier_min_samples)
        p[SP_OUTLIER_MAX_SAMPLES] = float(self.outlier_max_samples)
        p[SP_GAUGE_RESOLUTION] = self.gauge_resolution
        return p


class SensorState(NamedTuple):
    """State of the sensors between samples: the gauges' zero offsets and their outliers."""

    offset: np.ndarray  # (n_gauges,) current zero offset [1/m]
    outlier_left: np.ndarray  # (n_gauges,) int64 samples the current outlier still lasts
    outlier_value: np.ndarray  # (n_gauges,) its value [1/m]


@njit
def sensor_sample(s, kappa, state, faults, normals, uniforms, p):
    """One sample of encoder and gauge readings; updates ``state`` (a :class:`SensorState`)
    and ``faults`` (a :class:`~rig_emulator.plant.faults.FaultState`) in place."""
    s_meas = np.empty(2)
    k_meas = np.empty(kappa.shape[0])
    sensor_sample_into(s, kappa, state, faults, normals, uniforms, p, s_meas, k_meas)
    return s_meas, k_meas


@njit
def sensor_sample_into(s, kappa, state, faults, normals, uniforms, p, s_meas, k_meas):
    """:func:`sensor_sample` writing into s_meas (2,) and k_meas (n_gauges,): quantised noisy
    encoders; gauges with a random-walk zero offset, white noise, outliers of random
    amplitude, sign and duration and the ADC's quantisation (layout of ``normals`` and
    ``uniforms``: see N_NORMAL, N_UNIFORM); then the injected faults of sample
    ``faults.clock[0]`` (:mod:`rig_emulator.plant.faults`)."""
    n_g = kappa.shape[0]
    offset = state.offset
    outlier_left = state.outlier_left
    outlier_value = state.outlier_value
    resolution = p[SP_ENCODER_RESOLUTION]
    sigma_kappa = p[SP_SIGMA_KAPPA]
    gauge_resolution = p[SP_GAUGE_RESOLUTION]
    j = faults.clock[0]
    for i in range(2):
        v = s[i] + p[SP_ENCODER_SIGMA] * normals[i] + encoder_fault(faults, j, i)
        if resolution > 0.0:
            v = np.round(v / resolution) * resolution
        s_meas[i] = v
    for g in range(n_g):
        offset[g] += p[SP_OFFSET_STEP] * normals[5 + g]
        if outlier_left[g] == 0 and uniforms[g] < p[SP_OUTLIER_PROBABILITY]:
            lo = p[SP_OUTLIER_MIN]
            amp = lo + (p[SP_OUTLIER_MAX] - lo) * uniforms[3 + g]
            sign = 1.0 if uniforms[6 + g] < 0.5 else -1.0
            shortest = p[SP_OUTLIER_MIN_SAMPLES]
            span = int(p[SP_OUTLIER_MAX_SAMPLES] - shortest + 1.0)
            outlier_left[g] = int(shortest) + min(int(uniforms[9 + g] * span), span - 1)
            outlier_value[g] = sign * amp * sigma_kappa
        out = 0.0
        if outlier_left[g] > 0:
            out = outlier_value[g]
            outlier_left[g] -= 1
        v = (kappa[g] + offset[g] + sigma_kappa * normals[2 + g] + out
             + analog_fault(faults, j, g))
        if gauge_resolution > 0.0:
            v = np.round(v / gauge_resolution) * gauge_resolution
        k_meas[g] = v
    digital_faults_into(faults, j, s_meas, k_meas)


class SensorNoise:
    """Seeded source of the per-sample random numbers, consumed in a fixed order."""

    def __init__(self, rng: np.random.Generator):
        if not isinstance(rng, np.random.Generator):
            raise TypeError("SensorNoise needs a numpy.random.Generator")
        self._rng = rng
        self._normals = np.empty((0, N_NORMAL))
        self._uniforms = np.empty((0, N_UNIFORM))
        self._pos = 0

    def take(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next n rows of normals (n, 8) and uniforms (n, 12)."""
        out_n = np.empty((n, N_NORMAL))
        out_u = np.empty((n, N_UNIFORM))
        done = 0
        while done < n:
            if self._pos >= self._normals.shape[0]:
                self._normals = self._rng.standard_normal((_BLOCK, N_NORMAL))
                self._uniforms = self._rng.random((_BLOCK, N_UNIFORM))
                self._pos = 0
            m = min(n - done, self._normals.shape[0] - self._pos)
            out_n[done:done + m] = self._normals[self._pos:self._pos + m]
            out_u[done:done + m] = self._uniforms[self._pos:self._pos + m]
            self._pos += m
            done += m
        return out_n, out_u

    def initial_offsets(self, n_gauges: int, amplitude: float) -> np.ndarray:
        return self._rng.uniform(-amplitude, amplitude, n_gauges) if amplitude > 0 else \
            np.zeros(n_gauges)


@njit
def sensor_batch_into(S, K, state, faults, normals, uniforms, p, s_meas, k_meas):
    """:func:`sensor_sample_into` for every row of the true drive positions S (N, 2) and
    curvatures K (N, n_gauges), the rows being samples faults.clock[0], +1, ..."""
    for k in range(S.shape[0]):
        sensor_sample_into(S[k], K[k], state, faults, normals[k], uniforms[k], p, s_meas[k],
                           k_meas[k])
        faults.clock[0] += 1
