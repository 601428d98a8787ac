"""Target densities and schedules (docs/model.md §1, §7) against written-out values: covariances and their
rates, the held ends of schedules, key-frame poses, and the checks of a target given from Python."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kltaichi.targets import (CallableTarget, GaussianPose, Keyframe, KeyframeSchedule, LinearSchedule, StaticTarget,
                              covariance, covariance_rate)


def test_covariance_written_out():
    np.testing.assert_array_equal(covariance(3.0, 2.0, 0.5), [[9.0, 3.0], [3.0, 4.0]])
    np.testing.assert_array_equal(covariance(3.0, 2.0, -0.25), [[9.0, -1.5], [-1.5, 4.0]])


def test_covariance_rate_is_the_derivative_of_covariance():
    sx, sy, rho, dsx, dsy, drho = 3.0, 2.0, 0.4, 0.7, -0.3, 0.05
    eps = 1e-6
    fd = (covariance(sx + eps * dsx, sy + eps * dsy, rho + eps * drho)
          - covariance(sx - eps * dsx, sy - eps * dsy, rho - eps * drho)) / (2 * eps)
    np.testing.assert_allclose(covariance_rate(sx, sy, rho, dsx, dsy, drho), fd, rtol=1e-8)


def test_static_target():
    s = StaticTarget(np.array([1.0, 2.0]), np.eye(2) * 4)
    st = s.at(5.0)
    np.testing.assert_array_equal(st.mean, [1.0, 2.0])
    np.testing.assert_array_equal(st.cov, np.eye(2) * 4)
    assert not s.moving and np.all(st.mean_rate == 0) and np.all(st.cov_rate == 0)


def test_pose_array_order():
    np.testing.assert_array_equal(GaussianPose((1.0, 2.0), 3.0, 4.0, 0.5).as_array(), [1.0, 2.0, 3.0, 4.0, 0.5])


def test_linear_schedule_before_during_and_after():
    a, b = GaussianPose((10.0, 20.0), 4.0, 3.0, 0.0), GaussianPose((30.0, 10.0), 6.0, 2.0, 0.5)
    s = LinearSchedule(a, b, duration=20.0, t0=5.0)
    assert s.moving
    before = s.at(0.0)
    np.testing.assert_array_equal(before.mean, [10.0, 20.0])
    assert np.all(before.mean_rate == 0) and np.all(before.cov_rate == 0)
    start = s.at(5.0)  # the motion starts at t0: the rate is already the leg's
    np.testing.assert_allclose(start.mean_rate, [1.0, -0.5])
    mid = s.at(15.0)
    np.testing.assert_allclose(mid.mean, [20.0, 15.0])
    np.testing.assert_allclose(mid.cov, covariance(5.0, 2.5, 0.25))
    np.testing.assert_allclose(mid.cov_rate, covariance_rate(5.0, 2.5, 0.25, 0.1, -0.05, 0.025))
    end = s.at(25.0)
    np.testing.assert_allclose(end.mean, [30.0, 10.0])
    assert np.all(end.mean_rate == 0) and np.all(end.cov_rate == 0)
    np.testing.assert_allclose(s.at(99.0).cov, covariance(6.0, 2.0, 0.5))


def test_callable_target_passes_values_and_fills_rates():
    fn = lambda t: ([t, 2 * t], [[4.0, 1.0], [1.0, 3.0]])  # noqa: E731
    st = CallableTarget(fn).at(1.5)
    np.testing.assert_array_equal(st.mean, [1.5, 3.0])
    np.testing.assert_array_equal(st.cov, [[4.0, 1.0], [1.0, 3.0]])
    assert st.mean_rate.shape == (2,) and st.cov_rate.shape == (2, 2)
    assert np.all(st.mean_rate == 0) and np.all(st.cov_rate == 0)
    full = CallableTarget(lambda t: ([0, 0], np.eye(2), [1.0, 2.0], np.eye(2) * 0.5)).at(0.0)
    np.testing.assert_array_equal(full.mean_rate, [1.0, 2.0])
    np.testing.assert_array_equal(full.cov_rate, np.eye(2) * 0.5)


@pytest.mark.parametrize("value, message", [
    (([0, 0],), "must return (mean, cov)"),
    ("nope", "must return (mean, cov)"),
    (([0, 0, 0], np.eye(2)), "mean must be finite with shape (2,)"),
    (([0, 0], np.eye(3)), "cov must be finite with shape (2, 2)"),
    (([0, np.nan], np.eye(2)), "mean must be finite"),
    (([0, 0], np.eye(2), [0, 0], np.eye(3)), "cov_rate must be finite"),
    (([0, 0], [[1.0, 0.5], [0.4, 1.0]]), "symmetric positive definite"),
    (([0, 0], [[-1.0, 0.0], [0.0, -1.0]]), "symmetric positive definite"),
    (([0, 0], [[1.0, 2.0], [2.0, 1.0]]), "symmetric positive definite"),
])
def test_callable_target_checks_each_value(value, message):
    with pytest.raises(ValueError) as exc:
        CallableTarget(lambda t: value).at(2.0)
    assert message in str(exc.value) and "target(2)" in str(exc.value)


def test_callable_target_needs_a_callable():
    with pytest.raises(TypeError, match="expected a callable"):
        CallableTarget(3.0)


def test_keyframe_principal_axes():
    k = math.sqrt(-2 * math.log(0.05))
    mean, s1, s2, theta = Keyframe(0.0, (1.0, 2.0), semi_axes=(6.0, 3.0), angle=30.0).principal(0.95)
    np.testing.assert_array_equal(mean, [1.0, 2.0])
    assert (s1, s2, theta) == pytest.approx((6.0 / k, 3.0 / k, math.radians(30.0)))
    assert Keyframe(0.0, (0.0, 0.0), semi_axes=(6.0, 3.0)).principal(0.95)[3] == 0.0
    _, a, b, th = Keyframe(0.0, (0.0, 0.0), sigma_x=4.0, sigma_y=2.0, rho=0.0).principal(0.95)
    assert (a, b) == pytest.approx((4.0, 2.0)) and math.sin(th) == pytest.approx(0.0, abs=1e-12)
    _, a, b, th = Keyframe(0.0, (0.0, 0.0), sigma_x=2.0, sigma_y=4.0).principal(0.95)
    assert (a, b) == pytest.approx((4.0, 2.0)) and abs(math.cos(th)) == pytest.approx(0.0, abs=1e-12)


def test_keyframe_schedule_holds_and_interpolates():
    frames = (Keyframe(0.0, (0.0, 0.0), sigma_x=2.0, sigma_y=1.0, rho=0.0),
              Keyframe(10.0, (10.0, 20.0), sigma_x=4.0, sigma_y=1.0, rho=0.0))
    s = KeyframeSchedule(frames, "linear", 0.95)
    assert s.moving
    mid = s.at(5.0)
    np.testing.assert_allclose(mid.mean, [5.0, 10.0])
    np.testing.assert_allclose(mid.mean_rate, [1.0, 2.0])
    np.testing.assert_allclose(mid.cov, np.diag([9.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(mid.cov_rate, np.diag([2 * 3.0 * 0.2, 0.0]), atol=1e-12)
    for t, mean in ((-1.0, [0.0, 0.0]), (10.0, [10.0, 20.0]), (50.0, [10.0, 20.0])):
        st = s.at(t)
        np.testing.assert_allclose(st.mean, mean)
        assert np.all(st.mean_rate == 0) and np.all(st.cov_rate == 0)
    smooth = KeyframeSchedule(frames, "smoothstep", 0.95).at(2.5)
    tau = 0.25
    np.testing.assert_allclose(smooth.mean, np.array([10.0, 20.0]) * tau * tau * (3 - 2 * tau))
    np.testing.assert_allclose(smooth.mean_rate, np.array([10.0, 20.0]) * 6 * tau * (1 - tau) / 10.0)


def test_states_are_float_arrays_of_the_documented_shapes():
    """Integer input becomes float64 arrays of shapes (2,), (2, 2), (2,), (2, 2), for every kind of target."""
    states = [StaticTarget((1, 2), ((4, 1), (1, 3))).at(0.0),
              CallableTarget(lambda t: ((1, 2), ((4, 1), (1, 3)))).at(0.0),
              CallableTarget(lambda t: ((1, 2), ((4, 1), (1, 3)), (0, 1), ((1, 0), (0, 1)))).at(0.0)]
    for st in states:
        for value, shape in zip((st.mean, st.cov, st.mean_rate, st.cov_rate), ((2,), (2, 2), (2,), (2, 2))):
            assert value.shape == shape and value.dtype == np.float64


def test_callable_target_refuses_a_singular_covariance_and_names_the_rates():
    with pytest.raises(ValueError, match="symmetric positive definite"):
        CallableTarget(lambda t: ([0, 0], [[1.0, 1.0], [1.0, 1.0]])).at(0.0)  # det = 0
    with pytest.raises(ValueError, match=r"mean_rate must be finite with shape \(2,\)"):
        CallableTarget(lambda t: ([0, 0], np.eye(2), [0, 0, 0], np.eye(2))).at(0.0)


# ------------------------------------------------------------------------------------- the Gaussian field
def _moving():
    """A Gaussian that moves, stretches and turns (every entry of μ̇ and Σ̇ non-zero)."""
    return LinearSchedule(GaussianPose((40.0, 55.0), 12.0, 7.0, 0.4), GaussianPose((95.0, 80.0), 6.0, 15.0, -0.3), 80.0)


def test_gaussian_field_is_the_normal_density_and_its_time_derivative():
    """φ_d (eq. 4.7) against the bivariate normal density written out, and ∂φ_d/∂t (eqs. 4.34–4.35) against a
    central difference in t of φ_d along the schedule."""
    from kltaichi.targets import gaussian_and_rate

    schedule = _moving()
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 150, 400), rng.uniform(0, 150, 400)
    for t in (10.0, 47.0):
        s = schedule.at(t)
        (a, b), (_, c) = s.cov
        det = a * c - b * b
        ex, ey = x - s.mean[0], y - s.mean[1]
        expected = np.exp(-(c * ex * ex - 2 * b * ex * ey + a * ey * ey) / (2 * det)) / (2 * math.pi * math.sqrt(det))
        phi, rate = gaussian_and_rate(s, x, y)
        np.testing.assert_allclose(phi, expected, rtol=1e-12, atol=1e-300)
        eps = 1e-4
        fd = (gaussian_and_rate(schedule.at(t + eps), x, y)[0] - gaussian_and_rate(schedule.at(t - eps), x, y)[0]) / (2 * eps)
        np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_density_levels_are_the_mahalanobis_distance_or_the_log_density():
    """m² (docs/model.md §6, §8): for one Gaussian (q − μ)ᵀΣ⁻¹(q − μ); for a density with ``evaluate`` (a mixture,
    an image) −2 ln(φ/max φ), +inf where φ = 0, and +inf everywhere for a density that is zero at every point."""
    from kltaichi.targets import density_levels, gaussian_and_rate

    schedule = _moving()
    s = schedule.at(20.0)
    rng = np.random.default_rng(6)
    X, Y = rng.uniform(0, 150, (30, 20)), rng.uniform(0, 150, (30, 20))
    d = np.stack([X - s.mean[0], Y - s.mean[1]], axis=-1)
    maha = np.einsum("...i,ij,...j->...", d, np.linalg.inv(s.cov), d)
    np.testing.assert_allclose(density_levels(schedule, X, Y, 20.0, s.mean, s.cov), maha, rtol=1e-12)

    class Field:
        def __init__(self, scale):
            self.scale = scale

        def evaluate(self, X, Y, t):
            phi, rate = gaussian_and_rate(schedule.at(t), X, Y)
            return self.scale * np.where(X > 140, 0.0, phi), rate

    X[0, 0] = 145.0
    m2 = density_levels(Field(3.0), X, Y, 20.0, None, None)
    phi = np.where(X > 140, 0.0, gaussian_and_rate(s, X, Y)[0])
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(m2, -2 * np.log(phi / phi.max()), rtol=1e-12)
    assert np.isinf(m2[0, 0]) and m2[0, 0] > 0 and np.min(m2) == 0.0
    assert np.all(np.isposinf(density_levels(Field(0.0), X, Y, 20.0, None, None)))
