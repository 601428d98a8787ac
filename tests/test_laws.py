"""Control laws (docs/model.md §5), their singular cases, and the target schedules (docs/model.md §1, §7)."""

import numpy as np
import pytest

from kltaichi.laws import command, limit_speed, non_autonomous
from kltaichi.objectives import Objective
from kltaichi.targets import GaussianPose, LinearSchedule, StaticTarget, covariance


def fake_objective(gradient, combined_point, dJ_dt=0.0):
    n = len(gradient)
    return Objective(H=1.0, D=1.0, J=1.0, dH_dt=0.0, dD_dt=0.0, dJ_dt=dJ_dt, gradient=np.asarray(gradient, float),
                     weight=np.tile(-np.eye(2), (n, 1, 1)), combined_point=np.asarray(combined_point, float),
                     coverage_point=np.zeros((n, 2)), kl_point=np.zeros((n, 2)), mu_p=np.zeros(2),
                     sigma_p=np.eye(2), sigma_p_regularised=False, stalled=np.zeros(n, bool))


def test_autonomous_is_gradient_descent():
    """u_i = −k ∂J/∂p_i (4.28), and J̇ = −k Σ‖∂J/∂p_i‖²."""
    g = np.array([[1.0, -2.0], [0.5, 0.0]])
    cmd = command("autonomous", fake_objective(g, np.zeros((2, 2))), np.zeros((2, 2)), gain=0.3)
    np.testing.assert_allclose(cmd.u, -0.3 * g)
    assert cmd.dJ_dt_predicted == pytest.approx(-0.3 * np.sum(g * g))


def test_non_autonomous_lemma_1():
    """Along the law (4.30–4.31), J̇ = Σ g_i·u_i + ∂J/∂t = −k Σ‖c̃_i − p_i‖² (Lemma 1), for any ∂J/∂t."""
    rng = np.random.default_rng(3)
    p = rng.normal(size=(6, 2))
    ct = p + rng.normal(size=(6, 2))
    g = -(ct - p) * rng.uniform(0.5, 2.0, size=(6, 1))
    for dJdt in (0.0, 3.7, -12.0):
        cmd = command("non-autonomous", fake_objective(g, ct, dJdt), p, gain=0.8)
        assert cmd.dJ_dt_predicted == pytest.approx(-0.8 * np.sum((ct - p) ** 2), rel=1e-12)
        lam = np.sum(g * g, axis=1) / np.sum(g * g)
        expected = g / np.sum(g * g, axis=1)[:, None] * (-0.8 * np.sum((ct - p) ** 2, axis=1) - lam * dJdt)[:, None]
        np.testing.assert_allclose(cmd.u, expected, rtol=1e-12)


def test_agent_at_its_stationary_point_gets_no_tracking_term():
    """g_i = 0: u_i = 0 (the limit of the tracking term) and λ_i = 0."""
    p = np.zeros((2, 2))
    g = np.array([[0.0, 0.0], [1.0, 0.0]])
    ct = np.array([[0.0, 0.0], [-1.0, 0.0]])
    direction, speed, floored = non_autonomous(fake_objective(g, ct, dJ_dt=2.0), p, gain=1.0, gradient_floor=1e-12)
    u = direction * speed[:, None]
    assert not floored
    np.testing.assert_array_equal(u[0], [0.0, 0.0])
    assert np.all(np.isfinite(u))


def test_vanishing_gradients_with_moving_target_are_floored():
    """Σ_j‖g_j‖² → 0 with ∂J/∂t ≠ 0: the drift denominator is held at the floor, flagged, finite."""
    p = np.zeros((3, 2))
    g = np.full((3, 2), 1e-9)
    cmd = command("non-autonomous", fake_objective(g, p, dJ_dt=5.0), p, gain=1.0, gradient_floor=1e-12)
    assert cmd.drift_floored
    assert np.all(np.isfinite(cmd.u))
    assert np.max(np.abs(cmd.u)) <= 5.0 * 1e-9 / 1e-12 * (1 + 1e-12)
    zero = command("non-autonomous", fake_objective(np.zeros((3, 2)), p, dJ_dt=5.0), p, gain=1.0)
    np.testing.assert_array_equal(zero.u, np.zeros((3, 2)))  # nothing to push along: no motion


def test_speed_limit_saturates_and_reports():
    """The law's command through its one speed limit: a command beyond u_max keeps its direction at length
    u_max and is flagged; one within it is unchanged; without u_max nothing is limited."""
    g = np.array([[-3.0, -4.0], [-0.3, -0.4], [0.0, 0.0]])  # u = −k g for the autonomous law
    cmd = command("autonomous", fake_objective(g, np.zeros((3, 2))), np.zeros((3, 2)), gain=1.0, u_max=1.0)
    assert cmd.saturated.tolist() == [True, False, False]
    np.testing.assert_allclose(cmd.u[0], [0.6, 0.8])
    np.testing.assert_allclose(cmd.u[1:], -g[1:])
    # the prediction uses the limited command: Σ g·u
    assert cmd.dJ_dt_predicted == pytest.approx(float(np.sum(g * cmd.u)))
    free = command("autonomous", fake_objective(g, np.zeros((3, 2))), np.zeros((3, 2)), gain=1.0)
    np.testing.assert_allclose(free.u, -g)
    assert not free.saturated.any()
    speed, limited = limit_speed(np.array([2.0, -2.0, 1.0, -0.5]), 1.0)
    np.testing.assert_array_equal(speed, [1.0, -1.0, 1.0, -0.5])
    assert limited.tolist() == [True, True, False, False]  # exactly u_max is not limited


def test_huge_commands_are_limited_not_lost():
    """A command of 1e160 is limited to u_max in its direction (no overflow of ‖u‖² to inf, or of the
    scale factor to 0)."""
    g = np.array([[-1e160, 0.0], [0.0, 1e200]])
    cmd = command("autonomous", fake_objective(g, np.zeros((2, 2))), np.zeros((2, 2)), gain=1.0, u_max=10.0)
    np.testing.assert_allclose(cmd.u, [[10.0, 0.0], [0.0, -10.0]])
    assert cmd.saturated.all()


def test_tiny_gradient_moves_at_the_speed_limit():
    """‖g_i‖ = 1e-170 (a far agent's cell with a tiny mass): ‖g_i‖² underflows, but the law still
    commands a large speed along −g_i, limited to u_max."""
    p = np.zeros((2, 2))
    g = np.array([[1e-170, 0.0], [0.0, 1.0]])
    ct = np.array([[-5.0, 0.0], [0.0, -1.0]])
    cmd = command("non-autonomous", fake_objective(g, ct, dJ_dt=0.0), p, gain=1.0, u_max=10.0)
    np.testing.assert_allclose(cmd.u[0], [-10.0, 0.0])
    assert cmd.saturated.tolist() == [True, False]


def _drift_reference(g, dJdt, floor):
    """The drift term of (4.30–4.31), written out: −λ_i ∂J/∂t g_i/‖g_i‖² with λ_i = ‖g_i‖²/Σ_j‖g_j‖², the sum
    held at ``floor`` when it is smaller (so the term is −∂J/∂t g_i / max(Σ_j‖g_j‖², floor))."""
    total = sum(float(gi @ gi) for gi in g)
    return np.array([-dJdt * gi / max(total, floor) for gi in g])


@pytest.mark.parametrize("dJdt", [4.0, -4.0])
def test_floored_drift_value_and_sign(dJdt):
    """With Σ‖g_j‖² below the floor, each agent's drift is −∂J/∂t g_i/floor: its value and its sign (against
    the motion of J when ∂J/∂t > 0), and it is flagged. The tracking term is zero here (c̃ = p)."""
    p = np.zeros((3, 2))
    g = np.array([[1e-7, 0.0], [0.0, -2e-7], [3e-7, 1e-7]])
    floor = 1e-9
    cmd = command("non-autonomous", fake_objective(g, p, dJ_dt=dJdt), p, gain=1.0, gradient_floor=floor)
    assert cmd.drift_floored
    np.testing.assert_allclose(cmd.u, _drift_reference(g, dJdt, floor), rtol=1e-12)
    # J̇ = Σ g·u + ∂J/∂t: the floored drift cancels only part of ∂J/∂t, with the right sign
    assert cmd.dJ_dt_predicted == pytest.approx(dJdt * (1 - np.sum(g * g) / floor), rel=1e-12)
    unfloored = command("non-autonomous", fake_objective(g, p, dJ_dt=dJdt), p, gain=1.0, gradient_floor=1e-15)
    assert not unfloored.drift_floored
    np.testing.assert_allclose(unfloored.u, _drift_reference(g, dJdt, 1e-15), rtol=1e-12)
    assert unfloored.dJ_dt_predicted == pytest.approx(0.0, abs=1e-9 * abs(dJdt))


def test_others_share_the_drift_when_one_agent_is_stationary():
    """Agent 0 at its stationary point (g_0 = 0): λ_0 = 0 and the others' shares λ_j = ‖g_j‖²/Σ_{k≠0}‖g_k‖²
    sum to 1, so their drift still cancels ∂J/∂t exactly."""
    rng = np.random.default_rng(7)
    p = rng.normal(size=(4, 2))
    g = np.vstack([[0.0, 0.0], rng.normal(size=(3, 2))])
    ct = p.copy()  # no tracking term: the drift alone
    dJdt = 2.5
    cmd = command("non-autonomous", fake_objective(g, ct, dJ_dt=dJdt), p, gain=1.0)
    np.testing.assert_array_equal(cmd.u[0], [0.0, 0.0])
    others = g[1:]
    share = np.sum(others * others, axis=1) / np.sum(others * others)
    assert share.sum() == pytest.approx(1.0)
    expected = -share[:, None] * dJdt * others / np.sum(others * others, axis=1)[:, None]
    np.testing.assert_allclose(cmd.u[1:], expected, rtol=1e-12)
    assert float(np.sum(g * cmd.u)) == pytest.approx(-dJdt, rel=1e-12)


def test_stationary_agent_has_zero_direction_and_speed_without_warnings():
    """g_i = 0: the returned direction ĝ_i and speed are both 0 (not just their product), and no
    floating-point warning is raised on the way (0/0 never formed)."""
    import warnings

    from kltaichi.laws import autonomous

    p = np.zeros((2, 2))
    g = np.array([[0.0, 0.0], [3.0, 4.0]])
    ct = np.array([[1.0, 0.0], [-1.0, 0.0]])  # agent 0 is not at c̃ yet its gradient vanishes (stalled)
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        direction, speed = autonomous(fake_objective(g, ct), gain=2.0)
        np.testing.assert_array_equal(direction, [[0.0, 0.0], [0.6, 0.8]])
        np.testing.assert_array_equal(speed, [0.0, -10.0])
        direction, speed, floored = non_autonomous(fake_objective(g, ct, dJ_dt=1.0), p, gain=1.0,
                                                   gradient_floor=1e-12)
        np.testing.assert_array_equal(direction, [[0.0, 0.0], [0.6, 0.8]])
        assert speed[0] == 0.0 and not floored
        # agent 1: −k‖c̃ − p‖²/‖g‖ − ∂J/∂t ‖g‖/Σ‖g‖² = −1/5 − 5/25
        assert speed[1] == pytest.approx(-0.4, rel=1e-14)


@pytest.mark.parametrize("dJdt", [0.0, 1.0, -3.0])
def test_all_gradients_zero(dJdt):
    """Every g_i = 0: no motion at all; the step counts as floored exactly when ∂J/∂t ≠ 0."""
    p = np.zeros((3, 2))
    direction, speed, floored = non_autonomous(fake_objective(np.zeros((3, 2)), p + 1.0, dJ_dt=dJdt), p,
                                               gain=1.0, gradient_floor=1e-12)
    np.testing.assert_array_equal(speed, np.zeros(3))
    np.testing.assert_array_equal(direction, np.zeros((3, 2)))
    assert floored is (dJdt != 0.0)


def test_floor_decision_uses_the_sum_of_all_squared_gradients():
    """The floor acts when Σ_j‖g_j‖² < floor, strictly, summed over every agent (not the largest one,
    nor n times it), and for any ∂J/∂t ≠ 0 (also 1)."""
    p = np.zeros((2, 2))

    def floored(g, floor, dJdt=1.0):
        return command("non-autonomous", fake_objective(np.asarray(g, float), p, dJ_dt=dJdt), p, gain=1.0,
                       gradient_floor=floor).drift_floored

    two_equal = [[1e-6, 0.0], [0.0, 1e-6]]  # Σ = 2e-12, largest² = 1e-12
    assert not floored(two_equal, 1.5e-12)
    assert floored(two_equal, 2.5e-12)
    unequal = [[1e-6, 0.0], [0.0, 1e-9]]  # Σ = 1.000001e-12, n·largest² = 2e-12
    assert floored(unequal, 1.5e-12)
    exact = [[2.0 ** -20, 0.0], [0.0, 0.0]]  # Σ = 2⁻⁴⁰ exactly: at the floor is not below it
    assert not floored(exact, 2.0 ** -40)
    assert floored(exact, 2.0 ** -40 * (1 + 1e-15))
    assert not floored(unequal, 1.5e-12, dJdt=0.0)


def test_command_defaults_and_flag_types():
    """The documented defaults: gradient_floor = 1e-12, no speed limit; the flags are plain bools (the
    autonomous law never floors), ``saturated`` a bool array."""
    p = np.zeros((2, 2))
    g = np.array([[1e-4, 0.0], [0.0, 2e-4]])  # Σ‖g‖² = 5e-8: above the default floor, below 1
    obj = fake_objective(g, p, dJ_dt=1.0)
    default = command("non-autonomous", obj, p, gain=1.0)
    assert default.drift_floored is False
    np.testing.assert_array_equal(default.u, command("non-autonomous", obj, p, 1.0, None, 1e-12).u)
    auto = command("autonomous", obj, p, gain=1.0)
    assert auto.drift_floored is False
    for cmd in (default, auto):
        assert cmd.saturated.dtype == bool and not cmd.saturated.any()
    speed, limited = limit_speed(np.array([1.0, -2.0]), None)
    assert limited.dtype == bool and limited.tolist() == [False, False]


def test_unknown_law():
    with pytest.raises(ValueError, match="law must be one of"):
        command("lloyd", fake_objective(np.zeros((2, 2)), np.zeros((2, 2))), np.zeros((2, 2)), 1.0)


# ------------------------------------------------------------------------------------------ targets
def test_linear_schedule_rates_match_finite_differences():
    """μ̇_d and Σ̇_d of the 5.2.1 schedule against central differences of μ_d(t), Σ_d(t)."""
    s = LinearSchedule(GaussianPose((30.0, 75.0), 16.0, 16.0, 0.1), GaussianPose((80.0, 75.0), 22.0, 10.0, -0.4), 150.0)
    eps = 1e-5
    for t in (0.5, 37.0, 149.0):
        now, plus, minus = s.at(t), s.at(t + eps), s.at(t - eps)
        np.testing.assert_allclose(now.mean_rate, (plus.mean - minus.mean) / (2 * eps), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(now.cov_rate, (plus.cov - minus.cov) / (2 * eps), rtol=1e-6, atol=1e-8)


def test_linear_schedule_held_after_its_end():
    s = LinearSchedule(GaussianPose((30.0, 75.0), 16.0, 16.0, 0.0), GaussianPose((80.0, 75.0), 22.0, 10.0, 0.0), 150.0)
    end = s.at(150.0)
    later = s.at(400.0)
    np.testing.assert_allclose(end.mean, [80.0, 75.0])
    np.testing.assert_allclose(later.cov, covariance(22.0, 10.0, 0.0))
    assert np.all(later.mean_rate == 0) and np.all(later.cov_rate == 0) and np.all(end.cov_rate == 0)
    np.testing.assert_allclose(s.at(75.0).mean, [55.0, 75.0])
    np.testing.assert_allclose(s.at(0.0).mean_rate, [50.0 / 150.0, 0.0])


def test_static_target_has_zero_rates():
    st = StaticTarget(np.array([100.0, 70.0]), np.array([[400.0, -100.0], [-100.0, 600.0]])).at(12.0)
    assert np.all(st.mean_rate == 0) and np.all(st.cov_rate == 0)
