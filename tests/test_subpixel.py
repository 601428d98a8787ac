"""The sub-pixel quadrature (docs/model.md §2.1) against the exact-polygon reference.

Ground truth is :func:`kltaichi.reference.polygon_integrals` (scipy's Voronoi cells of the mirrored
agents, integrated by a degree-15 triangle rule, converged to rounding: ``tests/test_reference.py``).
The 500-agent states are positions recorded from ``scenarios/scale_500.toml`` (t = 12 s, mid-run, and
t = 150 s, converged) in ``tests/data/scale_500_states.npz``. Tolerances are those the rule must meet
in f64 (the issue's acceptance figures); the rule's error is O(h⁵) (O(h⁴) for Ḣ_i), about 1e-11 relative at 600².
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import kltaichi
from kltaichi.reference import polygon_integrals

EXTENT = (0.0, 150.0, 0.0, 150.0)
#: The thesis's initial positions (docs/model.md §7) and the 5.2.1 target at t = 0.
THESIS_P0 = np.array([(33, 17), (45, 35), (54, 10), (56, 24), (23, 30), (56, 19), (49, 13), (16, 48)], float)
THESIS_MEAN, THESIS_COV = np.array([30.0, 75.0]), np.diag([16.0 ** 2, 16.0 ** 2])
MEAN = np.array([80.0, 72.0])
COV = np.array([[22.0 ** 2, 60.0], [60.0, 14.0 ** 2]])
MEAN_RATE = np.array([0.7, -0.4])
COV_RATE = np.array([[3.0, -1.2], [-1.2, 1.5]])
STATES = np.load(Path(__file__).parent / "data" / "scale_500_states.npz")


@pytest.fixture(autouse=True)
def f64_only(taichi_backend):
    if taichi_backend.precision != "f64":
        pytest.skip("the acceptance tolerances are for the f64 kernels")


def errors(cells, ref):
    """Per-cell relative mass error, centroid distance, relative H_i error, and Ḣ_i error relative to
    the largest |Ḣ_i|, over the cells whose reference mass is above 1e-12."""
    live = ref["mass"] > 1e-12
    mass = np.abs(cells.mass - ref["mass"])[live] / ref["mass"][live]
    centroid = np.linalg.norm(cells.centroid - ref["centroid"], axis=1)[live]
    coverage = np.abs(cells.coverage - ref["coverage"])[live] / ref["coverage"][live]
    rate = np.abs(cells.coverage_rate - ref["coverage_rate"]).max() / np.abs(ref["coverage_rate"]).max()
    return mass, centroid, coverage, rate


def integrate_both(p, mean, cov, mean_rate=MEAN_RATE, cov_rate=COV_RATE, res=600):
    cells = kltaichi.VoronoiGrid(EXTENT, res).integrate(p, mean, cov, mean_rate, cov_rate)
    assert cells.quadrature == "subpixel" and cells.quadrature_overflow == 0
    return cells, polygon_integrals(p, EXTENT, mean, cov, mean_rate, cov_rate)


@pytest.mark.parametrize("case", ["random", "thesis-P0"])
def test_eight_agents_match_exact_polygons(case):
    """8 agents at 600²: mass rel. err ≤ 1e-8, centroid err ≤ 1e-6, H_i rel. err ≤ 1e-8, Ḣ_i (moving target)
    ≤ 1e-7 of the largest |Ḣ_i|; the midpoint rule is ~1e-3 / 1e-2 off on the same cells. The thesis's start
    has cells far in the target's tail (agents 2.5-4σ below it, holding 6e-6 to 5e-4 of its mass), where
    the third-order term of the cut pixels matters: without it their H_i errors reach 2.4e-8."""
    if case == "random":
        p, mean, cov = np.random.default_rng(8).uniform(5.0, 145.0, size=(8, 2)), MEAN, COV
    else:
        p, mean, cov = THESIS_P0, THESIS_MEAN, THESIS_COV
    cells, ref = integrate_both(p, mean, cov)
    mass, centroid, coverage, rate = errors(cells, ref)
    assert mass.max() <= 1e-8, mass
    assert centroid.max() <= 1e-6, centroid
    assert coverage.max() <= 1e-8, coverage
    assert rate <= 1e-7
    midpoint = kltaichi.VoronoiGrid(EXTENT, 600, quadrature="midpoint").integrate(p, mean, cov, MEAN_RATE, COV_RATE)
    assert errors(midpoint, ref)[0].max() > 100 * mass.max()  # the comparison is not vacuous


@pytest.mark.parametrize("k", [0, 1], ids=["mid-run", "converged"])
def test_scale_500_states_match_exact_polygons(k):
    """500 agents of a scale_500 run at 600²: mass rel. err median ≤ 1e-8 and max ≤ 1e-5, centroid err
    median ≤ 1e-6 and max ≤ 1e-5, H_i max rel. err ≤ 1e-5, Ḣ_i ≤ 1e-7 of the largest |Ḣ_i|."""
    p, mean, cov = STATES["positions"][k], STATES["mu_d"][k], STATES["Sigma_d"][k]
    cells, ref = integrate_both(p, mean, cov)
    mass, centroid, coverage, rate = errors(cells, ref)
    assert np.median(mass) <= 1e-8 and mass.max() <= 1e-5, (np.median(mass), mass.max())
    assert np.median(centroid) <= 1e-6 and centroid.max() <= 1e-5, (np.median(centroid), centroid.max())
    assert coverage.max() <= 1e-5
    assert rate <= 1e-7


@pytest.mark.parametrize("layout", ["cluster-and-ring", "square"])
def test_outer_cells_searched_on_the_bucket_grid_match_exact_polygons(layout):
    """Large outer cells: a dense cluster with a ring of far agents (the late state of a scaling run), or
    agents spread over a square in one corner of the box (its start, most pixels outside the agents' bounding
    box). The outer cells have more than RIVALS_MAX rivals, so their boundary pixels' candidates come from the
    buckets that meet the annulus ‖q − p_c‖ ≤ ‖q − p_b‖ ≤ ‖q − p_c‖ + √2 h (reduce.annulus_rows,
    annulus_columns). Their integrals match the exact polygons as the listed cells' do: mass rel. err ≤ 1e-8
    (a candidate missed at one cut pixel would leave ~1e-4 of an outer cell's mass in its neighbour),
    centroid ≤ 1e-6."""
    from kltaichi.cells.reduce import RIVALS_MAX

    rng = np.random.default_rng(77)
    if layout == "square":
        p = rng.uniform(5.0, 70.0, size=(400, 2))
    else:
        cluster = rng.normal((72.0, 78.0), 6.0, size=(300, 2))
        angle = np.linspace(0.0, 2.0 * np.pi, 10, endpoint=False) + 0.3
        ring = np.column_stack([75.0 + 60.0 * np.cos(angle), 75.0 + 60.0 * np.sin(angle)])
        p = np.vstack([cluster, ring])
    mean, cov = np.array([75.0, 75.0]), np.diag([30.0 ** 2, 26.0 ** 2])
    grid = kltaichi.VoronoiGrid(EXTENT, 600)
    cells = grid.integrate(p, mean, cov, MEAN_RATE, COV_RATE)
    ref = polygon_integrals(p, EXTENT, mean, cov, MEAN_RATE, COV_RATE)
    outer = np.nonzero(grid._rivals.to_numpy() > RIVALS_MAX)[0]
    assert len(outer) >= 10, outer  # the ring and the cluster's rim are searched on the bucket grid
    assert cells.quadrature_overflow == 0
    mass, centroid, coverage, rate = errors(cells, ref)
    assert mass.max() <= 1e-8, mass.max()
    assert centroid.max() <= 1e-6, centroid.max()
    rel = np.abs(cells.mass[outer] - ref["mass"][outer]) / ref["mass"][outer]
    assert rel.max() <= 1e-8, rel.max()


def test_lattice_ties_on_bucket_borders_match_exact_polygons():
    """A 6 × 6 lattice (two indices swapped): four agents tie at many pixels and sit on the bucket grid's borders,
    so the annulus search's inner disc passes exactly through candidates; the buckets it skips must lie inside
    it by a margin (reduce.annulus_margin: with none, masses are 1e-3 off). Every cell matches the exact polygons
    to 1e-8."""
    from kltaichi.cells.reduce import RIVALS_MAX

    extent = (-40.5, 23.5, -40.5, 23.5)
    p = np.array([(4.0 * i, 4.0 * j) for j in range(6) for i in range(6)])
    p[[0, 1]] = p[[1, 0]]
    mean, cov = np.zeros(2), np.diag([900.0, 900.0])
    grid = kltaichi.VoronoiGrid(extent, 64, labelling="brute")
    cells = grid.integrate(p, mean, cov)
    assert (grid._rivals.to_numpy() > RIVALS_MAX).sum() >= 5  # the bucket grid's path is taken
    ref = polygon_integrals(p, extent, mean, cov)
    rel = np.abs(cells.mass - ref["mass"]) / ref["mass"]
    assert rel.max() <= 1e-8, rel.max()


def test_errors_fall_at_the_rules_orders():
    """Over the cells of 8 agents, from 150² to 300²: the total mass and H_i errors fall at observed order
    ≥ 4.5 (the cut pixels keep the third-order term, docs/model.md §2.1: O(h⁵)), the Ḣ_i error (second
    order at cut pixels) at ≥ 3.5; the issue asks ≥ 3.5 for the mass. The midpoint rule: about 1."""
    p = np.random.default_rng(81).uniform(5.0, 145.0, size=(8, 2))
    ref = polygon_integrals(p, EXTENT, MEAN, COV, MEAN_RATE, COV_RATE)
    cells = {res: kltaichi.VoronoiGrid(EXTENT, res).integrate(p, MEAN, COV, MEAN_RATE, COV_RATE) for res in (150, 300)}
    for key, least in (("mass", 4.5), ("coverage", 4.5), ("coverage_rate", 3.5)):
        err = {res: np.abs(getattr(c, key) - ref[key]).sum() for res, c in cells.items()}
        order = np.log2(err[150] / err[300])
        assert order >= least, (key, err, order)


def test_sliver_cell_gets_its_exact_mass():
    """An agent 0.01 pixel from another (a sliver-thin split of their joint cell, and pixels cut by a
    boundary with no pixel centre of the other agent nearby) gets its exact mass; both agents of the
    pair get positive mass and the pixel counts may differ from the areas by a pixel only."""
    res = 600
    h = 150.0 / res
    rng = np.random.default_rng(5)
    p = rng.uniform(20.0, 130.0, size=(20, 2))
    p[1] = p[0] + 0.01 * h * np.array([0.6, 0.8])
    p[3] = p[2] + 0.01 * h * np.array([1.0, 0.0])
    cells, ref = integrate_both(p, MEAN, COV)
    mass, centroid, coverage, _ = errors(cells, ref)
    assert mass.max() <= 1e-8 and centroid.max() <= 1e-6 and coverage.max() <= 1e-7
    for a, b in ((0, 1), (2, 3)):
        assert cells.mass[a] > 0 and cells.mass[b] > 0


def test_cell_thinner_than_a_pixel():
    """A cell thinner than a pixel that owns no pixel centre (the middle one of three agents 0.3 px apart
    on a horizontal line: a vertical strip 0.3 px wide between two pixel-centre columns) still gets its
    exact mass: its agent is a candidate of every pixel it cuts."""
    res = 300
    h = 150.0 / res
    p = np.array([[75.0 - 0.3 * h, 75.3], [75.0 + 0.3 * h, 75.3], [75.0, 75.3], [20.0, 20.0]])
    cells, ref = integrate_both(p, MEAN, COV, res=res)
    assert cells.pixel_count[2] == 0
    assert 0.29 * h * 100.0 < ref["area"][2] < 0.31 * h * 150.0 and ref["mass"][2] > 1e-4
    np.testing.assert_allclose(cells.mass, ref["mass"], rtol=1e-8)
    np.testing.assert_allclose(cells.centroid, ref["centroid"], atol=1e-6)


def test_pixels_are_partitioned():
    """Σ m_i = the box mass of the target, and Σ (first moment) = its box first moment, to the rule's
    error, for 500 agents; so no pixel is lost or counted twice at cuts."""
    p, mean, cov = STATES["positions"][1], STATES["mu_d"][1], STATES["Sigma_d"][1]
    cells = kltaichi.VoronoiGrid(EXTENT, 600).integrate(p, mean, cov)
    whole = polygon_integrals(np.array([[1.0, 1.0]]), EXTENT, mean, cov)
    assert cells.mass.sum() == pytest.approx(whole["mass"][0], rel=1e-10)
    np.testing.assert_allclose(cells.first_moment.sum(axis=0), whole["first_moment"][0], rtol=1e-10)


def test_quadrature_is_recorded_and_selectable():
    """The rule that ran is in the result; the midpoint rule is still selectable per grid and per call."""
    grid = kltaichi.VoronoiGrid(EXTENT, 128)
    assert grid.integrate(THESIS_P0, THESIS_MEAN, THESIS_COV).quadrature == "subpixel"
    assert grid.integrate(THESIS_P0, THESIS_MEAN, THESIS_COV, quadrature="midpoint").quadrature == "midpoint"
    assert kltaichi.VoronoiGrid(EXTENT, 128, quadrature="midpoint").integrate(
        THESIS_P0, THESIS_MEAN, THESIS_COV).quadrature == "midpoint"


def test_thesis_run_agrees_with_exact_polygon_cells():
    """The first 25 steps of thesis_5_2_1_multi with the sub-pixel grid and with exact polygon cells
    (:class:`kltaichi.reference.PolygonGrid`), the same law: positions agree to ≤ 1e-6 at every step."""
    from kltaichi.reference import PolygonGrid

    scenario = kltaichi.load_scenario(Path(__file__).parents[1] / "scenarios" / "thesis_5_2_1_multi.toml")
    scenario = scenario.with_overrides(t_end=25 * scenario.time.dt)
    grid_run = kltaichi.simulate(scenario)
    exact_run = kltaichi.simulate(scenario, grid=PolygonGrid(scenario.workspace.extent))
    assert grid_run.info["quadrature"] == "subpixel" and exact_run.info["quadrature"] == "polygon"
    gap = np.abs(grid_run.positions - exact_run.positions).max()
    assert len(grid_run.positions) == 26 and gap <= 1e-6, gap
    np.testing.assert_allclose(grid_run.J, exact_run.J, rtol=1e-8)


@pytest.mark.engine
def test_erfcx_matches_scipy():
    """The kernels' erfcx (the strips' J₀, docs/model.md §2.1) against SciPy's, across its seven polynomial
    pieces, their joins, the switch to the asymptotic form at z = 14 and far into the tail: its fit is
    1.1e-15 relative, so 4e-15 leaves room for rounding only."""
    from scipy.special import erfcx

    from kltaichi.cells.reduce import reduction_kernels

    joins = [2.0 / (k / 8.0) - 2.0 for k in range(1, 8)]
    z = np.concatenate([np.linspace(0.0, 30.0, 30001), np.geomspace(1e-9, 1e7, 2001), joins,
                        np.nextafter(joins, 0.0), [14.0, np.nextafter(14.0, 0.0)]])
    out = np.empty_like(z)
    reduction_kernels(kltaichi.backend.current().real)["erfcx_values"](z, out)
    assert np.max(np.abs(out / erfcx(z) - 1.0)) <= 4e-15


def test_pass_one_with_and_without_the_run_lists():
    """Pass 1 jumps over a strip's inside using the row sweep's run lists, and scans pixel by pixel where
    a row is not listed (more runs than slots, or labels made by JFA): the integrals are bit for bit the
    same either way, on clustered agents with many runs per row."""
    import taichi as ti

    rng = np.random.default_rng(5)
    p = np.vstack([np.clip(rng.normal(75.0, 6.0, (400, 2)), 0.0, 150.0), rng.uniform(0.0, 150.0, (100, 2))])
    mean, cov = np.array([70.0, 80.0]), np.array([[300.0, 40.0], [40.0, 200.0]])
    rate, cov_rate = np.array([0.5, -0.2]), np.array([[1.0, 0.2], [0.2, -0.5]])
    out = []
    for slots in (None, 16, 1):  # all rows listed; the clustered rows not; no row (every row has ≥ 2 runs)
        grid = kltaichi.VoronoiGrid((0.0, 150.0, 0.0, 150.0), 400, labelling="brute")
        if slots is not None:
            grid._run_slots = slots
            grid._runs = ti.ndarray(ti.i32, grid.ny * slots)
        cells = grid.integrate(p, mean, cov, rate, cov_rate)
        listed = grid._nruns.to_numpy() >= 0
        assert listed.all() if slots is None else (not listed.all() and (slots == 1) != listed.any())
        out.append(cells)
    for other in out[1:]:
        for field in ("mass", "first_moment", "coverage", "coverage_rate", "pixel_count", "neighbour_distance"):
            assert np.array_equal(getattr(out[0], field), getattr(other, field)), field
    # labels made by JFA after a row sweep on the same grid: the sweep's run lists (of other positions) are
    # not used; the result is a fresh grid's
    moved = np.clip(p + rng.normal(0.0, 0.5, p.shape), 0.0, 150.0)
    fresh = kltaichi.VoronoiGrid((0.0, 150.0, 0.0, 150.0), 400, labelling="jfa").integrate(
        moved, mean, cov, rate, cov_rate, method="jfa-full")
    grid = kltaichi.VoronoiGrid((0.0, 150.0, 0.0, 150.0), 400, labelling="brute")
    grid.integrate(p, mean, cov, rate, cov_rate)
    after = grid.integrate(moved, mean, cov, rate, cov_rate, method="jfa-full")
    assert np.array_equal(after.labels, fresh.labels)
    for field in ("mass", "first_moment", "coverage", "coverage_rate"):
        np.testing.assert_allclose(getattr(after, field), getattr(fresh, field), rtol=1e-12, atol=1e-300,
                                   err_msg=field)
