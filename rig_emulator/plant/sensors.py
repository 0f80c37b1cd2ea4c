"""Encoders and strain gauges of the emulated rig.

Every random draw comes from an explicit ``numpy.random.Generator``. Draws are taken in blocks
with a fixed layout per sample, so a run is the same for a seed whether it is stepped one sample
at a time or in batches of any size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from estimator_core._jit import njit
from estimator_core.params import ParameterError

N_NORMAL = 8  # per sample: 2 encoder noise, 3 gauge noise, 3 offset increments
N_UNIFORM = 12  # per sample: 3 outlier arrivals, 3 amplitudes, 3 signs, 3 durations
_BLOCK = 4096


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
        """No noise, no quantisation, no offset, no outliers."""
        return cls(encoder_resolution=0.0, encoder_sigma=0.0, sigma_kappa=0.0,
                   offset_initial=0.0, offset_walk=0.0, outlier_rate=0.0)

    @classmethod
    def profile(cls, name: str) -> SensorParameters:
        if name == "default":
            return cls()
        if name == "clean":
            return cls.clean()
        raise ParameterError(f"sensor profile must be 'default' or 'clean', got {name!r}")

    def as_array(self, T: float) -> np.ndarray:
        return np.array([
            self.encoder_resolution, self.encoder_sigma, self.sigma_kappa,
            self.offset_walk * math.sqrt(T), 1.0 - math.exp(-self.outlier_rate * T),
            self.outlier_min, self.outlier_max, float(self.outlier_min_samples),
            float(self.outlier_max_samples),
        ])


@njit
def sensor_sample(s, kappa, offset, outlier_left, outlier_value, normals, uniforms, p):
    """One sample of encoder and gauge readings; updates offset and outlier state in place."""
    s_meas = np.empty(2)
    k_meas = np.empty(kappa.shape[0])
    sensor_sample_into(s, kappa, offset, outlier_left, outlier_value, normals, uniforms, p,
                       s_meas, k_meas)
    return s_meas, k_meas


@njit
def sensor_sample_into(s, kappa, offset, outlier_left, outlier_value, normals, uniforms, p,
                       s_meas, k_meas):
    """:func:`sensor_sample` writing into s_meas (2,) and k_meas (n_gauges,)."""
    n_g = kappa.shape[0]
    for i in range(2):
        v = s[i] + p[1] * normals[i]
        if p[0] > 0.0:
            v = np.round(v / p[0]) * p[0]
        s_meas[i] = v
    for g in range(n_g):
        offset[g] += p[3] * normals[5 + g]
        if outlier_left[g] == 0 and uniforms[g] < p[4]:
            amp = p[5] + (p[6] - p[5]) * uniforms[3 + g]
            sign = 1.0 if uniforms[6 + g] < 0.5 else -1.0
            span = int(p[8] - p[7] + 1.0)
            outlier_left[g] = int(p[7]) + min(int(uniforms[9 + g] * span), span - 1)
            outlier_value[g] = sign * amp * p[2]
        out = 0.0
        if outlier_left[g] > 0:
            out = outlier_value[g]
            outlier_left[g] -= 1
        k_meas[g] = kappa[g] + offset[g] + p[2] * normals[2 + g] + out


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
