"""Confidence ellipses, the corridor geometry, the path schedule and the tunnel scenario (thesis 5.2.2)."""

import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

import kltaichi
from kltaichi.geometry import (THESIS_TUNNEL, Corridor, PathSchedule, confidence_scale, ellipse_to_gaussian,
                               gaussian_to_ellipse, smoothstep)
from kltaichi.render import ellipse_points
from kltaichi.scenario import ScenarioError, load_scenario, scenario_from_dict
from kltaichi.simulate import simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="module")
def tunnel():
    return Corridor.from_points(THESIS_TUNNEL["start"], THESIS_TUNNEL["pieces"], THESIS_TUNNEL["width"])


# ---------------------------------------------------------------------------------------------- ellipses
@pytest.mark.parametrize("c", [0.5, 0.95, 0.99])
def test_ellipse_design_round_trip(c):
    """(centre, semi-axes, angle) → (μ, Σ) → back (4.4–4.6, 5.1–5.3); the ellipse's points lie on the c-contour."""
    centre, axes, angle = (30.0, 40.0), (12.0, 4.0), 0.7
    mean, cov = ellipse_to_gaussian(centre, axes, angle, c)
    back_centre, back_axes, back_angle = gaussian_to_ellipse(mean, cov, c)
    np.testing.assert_allclose(back_centre, centre)
    np.testing.assert_allclose(back_axes, axes, rtol=1e-12)
    assert back_angle == pytest.approx(angle, abs=1e-12)
    tip = np.array(centre) + axes[0] * np.array([math.cos(angle), math.sin(angle)])
    m2 = (tip - mean) @ np.linalg.inv(cov) @ (tip - mean)
    assert m2 == pytest.approx(-2 * math.log(1 - c), rel=1e-12)
    assert confidence_scale(0.95) == pytest.approx(math.sqrt(5.991464547107979), rel=1e-12)


# ---------------------------------------------------------------------------------------------- corridor
def test_tunnel_centreline(tunnel):
    """Length 30 + 20π + 40; points and tangents at the joints and the arc's middle."""
    assert tunnel.length == pytest.approx(70.0 + 20.0 * math.pi)
    s = np.array([0.0, 30.0, 30.0 + 10.0 * math.pi, 30.0 + 20.0 * math.pi, tunnel.length])
    p, t, kappa = tunnel.centreline(s)
    r = 40.0 / math.sqrt(2.0)
    np.testing.assert_allclose(p, [[40, 60], [40, 90], [80 - r, 90 + r], [80, 130], [120, 130]], atol=1e-9)
    np.testing.assert_allclose(t[[0, 2, 4]], [[0, 1], [math.sqrt(0.5), math.sqrt(0.5)], [1, 0]], atol=1e-9)
    assert kappa[2] == pytest.approx(-1.0 / 40.0)  # a clockwise turn
    # beyond the ends the centre-line goes straight on
    p, t, _ = tunnel.centreline(np.array([-10.0, tunnel.length + 5.0]))
    np.testing.assert_allclose(p, [[40, 50], [125, 130]], atol=1e-9)


@pytest.mark.parametrize("point,inside,clearance", [
    ((40, 75), True, 10.0),       # on the first straight's centre-line
    ((33, 75), True, 3.0),        # 7 left of it
    ((51, 75), False, -1.0),      # 1 beyond the right wall
    ((80, 125), True, 5.0),       # in the arc: radius 35 from (80, 90)
    ((80, 141), False, -1.0),     # beyond the arc's outer wall (radius 51)
    ((80 - 45 / math.sqrt(2), 90 + 45 / math.sqrt(2)), True, 5.0),  # arc middle, radius 45
    ((100, 138), True, 2.0),      # last straight, 8 above its centre-line
    ((40, 50), False, 10.0),      # before the mouth: on the continued centre-line, not in the tunnel
    ((130, 130), False, 10.0),    # after the exit
])
def test_inside_and_wall_distance(tunnel, point, inside, clearance):
    q = np.array(point, float)
    assert bool(tunnel.inside(q)) is inside
    assert float(tunnel.wall_distance(q)) == pytest.approx(clearance, abs=1e-9)


def test_arc_direction_follows_the_incoming_tangent():
    ccw = Corridor.from_points([0, 0], [{"kind": "line", "to": [10, 0]},
                                        {"kind": "arc", "centre": [10, 5], "to": [15, 5]}], 2.0)
    _, t, kappa = ccw.centreline(np.array([10.0 + 2.5 * math.pi, 10.0 + 1.25 * math.pi]))
    np.testing.assert_allclose(t[0], [0.0, 1.0], atol=1e-12)  # a left turn from +x to +y
    assert kappa[1] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="equidistant"):
        Corridor.from_points([0, 0], [{"kind": "arc", "centre": [1, 0], "to": [5, 0]}], 1.0)


# ---------------------------------------------------------------------------------------------- schedule
@pytest.fixture(scope="module")
def schedule(tunnel):
    return PathSchedule(tunnel, (18.0, 6.0), 0.95, s_start=-25.0, s_end=112.0, t_start=90.0, duration=150.0)


def test_time_law_is_smooth():
    u = np.linspace(0, 1, 101)
    sig, dsig = smoothstep(u)
    assert sig[0] == 0 and sig[-1] == 1 and dsig[0] == 0 and dsig[-1] == 0
    eps = 1e-6
    np.testing.assert_allclose(dsig[1:-1], (smoothstep(u[1:-1] + eps)[0] - smoothstep(u[1:-1] - eps)[0]) / (2 * eps),
                               rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("t", [95.0, 130.0, 150.0, 165.0, 200.0, 235.0])
def test_path_rates_match_finite_differences(schedule, t):
    """μ̇_d and Σ̇_d of the path schedule (from the time law and the geometry) against central differences,
    on the straights and in the arc."""
    eps = 1e-4
    now, plus, minus = schedule.at(t), schedule.at(t + eps), schedule.at(t - eps)
    np.testing.assert_allclose(now.mean_rate, (plus.mean - minus.mean) / (2 * eps), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(now.cov_rate, (plus.cov - minus.cov) / (2 * eps), rtol=1e-5, atol=1e-8)


def test_path_target_is_the_designed_ellipse(schedule):
    """At any t the target's 95% ellipse has the designed semi-axes, its major axis along the tangent."""
    tg = schedule.at(170.0)
    s, _ = schedule.arc_length(170.0)
    p, tangent, _ = schedule.corridor.centreline(np.array([s]))
    centre, axes, angle = gaussian_to_ellipse(tg.mean, tg.cov, 0.95)
    np.testing.assert_allclose(centre, p[0])
    np.testing.assert_allclose(axes, (18.0, 6.0), rtol=1e-12)
    assert abs(math.sin(angle - math.atan2(tangent[0][1], tangent[0][0]))) < 1e-12
    assert schedule.at(0.0).mean_rate.tolist() == [0.0, 0.0]  # waiting before the mouth


def test_ellipse_inside_check(schedule, tunnel):
    schedule.check_inside()  # the shipped design fits
    pts = ellipse_points(schedule.at(170.0).mean, schedule.at(170.0).cov)
    assert tunnel.wall_distance(pts).min() > 0
    too_wide = PathSchedule(tunnel, (18.0, 11.0), 0.95, -25.0, 112.0, 90.0, 150.0)
    with pytest.raises(ValueError, match=r"crosses a wall at arc length s = -25.00"):
        too_wide.check_inside()
    too_long = PathSchedule(tunnel, (34.0, 4.0), 0.95, -25.0, 112.0, 90.0, 150.0)
    with pytest.raises(ValueError, match=r"crosses a wall at arc length s = (2[0-9]|3[0-9])\."):
        too_long.check_inside()  # fails where the ellipse first reaches the arc's outer wall


def test_scenario_rejects_a_too_wide_design():
    with open(SCENARIOS / "thesis_5_2_2_tunnel.toml", "rb") as f:
        d = tomllib.load(f)
    d["target"]["semi_axes"] = [18.0, 12.0]
    with pytest.raises(ScenarioError, match=r"target.semi_axes: .*crosses a wall at arc length s = "):
        scenario_from_dict(d)
    del d["geometry"]
    with pytest.raises(ScenarioError, match=r"add a \[geometry\] section"):
        scenario_from_dict(d)


# ---------------------------------------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def tunnel_run():
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))
    return simulate(load_scenario(SCENARIOS / "thesis_5_2_2_tunnel.toml").with_overrides(resolution=150))


@pytest.mark.engine  # a full run: too long to repeat per mutant (tests/test_host.py checks a short one)
def test_tunnel_run(tunnel_run):
    """Once the target's centre is 20 units into the tunnel no agent is outside the walls for the rest of the
    run; D stays small during the slide; the agents end at the stationary points of the final target."""
    tr = tunnel_run
    sched = tr.scenario.schedule()
    s = np.array([sched.arc_length(t)[0] for t in tr.t])
    into = np.flatnonzero(s >= 20.0)[0]
    assert tr.outside_count[0] == 8  # they start below the mouth
    assert tr.outside_count[into:].max() == 0
    assert tr.wall_distance[into:].min() > 1.0
    slide = (tr.t >= sched.t_start) & (tr.t <= sched.t_start + sched.duration)
    assert tr.D[slide].max() < 0.25 < 0.02 * tr.D[0]
    assert tr.dist_ct[-1].mean() < 0.1
    assert tr.in_target_ellipse[into:].all()
    summary = tr.summary()
    assert summary["final_outside_count"] == 0 and summary["min_wall_clearance"] < 0  # negative: outside at start


# ---------------------------------------------------------------------------------------------- written out
def _dense_centreline():
    """The thesis tunnel's centre-line sampled every ~0.005 units, with arc length and unit tangent, written
    out here: up from (40, 60) to (40, 90), a quarter circle around (80, 90) to (80, 130), right to (120, 130)."""
    u = np.linspace(0.0, 1.0, 6001)
    line1 = np.column_stack([np.full_like(u, 40.0), 60.0 + 30.0 * u])
    a = np.pi - u * np.pi / 2
    arc = np.column_stack([80.0 + 40.0 * np.cos(a), 90.0 + 40.0 * np.sin(a)])
    line2 = np.column_stack([80.0 + 40.0 * u, np.full_like(u, 130.0)])
    pts = np.vstack([line1, arc, line2])
    tangents = np.vstack([np.tile([0.0, 1.0], (len(u), 1)), np.column_stack([np.sin(a), -np.cos(a)]),
                          np.tile([1.0, 0.0], (len(u), 1))])
    s = np.concatenate([30.0 * u, 30.0 + 20.0 * np.pi * u, 30.0 + 20.0 * np.pi + 40.0 * u])
    return pts, tangents, s


def test_projection_against_a_dense_centreline(tunnel):
    """Arc length, signed offset (left of travel > 0) and wall distance of points near the tunnel, against the
    nearest point of a densely sampled centre-line."""
    pts, tangents, s_ref = _dense_centreline()
    rng = np.random.default_rng(0)
    radius, theta = rng.uniform(32, 48, 40), rng.uniform(np.pi / 2 + 0.05, np.pi - 0.05, 40)
    q = np.vstack([rng.uniform([30, 60], [50, 90], (40, 2)),  # beside the first line
                   np.column_stack([80.0 + radius * np.cos(theta), 90.0 + radius * np.sin(theta)]),  # the bend
                   rng.uniform([82, 121], [118, 139], (40, 2))])  # beside the last line
    d = np.linalg.norm(q[:, None] - pts[None], axis=-1)
    k = d.argmin(axis=1)
    normal = np.column_stack([-tangents[k, 1], tangents[k, 0]])
    offset = np.einsum("ij,ij->i", q - pts[k], normal)
    s, off = tunnel.project(q)
    np.testing.assert_allclose(s, s_ref[k], atol=0.02)
    np.testing.assert_allclose(off, offset, atol=1e-3)
    clearance, inside = tunnel.clearance(q)
    np.testing.assert_allclose(clearance, 10.0 - np.abs(offset), atol=1e-3)
    assert np.array_equal(inside, np.abs(offset) < 10.0)
    np.testing.assert_allclose(tunnel.wall_distance(q), clearance)
    assert np.array_equal(tunnel.inside(q), inside)


def test_centreline_points_tangents_and_curvature(tunnel):
    pts, tangents, s_ref = _dense_centreline()
    pick = np.arange(0, len(s_ref), 997)
    p, t, kappa = tunnel.centreline(s_ref[pick])
    np.testing.assert_allclose(p, pts[pick], atol=1e-9)
    np.testing.assert_allclose(t, tangents[pick], atol=1e-9)
    on_arc = (s_ref[pick] > 30.0 + 1e-9) & (s_ref[pick] < 30.0 + 20.0 * np.pi - 1e-9)
    np.testing.assert_allclose(np.abs(kappa[on_arc]), 1.0 / 40.0)
    assert np.all(kappa[s_ref[pick] < 30.0 - 1e-9] == 0.0)
    # the clockwise quarter turn has negative curvature (the centre is to the right of travel)
    assert np.all(kappa[on_arc] < 0)


def test_walls_are_the_centreline_offset_by_half_the_width(tunnel):
    left, right = tunnel.walls(samples_per_unit=4.0)
    assert len(left) == len(right) == int(tunnel.length * 4.0)
    pts, _, _ = _dense_centreline()
    for wall in (left, right):
        d = np.linalg.norm(wall[:, None] - pts[None], axis=-1).min(axis=1)
        np.testing.assert_allclose(d, 10.0, atol=1e-3)
    _, off_left = tunnel.project(left)
    _, off_right = tunnel.project(right)
    np.testing.assert_allclose(off_left, 10.0, atol=1e-9)
    np.testing.assert_allclose(off_right, -10.0, atol=1e-9)
    np.testing.assert_allclose(left[0], [30.0, 60.0])  # left of travel going up is −x
    np.testing.assert_allclose(right[-1], [120.0, 120.0], atol=1e-9)
    assert len(tunnel.walls()[0]) == int(tunnel.length * 2.0)


@pytest.mark.parametrize("pieces, message", [
    ([{"kind": "line", "to": [40.0, 60.0]}], "piece 0: a line of zero length"),
    ([{"kind": "arc", "centre": [40.0, 60.0], "to": [50.0, 60.0]}], "piece 0: the arc's centre is its start point"),
    ([{"kind": "arc", "centre": [50.0, 60.0], "to": [50.0, 75.0]}], "piece 0: the arc's start and end are not equidistant"),
    ([{"kind": "line", "to": [40.0, 70.0]}, {"kind": "spiral", "to": [1.0, 1.0]}],
     "piece 1: kind must be 'line' or 'arc', got 'spiral'"),
])
def test_corridor_pieces_are_checked(pieces, message):
    with pytest.raises(ValueError) as exc:
        Corridor.from_points([40.0, 60.0], pieces, 10.0)
    assert message in str(exc.value)


def test_arc_equidistance_tolerance():
    """Start and end radii may differ by rounding (1e-9 relative), not more."""
    ok = Corridor.from_points([40.0, 60.0], [{"kind": "arc", "centre": [50.0, 60.0], "to": [60.0, 60.0 + 1e-9]}], 4.0)
    assert ok.length == pytest.approx(10.0 * math.pi, rel=1e-6)
    with pytest.raises(ValueError, match="not equidistant"):
        Corridor.from_points([40.0, 60.0], [{"kind": "arc", "centre": [50.0, 60.0], "to": [60.0, 60.0 + 1e-3]}], 4.0)
    with pytest.raises(ValueError, match="width must be > 0"):
        Corridor.from_points([40.0, 60.0], [{"kind": "line", "to": [40.0, 70.0]}], 0.0)


def test_a_first_arc_takes_the_shorter_way_and_later_arcs_follow_the_tangent():
    """Without an incoming tangent an arc sweeps the shorter way; after a line it continues smoothly."""
    quarter = Corridor.from_points([50.0, 40.0], [{"kind": "arc", "centre": [50.0, 50.0], "to": [60.0, 50.0]}], 4.0)
    assert quarter.length == pytest.approx(5.0 * math.pi)  # a quarter of radius 10, counter-clockwise
    p, t, kappa = quarter.centreline(np.array([0.0, 5.0 * math.pi]))
    np.testing.assert_allclose(t[0], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(t[1], [0.0, 1.0], atol=1e-12)
    assert kappa[0] == pytest.approx(0.1)
    # after a line going +x, the same end point needs three quarters clockwise? no: the tangent (1, 0) at
    # (50, 40) with the centre above is counter-clockwise: a quarter again; going −x it is three quarters
    back = Corridor.from_points([60.0, 40.0], [{"kind": "line", "to": [50.0, 40.0]},
                                               {"kind": "arc", "centre": [50.0, 50.0], "to": [60.0, 50.0]}], 4.0)
    assert back.length == pytest.approx(10.0 + 15.0 * math.pi)
    _, t, kappa = back.centreline(np.array([10.0 + 1e-6]))
    np.testing.assert_allclose(t[0], [-1.0, 0.0], atol=1e-6)
    assert kappa[0] == pytest.approx(-0.1)
    ints = Corridor.from_points([60, 40], [{"kind": "line", "to": [50, 40]},
                                           {"kind": "arc", "centre": [50, 50], "to": [60, 50]}], 4)
    q = np.array([[47.3, 51.9], [61.0, 44.0]])
    np.testing.assert_allclose(np.stack(ints.project(q)), np.stack(back.project(q)))


def test_ellipse_points_lie_on_the_contour_evenly():
    mean, cov = np.array([3.0, -2.0]), np.array([[9.0, 2.0], [2.0, 4.0]])
    for c, count in ((0.95, 720), (0.5, 37)):
        pts = ellipse_points(mean, cov, c, count)
        assert pts.shape == (count, 2)
        e = pts - mean
        m2 = np.einsum("ni,ij,nj->n", e, np.linalg.inv(cov), e)
        np.testing.assert_allclose(m2, -2 * math.log(1 - c), rtol=1e-12)
        assert not np.allclose(pts[0], pts[-1])  # no repeated end point
        # evenly spaced in the whitened angle
        w = e @ np.linalg.cholesky(np.linalg.inv(cov))
        ang = np.unwrap(np.arctan2(w[:, 1], w[:, 0]))
        np.testing.assert_allclose(np.abs(np.diff(ang)), 2 * math.pi / count, rtol=1e-9)
    default = ellipse_points(mean, cov)
    assert default.shape == (720, 2)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", default - mean, np.linalg.inv(cov), default - mean),
                               -2 * math.log(0.05), rtol=1e-12)


@pytest.mark.parametrize("angle", [0.3, -1.2, math.pi / 2, -math.pi / 2 + 1e-3, 1.5])
def test_gaussian_to_ellipse_values(angle):
    """Known semi-axes and angle back from Σ = R diag(s²) Rᵀ, angle in (−π/2, π/2]."""
    k = math.sqrt(-2 * math.log(0.05))
    r = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov = r @ np.diag([(12.0 / k) ** 2, (5.0 / k) ** 2]) @ r.T
    centre, (a, b), got = gaussian_to_ellipse([1, 2], cov)
    np.testing.assert_array_equal(centre, [1.0, 2.0])
    assert centre.dtype == np.float64
    assert (a, b) == pytest.approx((12.0, 5.0), rel=1e-10)
    expected = angle if -math.pi / 2 < angle <= math.pi / 2 else angle - math.pi
    assert got == pytest.approx(expected, abs=1e-9)
    assert -math.pi / 2 < got <= math.pi / 2
    c2, (a2, b2), _ = gaussian_to_ellipse([0, 0], cov, 0.5)
    k2 = math.sqrt(-2 * math.log(0.5))
    assert (a2, b2) == pytest.approx((12.0 / k * k2, 5.0 / k * k2), rel=1e-10)
    m, s = ellipse_to_gaussian([1, 2], (12.0, 5.0), angle)
    np.testing.assert_allclose(s, cov, rtol=1e-12, atol=1e-12)
    assert m.dtype == np.float64


def test_check_inside_margin_and_the_crossing_it_names(tunnel):
    """A design with clearance c passes with the default margin 0 and is refused with a margin above c;
    the message names the first arc length where it crosses, which lies at the end of the slide."""
    fits = PathSchedule(tunnel, (18.0, 6.0), 0.95, -25.0, 112.0, 90.0, 150.0)
    fits.check_inside()
    with pytest.raises(ValueError, match="crosses a wall"):
        fits.check_inside(margin=5.0)
    long = PathSchedule(tunnel, (34.0, 4.0), 0.95, -25.0, 112.0, 90.0, 150.0)  # too long for the bend
    with pytest.raises(ValueError) as exc:
        long.check_inside()
    s_named = float(str(exc.value).split("s = ")[1].split(" ")[0])
    assert -25.0 < s_named < 112.0
    # it is the first crossing: the slide up to just before it fits, and one just past it does not
    PathSchedule(tunnel, (34.0, 4.0), 0.95, -25.0, s_named - 0.5, 90.0, 150.0).check_inside()
    with pytest.raises(ValueError):
        PathSchedule(tunnel, (34.0, 4.0), 0.95, s_named - 0.5, s_named + 0.5, 90.0, 150.0).check_inside()


def test_arc_projection_beyond_its_ends():
    """Points outside an arc's angular range project to the nearer end (by angle), inside it to their angle."""
    from kltaichi.geometry import Arc

    arc = Arc((0.0, 0.0), 10.0, 0.0, math.pi / 2)  # counter-clockwise quarter from +x to +y
    for phi, s_expected in ((0.3, 3.0), (1.2, 12.0), (-0.4, 0.0), (math.pi / 2 + 0.4, 5 * math.pi),
                            (math.pi + 0.7, 5 * math.pi), (-math.pi / 2 - 0.2, 0.0),
                            (math.pi / 4 + math.pi - 0.01, 5 * math.pi), (math.pi / 4 + math.pi + 0.01, 0.0)):
        q = 12.0 * np.array([[math.cos(phi), math.sin(phi)]])
        s, off = arc.project(q)
        assert s[0] == pytest.approx(s_expected, abs=1e-9), phi
        assert off[0] == pytest.approx(-2.0)  # outside the circle is right of a counter-clockwise travel
    cw = Arc((0.0, 0.0), 10.0, math.pi / 2, -math.pi / 2)  # clockwise from +y to +x
    s, off = cw.project(np.array([[0.0, 8.0], [8.0, 0.0], [6.0, 6.0]]))
    np.testing.assert_allclose(s, [0.0, 5 * math.pi, 2.5 * math.pi], atol=1e-9)
    np.testing.assert_allclose(off, [-2.0, -2.0, -(10.0 - math.hypot(6, 6))], atol=1e-9)
    p, t, kappa = cw.point(np.array([[0.0, 5 * math.pi]]))
    assert p.shape == (1, 2, 2) and kappa.shape == (1, 2) and np.all(kappa == -0.1)


def test_projection_beyond_the_mouths_and_shapes(tunnel):
    """Before the mouth and after the exit the centre-line runs straight on: s < 0 and s > L there."""
    L = tunnel.length
    q = np.array([[43.0, 52.0], [37.0, 41.0], [126.0, 133.0], [131.0, 125.0]])
    s, off = tunnel.project(q)
    np.testing.assert_allclose(s, [-8.0, -19.0, L + 6.0, L + 11.0], atol=1e-9)
    np.testing.assert_allclose(off, [-3.0, 3.0, 3.0, -5.0], atol=1e-9)
    clearance, inside = tunnel.clearance(q)
    np.testing.assert_allclose(clearance, [7.0, 7.0, 7.0, 5.0])
    assert not inside.any()  # between the walls' continuations, but outside the tunnel
    grid = np.array([[[40, 70], [45, 80], [40, 60]], [[80, 130], [120, 130], [100, 125]]])  # ints, shape (2, 3, 2)
    s2, off2 = tunnel.project(grid)
    assert s2.shape == off2.shape == (2, 3)
    np.testing.assert_allclose(s2[0], [10.0, 20.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s2[1], [30.0 + 20 * math.pi, L, 50.0 + 20 * math.pi], atol=1e-9)
    np.testing.assert_allclose(off2[0], [0.0, -5.0, 0.0], atol=1e-9)
    # on the wall is not inside; at the mouth and the exit lines, between the walls, is
    c, ins = tunnel.clearance(np.array([[30.0, 70.0], [40.0, 60.0], [120.0, 130.0], [45.0, 60.0]]))
    np.testing.assert_allclose(c, [0.0, 10.0, 10.0, 5.0], atol=1e-12)
    assert ins.tolist() == [False, True, True, True]


def test_centreline_beyond_the_ends_and_shapes(tunnel):
    L = tunnel.length
    p, t, kappa = tunnel.centreline(np.array([[-5.0, 0.0, 30.0], [L, L + 4.0, 30.0 + 10 * math.pi]]))
    assert p.shape == (2, 3, 2) and t.shape == (2, 3, 2) and kappa.shape == (2, 3)
    np.testing.assert_allclose(p[0], [[40.0, 55.0], [40.0, 60.0], [40.0, 90.0]], atol=1e-9)
    np.testing.assert_allclose(p[1, :2], [[120.0, 130.0], [124.0, 130.0]], atol=1e-9)
    np.testing.assert_allclose(p[1, 2], [80.0 - 40 * math.cos(math.pi / 4), 90.0 + 40 * math.sin(math.pi / 4)])
    np.testing.assert_allclose(t[0, 0], [0.0, 1.0])
    np.testing.assert_allclose(t[1, 1], [1.0, 0.0])
    assert kappa[0, 0] == 0.0 and kappa[1, 1] == 0.0 and kappa[1, 2] == pytest.approx(-1 / 40)
    assert kappa[0, 2] == pytest.approx(-1 / 40)  # s = 30 starts the bend
    p1, _, _ = tunnel.centreline([10, 20])  # a list of ints
    np.testing.assert_allclose(p1, [[40.0, 70.0], [40.0, 80.0]])


def test_arc_after_a_diagonal_line_continues_its_tangent():
    """The incoming tangent (1, 1)/√2 picks the sweep whose start tangent agrees with it."""
    c = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [10.0, 10.0]},
                                           {"kind": "arc", "centre": [20.0, 0.0], "to": [30.0, 10.0]}], 2.0)
    _, t, kappa = c.centreline(np.array([math.hypot(10, 10) + 1e-7]))
    np.testing.assert_allclose(t[0], [1 / math.sqrt(2), 1 / math.sqrt(2)], atol=1e-6)
    assert kappa[0] < 0  # around (20, 0), below: clockwise
    assert c.length == pytest.approx(math.hypot(10, 10) + math.hypot(10, 10) * math.pi / 2)


def test_corridor_width_and_radius_tolerances():
    Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [0.0, 5.0]}], 0.5)  # any positive width
    # the radii may differ by 1e-9 of the radius (at least of 1): 1e-8 on a radius of 100 is accepted,
    # 1.5e-9 on a radius of 0.5 is not
    Corridor.from_points([0.0, 0.0], [{"kind": "arc", "centre": [100.0, 0.0], "to": [200.0 + 1e-8, 0.0]}], 1.0)
    with pytest.raises(ValueError, match="not equidistant"):
        Corridor.from_points([0.0, 0.0], [{"kind": "arc", "centre": [0.5, 0.0], "to": [1.0 + 1.5e-9, 0.0]}], 1.0)


def test_small_covariances_and_the_angle_range():
    tiny = np.diag([0.25, 0.04])
    pts = ellipse_points([0.0, 0.0], tiny, 0.95, 8)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", pts, np.linalg.inv(tiny), pts), -2 * math.log(0.05))
    for angle in (-1.1, -1.25, -1.35, -1.45, -1.55, 1.56, 1.3):
        r = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        cov = r @ np.diag([9.0, 1.0]) @ r.T
        _, _, got = gaussian_to_ellipse([0.0, 0.0], cov)
        assert got == pytest.approx(angle, abs=1e-9)


def test_a_corridor_that_starts_and_ends_on_arcs():
    """Quarter arc, line, quarter arc: the continuations beyond both ends run along the end tangents, and
    junction points take the next piece's curvature."""
    c = Corridor.from_points([0.0, 0.0], [{"kind": "arc", "centre": [0.0, 10.0], "to": [10.0, 10.0]},
                                           {"kind": "line", "to": [10.0, 30.0]},
                                           {"kind": "arc", "centre": [20.0, 30.0], "to": [20.0, 40.0]}], 4.0)
    q5 = 5.0 * math.pi
    assert c.length == pytest.approx(2 * q5 + 20.0)
    p, t, kappa = c.centreline(np.array([-3.0, 0.0, q5, q5 + 20.0, 2 * q5 + 20.0, 2 * q5 + 24.0]))
    np.testing.assert_allclose(p[0], [-3.0, 0.0], atol=1e-9)  # the start tangent is +x: back along −x
    np.testing.assert_allclose(t[0], [1.0, 0.0], atol=1e-12)
    assert kappa[0] == 0.0 and kappa[1] == pytest.approx(0.1)  # counter-clockwise around (0, 10)
    assert kappa[2] == 0.0  # the junction belongs to the line
    assert kappa[3] == pytest.approx(-0.1)  # and this one to the clockwise arc around (20, 30)
    np.testing.assert_allclose(p[4], [20.0, 40.0], atol=1e-9)
    np.testing.assert_allclose(p[5], [24.0, 40.0], atol=1e-9)  # beyond the end, along +x
    assert kappa[5] == 0.0
    s, off = c.project(np.array([[-3.0, 1.0], [-0.5, -2.0], [24.0, 41.0], [20.5, 38.0]]))
    np.testing.assert_allclose(s, [-3.0, -0.5, 2 * q5 + 24.0, 2 * q5 + 20.5], atol=1e-9)
    np.testing.assert_allclose(off, [1.0, -2.0, 1.0, -2.0], atol=1e-9)


def test_just_beyond_the_mouth(tunnel):
    s, off = tunnel.project(np.array([[43.0, 59.5], [37.0, 59.9]]))
    np.testing.assert_allclose(s, [-0.5, -0.1], atol=1e-12)
    np.testing.assert_allclose(off, [-3.0, 3.0], atol=1e-12)


def test_smoothstep_is_held_outside_its_span():
    assert smoothstep(1.5) == pytest.approx((1.0, 0.0))
    assert smoothstep(-0.5) == pytest.approx((0.0, 0.0))
    value, rate = smoothstep(0.5)
    assert value == pytest.approx(0.5)


def test_path_schedule_positions_and_confidence(tunnel):
    """The target's mean at known times against the centre-line written out, and its ellipse at the
    schedule's own confidence level."""
    sched = PathSchedule(tunnel, (18.0, 6.0), 0.9, s_start=-25.0, s_end=112.0, t_start=90.0, duration=150.0)
    np.testing.assert_allclose(sched.at(0.0).mean, [40.0, 35.0], atol=1e-9)
    np.testing.assert_allclose(sched.at(400.0).mean, [80.0 + 112.0 - 30.0 - 20 * math.pi, 130.0], atol=1e-9)
    a = math.pi - 13.5 / 40.0  # s = 43.5 at the middle of the slide: 13.5 along the bend
    np.testing.assert_allclose(sched.at(165.0).mean, [80.0 + 40 * math.cos(a), 90.0 + 40 * math.sin(a)], atol=1e-9)
    centre, (major, minor), _ = gaussian_to_ellipse(sched.at(165.0).mean, sched.at(165.0).cov, 0.9)
    assert (major, minor) == pytest.approx((18.0, 6.0), rel=1e-9)


def test_check_inside_message_values(tunnel):
    """The refusal names the confidence level and both semi-axes, and the overshoot is positive."""
    long = PathSchedule(tunnel, (34.0, 4.0), 0.9, -25.0, 112.0, 90.0, 150.0)
    with pytest.raises(ValueError) as exc:
        long.check_inside()
    msg = str(exc.value)
    assert msg.startswith("the 90% ellipse (semi-axes 34 × 4) crosses a wall at arc length s = ")
    assert float(msg.split("(by ")[1].split(" ")[0]) > 0
    narrow = PathSchedule(tunnel, (10.0, 9.5), 0.95, 5.0, 20.0, 90.0, 150.0)  # 0.5 from the walls
    narrow.check_inside()
    with pytest.raises(ValueError) as exc:
        narrow.check_inside(margin=1.0)
    by = float(str(exc.value).split("(by ")[1].split(" ")[0])
    assert by == pytest.approx(0.5, abs=0.011)


# ---------------------------------------------------------------------------------------------- more cases
@pytest.mark.parametrize("c", [0.0, 1.0, 1.5, -0.2])
def test_confidence_outside_the_open_unit_interval_is_refused(c):
    with pytest.raises(ValueError, match="confidence must lie strictly between 0 and 1"):
        confidence_scale(c)


def test_ellipse_angle_is_in_the_documented_range_for_every_orientation():
    """gaussian_to_ellipse returns the major axis's angle in (−π/2, π/2], equal to the design angle modulo π."""
    for deg in range(-180, 181, 5):
        angle = math.radians(deg)
        mean, cov = ellipse_to_gaussian((0.0, 0.0), (9.0, 3.0), angle, 0.95)
        _, axes, back = gaussian_to_ellipse(mean, cov, 0.95)
        assert -math.pi / 2 < back <= math.pi / 2 + 1e-12, deg
        turn = (back - angle) / math.pi
        assert abs(turn - round(turn)) < 1e-9, deg
        np.testing.assert_allclose(axes, (9.0, 3.0), rtol=1e-12)


def test_ellipse_angle_does_not_depend_on_the_eigenvectors_sign(monkeypatch):
    """An eigenvector is defined up to its sign: with every eigenvector of eigh negated, gaussian_to_ellipse
    returns the same axes and angle (in (−π/2, π/2]) for every orientation."""
    expected = {}
    for deg in range(-175, 180, 5):
        _, cov = ellipse_to_gaussian((0.0, 0.0), (9.0, 3.0), math.radians(deg), 0.95)
        expected[deg] = gaussian_to_ellipse((0.0, 0.0), cov, 0.95)
    eigh = np.linalg.eigh
    monkeypatch.setattr(np.linalg, "eigh", lambda a: (lambda w, v: (w, -v))(*eigh(a)))
    for deg, (_, axes, angle) in expected.items():
        _, cov = ellipse_to_gaussian((0.0, 0.0), (9.0, 3.0), math.radians(deg), 0.95)
        _, axes2, angle2 = gaussian_to_ellipse((0.0, 0.0), cov, 0.95)
        assert -math.pi / 2 < angle2 <= math.pi / 2 + 1e-12, deg
        np.testing.assert_allclose(axes2, axes, rtol=1e-12)
        assert abs(math.sin(angle2 - angle)) < 1e-9, deg  # the same axis (±π/2 are the same at the range's end)
        if abs(abs(angle) - math.pi / 2) > 1e-6:
            assert angle2 == pytest.approx(angle, abs=1e-9), deg


def test_arc_after_a_kink_turns_the_way_of_the_incoming_direction():
    """A line at 35° then an arc whose start radius points at 30°: the start tangent of the counter-clockwise
    sweep, (−sin 30°, cos 30°), has a positive product with the incoming direction, the clockwise one a
    negative one, so the arc turns counter-clockwise, by 90° to its end at 120°."""
    start = np.array([0.0, 0.0])
    here = np.array([10.0, 7.0])
    r = 5.0
    c = here - r * np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    to = c + r * np.array([math.cos(math.radians(120)), math.sin(math.radians(120))])
    corridor = Corridor.from_points(start, [{"kind": "line", "to": here.tolist()},
                                            {"kind": "arc", "centre": c.tolist(), "to": to.tolist()}], 2.0)
    incoming = here / np.linalg.norm(here)
    assert float(np.array([-0.5, math.sqrt(3) / 2]) @ incoming) > 0
    assert corridor.pieces[1].sweep == pytest.approx(math.pi / 2)
    assert corridor.length == pytest.approx(np.hypot(10.0, 7.0) + r * math.pi / 2)


def test_projection_onto_the_first_of_several_pieces():
    """An L of two lines: points beside the first leg project onto it (s along it, signed offset), not onto
    the last piece or a continuation."""
    corridor = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [50.0, 0.0]},
                                                 {"kind": "line", "to": [50.0, 40.0]}], 10.0)
    s, off = corridor.project(np.array([[10.0, 2.0], [25.0, -3.0], [50.0, 30.0], [60.0, 45.0], [-30.0, 79.0]]))
    # the last point lies beyond both ends: the start's continuation (79 away) is nearer than the end's (80),
    # which is nearer than any piece (√(30² + 79²) ≈ 84.5)
    np.testing.assert_allclose(s, [10.0, 25.0, 80.0, 95.0, -30.0])
    np.testing.assert_allclose(off, [2.0, -3.0, 0.0, -10.0, 79.0])


def test_ellipse_too_wide_across_a_straight_corridor_is_refused():
    """On a corridor along x, an ellipse whose minor (across) semi-axis exceeds the half width is refused,
    though its major axis fits along the corridor; one that fits across passes."""
    corridor = Corridor.from_points([0.0, 50.0], [{"kind": "line", "to": [100.0, 50.0]}], 10.0)
    PathSchedule(corridor, (20.0, 4.5), 0.95, 30.0, 70.0, 0.0, 10.0).check_inside()
    with pytest.raises(ValueError, match="crosses a wall at arc length s = 30.00"):
        PathSchedule(corridor, (20.0, 5.5), 0.95, 30.0, 70.0, 0.0, 10.0).check_inside()
    # along y too (the normal turns with the tangent)
    vertical = Corridor.from_points([50.0, 0.0], [{"kind": "line", "to": [50.0, 100.0]}], 10.0)
    with pytest.raises(ValueError, match="crosses a wall"):
        PathSchedule(vertical, (20.0, 5.5), 0.95, 30.0, 70.0, 0.0, 10.0).check_inside()
    # and along a diagonal, where the normal is neither axis
    diagonal = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [100.0, 100.0]}], 10.0)
    PathSchedule(diagonal, (20.0, 4.5), 0.95, 40.0, 100.0, 0.0, 10.0).check_inside()
    with pytest.raises(ValueError, match="crosses a wall"):
        PathSchedule(diagonal, (20.0, 5.5), 0.95, 40.0, 100.0, 0.0, 10.0).check_inside()


def test_walls_are_sampled_at_the_requested_density():
    corridor = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [40.0, 0.0]}], 4.0)
    left, right = corridor.walls(samples_per_unit=2.0)
    assert left.shape == right.shape == (80, 2)
    short_left, _ = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [0.4, 0.0]}], 4.0).walls(2.0)
    np.testing.assert_allclose(short_left, [[0.0, 2.0], [0.4, 2.0]])  # at least both ends, and only them
