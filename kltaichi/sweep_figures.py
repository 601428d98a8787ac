"""Figures of a sweep, from its results.csv rows.

For each numeric axis: each convergence metric and the step time against the axis (log-log when the axis
spans ≥ 10×), the median over repeats as a line, their range as a band, and a fitted power law y ∝ x^a (least
squares in log-log over every finished member) whose exponent and 95% confidence interval are in the legend.
For two axes: heat maps of the final J and of J's settling time over the grid of axis values.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

#: (column, label) of the scalars plotted against each axis. The step time leaves out each run's first step, which
#: builds the kernels in the first run of a worker process and not in the next ones (ms_per_step when a run has no
#: later step).
METRICS = (("ms_per_later_step", "ms per step after the first"), ("t_D", "first t with D ≤ 1e-3 (s)"),
           ("t_centroid", "first t with mean ‖p − c̃‖ ≤ 1% cell radius (s)"), ("t_J_settled", "J settled (s)"),
           ("H_times_n", "final H·n"), ("J", "final J"))
#: Two-sided 97.5% quantiles of Student's t for 1..30 degrees of freedom (beyond: the normal 1.96).
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def _number(v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def power_law(x, y):
    """(a, half-width of its 95% CI, c) of y ≈ c·x^a by least squares on log y against log x; None if fewer
    than 3 positive points or fewer than 2 distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = (x > 0) & (y > 0)
    x, y = np.log(x[keep]), np.log(y[keep])
    if len(x) < 3 or len(np.unique(x)) < 2:
        return None
    A = np.column_stack([x, np.ones_like(x)])
    coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = len(x) - 2
    resid = y - A @ coef
    s2 = float(resid @ resid) / dof if dof > 0 else 0.0
    se = math.sqrt(s2 / float(((x - x.mean()) ** 2).sum())) if dof > 0 else math.inf
    q = T975[dof - 1] if 0 < dof <= len(T975) else 1.96
    return float(coef[0]), q * se, float(math.exp(coef[1]))


def _metric(row: dict, key: str):
    value = _number(row.get(key))
    return _number(row.get("ms_per_step")) if value is None and key == "ms_per_later_step" else value


def numeric_axes(axes: dict) -> list[str]:
    return [k for k, v in axes.items() if all(_number(x) is not None and not isinstance(x, bool) for x in v)]


def axis_figure(rows: list[dict], axis: str):
    """Every metric against one numeric axis (median and range over the other axes' values and repeats)."""
    from .figures import OKABE_ITO, _figure, _rgb

    ok = [r for r in rows if r.get("status") == "ok"]
    xs = sorted({_number(r[axis]) for r in ok if _number(r[axis]) is not None})
    span = (max(xs) / min(xs)) if xs and min(xs) > 0 else 1.0
    fig = _figure(7.0, 2.0 * math.ceil(len(METRICS) / 2) + 0.3)
    axes = fig.subplots(math.ceil(len(METRICS) / 2), 2).ravel()
    for ax, (key, label) in zip(axes, METRICS):
        pts = [(_number(r[axis]), _metric(r, key)) for r in ok]
        pts = [(x, y) for x, y in pts if x is not None and y is not None]
        if not pts:
            ax.text(0.5, 0.5, "never reached" if key.startswith("t_") else "no data", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8)
        else:
            px = np.array([p[0] for p in pts])
            py = np.array([p[1] for p in pts])
            ux = np.array(sorted(set(px)))
            med = np.array([np.median(py[px == u]) for u in ux])
            lo = np.array([np.min(py[px == u]) for u in ux])
            hi = np.array([np.max(py[px == u]) for u in ux])
            ax.fill_between(ux, lo, hi, color=_rgb(OKABE_ITO["sky"]), alpha=0.45, lw=0, label="range")
            ax.plot(ux, med, "o-", color=_rgb(OKABE_ITO["blue"]), ms=3, lw=1.2, label="median")
            fit = power_law(px, py)
            if fit is not None and span >= 10 and np.all(py > 0):
                a, ci, c = fit
                grid = np.geomspace(ux.min(), ux.max(), 50)
                ax.plot(grid, c * grid ** a, "--", color=_rgb(OKABE_ITO["vermillion"]), lw=1,
                        label=f"∝ x^{a:.2f} ± {ci:.2f} (95%)")
            if span >= 10 and np.all(py > 0):
                ax.set_xscale("log")
                ax.set_yscale("log")
            ax.legend(fontsize=6, frameon=False)
        ax.set_title(label, fontsize=8)
        ax.set_xlabel(axis, fontsize=7)
        ax.tick_params(which="both", labelsize=6)
        ax.grid(True, which="both", alpha=0.25)
    for ax in axes[len(METRICS):]:
        ax.set_visible(False)
    return fig


def heatmap_figure(rows: list[dict], axes_keys: list[str], axes_values: dict):
    """Final J and J's settling time over two axes (median over repeats)."""
    from .figures import _figure

    kx, ky = axes_keys
    vx, vy = list(axes_values[kx]), list(axes_values[ky])
    fig = _figure(7.0, 3.2)
    for ax, (key, label) in zip(fig.subplots(1, 2), (("J", "final J"), ("t_J_settled", "J settled (s)"))):
        grid = np.full((len(vy), len(vx)), np.nan)
        for i, x in enumerate(vx):
            for j, y in enumerate(vy):
                vals = [_number(r.get(key)) for r in rows if r.get("status") == "ok"
                        and _number(r[kx]) == _number(x) and _number(r[ky]) == _number(y)]
                vals = [v for v in vals if v is not None]
                if vals:
                    grid[j, i] = float(np.median(vals))
        finite = grid[np.isfinite(grid)]
        norm = None
        if finite.size and finite.min() > 0 and finite.max() >= 10 * finite.min():  # a wide range: log colours
            from matplotlib.colors import LogNorm

            norm = LogNorm(finite.min(), finite.max())
        image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", norm=norm)
        ax.set_xticks(range(len(vx)), [f"{v:g}" for v in vx], fontsize=6)
        ax.set_yticks(range(len(vy)), [f"{v:g}" for v in vy], fontsize=6)
        ax.set_xlabel(kx, fontsize=7)
        ax.set_ylabel(ky, fontsize=7)
        ax.set_title(label + " (blank: failed or never)", fontsize=8)
        fig.colorbar(image, ax=ax, shrink=0.85).ax.tick_params(labelsize=6)
    return fig


def _heatmap(axes: dict, mode: str) -> bool:
    return len(axes) == 2 and len(numeric_axes(axes)) == 2 and mode == "product"


def figure_names(axes: dict, mode: str, fmt: str = "png") -> list[str]:
    """The file names :func:`write_sweep_figures` writes for a sweep over ``axes`` in ``mode``."""
    names = [f"sweep_{axis.replace('.', '_')}.{fmt}" for axis in numeric_axes(axes)]
    return names + ([f"sweep_heatmap.{fmt}"] if _heatmap(axes, mode) else [])


def write_sweep_figures(directory, axes: dict, mode: str, rows: list[dict], fmt: str = "png") -> list[Path]:
    """Write the figures of a sweep over ``axes`` (dotted key → values) into ``directory``; returns their paths."""
    from .atomic import atomic_path

    directory = Path(directory)
    rows = [{k: (str(v) if v is not None else "") for k, v in r.items()} for r in rows]
    paths = []
    numeric = numeric_axes(axes)
    figures = [(name, axis_figure(rows, axis)) for name, axis in zip(figure_names(axes, mode, fmt), numeric)]
    if _heatmap(axes, mode):
        figures.append((figure_names(axes, mode, fmt)[-1], heatmap_figure(rows, numeric, axes)))
    import matplotlib.pyplot as plt

    for name, fig in figures:
        path = directory / name
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=200)
        plt.close(fig)
        paths.append(path)
    return paths
