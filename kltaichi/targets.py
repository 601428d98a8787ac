"""Target densities φ_d = N(μ_d(t), Σ_d(t)) and their schedules in time (docs/model.md §1, §7). Pure NumPy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TargetState:
    """μ_d [2], Σ_d [2, 2], μ̇_d [2], Σ̇_d [2, 2] at one instant (eq. 4.7)."""

    mean: np.ndarray
    cov: np.ndarray
    mean_rate: np.ndarray
    cov_rate: np.ndarray


def covariance(sigma_x: float, sigma_y: float, rho: float) -> np.ndarray:
    """Σ = [[σx², ρσxσy], [ρσxσy, σy²]] (docs/model.md §1)."""
    c = rho * sigma_x * sigma_y
    return np.array([[sigma_x ** 2, c], [c, sigma_y ** 2]])


def covariance_rate(sigma_x, sigma_y, rho, dsx, dsy, drho) -> np.ndarray:
    """Σ̇ for σx, σy, ρ moving at rates dsx, dsy, drho (product rule on :func:`covariance`)."""
    c = drho * sigma_x * sigma_y + rho * (dsx * sigma_y + sigma_x * dsy)
    return np.array([[2 * sigma_x * dsx, c], [c, 2 * sigma_y * dsy]])


@dataclass(frozen=True)
class StaticTarget:
    """A target that does not move (thesis 5.1): rates are zero."""

    mean: np.ndarray
    cov: np.ndarray

    def at(self, t: float) -> TargetState:
        return TargetState(np.asarray(self.mean, float), np.asarray(self.cov, float), np.zeros(2), np.zeros((2, 2)))

    @property
    def moving(self) -> bool:
        return False


@dataclass(frozen=True)
class GaussianPose:
    """μ, σx, σy, ρ of a Gaussian: one key frame of a schedule."""

    mean: tuple[float, float]
    sigma_x: float
    sigma_y: float
    rho: float

    def as_array(self) -> np.ndarray:
        return np.array([self.mean[0], self.mean[1], self.sigma_x, self.sigma_y, self.rho], dtype=float)


@dataclass(frozen=True)
class LinearSchedule:
    """μ_d, σx, σy, ρ moving linearly in t from ``start`` (at t0) to ``end`` (at t0 + duration), thesis 5.2.1.

    Before t0 and after t0 + duration the target is held at the nearest key frame with zero rates;
    at the end instant itself the one-sided (right) derivative, zero, is returned.
    """

    start: GaussianPose
    end: GaussianPose
    duration: float
    t0: float = 0.0

    @property
    def moving(self) -> bool:
        return True

    def at(self, t: float) -> TargetState:
        a, b = self.start.as_array(), self.end.as_array()
        s = (t - self.t0) / self.duration
        active = 0.0 <= s < 1.0
        s = min(max(s, 0.0), 1.0)
        mx, my, sx, sy, rho = a + s * (b - a)
        rate = (b - a) / self.duration if active else np.zeros(5)
        return TargetState(mean=np.array([mx, my]), cov=covariance(sx, sy, rho), mean_rate=rate[:2].copy(),
                           cov_rate=covariance_rate(sx, sy, rho, rate[2], rate[3], rate[4]))


class CallableTarget:
    """A target given from Python as any callable ``t -> (mean, cov, mean_rate, cov_rate)`` (seconds to μ_d [2],
    Σ_d [2, 2], μ̇_d [2], Σ̇_d [2, 2]; the rates may be omitted, for a target that does not move). Each value is
    checked when it is asked for: a wrong shape, a non-finite value or a covariance that is not SPD is a
    ``ValueError`` naming the time and the part."""

    def __init__(self, fn):
        if not callable(fn):
            raise TypeError(f"target: expected a callable t -> (mean, cov[, mean_rate, cov_rate]), got {fn!r}")
        self.fn = fn

    def at(self, t: float) -> TargetState:
        value = self.fn(float(t))
        if not isinstance(value, (tuple, list)) or len(value) not in (2, 4):
            raise ValueError(f"target({t:g}): must return (mean, cov) or (mean, cov, mean_rate, cov_rate)")
        parts = [np.asarray(v, dtype=float) for v in value]
        if len(parts) == 2:
            parts += [np.zeros(2), np.zeros((2, 2))]
        for name, v, shape in zip(("mean", "cov", "mean_rate", "cov_rate"), parts, ((2,), (2, 2), (2,), (2, 2))):
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise ValueError(f"target({t:g}): {name} must be finite with shape {shape}, got {v.tolist()}")
        cov = parts[1]
        if not (np.allclose(cov, cov.T) and cov[0, 0] > 0 and np.linalg.det(cov) > 0):
            raise ValueError(f"target({t:g}): cov must be symmetric positive definite, got {cov.tolist()}")
        return TargetState(*parts)
