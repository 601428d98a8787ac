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
