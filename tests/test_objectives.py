"""J = αH + βD, its gradients, time derivatives and stationary points (docs/model.md §2–§4).

Finite-difference checks run through the whole pipeline, grid included: on the grid,
H(p) = Σ_pixels min_i ‖q − p_i‖² φ_d(q) h² is continuous and piecewise smooth in p, and its exact
derivative is −2 m_i (c_i − p_i) with the grid's m_i, c_i, so central differences agree to O(ε²)
plus the rare pixel that changes label inside the ±ε stencil.
"""

import os

import numpy as np
import pytest

import kltaichi
from kltaichi import objectives
from kltaichi.objectives import (agent_moments, coverage_gradient, evaluate, kl_divergence, kl_gradient,
                                 kl_stationary_point, kl_time_derivative, regularised_covariance)
from kltaichi.targets import GaussianPose, LinearSchedule, covariance

EXTENT = (0.0, 150.0, 0.0, 150.0)


@pytest.fixture(scope="module")
def grid():
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))
    return kltaichi.VoronoiGrid(EXTENT, 1024)


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def moving_target():
    return LinearSchedule(GaussianPose((30.0, 75.0), 16.0, 16.0, 0.2), GaussianPose((80.0, 70.0), 22.0, 10.0, -0.3),
                          duration=150.0)


def J_at(grid, positions, target, alpha, beta):
    cells = grid.integrate(positions, target.mean, target.cov, target.mean_rate, target.cov_rate, with_labels=False)
    return evaluate(positions, cells, target, alpha, beta)


def test_agent_moments_unbiased(rng):
    """μ_P and Σ_P (4.3) equal NumPy's mean and unbiased covariance."""
    p = rng.normal(size=(9, 2)) * [3.0, 5.0] + [50.0, 60.0]
    mu, sigma = agent_moments(p)
    np.testing.assert_allclose(mu, p.mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(sigma, np.cov(p.T), rtol=1e-13)


def test_kl_zero_iff_moments_match():
    """D (4.9) is 0 when (μ_P, Σ_P) = (μ_d, Σ_d) and positive otherwise."""
    mu, cov = np.array([1.0, 2.0]), covariance(3.0, 2.0, 0.4)
    assert abs(kl_divergence(mu, cov, mu, cov)) < 1e-14
    assert kl_divergence(mu + 0.1, cov, mu, cov) > 0
    assert kl_divergence(mu, 1.1 * cov, mu, cov) > 0


def test_kl_gradient_matches_finite_difference(rng):
    """∂D/∂p_i (4.23) against central differences of D(p) (4.9)."""
    p = rng.uniform(20, 80, size=(7, 2))
    mu_d, sigma_d = np.array([60.0, 50.0]), covariance(15.0, 9.0, 0.3)

    def D(q):
        mu, s = agent_moments(q)
        return kl_divergence(mu, s, mu_d, sigma_d)

    mu, s = agent_moments(p)
    grad = kl_gradient(p, mu, s, mu_d, sigma_d)
    eps = 1e-5
    fd = np.zeros_like(p)
    for i in range(len(p)):
        for k in range(2):
            e = np.zeros_like(p)
            e[i, k] = eps
            fd[i, k] = (D(p + e) - D(p - e)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9 * np.abs(grad).max())


def test_kl_stationary_point_identity(rng):
    """∂D/∂p_i = −1/(n−1) Σ_d⁻¹ (c_iᴰ − p_i) (4.24–4.25), and c_iᴰ = p_i when the moments match."""
    p = rng.uniform(20, 80, size=(6, 2))
    n = len(p)
    mu_d, sigma_d = np.array([60.0, 50.0]), covariance(15.0, 9.0, -0.2)
    mu, s = agent_moments(p)
    c_d = kl_stationary_point(p, mu, s, mu_d, sigma_d)
    np.testing.assert_allclose(kl_gradient(p, mu, s, mu_d, sigma_d),
                               -(c_d - p) @ np.linalg.inv(sigma_d).T / (n - 1), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(kl_stationary_point(p, mu, s, mu, s), p, atol=1e-10)


def test_kl_time_derivative_matches_finite_difference(rng):
    """∂D/∂t (4.36–4.37) against a central difference of D(μ_d(t), Σ_d(t)) with the agents fixed."""
    p = rng.uniform(20, 80, size=(8, 2))
    mu, s = agent_moments(p)
    sched = moving_target()
    t, eps = 40.0, 1e-4
    tgt = sched.at(t)
    analytic = kl_time_derivative(mu, s, tgt.mean, tgt.cov, tgt.mean_rate, tgt.cov_rate)
    plus, minus = sched.at(t + eps), sched.at(t - eps)
    fd = (kl_divergence(mu, s, plus.mean, plus.cov) - kl_divergence(mu, s, minus.mean, minus.cov)) / (2 * eps)
    assert analytic == pytest.approx(fd, rel=1e-7)


@pytest.mark.engine  # needs the engine's smooth sub-pixel sums; the fabricated-cell tests below check evaluate()
def test_dJ_dp_matches_finite_difference_through_the_grid(grid, rng):
    """∂J/∂p_i = α m_iᴴ(c_iᴴ − p_i) + β ∂D/∂p_i (4.26) against central differences of J from the grid."""
    alpha, beta = 10.0, 2e4
    target = moving_target().at(30.0)
    p = np.column_stack([rng.uniform(20, 70, 8), rng.uniform(40, 100, 8)])
    obj = J_at(grid, p, target, alpha, beta)
    eps = 1e-4
    for i in (0, 3, 7):
        for k in (0, 1):
            e = np.zeros_like(p)
            e[i, k] = eps
            fd = (J_at(grid, p + e, target, alpha, beta).J - J_at(grid, p - e, target, alpha, beta).J) / (2 * eps)
            assert obj.gradient[i, k] == pytest.approx(fd, rel=2e-4, abs=1e-6 * np.abs(obj.gradient).max())


def test_gradient_identities(grid, rng):
    """∂J/∂p_i = W_i(c̃_i − p_i) equals the sum of the coverage (4.15) and KL (4.23) gradients; W_i is
    negative definite (4.26–4.27)."""
    alpha, beta = 10.0, 2e4
    target = moving_target().at(75.0)
    p = np.column_stack([rng.uniform(20, 90, 12), rng.uniform(40, 110, 12)])
    cells = grid.integrate(p, target.mean, target.cov, with_labels=False)
    obj = evaluate(p, cells, target, alpha, beta)
    mu, s = agent_moments(p)
    direct = alpha * coverage_gradient(p, cells.mass, cells.centroid) + beta * kl_gradient(p, mu, s, target.mean,
                                                                                            target.cov)
    np.testing.assert_allclose(obj.gradient, direct, rtol=1e-9, atol=1e-12 * np.abs(direct).max())
    assert np.all(np.linalg.eigvalsh(obj.weight) < 0)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", obj.weight, obj.combined_point - p), obj.gradient,
                               rtol=1e-12, atol=1e-12 * np.abs(direct).max())


@pytest.mark.engine
@pytest.mark.parametrize("alpha,beta", [(10.0, 2e4), (10.0, 0.0), (0.0, 2e4)])
def test_dJ_dt_matches_finite_difference_through_the_grid(grid, rng, alpha, beta):
    """∂J/∂t = α ∂H/∂t + β ∂D/∂t (4.32–4.37) against a central difference in t, agents fixed."""
    sched = moving_target()
    p = np.column_stack([rng.uniform(20, 90, 8), rng.uniform(40, 110, 8)])
    t, eps = 60.0, 1e-3
    obj = J_at(grid, p, sched.at(t), alpha, beta)
    fd = (J_at(grid, p, sched.at(t + eps), alpha, beta).J - J_at(grid, p, sched.at(t - eps), alpha, beta).J) / (2 * eps)
    assert obj.dJ_dt == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(obj.J))


def test_coverage_only_massless_cell_is_stalled(grid):
    """β = 0 and an agent with no target mass: W_i = 0, c̃_i := p_i, no gradient (documented behaviour)."""
    target = LinearSchedule(GaussianPose((30.0, 30.0), 1.0, 1.0, 0.0), GaussianPose((30.0, 30.0), 1.0, 1.0, 0.0),
                            10.0).at(0.0)
    p = np.array([[29.0, 30.0], [31.0, 30.5], [30.0, 28.0], [140.0, 140.0]])
    obj = evaluate(p, grid.integrate(p, target.mean, target.cov, with_labels=False), target, 10.0, 0.0)
    assert obj.stalled.tolist() == [False, False, False, True]
    np.testing.assert_array_equal(obj.combined_point[3], p[3])
    np.testing.assert_array_equal(obj.gradient[3], [0.0, 0.0])
    assert np.all(np.isfinite(obj.gradient))


def test_singular_agent_covariance_is_regularised(grid):
    """Collinear agents make Σ_P singular: it is regularised (flagged) and D stays finite."""
    target = moving_target().at(0.0)
    p = np.array([[20.0, 50.0], [30.0, 50.0], [40.0, 50.0], [50.0, 50.0]])
    obj = evaluate(p, grid.integrate(p, target.mean, target.cov, with_labels=False), target, 10.0, 2e4)
    assert obj.sigma_p_regularised
    assert np.isfinite(obj.D) and np.all(np.isfinite(obj.gradient))
    sigma, flag = regularised_covariance(np.eye(2), target.cov)
    assert not flag and np.array_equal(sigma, np.eye(2))


def test_too_few_agents_for_covariance():
    with pytest.raises(objectives.DegenerateFormation, match="at least 2 agents"):
        agent_moments(np.array([[1.0, 2.0]]))


def test_coverage_only_with_two_agents_has_a_finite_J(grid):
    """β = 0 allows two agents, whose Σ_P is singular: D is reported as inf, J = αH stays finite."""
    target = moving_target().at(0.0)
    p = np.array([[10.0, 10.0], [60.0, 60.0]])
    obj = evaluate(p, grid.integrate(p, target.mean, target.cov, with_labels=False), target, 10.0, 0.0)
    assert obj.J == pytest.approx(10.0 * obj.H) and np.isfinite(obj.J) and np.isfinite(obj.dJ_dt)
    assert np.all(np.isfinite(obj.gradient))


def test_tiny_mass_cell_is_not_stalled():
    """A far agent whose cell holds a tiny but non-zero mass (m ~ 1e-155, so m² underflows) keeps its
    gradient and moves at the speed limit toward the target; only a cell with no mass is stalled."""
    from kltaichi.laws import command

    grid = kltaichi.VoronoiGrid(EXTENT, 600)
    target = LinearSchedule(GaussianPose((20.0, 75.0), 1.0, 1.0, 0.0), GaussianPose((20.0, 75.0), 1.0, 1.0, 0.0),
                            10.0).at(0.0)
    p = np.array([[19.0, 75.0], [21.0, 75.0], [20.0, 76.0], [72.0, 75.5]])
    cells = grid.integrate(p, target.mean, target.cov, with_labels=False)
    assert 0 < cells.mass[3] < 1e-150
    obj = evaluate(p, cells, target, 1.0, 0.0)
    assert not obj.stalled[3] and np.all(obj.gradient[3] != 0)
    cmd = command("non-autonomous", obj, p, gain=1.0, u_max=10.0)
    assert np.hypot(*cmd.u[3]) == pytest.approx(10.0) and cmd.u[3][0] < 0


# ---------------------------------------------------------------------------------------------- written out
def _cells(n, rng, degenerate=()):
    """CellIntegrals with random (but consistent) values, no grid."""
    from kltaichi.cells import CellIntegrals

    mass = rng.uniform(0.01, 0.2, n)
    centroid = rng.uniform(20, 120, (n, 2))
    for i in degenerate:
        mass[i] = 0.0
    deg = np.zeros(n, bool)
    deg[list(degenerate)] = True
    return CellIntegrals(mass=mass, centroid=centroid, coverage=rng.uniform(1, 5, n), coverage_rate=rng.normal(size=n),
                         pixel_count=np.ones(n, np.int64), degenerate=deg, labels=None, labelling="test",
                         first_moment=mass[:, None] * centroid, neighbour_distance=np.full(n, np.inf))


def _kl(mu_p, s_p, mu_d, s_d):
    inv = np.linalg.inv(s_d)
    e = mu_d - mu_p
    return 0.5 * (np.trace(inv @ s_p) + e @ inv @ e + np.log(np.linalg.det(s_d) / np.linalg.det(s_p)) - 2)


@pytest.mark.parametrize("alpha, beta, tall", [(10.0, 2e4, False), (10.0, 0.0, False), (0.0, 5e3, False),
                                               (10.0, 0.5, False), (0.0, 5e3, True), (1.0, 1e3, True)])
def test_evaluate_against_written_out_formulas(alpha, beta, tall):
    """Every field of the Objective from fabricated cell integrals, each recomputed from the thesis's
    equations (4.3, 4.8, 4.9, 4.13, 4.23–4.27, 4.33, 4.36–4.37) with plain NumPy; for a wide and a tall
    target (so that either diagonal entry of W_i is its largest) and for β below 1."""
    rng = np.random.default_rng(int(alpha + beta))
    n = 7
    p = rng.uniform(20, 120, (n, 2))
    cells = _cells(n, rng)
    if tall:
        sched = LinearSchedule(GaussianPose((50.0, 60.0), 9.0, 15.0, 0.3), GaussianPose((90.0, 70.0), 8.0, 20.0, -0.2),
                               50.0)
    else:
        sched = LinearSchedule(GaussianPose((50.0, 60.0), 15.0, 11.0, 0.3), GaussianPose((90.0, 70.0), 20.0, 9.0, -0.2),
                               50.0)
    target = sched.at(12.0)
    obj = evaluate(p, cells, target, alpha, beta)
    mu_p = p.mean(axis=0)
    s_p = (p - mu_p).T @ (p - mu_p) / (n - 1)
    inv_d = np.linalg.inv(target.cov)
    D = _kl(mu_p, s_p, target.mean, target.cov)
    assert obj.H == pytest.approx(cells.coverage.sum()) and obj.dH_dt == pytest.approx(cells.coverage_rate.sum())
    assert obj.D == pytest.approx(D, rel=1e-12)
    assert obj.J == pytest.approx(alpha * cells.coverage.sum() + beta * D, rel=1e-12)
    np.testing.assert_allclose(obj.mu_p, mu_p)
    np.testing.assert_allclose(obj.sigma_p, s_p)
    # ∂D/∂t by central differences of D along the schedule (agents fixed)
    eps = 1e-5
    dD = (_kl(mu_p, s_p, sched.at(12 + eps).mean, sched.at(12 + eps).cov)
          - _kl(mu_p, s_p, sched.at(12 - eps).mean, sched.at(12 - eps).cov)) / (2 * eps)
    assert obj.dD_dt == pytest.approx(dD, rel=1e-6)
    assert obj.dJ_dt == pytest.approx(alpha * cells.coverage_rate.sum() + (beta * dD if beta else 0.0), rel=1e-6)
    # c_iᴰ (4.24), ∂J/∂p_i (4.26), W_i (4.26), c̃_i = p_i + W_i⁻¹ ∂J/∂p_i (4.27)
    m = target.cov @ np.linalg.inv(s_p)
    c_d = (n - 1) / n * target.mean + mu_p / n + (p - mu_p) @ m.T if beta > 0 else p
    np.testing.assert_allclose(obj.kl_point, c_d, rtol=1e-12)
    np.testing.assert_allclose(obj.coverage_point, cells.centroid)
    W = np.array([-2 * alpha * cells.mass[i] * np.eye(2) - beta / (n - 1) * inv_d for i in range(n)])
    np.testing.assert_allclose(obj.weight, W, rtol=1e-12)
    grad = np.array([-2 * alpha * cells.mass[i] * (cells.centroid[i] - p[i]) - beta / (n - 1) * inv_d @ (c_d[i] - p[i])
                     for i in range(n)])
    np.testing.assert_allclose(obj.gradient, grad, rtol=1e-10, atol=1e-12)
    if beta > 0:
        # the KL part of the gradient is ∂D/∂p_i (4.23), written out
        dDdp = -(inv_d @ (target.mean - mu_p)) / n + (p - mu_p) @ (inv_d - np.linalg.inv(s_p)).T / (n - 1)
        np.testing.assert_allclose(grad + 2 * alpha * cells.mass[:, None] * (cells.centroid - p), beta * dDdp,
                                   rtol=1e-8, atol=1e-10)
    ct = np.array([p[i] + np.linalg.solve(W[i], grad[i]) for i in range(n)]) if (alpha > 0 or beta > 0) else p
    np.testing.assert_allclose(obj.combined_point, ct, rtol=1e-10)
    assert obj.stalled.dtype == bool and not obj.stalled.any()
    assert obj.sigma_p_regularised is False


def _moving_target():
    return LinearSchedule(GaussianPose((50.0, 60.0), 15.0, 11.0, 0.3), GaussianPose((90.0, 70.0), 20.0, 9.0, -0.2),
                          50.0).at(12.0)


def test_coverage_only_with_collinear_agents_reports_D_infinite_and_no_rate():
    """β = 0 and Σ_P exactly singular (collinear agents): D = ∞ is reported, ∂D/∂t = 0, J = αH and J̇ = αḢ
    stay finite, and no floating-point warning is raised (D's formula is not evaluated at det Σ_P = 0)."""
    import warnings

    rng = np.random.default_rng(5)
    p = np.array([[10.0, 40.0], [30.0, 40.0], [50.0, 40.0]])
    cells = _cells(3, rng)
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        obj = evaluate(p, cells, _moving_target(), 10.0, 0.0)
    assert obj.D == float("inf") and obj.dD_dt == 0.0
    assert obj.J == pytest.approx(10.0 * cells.coverage.sum(), rel=1e-14)
    assert obj.dJ_dt == pytest.approx(10.0 * cells.coverage_rate.sum(), rel=1e-14)


def test_coverage_only_reports_D_for_a_small_but_regular_formation():
    """β = 0 with det Σ_P < 1 (agents within a unit of each other): D is still its finite value (4.9)."""
    rng = np.random.default_rng(6)
    p = np.array([[50.0, 60.0], [50.4, 60.1], [50.1, 60.5], [49.8, 60.2]])
    assert 0 < np.linalg.det(np.cov(p.T)) < 1
    target = _moving_target()
    obj = evaluate(p, _cells(4, rng), target, 10.0, 0.0)
    mu_p, s_p = p.mean(axis=0), np.cov(p.T)
    assert obj.D == pytest.approx(_kl(mu_p, s_p, target.mean, target.cov), rel=1e-12)
    assert np.isfinite(obj.dD_dt) and obj.dD_dt != 0.0


def test_stalled_is_a_bool_array_whatever_the_cells_give():
    from dataclasses import replace

    rng = np.random.default_rng(3)
    p = rng.uniform(20, 120, (5, 2))
    cells = _cells(5, rng, degenerate=(2,))
    cells = replace(cells, degenerate=np.array([0, 0, 1, 0, 0]))
    obj = evaluate(p, cells, _moving_target(), 10.0, 0.0)
    assert obj.stalled.dtype == bool and obj.stalled.tolist() == [False, False, True, False, False]


def test_coverage_only_stalls_exactly_the_massless_cells():
    rng = np.random.default_rng(3)
    p = rng.uniform(20, 120, (5, 2))
    cells = _cells(5, rng, degenerate=(2,))
    target = LinearSchedule(GaussianPose((50.0, 60.0), 15.0, 11.0, 0.3), GaussianPose((50.0, 60.0), 15.0, 11.0, 0.3),
                            10.0).at(1.0)
    obj = evaluate(p, cells, target, 10.0, 0.0)
    assert obj.stalled.tolist() == [False, False, True, False, False]
    np.testing.assert_array_equal(obj.combined_point[2], p[2])
    np.testing.assert_allclose(np.delete(obj.combined_point, 2, 0), np.delete(cells.centroid, 2, 0))
    np.testing.assert_array_equal(obj.gradient[2], [0.0, 0.0])


def test_regularisation_values():
    """Σ_P + εI with ε = ½·10⁻⁹ tr Σ_d exactly where Σ_P is singular or worse conditioned than 10¹²."""
    s_d = np.array([[400.0, 30.0], [30.0, 100.0]])
    singular = np.array([[4.0, 2.0], [2.0, 1.0]])
    out, flag = regularised_covariance(singular, s_d)
    assert flag
    np.testing.assert_allclose(out, singular + 0.5e-9 * 500.0 * np.eye(2), rtol=0, atol=1e-15)
    fine = np.diag([1.0, 1e-11])  # condition 1e11: kept
    assert regularised_covariance(fine, s_d)[1] is False
    bad = np.diag([1.0, 1e-13])  # condition 1e13: regularised
    assert regularised_covariance(bad, s_d)[1] is True
    assert objectives.SINGULAR_CONDITION == 1e12
    # "exceeds": a condition number of exactly 1e12 is kept, the next float above it is not
    assert regularised_covariance(np.diag([1e12, 1.0]), s_d)[1] is False
    assert regularised_covariance(np.diag([np.nextafter(1e12, np.inf), 1.0]), s_d)[1] is True


def test_regularisation_of_zero_and_negative_eigenvalues():
    """A zero or (by rounding) negative smallest eigenvalue is regularised, without a division warning."""
    import warnings

    s_d = np.array([[400.0, 30.0], [30.0, 100.0]])
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        for sigma in (np.diag([1.0, 0.0]), np.diag([1.0, -1e-20]), np.diag([-1e-20, 3.0])):
            out, flag = regularised_covariance(sigma, s_d)
            assert flag
            np.testing.assert_allclose(out, sigma + 0.5e-9 * 500.0 * np.eye(2), rtol=0, atol=1e-15)
