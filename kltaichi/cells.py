"""The grid engine: Voronoi labelling of a fine grid and the per-cell integrals (MATH.md §2).

One :class:`VoronoiGrid` owns every Taichi buffer it needs, allocated once and reused on every call.
A call to :meth:`VoronoiGrid.integrate` does, per step:

1. **Labelling.** Each pixel gets the index of the agent nearest to its centre, distances measured to
   the agents' true (continuous) positions. Either an exact row sweep over the agents sorted by x
   (:func:`brute_labels`: per label change along a row it scans only a strip of agents about a cell
   wide) or the jump-flooding algorithm (JFA, Rong & Tan 2006) with these accuracy fixes:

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
2. **Reduction.** One fused pass over the pixels evaluates the target density φ_d and ∂φ_d/∂t and
   accumulates per cell the mass, the first moment, the coverage integral and its time derivative.
   Rows are split into fixed blocks; one thread walks a block in row-major order, summing runs of
   equal labels in registers and adding them into that block's partial sums; a second kernel adds the
   blocks of each cell in increasing block order. No float atomics are involved, so the output is
   bit-identical for a fixed input, whatever the thread schedule.

Only integer atomics (counts, row ranges) and float min/max (order independent) are used.
"""



import math
import time
from dataclasses import dataclass

import numpy as np

from . import backend

#: Seeding window half-width in pixels (each agent seeds a (2r+1)² window around its pixel).
SEED_RADIUS = 2
#: Most passes of a warm start (reach (3^p − 1)/2 = 40 pixels); beyond that a full pass is done.
WARM_MAX_PASSES = 4
#: Upper bound on blocks × agents partial-sum slots (memory: 5 reals + 1 int per slot).
PARTIAL_SLOTS = 1 << 21
#: Cost model for choosing the exact row sweep or JFA (see VoronoiGrid._choose), ns per unit.
SWEEP_PIXEL_NS = 3.0
SWEEP_EVENT_NS = 7.0
JFA_PASS_NS = 6.0
REPAIR_NS = 5.0
JFA_CALL_NS = 5e5
#: Largest move (pixels, per coordinate) between two label() calls that is tracked by the repair sweep alone.
TRACK_MAX_MOVE = 2.0
#: Repair rounds when tracking labels for drawing (each ~REPAIR_NS per pixel).
TRACK_ROUNDS = 1
#: Largest such move tracked by short JFA passes and the repair sweep; beyond it, a full labelling.
TRACK_MAX_WARM_MOVE = 4.0
#: Capacity of each agent's neighbour list in the repair pass (beyond it: exact scans in that cell).
NEIGHBOUR_SLOTS = 48
#: At most this many rounds of neighbour lists + repair sweep per labelling.
REPAIR_ROUNDS = 3
#: Pixels between exact exp() restarts of the row recurrence for φ_d.
CHUNK = 64
#: Largest value of the kernels' float type ("no value yet"): kept in step with ``big`` in _kernels.
_BIG = {np.float64: 1e300, np.float32: 1e38}
_LABEL_MODES = ("auto", "jfa", "brute")


class GridInputError(ValueError):
    """Invalid input to the grid engine (shapes, NaN, a covariance that is not SPD, ...)."""


@dataclass(frozen=True)
class CellIntegrals:
    """Per-cell integrals of the target density over the Voronoi cells of n agents (MATH.md §2).

    Attributes (n is the number of agents, (ny, nx) the grid shape):
        mass: (n,) m_i = ∫_{V_i} φ_d dq.
        centroid: (n, 2) c_i = (1/m_i) ∫_{V_i} q φ_d dq. For a cell that is empty (no pixel) or
            massless (m_i underflows to 0) the centroid is defined as the agent's own position, so
            that the coverage gradient −2 m_i (c_i − p_i) of that agent is exactly zero; see
            ``degenerate``.
        coverage: (n,) H_i = ∫_{V_i} ‖q − p_i‖² φ_d dq (eq. 4.8); H = coverage.sum().
        coverage_rate: (n,) Ḣ_i = ∫_{V_i} ‖q − p_i‖² ∂φ_d/∂t dq (eq. 4.33); ∂H/∂t = coverage_rate.sum().
        pixel_count: (n,) number of pixels labelled with each agent.
        degenerate: (n,) bool, True where the cell is empty or massless.
        labels: (ny, nx) int32, labels[j, i] = agent nearest the centre of pixel (i, j), or None when
            ``integrate(..., with_labels=False)`` was asked for.
        labelling: how the labels were made: "brute", "jfa-full" or "jfa-warm-<s>" (first step s).
        first_moment: (n, 2) ∫_{V_i} q φ_d dq.
        neighbour_distance: (n,) distance from p_i to the nearest agent whose cell touches V_i on the
            grid (inf if none, e.g. for a cell without pixels). Used by the warm-start bound; it is not
            the closest-pair distance when a cell has no pixel.
    """

    mass: np.ndarray
    centroid: np.ndarray
    coverage: np.ndarray
    coverage_rate: np.ndarray
    pixel_count: np.ndarray
    degenerate: np.ndarray
    labels: np.ndarray | None
    labelling: str
    first_moment: np.ndarray
    neighbour_distance: np.ndarray


def gaussian_parameters(mean, cov, mean_rate=None, cov_rate=None) -> np.ndarray:
    """Pack φ_d = N(μ_d, Σ_d) and its rates into the 13 reals the kernels take.

    Layout: μx, μy, (Σ⁻¹)xx, (Σ⁻¹)xy, (Σ⁻¹)yy, 1/(2π√det Σ), μ̇x, μ̇y, Σ̇xx, Σ̇xy, Σ̇yy,
    tr(Σ⁻¹Σ̇), 0. Raises :class:`GridInputError` for a covariance that is not symmetric positive
    definite or for non-finite values.
    """
    mean = np.asarray(mean, dtype=np.float64).reshape(-1)
    cov = np.asarray(cov, dtype=np.float64)
    mean_rate = np.zeros(2) if mean_rate is None else np.asarray(mean_rate, dtype=np.float64).reshape(-1)
    cov_rate = np.zeros((2, 2)) if cov_rate is None else np.asarray(cov_rate, dtype=np.float64)
    for name, arr, shape in (("mean", mean, (2,)), ("cov", cov, (2, 2)),
                             ("mean_rate", mean_rate, (2,)), ("cov_rate", cov_rate, (2, 2))):
        if arr.shape != shape:
            raise GridInputError(f"{name} must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise GridInputError(f"{name} contains NaN or infinity")
    for name, mat in (("cov", cov), ("cov_rate", cov_rate)):
        if abs(mat[0, 1] - mat[1, 0]) > 1e-12 * max(1.0, float(np.abs(mat).max())):
            raise GridInputError(f"{name} must be symmetric, got {mat.tolist()}")
    det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
    if not (cov[0, 0] > 0 and det > 0):
        raise GridInputError(f"cov must be symmetric positive definite, got {cov.tolist()}")
    inv = np.array([[cov[1, 1], -cov[0, 1]], [-cov[1, 0], cov[0, 0]]]) / det
    trace_term = float(np.trace(inv @ cov_rate))
    return np.array([mean[0], mean[1], inv[0, 0], inv[0, 1], inv[1, 1], 1.0 / (2.0 * math.pi * math.sqrt(det)),
                     mean_rate[0], mean_rate[1], cov_rate[0, 0], cov_rate[0, 1], cov_rate[1, 1],
                     trace_term, 0.0])


_KERNELS: dict = {}


def _kernels(real):
    """Build (once per precision) the Taichi kernels; everything that changes is an argument.

    Image buffers are flat (index j·nx + i) and the grid shape is passed as scalar arguments: with
    the shape known to be loop-invariant the compiler hoists the address arithmetic, which makes the
    passes ~1.5× faster than 2-D ndarray indexing. Positions are flat too: (x_a, y_a) = pos[2a], pos[2a+1].
    """
    if real in _KERNELS:
        return _KERNELS[real]
    import taichi as ti

    ivec = ti.types.ndarray(dtype=ti.i32, ndim=1)
    # seeding keys: the bits of the squared distance in the kernels' own precision (f64 → i64, f32 → i32,
    # so f32 runs need no 64-bit atomics, which some GPU backends lack)
    key_t = ti.i64 if real == ti.f64 else ti.i32
    kvec = ti.types.ndarray(dtype=key_t, ndim=1)
    key_empty = 0x7FFFFFFFFFFFFFFF if real == ti.f64 else 0x7FFFFFFF
    rvec = ti.types.ndarray(dtype=real, ndim=1)
    big = 1e300 if real == ti.f64 else 1e38
    tiny = 1e-280 if real == ti.f64 else 1e-30

    @ti.func
    def dist2(pos: ti.template(), a: ti.i32, x: real, y: real) -> real:
        dx = x - pos[2 * a]
        dy = y - pos[2 * a + 1]
        return dx * dx + dy * dy

    @ti.func
    def seed_pixel(pos: ti.template(), a: ti.i32, nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real):
        """The pixel holding agent a, clamped to the grid: an agent outside the box seeds the pixels
        of the box nearest to it (its cell, clipped to the box, starts there)."""
        ci = ti.cast(ti.floor((pos[2 * a] - x0) / h), ti.i32)
        cj = ti.cast(ti.floor((pos[2 * a + 1] - y0) / h), ti.i32)
        return ti.max(0, ti.min(ci, nx - 1)), ti.max(0, ti.min(cj, ny - 1))

    @ti.kernel
    def fill_ints(values: ivec, value: ti.i32, size: ti.i32):
        for k in range(size):
            values[k] = value

    @ti.kernel
    def copy_labels(src: ivec, dst: ti.types.ndarray(dtype=ti.i32, ndim=2), nx: ti.i32, ny: ti.i32):
        for j in range(ny):
            for i in range(nx):
                dst[j, i] = src[j * nx + i]

    @ti.kernel
    def fill_labels(labels: ivec, value: ti.i32, nx: ti.i32, ny: ti.i32):
        for j in range(ny):
            for i in range(nx):
                labels[j * nx + i] = value

    @ti.func
    def seed_key(pos: ti.template(), a: ti.i32, ci: ti.i32, cj: ti.i32, x0: real, y0: real, h: real) -> key_t:
        """The exact squared distance from agent a to pixel (ci, cj) as an integer that orders like it
        (the bits of a non-negative float)."""
        d = dist2(pos, a, x0 + (ci + 0.5) * h, y0 + (cj + 0.5) * h)
        return ti.bit_cast(d, key_t)

    @ti.kernel
    def seed_keys(keys: kvec, owner: ivec, pos: rvec, n: ti.i32, nx: ti.i32, ny: ti.i32, x0: real, y0: real,
                  h: real, r: ti.i32, stage: ti.i32):
        """Window seeding in two deterministic stages (integer atomic_min only): stage 0 keeps each window
        pixel's smallest distance, stage 1 the lowest index among the agents at that distance."""
        for a, dj, di in ti.ndrange(n, (-r, r + 1), (-r, r + 1)):
            ci, cj = seed_pixel(pos, a, nx, ny, x0, y0, h)
            ci += di
            cj += dj
            if 0 <= ci < nx and 0 <= cj < ny:
                key = seed_key(pos, a, ci, cj, x0, y0, h)
                if stage == 0:
                    ti.atomic_min(keys[cj * nx + ci], key)
                elif key == keys[cj * nx + ci]:
                    ti.atomic_min(owner[cj * nx + ci], a)

    @ti.kernel
    def merge_seeds(owner: ivec, labels: ivec, pos: rvec, n: ti.i32, nx: ti.i32, ny: ti.i32, x0: real, y0: real,
                    h: real, r: ti.i32):
        # Every thread touching a pixel computes the same winner (owner is not modified here), so the
        # concurrent writes agree.
        for a, dj, di in ti.ndrange(n, (-r, r + 1), (-r, r + 1)):
            ci, cj = seed_pixel(pos, a, nx, ny, x0, y0, h)
            ci += di
            cj += dj
            if 0 <= ci < nx and 0 <= cj < ny:
                k = cj * nx + ci
                seeded = owner[k]
                old = labels[k]
                x = x0 + (ci + 0.5) * h
                y = y0 + (cj + 0.5) * h
                if old < 0:
                    labels[k] = seeded
                elif old != seeded:
                    ds = dist2(pos, seeded, x, y)
                    do = dist2(pos, old, x, y)
                    if ds < do or (ds == do and seeded < old):
                        labels[k] = seeded

    @ti.kernel
    def clear_keys(keys: kvec, owner: ivec, pos: rvec, n: ti.i32, nx: ti.i32, ny: ti.i32, x0: real, y0: real,
                   h: real, r: ti.i32):
        for a, dj, di in ti.ndrange(n, (-r, r + 1), (-r, r + 1)):
            ci, cj = seed_pixel(pos, a, nx, ny, x0, y0, h)
            ci += di
            cj += dj
            if 0 <= ci < nx and 0 <= cj < ny:
                keys[cj * nx + ci] = key_t(key_empty)
                owner[cj * nx + ci] = 0x7FFFFFFF

    @ti.kernel
    def jfa_pass(src: ivec, dst: ivec, pos: rvec, step: ti.i32, nx: ti.i32, ny: ti.i32, x0: real, y0: real,
                 h: real):
        """One JFA pass: each pixel keeps the nearest of its own and 8 neighbours' agents at ±step
        (ties to the lowest index, so the result does not depend on the order of candidates)."""
        for j in range(ny):
            for i in range(nx):
                x = x0 + (i + 0.5) * h
                y = y0 + (j + 0.5) * h
                row = j * nx
                best = src[row + i]
                bd = big
                if best >= 0:
                    bd = dist2(pos, best, x, y)
                inside = step <= j < ny - step and step <= i < nx - step
                for dj, di in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                    if ti.static(dj != 0 or di != 0):
                        jj = j + dj * step
                        ii = i + di * step
                        if inside or (0 <= jj < ny and 0 <= ii < nx):
                            c = src[row + dj * step * nx + ii]
                            if c >= 0 and c != best:
                                d = dist2(pos, c, x, y)
                                if d < bd or (d == bd and c < best):
                                    best = c
                                    bd = d
                dst[row + i] = best

    @ti.func
    def add_neighbour(nbr: ti.template(), count: ti.template(), a: ti.i32, b: ti.i32, k: ti.i32):
        found = False
        for s in range(ti.min(count[a], k)):
            if nbr[a * k + s] == b:
                found = True
                break
        if not found:
            slot = ti.atomic_add(count[a], 1)
            if slot < k:
                nbr[a * k + slot] = b

    @ti.kernel
    def find_neighbours(labels: ivec, nbr: ivec, count: ivec, nx: ti.i32, ny: ti.i32, k: ti.i32):
        """Per agent, up to k agents whose pixels touch its own (8-connectivity): its Voronoi
        neighbours as the labels show them. ``nbr`` must hold -1 and ``count`` 0 on entry. Two
        threads may both add the same pair (a duplicate costs a slot, nothing else)."""
        for j in range(ny):
            last_a, last_b = -1, -1
            for i in range(nx):
                a = labels[j * nx + i]
                for dj, di in ti.static(((0, 1), (1, -1), (1, 0), (1, 1))):
                    jj = j + dj
                    ii = i + di
                    if jj < ny and 0 <= ii < nx:
                        b = labels[jj * nx + ii]
                        if b != a and (a != last_a or b != last_b):
                            last_a, last_b = a, b
                            add_neighbour(nbr, count, a, b, k)
                            add_neighbour(nbr, count, b, a, k)

    @ti.kernel
    def adopt_seeds(labels: ivec, nbr: ivec, count: ivec, pos: rvec, n: ti.i32, nx: ti.i32, ny: ti.i32, x0: real,
                    y0: real, h: real, k: ti.i32):
        """List each agent as a neighbour of the agent that owns its own pixel (and back), so that an
        agent whose cell JFA lost (a sliver out of reach of its seeds) is a candidate for the repair."""
        for a in range(n):
            ci, cj = seed_pixel(pos, a, nx, ny, x0, y0, h)
            owner = labels[cj * nx + ci]
            if owner != a and owner >= 0:
                add_neighbour(nbr, count, a, owner, k)
                add_neighbour(nbr, count, owner, a, k)

    @ti.kernel
    def repair_labels(labels: ivec, nbr: ivec, count: ivec, pos: rvec, n: ti.i32, nx: ti.i32, ny: ti.i32,
                      k: ti.i32, x0: real, y0: real, h: real, margin: real, changed: ivec):
        """Correct JFA's misses by a row sweep over each label's neighbour list (in place, row by row).

        At a rescan pixel the nearest agent is found by a greedy walk: from the better of the JFA label
        and the sweep's current agent, move to any listed neighbour that is nearer, until none is (on
        the Delaunay graph this walk ends at the nearest agent). Along the row that agent b stays
        nearest until the first crossing with one of its neighbours (the cell is left through an edge
        shared with one), found as in :func:`brute_labels`. So the labels are exact whenever the
        lists hold every Voronoi neighbour, and cost O(nx + K per label change) per row. Inside the cell
        of an agent whose list overflowed (more than K neighbours) every pixel gets an exact scan over
        all agents. ``changed[0]`` counts the pixels whose label changed.
        """
        for j in range(ny):
            y = y0 + (j + 0.5) * h
            next_scan = -big
            best = -1
            for i in range(nx):
                x = x0 + (i + 0.5) * h
                if x >= next_scan:
                    start = labels[j * nx + i]
                    bd = dist2(pos, start, x, y)
                    if best >= 0:
                        d = dist2(pos, best, x, y)
                        if d < bd or (d == bd and best < start):
                            start = best
                            bd = d
                    best = start
                    improved = True
                    hops = 0
                    while improved and hops < 64:
                        improved = False
                        hops += 1
                        cur = best
                        for s in range(ti.min(count[cur], k)):
                            c = nbr[cur * k + s]
                            if c >= 0:
                                d = dist2(pos, c, x, y)
                                if d < bd or (d == bd and c < best):
                                    best = c
                                    bd = d
                                    improved = True
                    crossing = big
                    if count[best] > k:  # incomplete list: exact scan here, and again at the next pixel
                        for a in range(n):
                            d = dist2(pos, a, x, y)
                            if d < bd or (d == bd and a < best):
                                best = a
                                bd = d
                        crossing = x
                    else:
                        bx = pos[2 * best]
                        for s in range(count[best]):
                            c = nbr[best * k + s]
                            if c >= 0:
                                gap = pos[2 * c] - bx
                                if gap > 0.0:
                                    crossing = ti.min(crossing, x + (dist2(pos, c, x, y) - bd) / (2.0 * gap))
                    next_scan = crossing - margin
                    if count[best] > k:
                        next_scan = x + 0.5 * h
                if labels[j * nx + i] != best:
                    labels[j * nx + i] = best
                    ti.atomic_add(changed[0], 1)

    @ti.func
    def lower_bound(sx: ti.template(), n: ti.i32, x: real) -> ti.i32:
        """First index k with sx[k] >= x in the sorted array sx[0:n]."""
        lo, hi = 0, n
        while lo < hi:
            mid = (lo + hi) // 2
            if sx[mid] < x:
                lo = mid + 1
            else:
                hi = mid
        return lo

    @ti.kernel
    def brute_labels(labels: ivec, sx: rvec, sy: rvec, sid: ivec, rank: ivec, n: ti.i32, nx: ti.i32, ny: ti.i32,
                     x0: real, y0: real, h: real, margin: real):
        """Exact nearest-agent labels by a sweep along each row, over the agents sorted by x.

        At a rescan pixel q = (x, y) the nearest agent b is found exactly by scanning the x-sorted agents
        outward from x until |p_ax − x|² exceeds the best squared distance (no farther agent can be
        nearer; ties go to the lowest index). Along the row, ‖q − p_a‖² − ‖q − p_b‖² is linear in x
        with slope −2(p_ax − p_bx), so b stays nearest until the first crossing
        X = min over agents with p_ax > p_bx of x + (d_a − d_b)/(2(p_ax − p_bx)); the crossing with a
        is at least p_bx + g/2 − (p_by − y)²/(2g), g = p_ax − p_bx, which grows with g, so the scan to
        the right in x order stops once that bound passes X. The next exact scan is at the first pixel
        with x ≥ X − margin. Cost per row: nx plus, per label change, the agents in a strip about as
        wide as the cell, instead of n·nx for the plain brute force.
        """
        for j in range(ny):
            y = y0 + (j + 0.5) * h
            next_scan = -big
            best = -1
            for i in range(nx):
                x = x0 + (i + 0.5) * h
                if x >= next_scan:
                    # nearest agent: outward scan in x order from x
                    k0 = lower_bound(sx, n, x)
                    bd = big
                    if best >= 0:  # the previous nearest is a good first bound
                        r = rank[best]
                        bd = (sx[r] - x) * (sx[r] - x) + (sy[r] - y) * (sy[r] - y)
                    left, right = k0 - 1, k0
                    while left >= 0 or right < n:
                        dl = big
                        if left >= 0:
                            dl = (x - sx[left]) * (x - sx[left])
                        dr = big
                        if right < n:
                            dr = (sx[right] - x) * (sx[right] - x)
                        if dl > bd and dr > bd:
                            break
                        m = right
                        if dl < dr:
                            m = left
                            left -= 1
                        else:
                            right += 1
                        d = (sx[m] - x) * (sx[m] - x) + (sy[m] - y) * (sy[m] - y)
                        a = sid[m]
                        if d < bd or (d == bd and (best < 0 or a < best)):
                            best = a
                            bd = d
                    # next crossing: agents to the right of b in x order
                    rb = rank[best]
                    bx, by = sx[rb], sy[rb]
                    crossing = big
                    m = rb + 1
                    while m < n:
                        gap = sx[m] - bx
                        if gap > 0.0:
                            if bx + 0.5 * gap - (by - y) * (by - y) / (2.0 * gap) > crossing:
                                break
                            da = (sx[m] - x) * (sx[m] - x) + (sy[m] - y) * (sy[m] - y)
                            crossing = ti.min(crossing, x + (da - bd) / (2.0 * gap))
                        m += 1
                    next_scan = crossing - margin
                labels[j * nx + i] = best

    @ti.func
    def flush_run(sums: ti.template(), stamps: ti.template(), count: ti.template(), rows: ti.template(),
                  radius2: ti.template(), slot: ti.i32, lab: ti.i32, b: ti.i32, stamp: ti.i32, run_len: ti.i32,
                  s0: real, s1: real, s2: real, s3: real, s4: real, rmax: real):
        base = 5 * slot
        if stamps[slot] != stamp:
            stamps[slot] = stamp
            sums[base + 0] = s0
            sums[base + 1] = s1
            sums[base + 2] = s2
            sums[base + 3] = s3
            sums[base + 4] = s4
        else:
            sums[base + 0] += s0
            sums[base + 1] += s1
            sums[base + 2] += s2
            sums[base + 3] += s3
            sums[base + 4] += s4
        ti.atomic_add(count[2 * lab], run_len)
        ti.atomic_add(count[2 * lab + 1], 1)
        ti.atomic_min(rows[2 * lab], b)
        ti.atomic_max(rows[2 * lab + 1], b)
        ti.atomic_max(radius2[lab], rmax)

    @ti.func
    def note_neighbours(neighbour2: ti.template(), pos: ti.template(), a: ti.i32, c: ti.i32):
        """Agents a and c have adjacent pixels: keep each one's nearest neighbour distance."""
        dx = pos[2 * a] - pos[2 * c]
        dy = pos[2 * a + 1] - pos[2 * c + 1]
        d2 = dx * dx + dy * dy
        if d2 < neighbour2[a]:  # a plain read first: the atomic (a CAS loop for floats) is rarely needed
            ti.atomic_min(neighbour2[a], d2)
        if d2 < neighbour2[c]:
            ti.atomic_min(neighbour2[c], d2)

    @ti.kernel
    def reduce_blocks(labels: ivec, pos: rvec, g: rvec, sums: rvec, stamps: ivec, count: ivec, rows: ivec,
                      radius2: rvec, neighbour2: rvec, stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                      nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real):
        """Fused per-cell sums of φ_d, qφ_d, ‖q−p_i‖²φ_d, ‖q−p_i‖²∂φ_d/∂t (MATH.md §2; eqs. 4.7, 4.8, 4.33,
        4.34–4.35) by the midpoint rule.

        Along a row the exponent of φ_d is quadratic in x, so φ at consecutive pixels follows the
        exact recurrence φ_{k+1} = φ_k r_k, r_{k+1} = r_k e^{−(Σ⁻¹)xx h²}; it is restarted from a fresh
        exp() every CHUNK pixels, which bounds the rounding drift to ~CHUNK ulps, and at every pixel
        where φ is below ``tiny`` (so an underflowed start cannot zero a chunk of a narrow target).
        """
        nblocks = (ny + rows_per_block - 1) // rows_per_block
        mx, my, ixx, ixy, iyy, coef = g[0], g[1], g[2], g[3], g[4], g[5]
        vx, vy, sxx, sxy, syy, tr = g[6], g[7], g[8], g[9], g[10], g[11]
        area = h * h
        ratio_step = ti.exp(-ixx * h * h)
        for b in range(nblocks):
            for j in range(b * rows_per_block, ti.min((b + 1) * rows_per_block, ny)):
                row = j * nx
                y = y0 + (j + 0.5) * h
                ey = y - my
                lab = labels[row]
                px, py = pos[2 * lab], pos[2 * lab + 1]
                s0, s1, s3, s4 = real(0.0), real(0.0), real(0.0), real(0.0)
                run_len = 0
                run_first_r2 = real(0.0)
                last_r2 = real(0.0)
                seen_a, seen_c = -1, -1  # last neighbour pair recorded, to skip repeated atomics
                phi = real(0.0)
                ratio = real(0.0)
                # ∂φ/∂t / φ = aᵀμ̇ + ½(aᵀΣ̇a − tr(Σ⁻¹Σ̇)) with a = Σ⁻¹(q − μ_d) (eqs. 4.34–4.35) is a
                # quadratic in ex = x − μx along the row: rate = r2c ex² + r1c ex + r0c.
                by, cy = ixy * ey, iyy * ey  # a = (ixx ex + by, ixy ex + cy)
                r2c = 0.5 * (sxx * ixx * ixx + 2.0 * sxy * ixx * ixy + syy * ixy * ixy)
                r1c = ixx * vx + ixy * vy + (sxx * ixx * by + sxy * (ixx * cy + ixy * by) + syy * ixy * cy)
                r0c = by * vx + cy * vy + 0.5 * (sxx * by * by + 2.0 * sxy * by * cy + syy * cy * cy - tr)
                chunk_left = 0
                for i in range(nx):
                    x = x0 + (i + 0.5) * h
                    ex = x - mx
                    if chunk_left == 0 or phi < tiny:  # tiny: restart at every pixel in the far tail,
                        chunk_left = CHUNK             # where φ may underflow and the ratio overflow
                        e0 = ex * (ixx * ex + 2.0 * ixy * ey) + iyy * ey * ey
                        phi = coef * area * ti.exp(-0.5 * e0)  # eq. 4.7, times the pixel area
                        # exponent difference to the next pixel: −ixx ex h − ½ ixx h² − ixy ey h
                        ratio = ti.exp(-ixx * ex * h - 0.5 * ixx * h * h - ixy * ey * h)
                    else:
                        phi *= ratio
                        ratio *= ratio_step
                    chunk_left -= 1
                    c = labels[row + i]
                    if c != lab:
                        flush_run(sums, stamps, count, rows, radius2, b * n + lab, lab, b, stamp, run_len,
                                  s0, s1, s0 * y, s3, s4, ti.max(run_first_r2, last_r2))
                        if lab != seen_a or c != seen_c:
                            note_neighbours(neighbour2, pos, lab, c)
                            seen_a, seen_c = lab, c
                        lab = c
                        px, py = pos[2 * lab], pos[2 * lab + 1]
                        s0, s1, s3, s4 = real(0.0), real(0.0), real(0.0), real(0.0)
                        run_len = 0
                    if j > 0:
                        below = labels[row - nx + i]
                        if below != c and (below != seen_a or c != seen_c):
                            note_neighbours(neighbour2, pos, c, below)
                            seen_a, seen_c = below, c
                    rate = (r2c * ex + r1c) * ex + r0c
                    dx = x - px
                    dy = y - py
                    r2 = dx * dx + dy * dy
                    w = phi * r2
                    s0 += phi
                    s1 += phi * x
                    s3 += w
                    s4 += w * rate
                    if run_len == 0:
                        run_first_r2 = r2
                    last_r2 = r2  # r² is convex along a row: a run's farthest pixel is an end
                    run_len += 1
                flush_run(sums, stamps, count, rows, radius2, b * n + lab, lab, b, stamp, run_len,
                          s0, s1, s0 * y, s3, s4, ti.max(run_first_r2, last_r2))

    @ti.kernel
    def combine_blocks(sums: rvec, stamps: ivec, count: ivec, rows: ivec, radius2: rvec, neighbour2: rvec,
                       out: rvec, n: ti.i32, stamp: ti.i32, nblocks: ti.i32):
        """Add each cell's block partials in increasing block order; reset the per-cell counters.

        out[9a + k]: k = 0..4 the five sums, 5 pixel count, 6 run count, 7 max r², 8 min neighbour d².
        """
        for a in range(n):
            t0, t1, t2, t3, t4 = real(0.0), real(0.0), real(0.0), real(0.0), real(0.0)
            for b in range(rows[2 * a], rows[2 * a + 1] + 1):
                slot = b * n + a
                if stamps[slot] == stamp:
                    t0 += sums[5 * slot + 0]
                    t1 += sums[5 * slot + 1]
                    t2 += sums[5 * slot + 2]
                    t3 += sums[5 * slot + 3]
                    t4 += sums[5 * slot + 4]
            o = 9 * a
            out[o + 0] = t0
            out[o + 1] = t1
            out[o + 2] = t2
            out[o + 3] = t3
            out[o + 4] = t4
            out[o + 5] = ti.cast(count[2 * a], real)
            out[o + 6] = ti.cast(count[2 * a + 1], real)
            out[o + 7] = radius2[a]
            out[o + 8] = neighbour2[a]
            count[2 * a] = 0
            count[2 * a + 1] = 0
            rows[2 * a] = nblocks
            rows[2 * a + 1] = -1
            radius2[a] = 0.0
            neighbour2[a] = big

    kernels = dict(fill_ints=fill_ints, copy_labels=copy_labels, fill_labels=fill_labels, seed_keys=seed_keys, merge_seeds=merge_seeds, clear_keys=clear_keys,
                   jfa_pass=jfa_pass, brute_labels=brute_labels, reduce_blocks=reduce_blocks,
                   find_neighbours=find_neighbours, repair_labels=repair_labels, adopt_seeds=adopt_seeds,
                   combine_blocks=combine_blocks)
    _KERNELS[real] = kernels
    return kernels


class VoronoiGrid:
    """Voronoi cells of n agents on a fine grid over a rectangle, and their integrals (MATH.md §2).

    Args:
        extent: (xmin, xmax, ymin, ymax) of the workspace Ω, in workspace length units.
        resolution: number of pixels along x. Pixels are square with side h = (xmax − xmin)/resolution;
            ny = round((ymax − ymin)/h). Pixel (i, j) has centre (xmin + (i+½)h, ymin + (j+½)h) and
            is integrated with the midpoint rule.
        labelling: "auto" (brute force when it is cheaper than JFA, otherwise JFA), "jfa" or "brute".
        warm_start: allow warm-started JFA when it is safe (see :meth:`warm_start_reach`).

    Taichi is initialised with the defaults (CPU, f64) if :func:`kltaichi.init` was not called first.
    """

    def __init__(self, extent=(0.0, 150.0, 0.0, 150.0), resolution: int = 600, labelling: str = "auto",
                 warm_start: bool = True):
        xmin, xmax, ymin, ymax = (float(v) for v in extent)
        if not (xmax > xmin and ymax > ymin) or not all(map(math.isfinite, (xmin, xmax, ymin, ymax))):
            raise GridInputError(f"extent must be (xmin, xmax, ymin, ymax) with xmin < xmax and ymin < ymax, "
                                 f"got {extent}")
        if int(resolution) != resolution or resolution < 2:
            raise GridInputError(f"resolution must be an integer ≥ 2, got {resolution}")
        if labelling not in _LABEL_MODES:
            raise GridInputError(f"labelling must be one of {_LABEL_MODES}, got {labelling!r}")
        import taichi as ti

        self.backend = backend.current()
        self._real_np = self.backend.numpy_real
        self.extent = (xmin, xmax, ymin, ymax)
        self.nx = int(resolution)
        self.h = (xmax - xmin) / self.nx
        self.ny = max(1, int(round((ymax - ymin) / self.h)))
        self.labelling = labelling
        self.warm_start = warm_start
        self._k = _kernels(self.backend.real)
        pixels = self.ny * self.nx
        self._labels = [ti.ndarray(ti.i32, pixels), ti.ndarray(ti.i32, pixels)]  # double buffer, flat j·nx + i
        self._cur = 0
        key_np = np.int64 if self._real_np == np.float64 else np.int32
        self._keys = ti.ndarray(ti.i64 if key_np == np.int64 else ti.i32, pixels)  # empty between calls
        self._keys.from_numpy(np.full(pixels, np.iinfo(key_np).max, dtype=key_np))
        self._big = _BIG[self._real_np]
        self._owner = ti.ndarray(ti.i32, pixels)  # seeding: lowest index at the smallest distance
        self._owner.from_numpy(np.full(pixels, np.iinfo(np.int32).max, dtype=np.int32))
        self._n = 0
        self._stamp = 0
        self._prev_positions: np.ndarray | None = None
        self._prev_reach_factor = math.inf
        self._prev_runs: float | None = None
        #: Accumulated wall time (s) of labelling and reduction, and the number of calls.
        self.timings = {"labelling": 0.0, "reduction": 0.0, "calls": 0}
        self._jfa_first_step = 1 << max(0, math.ceil(math.log2(max(self.nx, self.ny))) - 1)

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
        self._radius2 = ti.ndarray(real, n)
        self._radius2.from_numpy(np.zeros(n, dtype=self._real_np))
        self._neighbour2 = ti.ndarray(real, n)
        self._neighbour2.from_numpy(np.full(n, _BIG[self._real_np], dtype=self._real_np))
        self._out = np.zeros(9 * n, dtype=self._real_np)
        self._labelled_n = 0  # agents in the current label image (0: none)
        self._labelled_positions = None  # and where they were
        self._nbr = ti.ndarray(ti.i32, NEIGHBOUR_SLOTS * n)  # per-agent neighbour lists for the repair sweep
        self._nbr_count = ti.ndarray(ti.i32, n)
        self._changed = np.zeros(1, dtype=np.int32)
        self._n = n
        self._prev_positions = None
        self._prev_runs = None

    # ------------------------------------------------------------------ labelling
    def jfa_steps(self, first_step: int | None = None) -> list[int]:
        """JFA step sequence.

        Full pass (``first_step=None``): N/2, N/4, ..., 1 with N = 2^⌈log₂ max(nx, ny)⌉. (JFA+2's extra
        passes 2, 1 are not needed: the repair sweep after the passes corrects what they would.)
        Warm start (``first_step`` = 3^(p−1)): balanced-ternary steps 3^(p−1), ..., 3, 1. Any offset of
        up to (3^p − 1)/2 pixels per axis is a sum of ±steps, so p passes carry a label that far, against
        2^p − 1 for halving steps: ternary steps need fewer passes for the same reach.
        """
        if first_step is None:
            s, steps = self._jfa_first_step, []
            while s >= 1:
                steps.append(s)
                s //= 2
            return steps
        steps = []
        s = first_step
        while s >= 1:
            steps.append(s)
            s //= 3
        return steps

    @staticmethod
    def warm_first_step(reach: float) -> int:
        """Smallest balanced-ternary first step 3^(p−1) whose sequence reaches ``reach`` pixels, or 0
        if that would take more than WARM_MAX_PASSES passes."""
        for p in range(1, WARM_MAX_PASSES + 1):
            if reach <= (3 ** p - 1) / 2:
                return 3 ** (p - 1)
        return 0

    def warm_start_reach(self, positions: np.ndarray) -> float:
        """Pixels over which labels must propagate for a warm start to be exact, or inf if it is unsafe.

        Why a short pass suffices: let δ be the largest agent displacement since the previous labels.
        A pixel q can change from agent i to agent j only if, in the old configuration,
        0 ≤ ‖q − p_j‖ − ‖q − p_i‖ ≤ 2δ. The gradient of that difference has norm ≳ d_ij/(R_i + d_ij),
        where d_ij = ‖p_i − p_j‖ and R_i is the old cell's radius (the farthest pixel of V_i from p_i),
        so q lies within 2δ(R_i + d_ij)/d_ij of the i–j bisector, i.e. of the old cell of j, and
        the previous label j within that distance reaches q through passes whose steps sum past it.
        The bound uses, per cell, its nearest Voronoi neighbour on the grid (the smallest d_ij) and
        its radius, plus one pixel for the new seeds. It is conservative for spread-out agents
        (CVT-like, R_i ≈ d_i) and forbids warm starts for nearly coincident agents with large cells,
        whose bisector can swing far for a tiny move. It is inf for a first call, a new n, or a
        previous step with an empty cell.
        """
        if (self._prev_positions is None or not math.isfinite(self._prev_reach_factor)
                or np.shape(positions) != self._prev_positions.shape):
            return math.inf
        delta = float(np.sqrt(np.max(np.sum((positions - self._prev_positions) ** 2, axis=1))))
        return 2.0 * delta * self._prev_reach_factor / self.h + 1.0

    def _choose(self, n: int, positions: np.ndarray) -> tuple[str, int]:
        """Pick ("brute", 0), ("jfa-warm", s) or ("jfa-full", 0) for this call.

        Cost model (ns on the 2-core CPU, fitted to label timings from 8 to 10⁴ agents and 600² to
        4096²): the row sweep costs ~SWEEP_PIXEL_NS per pixel plus ~SWEEP_EVENT_NS·√n per label change
        along a row (an event scans the agents in a strip about a cell wide, ~√n of them; the count is
        the previous call's run count, or ny(1 + 2√n) before the first); JFA ~JFA_PASS_NS per pixel
        and pass, ~REPAIR_NS per pixel for the neighbour lists and the repair sweep, and JFA_CALL_NS
        for its dozen kernel launches.
        """
        if self.labelling == "brute":
            return "brute", 0
        first = 0
        if self.warm_start:
            first = self.warm_first_step(self.warm_start_reach(positions))
        if self.labelling == "auto":
            pixels = self.nx * self.ny
            passes = len(self.jfa_steps(first)) if first else len(self.jfa_steps())
            if self._sweep_ns_per_pixel(n) * pixels <= (JFA_PASS_NS * passes + REPAIR_NS) * pixels + JFA_CALL_NS:
                return "brute", 0
        return ("jfa-warm", first) if first else ("jfa-full", 0)

    def _sweep_ns_per_pixel(self, n: int) -> float:
        """The cost model's estimate of the exact row sweep, ns per pixel (see :meth:`_choose`)."""
        runs = self._prev_runs if self._prev_runs is not None else self.ny * (1 + 2 * math.sqrt(n))
        return SWEEP_PIXEL_NS + SWEEP_EVENT_NS * math.sqrt(n) * runs / (self.nx * self.ny)

    def _label(self, pos: np.ndarray, n: int, mode: str, first: int) -> None:
        k = self._k
        x0, y0, h, nx, ny = self.extent[0], self.extent[2], self.h, self.nx, self.ny
        if mode == "brute":
            xy = pos.reshape(-1, 2)
            order = np.argsort(xy[:, 0], kind="stable")
            rank = np.empty(n, dtype=np.int32)
            rank[order] = np.arange(n, dtype=np.int32)
            k["brute_labels"](self._labels[self._cur], np.ascontiguousarray(xy[order, 0]),
                              np.ascontiguousarray(xy[order, 1]), order.astype(np.int32), rank, n, nx, ny, x0, y0, h,
                              1e-9 * self.h)
            return
        if mode == "jfa-full":
            k["fill_labels"](self._labels[self._cur], -1, nx, ny)
        for stage in (0, 1):
            k["seed_keys"](self._keys, self._owner, pos, n, nx, ny, x0, y0, h, SEED_RADIUS, stage)
        k["merge_seeds"](self._owner, self._labels[self._cur], pos, n, nx, ny, x0, y0, h, SEED_RADIUS)
        k["clear_keys"](self._keys, self._owner, pos, n, nx, ny, x0, y0, h, SEED_RADIUS)
        for step in (self.jfa_steps(first) if mode == "jfa-warm" else self.jfa_steps()):
            k["jfa_pass"](self._labels[self._cur], self._labels[1 - self._cur], pos, step, nx, ny, x0, y0, h)
            self._cur = 1 - self._cur
        self._repair(pos, n)

    def _repair(self, pos: np.ndarray, n: int, rounds: int = 0) -> None:
        """Neighbour lists read off the labels (plus each agent's own pixel owner), then the restricted
        row sweep; again while a sweep changed labels (new adjacencies may have appeared), at most
        REPAIR_ROUNDS times."""
        k = self._k
        x0, y0, h, nx, ny = self.extent[0], self.extent[2], self.h, self.nx, self.ny
        labels = self._labels[self._cur]
        for _ in range(rounds or REPAIR_ROUNDS):
            k["fill_ints"](self._nbr, -1, NEIGHBOUR_SLOTS * n)
            k["fill_ints"](self._nbr_count, 0, n)
            k["find_neighbours"](labels, self._nbr, self._nbr_count, nx, ny, NEIGHBOUR_SLOTS)
            k["adopt_seeds"](labels, self._nbr, self._nbr_count, pos, n, nx, ny, x0, y0, h, NEIGHBOUR_SLOTS)
            self._changed[0] = 0
            k["repair_labels"](labels, self._nbr, self._nbr_count, pos, n, nx, ny, NEIGHBOUR_SLOTS, x0, y0, h,
                               1e-9 * h, self._changed)
            if self._changed[0] == 0:
                break

    @staticmethod
    def _check_positions(positions) -> np.ndarray:
        pos = np.ascontiguousarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] < 1:
            raise GridInputError(f"positions must have shape (n, 2) with n ≥ 1, got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise GridInputError("positions contain NaN or infinity")
        return pos

    # ------------------------------------------------------------------ public
    def integrate(self, positions, mean, cov, mean_rate=None, cov_rate=None, *, with_labels: bool = True,
                  method: str | None = None) -> CellIntegrals:
        """Label the grid by nearest agent and integrate φ_d over every cell (MATH.md §2, eqs. 4.8, 4.33).

        Args:
            positions: (n, 2) agent positions p_i (workspace units). Agents may lie anywhere; cells
                are clipped to the grid.
            mean, cov: μ_d (2,) and Σ_d (2, 2) of the target Gaussian φ_d (eq. 4.7); Σ_d must be SPD.
            mean_rate, cov_rate: μ̇_d (2,) and Σ̇_d (2, 2) (default zero), for ∂φ_d/∂t (eqs. 4.34–4.35).
            with_labels: copy the label image into the result (costs a copy of ny×nx int32).
            method: force "brute", "jfa-full" or "jfa-warm-<s>" (for tests and benchmarks).

        Returns:
            :class:`CellIntegrals`.
        """
        pos = self._check_positions(positions)
        import taichi as ti

        g = gaussian_parameters(mean, cov, mean_rate, cov_rate).astype(self._real_np)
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
        t0 = time.perf_counter()
        self._label(kpos, n, mode, first)
        self._labelled_n = n
        self._labelled_positions = pos.copy()
        ti.sync()
        t1 = time.perf_counter()

        k = self._k
        self._stamp += 1
        k["reduce_blocks"](self._labels[self._cur], kpos, g, self._sums, self._stamps, self._count, self._rows,
                           self._radius2, self._neighbour2, self._stamp, self._rows_per_block, n,
                           self.nx, self.ny, self.extent[0], self.extent[2], self.h)
        k["combine_blocks"](self._sums, self._stamps, self._count, self._rows, self._radius2, self._neighbour2,
                            self._out, n, self._stamp, self._nblocks)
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
                             neighbour_distance=np.where(out[:, 8] < 0.5 * self._big, neighbour, np.inf))

    def label(self, positions, *, track: bool = True) -> np.ndarray:
        """Labels only, for drawing: (ny, nx) nearest-agent image of ``positions``, no integrals.

        With ``track``, when the same agents were labelled last and none moved more than
        TRACK_MAX_MOVE pixels since, and it is cheaper than the exact row sweep, only the repair rounds
        are run from the previous labels (no JFA passes): exact while each agent's Voronoi neighbours
        stay among those its cell touched in the previous image (the small moves between consecutive
        frames of a recorded run), otherwise off by a few pixels, which a drawing does not show.
        Otherwise the exact sweep where it is the cheaper method; short JFA passes and the repair for
        moves up to TRACK_MAX_WARM_MOVE pixels; a full labelling beyond. Since it replaces the label image,
        the next :meth:`integrate` starts without a warm start.
        """
        pos = self._check_positions(positions)
        n = len(pos)
        kpos = pos.astype(self._real_np, copy=False).reshape(-1)
        if n != self._n:
            self._allocate_for(n)
        self._prev_positions = None  # integrate() must not warm-start from this image
        last = self._labelled_positions
        move = (float(np.max(np.abs(pos - last))) / self.h
                if track and last is not None and len(last) == n and self._labelled_n == n else math.inf)
        cold = "brute" if self.labelling == "brute" else self._choose(n, pos)[0]
        if move <= TRACK_MAX_MOVE and self.labelling != "brute" and REPAIR_NS < self._sweep_ns_per_pixel(n):
            self._repair(kpos, n, rounds=TRACK_ROUNDS)
        elif cold == "brute":
            self._label(kpos, n, "brute", 0)
        elif move <= TRACK_MAX_WARM_MOVE:
            # moderate moves: short passes carry the labels about as far as the agents moved, and the
            # repair rounds that end every JFA labelling correct the rest
            self._label(kpos, n, "jfa-warm", self.warm_first_step(2 * move + 1))
        else:
            self._label(kpos, n, "jfa-full", 0)
        self._labelled_n = n
        self._labelled_positions = pos.copy()
        return self.labels()

    def labels(self) -> np.ndarray:
        """A copy of the current label image, shape (ny, nx), labels[j, i] for pixel (i, j)."""
        out = np.empty((self.ny, self.nx), dtype=np.int32)
        self._k["copy_labels"](self._labels[self._cur], out, self.nx, self.ny)  # faster than to_numpy()
        return out

    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays of pixel-centre x (nx,) and y (ny,) coordinates."""
        xmin, _, ymin, _ = self.extent
        return xmin + (np.arange(self.nx) + 0.5) * self.h, ymin + (np.arange(self.ny) + 0.5) * self.h
