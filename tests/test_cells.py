"""Tests of the grid engine (:mod:`kltaichi.cells`): Voronoi labels and per-cell integrals (midpoint rule,
and the invariants that hold for both rules; the sub-pixel rule's accuracy is in ``test_subpixel.py``).

Reference results come from :mod:`kltaichi.reference` (a scipy k-d tree and ``np.bincount``, sharing no
code with the Taichi kernels) and from closed forms (``erf`` box masses, truncated-normal centroids).
Tolerances follow the error of each method (see ``tests/conftest.py``); only the determinism tests ask
for bit-identical results.

Several tests are regression tests of engine bugs found while writing this suite (named in their
docstrings): a lost seed-window sliver, neighbour-list overflow, an edge JFA missed, nearly coincident
agents, and label() spoiling integrate()'s warm start.
"""

from __future__ import annotations

import functools
import math
import os
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import erf

import kltaichi
from kltaichi import cells as engine
from kltaichi.cells import CHUNK
from kltaichi.reference import gaussian_and_rate, pixel_centres, reference_integrals, reference_labels

EXTENT = (0.0, 150.0, 0.0, 150.0)
#: A correlated target with non-zero rates, used wherever the shape of φ_d does not matter.
MEAN = np.array([80.0, 72.0])
COV = np.array([[22.0 ** 2, 60.0], [60.0, 14.0 ** 2]])
MEAN_RATE = np.array([0.7, -0.4])
COV_RATE = np.array([[3.0, -1.2], [-1.2, 1.5]])
#: Largest fraction of pixels that may be labelled with an agent strictly farther than the nearest.
LABEL_ERROR_BUDGET = 1e-5

slow = pytest.mark.slow
QUADRATURES = ["midpoint", "subpixel"]


def VoronoiGrid(*args, quadrature="midpoint", **kwargs):  # noqa: N802 - the engine's class, midpoint by default
    """The engine's grid with the midpoint rule unless asked otherwise: most tests here compare with the
    midpoint reference :func:`reference_integrals`; those that hold for both rules are parametrised over
    ``quadrature`` (the sub-pixel rule's own accuracy tests are in ``test_subpixel.py``)."""
    return engine.VoronoiGrid(*args, quadrature=quadrature, **kwargs)


def total_mass(quadrature, extent, resolution, mean, cov):
    """What the masses must sum to: Σ φ_d h² over the pixel centres for the midpoint rule, the exact mass
    of the grid's rectangle (the polygon reference with one agent) for the sub-pixel rule."""
    if quadrature == "midpoint":
        return grid_total_mass(extent, resolution, mean, cov)
    xmin, xmax, ymin, ymax = extent
    h = (xmax - xmin) / resolution
    return gaussian_box_mass(mean, cov, (xmin, xmax, ymin, ymin + max(1, round((ymax - ymin) / h)) * h))


def gaussian_box_mass(mean, cov, box):
    """∫_box N(μ, Σ) for a correlated Σ: ∫ N(x; μx, Σxx) P(ymin ≤ y ≤ ymax | x) dx, the conditional law of y
    being Gaussian, by composite 20-point Gauss–Legendre on panels of σx/8 (converged to rounding)."""
    (mx, my), cov = mean, np.asarray(cov, float)
    sx = math.sqrt(cov[0, 0])
    lo, hi = max(box[0], mx - 40 * sx), min(box[1], mx + 40 * sx)
    if hi <= lo:
        return 0.0
    panels = max(1, math.ceil((hi - lo) / (sx / 8)))
    t, w = np.polynomial.legendre.leggauss(20)
    edges = np.linspace(lo, hi, panels + 1)
    x = (0.5 * (edges[:-1] + edges[1:])[:, None] + 0.5 * np.diff(edges)[:, None] * t).ravel()
    wx = (0.5 * np.diff(edges)[:, None] * w).ravel()
    cm = my + cov[0, 1] / cov[0, 0] * (x - mx)
    cs = math.sqrt(cov[1, 1] - cov[0, 1] ** 2 / cov[0, 0])
    py = 0.5 * (erf((box[3] - cm) / (cs * math.sqrt(2.0))) - erf((box[2] - cm) / (cs * math.sqrt(2.0))))
    px = np.exp(-0.5 * ((x - mx) / sx) ** 2) / (sx * math.sqrt(2.0 * math.pi))
    return float(np.sum(wx * px * py))


def total_mass_tolerance(quadrature, resolution, extent, cov, tol):
    """Relative tolerance of Σ m_i: rounding for the midpoint rule (its reference sums the same points);
    for the sub-pixel rule its quadrature error, ~0.004 (h/σ)⁴ per axis for a Gaussian (taken 10× larger)."""
    if quadrature == "midpoint":
        return tol.total
    h = (extent[1] - extent[0]) / resolution
    sigma = math.sqrt(float(np.linalg.eigvalsh(np.asarray(cov, float))[0]))
    return max(tol.total, 0.05 * (h / sigma) ** 4)


@pytest.fixture
def f64_only(taichi_backend):
    """Skip a test whose tolerances (convergence orders, exact underflow, 1e-9 px separations) need f64."""
    if taichi_backend.precision != "f64":
        pytest.skip("needs the f64 kernels")


# ---------------------------------------------------------------------------------------------- helpers
def seed_of(*key) -> int:
    """A reproducible seed from a test's parameters (``hash`` of a str is randomised per process)."""
    return zlib.crc32(repr(key).encode())


def make_agents(kind: str, n: int, resolution: int, seed: int, extent=EXTENT, n_pairs: int | None = None):
    """n agents, "uniform" over the box or "clustered" (one Gaussian blob, σ = 10), with ``n_pairs``
    pairs of agents closer than a tenth of a pixel (agent 2k+1 within 0.01–0.1 px of agent 2k)."""
    rng = np.random.default_rng(seed)
    xmin, xmax, ymin, ymax = extent
    lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
    if kind == "uniform":
        p = rng.uniform(lo, hi, size=(n, 2))
    elif kind == "clustered":
        centre = rng.uniform(lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo))
        p = np.clip(centre + rng.normal(0.0, 10.0, size=(n, 2)), lo + 0.5, hi - 0.5)
    else:
        raise ValueError(kind)
    h = (xmax - xmin) / resolution
    if n_pairs is None:
        n_pairs = min(5, n // 4)
    for k in range(n_pairs):
        angle = rng.uniform(0.0, 2.0 * np.pi)
        p[2 * k + 1] = p[2 * k] + rng.uniform(0.01, 0.1) * h * np.array([np.cos(angle), np.sin(angle)])
    return p


def spread_out(kind, n, min_sep, seed, extent=EXTENT):
    """Like :func:`make_agents` without pairs, but no two agents closer than ``min_sep`` (rejection)."""
    rng = np.random.default_rng(seed)
    accepted = []
    while len(accepted) < n:
        for q in make_agents(kind, n, 100, int(rng.integers(2 ** 31)), extent, n_pairs=0):
            if len(accepted) < n and all(np.hypot(*(q - a)) >= min_sep for a in accepted):
                accepted.append(q)
    return np.array(accepted)


def assert_valid_labels(labels, n, grid):
    """Labels are an int32 (ny, nx) image of agent indices in [0, n)."""
    assert labels is not None
    assert labels.shape == (grid.ny, grid.nx)
    assert labels.dtype == np.int32
    assert labels.min() >= 0 and labels.max() < n, f"labels outside [0, {n}): {labels.min()}..{labels.max()}"


def wrong_pixels(positions, labels, d2_nearest, extent, resolution, tol):
    """Pixels whose label is strictly farther than the nearest agent (beyond rounding of d²)."""
    X, Y, _ = pixel_centres(extent, resolution)
    p = np.asarray(positions, float)[labels]
    d2 = (X - p[..., 0]) ** 2 + (Y - p[..., 1]) ** 2
    return d2 > d2_nearest * (1.0 + tol.label_rel) + tol.label_abs


def assert_rel_close(actual, expected, rtol, what, scale=None):
    """|actual − expected| ≤ rtol·|expected| element-wise (or ≤ rtol·scale when a scale is given)."""
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    bound = rtol * (np.abs(expected) if scale is None else scale)
    err = np.abs(actual - expected)
    bad = err > bound
    if np.any(bad):
        k = np.unravel_index(np.argmax(np.where(bad, err / np.maximum(bound, 1e-300), 0)), err.shape)
        pytest.fail(f"{what}: {int(bad.sum())} entries off; worst at {k}: {actual[k]!r} vs {expected[k]!r} "
                    f"(error {err[k]:.3e}, allowed {bound[k] if np.ndim(bound) else bound:.3e})")


def warm_sequences(grid):
    """(first step, reach in pixels) of every warm-start step sequence the engine may choose, shortest
    first. The reach of a sequence is the sum of its steps (``grid.jfa_steps(first)``): the farthest a
    label can travel along one axis."""
    if hasattr(engine, "WARM_MAX_PASSES"):  # balanced-ternary steps 3^(p−1), ..., 3, 1
        firsts = [3 ** k for k in range(engine.WARM_MAX_PASSES)]
    else:  # halving steps s, s/2, ..., 1 with s ≤ WARM_MAX_STEP
        firsts = [2 ** k for k in range(int(math.log2(engine.WARM_MAX_STEP)) + 1)]
    return [(s, sum(grid.jfa_steps(s))) for s in firsts]


def box_mass_1d(mu, s, a, b):
    """∫_a^b N(x; μ, s²) dx."""
    return 0.5 * (erf((b - mu) / (s * math.sqrt(2.0))) - erf((a - mu) / (s * math.sqrt(2.0))))


def truncated_mean(mu, s, a, b):
    """Mean of N(μ, s²) restricted to [a, b]: μ + s (φ(α) − φ(β)) / (Φ(β) − Φ(α)), with α = (a − μ)/s
    and β = (b − μ)/s (φ, Φ the standard normal pdf and cdf)."""
    pdf = lambda z: math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)  # noqa: E731
    return mu + s * (pdf((a - mu) / s) - pdf((b - mu) / s)) / box_mass_1d(mu, s, a, b)


def midpoint_error_1d(mu, s, a, b, h):
    """Leading error (midpoint sum − integral) of ∫_a^b g, g = N(x; μ, s²), with step h:
    −(h²/24)(g'(b) − g'(a))."""
    g = lambda x: math.exp(-0.5 * ((x - mu) / s) ** 2) / (s * math.sqrt(2.0 * math.pi))  # noqa: E731
    dg = lambda x: -(x - mu) / s ** 2 * g(x)  # noqa: E731
    return -h * h / 24.0 * (dg(b) - dg(a))


def observed_orders(errors):
    """log2(e_k / e_{k+1}) for errors at resolutions doubling from one to the next."""
    e = np.abs(np.asarray(errors, float))
    return np.log2(e[:-1] / e[1:])


def grid_total_mass(extent, resolution, mean, cov):
    """Σ φ_d h² over the pixel centres, by NumPy (the engine's masses must sum to this)."""
    X, Y, h = pixel_centres(extent, resolution)
    phi, _ = gaussian_and_rate(X, Y, mean, cov)
    return float(np.sum(phi) * h * h)


OUTPUT_FIELDS = ("mass", "centroid", "coverage", "coverage_rate", "pixel_count", "degenerate", "first_moment")


def assert_bit_identical(a, b, with_labels=True):
    """Every output array of two :class:`CellIntegrals` is bit-identical (np.array_equal)."""
    for name in OUTPUT_FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), f"{name} differs"
    if with_labels:
        assert np.array_equal(a.labels, b.labels), "labels differ"
    assert a.labelling == b.labelling


# ------------------------------------------------------------------------- 1. labels vs the k-d tree
LABEL_SIZES = [(8, 256), (8, 1024), (200, 512), (2000, 256), pytest.param(2000, 1024, marks=slow, id="2000-1024")]
KINDS = ["uniform", "clustered"]


@functools.lru_cache(maxsize=None)
def labelling_case(kind, n, res):
    """Agents (with close pairs), the exact k-d tree labels and nearest d², and the engine's results."""
    p = make_agents(kind, n, res, seed_of("labels", kind, n, res))
    ref_labels, d2 = reference_labels(p, EXTENT, res, workers=-1)
    cells = {}
    for labelling in ("jfa", "brute"):
        grid = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False)
        cells[labelling] = (grid, grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE))
    return p, ref_labels, d2, cells


@pytest.mark.parametrize("labelling", ["jfa", "brute"])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n,res", LABEL_SIZES)
def test_labels_match_kdtree_reference(n, res, kind, labelling, tol):
    """At most a 1e-5 fraction of pixels is labelled with an agent strictly farther than the nearest,
    and every agent whose exact cell holds a pixel centre keeps a non-empty cell, also for the pairs of
    agents closer than a tenth of a pixel; labelling="jfa" does a full JFA pass."""
    p, ref_labels, d2, cells = labelling_case(kind, n, res)
    grid, c = cells[labelling]
    assert c.labelling == ("jfa-full" if labelling == "jfa" else "brute")
    assert_valid_labels(c.labels, n, grid)
    np.testing.assert_array_equal(c.pixel_count, np.bincount(c.labels.ravel(), minlength=n))
    wrong = wrong_pixels(p, c.labels, d2, EXTENT, res, tol)
    fraction = wrong.sum() / wrong.size
    ref_count = np.bincount(ref_labels.ravel(), minlength=n)
    lost = np.flatnonzero((ref_count > 0) & (c.pixel_count == 0))
    assert fraction <= LABEL_ERROR_BUDGET, (
        f"{wrong.sum()} of {wrong.size} pixels wrongly labelled ({fraction:.2e}), e.g. (j, i) = "
        f"{np.argwhere(wrong)[:5].tolist()}")
    assert lost.size == 0, f"agents {lost.tolist()} lost their cell (reference pixel counts {ref_count[lost]})"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n,res", LABEL_SIZES)
def test_jfa_and_brute_labels_agree(n, res, kind, tol):
    """JFA and the exact row sweep give the same labels except at pixels that are exact ties (both
    labels within rounding of the nearest distance)."""
    p, _, d2, cells = labelling_case(kind, n, res)
    jfa, brute = cells["jfa"][1].labels, cells["brute"][1].labels
    differ = jfa != brute
    not_tie = differ & (wrong_pixels(p, jfa, d2, EXTENT, res, tol) | wrong_pixels(p, brute, d2, EXTENT, res, tol))
    assert not not_tie.any(), (f"{int(not_tie.sum())} non-tie pixels differ (of {int(differ.sum())} differing), "
                               f"e.g. (j, i) = {np.argwhere(not_tie)[:5].tolist()}")


def test_jfa_two_agents_at_the_bottom_edge(tol):
    """Two agents on the bottom edge of the box: JFA labels every pixel exactly (found by the property
    test below: before the repair sweep, one pixel near the left edge kept the farther agent at 90 px)."""
    p = np.array([[10.0, 1.0], [5.0, 0.0]])
    for res in (64, 90, 128):
        grid = VoronoiGrid(EXTENT, res, labelling="jfa", warm_start=False)
        c = grid.integrate(p, MEAN, COV)
        assert_valid_labels(c.labels, 2, grid)
        _, d2 = reference_labels(p, EXTENT, res)
        wrong = wrong_pixels(p, c.labels, d2, EXTENT, res, tol)
        assert not wrong.any(), f"res {res}: wrong pixels (j, i) {np.argwhere(wrong).tolist()}"


@pytest.mark.parametrize("positions,res", [
    ([[7.31, 149.88], [7.305, 149.915]], 256),  # 0.06 px apart at the top edge: agent 1 owns 13 pixels far left
    ([[140.0, 149.0], [143.0, 156.0]], 96),  # agent 1 outside the box owns the corner pixel only
], ids=["pair-at-edge", "outside-corner"])
def test_jfa_keeps_cells_outside_the_seed_window(positions, res, tol):
    """A cell with no pixel in its agent's seeding window (a sliver along the edge next to a very close
    agent, or the clipped cell of an agent outside the box) is still found by JFA, as by the row sweep."""
    p = np.array(positions)
    c = VoronoiGrid(EXTENT, res, labelling="jfa", warm_start=False).integrate(p, MEAN, COV)
    ref_labels, d2 = reference_labels(p, EXTENT, res)
    ref_count = np.bincount(ref_labels.ravel(), minlength=len(p))
    assert ref_count.min() > 0
    np.testing.assert_array_equal(c.pixel_count, ref_count)
    assert not wrong_pixels(p, c.labels, d2, EXTENT, res, tol).any()


def _hub_and_ring(m, radius=40.0):
    """One agent at the centre of a ring of m agents: the hub's cell has m Voronoi neighbours."""
    angle = 2.0 * np.pi * np.arange(m) / m
    return np.vstack([[75.0, 75.0], np.column_stack([75.0 + radius * np.cos(angle), 75.0 + radius * np.sin(angle)])])


@pytest.mark.parametrize("m", [24, 48, 64])
def test_jfa_hub_with_many_neighbours(m, tol):
    """An agent surrounded by a ring of m agents (m Voronoi neighbours) is labelled exactly by JFA, as by
    the row sweep."""
    res = 512
    p = _hub_and_ring(m)
    grid = VoronoiGrid(EXTENT, res, labelling="jfa", warm_start=False)
    c = grid.integrate(p, MEAN, COV)
    assert_valid_labels(c.labels, len(p), grid)
    _, d2 = reference_labels(p, EXTENT, res, workers=-1)
    wrong = wrong_pixels(p, c.labels, d2, EXTENT, res, tol)
    assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"{int(wrong.sum())} wrong pixels"


def test_jfa_short_edge_missed_by_the_flood(tol):
    """Five agents on an off-origin box whose cells 3 and 4 meet along a short edge (found by the property
    test): JFA misses the 3–4 edge at pixel (i, j) = (34, 17), and the labels must still be exact."""
    extent, res = (-20.0, 130.0, 10.0, 110.0), 64
    p = np.array([[19.75, 51.0], [28.0, 77.0], [0.0, 10.0], [19.8125, 52.0], [59.0, 94.0]])
    grid = VoronoiGrid(extent, res, labelling="jfa", warm_start=False)
    c = grid.integrate(p, (0.0, 10.0), 36.0 * np.eye(2))
    _, d2 = reference_labels(p, extent, res)
    wrong = wrong_pixels(p, c.labels, d2, extent, res, tol)
    assert not wrong.any(), f"wrong pixels (j, i): {np.argwhere(wrong).tolist()}"


@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_nearly_coincident_agents_keep_their_cells(labelling, tol, f64_only):
    """Agents 1e-9 px apart (in several directions, among 28 others) each keep the half of the joint cell on
    their side of the bisector: no agent with a non-empty reference cell ends up with an empty one."""
    res = 256
    h = 150.0 / res
    rng = np.random.default_rng(seed_of("coincident"))
    p = rng.uniform(10.0, 140.0, size=(30, 2))
    for k, direction in enumerate([(0.0, 1.0), (1.0, 0.0), (0.6, 0.8)]):
        p[2 * k + 1] = p[2 * k] + 1e-9 * h * np.array(direction)
    c = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False).integrate(p, MEAN, COV)
    ref_labels, _ = reference_labels(p, EXTENT, res)
    ref_count = np.bincount(ref_labels.ravel(), minlength=len(p))
    lost = np.flatnonzero((ref_count > 0) & (c.pixel_count == 0))
    assert lost.size == 0, f"agents {lost.tolist()} lost their cells (reference pixel counts {ref_count[lost]})"


# ---------------------------------------------------------------- 2. integrals vs np.bincount reference
INTEGRAL_CASES = [("uniform", 8, 256, "brute"), ("uniform", 200, 512, "jfa"), ("clustered", 200, 512, "brute"),
                  ("clustered", 2000, 256, "jfa"), ("uniform", 2000, 256, "auto")]


@pytest.mark.parametrize("kind,n,res,labelling", INTEGRAL_CASES)
def test_integrals_match_reference_with_same_labels(kind, n, res, labelling, tol, taichi_backend):
    """mass, first_moment, coverage and coverage_rate equal the NumPy reference summed over the engine's
    own labels: per cell to relative 1e-9 (f64) where the reference mass exceeds 1e-200, coverage_rate
    (which changes sign) relative to its largest |value|; correlated Σ_d and non-zero μ̇_d, Σ̇_d."""
    p = make_agents(kind, n, res, seed_of("integrals", kind, n, res))
    grid = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False)
    c = grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
    assert_valid_labels(c.labels, n, grid)
    seen = p.astype(taichi_backend.numpy_real).astype(float)  # the positions the kernels compute with
    ref = reference_integrals(seen, EXTENT, res, MEAN, COV, MEAN_RATE, COV_RATE, labels=c.labels)
    np.testing.assert_array_equal(c.pixel_count, ref["pixel_count"])
    live = ref["mass"] > 1e-200
    assert live.sum() >= 0.5 * n
    assert_rel_close(c.mass[live], ref["mass"][live], tol.integral, "mass")
    assert_rel_close(c.first_moment[live], ref["first_moment"][live], tol.integral, "first_moment")
    assert_rel_close(c.coverage[live], ref["coverage"][live], tol.integral, "coverage")
    assert_rel_close(c.coverage_rate, ref["coverage_rate"], tol.integral, "coverage_rate",
                     scale=np.abs(ref["coverage_rate"]).max())
    assert np.all(np.abs(c.mass[~live]) <= 1e-199)
    ok = ~c.degenerate
    np.testing.assert_allclose(c.centroid[ok], c.first_moment[ok] / c.mass[ok, None], rtol=1e-14)
    np.testing.assert_array_equal(c.degenerate, ~(c.mass > 0))


@pytest.mark.parametrize("res,mean", [(512, ((3 * CHUNK + 0.5) * 150.0 / 512 + 19.5, 75.0)), (128, (30.0, 30.0))],
                         ids=["512-partial", "128-all"])
def test_narrow_target_mass_is_not_lost(res, mean, tol):
    """A target narrower than a pixel or two (σ = 0.5) still has all its mass on the grid: the single
    cell's mass equals the reference Σ φ h² over the pixel centres.
    Regression test for the φ recurrence in reduce_blocks: with the mean more than ~39σ to the right of
    a chunk's first pixel, exp(−½ e0) there underflows to 0 and φ *= ratio must not stay 0."""
    cov = 0.25 * np.eye(2)
    p = np.array([mean])
    grid = VoronoiGrid(EXTENT, res, labelling="brute")
    c = grid.integrate(p, mean, cov)
    ref = reference_integrals(p, EXTENT, res, mean, cov, labels=c.labels)
    assert_rel_close(c.mass, ref["mass"], tol.integral, "mass")
    assert ref["mass"][0] > 0.9


# ---------------------------------------------------------------------- 3. against exact values
RESOLUTIONS = [64, 128, 256, 512]


def test_single_agent_mass_is_gaussian_box_mass(f64_only):
    """With one agent the cell is the whole box: its mass converges to the erf box mass of a diagonal
    Gaussian whose mean is off-centre (so the box edges truncate it), at observed order ≥ 1.8."""
    mean, sx, sy = (55.0, 97.0), 30.0, 25.0
    cov = np.diag([sx ** 2, sy ** 2])
    exact = box_mass_1d(mean[0], sx, 0.0, 150.0) * box_mass_1d(mean[1], sy, 0.0, 150.0)
    assert exact < 0.95  # the edges matter
    errors = []
    for res in RESOLUTIONS:
        c = VoronoiGrid(EXTENT, res, labelling="brute").integrate(np.array([[10.0, 140.0]]), mean, cov)
        errors.append(c.mass[0] - exact)
    orders = observed_orders(errors)
    assert np.all(orders >= 1.8), f"errors {errors}, orders {orders}"
    assert abs(errors[-1]) < 1e-5


@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_half_plane_cells_match_truncated_normal(labelling, f64_only):
    """Two agents mirrored about x = μx split the box at x = μx, which is a pixel edge at every
    resolution tried (μx = 75 − 6·150/64), so only the quadrature error remains: each mass converges to
    the half-box erf mass and each centroid to the truncated-normal means, at observed order ≥ 1.8."""
    mx, my, sx, sy = 75.0 - 6 * 150.0 / 64, 88.0, 30.0, 25.0
    cov = np.diag([sx ** 2, sy ** 2])
    p = np.array([[mx - 17.3, 40.0], [mx + 17.3, 40.0]])
    by = box_mass_1d(my, sy, 0.0, 150.0)
    exact_mass = np.array([box_mass_1d(mx, sx, 0.0, mx) * by, box_mass_1d(mx, sx, mx, 150.0) * by])
    exact_cx = np.array([truncated_mean(mx, sx, 0.0, mx), truncated_mean(mx, sx, mx, 150.0)])
    exact_cy = truncated_mean(my, sy, 0.0, 150.0)
    errors = {"mass": [], "cx": [], "cy": []}
    for res in RESOLUTIONS:
        grid = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False)
        c = grid.integrate(p, (mx, my), cov)
        left = round(mx / grid.h)
        assert left * grid.h == pytest.approx(mx, abs=1e-12)
        expected = np.zeros((grid.ny, grid.nx), np.int32)
        expected[:, left:] = 1
        np.testing.assert_array_equal(c.labels, expected)
        errors["mass"].append(c.mass - exact_mass)
        errors["cx"].append(c.centroid[:, 0] - exact_cx)
        errors["cy"].append(c.centroid[:, 1] - exact_cy)
    for name, errs in errors.items():
        errs = np.array(errs)  # (resolutions, 2 cells)
        for cell in range(2):
            orders = observed_orders(errs[:, cell])
            assert np.all(orders >= 1.8), f"{name} of cell {cell}: errors {errs[:, cell]}, orders {orders}"
    assert np.all(np.abs(errors["mass"][-1]) < 1e-5)
    assert np.all(np.abs(errors["cx"][-1]) < 1e-3)


# ---------------------------------------------------------- 4. coverage_rate vs a finite difference
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_coverage_rate_is_time_derivative_of_coverage(labelling, quadrature, tol):
    """Ḣ_i equals the central difference (H_i(ε) − H_i(−ε))/2ε along μ_d(t) = μ0 + tμ̇,
    Σ_d(t) = Σ0 + tΣ̇, with the positions (hence the labels) fixed, to relative 1e-6 of max|Ḣ_i| per cell
    and for the sum."""
    p = make_agents("uniform", 60, 256, seed_of("fd", labelling), n_pairs=0)
    grid = VoronoiGrid(EXTENT, 256, labelling=labelling, warm_start=False, quadrature=quadrature)
    eps = tol.fd_eps
    c0 = grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
    cp = grid.integrate(p, MEAN + eps * MEAN_RATE, COV + eps * COV_RATE)
    cm = grid.integrate(p, MEAN - eps * MEAN_RATE, COV - eps * COV_RATE)
    assert np.array_equal(cp.labels, c0.labels) and np.array_equal(cm.labels, c0.labels)
    fd = (cp.coverage - cm.coverage) / (2.0 * eps)
    assert_rel_close(c0.coverage_rate, fd, tol.fd, "coverage_rate vs FD", scale=np.abs(c0.coverage_rate).max())
    assert c0.coverage_rate.sum() == pytest.approx(fd.sum(), rel=tol.fd, abs=tol.fd * np.abs(fd).sum())


# ------------------------------------------------------------------------------------ 5. invariants
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_masses_sum_to_target_mass_on_the_grid(labelling, quadrature, tol):
    """The cells partition the grid, whatever the labels: Σ m_i equals Σ φ_d h² over the pixel centres
    computed by NumPy for the midpoint rule (rel 1e-12 in f64), and the exact mass of the box for the
    sub-pixel rule (to its quadrature error)."""
    res = 256
    p = make_agents("uniform", 100, res, seed_of("total", labelling))
    grid = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False, quadrature=quadrature)
    for mean, cov in [(MEAN, COV), ((40.0, 110.0), np.diag([28.0 ** 2, 21.0 ** 2]))]:
        c = grid.integrate(p, mean, cov, MEAN_RATE, COV_RATE)
        assert c.mass.sum() == pytest.approx(total_mass(quadrature, EXTENT, res, mean, cov),
                                             rel=total_mass_tolerance(quadrature, res, EXTENT, cov, tol))


@pytest.mark.parametrize("res", [128, 256, 512])
def test_total_mass_is_box_mass_up_to_midpoint_error(res, f64_only):
    """Σ m_i differs from the exact erf box mass BxBy of an off-centre diagonal Gaussian by the
    midpoint-rule error only: the product grid's sum is (Bx + Ex)(By + Ey) with the 1-D errors
    Ex, Ey ≈ −(h²/24)[g']_a^b, so Σ m_i − BxBy matches BxEy + ByEx to within 5%."""
    p = make_agents("uniform", 100, res, seed_of("box", res))
    mean, sx, sy = (40.0, 110.0), 28.0, 21.0
    c = VoronoiGrid(EXTENT, res, labelling="auto").integrate(p, mean, np.diag([sx ** 2, sy ** 2]))
    h = 150.0 / res
    bx, by = box_mass_1d(mean[0], sx, 0.0, 150.0), box_mass_1d(mean[1], sy, 0.0, 150.0)
    ex, ey = midpoint_error_1d(mean[0], sx, 0.0, 150.0, h), midpoint_error_1d(mean[1], sy, 0.0, 150.0, h)
    lead = bx * ey + by * ex
    assert abs(lead) > 1e-7  # the check below is not vacuous
    assert abs((c.mass.sum() - bx * by) - lead) <= 0.05 * abs(lead)


@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["brute", "jfa", "auto"])
def test_permuting_agents_permutes_every_output(labelling, quadrature, tol):
    """Relabelling the agents by a permutation π permutes every per-agent output by π and maps the label
    image through π⁻¹ (random positions, so there are no ties)."""
    res, n = 256, 60
    rng = np.random.default_rng(seed_of("perm", labelling))
    p = rng.uniform(0.0, 150.0, size=(n, 2))
    perm = rng.permutation(n)
    inverse = np.argsort(perm)
    a = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False,
                    quadrature=quadrature).integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
    b = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False,
                    quadrature=quadrature).integrate(p[perm], MEAN, COV, MEAN_RATE, COV_RATE)
    np.testing.assert_array_equal(b.labels, inverse[a.labels])
    np.testing.assert_array_equal(b.pixel_count, a.pixel_count[perm])
    np.testing.assert_array_equal(b.degenerate, a.degenerate[perm])
    for name in ("mass", "coverage", "first_moment", "centroid"):
        assert_rel_close(getattr(b, name), getattr(a, name)[perm], tol.total, name)
    assert_rel_close(b.coverage_rate, a.coverage_rate[perm], tol.total, "coverage_rate",
                     scale=np.abs(a.coverage_rate).max())


EXTENTS = [EXTENT, (-20.0, 130.0, 10.0, 110.0)]  # square, and off-origin with ny ≠ nx


@st.composite
def configurations(draw):
    """Random agents anywhere in the box (edges and duplicates included), grid, SPD target and mode."""
    extent = draw(st.sampled_from(EXTENTS))
    xmin, xmax, ymin, ymax = extent
    n = draw(st.integers(1, 40))
    coord = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
    positions = np.array([[draw(coord(xmin, xmax)), draw(coord(ymin, ymax))] for _ in range(n)])
    mean = np.array([draw(coord(xmin, xmax)), draw(coord(ymin, ymax))])
    # standard deviations from well below a pixel (φ underflows over most of the grid) to most of the box
    s1, s2 = draw(coord(0.3, 60.0)), draw(coord(0.3, 60.0))
    angle = draw(coord(0.0, math.pi))
    r = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov = r @ np.diag([s1 * s1, s2 * s2]) @ r.T
    return dict(extent=extent, resolution=draw(st.integers(64, 128)), positions=positions, mean=mean,
                cov=0.5 * (cov + cov.T), labelling=draw(st.sampled_from(["auto", "jfa", "brute"])),
                warm_start=draw(st.booleans()), quadrature=draw(st.sampled_from(QUADRATURES)))


#: The property test runs a fixed set of examples (reproducible CI); set KLTAICHI_HYPOTHESIS_RANDOM=1 to
#: draw new ones on every run.
DERANDOMIZE = not os.environ.get("KLTAICHI_HYPOTHESIS_RANDOM")


@settings(max_examples=25, deadline=None, derandomize=DERANDOMIZE, suppress_health_check=[HealthCheck.too_slow])
@given(cfg=configurations())
def test_properties_on_random_configurations(cfg, tol):
    """For random configurations: labels lie in [0, n) and agree with the k-d tree up to ties; the masses
    sum to Σ φ h² over the grid; non-degenerate centroids lie in the box; the same input gives
    bit-identical outputs on a second grid, and on a second call to the same grid when it does not warm
    start (a warm start from the previous labels must stay correct, not necessarily bit-identical)."""
    extent, res, p = cfg["extent"], cfg["resolution"], cfg["positions"]
    n = len(p)
    make_grid = lambda: VoronoiGrid(extent, res, labelling=cfg["labelling"], warm_start=cfg["warm_start"],  # noqa: E731
                                    quadrature=cfg["quadrature"])
    grid = make_grid()
    c = grid.integrate(p, cfg["mean"], cfg["cov"])
    assert_valid_labels(c.labels, n, grid)
    np.testing.assert_array_equal(c.pixel_count, np.bincount(c.labels.ravel(), minlength=n))
    _, d2 = reference_labels(p, extent, res)
    wrong = wrong_pixels(p, c.labels, d2, extent, res, tol)
    assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"{int(wrong.sum())} wrong pixels ({c.labelling})"
    quadrature = cfg["quadrature"]
    assert c.quadrature == quadrature and c.quadrature_overflow == 0
    assert c.mass.sum() == pytest.approx(total_mass(quadrature, extent, res, cfg["mean"], cfg["cov"]),
                                         rel=total_mass_tolerance(quadrature, res, extent, cfg["cov"], tol))
    h = (extent[1] - extent[0]) / res
    if quadrature == "midpoint" or np.linalg.eigvalsh(cfg["cov"])[0] >= h * h:
        # the sub-pixel rule's curvature term can make a pixel negative only for a target narrower than it
        assert np.all(c.mass >= -1e-300)
    xmin, xmax, ymin, _ = extent
    ymax = ymin + grid.ny * grid.h  # the grid's rectangle (ny = round(height/h) rows of side h)
    ok = ~c.degenerate
    assert np.all((c.centroid[ok, 0] >= xmin) & (c.centroid[ok, 0] <= xmax))
    assert np.all((c.centroid[ok, 1] >= ymin) & (c.centroid[ok, 1] <= ymax))
    assert np.all(np.isfinite(c.centroid))
    assert_bit_identical(c, make_grid().integrate(p, cfg["mean"], cfg["cov"]))
    again = grid.integrate(p, cfg["mean"], cfg["cov"])
    if again.labelling.startswith("jfa-warm"):
        wrong = wrong_pixels(p, again.labels, d2, extent, res, tol)
        assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"{int(wrong.sum())} wrong pixels ({again.labelling})"
    else:
        assert_bit_identical(c, again)


# ----------------------------------------------------------------------------------- 6. determinism
@pytest.mark.parametrize("serial", [False, True])  # n = 300: pooled blocks with the cell loops serial, or all serial
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["jfa", "brute"])
def test_bit_identical_across_calls_and_grids(labelling, quadrature, serial):
    """The same input gives bit-identical outputs on repeated calls and on two grid objects (no float
    atomics in the reduction), with and without copying the labels out, with the loops on the thread pool
    and in the launching thread (``VoronoiGrid.serial``, see ``choice.serial_loops``)."""
    res, n = 512, 300
    p = make_agents("clustered", n, res, seed_of("determinism", labelling))
    g1 = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False, quadrature=quadrature)
    g2 = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False, quadrature=quadrature)
    g1.serial = g2.serial = serial
    first = g1.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
    for _ in range(3):
        assert_bit_identical(first, g1.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE))
    assert_bit_identical(first, g2.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE))
    quiet = g2.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False)
    assert quiet.labels is None
    assert_bit_identical(first, quiet, with_labels=False)


# ------------------------------------------------------------------------------------- 7. warm start
WARM_RES, WARM_N, WARM_STEPS, WARM_SIGMA_PX = 512, 200, 20, 0.05


@functools.lru_cache(maxsize=None)
def warm_sequence(kind, tol):
    """Run WARM_STEPS small random moves (σ = 0.05 px) of 200 agents on a warm-starting JFA grid and on a
    full-pass JFA grid; per step: (warm tag, wrong warm pixels, wrong full pixels, non-tie pixels where
    warm ≠ full, lost cells of the warm labels)."""
    rng = np.random.default_rng(seed_of("warm", kind))
    # agents at least 2 px apart: closer pairs make the criterion (rightly) refuse most warm starts
    p = spread_out(kind, WARM_N, 2.0 * 150.0 / WARM_RES, seed_of("warm-agents", kind))
    warm = VoronoiGrid(EXTENT, WARM_RES, labelling="jfa", warm_start=True)
    full = VoronoiGrid(EXTENT, WARM_RES, labelling="jfa", warm_start=False)
    h = warm.h
    steps = []
    for _ in range(WARM_STEPS):
        p = np.clip(p + rng.normal(0.0, WARM_SIGMA_PX * h, size=p.shape), 0.0, 150.0)
        cw = warm.integrate(p, MEAN, COV)
        cf = full.integrate(p, MEAN, COV)
        assert cf.labelling == "jfa-full"
        ref_labels, d2 = reference_labels(p, EXTENT, WARM_RES, workers=-1)
        ww = wrong_pixels(p, cw.labels, d2, EXTENT, WARM_RES, tol)
        wf = wrong_pixels(p, cf.labels, d2, EXTENT, WARM_RES, tol)
        not_tie = (cw.labels != cf.labels) & (ww | wf)
        ref_count = np.bincount(ref_labels.ravel(), minlength=WARM_N)
        lost = int(np.sum((ref_count > 0) & (cw.pixel_count == 0)))
        steps.append((cw.labelling, int(ww.sum()), int(wf.sum()), int(not_tie.sum()), lost))
    return steps


@pytest.mark.parametrize("kind", KINDS)
def test_warm_start_used_and_accurate_over_small_moves(kind, tol):
    """Over 20 small random moves the warm path is taken (most of the time), and every step's labels stay
    within the labelling error budget of the k-d tree with no lost cell."""
    steps = warm_sequence(kind, tol)
    tags = [s[0] for s in steps]
    assert sum(t.startswith("jfa-warm") for t in tags) >= WARM_STEPS // 2, tags
    pixels = WARM_RES * WARM_RES
    for k, (tag, wrong_warm, _, _, lost) in enumerate(steps):
        assert wrong_warm <= LABEL_ERROR_BUDGET * pixels, f"step {k} ({tag}): {wrong_warm} wrong pixels"
        assert lost == 0, f"step {k} ({tag}): {lost} lost cells"


@pytest.mark.parametrize("kind", KINDS)
def test_warm_start_labels_equal_full_pass(kind, tol):
    """At every step of the small-move sequence the warm-started labels equal the full-pass labels except
    at exact ties."""
    steps = warm_sequence(kind, tol)
    bad = [(k, s) for k, s in enumerate(steps) if s[3]]
    assert not bad, f"steps (index, (tag, wrong warm, wrong full, non-tie differences, lost)): {bad}"


def test_warm_start_criterion_boundary(tol):
    """warm_start_reach(p) = 2δ·F/h + 1 (δ the largest move, F from the previous cells) is linear in the
    move. A move whose reach r fits the longest warm sequence takes the shortest warm sequence whose steps
    sum to at least r (e.g. with halving steps up to 8: r ≤ 15 is warm); one with r just beyond the
    longest takes a full pass. The labels stay within the error budget either way."""
    res, n = 512, 50
    rng = np.random.default_rng(seed_of("boundary"))
    p0 = rng.uniform(10.0, 140.0, size=(n, 2))

    def moved(delta):
        p = p0.copy()
        p[0, 0] += delta
        return p

    probe = VoronoiGrid(EXTENT, res, labelling="jfa")
    probe.integrate(p0, MEAN, COV)
    assert probe.warm_start_reach(p0) == pytest.approx(1.0)
    factor = (probe.warm_start_reach(moved(probe.h)) - 1.0) / 2.0
    assert probe.warm_start_reach(moved(0.3 * probe.h)) == pytest.approx(1.0 + 0.6 * factor)
    sequences = warm_sequences(probe)
    cases = [(1.0, f"jfa-warm-{sequences[0][0]}")]
    for (_, shorter), (first, reach) in zip(sequences, sequences[1:]):
        cases += [(shorter + 0.1, f"jfa-warm-{first}"), (reach - 0.1, f"jfa-warm-{first}")]
    cases.append((sequences[-1][1] + 0.1, "jfa-full"))
    for target, expected in cases:
        grid = VoronoiGrid(EXTENT, res, labelling="jfa")
        grid.integrate(p0, MEAN, COV)
        p = moved((target - 1.0) / (2.0 * factor) * grid.h)
        assert grid.warm_start_reach(p) == pytest.approx(target, abs=1e-6)
        c = grid.integrate(p, MEAN, COV)
        assert c.labelling == expected, f"reach {target}"
        _, d2 = reference_labels(p, EXTENT, res, workers=-1)
        wrong = wrong_pixels(p, c.labels, d2, EXTENT, res, tol)
        assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"reach {target}: {int(wrong.sum())} wrong pixels"


@pytest.mark.parametrize("labelling", ["auto", "jfa"])
def test_warm_start_refused_for_close_pair(labelling, tol):
    """Two agents 0.3 px apart (and 6 far away): moving one by 0.5 px sideways swings their bisector
    across the whole box. The criterion refuses a warm start and the labels are exact. (A forced warm
    pass with first step 1 mislabels ~1% of the box before the repair rounds, which now correct it.)"""
    res = 512
    h = 150.0 / res
    p0 = np.array([[75.0, 75.0], [75.0 + 0.3 * h, 75.0], [20.0, 20.0], [130.0, 20.0], [20.0, 130.0],
                   [130.0, 130.0], [75.0, 140.0], [75.0, 10.0]])
    p1 = p0.copy()
    p1[1, 1] += 0.5 * h  # perpendicular to the pair's axis
    _, d2 = reference_labels(p1, EXTENT, res, workers=-1)
    results = {}
    for method in (None, "jfa-warm-1"):
        grid = VoronoiGrid(EXTENT, res, labelling=labelling)
        grid.integrate(p0, MEAN, COV)
        if method is None:
            assert grid.warm_start_reach(p1) > warm_sequences(grid)[-1][1]
        results[method] = grid.integrate(p1, MEAN, COV, method=method)
    chosen = results[None]
    assert not chosen.labelling.startswith("jfa-warm")
    if labelling == "jfa":
        assert chosen.labelling == "jfa-full"
    assert not wrong_pixels(p1, chosen.labels, d2, EXTENT, res, tol).any()
    forced = results["jfa-warm-1"]
    assert forced.labelling == "jfa-warm-1"
    assert wrong_pixels(p1, forced.labels, d2, EXTENT, res, tol).mean() <= LABEL_ERROR_BUDGET


# ----------------------------------------------------------------------- 8. degenerate cells, bad input
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_massless_and_empty_cells_are_degenerate(labelling, quadrature, tol):
    """An agent ~100 units (~200σ) from a narrow target has a non-empty cell whose mass underflows to 0,
    and a duplicate of another agent has an empty cell: both are degenerate with their centroid equal to
    their own position (finite), zero mass and coverage; the agent at the target is not degenerate."""
    res = 256
    # mean just right of a CHUNK restart (x = 75.3), away from the φ-underflow bug
    mean, cov = np.array([80.0, 60.0]), 0.25 * np.eye(2)
    p = np.array([[80.0, 60.0], [5.0, 130.0], [80.0, 60.0]])
    c = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False,
                    quadrature=quadrature).integrate(p, mean, cov, MEAN_RATE, COV_RATE)
    assert c.pixel_count[1] > 0 and c.mass[1] == 0.0
    assert c.pixel_count[2] == 0  # ties go to the lowest index
    np.testing.assert_array_equal(c.degenerate, [False, True, True])
    for k in (1, 2):
        assert np.array_equal(c.centroid[k], p[k])
        assert c.coverage[k] == 0.0 and c.coverage_rate[k] == 0.0
    assert np.all(np.isfinite(c.centroid)) and np.all(np.isfinite(c.coverage)) and np.all(np.isfinite(c.mass))
    if quadrature == "midpoint":  # (σ = 0.5 is below a pixel here, too narrow for the sub-pixel rule's error)
        assert c.mass[0] == pytest.approx(grid_total_mass(EXTENT, res, mean, cov), rel=tol.total)


def _integrate(**overrides):
    args = dict(positions=np.array([[10.0, 20.0], [100.0, 120.0]]), mean=MEAN, cov=COV)
    args.update(overrides)
    return VoronoiGrid(EXTENT, 64).integrate(**args)


BAD_INPUTS = {
    "positions-nan": lambda: _integrate(positions=np.array([[10.0, np.nan], [1.0, 2.0]])),
    "positions-inf": lambda: _integrate(positions=np.array([[10.0, np.inf], [1.0, 2.0]])),
    "positions-shape-n3": lambda: _integrate(positions=np.zeros((4, 3))),
    "positions-1d": lambda: _integrate(positions=np.array([1.0, 2.0])),
    "positions-empty": lambda: _integrate(positions=np.zeros((0, 2))),
    "mean-nan": lambda: _integrate(mean=np.array([np.nan, 1.0])),
    "mean-shape": lambda: _integrate(mean=np.array([1.0, 2.0, 3.0])),
    "cov-not-spd": lambda: _integrate(cov=np.array([[1.0, 2.0], [2.0, 1.0]])),
    "cov-negative": lambda: _integrate(cov=-np.eye(2)),
    "cov-singular": lambda: _integrate(cov=np.array([[1.0, 1.0], [1.0, 1.0]])),
    "cov-asymmetric": lambda: _integrate(cov=np.array([[4.0, 1.0], [0.5, 4.0]])),
    "cov-shape": lambda: _integrate(cov=np.eye(3)),
    "cov-rate-asymmetric": lambda: _integrate(cov_rate=np.array([[0.0, 1.0], [0.0, 0.0]])),
    "method-unknown": lambda: _integrate(method="fastest"),
    "method-warm-without-previous": lambda: _integrate(method="jfa-warm-2"),
    "resolution-1": lambda: VoronoiGrid(EXTENT, 1),
    "resolution-0": lambda: VoronoiGrid(EXTENT, 0),
    "resolution-fractional": lambda: VoronoiGrid(EXTENT, 64.5),
    "extent-reversed": lambda: VoronoiGrid((150.0, 0.0, 0.0, 150.0), 64),
    "extent-empty": lambda: VoronoiGrid((0.0, 150.0, 5.0, 5.0), 64),
    "extent-nan": lambda: VoronoiGrid((0.0, np.nan, 0.0, 150.0), 64),
    "extent-inf": lambda: VoronoiGrid((0.0, np.inf, 0.0, 150.0), 64),
    "labelling-unknown": lambda: VoronoiGrid(EXTENT, 64, labelling="fast"),
    "quadrature-unknown": lambda: VoronoiGrid(EXTENT, 64, quadrature="simpson"),
    "quadrature-call-unknown": lambda: _integrate(quadrature="exact"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS), ids=list(BAD_INPUTS))
def test_bad_input_raises_grid_input_error(case):
    """Malformed positions, targets, grids and modes raise GridInputError (a ValueError)."""
    with pytest.raises(kltaichi.GridInputError):
        BAD_INPUTS[case]()


def test_warm_method_after_change_of_n_raises():
    """A forced warm start right after the number of agents changed is refused."""
    grid = VoronoiGrid(EXTENT, 64, labelling="jfa")
    grid.integrate(np.array([[10.0, 10.0], [50.0, 60.0]]), MEAN, COV)
    with pytest.raises(kltaichi.GridInputError):
        grid.integrate(np.array([[10.0, 10.0], [50.0, 60.0], [90.0, 90.0]]), MEAN, COV, method="jfa-warm-2")


@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["brute", "jfa"])
@pytest.mark.parametrize("positions", [[[-10.0, 75.0], [100.0, 75.0]], [[-10.0, 75.0]], [[-10.0, 75.0], [75.0, 170.0]]],
                         ids=["one-outside", "single-outside", "all-outside"])
def test_agents_outside_the_box_keep_their_clipped_cells(positions, labelling, quadrature, tol):
    """Agents may lie outside the box: each one owns the pixels it is nearest to (its cell clipped to the
    grid), and the labels stay valid agent indices even when every agent is outside."""
    res = 128
    p = np.array(positions)
    grid = VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False, quadrature=quadrature)
    c = grid.integrate(p, MEAN, COV)
    assert_valid_labels(c.labels, len(p), grid)
    ref_labels, d2 = reference_labels(p, EXTENT, res)
    np.testing.assert_array_equal(c.pixel_count, np.bincount(ref_labels.ravel(), minlength=len(p)))
    assert not wrong_pixels(p, c.labels, d2, EXTENT, res, tol).any()
    assert c.mass.sum() == pytest.approx(total_mass(quadrature, EXTENT, res, MEAN, COV),
                                         rel=total_mass_tolerance(quadrature, res, EXTENT, COV, tol))


# ------------------------------------------------------------------------ labels only (for drawing)
#: label(track=True) only repairs the previous image (approximate by design, for drawing): new Voronoi
#: neighbours created by a move are missed. It must stay this close to the exact image.
TRACKING_ERROR_BUDGET = 1e-3


@pytest.mark.parametrize("labelling", ["jfa", "brute", "auto"])
def test_label_matches_reference_and_tracks_small_moves(labelling, tol):
    """grid.label(p, track=False) returns the exact nearest-agent image (as integrate does); with
    track=True over a few small moves (σ = 0.3 px) it stays within TRACKING_ERROR_BUDGET of it."""
    res = 256
    rng = np.random.default_rng(seed_of("label", labelling))
    p = spread_out("uniform", 150, 2.0 * 150.0 / res, seed_of("label-agents"))
    tracking = VoronoiGrid(EXTENT, res, labelling=labelling)
    fresh = VoronoiGrid(EXTENT, res, labelling=labelling)
    for step in range(4):
        _, d2 = reference_labels(p, EXTENT, res)
        exact = fresh.label(p, track=False)
        assert_valid_labels(exact, len(p), fresh)
        wrong = wrong_pixels(p, exact, d2, EXTENT, res, tol)
        assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"step {step}: {int(wrong.sum())} wrong pixels"
        tracked = tracking.label(p)
        assert_valid_labels(tracked, len(p), tracking)
        wrong = wrong_pixels(p, tracked, d2, EXTENT, res, tol)
        assert wrong.mean() <= TRACKING_ERROR_BUDGET, f"step {step}: {int(wrong.sum())} wrong tracked pixels"
        p = np.clip(p + rng.normal(0.0, 0.3 * tracking.h, size=p.shape), 0.0, 150.0)


def test_label_between_integrate_calls_keeps_warm_start_exact(tol):
    """label() of other positions between two integrate() calls must not spoil the next integrate():
    its labels stay exact and its integrals equal a fresh grid's."""
    res = 256
    rng = np.random.default_rng(seed_of("label-warm"))
    p0 = spread_out("uniform", 100, 2.0 * 150.0 / res, seed_of("label-warm", 0))
    other = spread_out("uniform", 100, 2.0 * 150.0 / res, seed_of("label-warm", 1))
    grid = VoronoiGrid(EXTENT, res, labelling="jfa")
    grid.integrate(p0, MEAN, COV)
    grid.label(other)
    p1 = p0 + rng.normal(0.0, 0.02 * grid.h, size=p0.shape)
    c = grid.integrate(p1, MEAN, COV)
    _, d2 = reference_labels(p1, EXTENT, res)
    wrong = wrong_pixels(p1, c.labels, d2, EXTENT, res, tol)
    assert wrong.sum() <= LABEL_ERROR_BUDGET * wrong.size, f"{int(wrong.sum())} wrong pixels ({c.labelling})"
    fresh = VoronoiGrid(EXTENT, res, labelling="brute").integrate(p1, MEAN, COV)
    assert_rel_close(c.mass, fresh.mass, tol.total, "mass")


# ------------------------------------------------------------------------------------------ 9. reuse
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["jfa", "brute", "auto"])
def test_reuse_with_changing_number_of_agents(labelling, quadrature):
    """One grid called with n = 10, then 20, then 10 again gives exactly what a fresh grid gives for each
    call (buffers are reallocated for a new n and no state leaks between calls)."""
    res = 256
    p10 = make_agents("uniform", 10, res, seed_of("reuse", 10), n_pairs=0)
    p20 = make_agents("uniform", 20, res, seed_of("reuse", 20), n_pairs=0)
    grid = VoronoiGrid(EXTENT, res, labelling=labelling, quadrature=quadrature)
    for p in (p10, p20, p10):
        got = grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
        fresh = VoronoiGrid(EXTENT, res, labelling=labelling,
                            quadrature=quadrature).integrate(p, MEAN, COV, MEAN_RATE, COV_RATE)
        assert_bit_identical(got, fresh)


@pytest.mark.engine
def test_kernel_compile_errors_still_name_the_source_line():
    """kltaichi.backend shortens the source-position text Taichi formats for every compiled node (a
    process's first call costs ~30% less); a kernel that fails to compile must still say where."""
    import taichi as ti

    @ti.func
    def broken(x):
        return x + undefined_name  # noqa: F821 - the error under test

    @ti.kernel
    def calls_broken():
        broken(1.0)

    with pytest.raises(Exception) as info:
        calls_broken()
    text = str(info.value)
    assert "test_cells.py" in text and "undefined_name" in text and "line" in text


@pytest.mark.engine
@pytest.mark.parametrize("quadrature", QUADRATURES)
@pytest.mark.parametrize("labelling", ["jfa", "brute"])
def test_fast_launch_gives_taichi_calls_results(labelling, quadrature):
    """The engine's kernels are called through kltaichi.backend.Launcher, which reuses the compiled
    kernel and sets the arguments itself after each signature's first call: bit for bit what Taichi's own
    call gives, over calls whose array sizes and scalars change."""
    from kltaichi.backend import Launcher
    from kltaichi.cells import labelling as labelling_stage
    from kltaichi.cells import reduce as reduce_stage

    runs = {}
    for mode in ("fast", "taichi"):
        saved = []
        if mode == "taichi":  # every kernel called through Taichi's own __call__
            for table in (*labelling_stage._KERNELS.values(), *reduce_stage._KERNELS.values()):
                for name, k in table.items():
                    saved.append((table, name, k))
                    table[name] = k.kernel
        try:
            out = []
            for res, n in ((128, 40), (96, 7), (128, 40)):
                grid = VoronoiGrid(EXTENT, res, labelling=labelling, quadrature=quadrature)
                p = make_agents("clustered", n, res, seed_of("launcher-agents", res, n))
                for step in range(3):  # small moves: warm starts too
                    out.append(grid.integrate(np.clip(p + 0.01 * step, 0.0, 150.0), MEAN, COV, MEAN_RATE, COV_RATE))
            runs[mode] = out
        finally:
            for table, name, k in saved:
                table[name] = k
    launchers = [k for t in (*labelling_stage._KERNELS.values(), *reduce_stage._KERNELS.values()) for k in t.values()]
    assert all(isinstance(k, Launcher) for k in launchers)
    assert any(entry for k in launchers for entry in k._cache.values())  # the fast path ran
    for fast, slow in zip(runs["fast"], runs["taichi"]):
        assert_bit_identical(fast, slow)


@pytest.mark.engine
def test_memoised_function_sources_keep_each_closure():
    """kltaichi.backend reads a ti.func's source once per function object (Taichi reads it again at every
    call site); the globals and closure values are still taken at each build, so kernels made by one factory
    with different constants, each calling its function at two sites, compute with their own."""
    import taichi as ti
    from taichi.lang import kernel_impl

    assert getattr(kernel_impl._get_tree_and_ctx, "_kltaichi_memoised", False)

    out = ti.field(ti.f64, shape=4)

    def make(scale):
        @ti.func
        def scaled(x):
            return scale * x

        @ti.kernel
        def apply():
            for i in range(4):
                out[i] = scaled(ti.cast(i, ti.f64)) + scaled(1.0)

        return apply

    for scale in (2.0, 3.0, -0.5):
        make(scale)()
        np.testing.assert_array_equal(out.to_numpy(), scale * np.arange(4) + scale)



@pytest.mark.parametrize("quadrature", QUADRATURES)
def test_serial_and_pooled_loops_agree(quadrature, taichi_backend, monkeypatch):
    """Grids small enough run their loops in the launching thread on a CPU with at most two threads
    (``choice.serial_loops``), and calls with few agents the reduction's loops over the cells
    (``choice.reduction_variant``); every variant gives the same labels, pixel counts and neighbour
    distances exactly and the same integrals to rounding (the kernels are compiled separately, and the
    compiler may order a sum's terms differently)."""
    from kltaichi.cells import choice

    res, n = 384, 400
    p = make_agents("clustered", n, res, seed_of("serial", quadrature))
    out = []
    for serial, cells_threshold in ((True, choice.PARALLEL_CELL_AGENTS), (False, n + 1), (False, 1)):
        monkeypatch.setattr(choice, "PARALLEL_CELL_AGENTS", cells_threshold)
        grid = VoronoiGrid(EXTENT, res, quadrature=quadrature)
        grid.serial = serial
        out.append(grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE))
    # every loop on the pool (the cells too) stays bit-deterministic over repeated calls
    assert_bit_identical(out[2], grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE))
    serial = out[0]
    for pooled in out[1:]:
        np.testing.assert_array_equal(pooled.labels, serial.labels)
        np.testing.assert_array_equal(pooled.pixel_count, serial.pixel_count)
        np.testing.assert_array_equal(pooled.neighbour_distance, serial.neighbour_distance)
        for field in ("mass", "first_moment", "coverage", "coverage_rate"):
            a, b = getattr(pooled, field), getattr(serial, field)
            eps = np.finfo(taichi_backend.numpy_real).eps
            np.testing.assert_allclose(b, a, rtol=0, atol=64 * eps * np.max(np.abs(a)), err_msg=field)
