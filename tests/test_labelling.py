"""The exact row sweep (:func:`kltaichi.cells.labelling` ``brute_labels``) on the configurations real runs
produce: agents that rush in from a spread-out start and end densely clustered, many agents per pixel,
collinear and coincident agents, agents outside the box (docs/model.md §2).

The reference is a scipy k-d tree with exact tie-breaking: the k nearest agents of each pixel centre by
the tree, then the squared distances recomputed as the kernels compute them, ties to the lowest index. In
f64 the labels must be equal to it pixel for pixel; in f32 a pixel may differ only where two agents tie
up to the rounding of the squared distances.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from kltaichi import Simulation
from kltaichi import cells as engine
from kltaichi.reference import pixel_centres
from kltaichi.scenario import load_scenario

EXTENT = (0.0, 150.0, 0.0, 150.0)
MEAN = np.array([75.0, 75.0])
COV = np.array([[20.0 ** 2, 0.0], [0.0, 20.0 ** 2]])
SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def exact_labels(positions, extent, resolution, k=6):
    """Nearest agent of every pixel centre, ties to the lowest index, and its squared distance, with the
    kernels' formula (x − p_x)² + (y − p_y)² among the k nearest by the k-d tree."""
    X, Y, _ = pixel_centres(extent, resolution)
    q = np.c_[X.ravel(), Y.ravel()]
    p = np.asarray(positions, dtype=np.float64)
    k = min(k, len(p))
    _, idx = cKDTree(p).query(q, k=k)
    idx = idx.reshape(len(q), k)
    best = idx[:, 0].copy()
    bd = (q[:, 0] - p[best, 0]) ** 2 + (q[:, 1] - p[best, 1]) ** 2
    for col in range(1, k):
        c = idx[:, col]
        d = (q[:, 0] - p[c, 0]) ** 2 + (q[:, 1] - p[c, 1]) ** 2
        better = (d < bd) | ((d == bd) & (c < best))
        best, bd = np.where(better, c, best), np.where(better, d, bd)
    return best.reshape(X.shape), bd.reshape(X.shape)


def assert_exact_labels(labels, positions, extent, resolution, tol, what=""):
    """f64: the labels equal the exact ones. f32: a differing pixel's agent ties with the nearest up to
    the rounding of d² (``tol.label_rel``, ``tol.label_abs``)."""
    ref, d2 = exact_labels(positions, extent, resolution)
    assert labels.shape == ref.shape
    if tol.label_rel <= 1e-9:
        wrong = labels != ref
    else:
        X, Y, _ = pixel_centres(extent, resolution)
        p = np.asarray(positions, float)[labels]
        wrong = (X - p[..., 0]) ** 2 + (Y - p[..., 1]) ** 2 > d2 * (1.0 + tol.label_rel) + tol.label_abs
    assert not wrong.any(), (f"{what}: {int(wrong.sum())} of {wrong.size} pixels labelled with another agent "
                             f"than the nearest, e.g. (j, i) = {np.argwhere(wrong)[:5].tolist()}")


@pytest.fixture(scope="module")
def scale_run_states():
    """Positions of the first 16 steps of `scale_500` with 400 agents (the rush from the spread-out start
    into the target, the fastest moves of the run) and of every 20th step up to step 120 (clustering)."""
    scenario = load_scenario(SCENARIOS / "scale_500.toml").with_overrides(
        {"agents.count": 400, "workspace.resolution": 256})
    sim = Simulation(scenario)
    states = []
    for k in range(121):
        if k < 16 or k % 20 == 0:
            states.append((k, sim.positions))
        sim.step()
    return scenario, states


def test_sweep_labels_are_exact_along_a_scale_run(scale_run_states, tol):
    """Every state of the run, labelled as the run labels it (labelling="auto", warm start allowed,
    one grid for the whole sequence): exact labels, and the cost model picks the sweep each time."""
    scenario, states = scale_run_states
    ws = scenario.workspace
    grid = engine.VoronoiGrid(ws.extent, ws.resolution)
    moves = []
    for (k, p), (_, p_next) in zip(states, states[1:] + states[-1:]):
        cells = grid.integrate(p, MEAN, COV)
        assert cells.labelling == "brute", f"step {k}: the cost model chose {cells.labelling}"
        assert_exact_labels(cells.labels, p, ws.extent, ws.resolution, tol, f"step {k}")
        moves.append(np.max(np.hypot(*(p_next - p).T)) / grid.h)
    assert max(moves[:15]) > 1.0, "the run's first steps should move agents by more than a pixel"


@pytest.mark.parametrize("quadrature", ["midpoint", "subpixel"])
def test_sweep_labels_are_exact_rushing_into_a_dense_cluster(quadrature, tol):
    """1500 agents move from uniform positions into a blob of σ = 0.3 (less than a pixel: many agents
    per pixel, cells far smaller than one) in 6 frames; every frame's labels are exact, and the cells
    still partition the grid's mass."""
    res = 384
    rng = np.random.default_rng(11)
    start = rng.uniform(1.0, 149.0, size=(1500, 2))
    end = np.array([70.0, 80.0]) + 0.3 * rng.standard_normal((1500, 2))
    grid = engine.VoronoiGrid(EXTENT, res, labelling="brute", quadrature=quadrature)
    total = None
    for s in np.linspace(0.0, 1.0, 6):
        p = (1.0 - s) * start + s * end
        cells = grid.integrate(p, MEAN, COV)
        assert_exact_labels(cells.labels, p, EXTENT, res, tol, f"s = {s:.1f}")
        total = cells.mass.sum() if total is None else total
        np.testing.assert_allclose(cells.mass.sum(), total, rtol=max(1e-9, tol.total))


def line_agents(n, res):
    rng = np.random.default_rng(n)
    return np.c_[rng.uniform(0.0, 150.0, n), np.full(n, 40.0)]


def coincident_agents(n, res):
    rng = np.random.default_rng(n)
    p = rng.uniform(0.0, 150.0, (n, 2))
    p[n // 2:] = p[: n - n // 2]  # every agent of the second half on one of the first half (ties)
    return p


def outside_agents(n, res):
    return np.random.default_rng(n).uniform(-60.0, 210.0, (n, 2))


def one_far_outlier(n, res):
    rng = np.random.default_rng(n)
    p = 75.0 + 2.0 * rng.standard_normal((n, 2))
    p[0] = (1e4, -1e4)  # stretches the bucket grid: the cluster falls in a handful of buckets
    return p


def single_agent(n, res):
    return np.array([[149.9, 0.1]])


@pytest.mark.parametrize("make,n,res", [
    (line_agents, 600, 200),
    (line_agents, 5000, 96),          # more agents than the bucket grid's cap along x
    (coincident_agents, 400, 160),
    (outside_agents, 300, 160),
    (one_far_outlier, 300, 128),
    (single_agent, 1, 64),
], ids=["collinear", "collinear-capped", "coincident", "outside-the-box", "far-outlier", "single"])
def test_sweep_labels_are_exact_on_degenerate_configurations(make, n, res, tol):
    """Collinear agents (a bucket grid one pixel tall), pairs of exactly coincident agents (the lower
    index keeps the cell), agents outside the box, one agent far away, a single agent: exact labels."""
    p = make(n, res)
    cells = engine.VoronoiGrid(EXTENT, res, labelling="brute").integrate(p, MEAN, COV)
    assert_exact_labels(cells.labels, p, EXTENT, res, tol, make.__name__)
    if make is coincident_agents:
        assert np.all(cells.pixel_count[n // 2:] == 0), "a coincident agent of higher index kept pixels"


def test_sweep_labels_are_exact_for_a_sliver_between_near_coincident_agents(tol):
    """Agents 0.01 pixel apart, in the middle of a dense group: both get their side of the bisector."""
    res = 256
    h = 150.0 / res
    rng = np.random.default_rng(5)
    p = 75.0 + 3.0 * rng.standard_normal((200, 2))
    p[1] = p[0] + (0.01 * h, 0.0)
    cells = engine.VoronoiGrid(EXTENT, res, labelling="brute").integrate(p, MEAN, COV)
    assert_exact_labels(cells.labels, p, EXTENT, res, tol, "sliver")


@pytest.mark.parametrize("labelling", ["brute", "jfa"])
def test_ties_go_to_the_lowest_index(labelling, tol):
    """Agents on a lattice of spacing 3 pixels, indices shuffled: every third row and column of pixel
    centres is exactly equidistant from two (or four) agents, and the lowest index must get it, whatever
    the order in which the search meets the agents."""
    res = 150  # h = 1: pixel centres at k + ½, lattice points at 3a, so 3a + 1.5 is a centre
    a, b = np.meshgrid(np.arange(1, 50), np.arange(1, 50))
    p = 3.0 * np.c_[a.ravel(), b.ravel()].astype(float)
    p = p[np.random.default_rng(3).permutation(len(p))]
    cells = engine.VoronoiGrid(EXTENT, res, labelling=labelling, warm_start=False).integrate(p, MEAN, COV)
    _, d2 = exact_labels(p, EXTENT, res)
    ties = exact_distances(p, res)[..., 1] == d2  # the second nearest as near as the nearest
    assert ties.mean() > 0.3, "the lattice should make a third of the pixels ties"
    assert_exact_labels(cells.labels, p, EXTENT, res, tol, "lattice")


def exact_distances(p, res, k=4):
    """The k smallest squared distances of every pixel centre to the agents (kernel formula), sorted."""
    X, Y, _ = pixel_centres(EXTENT, res)
    q = np.c_[X.ravel(), Y.ravel()]
    _, idx = cKDTree(p).query(q, k=k)
    d = (q[:, None, 0] - p[idx, 0]) ** 2 + (q[:, None, 1] - p[idx, 1]) ** 2
    return np.sort(d, axis=1).reshape(X.shape + (k,))


ULP_CASES = {
    # two agents 29 ulps apart in x: the crossing x + (d_a − d_b)/(2 gap) is pixels off in floating point
    "29-ulp-pair": (np.array([[75.5 - 29 * 2.0 ** -46, 75.5], [75.5, 75.5 + 2.0 ** -46]]), (0.0, 150.0, 0.0, 150.0), 150),
    # the same x, 1.5 h above and below a row centre, one of them an ulp farther: the float distances tie at
    # some pixels of the row and not at others, and the lower index must win the ties
    "same-x-ulp": (np.array([[20.0, np.nextafter((100.5 + 1.5) * 150.0 / 257, np.inf)],
                             [20.0, (100.5 - 1.5) * 150.0 / 257]]), (0.0, 150.0, 0.0, 150.0), 257),
    # the same x, 2e-7 and 1e-7 from a pixel centre: the distances round equal far away, not near them
    "same-x-close": (np.array([[75.5, 75.5 + 2e-7], [75.5, 75.5 - 1e-7]]), (0.0, 150.0, 0.0, 150.0), 150),
    # the same x, h/6 and h/3 above the first row of a narrow box
    "same-x-first-row": (np.array([[0.0, 0.0012970168612191958], [0.0, 0.0025940337224383916]]),
                         (0.0, 1.0, 0.0, 3.0), 257),
}


@pytest.mark.parametrize("labelling", ["brute", "jfa"])
@pytest.mark.parametrize("case", list(ULP_CASES), ids=list(ULP_CASES))
def test_sweep_labels_follow_the_float_comparison_at_rounding_level(case, labelling, tol):
    """Configurations where the row sweeps' real-arithmetic reasoning meets float rounding (found by an
    adversarial review): nearly vertically aligned agents, whose computed crossing has a large error, and
    agents with the same x, whose float distances tie at some pixels. The labels of the sweep and of JFA's
    repair sweep are those of the float comparison, ties to the lowest index (f64; the inputs are
    ulp-level, so f32 is not asked)."""
    if tol.label_rel > 1e-9:
        pytest.skip("ulp-level f64 inputs")
    p, extent, res = ULP_CASES[case]
    for how in ("integrate", "label"):
        grid = engine.VoronoiGrid(extent, res, labelling=labelling, warm_start=False, quadrature="midpoint")
        labels = grid.integrate(p, MEAN, COV).labels if how == "integrate" else grid.label(p)
        assert_exact_labels(labels, p, extent, res, tol, f"{case}, {how}")


def test_sweep_lists_each_rows_runs(scale_run_states):
    """The row sweep lists every row's runs of equal labels (the first pixel of each, for the sub-pixel
    rule's pass 1): they are exactly the label image's, and a row with more runs than slots is marked
    unlisted (−1) rather than listed in part."""
    scenario, states = scale_run_states
    ws = scenario.workspace
    grid = engine.VoronoiGrid(ws.extent, ws.resolution, labelling="brute")
    for slots in (grid._run_slots, 12):
        if slots != grid._run_slots:  # few slots: the clustered rows overflow
            import taichi as ti

            grid._run_slots = slots
            grid._runs = ti.ndarray(ti.i32, grid.ny * slots)
        seen = {"listed": 0, "unlisted": 0}
        for k, p in states[::4]:
            labels = grid.integrate(p, MEAN, COV).labels
            runs = grid._runs.to_numpy().reshape(grid.ny, slots)
            nruns = grid._nruns.to_numpy()
            for j in range(grid.ny):
                starts = np.flatnonzero(np.r_[True, labels[j, 1:] != labels[j, :-1]])
                if len(starts) > slots:
                    assert nruns[j] == -1, f"step {k}, row {j}: {len(starts)} runs > {slots} slots, yet listed"
                    seen["unlisted"] += 1
                else:
                    assert nruns[j] == len(starts) and np.array_equal(runs[j, :len(starts)], starts), \
                        f"step {k}, row {j}"
                    seen["listed"] += 1
        assert seen["listed"] > 0 and (slots == grid._run_slots or seen["unlisted"] > 0), seen
