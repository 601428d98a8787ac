"""Targets beyond one Gaussian (docs/model.md §8): mixtures and images, their moments, the engine's cell
integrals of them against independent references, and finite-difference checks of ∂J/∂p_i and ∂J/∂t."""

import os

import numpy as np
import pytest

import kltaichi
from kltaichi.objectives import evaluate
from kltaichi.reference import image_breaks, polygon_integrals, reference_labels
from kltaichi.targets import GaussianPose, ImageTarget, LinearSchedule, MixtureTarget, StaticTarget, covariance

EXTENT = (0.0, 150.0, 0.0, 150.0)
#: the moments' tests are pure NumPy (and run under mutation testing); those of the engine are marked
engine = pytest.mark.engine


@pytest.fixture(scope="module")
def grid():
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))
    return kltaichi.VoronoiGrid(EXTENT, 600)


def mixture():
    """Three components, two moving towards the third's place."""
    return MixtureTarget((0.5, 0.3, 0.2), (
        LinearSchedule(GaussianPose((40, 50), 12, 9, 0.3), GaussianPose((80, 80), 14, 14, 0.0), 100.0),
        LinearSchedule(GaussianPose((110, 60), 10, 16, -0.2), GaussianPose((80, 80), 14, 14, 0.0), 100.0),
        StaticTarget(np.array([75.0, 120.0]), covariance(9.0, 7.0, 0.15))))


def image(moving=True):
    """A smooth two-blob picture on 80 × 64 texels over part of Ω, shifted by 8 texels between two frames."""
    yy, xx = np.mgrid[0:64, 0:80]
    img = np.exp(-((xx - 40) ** 2 / 200 + (yy - 30) ** 2 / 80)) + 0.5 * np.exp(-((xx - 15) ** 2 + (yy - 50) ** 2) / 30)
    frames = [img, np.roll(img, 8, axis=1)] if moving else [img]
    return ImageTarget(frames, (20, 130, 30, 120), EXTENT, times=[0.0, 50.0] if moving else None)


def agents(n=60, seed=1):
    return np.random.default_rng(seed).uniform(10, 140, (n, 2))


def _errors(cells, ref, floor=1e-6):
    ok = ref["mass"] > floor
    mass = np.abs(cells.mass - ref["mass"])[ok] / ref["mass"][ok]
    centroid = np.linalg.norm(cells.centroid - ref["centroid"], axis=1)[ok]
    coverage = np.abs(cells.coverage - ref["coverage"])[ok] / ref["coverage"][ok]
    rate = np.abs(cells.coverage_rate - ref["coverage_rate"]).max() / np.abs(ref["coverage_rate"]).max()
    return mass, centroid, coverage, rate


# ------------------------------------------------------------------------------------------ moments
def _plane_moments(evaluate, t):
    """∫φ, ∫qφ, ∫qqᵀφ over a box far wider than the density, by a 400-node Gauss–Legendre product rule."""
    u, w = np.polynomial.legendre.leggauss(400)
    x = -150 + 225 * (u + 1)  # [−150, 300]²
    X, Y = np.meshgrid(x, x)
    W = np.outer(w, w) * 225 ** 2
    phi = evaluate(X, Y, t)[0] * W
    m0 = phi.sum()
    mean = np.array([(X * phi).sum(), (Y * phi).sum()]) / m0
    ex, ey = X - mean[0], Y - mean[1]
    cov = np.array([[(ex * ex * phi).sum(), (ex * ey * phi).sum()], [(ex * ey * phi).sum(), (ey * ey * phi).sum()]]) / m0
    return m0, mean, cov


@pytest.mark.parametrize("t", [0.0, 37.5, 100.0])
def test_mixture_moments_match_the_closed_forms(t):
    """μ_d = Σ w_k μ_k and Σ_d = Σ w_k (Σ_k + d_k d_kᵀ) (docs/model.md §8) against a quadrature of φ_d."""
    m = mixture()
    state = m.at(t)
    m0, mean, cov = _plane_moments(m.evaluate, t)
    assert m0 == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(state.mean, mean, rtol=1e-10)
    np.testing.assert_allclose(state.cov, cov, rtol=1e-8)


def test_mixture_moment_rates_match_finite_differences():
    """μ̇_d and Σ̇_d of the closed forms against central differences of μ_d(t), Σ_d(t)."""
    m, t, eps = mixture(), 40.0, 1e-4
    state, plus, minus = m.at(t), m.at(t + eps), m.at(t - eps)
    np.testing.assert_allclose(state.mean_rate, (plus.mean - minus.mean) / (2 * eps), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(state.cov_rate, (plus.cov - minus.cov) / (2 * eps), rtol=1e-8, atol=1e-8)


def test_mixture_rate_field_matches_a_finite_difference_in_time():
    """∂φ_d/∂t = Σ w_k ∂N_k/∂t (docs/model.md §8) against central differences of φ_d(q, t)."""
    m, t, eps = mixture(), 40.0, 1e-4
    X, Y = np.meshgrid(np.linspace(0, 150, 61), np.linspace(0, 150, 61))
    rate = m.evaluate(X, Y, t)[1]
    fd = (m.evaluate(X, Y, t + eps)[0] - m.evaluate(X, Y, t - eps)[0]) / (2 * eps)
    np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(rate).max())


def test_image_moments_and_rates():
    """The image's mass is 1 over Ω and its exact moments agree with a fine midpoint sum of the bilinear
    interpolant (error O(h²) of that sum: 1e-6 here); the rates are the frame differences."""
    im, t = image(), 20.0
    n = 3000
    x = (np.arange(n) + 0.5) * 150 / n
    X, Y = np.meshgrid(x, x)
    phi = im.evaluate(X, Y, t)[0] * (150 / n) ** 2
    assert phi.sum() == pytest.approx(1.0, rel=1e-5)
    mean = np.array([(X * phi).sum(), (Y * phi).sum()]) / phi.sum()
    state = im.at(t)
    np.testing.assert_allclose(state.mean, mean, rtol=1e-6)
    ex, ey = X - mean[0], Y - mean[1]
    cov = np.array([[(ex * ex * phi).sum(), (ex * ey * phi).sum()], [(ex * ey * phi).sum(), (ey * ey * phi).sum()]])
    np.testing.assert_allclose(state.cov, cov / phi.sum(), rtol=1e-4, atol=1e-4 * np.abs(cov).max())
    eps = 1e-3
    plus, minus = im.at(t + eps), im.at(t - eps)
    np.testing.assert_allclose(state.mean_rate, (plus.mean - minus.mean) / (2 * eps), rtol=1e-7,
                               atol=1e-7 * np.abs(state.mean_rate).max())
    np.testing.assert_allclose(state.cov_rate, (plus.cov - minus.cov) / (2 * eps), rtol=1e-6,
                               atol=1e-7 * np.abs(state.cov_rate).max())
    held = im.at(80.0)
    assert np.all(held.mean_rate == 0) and np.all(held.cov_rate == 0)


def test_image_rejects_bad_frames():
    with pytest.raises(ValueError, match="≥ 0"):
        ImageTarget([-np.ones((4, 4))], (0, 1, 0, 1), EXTENT)
    with pytest.raises(ValueError, match="one time per frame"):
        ImageTarget([np.ones((4, 4)), np.ones((4, 4))], (0, 10, 0, 10), EXTENT, times=[1.0, 1.0])
    with pytest.raises(ValueError, match="does not overlap"):
        ImageTarget([np.ones((4, 4))], (200, 210, 0, 10), EXTENT)


# ------------------------------------------------------------------------------------------ the engine
@engine
def test_one_component_mixture_is_the_gaussian(grid):
    """A mixture of one component runs the single-Gaussian path: the same numbers."""
    p = agents()
    m = MixtureTarget((1.0,), (StaticTarget(np.array([70.0, 80.0]), covariance(15.0, 12.0, 0.2)),))
    s = m.at(0.0)
    a = grid.integrate(p, s.mean, s.cov, with_labels=False)
    b = grid.integrate(p, density=m.density(0.0), with_labels=False)
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.coverage, b.coverage)


@engine
def test_mixture_integrals_against_the_exact_polygons(grid):
    """Sub-pixel integrals of a moving three-component mixture against the exact Voronoi polygons, at 600²."""
    m, t, p = mixture(), 30.0, agents()
    cells = grid.integrate(p, density=m.density(t), with_labels=False)
    ref = polygon_integrals(p, EXTENT, density=lambda X, Y: m.evaluate(X, Y, t), max_diameter=1.5)
    mass, centroid, coverage, rate = _errors(cells, ref)
    assert np.median(mass) < 1e-8 and mass.max() < 1e-6
    assert centroid.max() < 1e-5
    assert coverage.max() < 1e-6
    assert rate < 1e-7


@engine
def test_sixteen_components_and_a_changing_count(grid):
    """Up to 16 components (no bound in the engine), the count changing from call to call: each equals the sum
    of its components integrated one at a time (to the sub-pixel rule's error: a cut pixel of a mixture is
    expanded once about its centre, not about each polygon's centroid per component)."""
    p = agents(40, seed=3)
    rng = np.random.default_rng(5)
    for k in (16, 5, 9):
        comps = tuple(StaticTarget(rng.uniform(30, 120, 2), covariance(*rng.uniform(6, 20, 2), 0.1)) for _ in range(k))
        w = rng.uniform(0.2, 1.0, k)
        m = MixtureTarget(tuple(w), comps)
        whole = grid.integrate(p, density=m.density(0.0), with_labels=False)
        parts = sum(wk * grid.integrate(p, c.mean, c.cov, with_labels=False).coverage
                    for wk, c in zip(m.weights, comps))
        np.testing.assert_allclose(whole.coverage, parts, rtol=1e-8, atol=1e-14)


@engine
@pytest.mark.parametrize("quadrature", ["midpoint"])
def test_midpoint_rule_for_a_mixture_and_an_image(grid, quadrature):
    """The midpoint rule evaluates the density at the pixel centres: the same sums as NumPy on the same labels."""
    p, t = agents(), 20.0
    labels, _ = reference_labels(p, EXTENT, 600)
    xs, ys = grid.pixel_centres()
    X, Y = np.meshgrid(xs, ys)
    for target in (mixture(), image()):
        cells = grid.integrate(p, density=target.density(t), quadrature=quadrature)
        np.testing.assert_array_equal(cells.labels, labels)
        phi, rate = target.evaluate(X, Y, t)
        h2 = grid.h ** 2
        mass = np.bincount(labels.ravel(), phi.ravel() * h2, len(p))
        r2 = (X - p[labels, 0]) ** 2 + (Y - p[labels, 1]) ** 2
        dot = np.bincount(labels.ravel(), (rate * r2).ravel() * h2, len(p))
        np.testing.assert_allclose(cells.mass, mass, rtol=1e-11, atol=1e-16)
        np.testing.assert_allclose(cells.coverage_rate, dot, rtol=1e-10, atol=1e-14 * np.abs(dot).max())


@engine
def test_image_integrals_against_the_exact_polygons(grid):
    """Sub-pixel integrals of a moving image against the exact polygons cut at the image's texel-centre lines
    (where the bilinear image has kinks, :func:`kltaichi.reference.image_breaks`), so that the reference is exact.
    The engine splits its pixels (uncut and cut) at those lines too: the mass and first moment are exact; H_i
    and Ḣ_i keep the rule's fourth-order term (their integrands are quartic on a piece)."""
    im, t, p = image(), 20.0, agents()
    cells = grid.integrate(p, density=im.density(t), with_labels=False)
    ref = polygon_integrals(p, EXTENT, density=lambda X, Y: im.evaluate(X, Y, t), max_diameter=50.0,
                            breaks=image_breaks(im))
    mass, centroid, coverage, rate = _errors(cells, ref, floor=1e-9)
    assert cells.mass.sum() == pytest.approx(1.0, abs=1e-12)
    assert mass.max() < 1e-12 and centroid.max() < 1e-5
    assert coverage.max() < 1e-6 and np.median(coverage) < 1e-8
    assert rate < 1e-8


@engine
def test_image_texels_under_half_a_pixel_are_refused(grid):
    """The kernels split a pixel at two texel lines per axis at most: texels under half a pixel are refused."""
    fine = ImageTarget([np.ones((64, 64))], (0.0, 10.0, 0.0, 10.0), EXTENT)  # texels 0.156 ≥ h/2 = 0.125
    grid.integrate(agents(), density=fine.density(0.0), with_labels=False)
    finer = ImageTarget([np.ones((100, 100))], (0.0, 10.0, 0.0, 10.0), EXTENT)  # texels 0.1 < 0.125
    with pytest.raises(kltaichi.GridInputError, match="smaller than half a pixel"):
        grid.integrate(agents(), density=finer.density(0.0), with_labels=False)


# ------------------------------------------------------------------------------------------ ∂J/∂p, ∂J/∂t
def _J(grid, p, target, t, alpha=10.0, beta=2e4):
    cells = grid.integrate(p, density=target.density(t), with_labels=False)
    return evaluate(p, cells, target.at(t), alpha, beta)


@engine
@pytest.mark.parametrize("kind", ["mixture", "image"])
def test_dJ_dp_matches_finite_difference(grid, kind):
    """∂J/∂p_i (4.26) with the target's own moments in D against central differences of J from the grid."""
    target = mixture() if kind == "mixture" else image()
    t = 30.0
    p = agents(12, seed=7) * 0.6 + 30
    obj = _J(grid, p, target, t)
    eps = 1e-4
    for i in (0, 5, 11):
        for k in (0, 1):
            e = np.zeros_like(p)
            e[i, k] = eps
            fd = (_J(grid, p + e, target, t).J - _J(grid, p - e, target, t).J) / (2 * eps)
            assert obj.gradient[i, k] == pytest.approx(fd, rel=2e-4, abs=1e-6 * np.abs(obj.gradient).max())


@engine
@pytest.mark.parametrize("kind", ["mixture", "image"])
@pytest.mark.parametrize("alpha,beta", [(10.0, 2e4), (10.0, 0.0)])
def test_dJ_dt_matches_finite_difference(grid, kind, alpha, beta):
    """∂J/∂t = α Σ Ḣ_i + β ∂D/∂t (4.32–4.37), with the moments' rates for D, against a difference in t."""
    target = mixture() if kind == "mixture" else image()
    p = agents(12, seed=8) * 0.6 + 30
    t, eps = 30.0, 1e-3
    obj = _J(grid, p, target, t, alpha, beta)
    fd = (_J(grid, p, target, t + eps, alpha, beta).J - _J(grid, p, target, t - eps, alpha, beta).J) / (2 * eps)
    assert obj.dJ_dt == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(obj.J))
