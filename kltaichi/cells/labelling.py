"""Labelling: every pixel gets the index of the agent nearest to its centre (docs/model.md §2).

Two exact methods, chosen per call by :mod:`.choice`:

* the **row sweep** (:func:`brute_labels`): per label change along a row it searches only the buckets
  of a uniform bucket grid of the agents that can hold the nearest agent and the next one along the row;
* the **jump-flooding algorithm** (JFA, Rong & Tan 2006) with window seeding, optional warm start
  (balanced-ternary steps from the previous labels) and the **repair sweep** over neighbour lists read
  off the labels, which makes its labels exact (see :func:`repair_labels`).

Only integer atomics (seeding keys, neighbour-list slots) are used, so the labels are deterministic.
"""


import math

import numpy as np

from .. import backend
from .choice import REPAIR_NS
from .common import kernel_types

#: Seeding window half-width in pixels (each agent seeds a (2r+1)² window around its pixel).
SEED_RADIUS = 2
#: Most passes of a warm start (reach (3^p − 1)/2 = 40 pixels); beyond that a full pass is done.
WARM_MAX_PASSES = 4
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

_KERNELS: dict = {}


def labelling_kernels(real) -> dict:
    """Build (once per precision) the labelling kernels; everything that changes is an argument."""
    if real in _KERNELS:
        return _KERNELS[real]
    t = kernel_types(real)
    ti, ivec, rvec, kvec, key_t, key_empty = t.ti, t.ivec, t.rvec, t.kvec, t.key_t, t.key_empty
    big, dist2, seed_pixel, bucket_of, column_range = t.big, t.dist2, t.seed_pixel, t.bucket_of, t.column_range
    # relative slack of the bucket searches' bounds: they only ever admit more buckets than needed
    slack = 1e-9 if real == ti.f64 else 1e-4
    # a few units of rounding of the kernels' float type: squared distances that close are treated as
    # possible ties, and crossings that uncertain as possibly anywhere in their error bound
    rounding = 8.0 * (2.0 ** -52 if real == ti.f64 else 2.0 ** -23)

    @ti.kernel
    def fill_ints(values: ivec, value: ti.i32, size: ti.i32):
        for k in range(size):
            values[k] = value

    @ti.kernel
    def fill_reals(values: rvec, value: real, size: ti.i32):
        for k in range(size):
            values[k] = value

    @ti.func
    def note_radius(cell_r2: ti.template(), pos: ti.template(), lab: ti.i32, xa: real, xb: real, y: real):
        """A run of pixel centres of one row from x = xa to xb labelled ``lab``: keep the largest squared
        distance from p_lab to a centre of its cell (convex along the row: an end of the run). Float max
        does not depend on the order of the updates."""
        dy = y - pos[2 * lab + 1]
        da = xa - pos[2 * lab]
        db = xb - pos[2 * lab]
        r2 = ti.max(da * da, db * db) + dy * dy
        if r2 > cell_r2[lab]:  # a plain read first: the atomic (a CAS loop for floats) is rarely needed
            ti.atomic_max(cell_r2[lab], r2)

    @ti.kernel
    def cell_radii(labels: ivec, pos: rvec, cell_r2: rvec, nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real):
        """The squared distance from each agent to the farthest pixel centre it labels (``cell_r2`` must
        hold 0 on entry), from the label image; the row sweep computes it as it labels."""
        for j in range(ny):
            y = y0 + (j + 0.5) * h
            start = 0
            lab = labels[j * nx]
            for i in range(1, nx + 1):
                # (Taichi's `or` reads both operands: the index is clamped to stay in the image)
                if i == nx or labels[j * nx + ti.min(i, nx - 1)] != lab:
                    note_radius(cell_r2, pos, lab, x0 + (start + 0.5) * h, x0 + (i - 0.5) * h, y)
                    if i < nx:
                        lab = labels[j * nx + i]
                        start = i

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
                    tie = 0
                    if count[best] <= k:
                        bx = pos[2 * best]
                        for s in range(count[best]):
                            c = nbr[best * k + s]
                            if c >= 0:
                                gap = pos[2 * c] - bx
                                dc = dist2(pos, c, x, y)
                                if gap > 0.0:
                                    # as in brute_labels: the earliest crossing the rounding bound allows
                                    xa = x + (dc - bd) / (2.0 * gap)
                                    err = rounding * ((dc + bd) / (2.0 * gap)
                                                      + ti.abs(xa - x) * (ti.abs(pos[2 * c]) + ti.abs(bx)) / gap
                                                      + ti.abs(xa))
                                    if err > 0.5 * margin:
                                        xa = ti.max(x, xa - err)
                                    crossing = ti.min(crossing, xa)
                        # a neighbour not to the right of b within rounding of it anywhere up to the crossing
                        # (the rounding grows with the distance): search every pixel
                        xend = ti.min(crossing, x0 + nx * h) - bx
                        by = pos[2 * best + 1]
                        reach2 = ti.max(xend * xend, (x - bx) * (x - bx)) + (y - by) * (y - by)
                        for s in range(count[best]):
                            c = nbr[best * k + s]
                            if c >= 0 and pos[2 * ti.max(c, 0)] <= bx:  # (`and` reads both operands)
                                dc = dist2(pos, c, x, y)
                                if dc - bd <= rounding * (dc + bd + 2.0 * reach2):
                                    tie = 1
                    next_scan = crossing - margin
                    if count[best] > k or tie == 1:
                        next_scan = x + 0.5 * h
                if labels[j * nx + i] != best:
                    labels[j * nx + i] = best
                    ti.atomic_add(changed[0], 1)

    @ti.func
    def axis_gap(v: real, lo: real, hi: real) -> real:
        """Distance from v to the interval [lo, hi] (0 inside it)."""
        return ti.max(0.0, ti.max(lo - v, v - hi))

    @ti.func
    def nearest_in_bucket(pos: ti.template(), bstart: ti.template(), bids: ti.template(), bk: ti.i32, x: real,
                          y: real, best: ti.i32, bd: real, bd2: real):
        """The nearer of ``best`` (squared distance ``bd``) and the agents of bucket bk to (x, y), ties to
        the lowest index; ``bd2`` is kept the smallest squared distance of another agent seen."""
        return nearest_in_slots(pos, bids, bstart[bk], bstart[bk + 1], x, y, best, bd, bd2)

    @ti.func
    def nearest_in_slots(pos: ti.template(), bids: ti.template(), first: ti.i32, last: ti.i32, x: real, y: real,
                         best: ti.i32, bd: real, bd2: real):
        """:func:`nearest_in_bucket` over the agents in slots [first, last) of the bucket grid: the buckets of
        one row are stored one after another, so a run of a row's columns is one run of slots."""
        for s in range(first, last):
            a = bids[s]
            if a != best:
                d = dist2(pos, a, x, y)
                if d < bd or (d == bd and a < best):
                    best = a
                    bd2 = bd
                    bd = d
                elif d < bd2:
                    bd2 = d
        return best, bd, bd2

    @ti.func
    def ring_seed(pos: ti.template(), bstart: ti.template(), bids: ti.template(), x: real, y: real, nbx: ti.i32,
                  nby: ti.i32, bx0: real, by0: real, bside: real):
        """Some agent near (x, y) and its squared distance (an upper bound for the nearest one): the
        nearest agent of the first non-empty ring of buckets around the bucket of (x, y), clamped."""
        ci = bucket_of(x, bx0, bside, nbx)
        cj = bucket_of(y, by0, bside, nby)
        best = -1
        bd = big
        bd2 = big
        r = 0
        while best < 0:
            for dj in range(-r, r + 1):
                bj = cj + dj
                if 0 <= bj < nby:
                    step = 1
                    if dj != -r and dj != r:
                        step = ti.max(2 * r, 1)  # inner rows of the ring: only its two side columns
                    di = -r
                    while di <= r:
                        bi = ci + di
                        if 0 <= bi < nbx:
                            best, bd, bd2 = nearest_in_bucket(pos, bstart, bids, bj * nbx + bi, x, y, best, bd, bd2)
                        di += step
            r += 1
        return best, bd

    @ti.func
    def nearest_agent(pos: ti.template(), bstart: ti.template(), bids: ti.template(), x: real, y: real,
                      best: ti.i32, bd: real, nbx: ti.i32, nby: ti.i32, bx0: real, by0: real, bside: real):
        """The agent nearest (x, y), ties to the lowest index, given an agent ``best`` at squared distance
        ``bd``: the bucket rows outward from y's, each over the columns within √(bd − gap_y²) of x, with
        bd the best so far (so the disc shrinks as nearer agents are found). Also returns the smallest
        squared distance of another agent in that disc (``big`` if none)."""
        bd2 = big
        cj = bucket_of(y, by0, bside, nby)
        # a pixel beside the bucket grid (outside the agents' bounding box in x, at gx from it) reads only the
        # buckets its disc meets: the columns unclamped first, the rows within √(bd − gx²)
        gx = axis_gap(x, bx0, bx0 + nbx * bside)
        for side in range(2):  # rows cj, cj + 1, ... then cj − 1, cj − 2, ...
            bj = cj if side == 0 else cj - 1
            while 0 <= bj < nby:
                gy = axis_gap(y, by0 + bj * bside, by0 + (bj + 1) * bside)
                if gy * gy + gx * gx > bd * (1.0 + 2.0 * slack):
                    break
                half = ti.sqrt(ti.max(bd - gy * gy, 0.0) + 2.0 * slack * bd)
                i0, i1 = column_range(x - half, x + half, bx0, bside, nbx)
                if i0 <= i1:  # columns i0..i1 of row bj: one run of slots
                    best, bd, bd2 = nearest_in_slots(pos, bids, bstart[bj * nbx + i0], bstart[bj * nbx + i1 + 1], x,
                                                     y, best, bd, bd2)
                bj += 1 if side == 0 else -1
        return best, bd, bd2

    @ti.func
    def first_crossing(pos: ti.template(), bstart: ti.template(), bids: ti.template(), b: ti.i32, bd: real,
                       x: real, y: real, xe: real, h: real, margin: real, nbx: ti.i32, nby: ti.i32, bx0: real,
                       by0: real, bside: real):
        """Where agents become nearer than b (nearest at x, squared distance bd) along the row, on [x, xe].

        Only agents with p_ax > p_bx can (the difference of squared distances has slope −2(p_ax − p_bx)), at
        their crossing x + (d_a − d_b)/(2(p_ax − p_bx)). Their difference falls along the row, so one that
        crosses before xe is nearer than b at (xe, y): it lies in the disc of radius ‖(xe, y) − p_b‖ about
        (xe, y). The bucket rows are searched outward from y over that disc's right of p_bx, and xe shrinks
        to a pixel past each first crossing found (a smaller xe's disc holds, right of p_bx, only agents the
        larger one held, so the buckets already read stay enough). Returns (X1, a1, X2, xe, uncertain): every
        agent whose crossing is ≤ the final xe was scanned, X1 the smallest crossing of those (``big`` if
        none), a1 its agent, X2 the second smallest, and whether a crossing's rounding error bound exceeded
        half the margin (it is then moved to the earliest point the bound allows)."""
        bx = pos[2 * b]
        by = pos[2 * b + 1]
        first = big
        second = big
        a1 = -1
        uncertain = 0
        dg2 = ((xe - bx) * (xe - bx) + (y - by) * (y - by)) * (1.0 + 2.0 * slack) + margin * margin
        cj = bucket_of(y, by0, bside, nby)
        # a stretch beside the bucket grid (right of the agents' bounding box) meets only the rows within
        # √(D_g² − gx²) of y, gx = x − the grid's right edge; and no bucket right of it (columns unclamped)
        gx = ti.max(0.0, x - (bx0 + nbx * bside))
        for side in range(2):
            bj = cj if side == 0 else cj - 1
            while 0 <= bj < nby:
                gy = axis_gap(y, by0 + bj * bside, by0 + (bj + 1) * bside)
                if gy * gy + gx * gx > dg2:
                    break
                half = ti.sqrt(dg2 - gy * gy)
                # the row's columns that meet the disc, right of p_bx: one run of slots (a crossing found
                # further on only shrinks the disc, so the run stays enough)
                i0, i1 = column_range(ti.max(bx, xe - half), xe + half, bx0, bside, nbx)
                if i0 <= i1:
                    for s in range(bstart[bj * nbx + i0], bstart[bj * nbx + i1 + 1]):
                        a = bids[s]
                        gap = pos[2 * a] - bx
                        if gap > 0.0:
                            da = dist2(pos, a, x, y)
                            xa = x + (da - bd) / (2.0 * gap)
                            # the rounding of d_a − d_b and of the gap, divided by the gap: for nearly
                            # vertically aligned agents the computed crossing can be pixels off, so the
                            # earliest crossing its error allows is used, and no owner is taken as known
                            err = rounding * ((da + bd) / (2.0 * gap)
                                              + ti.abs(xa - x) * (ti.abs(pos[2 * a]) + ti.abs(bx)) / gap + ti.abs(xa))
                            if err > 0.5 * margin:
                                xa = ti.max(x, xa - err)
                                uncertain = 1
                            if xa < first:
                                second = first
                                first = xa
                                a1 = a
                                if ti.max(xa, x) + h < xe:  # a shorter stretch: a smaller disc from here on
                                    xe = ti.max(xa, x) + h
                                    dg2 = ((xe - bx) * (xe - bx) + (y - by) * (y - by)) * (1.0 + 2.0 * slack) \
                                        + margin * margin
                            elif xa < second:
                                second = xa
                bj += 1 if side == 0 else -1
        return first, a1, second, xe, uncertain

    def make_brute_labels(serial: bool):
        """The row sweep as a kernel: its rows in parallel, or (``serial``) one after another in the
        launching thread (see choice.serial_loops)."""

        @ti.kernel
        def brute_labels(labels: ivec, pos: rvec, cell_r2: rvec, bstart: ivec, bids: ivec, nbx: ti.i32, nby: ti.i32,
                         bx0: real, by0: real, bside: real, nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real,
                         margin: real, runs: ivec, nruns: ivec, run_slots: ti.i32):
            """Exact nearest-agent labels by a sweep along each row, over a uniform bucket grid of the agents
            (docs/model.md §2).

            At a rescan pixel q = (x, y) the nearest agent b is found exactly: from the previous pixel's agent
            (or, at a row's start, the nearest agent of the first non-empty ring of buckets), every bucket
            within the current best distance is scanned (:func:`nearest_agent`; ties to the lowest index).
            Along the row, ‖q − p_a‖² − ‖q − p_b‖² is linear in x with slope −2(p_ax − p_bx), so only agents
            with p_ax > p_bx can take over, at X_a = x + (d_a − d_b)/(2(p_ax − p_bx)). The first crossing is
            searched over a guessed stretch [x, X_g], X_g = max(x, p_bx) + √d_b + h (about the cell's far
            side): an agent that crosses before X_g is nearer than b at (X_g, y), so the buckets that meet
            the disc of radius D_g = ‖(X_g, y) − p_b‖ about (X_g, y), right of p_bx, hold it
            (:func:`first_crossing`, which shrinks the stretch to a pixel past each crossing found). If the first
            crossing found is before X_g, it is exact; otherwise b holds the whole stretch. The next exact scan is at the first pixel with x ≥ X − margin (or ≥ X_g). There the owner
            is known without a search when the pixel is past the first crossing X₁ (agent a₁) and before the
            second X₂, both among every agent whose crossing lies in the searched stretch: an agent c nearer
            than a₁ there would be nearer than b too, so its crossing would lie in [X₁, x], i.e. X₂ ≤ x. A pixel
            within 10⁻⁶ h of a computed crossing is searched.

            Rounding: a crossing is computed as x + (d_a − d_b)/(2 gap), whose error grows as the gap shrinks
            (nearly vertically aligned agents); where its error bound exceeds half the margin, the earliest
            crossing the bound allows is used and the next owner is searched, not taken as known. Where another
            agent is within rounding of the nearest (agents with the same x, whose float distances may tie at
            some pixels of the row and not at others), every pixel is searched until that is no longer so. So
            the labels follow the float comparison, ties to the lowest index, except within the rounding of a
            crossing that is itself within a few ulps of a pixel centre. Cost per row:
            nx plus, per label change, the agents of a dozen buckets about a cell wide, whatever n and however
            clustered the agents are (the buckets hold one agent each on average over the agents' bounding
            box; 2 to 3 per non-empty bucket in the clusters of a scale run). The x-sorted strip this replaces
            scanned ~√n agents per change, 6× (2000 agents) to 19× (10⁴) slower on real runs.

            It also lists each row's runs of equal labels, for the sub-pixel rule's pass 1 (see
            :func:`kltaichi.cells.reduce` ``subpixel_block``): the first pixel of run r of row j in
            runs[j·run_slots + r], and their number in nruns[j] (−1 for a row with more than ``run_slots``).

            Parallel structure: one thread per row here (ny threads, enough for the CPU's cores). On CUDA,
            one thread per row segment of ~64 pixels, each starting with a ring seed, gives the tens of
            thousands of threads a GPU needs; the threads of a warp read neighbouring buckets.
            """
            safe = 1e-6 * h  # how far from every computed crossing a pixel must be to skip the nearest search
            ti.loop_config(serialize=serial)  # the whole sweep in the launching thread (see choice.serial_loops)
            for j in range(ny):
                y = y0 + (j + 0.5) * h
                next_scan = -big
                best = -1
                last = -1  # the label of the row's last run so far
                r = 0  # runs of the row so far
                # the agent proved nearest on (known_lo, known_hi) by the last crossing search (see below)
                known = -1
                known_lo = big
                known_hi = -big
                i = 0
                while i < nx:
                    x = x0 + (i + 0.5) * h
                    if x >= next_scan:
                        bd = big
                        tie = 0  # another agent within rounding of the nearest here
                        if known >= 0 and known_lo <= x <= known_hi:
                            best = known
                            bd = dist2(pos, best, x, y)
                        else:
                            if best >= 0:
                                bd = dist2(pos, best, x, y)
                            else:
                                best, bd = ring_seed(pos, bstart, bids, x, y, nbx, nby, bx0, by0, bside)
                            bd2 = big
                            best, bd, bd2 = nearest_agent(pos, bstart, bids, x, y, best, bd, nbx, nby, bx0, by0, bside)
                            # the rounding of the squared distances grows along the stretch to their largest there
                            xr = ti.max(x, pos[2 * best]) + ti.sqrt(bd) + 2.0 * h - pos[2 * best]
                            reach2 = xr * xr + (y - pos[2 * best + 1]) * (y - pos[2 * best + 1])
                            if bd2 - bd <= rounding * (bd + bd2 + 2.0 * reach2):
                                tie = 1
                        known = -1
                        if tie == 1:
                            # a tie up to rounding (e.g. two agents with the same x, whose float distances may
                            # tie at some pixels of the row and not at others): search again at the next pixel
                            next_scan = x + 0.5 * h
                        else:
                            xg = ti.max(x, pos[2 * best]) + ti.sqrt(bd) + h  # about the cell's far side
                            crossing, taker, second, xe, uncertain = first_crossing(pos, bstart, bids, best, bd, x, y,
                                                                                    xg + h, h, margin, nbx, nby, bx0,
                                                                                    by0, bside)
                            if crossing > xg:  # b holds the stretch; beyond it, search again
                                next_scan = xg
                            else:
                                next_scan = crossing - margin
                                if uncertain == 0:
                                    known = taker
                                    known_lo = crossing + safe
                                    known_hi = ti.min(second, xe) - safe
                    # b holds every pixel up to the next one with x ≥ next_scan: find it (estimated, then
                    # checked with the same x as above) and fill the run in one tight loop
                    stop = nx
                    if next_scan <= x0 + (nx - 0.5) * h:
                        stop = ti.cast(ti.max(ti.min((next_scan - x0) / h - 0.5, nx - 1.0), i + 1.0), ti.i32)
                        while stop > i + 1 and x0 + (stop - 1 + 0.5) * h >= next_scan:
                            stop -= 1
                        while stop < nx and x0 + (stop + 0.5) * h < next_scan:
                            stop += 1
                    for k in range(j * nx + i, j * nx + stop):
                        labels[k] = best
                    if best != last:  # a new run of equal labels starts at pixel i
                        if r < run_slots:
                            runs[j * run_slots + r] = i
                        r += 1
                        last = best
                    note_radius(cell_r2, pos, best, x, x0 + (stop - 0.5) * h, y)
                    i = stop
                if r > run_slots:
                    r = -1  # more runs than slots: the row is not listed
                nruns[j] = r

        return brute_labels

    brute_labels = make_brute_labels(False)
    brute_labels_serial = make_brute_labels(True)

    kernels = dict(fill_ints=fill_ints, fill_reals=fill_reals, cell_radii=cell_radii, copy_labels=copy_labels,
                   fill_labels=fill_labels, seed_keys=seed_keys,
                   merge_seeds=merge_seeds, clear_keys=clear_keys, jfa_pass=jfa_pass, brute_labels=brute_labels,
                   brute_labels_serial=brute_labels_serial,
                   find_neighbours=find_neighbours, repair_labels=repair_labels, adopt_seeds=adopt_seeds)
    kernels = {name: backend.Launcher(k) for name, k in kernels.items()}
    _KERNELS[real] = kernels
    return kernels


class LabellingMixin:
    """The labelling half of :class:`~kltaichi.cells.VoronoiGrid`: JFA steps, warm-start bound, the
    labelling of one call, and :meth:`label` for drawing. It uses the grid's buffers (``_labels``,
    ``_keys``, ``_owner``, ``_nbr``...), allocated by the grid."""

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

    def _label(self, pos: np.ndarray, n: int, mode: str, first: int, buckets=None, serial: bool = False) -> None:
        """Label the grid for the flat positions ``pos`` by ``mode`` ("brute", "jfa-full" or "jfa-warm"
        with first step ``first``); ``buckets``: the grid's bucket grid of these agents, if already built;
        ``serial``: the row sweep in the launching thread (see choice.serial_loops)."""
        k = self._k
        x0, y0, h, nx, ny = self.extent[0], self.extent[2], self.h, self.nx, self.ny
        if mode == "brute":
            if buckets is None:
                buckets = self._buckets(pos.reshape(-1, 2))
            k["brute_labels_serial" if serial else "brute_labels"](
                self._labels[self._cur], pos, self._cell_r2, *buckets, nx, ny, x0, y0, h, 1e-9 * self.h, self._runs,
                self._nruns, self._run_slots)
            self._runs_valid = 1
            return
        self._runs_valid = 0  # only the row sweep lists the runs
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
        serial = self._serial_loops(n)
        if move <= TRACK_MAX_MOVE and self.labelling != "brute" and REPAIR_NS < self._sweep_ns_per_pixel(n):
            self._repair(kpos, n, rounds=TRACK_ROUNDS)
        elif cold == "brute":
            self._label(kpos, n, "brute", 0, serial=serial)
        elif move <= TRACK_MAX_WARM_MOVE:
            # moderate moves: short passes carry the labels about as far as the agents moved, and the
            # repair rounds that end every JFA labelling correct the rest
            self._label(kpos, n, "jfa-warm", self.warm_first_step(2 * move + 1))
        else:
            self._label(kpos, n, "jfa-full", 0)
        self._k["fill_reals"](self._cell_r2, 0.0, n)  # the sweep's cell radii: integrate() expects 0 on entry
        self._labelled_n = n
        self._labelled_positions = pos.copy()
        return self.labels()

    def labels(self) -> np.ndarray:
        """A copy of the current label image, shape (ny, nx), labels[j, i] for pixel (i, j)."""
        out = np.empty((self.ny, self.nx), dtype=np.int32)
        self._k["copy_labels"](self._labels[self._cur], out, self.nx, self.ny)  # faster than to_numpy()
        return out
