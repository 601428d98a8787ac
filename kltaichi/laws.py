"""Control laws (docs/model.md §5): autonomous gradient descent (4.28) and the non-autonomous law (4.30–4.31).

Pure NumPy, vectorised over agents. Where the non-autonomous law is singular (docs/model.md §5, "Where the
law is singular") it has this defined behaviour:

* ‖g_i‖ = 0 (the agent sits at its stationary point c̃_i, or it is stalled): its tracking term is 0
  (the limit of ‖c̃_i − p_i‖² g_i / ‖g_i‖², which is O(‖c̃_i − p_i‖)), and it gets no share λ_i = 0 of
  the drift term.
* Σ_j ‖g_j‖² below ``gradient_floor`` while ∂J/∂t ≠ 0: the drift term's denominator is held at the
  floor, so the drift −λ_i ∂J/∂t g_i / ‖g_i‖² stays bounded; the step is flagged ``drift_floored``.
* A massless cell with β = 0 (W_i = 0): the agent is stalled (u_i = 0), see
  :class:`kltaichi.objectives.Objective`.
* An optional speed limit u_max saturates ‖u_i‖ per agent (direction kept); each saturated agent is
  flagged. It is what makes the coverage-only run of thesis 5.2.1 reproducible with explicit Euler
  (its far agents' commanded speed grows like 1/m_i).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LAWS = ("autonomous", "non-autonomous")


@dataclass(frozen=True)
class Command:
    """u [n, 2] velocities; saturated [n] where u_max acted; drift_floored: the Σ‖g‖² floor acted;
    dJ_dt_predicted: J̇ = Σ g_i·u_i + ∂J/∂t along the commanded velocities."""

    u: np.ndarray
    saturated: np.ndarray
    drift_floored: bool
    dJ_dt_predicted: float


def limit_speed(speed: np.ndarray, u_max: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The one speed limit (docs/model.md §5): signed speeds s_i along the unit directions ĝ_i clipped to
    [−u_max, u_max], so ‖u_i‖ = |s_i| ≤ u_max with the direction kept; returns (speeds, which were limited)."""
    if u_max is None:
        return speed, np.zeros(len(speed), dtype=bool)
    return np.clip(speed, -u_max, u_max), np.abs(speed) > u_max


def _unit(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ĝ_i, ‖g_i‖) with ĝ_i = 0 where g_i = 0; norms by ``hypot`` (no under- or overflow of squares)."""
    norm = np.hypot(g[:, 0], g[:, 1])
    safe = np.where(norm > 0, norm, 1.0)
    return np.where((norm > 0)[:, None], g / safe[:, None], 0.0), norm


def autonomous(objective, gain: float) -> tuple[np.ndarray, np.ndarray]:
    """u_i = −k ∂J/∂p_i = −k W_i (c̃_i − p_i), thesis eq. 4.28 (static targets), as (direction ĝ_i,
    signed speed −k‖g_i‖)."""
    direction, norm = _unit(objective.gradient)
    return direction, -gain * norm


def non_autonomous(objective, positions: np.ndarray, gain: float, gradient_floor: float):
    """u_i = g_i/‖g_i‖² (−k‖c̃_i − p_i‖² − λ_i ∂J/∂t), λ_i = ‖g_i‖²/Σ_j‖g_j‖², thesis eqs. 4.30–4.31.

    Returned as (direction ĝ_i, signed speed, drift_floored) with u_i = speed_i ĝ_i and
    speed_i = −k‖c̃_i − p_i‖²/‖g_i‖ − ∂J/∂t ‖g_i‖/Σ_j‖g_j‖², the same law written without squaring
    ‖g_i‖ (so a tiny gradient gives a large speed, not an overflow; u_max then limits it).
    Σ_j‖g_j‖² is held at ``gradient_floor`` when it falls below it (flagged).
    """
    direction, norm = _unit(objective.gradient)
    dist2 = np.sum((objective.combined_point - positions) ** 2, axis=1)
    moving = norm > 0
    track = np.where(moving, -gain * dist2 / np.where(moving, norm, 1.0), 0.0)
    biggest = float(norm.max())
    if biggest == 0.0:
        return direction, np.zeros(len(norm)), objective.dJ_dt != 0.0
    relative = norm / biggest
    total = biggest * biggest * float(np.sum(relative * relative))  # Σ_j‖g_j‖², formed scaled
    floored = total < gradient_floor and objective.dJ_dt != 0.0
    if floored:
        drift = -objective.dJ_dt * norm / gradient_floor
    else:
        drift = -objective.dJ_dt * relative / (biggest * float(np.sum(relative * relative)))
    return direction, track + drift, floored


def command(law: str, objective, positions, gain: float, u_max: float | None = None,
            gradient_floor: float = 1e-12) -> Command:
    """The velocity command of ``law`` ("autonomous" or "non-autonomous"), speed-limited by u_max."""
    if law == "autonomous":
        direction, speed = autonomous(objective, gain)
        floored = False
    elif law == "non-autonomous":
        direction, speed, floored = non_autonomous(objective, positions, gain, gradient_floor)
    else:
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")
    speed, saturated = limit_speed(speed, u_max)
    u = direction * speed[:, None]
    _, norm = _unit(objective.gradient)
    predicted = float(np.sum(norm * speed) + objective.dJ_dt)  # Σ g_i·u_i + ∂J/∂t
    return Command(u=u, saturated=saturated, drift_floored=floored, dJ_dt_predicted=predicted)
