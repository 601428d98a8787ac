"""Obstacles in the engine, the scenario and the run (docs/model.md §8): integrals over V_i ∩ Ω_free against
the exact polygons and against an independent fine grid, the masses summing to the target's mass in Ω_free,
agents never inside an obstacle, and one-line refusals of bad scenarios."""

import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

import kltaichi
from kltaichi.obstacles import Obstacles, disc, polygon
from kltaichi.objectives import evaluate
from kltaichi.reference import image_breaks, polygon_integrals, reference_labels
from kltaichi.scenario import ScenarioError, dumps_toml, load_scenario, scenario_from_dict
from kltaichi.targets import GaussianPose, LinearSchedule, MixtureTarget, StaticTarget, covariance

from test_general_targets import image, mixture
from test_scenario import run_cli

EXTENT = (0.0, 150.0, 0.0, 150.0)
SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
RECT = [(60, 60), (90, 60), (90, 70), (60, 70)]
TRIANGLE = [(100, 20), (130, 30), (110, 50)]
ELL = [(20, 20), (45, 20), (45, 28), (28, 28), (28, 45), (20, 45)]  # non-convex
DISC = ((50, 100), 8.3)
SHAPES = [polygon(RECT), disc(*DISC), polygon(TRIANGLE), polygon(ELL),
          polygon([(140, 140), (160, 140), (160, 160), (140, 160)])]  # reaching past Ω's corner
MEAN, COV = np.array([75.0, 70.0]), np.array([[900.0, 100.0], [100.0, 700.0]])


@pytest.fixture(scope="module")
def obstacles():
    return Obstacles(SHAPES, 0.25)


@pytest.fixture(scope="module")
def grid(obstacles):
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))
    return kltaichi.VoronoiGrid(EXTENT, 600, obstacles=obstacles)


@pytest.fixture(scope="module")
def agents(obstacles):
    p = np.random.default_rng(1).uniform(5, 145, (90, 2))
    return p[~obstacles.contains(p)]


def _errors(cells, ref, floor=1e-7):
    ok = ref["mass"] > floor
    mass = np.abs(cells.mass - ref["mass"])[ok] / ref["mass"][ok]
    centroid = np.linalg.norm(cells.centroid - ref["centroid"], axis=1)[ok]
    coverage = np.abs(cells.coverage - ref["coverage"])[ok] / ref["coverage"][ok]
    return mass, centroid, coverage


@pytest.mark.engine
def test_gaussian_cells_minus_obstacles_against_the_exact_polygons(grid, obstacles, agents):
    """V_i ∩ Ω_free (rectangle, disc, triangle, an L, one past Ω's corner) against the exact polygons less their
    convex obstacle pieces: the sub-pixel rule clips the cut pixels by the obstacle edges, so the error is the
    rule's own (1e-9), and the masses add up to the target's mass in Ω_free."""
    cells = grid.integrate(agents, MEAN, COV, with_labels=False)
    ref = polygon_integrals(agents, EXTENT, MEAN, COV, obstacles=obstacles, max_diameter=2.0)
    mass, centroid, coverage = _errors(cells, ref)
    assert mass.max() < 1e-9 and centroid.max() < 1e-8 and coverage.max() < 1e-8
    assert cells.mass.sum() == pytest.approx(ref["mass"].sum(), rel=1e-11)
    free = polygon_integrals(agents, EXTENT, MEAN, COV, max_diameter=2.0)["mass"].sum()
    assert cells.mass.sum() < free - 0.05  # the obstacles hold a good share of the target


@pytest.mark.engine
@pytest.mark.parametrize("kind", ["mixture", "image"])
def test_mixture_and_image_with_obstacles_against_the_exact_polygons(grid, obstacles, agents, kind):
    target, t = (mixture(), 30.0) if kind == "mixture" else (image(), 20.0)
    cells = grid.integrate(agents, density=target.density(t), with_labels=False)
    # the image's reference cuts the cells at its texel-centre lines, where it has kinks: exact there too
    ref = polygon_integrals(agents, EXTENT, density=lambda X, Y: target.evaluate(X, Y, t), obstacles=obstacles,
                            max_diameter=1.5 if kind == "mixture" else 50.0,
                            breaks=None if kind == "mixture" else image_breaks(target))
    mass, centroid, coverage = _errors(cells, ref, floor=1e-9)
    if kind == "mixture":
        assert mass.max() < 1e-6 and coverage.max() < 1e-6 and centroid.max() < 1e-5
    else:  # mass and first moment exact; H_i keeps the rule's fourth-order term
        assert mass.max() < 1e-11 and coverage.max() < 3e-6 and centroid.max() < 1e-5
    assert cells.mass.sum() == pytest.approx(ref["mass"].sum(), rel=1e-10)


def _fine_grid(agents, resolution, field):
    """An independent reference: k-d tree labels of a fine grid, obstacle masks by matplotlib's
    point-in-polygon and the circle's own test, midpoint sums (error O(h) per boundary pixel)."""
    labels, _ = reference_labels(agents, EXTENT, resolution)
    h = 150.0 / resolution
    x = (np.arange(resolution) + 0.5) * h
    X, Y = np.meshgrid(x, x)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    blocked = np.zeros(len(pts), bool)
    for v in (RECT, TRIANGLE, ELL, [(140, 140), (160, 140), (160, 160), (140, 160)]):
        blocked |= MplPath(np.array(v, float)).contains_points(pts)
    blocked |= np.hypot(pts[:, 0] - DISC[0][0], pts[:, 1] - DISC[0][1]) < DISC[1]
    phi = field(X, Y)[0].ravel() * h * h * ~blocked
    n = len(agents)
    mass = np.bincount(labels.ravel(), phi, n)
    mx = np.bincount(labels.ravel(), phi * pts[:, 0], n)
    my = np.bincount(labels.ravel(), phi * pts[:, 1], n)
    return mass, np.column_stack([mx, my]) / np.maximum(mass, 1e-300)[:, None]


@pytest.mark.engine
def test_obstacles_against_an_independent_fine_grid(grid, agents):
    """Against the fine-grid reference at 2400² (h = 1/16): agreement to that reference's own error, which is
    measured from its change between 1200² and 2400²."""
    field = lambda X, Y: mixture().evaluate(X, Y, 30.0)  # noqa: E731
    cells = grid.integrate(agents, density=mixture().density(30.0), with_labels=False)
    coarse, _ = _fine_grid(agents, 1200, field)
    fine, centroid = _fine_grid(agents, 2400, field)
    ok = fine > 1e-7
    own = np.abs(coarse - fine)[ok] / fine[ok]  # ~ the reference's error at 1200², about twice that at 2400²
    err = np.abs(cells.mass - fine)[ok] / fine[ok]
    assert np.median(err) < np.median(own) and err.max() < own.max()
    assert np.linalg.norm(cells.centroid - centroid, axis=1)[ok].max() < 0.02
    # the engine integrates the disc's inscribed polygon (sagitta 0.01 h: 0.09 less area here), the fine grid the
    # true circle; with the fine grid's own error that leaves ~4e-5 of the total
    assert cells.mass.sum() == pytest.approx(fine.sum(), rel=1e-4)


@pytest.mark.engine
def test_midpoint_rule_weights_pixels_by_their_free_fraction(grid, agents):
    cells = grid.integrate(agents, MEAN, COV, quadrature="midpoint")
    xs, ys = grid.pixel_centres()
    X, Y = np.meshgrid(xs, ys)
    from kltaichi.reference import gaussian_and_rate

    phi = gaussian_and_rate(X, Y, MEAN, COV)[0] * grid.h ** 2 * grid.free_fraction
    np.testing.assert_allclose(cells.mass, np.bincount(cells.labels.ravel(), phi.ravel(), len(agents)), rtol=1e-11,
                               atol=1e-17)
    assert np.all((grid.free_fraction >= 0) & (grid.free_fraction <= 1))


@pytest.mark.engine
@pytest.mark.parametrize("sides,radius", [(200, 0.1), (2000, 2.0)])
def test_many_vertices_in_one_pixel(sides, radius):
    """A finely sampled outline puts many edges in one pixel: its convex piece is split (at most 12 vertices
    each) so that the kernels' clipping buffer always holds the result."""
    theta = 2 * np.pi * np.arange(sides) / sides
    ring = np.column_stack([75.125 + radius * np.cos(theta), 70.125 + radius * np.sin(theta)])
    obs = Obstacles([polygon(ring)], 0.25)
    g = kltaichi.VoronoiGrid(EXTENT, 600, obstacles=obs)
    p = np.array([[70.0, 70.0], [80.0, 72.0], [75.0, 80.0], [60.0, 60.0], [90.0, 90.0]])
    cells = g.integrate(p, MEAN, COV, with_labels=False)
    ref = polygon_integrals(p, EXTENT, MEAN, COV, obstacles=obs, max_diameter=2.0)
    np.testing.assert_allclose(cells.mass, ref["mass"], rtol=1e-9)
    free = polygon_integrals(p, EXTENT, MEAN, COV, max_diameter=2.0)["mass"].sum()
    assert free - cells.mass.sum() == pytest.approx(free - ref["mass"].sum(), rel=1e-6)


@pytest.mark.engine
def test_pixel_aligned_obstacle_edges_and_agents_on_an_edge():
    """Obstacle edges on pixel edges and through pixel centres, and an agent on an obstacle's face."""
    shapes = [polygon([(50, 50), (75, 50), (75, 75), (50, 75)]), polygon([(100.125, 20.125), (120.125, 20.125),
                                                                          (120.125, 40.125), (100.125, 40.125)])]
    obs = Obstacles(shapes, 0.25)
    g = kltaichi.VoronoiGrid(EXTENT, 600, obstacles=obs)
    p = np.array([[40.0, 40.0], [62.5, 75.0], [110, 60], [90, 30], [130, 130], [20, 120]])
    cells = g.integrate(p, MEAN, COV, with_labels=False)
    ref = polygon_integrals(p, EXTENT, MEAN, COV, obstacles=obs, max_diameter=2.0)
    np.testing.assert_allclose(cells.mass, ref["mass"], rtol=1e-9)


@pytest.mark.engine
def test_dJ_dp_with_obstacles_matches_finite_difference(grid):
    """The cells are V_i ∩ Ω_free; the obstacles do not move, so ∂H/∂p_i = −2m_i(c_i − p_i) still holds."""
    target = LinearSchedule(GaussianPose((60, 70), 14, 12, 0.2), GaussianPose((80, 70), 16, 12, 0.0), 100.0).at(30.0)
    p = np.array([[55.0, 55.0], [70, 58], [85, 75], [62, 80], [50, 68], [95, 62], [75, 90], [58, 95]])

    def J(q):
        return evaluate(q, grid.integrate(q, target.mean, target.cov, target.mean_rate, target.cov_rate,
                                          with_labels=False), target, 10.0, 2e4)

    obj, eps = J(p), 1e-4
    for i in range(len(p)):
        for k in (0, 1):
            e = np.zeros_like(p)
            e[i, k] = eps
            fd = (J(p + e).J - J(p - e).J) / (2 * eps)
            assert obj.gradient[i, k] == pytest.approx(fd, rel=2e-4, abs=1e-6 * np.abs(obj.gradient).max())


# ------------------------------------------------------------------------------------------ scenarios and runs
def _warehouse(**changes):
    with open(SCENARIOS / "warehouse_obstacles.toml", "rb") as f:
        d = tomllib.load(f)
    d["time"]["t_end"] = 8.0
    d["workspace"]["resolution"] = 300
    for key, value in changes.items():
        d[key] = value
    return d


@pytest.mark.engine
def test_no_agent_is_ever_inside_an_obstacle(tmp_path):
    """Every recorded step of a warehouse run: no agent strictly inside a shelf (checked with matplotlib),
    and agents that a step took into one were put back and counted."""
    d = _warehouse()
    d["law"]["u_max"] = 40.0  # fast agents: some Euler steps land inside a shelf
    d["law"]["gain"] = 20.0
    tr = kltaichi.simulate(scenario_from_dict(d))
    shelves = [MplPath(np.array(o["polygon"], float)) for o in d["obstacles"]]
    for k in range(len(tr.positions)):
        for shelf in shelves:
            assert not np.any(shelf.contains_points(tr.positions[k], radius=-1e-9))
    assert int(np.sum(tr.obstacle_pushes)) > 0 and int(np.max(tr.inside_obstacle)) == 0
    assert tr.summary()["obstacle_pushes"] == int(np.sum(tr.obstacle_pushes))


def test_random_placement_avoids_obstacles():
    d = _warehouse()
    d["agents"]["region"] = [10.0, 140.0, 30.0, 110.0]  # over the shelves
    s = scenario_from_dict(d)
    assert not np.any(s.free_space().contains(s.initial_positions()))


BAD = [
    ("agent inside", {"agents": {"positions": [[70.0, 38.0], [5.0, 5.0], [140.0, 5.0]]}},
     "agents.positions[0]: [70.0, 38.0] lies inside an obstacle"),
    ("self-intersecting", {"obstacles": [{"polygon": [[10, 50], [30, 60], [30, 50], [10, 60]]}]},
     "obstacles[0]:"),
    ("overlap", {"obstacles": [{"polygon": [[10, 50], [30, 50], [30, 60], [10, 60]]},
                               {"disc": {"centre": [30, 55], "radius": 3}}]}, "obstacles[0] and obstacles[1] overlap"),
    ("covering the target", {"obstacles": [{"polygon": [[0, 40], [150, 40], [150, 150], [0, 150]]}],
                             "target": {"kind": "static", "start": {"mean": [75, 100], "sigma_x": 10, "sigma_y": 10}}},
     "obstacles: they cover the whole target"),
    ("neither shape", {"obstacles": [{"centre": [3, 4]}]}, "obstacles[0]: give either polygon"),
    ("disc radius", {"obstacles": [{"disc": {"centre": [3, 4], "radius": -1}}]}, "obstacles[0].disc.radius"),
]


@pytest.mark.parametrize("what,changes,message", BAD, ids=[b[0] for b in BAD])
def test_bad_obstacles_are_refused_in_one_line(what, changes, message):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(_warehouse(**changes))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_cli_refuses_an_agent_inside_an_obstacle(tmp_path):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(dumps_toml(_warehouse(agents={"positions": [[70.0, 38.0], [5.0, 5.0], [140.0, 5.0]]})))
    res = run_cli("run", scenario, "--out", tmp_path / "out", "--no-video")
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr
    assert "lies inside an obstacle" in lines[0] and not (tmp_path / "out").exists()


def test_bad_target_kinds_are_refused_in_one_line(tmp_path):
    d = _warehouse()
    d["target"]["components"][0]["weight"] = 0.0
    with pytest.raises(ScenarioError, match=r"^target.components\[0\].weight: must be > 0"):
        scenario_from_dict(d)
    d = _warehouse()
    d["target"] = {"kind": "image", "file": "missing.png"}
    with pytest.raises(ScenarioError, match=r"^target.file: .*missing.png' does not exist"):
        scenario_from_dict(d, base=tmp_path)
    np.save(tmp_path / "neg.npy", -np.ones((4, 4)))
    d["target"] = {"kind": "image", "file": "neg.npy"}
    with pytest.raises(ScenarioError, match="negative or non-finite"):
        scenario_from_dict(d, base=tmp_path)


def test_scenarios_round_trip_through_toml():
    """The resolved scenario (as a run writes it) loads back to the same scenario, for every new kind."""
    for name in ("mixture_3", "image_density", "warehouse_obstacles", "thesis_5_2_2_tunnel_walls"):
        s = load_scenario(SCENARIOS / f"{name}.toml")
        from kltaichi.scenario import scenario_to_dict

        assert scenario_from_dict(scenario_to_dict(s), name=name) == s


def test_tunnel_walls_leave_no_free_space_beside_the_tunnel():
    """Beside the tunnel, in the box [0, 120] × [60, 150] from its mouth (y = 60) to its exit (x = 120), the
    free space is the tunnel itself: every other point is inside a wall or the pocket obstacle, so no cell
    reaches past a wall there (on a 1200² sample of points). The free space before the mouth and past the
    exit stays: cells are Euclidean (docs/model.md §8), so once every agent is in the tunnel, those areas
    belong to the agents nearest them, through the walls."""
    s = load_scenario(SCENARIOS / "thesis_5_2_2_tunnel_walls.toml")
    corridor = s.geometry.corridor()
    x = (np.arange(1200) + 0.5) * 150 / 1200
    X, Y = np.meshgrid(x, x)
    q = np.column_stack([X.ravel(), Y.ravel()])
    beside = (q[:, 0] <= 120) & (q[:, 1] >= 60)
    free = ~s.free_space().contains(q)
    _, offset = corridor.project(q)
    assert np.all(np.abs(offset[beside & free]) <= corridor.width / 2 + 1e-6)
    assert free[beside].mean() > 0.1  # the tunnel itself is free
