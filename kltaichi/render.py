"""Headless MP4 animations of a saved run, drawn straight from the engine's label field.

Matplotlib draws the static parts once (frame, axis ticks and labels, legend); every frame's
content is rasterised with vectorised NumPy into the axes' pixel rectangle: the target density as a
shade and its confidence contours, the Voronoi cell boundaries from the label image (the engine labels a
grid whose pixels are the plot's pixels), the confidence ellipses, start points, trails and agent
markers. Frames stream to ffmpeg (libx264, yuv420p) one at a time; none are kept in memory.

Colours are the Okabe–Ito palette, which reads for colour-blind viewers.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .geometry import confidence_radius2, ellipse_points  # noqa: F401 (re-exported)
from .targets import density_levels
from .progress import Progress

OKABE_ITO = {"orange": (230, 159, 0), "sky": (86, 180, 233), "green": (0, 158, 115), "yellow": (240, 228, 66),
             "blue": (0, 114, 178), "vermillion": (213, 94, 0), "purple": (204, 121, 167), "black": (0, 0, 0)}
BOUNDARY = (70, 70, 70)
AGENT = OKABE_ITO["vermillion"]
AGENT_EDGE = (60, 25, 0)
TARGET = OKABE_ITO["blue"]
AGENTS_ELLIPSE = OKABE_ITO["vermillion"]
TRAIL = OKABE_ITO["orange"]
CURSOR = (90, 90, 90)
START = (0, 0, 0)
WALL = (40, 40, 40)
SIZES = {"1280x720": (1280, 720), "1920x1080": (1920, 1080)}
#: Frame sizes ``render --size`` accepts: even (H.264 yuv420p), from 320x240 to 3840x2160.
SIZE_LIMITS = ((320, 3840), (240, 2160))
#: Confidence levels of the thin target contours; the 95% ellipse is drawn thick.
CONTOUR_LEVELS = (0.25, 0.5, 0.75)


@dataclass(frozen=True)
class Layout:
    """Where the workspace sits in a frame: the plot rectangle [col0, col0+width) × [row0, row0+height)."""

    size: tuple[int, int]
    col0: int
    row0: int
    width: int
    height: int


class _Glyphs:
    """A monospace bitmap font rendered once by matplotlib, for per-frame captions without matplotlib."""

    CHARS = "0123456789.+-e=tHDJβαs ,()x"

    def __init__(self, size_px: int):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.height = int(size_px * 1.5)
        self.width = int(size_px * 0.62) + 1
        self.masks = {}
        for ch in self.CHARS:
            fig = Figure(figsize=(self.width / 100, self.height / 100), dpi=100)
            canvas = FigureCanvasAgg(fig)
            fig.text(0.0, 0.25, ch, fontsize=size_px * 0.72, family="DejaVu Sans Mono", color="black")
            canvas.draw()
            rgba = np.asarray(canvas.buffer_rgba())
            self.masks[ch] = 1.0 - rgba[..., 0].astype(np.float32) / 255.0

    def draw(self, frame: np.ndarray, text: str, row: int, col: int, colour=(0, 0, 0)) -> None:
        colour = np.asarray(colour, np.float32)
        for k, ch in enumerate(text):
            mask = self.masks.get(ch)
            if mask is None:
                continue
            c0 = col + k * self.width
            region = frame[row:row + self.height, c0:c0 + self.width]
            m = mask[:region.shape[0], :region.shape[1], None]
            region[...] = (region * (1 - m) + colour * m).astype(np.uint8)


def _live_panels(fig, W, H, left_px, series, scale):
    """The plots beside the workspace (drawn once; only the time cursor moves): αH, βD and J, and the moment
    errors, against t on log scales. Returns the axes."""
    t = series["t"]
    x0 = left_px / W + 0.06
    width = 0.955 - x0
    axes = []
    for k, (bottom, curves, ylabel) in enumerate(((0.355, series["objective"], "αH, βD, J"),
                                                  (0.09, series["errors"], "moment errors"))):
        ax = fig.add_axes([x0, bottom, width, 0.17])
        for label, y, colour in curves:
            y = np.asarray(y, float)
            keep = np.isfinite(y) & (y > 0)
            if keep.any():
                ax.semilogy(t[keep], y[keep], color=np.array(colour) / 255, lw=1.3 * scale, label=label)
        ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1)
        ax.set_ylabel(ylabel, fontsize=8 * scale)
        ax.tick_params(labelsize=7 * scale, which="both")
        ax.grid(True, which="major", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7 * scale, frameon=False, loc="upper right", ncol=3)
        if k == 1:
            ax.set_xlabel("t (s)", fontsize=8 * scale)
        axes.append(ax)
    return axes


def _static_background(size, extent, title: str, legend: list[tuple[str, tuple, str]], series=None):
    """The frame's static parts drawn by matplotlib once; returns (RGB image, Layout), and with ``series``
    (see :func:`_live_panels`) also the panels' pixel boxes [(col0, col1, row0, row1)] for the cursor."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    W, H = size
    scale = H / 720.0
    fig = Figure(figsize=(W / 100, H / 100), dpi=100, facecolor="white")
    canvas = FigureCanvasAgg(fig)
    xmin, xmax, ymin, ymax = extent
    aspect = (ymax - ymin) / (xmax - xmin)
    plot_h = 0.80 * H
    plot_w = plot_h / aspect
    if plot_w > 0.62 * W:
        plot_w = 0.62 * W
        plot_h = plot_w * aspect
    left, bottom = 0.075 * W, 0.09 * H
    ax = fig.add_axes([left / W, bottom / H, plot_w / W, plot_h / H])
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_xlabel("x (length units)", fontsize=11 * scale)
    ax.set_ylabel("y (length units)", fontsize=11 * scale)
    ax.tick_params(labelsize=9 * scale)
    ax.set_facecolor("white")
    fig.text(left / W, 0.955, title, fontsize=13 * scale, weight="bold")
    handles = [Line2D([], [], color=np.array(c) / 255, linestyle=ls, marker=m, markerfacecolor=mf,
                      markeredgecolor=np.array(c) / 255, linewidth=lw, markersize=8 * scale, label=label)
               for label, c, (ls, m, mf, lw) in legend]
    fig.legend(handles=handles, loc="upper left", bbox_to_anchor=((left + plot_w) / W + 0.03, (bottom + plot_h) / H),
               fontsize=10 * scale, frameon=False, ncol=2 if series is not None else 1)
    panels = _live_panels(fig, W, H, left + plot_w, series, scale) if series is not None else []
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    # the axes' pixel rectangle (rows counted from the top)
    bbox = ax.get_window_extent()
    col0, col1 = int(round(bbox.x0)) + 1, int(round(bbox.x1)) - 1
    row0, row1 = H - int(round(bbox.y1)) + 1, H - int(round(bbox.y0)) - 1
    layout = Layout(size=(W, H), col0=col0, row0=row0, width=col1 - col0, height=row1 - row0)
    if series is None:
        return rgb, layout
    boxes = []
    for p in panels:
        b = p.get_window_extent()
        boxes.append((int(round(b.x0)), int(round(b.x1)), H - int(round(b.y1)), H - int(round(b.y0))))
    return rgb, layout, boxes


#: The smallest marker half-size, pixels (a 5-pixel triangle stays legible).
MIN_MARKER = 2


def nearest_neighbour_distances(points: np.ndarray) -> np.ndarray:
    """Each point's distance to its nearest other point (inf for a single point), exactly: the points sorted
    by x are compared at offsets 1, 2, … until no remaining x-gap is below any point's best distance."""
    n = len(points)
    best = np.full(n, np.inf)
    if n < 2:
        return best
    order = np.argsort(points[:, 0], kind="stable")
    p = points[order]
    out = np.full(n, np.inf)
    for k in range(1, n):
        gap = p[k:, 0] - p[:-k, 0]
        live = gap < np.maximum(out[:-k], out[k:])
        if not live.any():
            break
        d = np.hypot(gap, p[k:, 1] - p[:-k, 1])
        np.minimum(out[:-k], np.where(live, d, np.inf), out=out[:-k])
        np.minimum(out[k:], np.where(live, d, np.inf), out=out[k:])
    best[order] = out
    return best


def _triangle_offsets(radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel offsets (rows, cols) of a filled upward triangle and of its outline, for stamping markers."""
    r = max(2, radius)
    rows, cols = np.mgrid[-r:r + 1, -r:r + 1]
    # inside the triangle with apex (−r, 0) and base from (r, −r) to (r, r)
    inside = (rows <= r) & (np.abs(cols) <= (rows + r) / 2.0 + 0.5)
    edge = inside & ~((rows <= r - 1) & (np.abs(cols) <= (rows + r) / 2.0 - 0.8))
    return rows[inside & ~edge], cols[inside & ~edge], rows[edge], cols[edge]


def _disc_offsets(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel offsets of a filled disc of ``radius`` pixels (its inside, then its one-pixel rim)."""
    R = int(np.ceil(radius)) + 1
    rows, cols = np.mgrid[-R:R + 1, -R:R + 1]
    d = np.hypot(rows, cols)
    inside = d <= radius
    rim = inside & (d > radius - 1.0)
    return rows[inside & ~rim], cols[inside & ~rim], rows[rim], cols[rim]


def _disc_ring(radius: int) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.mgrid[-radius - 1:radius + 2, -radius - 1:radius + 2]
    d = np.hypot(rows, cols)
    ring = np.abs(d - radius) <= 0.6
    return rows[ring], cols[ring]


class FrameRenderer:
    """Draws the frames of a :class:`kltaichi.simulate.Trajectory` (call :meth:`frame` with a row index)."""

    def __init__(self, trajectory, size=(1280, 720), trails: bool = False, tint_cells: bool = False,
                 trail_seconds: float = 8.0, every: int = 1):
        from .cells import VoronoiGrid

        self.tr = trajectory
        self.steps = trajectory.agent_steps  # step of each per-agent row (frames are per-agent rows)
        self.every = every
        self._previous_row = None
        self.trails, self.tint_cells, self.trail_seconds = trails, tint_cells, float(trail_seconds)
        scenario = trajectory.scenario
        self.extent = scenario.workspace.extent
        law = scenario.law
        n = trajectory.positions.shape[1]
        legend = [("Voronoi cell boundaries", BOUNDARY, ("-", "", "none", 1.2)),
                  ("target density, 25/50/75% contours", TARGET, ("-", "", "none", 0.8)),
                  ("target 95% ellipse", TARGET, ("-", "", "none", 2.5)),
                  ("agents' Gaussian, 95% ellipse", AGENTS_ELLIPSE, ("--", "", "none", 2.0)),
                  ("start points", START, ("", "o", "none", 0)),
                  (("agents", AGENT, ("", "^", np.array(AGENT) / 255, 0)) if scenario.robot_radius <= 0 else
                   (f"robots, radius {scenario.robot_radius:g} (to scale)", AGENT, ("", "o", np.array(AGENT) / 255, 0)))]
        if trails:
            legend.append(("trails", TRAIL, ("-", "", "none", 1.5)))
        general = scenario.target.kind in ("mixture", "image")
        if general:
            legend[1:3] = [("density contours at ¼, ½, ¾ of peak", TARGET, ("-", "", "none", 0.8)),
                           ("target moments' 95% ellipse", TARGET, ("-", "", "none", 2.5))]
        if scenario.free_space() is not None:
            legend.append(("obstacles", WALL, ("", "s", np.array(WALL) / 255, 0)))
        self.walls = []
        if scenario.geometry is not None:
            legend.append(("walls", WALL, ("-", "", "none", 3.0)))
            self.walls = scenario.geometry.corridor().walls(samples_per_unit=8.0)
        title = (f"{scenario.name}: {n} agents, {law.kind} law, α = {law.alpha:g}, β = {law.beta:g}, "
                 f"k = {law.gain:g}")
        t = np.asarray(trajectory.t, float)
        series = {"t": t,
                  "objective": [("αH", law.alpha * np.asarray(trajectory.H), OKABE_ITO["green"]),
                                ("βD", law.beta * np.asarray(trajectory.D), OKABE_ITO["vermillion"]),
                                ("J", np.asarray(trajectory.J), (0, 0, 0))],
                  "errors": [("‖μ_d − μ_P‖", np.asarray(trajectory.mean_error), OKABE_ITO["blue"]),
                             ("‖Σ_d − Σ_P‖", np.asarray(trajectory.cov_error), OKABE_ITO["vermillion"])]}
        self.background, self.layout, self.panels = _static_background(size, self.extent, title, legend, series)
        self._t_span = (float(t[0]), float(t[-1]) if t[-1] > t[0] else float(t[0]) + 1.0)
        L = self.layout
        xmin, xmax, ymin, ymax = self.extent
        # The engine labels a grid whose pixels are the plot's pixels: resolution = plot width.
        self.grid = VoronoiGrid((xmin, xmax, ymin, ymax), L.width)
        self.ny, self.nx = self.grid.ny, self.grid.nx
        xs, ys = self.grid.pixel_centres()
        self.X = xs[None, :].astype(np.float32)
        self.Y = ys[::-1, None].astype(np.float32)  # image rows run top to bottom
        self.schedule = scenario.schedule()
        self.general = hasattr(self.schedule, "evaluate")  # a mixture or an image target
        obstacles = scenario.free_space()
        self.obstacle_mask = (None if obstacles is None else
                              obstacles.contains(np.column_stack([np.broadcast_to(self.X, (self.ny, self.nx)).ravel(),
                                                                  np.broadcast_to(self.Y, (self.ny, self.nx)).ravel()])
                                                 ).reshape(self.ny, self.nx))
        self.glyphs = _Glyphs(int(20 * size[1] / 720))
        self.px_per_unit = L.width / (xmax - xmin)
        marker = self._marker_radius(trajectory.positions[-1], 9 * size[1] / 720)
        self.max_marker = max(MIN_MARKER, int(round(9 * size[1] / 720)))
        self.tri_fill_r, self.tri_fill_c, self.tri_edge_r, self.tri_edge_c = _triangle_offsets(marker)
        self.ring_r, self.ring_c = _disc_ring(max(2, marker - 2))
        self.start_px = self.to_pixels(trajectory.positions[0])
        #: robots of a radius are drawn to scale (radius in pixels), points as triangles (None)
        radius = scenario.robot_radius
        self.robot_px = max(2.0, radius * self.px_per_unit) if radius > 0 else None
        self._disc = _disc_offsets(self.robot_px) if self.robot_px is not None else None
        # lookup tables over the Mahalanobis² range [0, m2_max): the density shade φ/φ(μ) = exp(−m²/2)
        # blended from white to sky blue, and the index of the confidence band (for contour lines)
        self._bins, self._m2_max = 4096, 40.0
        m2 = (np.arange(self._bins) + 0.5) * self._m2_max / self._bins
        # the density φ/φ(μ) = exp(−m²/2) through a perceptually ordered sequential map (matplotlib's
        # "Blues"), from near white in the tails to a mid blue at the mean: visible, and the cells stay legible
        import matplotlib

        blues = matplotlib.colormaps["Blues"]
        shade = 255.0 * blues(0.04 + 0.56 * np.exp(-0.5 * m2))[:, :3]
        contour_colour = np.array(TARGET) * 0.5 + 255 * 0.5
        self._lut = np.vstack([shade, contour_colour, BOUNDARY]).astype(np.uint8)  # codes: bins, +0, +1
        self._band_lut = np.searchsorted([confidence_radius2(c) for c in CONTOUR_LEVELS], m2).astype(np.int8)

    def _marker_radius(self, final: np.ndarray, largest: float) -> int:
        """Marker half-size in pixels: 40% of the median distance between neighbouring agents at the end
        (where they are densest), between 2 and ``largest``."""
        n = len(final)
        if n < 2:
            return int(largest)
        sample = final[np.random.default_rng(0).choice(n, min(n, 2000), replace=False)]
        d = np.linalg.norm(sample[:, None, :] - final[None, :, :], axis=-1)
        d[d == 0] = np.inf
        nearest = np.median(d.min(axis=1)) * self.px_per_unit
        return int(max(2, min(largest, round(0.4 * nearest))))

    # ---------------------------------------------------------------- coordinates
    def to_pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Workspace points (k, 2) → (rows, cols) inside the plot image (floats)."""
        xmin, xmax, ymin, ymax = self.extent
        cols = (points[:, 0] - xmin) / (xmax - xmin) * self.nx
        rows = (ymax - points[:, 1]) / (ymax - ymin) * self.ny
        return rows, cols

    def _stamp(self, img, rows, cols, dr, dc, colour):
        r = (np.round(rows).astype(np.int64)[:, None] + dr[None, :]).ravel()
        c = (np.round(cols).astype(np.int64)[:, None] + dc[None, :]).ravel()
        ok = (r >= 0) & (r < img.shape[0]) & (c >= 0) & (c < img.shape[1])
        img[r[ok], c[ok]] = colour

    def _curve(self, img, points, colour, thickness=2, dash: int = 0):
        rows, cols = self.to_pixels(points)
        if dash:
            keep = (np.arange(len(rows)) // dash) % 2 == 0
            rows, cols = rows[keep], cols[keep]
        offs = np.arange(thickness) - (thickness - 1) // 2
        dr, dc = np.meshgrid(offs, offs)
        self._stamp(img, rows, cols, dr.ravel(), dc.ravel(), colour)

    def _trails(self, img, k: int) -> None:
        """Each agent's path over the last ``trail_seconds`` as an anti-aliased polyline that fades with age:
        every segment between consecutive recorded positions is sampled at ≤ ½ pixel spacing (so the line is
        connected however fast the agent moves) and each sample is spread over its four nearest pixels by its
        fractional position (bilinear weights), with opacity falling linearly from the present to the tail."""
        tr = self.tr
        times = np.asarray(tr.t_agents)
        lo = int(np.searchsorted(times, times[k] - self.trail_seconds, side="left"))
        if k - lo < 1:
            return
        rows, cols = self.to_pixels(np.asarray(tr.positions[lo:k + 1]).reshape(-1, 2))
        n = tr.positions.shape[1]
        rows, cols = rows.reshape(k + 1 - lo, n), cols.reshape(k + 1 - lo, n)
        age = (times[k] - times[lo:k + 1]) / max(self.trail_seconds, 1e-12)  # 0 now, 1 at the tail
        r0, r1, c0, c1 = rows[:-1], rows[1:], cols[:-1], cols[1:]
        steps = np.maximum(1, np.ceil(2 * np.maximum(np.abs(r1 - r0), np.abs(c1 - c0))).astype(int))
        total = int(steps.sum())
        if total > 4_000_000:  # a pathological jump: skip rather than allocate without bound
            return
        seg = np.repeat(np.arange(steps.size), steps.ravel())
        frac = (np.arange(total) - np.repeat(np.cumsum(steps.ravel()) - steps.ravel(), steps.ravel())) / \
            np.repeat(steps.ravel(), steps.ravel())
        R = r0.ravel()[seg] + frac * (r1 - r0).ravel()[seg] - 0.5
        C = c0.ravel()[seg] + frac * (c1 - c0).ravel()[seg] - 0.5
        a_seg = np.repeat(age[:-1], n)[seg] + frac * (np.repeat(age[1:], n) - np.repeat(age[:-1], n))[seg]
        alpha = 0.9 * np.clip(1.0 - a_seg, 0.0, 1.0)
        cover = np.zeros(img.shape[:2], np.float32)
        half = 0.5 * max(1.0, round(self.layout.size[1] / 720))  # the line is about 2 px wide at 720p
        for off_r, off_c in ((-half, -half), (-half, half), (half, -half), (half, half)):
            fr, fc = np.floor(R + off_r).astype(np.int64), np.floor(C + off_c).astype(np.int64)
            wr, wc = R + off_r - fr, C + off_c - fc
            for dr, dc, w in ((0, 0, (1 - wr) * (1 - wc)), (1, 0, wr * (1 - wc)), (0, 1, (1 - wr) * wc),
                              (1, 1, wr * wc)):
                rr, cc = fr + dr, fc + dc
                ok = (rr >= 0) & (rr < img.shape[0]) & (cc >= 0) & (cc < img.shape[1])
                np.maximum.at(cover, (rr[ok], cc[ok]), (w * alpha)[ok].astype(np.float32))
        cover = np.minimum(cover * 1.8, 1.0)[..., None]  # opaque along the line's middle at the trail's front
        img[...] = (img * (1 - cover) + np.asarray(TRAIL, np.float32) * cover).astype(np.uint8)

    # ---------------------------------------------------------------- one frame
    def labels(self, k: int) -> np.ndarray:
        """The engine's label image for row k, flipped to image orientation (row 0 at the top)."""
        if self.tint_cells:
            s = self.steps[k]
            cells = self.grid.integrate(self._cell_points(k), self.tr.mu_d[s], self.tr.Sigma_d[s])
            self._mass = cells.mass
            return cells.labels[::-1]
        # consecutive frames: labels tracked from the previous frame's (see VoronoiGrid.label)
        return self.grid.label(self._cell_points(k), track=self._previous_row == k - self.every)[::-1]

    def _cell_points(self, k: int) -> np.ndarray:
        """The points whose Voronoi cells row k shows: those the law steered (look-ahead or measured points of
        robots, ``law_positions``), else the agents' positions."""
        series = self.tr.law_positions if "law_positions" in self.tr.arrays else self.tr.positions
        return np.asarray(series[k])

    def plot_image(self, k: int) -> np.ndarray:
        """The plot rectangle's RGB content (ny, nx, 3) at record row k."""
        tr = self.tr
        s = self.steps[k]  # the step of per-agent row k, for the scalar series
        labels = self.labels(k)
        mean, cov = tr.mu_d[s], tr.Sigma_d[s]
        if self.general:  # a mixture or an image: −2 ln(φ/φ_max) in place of the Mahalanobis² (docs/model.md §8)
            m2 = np.minimum(density_levels(self.schedule, self.X, self.Y, float(tr.t[s]), mean, cov),
                            self._m2_max).astype(np.float32)
        else:
            inv = np.linalg.inv(cov).astype(np.float32)
            ex, ey = self.X[0] - np.float32(mean[0]), self.Y[:, 0] - np.float32(mean[1])
            # Mahalanobis² (ny, nx) of the target, as two rank-one terms and an outer product
            m2 = np.add.outer(inv[1, 1] * ey * ey, inv[0, 0] * ex * ex)
            m2 += np.float32(2.0 * inv[0, 1]) * np.outer(ey, ex)
        # One lookup per pixel: code = quantised Mahalanobis² (density shade), or CONTOUR / CELL_EDGE
        idx = np.minimum(m2 * np.float32(self._bins / self._m2_max), self._bins - 1).astype(np.int32)
        band = np.take(self._band_lut, idx)
        contour = np.zeros(band.shape, bool)
        contour[:, :-1] |= band[:, :-1] != band[:, 1:]
        contour[:-1, :] |= band[:-1, :] != band[1:, :]
        cell_edge = np.zeros(labels.shape, bool)
        cell_edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
        cell_edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
        code = np.where(cell_edge, self._bins + 1, np.where(contour, self._bins, idx))
        img = np.take(self._lut, code, axis=0)
        if self.tint_cells:
            t = (self._mass / max(float(self._mass.max()), 1e-300)).astype(np.float32)[labels][..., None]
            t *= ~cell_edge[..., None]
            img = (img * (1 - 0.35 * t) + np.array(OKABE_ITO["yellow"], np.float32) * 0.35 * t).astype(np.uint8)
        thick = max(2, round(self.layout.height / 300))
        self._curve(img, ellipse_points(mean, cov, 0.95, 1440), TARGET, thickness=thick)
        if np.all(np.isfinite(tr.Sigma_P[s])) and np.linalg.det(tr.Sigma_P[s]) > 0:
            self._curve(img, ellipse_points(tr.mu_P[s], tr.Sigma_P[s], 0.95, 1440), AGENTS_ELLIPSE,
                        thickness=thick, dash=24)
        if self.trails and k > 0:
            self._trails(img, k)
        for wall in self.walls:
            self._curve(img, wall, WALL, thickness=thick + 1)
        if self.obstacle_mask is not None:
            img[self.obstacle_mask] = WALL
        rows, cols = self.start_px
        self._stamp(img, rows, cols, self.ring_r, self.ring_c, START)
        rows, cols = self.to_pixels(tr.positions[k])
        if self.robot_px is not None:  # robots of a radius: discs of their real size, unicycles with a heading
            self._robots(img, k, rows, cols)
            return img
        radii = self.marker_radii(rows, cols)
        for radius in np.unique(radii):  # one stamp per size
            pick = radii == radius
            fill_r, fill_c, edge_r, edge_c = self._triangles(int(radius))
            self._stamp(img, rows[pick], cols[pick], fill_r, fill_c, AGENT)
            self._stamp(img, rows[pick], cols[pick], edge_r, edge_c, AGENT_EDGE)
        return img

    def _robots(self, img, k: int, rows: np.ndarray, cols: np.ndarray) -> None:
        """Each robot as a disc of its radius in pixels (at least 2), and for unicycles a line from the centre
        to the rim along the heading θ (docs/model.md §9)."""
        fill_r, fill_c, rim_r, rim_c = self._disc
        self._stamp(img, rows, cols, fill_r, fill_c, AGENT)
        self._stamp(img, rows, cols, rim_r, rim_c, AGENT_EDGE)
        if "headings" in self.tr.arrays:
            theta = np.asarray(self.tr.headings[k])
            steps = np.linspace(0.0, 1.0, max(3, int(np.ceil(self.robot_px)) + 1))
            # image rows grow downwards: a heading θ moves −sin θ in rows
            r = (rows[:, None] - np.sin(theta)[:, None] * self.robot_px * steps[None, :]).ravel()
            c = (cols[:, None] + np.cos(theta)[:, None] * self.robot_px * steps[None, :]).ravel()
            width = max(1, round(self.robot_px / 4))
            offs = np.arange(width) - (width - 1) // 2
            dr, dc = np.meshgrid(offs, offs)
            self._stamp(img, r, c, dr.ravel(), dc.ravel(), AGENT_EDGE)

    def _triangles(self, radius: int):
        cache = self.__dict__.setdefault("_triangle_cache", {})
        if radius not in cache:
            cache[radius] = _triangle_offsets(radius)
        return cache[radius]

    def marker_radii(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Each agent's marker half-size in pixels for this frame: a third of the distance to its nearest
        neighbour (in pixels), so that two markers never share a pixel, at most the frame's largest size and
        at least MIN_MARKER (legible; only agents closer than ~3·MIN_MARKER pixels then touch)."""
        nearest = nearest_neighbour_distances(np.column_stack([rows, cols]))
        radius = np.floor(nearest / 3.0 - 0.5)
        return np.clip(radius, MIN_MARKER, self.max_marker).astype(int)

    def frame(self, k: int) -> np.ndarray:
        """The full RGB frame (H, W, 3) uint8 for record row k."""
        L = self.layout
        out = self.background.copy()
        h, w = min(self.ny, L.height), min(self.nx, L.width)  # the grid's rows may round one off the slot's
        out[L.row0:L.row0 + h, L.col0:L.col0 + w] = self.plot_image(k)[:h, :w]
        self._previous_row = k
        tr = self.tr
        col = L.col0 + L.width + int(0.035 * L.size[0])
        row = int(0.255 * L.size[1])
        s = self.steps[k]
        for line in (f"t = {tr.t[s]:.2f} s", f"H = {tr.H[s]:.5g}", f"D = {tr.D[s]:.4e}", f"J = {tr.J[s]:.5g}"):
            self.glyphs.draw(out, line, row, col)
            row += self.glyphs.height
        t0, t1 = self._t_span
        for c0, c1, r0, r1 in self.panels:  # the time cursor in each live plot
            c = int(round(c0 + (float(tr.t[s]) - t0) / (t1 - t0) * (c1 - c0)))
            c = min(max(c, c0), c1 - 1)
            out[r0:r1, c:c + max(1, round(L.size[1] / 480))] = CURSOR
        return out


def render_video(trajectory, path, fps: int = 30, every: int = 1, size=(1280, 720), trails: bool = False,
                 tint_cells: bool = False, progress: bool = True, trail_seconds: float = 8.0) -> dict:
    """Render ``trajectory`` to an MP4 at ``path`` (written to a temporary file, then renamed).

    Returns timing figures: frames, seconds, frames per second (rendering and encoding together).
    """
    import time

    import imageio.v2 as imageio

    if size[0] % 2 or size[1] % 2:
        raise ValueError(f"frame size must be even for yuv420p, got {size}")
    renderer = FrameRenderer(trajectory, size=size, trails=trails, tint_cells=tint_cells, every=every,
                             trail_seconds=trail_seconds)
    rows = range(0, len(trajectory.agent_steps), max(1, every))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bar = Progress(len(rows), f"rendering {path.name}", enabled=progress)
    t0 = time.perf_counter()
    with atomic_path(path) as tmp:
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                                    macro_block_size=2, ffmpeg_log_level="error",
                                    output_params=["-preset", "veryfast", "-crf", "20"])
        # A writer thread feeds the encoder while the next frame is drawn (a short queue bounds memory).
        frames: queue.Queue = queue.Queue(maxsize=3)
        failure: list[BaseException] = []

        def feed():
            while (frame := frames.get()) is not None:
                if not failure:
                    try:
                        writer.append_data(frame)
                    except BaseException as exc:  # noqa: BLE001 - re-raised in the drawing thread
                        failure.append(exc)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            for done, k in enumerate(rows, 1):
                if failure:
                    raise failure[0]
                frames.put(renderer.frame(k))
                bar.update(done)
        finally:
            frames.put(None)
            feeder.join()
            writer.close()
        if failure:
            raise failure[0]
    bar.close()
    seconds = time.perf_counter() - t0
    return {"frames": len(rows), "seconds": seconds, "fps": len(rows) / seconds, "size": f"{size[0]}x{size[1]}"}
