"""The grid engine: Voronoi labelling of a fine grid and the per-cell integrals (docs/model.md §2).

One :class:`VoronoiGrid` owns every Taichi buffer it needs, allocated once and reused on every call.
A call to :meth:`VoronoiGrid.integrate` does, per step:

1. **Labelling.** Each pixel gets the index of the agent nearest to its centre, distances measured to
   the agents' true (continuous) positions. Either an exact row sweep over a bucket grid of the agents
   (:func:`brute_labels`: per label change along a row it searches the few buckets that can hold the
   nearest agent and the next one along the row) or the jump-flooding algorithm (JFA, Rong & Tan 2006;
   :mod:`.labelling`) with these accuracy fixes:

   * *window seeding*: every agent seeds the (2r+1)² pixels around it, each pixel keeping the nearest
     seeding agent (deterministic integer ``atomic_min``s: first on the bits of the exact f64 squared
     distance, then on the index among the agents at that distance). Two agents in one pixel therefore both enter the flood from the pixels on their
     own side of their bisector; naive seeding (last write wins) would delete one of the two cells.
     This plays the role of the "1+JFA" pre-pass;
   * a *repair sweep* after the passes: each agent's neighbours are read off the labels, and every
     row is swept with exact nearest-agent tests restricted to the current label's neighbours (a
     greedy walk on the Delaunay graph plus the row crossings of :func:`brute_labels`). It removes
     the misses JFA leaves at slivers and junctions: over the test configurations (n = 8 to 2000,
     256² to 1024², 1.4·10⁷ pixels) plain JFA left 25 wrong pixels, JFA+2 13, JFA with the repair 0.

   A **warm start** (dynamic JFA) reuses the previous labels as seeds everywhere and runs only the
   short balanced-ternary sequence 3^(p−1), ..., 3, 1, where p is chosen from how far the agents moved (see
   :meth:`VoronoiGrid.warm_start_reach`); otherwise a full pass is done.
2. **Reduction** (:mod:`.reduce`). A pass over the pixels evaluates the target density φ_d and ∂φ_d/∂t and
   accumulates per cell the mass, the first moment, the coverage integral and its time derivative, by
   the sub-pixel rule (default; uncut pixels by h²g + (h⁴/24)Δg, pixels cut by a cell boundary clipped
   into one polygon per candidate agent, in a second pass; docs/model.md §2.1) or the midpoint rule.
   Rows are split into fixed blocks; one thread walks a block in row-major order, summing runs of
   equal labels in registers and adding them into that block's partial sums; a second kernel adds the
   blocks of each cell in increasing block order. No float atomics are involved, so the output is
   bit-identical for a fixed input, whatever the thread schedule.

Only integer atomics (counts, row ranges) and float min/max (order independent) are used.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .. import backend
from .choice import MethodChoiceMixin, reduction_variant, serial_loops
from .common import _BIG, PARTIAL_SLOTS, CellIntegrals, GridInputError, gaussian_parameters, target_vector
from .labelling import NEIGHBOUR_SLOTS, LabellingMixin, labelling_kernels
from .reduce import RIVALS_MAX, reduction_kernels

_LABEL_MODES = ("auto", "jfa", "brute")
#: Quadrature rules of the reduction (docs/model.md §2.1).
QUADRATURES = ("subpixel", "midpoint")


class VoronoiGrid(LabellingMixin, MethodChoiceMixin):
    """Voronoi cells of n agents on a fine grid over a rectangle, and their integrals (docs/model.md §2).

    Args:
        extent: (xmin, xmax, ymin, ymax) of the workspace Ω, in workspace length units.
        resolution: number of pixels along x. Pixels are square with side h = (xmax − xmin)/resolution;
            ny = round((ymax − ymin)/h). Pixel (i, j) has centre (xmin + (i+½)h, ymin + (j+½)h); its
            label is the agent nearest that centre, and it is integrated by the ``quadrature`` rule.
        labelling: "auto" (brute force when it is cheaper than JFA, otherwise JFA), "jfa" or "brute".
        warm_start: allow warm-started JFA when it is safe (see :meth:`warm_start_reach`).
        quadrature: "subpixel" (default: exact cuts of the pixels by the cell boundaries, error O(h⁵),
            docs/model.md §2.1) or "midpoint" (each pixel wholly to the agent nearest its centre, φ_d at
            the centre; error O(h) per boundary pixel).
        obstacles: a :class:`kltaichi.obstacles.Obstacles` (or a list of :class:`kltaichi.obstacles.Obstacle`)
            removed from Ω (docs/model.md §8): φ_d is 0 on them, so every integral runs over Ω_free = Ω minus
            their union, each cell being V_i ∩ Ω_free; the sub-pixel rule clips the pixels they cut exactly
            (the midpoint rule weights such a pixel by its free fraction). Labels stay the nearest agent's.

    Taichi is initialised with the defaults (CPU, f64) if :func:`kltaichi.init` was not called first.
    """

    def __init__(self, extent=(0.0, 150.0, 0.0, 150.0), resolution: int = 600, labelling: str = "auto",
                 warm_start: bool = True, quadrature: str = "subpixel", obstacles=None):
        xmin, xmax, ymin, ymax = (float(v) for v in extent)
        if not (xmax > xmin and ymax > ymin) or not all(map(math.isfinite, (xmin, xmax, ymin, ymax))):
            raise GridInputError(f"extent must be (xmin, xmax, ymin, ymax) with xmin < xmax and ymin < ymax, "
                                 f"got {extent}")
        if int(resolution) != resolution or resolution < 2:
            raise GridInputError(f"resolution must be an integer ≥ 2, got {resolution}")
        if labelling not in _LABEL_MODES:
            raise GridInputError(f"labelling must be one of {_LABEL_MODES}, got {labelling!r}")
        if quadrature not in QUADRATURES:
            raise GridInputError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
        import taichi as ti

        self.backend = backend.current()
        self._real_np = self.backend.numpy_real
        self.extent = (xmin, xmax, ymin, ymax)
        self.nx = int(resolution)
        self.h = (xmax - xmin) / self.nx
        self.ny = max(1, int(round((ymax - ymin) / self.h)))
        self.labelling = labelling
        self.warm_start = warm_start
        self.quadrature = quadrature
        self._overflow = np.zeros(1, dtype=np.int32)
        self._cuts = None  # sub-pixel rule: pixels listed for the cut pass (allocated on first use)
        self._k = labelling_kernels(self.backend.real)
        #: whether this grid's kernels run their loops in the launching thread: True or False, or None (the
        #: default) to choose per call from the grid's and the call's size (see choice.serial_loops)
        self.serial: bool | None = None
        pixels = self.ny * self.nx
        self._labels = [ti.ndarray(ti.i32, pixels), ti.ndarray(ti.i32, pixels)]  # double buffer, flat j·nx + i
        self._cur = 0
        key_np = np.int64 if self._real_np == np.float64 else np.int32
        self._keys = ti.ndarray(ti.i64 if key_np == np.int64 else ti.i32, pixels)  # empty between calls
        self._keys.from_numpy(np.full(pixels, np.iinfo(key_np).max, dtype=key_np))
        self._big = _BIG[self._real_np]
        self._owner = ti.ndarray(ti.i32, pixels)  # seeding: lowest index at the smallest distance
        self._owner.from_numpy(np.full(pixels, np.iinfo(np.int32).max, dtype=np.int32))
        # each row's runs of equal labels, listed by the row sweep (see brute_labels), for the sub-pixel
        # rule's pass 1; a row with more than _run_slots runs is not listed and is scanned pixel by pixel
        self._run_slots = min(self.nx, max(64, self.nx // 8))
        self._runs = ti.ndarray(ti.i32, self.ny * self._run_slots)
        self._nruns = ti.ndarray(ti.i32, self.ny)
        self._runs_valid = 0  # whether the current labels' runs are listed (the row sweep made them)
        self._n = 0
        self._stamp = 0
        self._prev_positions: np.ndarray | None = None
        self._prev_reach_factor = math.inf
        self._prev_runs: float | None = None
        #: Accumulated wall time (s) of labelling and reduction, and the number of calls.
        self.timings = {"labelling": 0.0, "reduction": 0.0, "calls": 0}
        self._jfa_first_step = 1 << max(0, math.ceil(math.log2(max(self.nx, self.ny))) - 1)
        self._set_obstacles(obstacles)

    def _set_obstacles(self, obstacles) -> None:
        """The obstacles' per-pixel table as kernel arguments (built once: obstacles do not move)."""
        import taichi as ti

        from ..obstacles import Obstacles

        if obstacles is not None and not isinstance(obstacles, Obstacles):
            try:
                obstacles = Obstacles(list(obstacles), self.h)
            except ValueError as exc:
                raise GridInputError(str(exc)) from None
        self.obstacles = obstacles if obstacles is not None and obstacles.shapes else None

        def upload(dtype, values):
            arr = ti.ndarray(dtype, max(1, len(values)))
            if len(values):
                arr.from_numpy(np.ascontiguousarray(values))
            return arr

        real = self.backend.real
        if self.obstacles is None:
            self._obstacle_args = (upload(ti.i32, np.zeros(1, np.int32)), upload(ti.i32, np.zeros(1, np.int32)),
                                   upload(ti.i32, np.zeros(1, np.int32)), upload(real, np.zeros(1, self._real_np)),
                                   upload(real, np.ones(1, self._real_np)), 0)
            self.free_fraction = None
            return
        table = self.obstacles.pixel_table(self.extent, self.nx, self.ny)
        self.free_fraction = np.clip(1.0 - table.covered_area / (self.h * self.h), 0.0, 1.0).reshape(self.ny, self.nx)
        self._obstacle_args = (upload(ti.i32, table.status.astype(np.int32)),
                               upload(ti.i32, table.lists.astype(np.int32)),
                               upload(ti.i32, table.piece_start.astype(np.int32)),
                               upload(real, table.vertices.astype(self._real_np)),
                               upload(real, self.free_fraction.reshape(-1).astype(self._real_np)), 1)

    # ------------------------------------------------------------------ per-n buffers
    def _allocate_for(self, n: int) -> None:
        import taichi as ti

        real = self.backend.real
        cpu = self.backend.arch == "cpu"
        blocks = max(1, min(self.ny, PARTIAL_SLOTS // n, 128 if cpu else self.ny))
        self._rows_per_block = -(-self.ny // blocks)
        self._nblocks = -(-self.ny // self._rows_per_block)
        self._sums = ti.ndarray(real, self._nblocks * n * 5)  # slot (b, a) at 5(b·n + a)
        self._stamps = ti.ndarray(ti.i32, self._nblocks * n)  # the call that last wrote slot (b, a)
        self._stamps.from_numpy(np.full(self._nblocks * n, -1, dtype=np.int32))
        self._count = ti.ndarray(ti.i32, 2 * n)  # pixels, runs per cell
        self._count.from_numpy(np.zeros(2 * n, dtype=np.int32))
        self._rows = ti.ndarray(ti.i32, 2 * n)  # first and last block holding the cell
        self._rows.from_numpy(np.tile(np.array([self._nblocks, -1], dtype=np.int32), n))
        self._neighbour2 = ti.ndarray(real, n)
        self._neighbour2.from_numpy(np.full(n, _BIG[self._real_np], dtype=self._real_np))
        self._out = np.zeros(9 * n, dtype=self._real_np)
        self._labelled_n = 0  # agents in the current label image (0: none)
        self._labelled_positions = None  # and where they were
        self._nbr = ti.ndarray(ti.i32, NEIGHBOUR_SLOTS * n)  # per-agent neighbour lists for the repair sweep
        self._nbr_count = ti.ndarray(ti.i32, n)
        # squared distance to the farthest labelled pixel centre, per agent (0 between calls)
        self._cell_r2 = ti.ndarray(real, n)
        self._cell_r2.from_numpy(np.zeros(n, dtype=self._real_np))
        self._lids = ti.ndarray(ti.i32, RIVALS_MAX * n)  # the sub-pixel rule's rival lists, RIVALS_MAX slots each
        self._rivals = ti.ndarray(ti.i32, n)
        self._changed = np.zeros(1, dtype=np.int32)
        self._n = n
        self._prev_positions = None
        self._prev_runs = None


    @staticmethod
    def _check_positions(positions) -> np.ndarray:
        pos = np.ascontiguousarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] < 1:
            raise GridInputError(f"positions must have shape (n, 2) with n ≥ 1, got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise GridInputError("positions contain NaN or infinity")
        return pos

    # ------------------------------------------------------------------ public
    def integrate(self, positions, mean=None, cov=None, mean_rate=None, cov_rate=None, *, with_labels: bool = True,
                  method: str | None = None, quadrature: str | None = None, density=None) -> CellIntegrals:
        """Label the grid by nearest agent and integrate φ_d over every cell (docs/model.md §2, eqs. 4.8, 4.33).

        Args:
            positions: (n, 2) agent positions p_i (workspace units). Agents may lie anywhere; cells
                are clipped to the grid.
            mean, cov: μ_d (2,) and Σ_d (2, 2) of the target Gaussian φ_d (eq. 4.7); Σ_d must be SPD.
            mean_rate, cov_rate: μ̇_d (2,) and Σ̇_d (2, 2) (default zero), for ∂φ_d/∂t (eqs. 4.34–4.35).
            with_labels: copy the label image into the result (costs a copy of ny×nx int32).
            method: force "brute", "jfa-full" or "jfa-warm-<s>" (for tests and benchmarks).
            quadrature: this call's rule, "subpixel" or "midpoint" (default: the grid's).
            density: instead of (mean, cov, ...), any target as a :class:`kltaichi.targets.TargetDensity`
                (a mixture of Gaussians or an image, docs/model.md §8), e.g. ``target.density(t)``.

        Returns:
            :class:`CellIntegrals`.
        """
        pos = self._check_positions(positions)
        quadrature = self.quadrature if quadrature is None else quadrature
        if quadrature not in QUADRATURES:
            raise GridInputError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
        import taichi as ti

        if density is None:
            if mean is None or cov is None:
                raise GridInputError("integrate needs the target: mean and cov, or density=")
            density = gaussian_parameters(mean, cov, mean_rate, cov_rate)
        image = getattr(density, "kind", None) == "image"
        if image and max(density.params[2], density.params[3]) * 0.5 * self.h > 1.0:
            raise GridInputError(f"the image target's texels (1/{max(density.params[2], density.params[3]):.3g} wide) "
                                 f"are smaller than half a pixel (h = {self.h:.3g}); use a coarser image or a finer "
                                 f"grid")  # the kernels split a pixel at no more than two texel lines per axis
        g = target_vector(density).astype(self._real_np)
        n = pos.shape[0]
        if n != self._n:
            self._allocate_for(n)
        if method is None:
            mode, first = self._choose(n, pos)
        elif method.startswith("jfa-warm-"):
            tail = method.rsplit("-", 1)[1]
            if not tail.isdigit() or int(tail) < 1:
                raise GridInputError(f"method 'jfa-warm-<s>' needs a positive integer first step s, got {method!r}")
            mode, first = "jfa-warm", int(tail)
            if self._prev_positions is None:
                raise GridInputError("a warm start needs a previous call with the same number of agents")
        elif method in ("brute", "jfa-full"):
            mode, first = method, 0
        else:
            raise GridInputError(f"method must be 'brute', 'jfa-full' or 'jfa-warm-<s>', got {method!r}")
        kpos = pos.astype(self._real_np, copy=False).reshape(-1)  # flat x0, y0, x1, y1, ...
        serial = self._serial_loops(n)
        variant = reduction_variant(self.backend.arch, n, serial)
        t0 = time.perf_counter()
        buckets = self._buckets(pos) if mode == "brute" or quadrature == "subpixel" else None
        self._label(kpos, n, mode, first, buckets, serial)
        if mode != "brute":  # the row sweep measures the cells' radii as it labels; JFA's labels need a pass
            self._k["cell_radii"](self._labels[self._cur], kpos, self._cell_r2, self.nx, self.ny, self.extent[0],
                                  self.extent[2], self.h)
        self._labelled_n = n
        self._labelled_positions = pos.copy()
        ti.sync()
        t1 = time.perf_counter()

        k = reduction_kernels(self.backend.real, image=image, obstacles=self.obstacles is not None)
        self._stamp += 1
        shared = (self._labels[self._cur], kpos, g, self._sums, self._stamps, self._count, self._rows, self._cell_r2,
                  self._neighbour2, self._stamp, self._rows_per_block, n, self.nx, self.ny, self.extent[0],
                  self.extent[2], self.h)
        overflow = 0
        if quadrature == "midpoint":
            k["midpoint_integrals" + variant](*shared, self._out, self._nblocks, *self._obstacle_args)
        else:
            if self._cuts is None:
                self._cuts = ti.ndarray(ti.i32, self.nx * self.ny)
            k["subpixel_integrals" + variant](*shared, self._cuts, self._lids, self._rivals, *buckets, self._overflow,
                                              self._out, self._nblocks, self._runs, self._nruns, self._run_slots,
                                              self._runs_valid, *self._obstacle_args)
            overflow = int(self._overflow[0])
        ti.sync()
        self.timings["labelling"] += t1 - t0
        self.timings["reduction"] += time.perf_counter() - t1
        self.timings["calls"] += 1
        out = self._out.reshape(n, 9).astype(np.float64)
        count = out[:, 5].astype(np.int64)
        self._prev_runs = float(out[:, 6].sum())

        # Remember what the next call's warm-start test needs (see warm_start_reach).
        radius = np.sqrt(out[:, 7])
        neighbour = np.sqrt(out[:, 8])
        self._prev_positions = pos.copy()
        if np.any(count == 0):
            self._prev_reach_factor = math.inf
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                factor = np.where(out[:, 8] < 0.5 * self._big, (radius + neighbour) / neighbour, 1.0)
            self._prev_reach_factor = float(np.max(factor)) if n > 1 else 1.0

        mass = out[:, 0]
        moment = out[:, 1:3].copy()
        degenerate = ~(mass > 0.0)
        safe = np.where(degenerate, 1.0, mass)
        centroid = np.where(degenerate[:, None], pos, moment / safe[:, None])
        labels = self.labels() if with_labels else None
        tag = {"brute": "brute", "jfa-full": "jfa-full"}.get(mode, f"jfa-warm-{first}")
        return CellIntegrals(mass=mass.copy(), centroid=centroid, coverage=out[:, 3].copy(),
                             coverage_rate=out[:, 4].copy(), pixel_count=count, degenerate=degenerate,
                             labels=labels, labelling=tag, first_moment=moment,
                             neighbour_distance=np.where(out[:, 8] < 0.5 * self._big, neighbour, np.inf),
                             quadrature=quadrature, quadrature_overflow=overflow)

    def _serial_loops(self, n: int) -> bool:
        """Whether a call with n agents runs its loops in the launching thread: :attr:`serial` if forced, else
        :func:`~kltaichi.cells.choice.serial_loops`."""
        return serial_loops(self.backend.arch, self.nx * self.ny, n) if self.serial is None else self.serial

    def _buckets(self, pos: np.ndarray):
        """A uniform bucket grid over the agents' bounding box, about one agent per bucket, for the
        sub-pixel rule's candidate search: (start (nb + 1,), ids (n,), nbx, nby, x0, y0, side), the
        agents of bucket (bi, bj) being ids[start[k]:start[k + 1]], k = bj·nbx + bi."""
        lo = pos.min(axis=0)
        span = np.maximum(pos.max(axis=0) - lo, self.h)
        side = float(math.sqrt(span[0] * span[1] / len(pos)))
        nbx = int(min(span[0] // side + 1, 4096))
        nby = int(min(span[1] // side + 1, 4096))
        side = max(side, float(span[0]) / nbx, float(span[1]) / nby) * (1.0 + 1e-12)
        cell = np.minimum(((pos - lo) / side).astype(np.int64), [nbx - 1, nby - 1])
        key = cell[:, 1] * nbx + cell[:, 0]
        ids = np.argsort(key, kind="stable").astype(np.int32)
        start = np.zeros(nbx * nby + 1, dtype=np.int32)
        np.cumsum(np.bincount(key, minlength=nbx * nby), out=start[1:])
        real = self._real_np
        return start, ids, nbx, nby, real(lo[0]), real(lo[1]), real(side)



    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays of pixel-centre x (nx,) and y (ny,) coordinates."""
        xmin, _, ymin, _ = self.extent
        return xmin + (np.arange(self.nx) + 0.5) * self.h, ymin + (np.arange(self.ny) + 0.5) * self.h
