"""The thesis's figure set for a recorded run (docs/model.md §7), written by ``kltaichi run`` and ``kltaichi figures``.

Figures read only a :class:`kltaichi.simulate.Trajectory`. Sized for a paper column (3.5 in wide, or
7 in for the two-column snapshot figure), labelled with units and the equations' symbols.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .geometry import confidence_radius2, ellipse_points
from .targets import density_levels
from .render import AGENT, AGENTS_ELLIPSE, CONTOUR_LEVELS, OKABE_ITO, TARGET, WALL

FIGURES = ("snapshots", "indices", "moments", "moment_errors", "distances")
#: Written too when the run has robots (a [robots] or [safety] section).
ROBOT_FIGURES = ("safety",)
#: Above this many agents, per-agent curves become a median and a 5–95% band.
MANY_AGENTS = 20


def _rgb(c):
    return tuple(np.asarray(c) / 255.0)


def _figure(width_in: float, height_in: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=150, layout="constrained")
    return fig


def _save(fig, path: Path) -> None:
    """Save atomically in the format the suffix names."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix[1:])


def snapshot_rows(trajectory, count: int = 4) -> list[int]:
    """Rows of the per-agent series at ``count`` snapshot times spread over the run (first and last
    included)."""
    T = len(trajectory.agent_steps)
    return sorted(set(int(round(v)) for v in np.linspace(0, T - 1, count)))


def snapshots(trajectory, rows=None, resolution: int = 300):
    """Four snapshots: agents, start points, Voronoi cells, target contours and 95% ellipse, the agents'
    own Gaussian as a dashed 95% ellipse (the thesis's snapshot figures)."""
    from .cells import VoronoiGrid

    tr = trajectory
    rows = rows or snapshot_rows(tr)
    extent = tr.scenario.workspace.extent
    xmin, xmax, ymin, ymax = extent
    grid = VoronoiGrid(extent, resolution)
    xs, ys = grid.pixel_centres()
    X, Y = np.meshgrid(xs, ys)
    fig = _figure(7.0, 7.0 * (ymax - ymin) / (xmax - xmin) + 0.3)
    axes = fig.subplots(2, 2, sharex=True, sharey=True).ravel()
    n = tr.positions.shape[1]
    size = 28 if n <= MANY_AGENTS else max(2.0, 600.0 / n)
    walls = tr.scenario.geometry.corridor().walls() if tr.scenario.geometry is not None else []
    schedule = tr.scenario.schedule()
    general = hasattr(schedule, "evaluate")
    obstacles = tr.scenario.free_space()
    steps = tr.agent_steps
    for ax, k in zip(axes, rows):
        s = steps[k]  # the step of per-agent row k, for the scalar series
        labels = grid.label(tr.positions[k], track=False)
        edges = np.zeros(labels.shape, bool)
        edges[:, :-1] |= labels[:, :-1] != labels[:, 1:]
        edges[:-1, :] |= labels[:-1, :] != labels[1:, :]
        ax.imshow(np.ma.masked_where(~edges, edges), extent=extent, origin="lower", cmap="gray_r", vmin=0,
                  vmax=1.6, interpolation="nearest", alpha=0.9)
        m2 = density_levels(schedule, X, Y, float(tr.t[s]), tr.mu_d[s], tr.Sigma_d[s])
        if general:  # a mixture or an image: its density as the background, its contours over it
            ax.imshow(np.exp(-0.5 * m2), extent=extent, origin="lower", cmap="Blues", vmin=-0.05, vmax=1.6,
                      interpolation="bilinear", zorder=-1)  # under the cell boundaries
        ax.contour(X, Y, m2, levels=[confidence_radius2(c) for c in CONTOUR_LEVELS], colors=[_rgb(TARGET)],
                   linewidths=0.6, alpha=0.7)
        for w, wall in enumerate(walls):
            ax.plot(*wall.T, color=_rgb(WALL), lw=2.0, label="walls" if w == 0 else None)
        if obstacles is not None:
            for o, outline in enumerate(obstacles.outlines()):
                ax.fill(*outline.T, color=_rgb(WALL), alpha=0.85, lw=0, zorder=2,
                        label="obstacles" if o == 0 else None)
        e = ellipse_points(tr.mu_d[s], tr.Sigma_d[s])
        ax.plot(*np.vstack([e, e[:1]]).T, color=_rgb(TARGET), lw=1.6,
                label="95% ellipse of the target's moments" if general else "target 95% ellipse")
        if np.linalg.det(tr.Sigma_P[s]) > 0:
            e = ellipse_points(tr.mu_P[s], tr.Sigma_P[s])
            ax.plot(*np.vstack([e, e[:1]]).T, color=_rgb(AGENTS_ELLIPSE), lw=1.4, ls="--",
                    label="agents' 95% ellipse")
        ax.scatter(*tr.positions[0].T, s=size, facecolors="none", edgecolors="black", linewidths=0.6,
                   label="start points")
        ax.scatter(*tr.positions[k].T, s=size * 1.4, marker="^", color=_rgb(AGENT), edgecolors="black",
                   linewidths=0.4, zorder=3, label="agents")
        ax.set_title(f"t = {tr.t[s]:.1f} s", fontsize=9)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in axes[2:]:
        ax.set_xlabel("x (length units)", fontsize=8)
    for ax in axes[::2]:
        ax.set_ylabel("y (length units)", fontsize=8)
    handles, labels_ = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels_, loc="outside lower center", ncol=4, fontsize=7, frameon=False)
    return fig


def indices(trajectory):
    """αH, βD and J = αH + βD against t, log scale (eqs. 4.8, 4.9, 4.11)."""
    tr, law = trajectory, trajectory.scenario.law
    fig = _figure(3.5, 2.6)
    ax = fig.subplots()
    if law.alpha > 0:
        ax.semilogy(tr.t, law.alpha * tr.H, color=_rgb(OKABE_ITO["green"]), label=r"$\alpha H$")
    if law.beta > 0:
        ax.semilogy(tr.t, law.beta * tr.D, color=_rgb(OKABE_ITO["vermillion"]), label=r"$\beta D$")
    ax.semilogy(tr.t, tr.J, color="black", lw=1.2, ls="--", label=r"$J = \alpha H + \beta D$")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("index value")
    ax.legend(fontsize=8, frameon=False)
    ax.grid(True, which="both", alpha=0.25)
    return fig


def moments(trajectory):
    """μ_P and the entries of Σ_P against μ_d and Σ_d (eq. 4.3)."""
    tr = trajectory
    fig = _figure(3.5, 4.2)
    top, bottom = fig.subplots(2, 1, sharex=True)
    colours = [_rgb(OKABE_ITO[c]) for c in ("blue", "vermillion", "green")]
    for i, name in enumerate("xy"):
        top.plot(tr.t, tr.mu_P[:, i], color=colours[i], label=rf"$\mu_{{P,{name}}}$")
        top.plot(tr.t, tr.mu_d[:, i], color=colours[i], ls="--", label=rf"$\mu_{{d,{name}}}$")
    top.set_ylabel("mean (length units)")
    top.legend(fontsize=7, ncol=2, frameon=False)
    for c, (i, j, name) in enumerate(((0, 0, "xx"), (0, 1, "xy"), (1, 1, "yy"))):
        bottom.plot(tr.t, tr.Sigma_P[:, i, j], color=colours[c], label=rf"$\Sigma_{{P,{name}}}$")
        bottom.plot(tr.t, tr.Sigma_d[:, i, j], color=colours[c], ls="--", label=rf"$\Sigma_{{d,{name}}}$")
    bottom.set_ylabel("covariance (length units²)")
    bottom.set_xlabel("t (s)")
    bottom.legend(fontsize=7, ncol=3, frameon=False)
    return fig


def moment_errors(trajectory):
    """‖μ_d − μ_P‖ and ‖Σ_d − Σ_P‖_F against t, log scale."""
    tr = trajectory
    fig = _figure(3.5, 2.6)
    ax = fig.subplots()
    ax.semilogy(tr.t, tr.mean_error, color=_rgb(OKABE_ITO["blue"]), label=r"$\|\mu_d - \mu_P\|$ (length)")
    ax.semilogy(tr.t, tr.cov_error, color=_rgb(OKABE_ITO["vermillion"]),
                label=r"$\|\Sigma_d - \Sigma_P\|_F$ (length²)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error")
    ax.legend(fontsize=8, frameon=False)
    ax.grid(True, which="both", alpha=0.25)
    return fig


def distances(trajectory):
    """Each agent's distance to c_iᴴ, c_iᴰ and c̃_i against t, log scale; for many agents the median and a
    5–95% band."""
    tr = trajectory
    panels = [("dist_cH", r"$\|p_i - c_i^H\|$"), ("dist_cD", r"$\|p_i - c_i^D\|$"),
              ("dist_ct", r"$\|p_i - \tilde c_i\|$")]
    if tr.scenario.law.beta == 0:
        panels = [panels[0], panels[2]]
    fig = _figure(3.5, 1.7 * len(panels) + 0.4)
    axes = np.atleast_1d(fig.subplots(len(panels), 1, sharex=True))
    n = tr.positions.shape[1]
    floor = 1e-12
    t = tr.t_agents
    for ax, (key, label) in zip(axes, panels):
        d = np.maximum(tr.arrays[key], floor)
        if n <= MANY_AGENTS:
            colours = [np.array(OKABE_ITO[c]) / 255 for c in OKABE_ITO]
            for i in range(n):
                ax.semilogy(t, d[:, i], lw=0.8, color=colours[i % len(colours)])
        else:
            lo, med, hi = np.percentile(d, [5, 50, 95], axis=1)
            ax.fill_between(t, lo, hi, color=_rgb(OKABE_ITO["sky"]), alpha=0.5, lw=0, label="5–95% of agents")
            ax.semilogy(t, med, color=_rgb(OKABE_ITO["blue"]), lw=1.2, label="median")
            ax.set_yscale("log")
            ax.legend(fontsize=7, frameon=False)
        ax.set_ylabel(label + " (length)", fontsize=8)
        ax.grid(True, which="both", alpha=0.25)
    axes[-1].set_xlabel("t (s)")
    return fig


def safety(trajectory):
    """Robots (docs/model.md §9): the closest pair over 2r (below 1 is a collision), the safety filter's
    intervention ‖u_i − u_i⁰‖ (mean and largest over the robots) and, per step, collisions, boundary
    violations and actuator saturations."""
    tr = trajectory
    r = tr.scenario.robot_radius
    fig = _figure(3.5, 5.0)
    top, middle, bottom = fig.subplots(3, 1, sharex=True)
    t = np.asarray(tr.t)
    if r > 0:
        top.plot(t, np.asarray(tr.min_pair_distance) / (2 * r), color=_rgb(OKABE_ITO["blue"]), lw=1.0,
                 label="closest pair / 2r")
        top.axhline(1.0, color=_rgb(OKABE_ITO["vermillion"]), lw=1.0, ls="--", label="contact (2r)")
        top.set_ylabel("distance / 2r")
    else:
        top.plot(t, tr.min_pair_distance, color=_rgb(OKABE_ITO["blue"]), lw=1.0, label="closest pair")
        top.set_ylabel("distance (length)")
    top.legend(fontsize=7, frameon=False)
    middle.plot(t, tr.filter_intervention_max, color=_rgb(OKABE_ITO["vermillion"]), lw=0.8, label="largest")
    middle.plot(t, tr.filter_intervention_mean, color=_rgb(OKABE_ITO["blue"]), lw=1.0, label="mean")
    middle.set_ylabel(r"$\|u_i - u_i^0\|$ (length/s)", fontsize=8)
    middle.legend(fontsize=7, frameon=False, title=f"filter: {tr.scenario.safety_filter}", title_fontsize=7)
    for key, label, colour in (("collision_count", "collisions (pairs)", "vermillion"),
                               ("boundary_violations", "boundary violations", "orange"),
                               ("actuator_saturations", "actuator saturations", "green")):
        bottom.step(t, tr.arrays[key], where="post", color=_rgb(OKABE_ITO[colour]), lw=1.0, label=label)
    bottom.set_ylabel("per step")
    bottom.set_xlabel("t (s)")
    bottom.legend(fontsize=7, frameon=False)
    for ax in (top, middle, bottom):
        ax.grid(True, alpha=0.25)
    return fig


def write_figures(trajectory, directory, fmt: str = "png") -> list[Path]:
    """Write every figure of :data:`FIGURES` as ``DIR/<name>.<fmt>`` (png or pdf), and for robots
    :data:`ROBOT_FIGURES`; return the paths."""
    if fmt not in ("png", "pdf"):
        raise ValueError(f"figure format must be png or pdf, got {fmt!r}")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    names = FIGURES + (ROBOT_FIGURES if "collision_count" in trajectory.arrays else ())
    for name in names:
        fig = globals()[name](trajectory)
        path = d / f"{name}.{fmt}"
        _save(fig, path)
        paths.append(path)
    return paths
