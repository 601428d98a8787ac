"""Target densities φ_d = N(μ_d(t), Σ_d(t)) and their schedules in time (docs/model.md §1, §7). Pure NumPy."""

from __future__ import annotations

import math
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


@dataclass(frozen=True)
class Keyframe:
    """One key frame of a designed target motion: at time ``t`` (s) the mean, and either the standard
    deviations ``sigma_x``, ``sigma_y`` and correlation ``rho``, or the ``semi_axes`` [a, b] of the target's
    confidence ellipse with the orientation ``angle`` of the a axis (degrees from +x, counter-clockwise)."""

    t: float
    mean: tuple[float, float]
    sigma_x: float | None = None
    sigma_y: float | None = None
    rho: float | None = None
    semi_axes: tuple[float, float] | None = None
    angle: float | None = None

    def principal(self, confidence: float) -> tuple[np.ndarray, float, float, float]:
        """(mean, σ₁, σ₂, θ): the standard deviations along and across the axis at angle θ (radians)."""
        mean = np.asarray(self.mean, float)
        if self.semi_axes is not None:
            scale = math.sqrt(-2.0 * math.log(1.0 - confidence))  # the c-level ellipse's Mahalanobis radius
            return mean, self.semi_axes[0] / scale, self.semi_axes[1] / scale, math.radians(self.angle or 0.0)
        cov = covariance(self.sigma_x, self.sigma_y, self.rho or 0.0)
        values, vectors = np.linalg.eigh(cov)  # ascending: the major axis is the last
        theta = math.atan2(vectors[1, 1], vectors[0, 1])
        return mean, math.sqrt(values[1]), math.sqrt(values[0]), theta


def _rotation(theta: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]]), np.array([[-s, -c], [c, -s]])  # R(θ), dR/dθ


@dataclass(frozen=True)
class KeyframeSchedule:
    """A target through any number of key frames (docs/model.md §7): between two, the mean, the principal
    standard deviations σ₁, σ₂ and the orientation θ (the shorter way round, modulo π) move with the
    parameter s(τ) of τ = (t − t_i)/(t_{i+1} − t_i): s = τ ("linear") or 3τ² − 2τ³ ("smoothstep", at rest at
    every key frame). Σ_d = R(θ) diag(σ₁², σ₂²) R(θ)ᵀ, so a target that turns keeps its shape; the rates are
    exact, Σ̇_d = Ṙ D Rᵀ + R Ḋ Rᵀ + R D Ṙᵀ. Before the first and after the last key frame the target is held
    with zero rates."""

    keyframes: tuple
    interpolation: str = "linear"
    confidence: float = 0.95

    @property
    def moving(self) -> bool:
        return True

    def _frames(self):
        frames = [k.principal(self.confidence) for k in self.keyframes]
        out = [frames[0]]
        for mean, s1, s2, theta in frames[1:]:  # unwrap θ so each leg turns the shorter way (modulo π)
            prev = out[-1][3]
            theta = prev + (theta - prev + math.pi / 2) % math.pi - math.pi / 2
            out.append((mean, s1, s2, theta))
        return out

    def at(self, t: float) -> TargetState:
        frames, times = self._frames(), [k.t for k in self.keyframes]
        if t < times[0] or t >= times[-1]:
            mean, s1, s2, theta = frames[0] if t < times[0] else frames[-1]
            R, _ = _rotation(theta)
            return TargetState(mean.copy(), R @ np.diag([s1 * s1, s2 * s2]) @ R.T, np.zeros(2), np.zeros((2, 2)))
        i = int(np.searchsorted(times, t, side="right")) - 1
        span = times[i + 1] - times[i]
        tau = (t - times[i]) / span
        if self.interpolation == "smoothstep":
            s, ds = tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau) / span
        else:
            s, ds = tau, 1.0 / span
        (m0, a0, b0, t0), (m1, a1, b1, t1) = frames[i], frames[i + 1]
        mean, s1, s2, theta = m0 + s * (m1 - m0), a0 + s * (a1 - a0), b0 + s * (b1 - b0), t0 + s * (t1 - t0)
        R, dR = _rotation(theta)
        D = np.diag([s1 * s1, s2 * s2])
        dD = np.diag([2 * s1 * (a1 - a0) * ds, 2 * s2 * (b1 - b0) * ds])
        dR = dR * (t1 - t0) * ds
        return TargetState(mean, R @ D @ R.T, (m1 - m0) * ds, dR @ D @ R.T + R @ dD @ R.T + R @ D @ dR.T)
