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


# ---------------------------------------------------------------------------------------------- beyond one Gaussian
@dataclass(frozen=True)
class TargetDensity:
    """What the grid engine needs to evaluate φ_d and ∂φ_d/∂t at one instant (docs/model.md §8).

    ``kind`` "gaussian": ``params`` holds K blocks of ``TARGET_PARAMETERS`` reals (one per component, the
    weight folded into its normalising constant, see :func:`kltaichi.cells.gaussian_parameters`).
    ``kind`` "image": ``params`` the image's placement and blend (see :meth:`ImageTarget.density`) and
    ``texture`` its frames, flat."""

    kind: str
    params: np.ndarray
    components: int = 1
    texture: np.ndarray | None = None


def mixture_moments(weights, states) -> TargetState:
    """μ_d, Σ_d and their rates of φ_d = Σ_k w_k N(μ_k, Σ_k) over the plane (eq. 8.3, docs/model.md §8):
    μ_d = Σ w_k μ_k, Σ_d = Σ w_k (Σ_k + d_k d_kᵀ) with d_k = μ_k − μ_d; μ̇_d = Σ w_k μ̇_k and
    Σ̇_d = Σ w_k (Σ̇_k + ḋ_k d_kᵀ + d_k ḋ_kᵀ), ḋ_k = μ̇_k − μ̇_d."""
    w = np.asarray(weights, float)
    mu = np.array([s.mean for s in states], float)
    mean = w @ mu
    mean_rate = w @ np.array([s.mean_rate for s in states], float)
    cov = np.zeros((2, 2))
    cov_rate = np.zeros((2, 2))
    for wk, s in zip(w, states):
        d = np.asarray(s.mean, float) - mean
        dd = np.asarray(s.mean_rate, float) - mean_rate
        cov += wk * (np.asarray(s.cov, float) + np.outer(d, d))
        cov_rate += wk * (np.asarray(s.cov_rate, float) + np.outer(dd, d) + np.outer(d, dd))
    return TargetState(mean, cov, mean_rate, cov_rate)


@dataclass(frozen=True)
class MixtureTarget:
    """φ_d = Σ_k w_k N(μ_k(t), Σ_k(t)) (eq. 8.1, docs/model.md §8): ``weights`` (normalised here to sum 1) and one
    schedule per component (anything with ``at(t)``: :class:`StaticTarget`, :class:`LinearSchedule`, ...).
    :meth:`at` gives the mixture's own moments (what the KL term uses), :meth:`density` what the engine
    integrates."""

    weights: tuple
    components: tuple

    def __post_init__(self):
        w = np.asarray(self.weights, float)
        if len(w) != len(self.components) or len(w) == 0:
            raise ValueError("a mixture needs one weight per component, and at least one component")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise ValueError(f"mixture weights must be finite, ≥ 0 and not all 0, got {w.tolist()}")
        object.__setattr__(self, "weights", tuple((w / w.sum()).tolist()))

    @property
    def moving(self) -> bool:
        return any(getattr(c, "moving", True) for c in self.components)

    def states(self, t: float) -> list:
        return [c.at(t) for c in self.components]

    def at(self, t: float) -> TargetState:
        return mixture_moments(self.weights, self.states(t))

    def density(self, t: float) -> TargetDensity:
        from .cells.common import gaussian_parameters

        blocks = []
        for w, s in zip(self.weights, self.states(t)):
            g = gaussian_parameters(s.mean, s.cov, s.mean_rate, s.cov_rate)
            g[5] *= w  # the weight rides on the normalising constant: every integral is linear in it
            blocks.append(g)
        return TargetDensity("gaussian", np.concatenate(blocks), components=len(blocks))

    def evaluate(self, x, y, t: float):
        """(φ_d, ∂φ_d/∂t) at points (x, y) (arrays of one shape), in NumPy: for references and figures."""
        phi = np.zeros(np.broadcast(x, y).shape)
        rate = np.zeros_like(phi)
        for w, s in zip(self.weights, self.states(t)):
            f, r = gaussian_and_rate(s, x, y)
            phi += w * f
            rate += w * r
        return phi, rate


def gaussian_and_rate(state: TargetState, x, y):
    """N(q; μ, Σ) (eq. 4.7) and its time derivative (eqs. 4.34–4.35) at points (x, y), in NumPy."""
    inv = np.linalg.inv(state.cov)
    ex, ey = np.asarray(x, float) - state.mean[0], np.asarray(y, float) - state.mean[1]
    ax, ay = inv[0, 0] * ex + inv[0, 1] * ey, inv[1, 0] * ex + inv[1, 1] * ey
    phi = np.exp(-0.5 * (ex * ax + ey * ay)) / (2 * math.pi * math.sqrt(np.linalg.det(state.cov)))
    S = state.cov_rate
    rho = (ax * state.mean_rate[0] + ay * state.mean_rate[1]
           + 0.5 * (S[0, 0] * ax * ax + 2 * S[0, 1] * ax * ay + S[1, 1] * ay * ay - np.trace(inv @ S)))
    return phi, phi * rho


#: Gauss–Legendre nodes and weights of the 2-point rule on [0, 1]: exact for cubics.
_GL2 = (np.array([0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0)]), np.array([0.5, 0.5]))


class ImageTarget:
    """A target density given as an image (eqs. 8.4–8.6, docs/model.md §8): a non-negative array stretched over the
    rectangle ``region`` = (xmin, xmax, ymin, ymax), bilinear between texel centres (texel (i, j) of a
    W × H frame sits at (xmin + (i + ½)w, ymin + (j + ½)w'), w = (xmax − xmin)/W, w' = (ymax − ymin)/H),
    zero beyond the outermost centres' neighbours (the frame is padded with zeros) and zero outside the
    region. Row 0 of each frame is the bottom row (ymin). Each frame is normalised to mass 1 over
    Ω ∩ region. With several ``frames`` at increasing ``times`` (s) the density is linear in t between
    them (∂φ/∂t = frame difference / interval) and held before the first and after the last.

    :meth:`at` gives the density's own mean and covariance over Ω and their rates (exact: the moments are
    integrated on the bilinear pieces by a 2-point Gauss rule, exact for them), for the KL term."""

    def __init__(self, frames, region, extent, times=None):
        frames = [np.asarray(f, dtype=float) for f in frames]
        if not frames:
            raise ValueError("an image target needs at least one frame")
        shape = frames[0].shape
        for k, f in enumerate(frames):
            if f.ndim != 2 or f.shape != shape or min(shape) < 2:
                raise ValueError(f"frame {k}: every frame must be a 2-D array of one shape (≥ 2×2), got {f.shape}")
            if not np.all(np.isfinite(f)) or f.min() < 0:
                raise ValueError(f"frame {k}: values must be finite and ≥ 0")
        times = [0.0] if times is None else [float(t) for t in times]
        if len(times) != len(frames) or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("an image target needs one time per frame, increasing")
        self.region = tuple(float(v) for v in region)
        self.extent = tuple(float(v) for v in extent)
        x0, x1, y0, y1 = self.region
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"region must be [xmin, xmax, ymin, ymax] with xmin < xmax, ymin < ymax, got {region}")
        self.shape = shape  # (H, W)
        self.times = tuple(times)
        self.texel = ((x1 - x0) / shape[1], (y1 - y0) / shape[0])
        self._nodes = self._quadrature()
        raw = []
        for k, f in enumerate(frames):
            peak = float(f.max())
            f = f / peak if peak > 0 else f  # scaled first, so that the mass of huge values cannot overflow
            mass = self._moments(f)[0]
            if not (np.isfinite(mass) and mass > 0):
                raise ValueError(f"frame {k}: the image has no mass inside the workspace")
            raw.append(f / mass)
        self.frames = tuple(raw)
        self._frame_moments = [self._moments(f) for f in self.frames]
        self.texture = np.concatenate([f.reshape(-1) for f in self.frames])

    @property
    def moving(self) -> bool:
        return len(self.frames) > 1

    # ---- evaluation (NumPy)
    def _bilinear(self, frame, x, y):
        """φ of one frame at points (x, y), and its x and y derivatives (docs/model.md §8)."""
        x0, x1, y0, y1 = self.region
        H, W = self.shape
        tw, th = self.texel
        u = (np.asarray(x, float) - x0) / tw - 0.5
        v = (np.asarray(y, float) - y0) / th - 0.5
        i = np.floor(u).astype(np.int64)
        j = np.floor(v).astype(np.int64)
        fx, fy = u - i, v - j
        padded = np.pad(frame, 1)

        def tex(ii, jj):
            ok = (ii >= -1) & (ii <= W) & (jj >= -1) & (jj <= H)
            return np.where(ok, padded[np.clip(jj + 1, 0, H + 1), np.clip(ii + 1, 0, W + 1)], 0.0)

        t00, t10, t01, t11 = tex(i, j), tex(i + 1, j), tex(i, j + 1), tex(i + 1, j + 1)
        inside = (np.asarray(x) >= x0) & (np.asarray(x) <= x1) & (np.asarray(y) >= y0) & (np.asarray(y) <= y1)
        phi = (1 - fy) * ((1 - fx) * t00 + fx * t10) + fy * ((1 - fx) * t01 + fx * t11)
        return np.where(inside, phi, 0.0)

    def _blend(self, t: float):
        """(frame a, frame b, s, 1/interval): φ(t) = (1 − s) F_a + s F_b, ∂φ/∂t = (F_b − F_a)/interval."""
        times = self.times
        if len(times) == 1 or t < times[0]:
            return 0, 0, 0.0, 0.0
        if t >= times[-1]:
            return len(times) - 1, len(times) - 1, 0.0, 0.0
        k = int(np.searchsorted(times, t, side="right")) - 1
        span = times[k + 1] - times[k]
        return k, k + 1, (t - times[k]) / span, 1.0 / span

    def evaluate(self, x, y, t: float):
        """(φ_d, ∂φ_d/∂t) at points (x, y), in NumPy: for references and figures."""
        a, b, s, rate = self._blend(t)
        fa = self._bilinear(self.frames[a], x, y)
        fb = fa if b == a else self._bilinear(self.frames[b], x, y)
        return (1 - s) * fa + s * fb, (fb - fa) * rate

    # ---- moments
    def _quadrature(self):
        """2-point Gauss nodes on every piece of Ω ∩ region where φ is bilinear, with their weights."""
        x0, x1, y0, y1 = self.region
        X0, X1, Y0, Y1 = self.extent
        H, W = self.shape
        tw, th = self.texel

        def axis(lo, hi, start, step, count):
            centres = start + (np.arange(-1, count + 1) + 0.5) * step
            cuts = np.unique(np.clip(np.concatenate([[lo, hi], centres]), lo, hi))
            a, b = cuts[:-1], cuts[1:]
            nodes = (a[:, None] + (b - a)[:, None] * _GL2[0]).reshape(-1)
            weights = ((b - a)[:, None] * _GL2[1]).reshape(-1)
            return nodes, weights

        lo_x, hi_x, lo_y, hi_y = max(x0, X0), min(x1, X1), max(y0, Y0), min(y1, Y1)
        if not (hi_x > lo_x and hi_y > lo_y):
            raise ValueError(f"the image's region {list(self.region)} does not overlap the workspace")
        qx, wx = axis(lo_x, hi_x, x0, tw, W)
        qy, wy = axis(lo_y, hi_y, y0, th, H)
        return np.meshgrid(qx, qy), np.outer(wy, wx)

    def _moments(self, frame):
        """∫φ, ∫xφ, ∫yφ, ∫x²φ, ∫xyφ, ∫y²φ over Ω of one frame (exact: bilinear pieces, 2-point Gauss)."""
        (X, Y), w = self._nodes
        f = self._bilinear(frame, X, Y) * w
        return np.array([f.sum(), (X * f).sum(), (Y * f).sum(), (X * X * f).sum(), (X * Y * f).sum(),
                         (Y * Y * f).sum()])

    def at(self, t: float) -> TargetState:
        """The density's mean and covariance over Ω and their rates (eq. 8.6, docs/model.md §8)."""
        a, b, s, rate = self._blend(t)
        ma, mb = self._frame_moments[a], self._frame_moments[b]
        m = (1 - s) * ma + s * mb
        dm = (mb - ma) * rate
        mean = m[1:3]
        second = np.array([[m[3], m[4]], [m[4], m[5]]])
        mean_rate = dm[1:3]
        second_rate = np.array([[dm[3], dm[4]], [dm[4], dm[5]]])
        cov = second - np.outer(mean, mean)
        cov_rate = second_rate - np.outer(mean_rate, mean) - np.outer(mean, mean_rate)
        return TargetState(mean.copy(), cov, mean_rate.copy(), cov_rate)

    def density(self, t: float) -> TargetDensity:
        """The engine's parameters: region x0, y0, 1/w, 1/w', W, H, x1, y1, offsets of frames a and b in
        ``texture``, s, 1/interval (0 when not moving), then zeros to TARGET_PARAMETERS."""
        from .cells.common import TARGET_PARAMETERS

        a, b, s, rate = self._blend(t)
        H, W = self.shape
        x0, x1, y0, y1 = self.region
        p = np.zeros(TARGET_PARAMETERS)
        p[:12] = [x0, y0, 1.0 / self.texel[0], 1.0 / self.texel[1], W, H, x1, y1, a * W * H, b * W * H, s, rate]
        return TargetDensity("image", p, components=0, texture=self.texture)


def density_levels(schedule, X, Y, t: float, mean, cov) -> np.ndarray:
    """m² = −2 ln(φ_d / max φ_d) at points (X, Y), for shading and contours (docs/model.md §6, §8): for one
    Gaussian its Mahalanobis² (q − μ)ᵀΣ⁻¹(q − μ), so the c-level contour is m² = −2 ln(1 − c); for a mixture
    or an image the same function of the density relative to its peak over the points (+inf where φ_d = 0)."""
    evaluate = getattr(schedule, "evaluate", None)
    if evaluate is None:
        inv = np.linalg.inv(np.asarray(cov, float))
        ex, ey = X - mean[0], Y - mean[1]
        return inv[0, 0] * ex * ex + 2.0 * inv[0, 1] * ex * ey + inv[1, 1] * ey * ey
    phi, _ = evaluate(X, Y, t)
    peak = float(np.max(phi))
    with np.errstate(divide="ignore"):
        return -2.0 * np.log(phi / peak) if peak > 0 else np.full(np.shape(phi), np.inf)
