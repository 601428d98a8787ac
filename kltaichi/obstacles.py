"""Obstacles removed from the workspace: polygons and discs, their convex pieces and the per-pixel table
(docs/model.md §8). Pure NumPy.

Ω_free = Ω minus the union of the obstacles. Exact shapes (a polygon, or the true circle of a disc) serve
:meth:`Obstacles.contains` and :meth:`Obstacles.project`. The grid integrals use disjoint convex *pieces*
instead: a convex polygon is one piece, a non-convex one is ear-clipped into triangles that are then merged
greedily into convex pieces (Hertel–Mehlhorn), and a disc of radius r is replaced by its inscribed regular
N-gon, N = ⌈π / acos(1 − 0.01 h / r)⌉ clamped to [16, 1024], whose sagitta is ≤ 0.01 h (h the pixel side
given to :class:`Obstacles`). Since the N-gon is inscribed, a point on the circle lies outside it: the
integrals see a disc slightly smaller than the one ``contains`` and ``project`` see.

Tolerances: a length ``tol`` = max(1e-9 h, 64 ε X), X the largest coordinate, decides "on the boundary" and
"touching" (validation, ``contains``, ``project``); the pixel classification uses 1e-12 h.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: points × edges per NumPy block (bounds the memory of the vectorised tests)
_BLOCK = 1 << 21


# ---------------------------------------------------------------------------------------------- shapes
@dataclass(frozen=True)
class Obstacle:
    """A polygon (``vertices``, either orientation, not closed) or a disc (``centre``, ``radius``)
    (docs/model.md §8)."""

    kind: str
    vertices: tuple | None = None
    centre: tuple | None = None
    radius: float | None = None


def polygon(vertices) -> Obstacle:
    """A polygon obstacle from ((x, y), ...), either orientation, last vertex ≠ first (docs/model.md §8)."""
    return Obstacle("polygon", vertices=tuple(tuple(float(c) for c in v) for v in vertices))


def disc(centre, radius) -> Obstacle:
    """A disc obstacle of ``radius`` around ``centre``; the grid integrals use its inscribed N-gon (docs/model.md §8)."""
    return Obstacle("disc", centre=tuple(float(c) for c in centre), radius=float(radius))


@dataclass(frozen=True)
class PixelTable:
    """Which convex pieces meet each pixel of a grid (docs/model.md §8).

    status (ny·nx,) int32: −1 free (meets no piece), −2 covered (by one piece, or by the union:
    covered_area ≥ h²(1 − 1e-12)), else k ≥ 0, an offset into ``lists``, which holds at k the count c and
    then c piece indices (increasing). Piece p's vertices (counter-clockwise) are
    ``vertices[2 piece_start[p] : 2 piece_start[p+1]]``, x and y interleaved. covered_area is the area of
    pixel ∩ union of the obstacles' pieces (exact up to rounding; the pixel's area for −2, 0 for −1).
    """

    status: np.ndarray
    lists: np.ndarray
    piece_start: np.ndarray
    vertices: np.ndarray
    covered_area: np.ndarray


# ---------------------------------------------------------------------------------------------- helpers
def _signed_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _turns(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross products of consecutive edges at each vertex, and |d_in| |d_out| (for relative tests)."""
    d_in = v - np.roll(v, 1, axis=0)
    d_out = np.roll(v, -1, axis=0) - v
    cross = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
    return cross, np.hypot(*d_in.T) * np.hypot(*d_out.T)


def _is_convex(v: np.ndarray) -> bool:
    """True for a counter-clockwise polygon with no right turn (up to 1e-12 relative)."""
    cross, scale = _turns(v)
    return bool(np.all(cross >= -1e-12 * scale))


def _segment_d2(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance (N, E) from points p (N, 2) to segments a→b (E, 2), and the nearest points' parameter t."""
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    l2 = np.where(l2 > 0, l2, 1.0)
    dx = p[:, None, 0] - a[None, :, 0]
    dy = p[:, None, 1] - a[None, :, 1]
    t = np.clip((dx * ab[:, 0] + dy * ab[:, 1]) / l2, 0.0, 1.0)
    ex = dx - t * ab[:, 0]
    ey = dy - t * ab[:, 1]
    return ex * ex + ey * ey, t


def _pointwise_d2(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance (N,) from each point p[k] to its own segment a[k]→b[k]."""
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(l2 > 0, l2, 1.0), 0.0, 1.0)
    e = p - a - t[:, None] * ab
    return np.einsum("ij,ij->i", e, e)


def _boundary_d2(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance (N,) from points to the nearest of segments a→b, in blocks."""
    out = np.empty(len(p))
    step = max(1, _BLOCK // max(1, len(a)))
    for s in range(0, len(p), step):
        out[s:s + step] = _segment_d2(p[s:s + step], a, b)[0].min(axis=1)
    return out


def _even_odd(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Crossing-number test of points p (N, 2) against polygon v (n, 2); the boundary is decided arbitrarily."""
    a, b = v, np.roll(v, -1, axis=0)
    out = np.empty(len(p), bool)
    step = max(1, _BLOCK // len(v))
    dy = b[:, 1] - a[:, 1]
    safe = np.where(dy != 0, dy, 1.0)
    for s in range(0, len(p), step):
        px, py = p[s:s + step, 0:1], p[s:s + step, 1:2]
        spans = (a[:, 1] > py) != (b[:, 1] > py)
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / safe
        out[s:s + step] = (np.count_nonzero(spans & (px < x_cross), axis=1) % 2) == 1
    return out


def _clip_stage(poly: np.ndarray, count: np.ndarray, s: np.ndarray, axis: int | None = None,
                bound: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One Sutherland–Hodgman stage for a batch: keep s ≤ 0 of polygons poly (K, V, 2) with ``count`` vertices.

    s (K, V) is the signed value of the half-plane at each vertex; for an axis-aligned line (``axis``,
    ``bound`` (K,)) the new vertices get that coordinate exactly.
    """
    k, v = s.shape
    idx = np.arange(v)
    valid = idx[None, :] < count[:, None]
    nxt = np.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)
    s_next = np.take_along_axis(s, nxt, axis=1)
    q = np.take_along_axis(poly, nxt[:, :, None], axis=1)
    inside = s <= 0
    keep = valid & inside
    cross = valid & (inside != (s_next <= 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, s / np.where(cross, s - s_next, 1.0), 0.0)
    x = poly + t[:, :, None] * (q - poly)
    if axis is not None:
        x[:, :, axis] = np.broadcast_to(bound[:, None], (k, v))
    emit = keep.astype(np.int64) + cross
    total = emit.sum(axis=1)
    pos = np.cumsum(emit, axis=1) - emit
    out = np.zeros((k, max(1, int(total.max(initial=0))), 2))
    rows = np.broadcast_to(np.arange(k)[:, None], (k, v))
    out[rows[keep], pos[keep]] = poly[keep]
    out[rows[cross], (pos + keep)[cross]] = x[cross]
    return out, total


def _area_batch(poly: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Shoelace areas (K,) of a batch of polygons with ``count`` vertices each (0 below 3 vertices)."""
    k, v = poly.shape[:2]
    idx = np.arange(v)
    valid = idx[None, :] < count[:, None]
    nxt = np.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, 0)
    q = np.take_along_axis(poly, nxt[:, :, None], axis=1)
    term = poly[:, :, 0] * q[:, :, 1] - q[:, :, 0] * poly[:, :, 1]
    return np.where(count >= 3, 0.5 * np.where(valid, term, 0.0).sum(axis=1), 0.0)


def _convex_overlap_area(a: np.ndarray, b: np.ndarray) -> float:
    """Area of the intersection of two counter-clockwise convex polygons."""
    origin = a.mean(axis=0)
    poly, count = (a - origin)[None], np.array([len(a)])
    b = b - origin
    for p0, p1 in zip(b, np.roll(b, -1, axis=0)):
        n = np.array([p1[1] - p0[1], p0[0] - p1[0]])
        poly, count = _clip_stage(poly, count, poly @ n - p0 @ n)
        if count[0] < 3:
            return 0.0
    return float(_area_batch(poly, count)[0])


def _row_ranges(v: np.ndarray, lines: np.ndarray, xs: np.ndarray, tol: float):
    """For the pixel rows between consecutive ``lines`` (y) and the pixel edges ``xs``, the column runs
    [start, stop) of pixels whose interior meets the convex piece v, and of pixels with all 4 corners in it.

    Row by row this is the separating-axis test: the piece ∩ slab is convex, so a pixel meets it iff their
    x-extents overlap (by more than tol), and its corners are in it iff they lie on the chords at the slab's
    two lines (within tol).
    """
    p, q = v, np.roll(v, -1, axis=0)
    dy = q[:, 1] - p[:, 1]
    lo_e, hi_e = np.minimum(p[:, 1], q[:, 1]), np.maximum(p[:, 1], q[:, 1])
    y = lines[:, None]
    meets = (y >= lo_e - tol) & (y <= hi_e + tol)
    t = np.clip((np.clip(y, lo_e, hi_e) - p[:, 1]) / np.where(dy != 0, dy, 1.0), 0.0, 1.0)
    x = p[:, 0] + t * (q[:, 0] - p[:, 0])
    xa = np.where(dy == 0, np.minimum(p[:, 0], q[:, 0]), x)
    xb = np.where(dy == 0, np.maximum(p[:, 0], q[:, 0]), x)
    ca = np.where(meets, xa, np.inf).min(axis=1)  # chord of the piece on each line (empty: inf, −inf)
    cb = np.where(meets, xb, -np.inf).max(axis=1)
    inner = (v[:, 1] > lines[:-1, None]) & (v[:, 1] < lines[1:, None])  # vertices strictly inside each slab
    a = np.minimum(np.minimum(ca[:-1], ca[1:]), np.where(inner, v[:, 0], np.inf).min(axis=1))
    b = np.maximum(np.maximum(cb[:-1], cb[1:]), np.where(inner, v[:, 0], -np.inf).max(axis=1))
    big_a, small_b = np.maximum(ca[:-1], ca[1:]), np.minimum(cb[:-1], cb[1:])
    n = len(xs) - 1
    o_start = np.clip(np.searchsorted(xs, a + tol, "right") - 1, 0, n)  # first pixel with x1 > a + tol
    o_stop = np.clip(np.searchsorted(xs, b - tol, "left"), 0, n)  # past the last with x0 < b − tol
    c_start = np.clip(np.searchsorted(xs, big_a - tol, "left"), 0, n)  # first with x0 ≥ A − tol
    c_stop = np.clip(np.searchsorted(xs, small_b + tol, "right") - 1, 0, n)  # past the last with x1 ≤ B + tol
    return (o_start, o_stop), (c_start, c_stop)


def _disc_sides(radius: float, h: float) -> int:
    """N of the inscribed regular N-gon with sagitta ≤ 0.01 h, clamped to [16, 1024] (a radius so large that
    1 − 0.01 h/r rounds to 1 gets the most sides)."""
    c = max(-1.0, 1.0 - 0.01 * h / radius)
    if c >= 1.0:
        return 1024
    n = 16 if c <= -1.0 else math.ceil(math.pi / math.acos(c))
    return int(min(1024, max(16, n)))


#: Most vertices of one convex piece: the engine clips a cell's polygon (up to 24 vertices) by a piece in a buffer
#: of 36 (``reduce.CLIP_VERTICES``), so a piece may add at most 12; larger convex pieces are split by chords.
PIECE_VERTICES = 12


def _split_convex(v: np.ndarray, limit: int = PIECE_VERTICES) -> list[np.ndarray]:
    """A convex counter-clockwise polygon as disjoint convex pieces of at most ``limit`` vertices, halved
    recursively along the chord between vertex 0 and the middle one (docs/model.md §8)."""
    if len(v) <= limit:
        return [v]
    m = len(v) // 2
    return _split_convex(v[: m + 1], limit) + _split_convex(np.concatenate([v[m:], v[:1]]), limit)


def _ear_clip(v: np.ndarray) -> list[list[int]]:
    """Triangles (index triples, counter-clockwise) of a simple counter-clockwise polygon."""
    n = len(v)
    prev = np.roll(np.arange(n), 1)
    nxt = np.roll(np.arange(n), -1)
    alive = np.ones(n, bool)
    tiny = 1e-14 * float(np.ptp(v, axis=0).max()) ** 2

    def cross(i):
        a, b, c = v[prev[i]], v[i], v[nxt[i]]
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - b[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - b[..., 0])

    def is_ear(i: int) -> bool:
        if cross(i) <= tiny:
            return False
        ring = np.flatnonzero(alive)
        blockers = ring[cross(ring) <= tiny]  # reflex (or flat) vertices are the only possible blockers
        blockers = blockers[(blockers != prev[i]) & (blockers != nxt[i]) & (blockers != i)]
        if not blockers.size:
            return True
        a, b, c, q = v[prev[i]], v[i], v[nxt[i]], v[blockers]
        c1 = (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])
        c2 = (c[0] - b[0]) * (q[:, 1] - b[1]) - (c[1] - b[1]) * (q[:, 0] - b[0])
        c3 = (a[0] - c[0]) * (q[:, 1] - c[1]) - (a[1] - c[1]) * (q[:, 0] - c[0])
        return not np.any((c1 >= -tiny) & (c2 >= -tiny) & (c3 >= -tiny))

    triangles: list[list[int]] = []
    remaining = n
    ear = np.array([is_ear(i) for i in range(n)])
    i, stalled, refreshed = 0, 0, False
    while remaining > 3:
        flat = abs(cross(i)) <= tiny  # collinear: drop the vertex, the region is unchanged
        clip = flat or ear[i]
        if not clip and stalled > remaining:
            if not refreshed:  # recompute every flag once before giving up
                ring = np.flatnonzero(alive)
                ear[ring] = [is_ear(j) for j in ring]
                refreshed, stalled = True, 0
                continue
            ring = np.flatnonzero(alive)  # rounding left no ear: clip the most convex vertex
            i = int(ring[np.argmax(cross(ring))])
            clip = True
        if clip:
            p, q = prev[i], nxt[i]
            if not flat:
                triangles.append([int(p), int(i), int(q)])
            alive[i] = False
            nxt[p], prev[q] = q, p
            remaining -= 1
            ear[p], ear[q] = is_ear(p), is_ear(q)
            i, stalled, refreshed = int(q), 0, False
        else:
            i = int(nxt[i])
            stalled += 1
    last = int(np.flatnonzero(alive)[0])
    if abs(cross(last)) > tiny:
        triangles.append([int(prev[last]), last, int(nxt[last])])
    return triangles


def _merge_convex(v: np.ndarray, pieces: list[list[int]]) -> list[list[int]]:
    """Greedily merge pieces sharing an edge while the union stays convex (Hertel–Mehlhorn)."""
    pieces = [list(p) for p in pieces]
    live = [True] * len(pieces)
    owner = {(p[k], p[(k + 1) % len(p)]): i for i, p in enumerate(pieces) for k in range(len(p))}
    changed = True
    while changed:
        changed = False
        for i in range(len(pieces)):
            if not live[i]:
                continue
            p = pieces[i]
            for k in range(len(p)):
                a, b = p[k], p[(k + 1) % len(p)]
                j = owner.get((b, a))
                if j is None or j == i or not live[j]:
                    continue
                q = pieces[j]
                ka = p.index(b)
                pr = p[ka:] + p[:ka]  # b … a
                kb = q.index(a)
                qr = q[kb:] + q[:kb]  # a … b
                merged = pr + qr[1:-1]
                if not _is_convex(v[merged]):
                    continue
                for e in range(len(p)):
                    owner.pop((p[e], p[(e + 1) % len(p)]), None)
                for e in range(len(q)):
                    owner.pop((q[e], q[(e + 1) % len(q)]), None)
                pieces[i] = merged
                live[j] = False
                for e in range(len(merged)):
                    owner[(merged[e], merged[(e + 1) % len(merged)])] = i
                changed = True
                break
    return [p for p, ok in zip(pieces, live) if ok]


# ---------------------------------------------------------------------------------------------- obstacles
class Obstacles:
    """Validated obstacles, their disjoint convex pieces and the tests on their exact shapes (docs/model.md §8)."""

    def __init__(self, shapes: Sequence[Obstacle], h: float, *, _pieces: dict | None = None):
        """Validate and decompose ``shapes``; h is the grid's pixel side (sets the disc polygonisation)
        (docs/model.md §8). ``_pieces`` (internal) gives ready convex pieces for some shapes by index."""
        h = float(h)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"obstacles: the pixel side h must be finite and > 0, got {h!r}")
        self.shapes: tuple[Obstacle, ...] = tuple(shapes)
        self.h = h
        coords = []
        for k, shape in enumerate(self.shapes):
            coords.append(self._check_shape(k, shape))
        big = max([float(np.abs(c).max()) for c in coords if c.size], default=0.0)
        self.tol = max(1e-9 * h, 64 * np.finfo(float).eps * big)
        self._poly: dict[int, np.ndarray] = {}  # counter-clockwise vertices of each polygon
        self.pieces: list[np.ndarray] = []
        owners: list[int] = []
        given = _pieces or {}
        for k, shape in enumerate(self.shapes):
            if shape.kind == "polygon":
                v = coords[k]
                self._check_simple(k, v)
                if _signed_area(v) < 0:
                    v = v[::-1].copy()
                self._poly[k] = v
                parts = [np.asarray(p, float) for p in given[k]] if k in given else self._decompose(v)
            else:
                n = _disc_sides(shape.radius, h)
                theta = 2 * np.pi * np.arange(n) / n
                parts = [np.asarray(shape.centre) + shape.radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)]
            self.pieces.extend(parts)
            owners.extend([k] * len(parts))
        self.piece_owner = np.asarray(owners, dtype=np.int64)
        #: the pieces the pixel table (and the engine) uses: ``pieces`` split so that none has more than
        #: PIECE_VERTICES vertices
        self.table_pieces = [q for v in self.pieces for q in _split_convex(v)]
        self._bbox = np.array([self._shape_bbox(k) for k in range(len(self.shapes))]).reshape(-1, 4)
        self._check_overlaps()
        self._build_boundary()

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_shape(k: int, shape: Obstacle) -> np.ndarray:
        name = f"obstacles[{k}]"
        if not isinstance(shape, Obstacle):
            raise ValueError(f"{name}: expected an Obstacle, got {type(shape).__name__}; "
                             "build it with polygon() or disc()")
        if shape.kind == "disc":
            if shape.centre is None or shape.radius is None:
                raise ValueError(f"{name}: a disc needs a centre and a radius; build it with disc(centre, radius)")
            c = np.asarray(shape.centre, float)
            if c.shape != (2,) or not np.all(np.isfinite(c)):
                raise ValueError(f"{name}: the disc's centre must be two finite numbers, got {shape.centre!r}")
            r = float(shape.radius)
            if not math.isfinite(r) or r <= 0:
                raise ValueError(f"{name}: the disc's radius must be finite and > 0, got {shape.radius!r}; "
                                 "give a positive radius")
            return np.append(c, r)
        if shape.kind != "polygon":
            raise ValueError(f"{name}: kind must be 'polygon' or 'disc', got {shape.kind!r}; "
                             "build it with polygon() or disc()")
        if shape.vertices is None:
            raise ValueError(f"{name}: a polygon needs vertices; build it with polygon([(x, y), ...])")
        try:
            v = np.asarray(shape.vertices, float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: vertices must be (x, y) pairs, got {shape.vertices!r}") from None
        if v.ndim != 2 or v.shape[1] != 2:
            raise ValueError(f"{name}: vertices must be (x, y) pairs, got shape {v.shape}")
        if len(v) < 3:
            raise ValueError(f"{name}: a polygon needs at least 3 vertices, got {len(v)}; add vertices or use a disc")
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        if bad.size:
            raise ValueError(f"{name}: vertex {bad[0]} is not finite {tuple(v[bad[0]])}; give finite coordinates")
        return v

    def _check_simple(self, k: int, v: np.ndarray) -> None:
        """Refuse repeated consecutive vertices, zero area and self-intersection (docs/model.md §8)."""
        name, n, tol = f"obstacles[{k}]", len(v), self.tol
        step = np.hypot(*(np.roll(v, -1, axis=0) - v).T)
        rep = np.flatnonzero(step <= tol)
        if rep.size:
            i = int(rep[0])
            if i == n - 1:
                raise ValueError(f"{name}: the last vertex repeats the first; "
                                 "leave the polygon open (drop the last vertex)")
            raise ValueError(f"{name}: vertices {i} and {i + 1} coincide; drop one of them")
        # zero area: every vertex on the line through vertex 0 and the vertex farthest from it
        far = int(np.argmax(np.hypot(*(v - v[0]).T)))
        d = v[far] - v[0]
        off = np.abs(d[0] * (v[:, 1] - v[0, 1]) - d[1] * (v[:, 0] - v[0, 0])) / max(np.hypot(*d), 1e-300)
        if np.all(off <= tol):
            raise ValueError(f"{name}: the polygon has zero area (its vertices are collinear); give a proper outline")
        a, b = v, np.roll(v, -1, axis=0)
        # adjacent edges i, i+1 overlap when an outer end lies on the other edge (the outline folds back)
        c = np.roll(b, -1, axis=0)  # v[i+2]
        d1, d2 = _pointwise_d2(a, b, c), _pointwise_d2(c, a, b)
        fold = np.flatnonzero(np.minimum(d1, d2) <= tol * tol)
        if fold.size:
            i = int(fold[0])
            j = (i + 1) % n
            raise ValueError(f"{name}: edges {i} and {j} overlap (the outline folds back at vertex {j}); "
                             "remove the spike")
        if n < 4:
            return
        # non-adjacent edges: a proper crossing, or an end of one within tol of the other (pairs whose
        # bounding boxes meet, in blocks of rows)
        lo, hi = np.minimum(a, b) - tol, np.maximum(a, b) + tol
        step_rows = max(1, _BLOCK // n)
        e = np.arange(n)
        for s in range(0, n, step_rows):
            rows = e[s:s + step_rows]
            gap = (e[None, :] - rows[:, None]) % n
            cand = ((e[None, :] > rows[:, None]) & (gap >= 2) & (gap <= n - 2)
                    & (lo[rows, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[rows, None, 0])
                    & (lo[rows, None, 1] <= hi[None, :, 1]) & (lo[None, :, 1] <= hi[rows, None, 1]))
            ri, j = np.nonzero(cand)
            if not ri.size:
                continue
            i = rows[ri]
            pa, pb, qa, qb = a[i], b[i], a[j], b[j]
            r, q = pb - pa, qb - qa
            o1 = r[:, 0] * (qa[:, 1] - pa[:, 1]) - r[:, 1] * (qa[:, 0] - pa[:, 0])
            o2 = r[:, 0] * (qb[:, 1] - pa[:, 1]) - r[:, 1] * (qb[:, 0] - pa[:, 0])
            o3 = q[:, 0] * (pa[:, 1] - qa[:, 1]) - q[:, 1] * (pa[:, 0] - qa[:, 0])
            o4 = q[:, 0] * (pb[:, 1] - qa[:, 1]) - q[:, 1] * (pb[:, 0] - qa[:, 0])
            near = np.minimum(np.minimum(_pointwise_d2(qa, pa, pb), _pointwise_d2(qb, pa, pb)),
                              np.minimum(_pointwise_d2(pa, qa, qb), _pointwise_d2(pb, qa, qb)))
            hit = np.flatnonzero(((o1 * o2 < 0) & (o3 * o4 < 0)) | (near <= tol * tol))
            if hit.size:
                raise ValueError(f"{name}: edges {i[hit[0]]} and {j[hit[0]]} intersect (a self-intersecting "
                                 "polygon); reorder the vertices so that the outline does not cross or touch itself")

    def _decompose(self, v: np.ndarray) -> list[np.ndarray]:
        if _is_convex(v):
            return [v.copy()]
        return [v[p].copy() for p in _merge_convex(v, _ear_clip(v))]

    def _shape_bbox(self, k: int) -> tuple[float, float, float, float]:
        shape = self.shapes[k]
        if shape.kind == "disc":
            (cx, cy), r = shape.centre, shape.radius
            return cx - r, cx + r, cy - r, cy + r
        v = self._poly[k]
        return v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()

    def _pairs(self):
        """Pairs (i, j), i < j, of shapes whose bounding boxes meet (within tol)."""
        b, t = self._bbox, self.tol
        for i in range(len(self.shapes)):
            for j in range(i + 1, len(self.shapes)):
                if (b[i, 0] <= b[j, 1] + t and b[j, 0] <= b[i, 1] + t
                        and b[i, 2] <= b[j, 3] + t and b[j, 2] <= b[i, 3] + t):
                    yield i, j

    def _signed_distance(self, k: int, p: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points to the exact shape k (negative inside)."""
        shape = self.shapes[k]
        if shape.kind == "disc":
            return np.hypot(p[:, 0] - shape.centre[0], p[:, 1] - shape.centre[1]) - shape.radius
        v = self._poly[k]
        d = np.sqrt(_boundary_d2(p, v, np.roll(v, -1, axis=0)))
        return np.where(_even_odd(p, v), -d, d)

    def _check_overlaps(self) -> None:
        perimeter = {}
        for i, j in self._pairs():
            si, sj = self.shapes[i], self.shapes[j]
            if si.kind == "disc" and sj.kind == "disc":
                gap = math.dist(si.centre, sj.centre) - si.radius - sj.radius
                overlap = gap < -self.tol
            elif si.kind == "disc" or sj.kind == "disc":
                d, p = (i, j) if si.kind == "disc" else (j, i)
                sd = self._signed_distance(p, np.asarray([self.shapes[d].centre], float))[0]
                overlap = sd < self.shapes[d].radius - self.tol
            else:
                area = 0.0
                for a in np.flatnonzero(self.piece_owner == i):
                    for b in np.flatnonzero(self.piece_owner == j):
                        pa, pb = self.pieces[a], self.pieces[b]
                        if (pa[:, 0].min() < pb[:, 0].max() and pb[:, 0].min() < pa[:, 0].max()
                                and pa[:, 1].min() < pb[:, 1].max() and pb[:, 1].min() < pa[:, 1].max()):
                            area += _convex_overlap_area(pa, pb)
                for k in (i, j):
                    if k not in perimeter:
                        v = self._poly[k]
                        perimeter[k] = float(np.hypot(*(np.roll(v, -1, axis=0) - v).T).sum())
                # a positive area beyond a sliver of depth tol along the shorter outline, or a vertex of
                # one deeper than tol inside the other
                overlap = (area > self.tol * min(perimeter[i], perimeter[j])
                           or bool(np.any(self._signed_distance(i, self._poly[j]) < -self.tol))
                           or bool(np.any(self._signed_distance(j, self._poly[i]) < -self.tol)))
            if overlap:
                raise ValueError(f"obstacles[{i}] and obstacles[{j}] overlap; merge them into one polygon")

    # ------------------------------------------------------------------ exact shapes
    def _build_boundary(self) -> None:
        """The free boundary for :meth:`project`: polygon edges split where other polygons' vertices touch
        them, less the pieces shared with another polygon (seams inside the union); and the circles."""
        tol = self.tol
        seg_a, seg_b = [], []
        polys = list(self._poly)
        touching = {k: [] for k in polys}
        for i, j in self._pairs():
            if i in self._poly and j in self._poly:
                touching[i].append(j)
                touching[j].append(i)
        for k in polys:
            v = self._poly[k]
            a, b = v, np.roll(v, -1, axis=0)
            others = touching[k]
            if not others:
                seg_a.append(a)
                seg_b.append(b)
                continue
            ov = np.concatenate([self._poly[o] for o in others])
            d2, t = _segment_d2(ov, a, b)  # other vertices × own edges
            for e in range(len(a)):
                cut = np.sort(t[(d2[:, e] <= tol * tol) & (t[:, e] > 0) & (t[:, e] < 1), e])
                ts = np.concatenate([[0.0], cut, [1.0]])
                pts = a[e] + ts[:, None] * (b[e] - a[e])
                pts[0], pts[-1] = a[e], b[e]
                sa, sb = pts[:-1], pts[1:]
                keep = np.hypot(*(sb - sa).T) > tol
                sa, sb = sa[keep], sb[keep]
                mid = 0.5 * (sa + sb)
                seam = np.zeros(len(mid), bool)
                for o in others:
                    w = self._poly[o]
                    seam |= _boundary_d2(mid, w, np.roll(w, -1, axis=0)) <= tol * tol
                seg_a.append(sa[~seam])
                seg_b.append(sb[~seam])
        self._seg_a = np.concatenate(seg_a) if seg_a else np.zeros((0, 2))
        self._seg_b = np.concatenate(seg_b) if seg_b else np.zeros((0, 2))
        discs = [s for s in self.shapes if s.kind == "disc"]
        self._circ_c = np.array([s.centre for s in discs], float).reshape(-1, 2)
        self._circ_r = np.array([s.radius for s in discs], float)

    def contains(self, points) -> np.ndarray:
        """bool (N,): strictly inside some obstacle's exact shape (polygon or true disc); points within tol of
        a boundary are not inside (docs/model.md §8)."""
        p = np.asarray(points, float).reshape(-1, 2)
        out = np.zeros(len(p), bool)
        t = self.tol
        for k, shape in enumerate(self.shapes):
            x0, x1, y0, y1 = self._bbox[k]
            cand = np.flatnonzero(~out & (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1))
            if not cand.size:
                continue
            q = p[cand]
            if shape.kind == "disc":
                inside = np.hypot(q[:, 0] - shape.centre[0], q[:, 1] - shape.centre[1]) < shape.radius - t
            else:
                v = self._poly[k]
                inside = _even_odd(q, v)
                if inside.any():
                    sub = np.flatnonzero(inside)
                    inside[sub] = _boundary_d2(q[sub], v, np.roll(v, -1, axis=0)) > t * t
            out[cand[inside]] = True
        return out

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(points moved, moved mask): each point strictly inside an obstacle goes to the nearest point of
        ∂Ω_free (exact for polygons and for the true circle; seams where obstacles touch along an edge are not
        part of it, and a candidate strictly inside another obstacle is passed over); other points are
        returned unchanged, bit for bit (docs/model.md §8). Ω's own edges are not considered."""
        pts = np.asarray(points, float)
        flat = pts.reshape(-1, 2)
        out = flat.copy()
        moved = self.contains(flat)
        idx = np.flatnonzero(moved)
        ns, nc = len(self._seg_a), len(self._circ_r)
        step = max(1, _BLOCK // max(1, ns + nc))
        for s in range(0, len(idx), step):
            rows = idx[s:s + step]
            p = flat[rows]
            cand = np.zeros((len(p), ns + nc, 2))
            dist = np.zeros((len(p), ns + nc))
            if ns:
                d2, t = _segment_d2(p, self._seg_a, self._seg_b)
                ab = self._seg_b - self._seg_a
                cand[:, :ns] = self._seg_a[None] + t[:, :, None] * ab[None]
                dist[:, :ns] = np.sqrt(d2)
            if nc:
                rel = p[:, None, :] - self._circ_c[None]
                r = np.hypot(rel[..., 0], rel[..., 1])
                unit = np.where(r[..., None] > 0, rel / np.where(r > 0, r, 1.0)[..., None], np.array([1.0, 0.0]))
                cand[:, ns:] = self._circ_c[None] + self._circ_r[None, :, None] * unit
                dist[:, ns:] = np.abs(r - self._circ_r[None])
            best = np.argmin(dist, axis=1)
            q = cand[np.arange(len(p)), best]
            for _ in range(8):  # a candidate inside another obstacle (within the overlap tolerance): next one
                bad = np.flatnonzero(self.contains(q))
                if not bad.size:
                    break
                dist[bad, best[bad]] = np.inf
                best[bad] = np.argmin(dist[bad], axis=1)
                q[bad] = cand[bad, best[bad]]
            out[rows] = q
        return out.reshape(pts.shape), moved.reshape(pts.shape[:-1])

    # ------------------------------------------------------------------ the grid
    def pixel_table(self, extent, nx: int, ny: int) -> PixelTable:
        """Per-pixel table of the convex pieces for the grid of nx × ny pixels over extent (xmin, xmax, ymin,
        ymax); pixel (i, j) has flat index j·nx + i (docs/model.md §8). Vectorised per piece: the rows of its
        bounding box at once, then the partial pixels of each piece clipped at once."""
        pieces = self.table_pieces
        xmin, xmax, ymin, ymax = (float(e) for e in extent)
        nx, ny = int(nx), int(ny)
        finite = all(map(math.isfinite, (xmin, xmax, ymin, ymax)))
        if not (nx >= 1 and ny >= 1 and finite and xmax > xmin and ymax > ymin):
            raise ValueError(f"pixel_table: need nx, ny >= 1 and a finite extent with xmin < xmax, ymin < ymax, "
                             f"got extent {tuple(extent)!r}, nx {nx}, ny {ny}")
        hx, hy = (xmax - xmin) / nx, (ymax - ymin) / ny
        full = hx * hy
        tol = 1e-12 * max(hx, hy) + 4 * np.finfo(float).eps * max(abs(xmin), abs(xmax), abs(ymin), abs(ymax))
        npix = nx * ny
        xs = xmin + np.arange(nx + 1) * hx  # pixel edges, as the grid has them
        ys = ymin + np.arange(ny + 1) * hy
        starts = np.zeros((ny, nx + 1), np.int32)  # +1 / −1 where a run of wholly covered pixels starts / ends
        part_pix, part_piece = [], []
        for p, v in enumerate(pieces):
            j0 = max(0, int(np.searchsorted(ys, v[:, 1].min() + tol, "right")) - 1)
            j1 = min(ny, int(np.searchsorted(ys, v[:, 1].max() - tol, "left")))
            step = max(1, _BLOCK // (4 * len(v)))
            for r0 in range(j0, j1, step):
                rows = np.arange(r0, min(j1, r0 + step))
                ranges = _row_ranges(v, ys[rows[0]:rows[-1] + 2], xs, tol)
                (os_, oe), (cs, ce) = ranges
                run = ce > cs
                np.add.at(starts, (rows[run], cs[run]), 1)
                np.add.at(starts, (rows[run], ce[run]), -1)
                # partial: the overlap run less the covered run
                cut_s = np.where(run, np.clip(cs, os_, oe), oe)
                cut_e = np.where(run, np.clip(ce, os_, oe), oe)
                lo = np.concatenate([os_, cut_e])
                hi = np.maximum(np.concatenate([cut_s, oe]), lo)
                count = hi - lo
                total = int(count.sum())
                if total:
                    first = np.repeat(lo - (np.cumsum(count) - count), count) + np.arange(total)
                    part_pix.append(np.repeat(np.concatenate([rows, rows]), count) * nx + first)
                    part_piece.append(np.full(total, p, dtype=np.int64))
        status = np.full(npix, -1, dtype=np.int32)
        area = np.zeros(npix)
        whole = (np.cumsum(starts, axis=1)[:, :nx] > 0).ravel()
        if part_pix:
            pix, piece = np.concatenate(part_pix), np.concatenate(part_piece)
        else:
            pix = piece = np.zeros(0, np.int64)
        part = ~whole[pix]
        pix, piece = pix[part], piece[part]
        # clip each piece by its partial pixels (pixel-local coordinates, so the areas are accurate)
        order = np.argsort(piece, kind="stable")
        pix, piece = pix[order], piece[order]
        bounds = np.flatnonzero(np.diff(piece)) + 1
        for grp_pix, grp_piece in zip(np.split(pix, bounds), np.split(piece, bounds)):
            if not grp_pix.size:
                continue
            v = pieces[int(grp_piece[0])]
            step = max(1, _BLOCK // (4 * (len(v) + 4)))
            for s in range(0, len(grp_pix), step):
                q = grp_pix[s:s + step]
                I, J = q % nx, q // nx
                x0, y0 = xmin + I * hx, ymin + J * hy
                wx, wy = xmin + (I + 1) * hx - x0, ymin + (J + 1) * hy - y0
                poly = v[None, :, :] - np.stack([x0, y0], axis=1)[:, None, :]
                count = np.full(len(q), len(v))
                zero = np.zeros(len(q))
                for axis, sign, bound in ((0, -1.0, zero), (0, 1.0, wx), (1, -1.0, zero), (1, 1.0, wy)):
                    poly, count = _clip_stage(poly, count, sign * (poly[:, :, axis] - bound[:, None]), axis, bound)
                np.add.at(area, q, _area_batch(poly, count))
        union = np.zeros(npix, bool)
        union[pix] = area[pix] >= full * (1 - 1e-12)
        whole |= union
        status[whole] = -2
        area[whole] = full
        keep = ~whole[pix]
        pix, piece = pix[keep], piece[keep]
        order = np.lexsort((piece, pix))
        pix, piece = pix[order], piece[order]
        upix, first, counts = np.unique(pix, return_index=True, return_counts=True)
        offsets = np.cumsum(counts + 1) - (counts + 1)
        lists = np.zeros(int((counts + 1).sum()), dtype=np.int32)
        lists[offsets] = counts
        rank = np.arange(len(pix)) - np.repeat(first, counts)
        lists[np.repeat(offsets, counts) + 1 + rank] = piece
        status[upix] = offsets
        sizes = np.array([len(v) for v in pieces], dtype=np.int64)
        piece_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
        verts = np.concatenate([v.ravel() for v in pieces]) if pieces else np.zeros(0)
        return PixelTable(status=status, lists=lists, piece_start=piece_start, vertices=verts.astype(np.float64),
                          covered_area=area)

    # ------------------------------------------------------------------ corridor walls
    @classmethod
    def corridor_walls(cls, corridor, thickness: float, h: float, extra: Sequence[Obstacle] = ()) -> Obstacles:
        """Walls of a :class:`kltaichi.geometry.Corridor` as obstacles 0 (left) and 1 (right), then ``extra``
        (docs/model.md §8). Each wall is the band between the centre-line offset by width/2 and by
        width/2 + thickness over s ∈ [0, L] (``thickness``: one value, or (left, right)): one polygon (its outline) whose pieces are convex quads, one per
        line and, on an arc, one per angle step with sagitta ≤ 0.01 h on the larger of the band's two radii.
        Pieces must meet tangentially (a corner is refused)."""
        from .geometry import Arc

        sides = tuple(float(v) for v in np.broadcast_to(np.asarray(thickness, float), (2,)))
        h = float(h)
        if not all(math.isfinite(v) and v > 0 for v in sides):
            raise ValueError(f"corridor_walls: thickness must be finite and > 0, got {thickness!r}")
        thickness = max(sides)
        half = corridor.width / 2
        for i in range(1, len(corridor.pieces)):
            _, t_end, _ = corridor.pieces[i - 1].point(corridor.pieces[i - 1].length)
            _, t_start, _ = corridor.pieces[i].point(0.0)
            turn = math.atan2(float(t_end[0] * t_start[1] - t_end[1] * t_start[0]), float(np.dot(t_end, t_start)))
            if abs(turn) > 1e-9:
                raise ValueError(f"corridor_walls: pieces {i - 1} and {i} meet at a corner "
                                 f"({math.degrees(turn):.3g}°); join them with an arc")
        samples = [np.array([0.0])]
        for i, piece in enumerate(corridor.pieces):
            s0, s1 = corridor.starts[i], corridor.starts[i + 1]
            n = 1
            if isinstance(piece, Arc):
                sign = math.copysign(1.0, piece.sweep)
                radii = [piece.radius - sign * o for o in (half, half + sides[0], -half, -half - sides[1])]
                if min(radii) <= 0:
                    side = "left" if min(radii[:2]) <= 0 else "right"
                    raise ValueError(f"obstacles[{0 if side == 'left' else 1}] ({side} wall): arc piece {i} of radius "
                                     f"{piece.radius:g} leaves no room for the wall; make its thickness < "
                                     f"{piece.radius - half:g}")
                c = 1.0 - 0.01 * h / max(radii)
                step = 2 * math.acos(max(-1.0, c))
                n = max(1, math.ceil(abs(piece.sweep) / step))
            samples.append(np.linspace(s0, s1, n + 1)[1:])
        s = np.concatenate(samples)
        pts, tangents, _ = corridor.centreline(s)
        normal = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
        shapes, pieces = [], {}
        for k, sign in enumerate((1.0, -1.0)):
            inner = pts + sign * half * normal
            outer = pts + sign * (half + sides[k]) * normal
            quads = []
            for m in range(len(s) - 1):
                q = np.array([inner[m], inner[m + 1], outer[m + 1], outer[m]])
                if _signed_area(q) < 0:
                    q = q[::-1].copy()
                if not _is_convex(q):
                    raise ValueError(f"obstacles[{k}]: wall quad {m} is not convex; make thickness smaller")
                quads.append(q)
            outline = np.concatenate([inner, outer[::-1]])
            shapes.append(Obstacle("polygon", vertices=tuple(map(tuple, outline.tolist()))))
            pieces[k] = quads
        return cls([*shapes, *extra], h, _pieces=pieces)


def outlines(obstacles: Obstacles, points_per_unit: float = 4.0) -> list[np.ndarray]:
    """Each obstacle's outline as an (m, 2) array, for drawing (docs/model.md §8): a polygon's vertices, a
    disc's true circle sampled at ``points_per_unit`` points per length unit (at least 64)."""
    out = []
    for k, shape in enumerate(obstacles.shapes):
        if shape.kind == "polygon":
            out.append(np.asarray(shape.vertices, float))
        else:
            m = max(64, int(2 * np.pi * shape.radius * points_per_unit))
            theta = 2 * np.pi * np.arange(m) / m
            out.append(np.asarray(shape.centre) + shape.radius * np.stack([np.cos(theta), np.sin(theta)], axis=1))
    return out


Obstacles.outlines = outlines
