"""The performance index J = αH + βD, its gradients and stationary points (docs/model.md §2–§4).

Pure NumPy, no Taichi: the grid engine supplies the per-cell integrals, everything here is O(n) host
arithmetic, vectorised over agents. Shapes: n agents, positions (n, 2), 2×2 matrices (2, 2),
per-agent matrices (n, 2, 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Σ_P counts as singular when its condition number exceeds this; it is then regularised.
SINGULAR_CONDITION = 1e12


class DegenerateFormation(ValueError):
    """The agents' Gaussian is undefined (fewer than two agents)."""


def agent_moments(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """μ_P (2,) and the unbiased Σ_P (2, 2) of the agents, thesis eq. 4.3."""
    n = len(positions)
    if n < 2:
        raise DegenerateFormation(f"the agents' covariance needs at least 2 agents (3 for it to be SPD), got {n}")
    mu = positions.mean(axis=0)
    dev = positions - mu
    return mu, dev.T @ dev / (n - 1)


def regularised_covariance(sigma_p: np.ndarray, sigma_d: np.ndarray) -> tuple[np.ndarray, bool]:
    """Σ_P, or Σ_P + εI (ε = 10⁻⁹ tr Σ_d / 2) where Σ_P is singular (n < 3, collinear agents).

    Returns the matrix used and whether it was regularised. The regularisation keeps D and its
    gradients finite (D is then large, and the KL term pushes the agents apart); it is recorded.
    """
    eig = np.linalg.eigvalsh(sigma_p)
    if eig[0] > 0 and eig[-1] / eig[0] <= SINGULAR_CONDITION:
        return sigma_p, False
    return sigma_p + 0.5e-9 * np.trace(sigma_d) * np.eye(2), True


def kl_divergence(mu_p, sigma_p, mu_d, sigma_d) -> float:
    """D = ½[tr(Σ_d⁻¹Σ_P) + (μ_d−μ_P)ᵀΣ_d⁻¹(μ_d−μ_P) + ln(det Σ_d/det Σ_P) − 2], thesis eq. 4.9."""
    inv_d = np.linalg.inv(sigma_d)
    e = mu_d - mu_p
    return 0.5 * (np.trace(inv_d @ sigma_p) + e @ inv_d @ e
                  + np.log(np.linalg.det(sigma_d) / np.linalg.det(sigma_p)) - 2.0)


def kl_gradient(positions, mu_p, sigma_p, mu_d, sigma_d) -> np.ndarray:
    """∂D/∂p_i (n, 2) = −(1/n)Σ_d⁻¹(μ_d−μ_P) + 1/(n−1)(Σ_d⁻¹ − Σ_P⁻¹)(p_i − μ_P), thesis eq. 4.23."""
    n = len(positions)
    inv_d = np.linalg.inv(sigma_d)
    inv_p = np.linalg.inv(sigma_p)
    return -(inv_d @ (mu_d - mu_p)) / n + (positions - mu_p) @ (inv_d - inv_p).T / (n - 1)


def kl_stationary_point(positions, mu_p, sigma_p, mu_d, sigma_d) -> np.ndarray:
    """c_iᴰ (n, 2) = ((n−1)/n)μ_d + (1/n)μ_P − Σ_dΣ_P⁻¹μ_P + Σ_dΣ_P⁻¹p_i, thesis eq. 4.24.

    With it ∂D/∂p_i = −1/(n−1) Σ_d⁻¹ (c_iᴰ − p_i) (eq. 4.25).
    """
    n = len(positions)
    m = sigma_d @ np.linalg.inv(sigma_p)
    return ((n - 1) / n) * mu_d + mu_p / n + (positions - mu_p) @ m.T


def kl_time_derivative(mu_p, sigma_p, mu_d, sigma_d, mu_rate, sigma_rate) -> float:
    """∂D/∂t = eᵀΣ_d⁻¹μ̇_d + tr(½(Σ_d⁻¹ − Σ_d⁻¹Σ_PΣ_d⁻¹ − Σ_d⁻¹eeᵀΣ_d⁻¹)Σ̇_d), e = μ_d − μ_P; eqs. 4.36–4.37."""
    inv_d = np.linalg.inv(sigma_d)
    e = mu_d - mu_p
    ie = inv_d @ e
    m = 0.5 * (inv_d - inv_d @ sigma_p @ inv_d - np.outer(ie, ie))
    return float(ie @ mu_rate + np.trace(m @ sigma_rate))


def coverage_gradient(positions, mass, centroid) -> np.ndarray:
    """∂H/∂p_i (n, 2) = m_iᴴ(c_iᴴ − p_i) = −2 m_i (c_i − p_i), thesis eqs. 4.13–4.15."""
    return -2.0 * mass[:, None] * (centroid - positions)


@dataclass(frozen=True)
class Objective:
    """Everything the control laws need at one instant (shapes in brackets; n agents).

    H, D, J: coverage metric (4.8), KL divergence (4.9), J = αH + βD (4.11).
    dH_dt, dD_dt, dJ_dt: partial time derivatives with the agents held fixed (4.33, 4.36–4.37).
    gradient [n, 2]: ∂J/∂p_i (4.26). weight [n, 2, 2]: W_i (4.26). combined_point [n, 2]: c̃_i (4.27).
    coverage_point [n, 2]: c_iᴴ = c_i. kl_point [n, 2]: c_iᴰ (4.24), or p_i where β = 0.
    mu_p [2], sigma_p [2, 2]: the agents' moments (4.3). sigma_p_regularised: Σ_P was singular.
    stalled [n]: W_i = 0 (β = 0 and a cell with no target mass, ``cells.degenerate``): c̃_i is set to
    p_i and the agent has no gradient. A cell with a tiny but non-zero mass is not stalled.
    """

    H: float
    D: float
    J: float
    dH_dt: float
    dD_dt: float
    dJ_dt: float
    gradient: np.ndarray
    weight: np.ndarray
    combined_point: np.ndarray
    coverage_point: np.ndarray
    kl_point: np.ndarray
    mu_p: np.ndarray
    sigma_p: np.ndarray
    sigma_p_regularised: bool
    stalled: np.ndarray


def evaluate(positions, cells, target, alpha: float, beta: float) -> Objective:
    """J, its gradients and stationary points from the cell integrals (docs/model.md §2–§4).

    Args:
        positions: (n, 2) agents p_i.
        cells: :class:`kltaichi.cells.CellIntegrals` for these positions and this target.
        target: :class:`kltaichi.targets.TargetState` (μ_d, Σ_d, μ̇_d, Σ̇_d).
        alpha, beta: weights of H and D (α, β ≥ 0).
    """
    n = len(positions)
    mu_d, sigma_d = target.mean, target.cov
    inv_d = np.linalg.inv(sigma_d)
    mu_p, sigma_p_raw = agent_moments(positions)
    H = float(np.sum(cells.coverage))
    dH_dt = float(np.sum(cells.coverage_rate))
    mass, c_h = cells.mass, cells.centroid
    regularised = False
    if beta > 0:
        sigma_p, regularised = regularised_covariance(sigma_p_raw, sigma_d)
        D = float(kl_divergence(mu_p, sigma_p, mu_d, sigma_d))
        dD_dt = kl_time_derivative(mu_p, sigma_p, mu_d, sigma_d, target.mean_rate, target.cov_rate)
        c_d = kl_stationary_point(positions, mu_p, sigma_p, mu_d, sigma_d)
    else:
        sigma_p = sigma_p_raw
        # D is still reported (it is a figure of merit), but it does not enter the law.
        ok = np.linalg.det(sigma_p) > 0
        D = float(kl_divergence(mu_p, sigma_p, mu_d, sigma_d)) if ok else float("inf")
        dD_dt = kl_time_derivative(mu_p, sigma_p, mu_d, sigma_d, target.mean_rate, target.cov_rate) if ok else 0.0
        c_d = positions.copy()
    # W_i = α m_iᴴ I₂ − β/(n−1) Σ_d⁻¹ (4.26), negative (semi-)definite.
    kl_w = (beta / (n - 1)) * inv_d
    coverage_w = alpha * -2.0 * mass  # α m_iᴴ (4.13)
    weight = coverage_w[:, None, None] * np.eye(2) - kl_w
    # ∂J/∂p_i = α m_iᴴ(c_iᴴ − p_i) − β/(n−1) Σ_d⁻¹(c_iᴰ − p_i) (4.26), formed directly: it must not go
    # through c̃_i, whose W_i⁻¹ under- or overflows when a cell's mass is tiny
    gradient = coverage_w[:, None] * (c_h - positions) - (c_d - positions) @ kl_w.T
    # c̃_i = W_i⁻¹ (α m_iᴴ c_iᴴ − β/(n−1) Σ_d⁻¹ c_iᴰ) (4.27) = p_i + W_i⁻¹ ∂J/∂p_i.
    if beta == 0:
        # W_i = α m_iᴴ I: c̃_i = c_iᴴ (continuous Lloyd). A cell without target mass has W_i = 0: that
        # agent is stalled (no gradient, c̃_i := p_i).
        stalled = np.asarray(cells.degenerate, bool).copy()
        c_tilde = np.where(stalled[:, None], positions, c_h)
    else:
        # W_i is negative definite; scale it by its largest entry so det W_i stays representable
        stalled = np.zeros(n, bool)
        scale = np.max(np.abs(weight), axis=(1, 2))
        w = weight / scale[:, None, None]
        g = gradient / scale[:, None]
        det = w[:, 0, 0] * w[:, 1, 1] - w[:, 0, 1] * w[:, 1, 0]
        c_tilde = positions + np.column_stack([(w[:, 1, 1] * g[:, 0] - w[:, 0, 1] * g[:, 1]) / det,
                                               (-w[:, 1, 0] * g[:, 0] + w[:, 0, 0] * g[:, 1]) / det])
    J = alpha * H + (beta * D if beta > 0 else 0.0)  # D may be inf (singular Σ_P) when it has no weight
    return Objective(H=H, D=D, J=J, dH_dt=dH_dt, dD_dt=dD_dt,
                     dJ_dt=alpha * dH_dt + (beta * dD_dt if beta > 0 else 0.0), gradient=gradient, weight=weight,
                     combined_point=c_tilde, coverage_point=c_h, kl_point=c_d, mu_p=mu_p,
                     sigma_p=sigma_p_raw, sigma_p_regularised=regularised, stalled=stalled)
