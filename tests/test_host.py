"""The host side checked against independent computations: the loop's record (the in-ellipse flag, the corridor
containment, J̇ against J's actual change, explicit Euler), the figures' plotted data, and the frames' pixels.

Small runs, so that mutation testing (``make mutate``, docs/mutation.md) can afford them per mutant; every
expected value is computed here without the package's own helpers.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from kltaichi.scenario import scenario_from_dict
from kltaichi.simulate import Simulation, simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
CHI2_95 = -2.0 * math.log(0.05)  # χ²₂ quantile at 0.95: P(m² ≤ r²) = 1 − exp(−r²/2)


def scenario(name="thesis_5_2_1_multi", resolution=96, t_end=2.0, **changes):
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        d = tomllib.load(f)
    d["workspace"]["resolution"] = resolution
    d["time"]["t_end"] = t_end
    d["output"].update(video=False, figures=False)
    for key, value in changes.items():
        section, field = key.split("__")
        d.setdefault(section, {})[field] = value
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def multi():
    return simulate(scenario())


@pytest.fixture(scope="module")
def tunnel():
    return simulate(scenario("thesis_5_2_2_tunnel", t_end=40.0, time__dt=0.4))


# ---------------------------------------------------------------------------------------------- the record
def _mahalanobis2(p, mean, cov):
    (a, b), (_, c) = cov
    det = a * c - b * b
    e = p - mean
    return (c * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / det


def test_in_ellipse_flag_against_mahalanobis(multi):
    """Every step's flag is 'every agent's Mahalanobis² ≤ χ²₂(0.95)', recomputed from the record."""
    for k in range(len(multi.t)):
        m2 = _mahalanobis2(multi.positions[k], multi.mu_d[k], multi.Sigma_d[k])
        assert bool(multi.in_target_ellipse[k]) == bool(np.all(m2 <= CHI2_95))


@pytest.mark.parametrize("m2, inside", [(5.9, True), (6.05, False), (5.99, True), (6.5, False)])
def test_in_ellipse_flag_at_the_threshold(m2, inside):
    """Agents on a ray at a chosen Mahalanobis² of a static target: the flag flips at χ²₂(0.95) ≈ 5.9915."""
    mean, sx, sy = np.array([75.0, 75.0]), 12.0, 8.0
    radius = math.sqrt(m2)
    positions = [[75.0 + radius * sx, 75.0], [75.0, 75.0 + 1.0], [70.0, 72.0]]
    s = scenario("thesis_5_1", t_end=0.2, agents__positions=positions,
                 target__start={"mean": mean.tolist(), "sigma_x": sx, "sigma_y": sy, "rho": 0.0})
    row = Simulation(s).step()
    assert bool(row["in_target_ellipse"]) == inside


def _centreline_distance(q):
    """Distance from points q to the thesis tunnel's centre-line, sampled finely (an independent polyline)."""
    s1 = np.linspace(0, 1, 3001)[:, None]
    line1 = np.array([40.0, 60.0]) + s1 * np.array([0.0, 30.0])
    a = np.linspace(math.pi, math.pi / 2, 6001)
    arc = np.column_stack([80.0 + 40.0 * np.cos(a), 90.0 + 40.0 * np.sin(a)])
    line2 = np.array([80.0, 130.0]) + s1 * np.array([40.0, 0.0])
    path = np.vstack([line1, arc, line2])
    d = np.sqrt(((q[:, None, :] - path[None, :, :]) ** 2).sum(-1))
    return d.min(axis=1), path[d.argmin(axis=1)]


def test_corridor_containment_against_an_independent_centreline(tunnel):
    """wall_distance = width/2 − (distance to the centre-line) for agents beside the tunnel's pieces, and the
    outside count and least clearance are consistent with it, at every recorded step."""
    for k in range(0, len(tunnel.t), 10):
        q = np.asarray(tunnel.positions[k])
        dist, foot = _centreline_distance(q)
        # where the nearest centre-line point is inside the pieces (not an end), the clearance is 10 − dist
        interior = (np.hypot(*(foot - [40.0, 60.0]).T) > 0.05) & (np.hypot(*(foot - [120.0, 130.0]).T) > 0.05)
        np.testing.assert_allclose(np.asarray(tunnel.wall_distance[k])[interior], 10.0 - dist[interior], atol=2e-2)
        assert tunnel.min_wall_distance[k] == pytest.approx(np.min(tunnel.wall_distance[k]))
        assert tunnel.outside_count[k] >= np.sum(np.asarray(tunnel.wall_distance[k]) <= 0)


def test_recorded_dJdt_is_the_rate_of_the_recorded_J():
    """J̇ recorded at step k (Σ ∂J/∂p_i·u_i + ∂J/∂t) against the actual change of J: the forward difference
    (J_{k+1} − J_k)/Δt differs from J̇_k by O(Δt) (Euler), the centred one from (J̇_k + J̇_{k+1})/2 by O(Δt²)."""
    s = scenario("thesis_5_2_1_multi", resolution=300, t_end=0.5, time__dt=0.05)
    tr = simulate(s)
    J, dJdt, dt = np.asarray(tr.J), np.asarray(tr.dJdt), 0.05
    forward = np.diff(J) / dt
    scale = np.max(np.abs(dJdt))
    assert np.all(np.sign(forward[:3]) == np.sign(dJdt[:3]))
    assert np.max(np.abs(forward - dJdt[:-1])) < 0.05 * scale
    assert np.max(np.abs(forward - 0.5 * (dJdt[:-1] + dJdt[1:]))) < 0.01 * scale


def test_positions_follow_explicit_euler_written_out(multi):
    """p_{k+1} = clip(p_k + u_k Δt) into Ω, recomputed here (not with the package's projection)."""
    p, u = np.asarray(multi.positions), np.asarray(multi.velocities)
    x0, x1, y0, y1 = multi.scenario.workspace.extent
    nxt = p[:-1] + u[:-1] * multi.scenario.time.dt
    nxt[..., 0] = np.minimum(np.maximum(nxt[..., 0], x0), x1)
    nxt[..., 1] = np.minimum(np.maximum(nxt[..., 1], y0), y1)
    np.testing.assert_array_equal(p[1:], nxt)


def test_summary_values_against_the_record(multi):
    s = multi.summary()
    law = multi.scenario.law
    assert s["H"] == multi.H[-1] and s["D"] == multi.D[-1] and s["J"] == multi.J[-1]
    assert s["alpha_H"] == pytest.approx(law.alpha * multi.H[-1]) and s["beta_D"] == pytest.approx(law.beta * multi.D[-1])
    assert s["J"] == pytest.approx(law.alpha * multi.H[-1] + law.beta * multi.D[-1], rel=1e-12)
    p = np.asarray(multi.positions[-1])
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1)) + np.diag(np.full(len(p), np.inf))
    assert multi.min_pair_distance[-1] == pytest.approx(d.min(), rel=1e-12)
    np.testing.assert_allclose(multi.mean_error, np.hypot(*(np.asarray(multi.mu_d) - multi.mu_P).T), rtol=1e-12)
    mean_p = p.mean(axis=0)
    np.testing.assert_allclose(multi.mu_P[-1], mean_p, rtol=1e-12)
    cov_p = (p - mean_p).T @ (p - mean_p) / (len(p) - 1)
    np.testing.assert_allclose(multi.Sigma_P[-1], cov_p, rtol=1e-10)
    assert s["steps"] == len(multi.t) - 1 and s["t_end"] == pytest.approx(multi.t[-1])
    assert s["mean_dist_ct"] == pytest.approx(np.mean(multi.dist_ct[-1]))
    assert s["max_dist_ct"] == pytest.approx(np.max(multi.dist_ct[-1]))


# ---------------------------------------------------------------------------------------------- figures
def test_indices_and_moment_figures_plot_the_record(multi):
    from kltaichi.figures import indices, moment_errors, moments

    law = multi.scenario.law
    ax = indices(multi).axes[0]
    lines = {line.get_label(): line for line in ax.lines}
    np.testing.assert_allclose(lines[r"$\alpha H$"].get_ydata(), law.alpha * multi.H)
    np.testing.assert_allclose(lines[r"$\beta D$"].get_ydata(), law.beta * multi.D)
    np.testing.assert_allclose(lines[r"$J = \alpha H + \beta D$"].get_ydata(), multi.J)
    np.testing.assert_allclose(lines[r"$\alpha H$"].get_xdata(), multi.t)
    assert ax.get_yscale() == "log"
    top, bottom = moments(multi).axes
    got = {line.get_label(): line.get_ydata() for line in top.lines + bottom.lines}
    np.testing.assert_allclose(got[r"$\mu_{P,x}$"], multi.mu_P[:, 0])
    np.testing.assert_allclose(got[r"$\mu_{d,y}$"], multi.mu_d[:, 1])
    np.testing.assert_allclose(got[r"$\Sigma_{P,xy}$"], multi.Sigma_P[:, 0, 1])
    np.testing.assert_allclose(got[r"$\Sigma_{d,yy}$"], multi.Sigma_d[:, 1, 1])
    np.testing.assert_allclose(got[r"$\Sigma_{P,xx}$"], multi.Sigma_P[:, 0, 0])
    errs = {line.get_label(): line.get_ydata() for line in moment_errors(multi).axes[0].lines}
    np.testing.assert_allclose(errs[r"$\|\mu_d - \mu_P\|$ (length)"], multi.mean_error)
    np.testing.assert_allclose(errs[r"$\|\Sigma_d - \Sigma_P\|_F$ (length²)"], multi.cov_error)


def test_distance_figure_plots_each_agent(multi):
    from kltaichi.figures import distances

    axes = distances(multi).axes
    assert len(axes) == 3
    for ax, key in zip(axes, ("dist_cH", "dist_cD", "dist_ct")):
        data = np.asarray(multi.arrays[key])
        assert len(ax.lines) == data.shape[1]
        for i, line in enumerate(ax.lines):
            np.testing.assert_allclose(line.get_ydata(), np.maximum(data[:, i], 1e-12))
        assert ax.get_yscale() == "log"


def test_distance_figure_bands_for_many_agents():
    from kltaichi.figures import MANY_AGENTS, distances

    tr = simulate(scenario("scale_500", t_end=0.6, agents__count=MANY_AGENTS + 5))
    ax = distances(tr).axes[0]
    med = ax.lines[0].get_ydata()
    np.testing.assert_allclose(med, np.percentile(np.maximum(tr.dist_cH, 1e-12), 50, axis=1))


def test_snapshot_rows_are_the_documented_times(multi):
    """Four snapshots at evenly spread record rows, first and last included; their agents are the record's."""
    from kltaichi.figures import snapshot_rows, snapshots

    rows = snapshot_rows(multi)
    T = len(multi.t)
    assert rows == sorted({int(round(v)) for v in np.linspace(0, T - 1, 4)}) and rows[0] == 0 and rows[-1] == T - 1
    fig = snapshots(multi, resolution=64)
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == 4
    for ax, k in zip(panels, rows):
        assert f"{multi.t[k]:g}" in ax.get_title() or f"{multi.t[k]:.1f}" in ax.get_title()
        offsets = [c.get_offsets() for c in ax.collections if len(c.get_offsets()) == len(multi.positions[k])]
        assert any(np.allclose(o, multi.positions[k]) for o in offsets)


# ---------------------------------------------------------------------------------------------- frames
def test_frame_pixels_against_an_independent_mapping(multi):
    """An agent at a known world position is drawn at the pixel computed here from the frame's plot box
    (x right, y up), and an agent higher in the world is drawn higher in the image."""
    from kltaichi.render import AGENT, FrameRenderer

    r = FrameRenderer(multi, size=(1280, 720))
    L = r.layout
    k = len(multi.t) - 1
    frame = r.frame(k)
    x0, x1, y0, y1 = multi.scenario.workspace.extent
    p = np.asarray(multi.positions[k])
    cols = L.col0 + (p[:, 0] - x0) / (x1 - x0) * r.nx
    rows = L.row0 + (y1 - p[:, 1]) / (y1 - y0) * r.ny
    for row, col in zip(rows, cols):
        patch = frame[int(row) - 1:int(row) + 2, int(col) - 1:int(col) + 2].reshape(-1, 3).astype(int)
        assert np.min(np.abs(patch - AGENT).sum(axis=1)) < 30
    hi, lo = int(np.argmax(p[:, 1])), int(np.argmin(p[:, 1]))
    assert rows[hi] < rows[lo]
    # a point far from every agent is not the agent colour
    assert np.abs(frame[L.row0 + 2, L.col0 + 2].astype(int) - AGENT).sum() > 30


def test_frame_boundaries_are_the_label_changes(multi):
    from kltaichi.render import BOUNDARY, FrameRenderer

    r = FrameRenderer(multi, size=(960, 540))
    k = len(multi.t) // 2
    img = r.plot_image(k)
    labels = r.grid.label(multi.positions[k], track=False)[::-1]
    edge = np.zeros(labels.shape, bool)
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
    drawn = np.all(img == BOUNDARY, axis=-1)
    assert drawn.sum() > 50 and np.all(edge[drawn]) and drawn[edge].mean() > 0.8


@pytest.mark.parametrize("radius", [0.8, 0.0])
def test_safety_figure_plots_the_robot_record(radius):
    """The robots' figure (docs/model.md §9): the closest pair over 2r (or in length units for point robots)
    with the contact line at 1, the filter's largest and mean intervention, and the per-step counts as
    post-steps, all read back from the artists and compared with the record."""
    from kltaichi.figures import safety

    tr = simulate(scenario("robots_50_unicycle", resolution=64, t_end=1.0, agents__count=10,
                           robots__radius=radius, robots__lookahead=0.5,
                           safety__filter="centralised" if radius > 0 else "none"))
    top, middle, bottom = safety(tr).axes
    t = np.asarray(tr.t)
    closest = np.asarray(tr.min_pair_distance)
    line = top.lines[0]
    np.testing.assert_allclose(line.get_xdata(), t)
    np.testing.assert_allclose(line.get_ydata(), closest / (2 * radius) if radius > 0 else closest)
    if radius > 0:
        contact = top.lines[1]
        assert contact.get_label() == "contact (2r)" and np.all(np.asarray(contact.get_ydata()) == 1.0)
        assert top.get_ylabel() == "distance / 2r"
    else:
        assert len(top.lines) == 1 and top.get_ylabel() == "distance (length)"
    got = {ln.get_label(): np.asarray(ln.get_ydata()) for ln in middle.lines}
    np.testing.assert_allclose(got["largest"], tr.filter_intervention_max)
    np.testing.assert_allclose(got["mean"], tr.filter_intervention_mean)
    assert np.all(got["largest"] >= got["mean"] - 1e-12)
    assert middle.get_legend().get_title().get_text() == f"filter: {tr.scenario.safety_filter}"
    steps = {ln.get_label(): ln for ln in bottom.lines}
    for key, label in (("collision_count", "collisions (pairs)"), ("boundary_violations", "boundary violations"),
                       ("actuator_saturations", "actuator saturations")):
        np.testing.assert_allclose(steps[label].get_ydata(), np.asarray(tr.arrays[key]))
        assert steps[label].get_drawstyle() == "steps-post"
    assert bottom.get_xlabel() == "t (s)"
    _check_safety_style(_quiet(safety, tr), radius, tr.scenario.safety_filter)


def _quiet(fn, *args, **kwargs):
    """fn(*args) with every warning an error (a figure that warns, e.g. a grid call matplotlib corrects, fails)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*args, **kwargs)


def _line_style(line):
    return (line.get_label(), tuple(np.round(matplotlib_rgb(line.get_color()), 6)), line.get_linewidth(),
            line.get_linestyle())


def matplotlib_rgb(colour):
    from matplotlib.colors import to_rgb

    return to_rgb(colour)


def _legend_style(ax):
    lg = ax.get_legend()
    return lg.get_frame_on(), lg.get_texts()[0].get_fontsize()


def _check_safety_style(fig, radius, filter_name):
    """The robots' figure's house style, written out: a 3.5 × 5 in column figure of three panels sharing t,
    Okabe–Ito colours (blue the closest pair and the mean, vermillion contact and the largest intervention,
    then vermillion / orange / green for the counts), frameless 7 pt legends, grids at α = 0.25."""
    top, middle, bottom = fig.axes
    _check_figure_basics(fig, 3.5, 5.0)
    assert top.get_shared_x_axes().joined(top, middle) and top.get_shared_x_axes().joined(top, bottom)
    if radius > 0:
        assert [_line_style(ln) for ln in top.lines] == [("closest pair / 2r", _c("blue"), 1.0, "-"),
                                                          ("contact (2r)", _c("vermillion"), 1.0, "--")]
    else:
        assert [_line_style(ln) for ln in top.lines] == [("closest pair", _c("blue"), 1.0, "-")]
    assert [_line_style(ln) for ln in middle.lines] == [("largest", _c("vermillion"), 0.8, "-"),
                                                         ("mean", _c("blue"), 1.0, "-")]
    t = top.lines[0].get_xdata()
    for ax in (top, middle, bottom):  # every series against the record's times
        for ln in ax.lines:
            if ln.get_label() != "contact (2r)":
                np.testing.assert_allclose(ln.get_xdata(), t)
    assert [_line_style(ln) for ln in bottom.lines] == [("collisions (pairs)", _c("vermillion"), 1.0, "-"),
                                                         ("boundary violations", _c("orange"), 1.0, "-"),
                                                         ("actuator saturations", _c("green"), 1.0, "-")]
    assert middle.get_ylabel() == r"$\|u_i - u_i^0\|$ (length/s)" and middle.yaxis.label.get_fontsize() == 8
    assert bottom.get_ylabel() == "per step"
    for ax in (top, middle, bottom):
        assert _legend_style(ax) == (False, 7.0)
        grid = ax.xaxis.get_gridlines()[0]
        assert grid.get_visible() and grid.get_alpha() == 0.25
    title = middle.get_legend().get_title()
    assert title.get_text() == f"filter: {filter_name}" and title.get_fontsize() == 7.0


# ---------------------------------------------------------------------------------------------- house style
_PALETTE = {"orange": (230, 159, 0), "sky": (86, 180, 233), "green": (0, 158, 115), "yellow": (240, 228, 66),
            "blue": (0, 114, 178), "vermillion": (213, 94, 0), "purple": (204, 121, 167), "black": (0, 0, 0)}


def _c(name):
    """An Okabe–Ito colour (written out here, not read from the package) as matplotlib RGB, rounded."""
    return tuple(np.round(np.asarray(_PALETTE[name]) / 255.0, 6))


def _grid_alpha(ax):
    grid = ax.xaxis.get_gridlines()[0]
    return grid.get_alpha() if grid.get_visible() else None


@pytest.fixture(scope="module")
def coverage_only():
    return simulate(scenario("thesis_5_2_1_coverage", t_end=1.0))


@pytest.fixture(scope="module")
def kl_only():
    return simulate(scenario("thesis_5_2_1_kl", t_end=1.0))


def _check_figure_basics(fig, width, height):
    """A paper figure: the size in inches, 150 dpi, matplotlib's constrained layout."""
    from matplotlib.layout_engine import ConstrainedLayoutEngine

    np.testing.assert_allclose(fig.get_size_inches(), [width, height])
    assert fig.dpi == 150 and isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine)


def _minor_grid_on(ax):
    """Whether the log axis shows its minor grid too (``which="both"``), after a draw."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(ax.figure).draw()
    ticks = ax.yaxis.get_minor_ticks()
    return bool(ticks) and all(t.gridline.get_visible() for t in ticks)


def _log_figure_axes(fn, tr, width, height):
    """The one axes of a time-series figure, after the checks all of them share: the size, 150 dpi, constrained
    layout, every series against the record's times, major and minor grids on the log axis."""
    fig = _quiet(fn, tr)
    _check_figure_basics(fig, width, height)
    ax, = fig.axes
    for ln in ax.lines:
        np.testing.assert_allclose(ln.get_xdata(), tr.t)
    assert _minor_grid_on(ax)
    return ax


def test_indices_figure_style(multi, coverage_only, kl_only):
    """3.5 × 2.6 in; αH green, βD vermillion (each only when its weight is positive, also below 1), J black
    dashed 1.2 pt, all against the record's t; t (s) against 'index value' on a log axis; a frameless 8 pt
    legend; major and minor grids at α = 0.25."""
    from kltaichi.figures import indices

    small = simulate(scenario(t_end=0.4, law__alpha=0.5, law__beta=0.5))
    for tr, labels in ((multi, [r"$\alpha H$", r"$\beta D$"]), (coverage_only, [r"$\alpha H$"]),
                       (kl_only, [r"$\beta D$"]), (small, [r"$\alpha H$", r"$\beta D$"])):
        assert (tr.scenario.law.alpha > 0, tr.scenario.law.beta > 0) == (r"$\alpha H$" in labels,
                                                                          r"$\beta D$" in labels)
        ax = _log_figure_axes(indices, tr, 3.5, 2.6)
        colours = {r"$\alpha H$": _c("green"), r"$\beta D$": _c("vermillion")}
        assert [_line_style(ln) for ln in ax.lines] == [(lab, colours[lab], 1.5, "-") for lab in labels] + [
            (r"$J = \alpha H + \beta D$", _c("black"), 1.2, "--")]
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_yscale()) == ("t (s)", "index value", "log")
        assert _legend_style(ax) == (False, 8.0) and _grid_alpha(ax) == 0.25


def test_moment_figures_style(multi):
    """moments: 3.5 × 4.2 in, two panels sharing t; x/xx blue, y/xy vermillion, yy green, the agents' moments
    solid and the target's dashed; frameless 7 pt legends in 2 and 3 columns. moment_errors: 3.5 × 2.6 in,
    the mean error blue and the covariance error vermillion on a log axis, a frameless 8 pt legend, grids."""
    from kltaichi.figures import moment_errors, moments

    fig = _quiet(moments, multi)
    _check_figure_basics(fig, 3.5, 4.2)
    top, bottom = fig.axes
    for ln in top.lines + bottom.lines:
        np.testing.assert_allclose(ln.get_xdata(), multi.t)
    assert top.get_shared_x_axes().joined(top, bottom)
    want_top = []
    for name, colour in (("x", "blue"), ("y", "vermillion")):
        want_top += [(rf"$\mu_{{P,{name}}}$", _c(colour), 1.5, "-"), (rf"$\mu_{{d,{name}}}$", _c(colour), 1.5, "--")]
    want_bottom = []
    for name, colour in (("xx", "blue"), ("xy", "vermillion"), ("yy", "green")):
        want_bottom += [(rf"$\Sigma_{{P,{name}}}$", _c(colour), 1.5, "-"),
                        (rf"$\Sigma_{{d,{name}}}$", _c(colour), 1.5, "--")]
    assert [_line_style(ln) for ln in top.lines] == want_top
    assert [_line_style(ln) for ln in bottom.lines] == want_bottom
    assert top.get_ylabel() == "mean (length units)" and bottom.get_ylabel() == "covariance (length units²)"
    assert bottom.get_xlabel() == "t (s)"
    assert _legend_style(top) == (False, 7.0) and top.get_legend()._ncols == 2
    assert _legend_style(bottom) == (False, 7.0) and bottom.get_legend()._ncols == 3
    ax = _log_figure_axes(moment_errors, multi, 3.5, 2.6)
    assert [_line_style(ln) for ln in ax.lines] == [(r"$\|\mu_d - \mu_P\|$ (length)", _c("blue"), 1.5, "-"),
                                                     (r"$\|\Sigma_d - \Sigma_P\|_F$ (length²)", _c("vermillion"),
                                                      1.5, "-")]
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_yscale()) == ("t (s)", "error", "log")
    assert _legend_style(ax) == (False, 8.0) and _grid_alpha(ax) == 0.25


def test_distance_figure_style(multi, coverage_only):
    """3.5 × (1.7 per panel + 0.4) in, panels sharing t, c̃'s panel last with the t axis label; one 0.8 pt line
    per agent cycling through the palette in its order; 8 pt panel labels with units; grids. With β = 0 the
    c_iᴰ panel is left out."""
    from kltaichi.figures import distances

    order = ["orange", "sky", "green", "yellow", "blue", "vermillion", "purple", "black"]
    for tr, ylabels in ((multi, [r"$\|p_i - c_i^H\|$", r"$\|p_i - c_i^D\|$", r"$\|p_i - \tilde c_i\|$"]),
                        (coverage_only, [r"$\|p_i - c_i^H\|$", r"$\|p_i - \tilde c_i\|$"])):
        fig = _quiet(distances, tr)
        _check_figure_basics(fig, 3.5, 1.7 * len(ylabels) + 0.4)
        axes = fig.axes
        assert all(_minor_grid_on(ax) for ax in axes)
        assert [ax.get_ylabel() for ax in axes] == [y + " (length)" for y in ylabels]
        assert all(ax.yaxis.label.get_fontsize() == 8 for ax in axes)
        assert all(axes[0].get_shared_x_axes().joined(axes[0], ax) for ax in axes)
        assert axes[-1].get_xlabel() == "t (s)"
        n = tr.positions.shape[1]
        for ax in axes:
            assert [(tuple(np.round(matplotlib_rgb(ln.get_color()), 6)), ln.get_linewidth()) for ln in ax.lines] == \
                [(_c(order[i % len(order)]), 0.8) for i in range(n)]
            np.testing.assert_allclose(ax.lines[0].get_xdata(), tr.t_agents)
            assert _grid_alpha(ax) == 0.25


def test_distance_figure_style_for_many_agents():
    """Above 20 agents: a sky 5–95% band (α = 0.5, no edge) and a blue 1.2 pt median, in a frameless 7 pt legend."""
    from kltaichi.figures import MANY_AGENTS, distances

    assert MANY_AGENTS == 20
    tr = simulate(scenario("scale_500", t_end=0.4, agents__count=21))
    keys = ("dist_cH", "dist_cD", "dist_ct")
    for key, ax in zip(keys, _quiet(distances, tr).axes):
        band, = ax.collections
        d = np.maximum(np.asarray(tr.arrays[key]), 1e-12)
        lo, med, hi = np.percentile(d, [5, 50, 95], axis=1)
        v = band.get_paths()[0].vertices
        t = np.asarray(tr.t_agents)
        for i, ti in enumerate(t):  # the band's outline passes through (t, 5th) and (t, 95th percentile)
            at = v[np.isclose(v[:, 0], ti)][:, 1]
            assert np.any(np.isclose(at, lo[i])) and np.any(np.isclose(at, hi[i])), (key, i)
        np.testing.assert_allclose(ax.lines[0].get_xdata(), t)
        np.testing.assert_allclose(ax.lines[0].get_ydata(), med)
        assert band.get_label() == "5–95% of agents" and band.get_alpha() == 0.5
        np.testing.assert_allclose(band.get_facecolor()[0][:3], _c("sky"), atol=1e-6)
        assert np.all(band.get_linewidth() == 0)
        assert [_line_style(ln) for ln in ax.lines] == [("median", _c("blue"), 1.2, "-")]
        assert _legend_style(ax) == (False, 7.0) and ax.get_yscale() == "log"
    at_threshold = simulate(scenario("scale_500", t_end=0.2, agents__count=20))  # per-agent lines
    assert all(len(ax.collections) == 0 and len(ax.lines) == 20 for ax in distances(at_threshold).axes)


def test_snapshot_figure_style(tunnel):
    """Two columns wide (7 in, the workspace's aspect + 0.3 in for the legend), 2 × 2 panels sharing both axes;
    each: 9 pt title, the workspace's limits, equal aspect, 7 pt ticks; the cell boundaries as a grey masked
    image; the target's 25/50/75 % contours (0.6 pt, α = 0.7) and 95 % ellipse (1.6 pt) in the target blue,
    the agents' 95 % ellipse dashed vermillion (1.4 pt), the walls (2 pt, one legend entry), hollow black start
    rings and vermillion triangles for the agents; 8 pt axis labels on the outer panels; one frameless 7 pt
    legend in 4 columns below."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from kltaichi.figures import snapshot_rows, snapshots
    from kltaichi.geometry import confidence_radius2

    fig = _quiet(snapshots, tunnel, resolution=64)
    FigureCanvasAgg(fig).draw()  # lays out the tick labels
    x0, x1, y0, y1 = tunnel.scenario.workspace.extent
    _check_figure_basics(fig, 7.0, 7.0 * (y1 - y0) / (x1 - x0) + 0.3)
    axes = fig.axes
    assert len(axes) == 4
    for i, ax in enumerate(axes):
        assert ax.get_shared_x_axes().joined(axes[0], ax) and ax.get_shared_y_axes().joined(axes[0], ax)
        assert ax.title.get_fontsize() == 9 and ax.get_xlim() == (x0, x1) and ax.get_ylim() == (y0, y1)
        assert ax.get_aspect() == 1.0
        ticks = ax.xaxis.get_major_ticks() + ax.yaxis.get_major_ticks()
        assert ticks and {t.label1.get_fontsize() for t in ticks} == {7.0}
        image, = ax.images
        assert image.get_cmap().name == "gray_r" and image.get_alpha() == 0.9 and image.norm.vmax == 1.6
        assert image.get_interpolation() == "nearest" and tuple(image.get_extent()) == (x0, x1, y0, y1)
        contour = [c for c in ax.collections if hasattr(c, "levels")][0]
        np.testing.assert_allclose(contour.levels, [confidence_radius2(c) for c in (0.25, 0.5, 0.75)])
        assert contour.get_alpha() == 0.7 and np.allclose(contour.get_linewidths(), 0.6)
        lines = [_line_style(ln) for ln in ax.lines]
        walls = [ln for ln in lines if ln[2] == 2.0]
        assert len(walls) == 2 and walls[0][0] == "walls" and walls[1][0].startswith("_")
        assert all(w[1] == tuple(np.round(np.asarray((40, 40, 40)) / 255, 6)) for w in walls)
        assert ("target 95% ellipse", _c("blue"), 1.6, "-") in lines
        assert ("agents' 95% ellipse", _c("vermillion"), 1.4, "--") in lines
        start, agents = [c for c in ax.collections if not hasattr(c, "levels")]
        assert start.get_label() == "start points" and len(start.get_facecolor()) == 0
        np.testing.assert_allclose(start.get_edgecolor()[0][:3], 0.0)
        assert np.allclose(start.get_linewidths(), 0.6)
        assert agents.get_label() == "agents" and agents.get_zorder() == 3
        np.testing.assert_allclose(agents.get_facecolor()[0][:3], _c("vermillion"), atol=1e-6)
        assert np.allclose(agents.get_linewidths(), 0.4)
        np.testing.assert_allclose(agents.get_sizes(), 1.4 * start.get_sizes())
        assert start.get_sizes()[0] == (28 if tunnel.positions.shape[1] <= 20 else max(2.0, 600.0 / tunnel.positions.shape[1]))
        assert (ax.get_xlabel() == "x (length units)") == (i >= 2) and (ax.get_ylabel() == "y (length units)") == (i % 2 == 0)
        if ax.get_xlabel():
            assert ax.xaxis.label.get_fontsize() == 8
        if ax.get_ylabel():
            assert ax.yaxis.label.get_fontsize() == 8
        # the layers' data: ellipses on their 95 % contours, start rings at the start, black-edged triangles
        row = snapshot_rows(tunnel)[i]
        s = tunnel.agent_steps[row]
        by_label = {ln.get_label(): ln for ln in ax.lines}
        for label, mean, cov in (("target 95% ellipse", tunnel.mu_d[s], tunnel.Sigma_d[s]),
                                 ("agents' 95% ellipse", tunnel.mu_P[s], tunnel.Sigma_P[s])):
            v = np.asarray(by_label[label].get_xydata()) - mean
            m2 = np.einsum("ki,ij,kj->k", v, np.linalg.inv(cov), v)
            np.testing.assert_allclose(m2, confidence_radius2(0.95), rtol=1e-9, err_msg=label)
        np.testing.assert_allclose(start.get_offsets(), tunnel.positions[0])
        np.testing.assert_allclose(agents.get_offsets(), tunnel.positions[row])
        assert len(agents.get_paths()[0].vertices) <= 5  # a triangle, not the default circle
        np.testing.assert_allclose(agents.get_edgecolor()[0][:3], 0.0)
    legend, = fig.legends
    assert not legend.get_frame_on() and legend._ncols == 4 and legend.get_texts()[0].get_fontsize() == 7
    assert [t.get_text() for t in legend.get_texts()] == ["walls", "target 95% ellipse", "agents' 95% ellipse",
                                                          "start points", "agents"]
    box = legend.get_window_extent()
    assert all(box.y1 <= ax.get_window_extent().y0 + 1 for ax in axes)  # below the panels, centred
    assert abs((box.x0 + box.x1) / 2 - fig.bbox.width / 2) < 0.05 * fig.bbox.width


def test_snapshot_layers_against_independent_labels_and_contours(multi):
    """Each snapshot panel's boundary image is the label-change mask of the nearest-agent labels (computed here
    with a k-d tree on the pixel centres, 300 px across by default), drawn with y up; its contour lines lie on
    the target's Mahalanobis² levels of the 25/50/75 % regions."""
    from scipy.spatial import cKDTree

    from kltaichi.figures import snapshot_rows, snapshots

    fig = _quiet(snapshots, multi)
    x0, x1, y0, y1 = multi.scenario.workspace.extent
    nx = 300
    h = (x1 - x0) / nx
    ny = int(round((y1 - y0) / h))
    xs, ys = x0 + (np.arange(nx) + 0.5) * h, y0 + (np.arange(ny) + 0.5) * h
    X, Y = np.meshgrid(xs, ys)
    panels = [ax for ax in fig.axes if ax.get_title()]
    for ax, k in zip(panels, snapshot_rows(multi)):
        _, lab = cKDTree(multi.positions[k]).query(np.column_stack([X.ravel(), Y.ravel()]))
        lab = lab.reshape(ny, nx)
        edges = np.zeros((ny, nx), bool)
        edges[:, :-1] |= lab[:, :-1] != lab[:, 1:]
        edges[:-1, :] |= lab[:-1, :] != lab[1:, :]
        image, = ax.images
        data = image.get_array()
        assert data.shape == (ny, nx) and image.origin == "lower" and image.norm.vmin == 0
        shown = ~np.ma.getmaskarray(data) & (np.ma.getdata(data) > 0)
        assert np.array_equal(np.ma.getmaskarray(data), ~np.ma.getdata(data).astype(bool))  # only edges shown
        # ties between two agents at a pixel centre may go either way: allow a few pixels
        assert np.sum(shown != edges) <= 0.002 * edges.size and shown.sum() > 50
        s = multi.agent_steps[k]
        inv = np.linalg.inv(multi.Sigma_d[s])
        contour = [c for c in ax.collections if hasattr(c, "levels")][0]
        for level, path in zip(contour.levels, contour.get_paths()):
            v = path.vertices - multi.mu_d[s]
            m2 = np.einsum("ki,ij,kj->k", v, inv, v)
            assert len(v) > 20 and np.max(np.abs(m2 - level)) < 0.02 * level
        np.testing.assert_allclose(np.asarray(contour.get_edgecolor())[0][:3], _c("blue"), atol=1e-6)


def test_snapshot_figure_size_for_a_workspace_off_the_origin():
    from kltaichi.figures import snapshots

    tr = simulate(scenario(t_end=0.4, workspace__extent=[5.0, 155.0, 5.0, 125.0]))
    fig = _quiet(snapshots, tr, resolution=48)
    np.testing.assert_allclose(fig.get_size_inches(), [7.0, 7.0 * 120.0 / 150.0 + 0.3])
    assert fig.axes[0].get_xlim() == (5.0, 155.0) and fig.axes[0].get_ylim() == (5.0, 125.0)


@pytest.mark.parametrize("n, size", [(20, 28.0), (21, 600.0 / 21), (400, 2.0)])
def test_snapshot_marker_size_by_agent_count(n, size):
    """Start rings of 28 pt² up to 20 agents, then 600/n pt², at least 2; the agents' triangles 1.4 times that."""
    from kltaichi.figures import snapshots

    tr = simulate(scenario("scale_500", resolution=48, t_end=0.2, agents__count=n))
    ax = _quiet(snapshots, tr, resolution=32).axes[0]
    start, agents = [c for c in ax.collections if not hasattr(c, "levels")]
    assert len(start.get_offsets()) == n
    np.testing.assert_allclose(start.get_sizes(), size)
    np.testing.assert_allclose(agents.get_sizes(), 1.4 * size)


def test_write_figures_formats_directories_and_the_robot_figure(multi, tmp_path):
    """write_figures: every figure as DIR/<name>.png (or .pdf) in a directory it creates, the robots' figure only
    for a robot run, and any other format refused by name."""
    from kltaichi.figures import FIGURES, write_figures

    out = tmp_path / "a" / "b"
    paths = write_figures(multi, out)
    assert [p.name for p in paths] == [f"{name}.png" for name in FIGURES]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)
    header = paths[FIGURES.index("indices")].read_bytes()[16:24]  # the PNG's width and height: 3.5 × 2.6 in at 150 dpi
    assert (int.from_bytes(header[:4], "big"), int.from_bytes(header[4:], "big")) == (525, 390)
    robots = simulate(scenario("robots_50_unicycle", resolution=48, t_end=0.4, agents__count=6))
    paths = write_figures(robots, tmp_path / "r", fmt="pdf")
    assert [p.name for p in paths] == [f"{name}.pdf" for name in FIGURES] + ["safety.pdf"]
    assert all(p.read_bytes()[:5] == b"%PDF-" for p in paths)
    with pytest.raises(ValueError, match="figure format must be png or pdf, got 'svg'"):
        write_figures(multi, tmp_path / "s", fmt="svg")


def test_robot_record_rows_are_the_filters_results(monkeypatch):
    """The robots' record (docs/model.md §9), step by step against what the safety filter returned at that step:
    the mean and largest intervention ‖u_i − u⁰_i‖ and the slack; with no filter, zeros."""
    from kltaichi import robots

    results = []
    original = robots.SafetyFilter.apply

    def apply(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        results.append(out)
        return out

    monkeypatch.setattr(robots.SafetyFilter, "apply", apply)
    tr = simulate(scenario("robots_50_unicycle", resolution=64, t_end=1.0, agents__count=12, robots__radius=1.5,
                           robots__lookahead=0.5, safety__filter="centralised"))
    assert len(results) == len(np.asarray(tr.t)) > 1  # one filter call per recorded row (the control from it)
    mean = np.asarray(tr.filter_intervention_mean)
    largest = np.asarray(tr.filter_intervention_max)
    slack = np.asarray(tr.filter_slack)
    np.testing.assert_array_equal(mean, [np.mean(r.intervention) for r in results])
    np.testing.assert_array_equal(largest, [np.max(r.intervention) for r in results])
    np.testing.assert_array_equal(slack, [r.slack for r in results])
    assert largest.max() > 0 and np.all(largest >= mean)  # the filter acted
    monkeypatch.undo()
    free = simulate(scenario("robots_50_unicycle", resolution=64, t_end=0.4, agents__count=12, robots__radius=1.5,
                             robots__lookahead=0.5, safety__filter="none"))
    for key in ("filter_intervention_mean", "filter_intervention_max", "filter_slack"):
        assert np.all(np.asarray(free.arrays[key]) == 0.0), key
