"""The target densities of docs/model.md §8 against computations written out here, in pure NumPy (they run under
mutation testing): the image target's bilinear interpolant as a sum of tensor-product hat functions, its mass
and moments over Ω ∩ R in closed form, its blend in time between frames; the mixture's packed description for
the kernels unpacked and evaluated independently; the validation of both, message by message."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
from numpy.polynomial import Polynomial

from kltaichi.cells.common import TARGET_PARAMETERS, target_vector
from kltaichi.targets import (GaussianPose, ImageTarget, Keyframe, KeyframeSchedule, LinearSchedule, MixtureTarget,
                              StaticTarget, density_levels)


# ---------------------------------------------------------------------------------------------- references
def hats(coord, start, width, count):
    """The hat functions max(0, 1 − |q − c_i|/width) of the ``count`` texel centres c_i = start + (i + ½)·width
    at ``coord`` (any shape), stacked on a last axis."""
    centres = start + (np.arange(count) + 0.5) * width
    return np.maximum(0.0, 1.0 - np.abs((np.asarray(coord, float)[..., None] - centres) / width))


def image_value(frame, region, x, y):
    """φ of one frame (row 0 at ymin) as Σ_ij F_ji hat_i(x) hat_j(y), zero outside the closed rectangle R: the
    bilinear interpolant between texel centres with one ring of zero texels around the frame (eq. 8.4)."""
    x0, x1, y0, y1 = region
    H, W = frame.shape
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    hx = hats(x, x0, (x1 - x0) / W, W)
    hy = hats(y, y0, (y1 - y0) / H, H)
    phi = np.einsum("...j,ji,...i->...", hy, frame, hx)
    return np.where((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1), phi, 0.0)


def hat_integrals(start, width, count, lo, hi, power):
    """∫_lo^hi q^power hat_i(q) dq for each texel centre c, in closed form: with q = c + width·r, each hat is the
    two linear pieces 1 + r on [−1, 0] and 1 − r on [0, 1]."""
    out = np.zeros(count)
    for i in range(count):
        c = start + (i + 0.5) * width
        for a, b, sign in ((-1.0, 0.0, 1.0), (0.0, 1.0, -1.0)):
            a, b = max(a, (lo - c) / width), min(b, (hi - c) / width)
            if b > a:
                primitive = (Polynomial([c, width]) ** power * Polynomial([1.0, sign])).integ()
                out[i] += width * (primitive(b) - primitive(a))
    return out


def image_moments(frame, region, extent):
    """∫φ, ∫xφ, ∫yφ, ∫x²φ, ∫xyφ, ∫y²φ over Ω ∩ R of one (unnormalised) frame, exactly."""
    x0, x1, y0, y1 = region
    H, W = frame.shape
    lo_x, hi_x, lo_y, hi_y = max(x0, extent[0]), min(x1, extent[1]), max(y0, extent[2]), min(y1, extent[3])
    ix = [hat_integrals(x0, (x1 - x0) / W, W, lo_x, hi_x, n) for n in range(3)]
    iy = [hat_integrals(y0, (y1 - y0) / H, H, lo_y, hi_y, n) for n in range(3)]
    return np.array([iy[a] @ frame @ ix[b] for b, a in ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))])


def normalised(frame, region, extent):
    """The frame scaled to mass 1 over Ω ∩ R."""
    frame = np.asarray(frame, float)
    return frame / image_moments(frame, region, extent)[0]


def blend(times, t):
    """(k_a, k_b, s, 1/interval) of eq. 8.5, spelled out: held at the first frame before t_0, at the last from
    t_m on, and on [t_k, t_(k+1)) the frames k and k + 1 with s = (t − t_k)/(t_(k+1) − t_k)."""
    if t < times[0] or len(times) == 1:
        return 0, 0, 0.0, 0.0
    if t >= times[-1]:
        return len(times) - 1, len(times) - 1, 0.0, 0.0
    k = max(i for i in range(len(times)) if times[i] <= t)
    return k, k + 1, (t - times[k]) / (times[k + 1] - times[k]), 1.0 / (times[k + 1] - times[k])


def normal(x, y, mean, cov):
    """The bivariate normal density N(q; μ, Σ) written out (eq. 4.7)."""
    (a, b), (_, c) = cov
    det = a * c - b * b
    ex, ey = x - mean[0], y - mean[1]
    return np.exp(-(c * ex * ex - 2 * b * ex * ey + a * ey * ey) / (2 * det)) / (2 * math.pi * math.sqrt(det))


def exact(message):
    """A pattern that matches the whole message and nothing else."""
    return "^" + re.escape(message) + "$"


# ---------------------------------------------------------------------------------------------- an image target
EXTENT = (0.0, 20.0, -5.0, 10.0)
REGION = (1.0, 9.0, -2.0, 2.5)  # inside Ω; 4 × 3 texels of 2 × 1.5
TIMES = (2.0, 5.0, 9.0)
FRAMES = (np.array([[3.0, 0.0, 5.0, 1.0], [2.0, 7.0, 0.0, 4.0], [6.0, 1.0, 2.0, 8.0]]),
          np.array([[0.0, 4.0, 1.0, 6.0], [5.0, 2.0, 9.0, 0.0], [1.0, 3.0, 0.0, 2.0]]),
          np.array([[7.0, 1.0, 0.0, 3.0], [0.0, 6.0, 2.0, 5.0], [4.0, 0.0, 8.0, 1.0]]))


def three_frames():
    return ImageTarget(FRAMES, REGION, EXTENT, times=TIMES)


def probe_points():
    """Points of R: texel centres, the texel-centre lines, the four edges and corners of R (where the padded
    ring halves the edge texels), and scattered points; then points just and far outside R."""
    rng = np.random.default_rng(11)
    xs = np.array([1.0, 1.5, 2.0, 2.7, 3.0, 5.0, 6.2, 7.0, 8.0, 8.5, 9.0])
    ys = np.array([-2.0, -1.8, -1.25, -1.0, -0.5, 0.25, 0.5, 1.0, 1.75, 2.2, 2.5])
    X, Y = np.meshgrid(xs, ys)
    inside = (np.concatenate([X.ravel(), rng.uniform(1, 9, 200)]),
              np.concatenate([Y.ravel(), rng.uniform(-2, 2.5, 200)]))
    outside = (np.array([1.0 - 1e-9, 9.0 + 1e-9, 5.0, 5.0, -1e6, 1e6, 5.0, 5.0, -1e6, 1e6]),
               np.array([0.0, 0.0, -2.0 - 1e-9, 2.5 + 1e-9, 0.0, 0.0, -1e6, 1e6, -1e6, 1e6]))
    return inside, outside


def test_image_frames_are_normalised_to_mass_one_over_the_region():
    """Each stored frame is F / ∫_{Ω∩R} φ_F (eq. 8.4), with the mass of the hat-function interpolant in closed
    form; an image inside Ω keeps its shape (every texel scaled alike)."""
    im = three_frames()
    assert len(im.frames) == 3
    for stored, frame in zip(im.frames, FRAMES):
        assert stored.dtype == np.float64 and stored.shape == (3, 4)
        np.testing.assert_allclose(stored, normalised(frame, REGION, EXTENT), rtol=1e-13)


def test_image_is_bilinear_between_texel_centres_and_zero_outside_the_region():
    """φ_d at texel centres is the texel, between centres the bilinear (hat-function) interpolant, on R's edges
    half-way to the zero ring, and zero outside the closed rectangle R, near or far (docs/model.md §8, the
    kernels' image_frame_jet)."""
    im = ImageTarget([FRAMES[0]], REGION, EXTENT)
    G = normalised(FRAMES[0], REGION, EXTENT)
    (x, y), (ox, oy) = probe_points()
    phi, rate = im.evaluate(x, y, 0.0)
    np.testing.assert_allclose(phi, image_value(G, REGION, x, y), rtol=1e-13, atol=1e-15)
    assert np.all(rate == 0)
    # spot values by hand: the centre of texel (i=1, j=2) is (4, 1.75); R's corner (1, −2) is a quarter of
    # texel (0, 0); the middle of R's left edge at texel row 1 is half of that texel
    np.testing.assert_allclose(im.evaluate(np.array([4.0, 1.0, 1.0]), np.array([1.75, -2.0, 0.25]), 0.0)[0],
                               [G[2, 1], 0.25 * G[0, 0], 0.5 * G[1, 0]], rtol=1e-14)
    out_phi, out_rate = im.evaluate(ox, oy, 0.0)
    assert np.all(out_phi == 0) and np.all(out_rate == 0)


def test_image_of_float32_points_and_frames_is_computed_in_double():
    """Points and frames given in float32 are evaluated and normalised as the float64 numbers they are (over a
    region whose texels, 2.35 × 1.3, are not powers of two, so that float32 arithmetic would round)."""
    region = (0.3, 9.7, -2.1, 1.8)
    rng = np.random.default_rng(12)
    x32, y32 = rng.uniform(0.3, 9.7, 300).astype(np.float32), rng.uniform(-2.1, 1.8, 300).astype(np.float32)
    frame32 = (FRAMES[0] / 7.0).astype(np.float32)
    im = ImageTarget([frame32], region, EXTENT)
    G = normalised(frame32.astype(np.float64), region, EXTENT)
    assert im.frames[0].dtype == np.float64
    np.testing.assert_allclose(im.frames[0], G, rtol=1e-14)
    phi = im.evaluate(x32, y32, 0.0)[0]
    np.testing.assert_allclose(phi, image_value(G, region, x32.astype(np.float64), y32.astype(np.float64)),
                               rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("t", [0.0, 2.0, 3.5, 4.9, 5.0, 6.0, 9.0, 12.0])
def test_image_blends_frames_linearly_in_time_and_holds_outside(t):
    """φ_d(t) = (1 − s) F_k + s F_(k+1) on [t_k, t_(k+1)) and ∂φ_d/∂t = (F_(k+1) − F_k)/(t_(k+1) − t_k) (eq. 8.5),
    the right-sided rate at a frame's own time; held with zero rate before t_0 and from t_m on."""
    im = three_frames()
    (x, y), _ = probe_points()
    G = [image_value(normalised(f, REGION, EXTENT), REGION, x, y) for f in FRAMES]
    a, b, s, rate = blend(TIMES, t)
    phi, dphi = im.evaluate(x, y, t)
    np.testing.assert_allclose(phi, (1 - s) * G[a] + s * G[b], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(dphi, (G[b] - G[a]) * rate, rtol=1e-12, atol=1e-15)


def test_two_frame_image_moves_between_its_frames():
    """With two frames (t = 0 and 4) the density half-way is the mean of the two, and its rate the difference
    over 4 s (eq. 8.5)."""
    im = ImageTarget(FRAMES[:2], REGION, EXTENT, times=[0.0, 4.0])
    (x, y), _ = probe_points()
    g0, g1 = (image_value(normalised(f, REGION, EXTENT), REGION, x, y) for f in FRAMES[:2])
    phi, rate = im.evaluate(x, y, 2.0)
    np.testing.assert_allclose(phi, 0.5 * (g0 + g1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rate, (g1 - g0) / 4.0, rtol=1e-12, atol=1e-15)
    assert im.moving and not ImageTarget(FRAMES[:1], REGION, EXTENT).moving


def _state_from_moments(m, dm):
    mean, mean_rate = m[1:3], dm[1:3]
    cov = np.array([[m[3], m[4]], [m[4], m[5]]]) - np.outer(mean, mean)
    cov_rate = np.array([[dm[3], dm[4]], [dm[4], dm[5]]]) - np.outer(mean_rate, mean) - np.outer(mean, mean_rate)
    return mean, cov, mean_rate, cov_rate


@pytest.mark.parametrize("t", [1.0, 3.0, 5.0, 7.5, 9.0])
def test_image_moments_are_exact_over_omega_and_their_rates_follow_the_frames(t):
    """μ_d = ∫qφ_d, Σ_d = ∫qqᵀφ_d − μ_dμ_dᵀ over Ω and μ̇_d, Σ̇_d from ∂_tφ_d (eq. 8.6), against the closed-form
    moments of the hat-function interpolant, for a region that sticks out of Ω on every side (so Ω ∩ R is what
    counts) and is 7 × 6 texels of 4 × 3.5."""
    region = (-3.0, 25.0, -7.0, 14.0)
    rng = np.random.default_rng(3)
    frames = [rng.uniform(0.5, 2.0, (6, 7)) for _ in range(3)]
    im = ImageTarget(frames, region, EXTENT, times=TIMES)
    moments = [image_moments(normalised(f, region, EXTENT), region, EXTENT) for f in frames]
    for stored, f in zip(im.frames, frames):
        np.testing.assert_allclose(stored, normalised(f, region, EXTENT), rtol=1e-12)
    a, b, s, rate = blend(TIMES, t)
    mean, cov, mean_rate, cov_rate = _state_from_moments((1 - s) * moments[a] + s * moments[b],
                                                          (moments[b] - moments[a]) * rate)
    state = im.at(t)
    np.testing.assert_allclose(state.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(state.cov, cov, rtol=1e-11)
    np.testing.assert_allclose(state.mean_rate, mean_rate, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(state.cov_rate, cov_rate, rtol=1e-9, atol=1e-12)


def test_image_mass_counts_only_the_part_inside_omega():
    """A region half outside Ω on the left and right: the mass 1 is over Ω ∩ R only, so the stored frame is
    the picture over its mass inside Ω, and φ_d integrates to 1 over Ω (Gauss–Legendre on each bilinear piece)."""
    extent = (0.0, 10.0, 0.0, 10.0)
    region = (-5.0, 15.0, 0.0, 10.0)  # texel centres at x = −2.5, 2.5, 7.5, 12.5; y = 2.5, 7.5
    frame = np.array([[4.0, 1.0, 2.0, 3.0], [2.0, 5.0, 1.0, 6.0]])
    im = ImageTarget([frame], region, extent)
    np.testing.assert_allclose(im.frames[0], normalised(frame, region, extent), rtol=1e-13)
    cuts = np.array([0.0, 2.5, 7.5, 10.0])
    u, w = np.polynomial.legendre.leggauss(3)
    nodes = ((cuts[:-1, None] + cuts[1:, None]) / 2 + (cuts[1:, None] - cuts[:-1, None]) / 2 * u).ravel()
    weights = ((cuts[1:, None] - cuts[:-1, None]) / 2 * w).ravel()
    X, Y = np.meshgrid(nodes, nodes)
    assert (im.evaluate(X, Y, 0.0)[0] * np.outer(weights, weights)).sum() == pytest.approx(1.0, rel=1e-13)


def test_image_of_huge_or_tiny_values_is_normalised_alike():
    """The normalisation scales by the peak first: a picture at 5e307 (whose mass would overflow), or one at
    2⁻¹⁰²⁰ over a region 10⁻⁸ wide (whose mass would underflow to 0), gives the same density as the same
    picture at scale 1, without overflow or underflow; zeros are allowed values."""
    base = np.array([[1.0, 0.0, 3.0], [2.0, 1.0, 0.0]])
    for scale, region in ((5e307, (2.0, 8.0, 1.0, 5.0)), (2.0 ** -1020, (0.0, 1e-8, 0.0, 1e-8))):
        im = ImageTarget([base * scale], region, EXTENT)
        np.testing.assert_allclose(im.frames[0], normalised(base, region, EXTENT), rtol=1e-12)


def test_small_region_and_two_by_two_frames_are_accepted():
    """A 2 × 2 frame (the smallest allowed) over a region of area 0.2 (its mass before scaling is under 1) is
    normalised to mass 1 over R and interpolated as the hats say."""
    region = (0.2, 0.7, 0.1, 0.5)
    frame = np.array([[1.0, 3.0], [0.0, 2.0]])
    im = ImageTarget([frame], region, EXTENT)
    G = normalised(frame, region, EXTENT)
    np.testing.assert_allclose(im.frames[0], G, rtol=1e-13)
    x, y = np.array([0.2, 0.33, 0.45, 0.6, 0.7]), np.array([0.1, 0.2, 0.3, 0.45, 0.5])
    np.testing.assert_allclose(im.evaluate(x, y, 0.0)[0], image_value(G, region, x, y), rtol=1e-13)


# ---------------------------------------------------------------------------------------------- the engine's image
def unpack_image(density, x, y):
    """(φ_d, ∂φ_d/∂t) from the packed description as the kernels read it (image_frame_jet, image_jet): region
    x0, y0, 1/w, 1/w′, W, H, x1, y1, the offsets of frames a and b in the flat texture (texel (i, j) at
    offset + j·W + i), s and 1/interval."""
    p, texture = density.params, density.texture
    x0, y0, sx, sy, W, H, x1, y1, off_a, off_b, s, rate = p[:12]
    assert W == int(W) and H == int(H) and off_a == int(off_a) and off_b == int(off_b)
    W, H, off_a, off_b = int(W), int(H), int(off_a), int(off_b)
    assert 0 <= off_a <= texture.size - W * H and 0 <= off_b <= texture.size - W * H  # whole frames in the texture
    assert (x1 - x0) * sx == pytest.approx(W, rel=1e-14) and (y1 - y0) * sy == pytest.approx(H, rel=1e-14)
    region = (x0, x1, y0, y1)
    fa = image_value(texture[off_a:off_a + W * H].reshape(H, W), region, x, y)
    fb = image_value(texture[off_b:off_b + W * H].reshape(H, W), region, x, y)
    return (1 - s) * fa + s * fb, (fb - fa) * rate


@pytest.mark.parametrize("t", [0.0, 2.0, 3.5, 5.0, 7.0, 9.0, 12.0])
def test_image_density_packs_what_the_kernels_read(t):
    """The engine's parameters (ImageTarget.density, docs/model.md §8): 16 reals, x0, y0, 1/w, 1/w′, W, H, x1,
    y1, the offsets of the two frames in the flat texture, s and 1/interval, then zeros; the texture is the
    normalised frames one after the other, row by row from ymin; kind "image" with no Gaussian components.
    Evaluated as the kernels read them, they give the blend of eq. 8.5 of the normalised frames."""
    d = three_frames().density(t)
    assert d.kind == "image" and d.components == 0
    assert d.params.shape == (TARGET_PARAMETERS,) and np.all(d.params[12:] == 0)
    np.testing.assert_array_equal(d.params[[0, 1, 4, 5, 6, 7]], [1.0, -2.0, 4, 3, 9.0, 2.5])
    np.testing.assert_allclose(d.params[2:4], [0.5, 1 / 1.5], rtol=1e-15)
    G = [normalised(f, REGION, EXTENT) for f in FRAMES]
    assert d.texture.shape == (36,)
    np.testing.assert_allclose(d.texture, np.concatenate([g.ravel() for g in G]), rtol=1e-13)
    a, b, s, rate = blend(TIMES, t)
    assert d.params[11] == pytest.approx(rate, rel=1e-15)  # 0 while held
    if a != b:
        assert d.params[8:11].tolist() == pytest.approx([12 * a, 12 * b, s], rel=1e-15)
    (x, y), (ox, oy) = probe_points()
    phi, dphi = unpack_image(d, x, y)
    ga, gb = image_value(G[a], REGION, x, y), image_value(G[b], REGION, x, y)
    np.testing.assert_allclose(phi, (1 - s) * ga + s * gb, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(dphi, (gb - ga) * rate, rtol=1e-12, atol=1e-15)
    vector = target_vector(d)  # the header (0 for an image), the parameters, the texture
    assert vector.shape == (2 * TARGET_PARAMETERS + 36,) and vector[0] == 0


def test_single_frame_image_density_does_not_move():
    """One frame: both frame offsets point at the only frame in the texture, and the packed rate slot
    (1/interval) is 0 at every t, as the layout says for a density that does not move."""
    im = ImageTarget([FRAMES[1]], REGION, EXTENT)
    (x, y), _ = probe_points()
    g = image_value(normalised(FRAMES[1], REGION, EXTENT), REGION, x, y)
    for t in (-5.0, 0.0, 3.0):
        d = im.density(t)
        assert d.params[11] == 0 and d.params[8] == 0 and d.params[9] == 0
        phi, rate = unpack_image(d, x, y)
        np.testing.assert_allclose(phi, g, rtol=1e-13, atol=1e-15)
        assert np.all(rate == 0)


# ---------------------------------------------------------------------------------------------- image validation
def test_image_refuses_bad_input_with_its_message():
    """Each refusal of ImageTarget names what is wrong, in full."""
    good = np.ones((3, 4))
    with pytest.raises(ValueError, match=exact("an image target needs at least one frame")):
        ImageTarget([], REGION, EXTENT)
    with pytest.raises(ValueError, match=exact("frame 1: every frame must be a 2-D array of one shape (≥ 2×2), "
                                               "got (4, 3)")):
        ImageTarget([good, np.ones((4, 3))], REGION, EXTENT, times=[0, 1])
    with pytest.raises(ValueError, match=exact("frame 0: every frame must be a 2-D array of one shape (≥ 2×2), "
                                               "got (1, 5)")):
        ImageTarget([np.ones((1, 5))], REGION, EXTENT)
    with pytest.raises(ValueError, match=exact("frame 0: every frame must be a 2-D array of one shape (≥ 2×2), "
                                               "got (4,)")):
        ImageTarget([np.ones(4)], REGION, EXTENT)
    with pytest.raises(ValueError, match=exact("frame 1: values must be finite and ≥ 0")):
        ImageTarget([good, np.where(good > 0, np.nan, 0.0)], REGION, EXTENT, times=[0, 1])
    with pytest.raises(ValueError, match=exact("frame 0: values must be finite and ≥ 0")):
        ImageTarget([-good], REGION, EXTENT)
    for times in ([0.0], [0.0, 1.0, 2.0], [1.0, 1.0], [2.0, 1.0]):
        with pytest.raises(ValueError, match=exact("an image target needs one time per frame, increasing")):
            ImageTarget([good, good], REGION, EXTENT, times=times)
    for region in ((5.0, 5.0, 0.0, 1.0), (8.0, 2.0, 0.0, 1.0), (1.0, 9.0, 1.0, 1.0), (1.0, 9.0, 1.0, -1.0)):
        with pytest.raises(ValueError, match=exact("region must be [xmin, xmax, ymin, ymax] with xmin < xmax, "
                                                   f"ymin < ymax, got {region}")):
            ImageTarget([good], region, EXTENT)


def test_image_refuses_a_region_that_only_touches_omega():
    """A region that meets Ω along an edge only (or not at all) does not overlap it."""
    for region in ((20.0, 30.0, 0.0, 5.0), (-10.0, 0.0, 0.0, 5.0), (2.0, 8.0, 10.0, 12.0), (2.0, 8.0, -9.0, -5.0),
                   (30.0, 40.0, 0.0, 5.0)):
        message = f"the image's region {list(map(float, region))} does not overlap the workspace"
        with pytest.raises(ValueError, match=exact(message)):
            ImageTarget([np.ones((2, 2))], region, EXTENT)


def test_image_refuses_a_frame_without_mass_in_omega_without_a_warning():
    """A frame that is all zero, or whose non-zero texels lie (with their hats) outside Ω, has no mass to
    normalise: refused with its message, and without a floating-point warning on the way."""
    extent = (0.0, 10.0, 0.0, 10.0)
    region = (5.0, 25.0, 0.0, 10.0)  # texel centres at x = 7.5, 12.5, 17.5, 22.5: only the first two reach Ω
    outside = np.array([[0.0, 0.0, 1.0, 2.0], [0.0, 0.0, 3.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=exact("frame 1: the image has no mass inside the workspace")):
            ImageTarget([np.ones((2, 4)), outside], region, extent, times=[0, 1])
        with pytest.raises(ValueError, match=exact("frame 0: the image has no mass inside the workspace")):
            ImageTarget([np.zeros((2, 4))], region, extent)


# ---------------------------------------------------------------------------------------------- mixtures
POSE_A, POSE_B = GaussianPose((30.0, 40.0), 6.0, 4.0, 0.3), GaussianPose((60.0, 50.0), 9.0, 5.0, -0.2)
STATIC_MEAN, STATIC_COV = np.array([80.0, 20.0]), np.array([[25.0, 6.0], [6.0, 16.0]])


def two_components():
    """Weights 1 : 3 (normalised to 0.25, 0.75): a linear schedule from t0 = 5 over 20 s, and a static Gaussian."""
    return MixtureTarget((1.0, 3.0), (LinearSchedule(POSE_A, POSE_B, 20.0, t0=5.0),
                                      StaticTarget(STATIC_MEAN, STATIC_COV)))


def linear_component(t):
    """(μ, Σ, μ̇, Σ̇) of the linear component at t ∈ [5, 25), written out: μ, σx, σy, ρ linear in t, Σ from them,
    Σ̇ by the product rule."""
    s = (t - 5.0) / 20.0
    mean = np.array([30.0 + 30.0 * s, 40.0 + 10.0 * s])
    sx, sy, rho = 6.0 + 3.0 * s, 4.0 + 1.0 * s, 0.3 - 0.5 * s
    dsx, dsy, drho = 3.0 / 20, 1.0 / 20, -0.5 / 20
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    c = drho * sx * sy + rho * dsx * sy + rho * sx * dsy
    return mean, cov, np.array([1.5, 0.5]), np.array([[2 * sx * dsx, c], [c, 2 * sy * dsy]])


def test_mixture_weights_are_normalised_and_checked():
    """The weights given are normalised to sum 1 (eq. 8.1), as doubles whatever their type; a zero weight and a
    single component are allowed; a count that does not match, no component, a negative, non-finite or
    all-zero weight are refused with their messages."""
    assert two_components().weights == (0.25, 0.75)
    w32 = (np.float32(0.1), np.float32(0.7))
    total = float(w32[0]) + float(w32[1])
    np.testing.assert_allclose(MixtureTarget(w32, (StaticTarget(STATIC_MEAN, STATIC_COV),) * 2).weights,
                               (float(w32[0]) / total, float(w32[1]) / total), rtol=1e-15)
    static = StaticTarget(STATIC_MEAN, STATIC_COV)
    assert MixtureTarget((0.0, 2.0), (static, static)).weights == (0.0, 1.0)
    assert MixtureTarget((4.0,), (static,)).weights == (1.0,)
    count = "a mixture needs one weight per component, and at least one component"
    for weights, components in (((0.5, 0.5), (static,) * 3), ((1.0, 1.0, 1.0), (static,) * 2), ((), ())):
        with pytest.raises(ValueError, match=exact(count)):
            MixtureTarget(weights, components)
    for weights in ((-1.0, 2.0), (0.0, 0.0), (math.nan, 1.0), (math.inf, 1.0)):
        message = f"mixture weights must be finite, ≥ 0 and not all 0, got {list(map(float, weights))}"
        with pytest.raises(ValueError, match=exact(message)):
            MixtureTarget(weights, (static, static))


def unpack_gaussians(density):
    """The K blocks of 16 reals as the kernels read them (docs/model.md §2.1, §8)."""
    blocks = density.params.reshape(density.components, TARGET_PARAMETERS)
    out = []
    for g in blocks:
        out.append(dict(mean=g[0:2], inv=np.array([[g[2], g[3]], [g[3], g[4]]]), scale=g[5], mean_rate=g[6:8],
                        cov_rate=np.array([[g[8], g[9]], [g[9], g[10]]]), trace=g[11],
                        sandwich=np.array([[g[12], g[13]], [g[13], g[14]]]), last=g[15]))
    return out


def packed_field(density, x, y):
    """φ_d = Σ_k c_k exp(−½ eᵀΣ_k⁻¹e) and ∂φ_d/∂t = Σ_k φ_k (wᵀμ̇_k + ½(wᵀΣ̇_k w − tr(Σ_k⁻¹Σ̇_k))), w = Σ_k⁻¹e
    (eqs. 4.34–4.35), from the packed blocks, the weight being in c_k."""
    phi, rate = np.zeros(np.broadcast(x, y).shape), np.zeros(np.broadcast(x, y).shape)
    for b in unpack_gaussians(density):
        ex, ey = x - b["mean"][0], y - b["mean"][1]
        wx, wy = b["inv"][0, 0] * ex + b["inv"][0, 1] * ey, b["inv"][1, 0] * ex + b["inv"][1, 1] * ey
        f = b["scale"] * np.exp(-0.5 * (ex * wx + ey * wy))
        S = b["cov_rate"]
        phi += f
        rate += f * (wx * b["mean_rate"][0] + wy * b["mean_rate"][1]
                     + 0.5 * (S[0, 0] * wx * wx + 2 * S[0, 1] * wx * wy + S[1, 1] * wy * wy - b["trace"]))
    return phi, rate


def test_mixture_density_packs_each_weighted_component():
    """MixtureTarget.density: kind "gaussian", K = 2 blocks of 16 reals, each μ, Σ⁻¹, w_k/(2π√det Σ) (the weight
    on the normalising constant only), μ̇, Σ̇, tr(Σ⁻¹Σ̇), Σ⁻¹Σ̇Σ⁻¹ and 0 (docs/model.md §2.1, §8), for the
    components' states written out; the header of the kernels' vector is K."""
    t = 12.0
    d = two_components().density(t)
    assert d.kind == "gaussian" and d.components == 2 and d.texture is None
    assert d.params.shape == (2 * TARGET_PARAMETERS,)
    states = [linear_component(t), (STATIC_MEAN, STATIC_COV, np.zeros(2), np.zeros((2, 2)))]
    for block, w, (mean, cov, mean_rate, cov_rate) in zip(unpack_gaussians(d), (0.25, 0.75), states):
        inv = np.linalg.inv(cov)
        np.testing.assert_allclose(block["mean"], mean, rtol=1e-14)
        np.testing.assert_allclose(block["inv"], inv, rtol=1e-12)
        assert block["scale"] == pytest.approx(w / (2 * math.pi * math.sqrt(np.linalg.det(cov))), rel=1e-12)
        np.testing.assert_allclose(block["mean_rate"], mean_rate, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(block["cov_rate"], cov_rate, rtol=1e-12, atol=1e-15)
        assert block["trace"] == pytest.approx(np.trace(inv @ cov_rate), rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(block["sandwich"], inv @ cov_rate @ inv, rtol=1e-11, atol=1e-15)
        assert block["last"] == 0
    assert target_vector(d)[0] == 2


def test_mixture_density_and_evaluate_are_the_weighted_sum_of_normals():
    """The packed blocks, evaluated as the kernels do, and MixtureTarget.evaluate both give φ_d = Σ w_k N_k
    (eq. 8.1) with the normals written out; the packed rate field matches a central difference in t of the
    written-out φ_d, and evaluate's rate agrees with it."""
    m, t, eps = two_components(), 12.0, 1e-4
    rng = np.random.default_rng(8)
    x, y = rng.uniform(0, 100, 300), rng.uniform(0, 70, 300)

    def direct(t):
        mean, cov = linear_component(t)[:2]
        return 0.25 * normal(x, y, mean, cov) + 0.75 * normal(x, y, STATIC_MEAN, STATIC_COV)

    phi, rate = packed_field(m.density(t), x, y)
    np.testing.assert_allclose(phi, direct(t), rtol=1e-11, atol=1e-300)
    fd = (direct(t + eps) - direct(t - eps)) / (2 * eps)
    np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())
    ephi, erate = m.evaluate(x, y, t)
    np.testing.assert_allclose(ephi, direct(t), rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(erate, rate, rtol=1e-9, atol=1e-12 * np.abs(rate).max())


def test_mixture_evaluate_broadcasts_its_points():
    """x as a column and y as a row give φ_d on the grid they span (NumPy broadcasting), as for one Gaussian."""
    m = two_components()
    x, y = np.linspace(10, 90, 5)[:, None], np.linspace(5, 65, 4)[None, :]
    phi, rate = m.evaluate(x, y, 12.0)
    X, Y = np.broadcast_arrays(x, y)
    assert phi.shape == rate.shape == (5, 4)
    mean, cov = linear_component(12.0)[:2]
    np.testing.assert_allclose(phi, 0.25 * normal(X, Y, mean, cov) + 0.75 * normal(X, Y, STATIC_MEAN, STATIC_COV),
                               rtol=1e-11)
    phi_t, _ = m.evaluate(np.full((1, 4), 50.0), np.linspace(5, 65, 4)[:, None], 12.0)
    assert phi_t.shape == (4, 4)


# ---------------------------------------------------------------------------------------------- levels, key frames
def test_density_levels_of_a_float32_covariance_and_of_a_zero_density():
    """m² = (q − μ)ᵀΣ⁻¹(q − μ) for a Σ given in float32 is computed with the double inverse of those numbers;
    for a density that is zero at every point, +inf of the points' shape, and no warning from log 0."""
    cov32 = np.array([[30.1, 7.3], [7.3, 12.7]], dtype=np.float32)
    mean = np.array([50.0, 40.0])
    rng = np.random.default_rng(4)
    X, Y = rng.uniform(0, 100, (6, 5)), rng.uniform(0, 80, (6, 5))
    (a, b), (_, c) = cov32.astype(np.float64)
    det = a * c - b * b
    ex, ey = X - mean[0], Y - mean[1]
    np.testing.assert_allclose(density_levels(StaticTarget(mean, cov32), X, Y, 0.0, mean, cov32),
                               (c * ex * ex - 2 * b * ex * ey + a * ey * ey) / det, rtol=1e-13)
    im = ImageTarget([FRAMES[0]], REGION, EXTENT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        far = density_levels(im, X + 200, Y, 0.0, None, None)  # every point outside R
        assert far.shape == (6, 5) and np.all(np.isposinf(far))
        part = density_levels(im, np.array([4.0, 15.0]), np.array([1.75, 1.75]), 0.0, None, None)
    assert part[0] == 0 and np.isposinf(part[1])


def test_a_single_key_frame_is_held():
    """A schedule of one key frame (any number is allowed) holds its pose, with zero rates, before, at and after
    its time."""
    schedule = KeyframeSchedule((Keyframe(3.0, (10.0, 20.0), sigma_x=4.0, sigma_y=2.0, rho=0.3),))
    for t in (0.0, 3.0, 10.0):
        s = schedule.at(t)
        np.testing.assert_allclose(s.mean, [10.0, 20.0])
        np.testing.assert_allclose(s.cov, [[16.0, 2.4], [2.4, 4.0]], rtol=1e-13)
        assert np.all(s.mean_rate == 0) and np.all(s.cov_rate == 0)
