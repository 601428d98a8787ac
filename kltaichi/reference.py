"""Independent NumPy/SciPy reference for the grid engine (tests and benchmarks only).

Labels by an exact k-d tree nearest-neighbour query on the pixel centres, sums by ``np.bincount``.
It shares no code with the Taichi kernels except :func:`kltaichi.cells.gaussian_parameters`'s
convention for the grid (documented in :class:`kltaichi.VoronoiGrid`). Needs SciPy (the ``test`` extra).

The second half is an exact-polygon reference that uses no grid at all: the Voronoi cells are
polygons from Qhull (:func:`polygon_cells`), and the four per-cell integrals of docs/model.md §2 are
integrated over them by a composite high-order triangle rule (:func:`polygon_integrals`), converged to
≈1e-12 relative. :class:`PolygonGrid` wraps it as a drop-in for the engine's grid in the simulation loop.
"""

from __future__ import annotations

import functools
import itertools
import time

import numpy as np


def pixel_centres(extent, resolution):
    """Pixel-centre grids (X, Y), each (ny, nx), and the pixel side h, as in :class:`VoronoiGrid`."""
    xmin, xmax, ymin, ymax = extent
    h = (xmax - xmin) / resolution
    ny = max(1, int(round((ymax - ymin) / h)))
    x = xmin + (np.arange(resolution) + 0.5) * h
    y = ymin + (np.arange(ny) + 0.5) * h
    X, Y = np.meshgrid(x, y)
    return X, Y, h


def gaussian_and_rate(X, Y, mean, cov, mean_rate=None, cov_rate=None):
    """φ_d(q) (eq. 4.7) and ∂φ_d/∂t (eqs. 4.34–4.35) on arrays of points (:func:`kltaichi.targets.gaussian_and_rate`,
    host NumPy that shares nothing with the kernels)."""
    from .targets import TargetState, gaussian_and_rate as field

    return field(TargetState(np.asarray(mean, float), np.asarray(cov, float),
                             np.zeros(2) if mean_rate is None else np.asarray(mean_rate, float),
                             np.zeros((2, 2)) if cov_rate is None else np.asarray(cov_rate, float)), X, Y)


def reference_labels(positions, extent, resolution, workers=1):
    """Exact nearest-agent labels (ny, nx) and the squared distance to the nearest agent."""
    from scipy.spatial import cKDTree

    X, Y, _ = pixel_centres(extent, resolution)
    tree = cKDTree(np.asarray(positions, float))
    dist, idx = tree.query(np.column_stack([X.ravel(), Y.ravel()]), workers=workers)
    return idx.reshape(X.shape).astype(np.int32), (dist ** 2).reshape(X.shape)


def reference_integrals(positions, extent, resolution, mean, cov, mean_rate=None, cov_rate=None,
                        labels=None, workers=1):
    """Per-cell mass, first moment, coverage and coverage rate by the midpoint rule (dict of arrays)."""
    positions = np.asarray(positions, float)
    n = len(positions)
    X, Y, h = pixel_centres(extent, resolution)
    if labels is None:
        labels, _ = reference_labels(positions, extent, resolution, workers=workers)
    phi, phi_t = gaussian_and_rate(X, Y, mean, cov, mean_rate, cov_rate)
    lab = labels.ravel()
    w = phi.ravel() * h * h
    r2 = (X.ravel() - positions[lab, 0]) ** 2 + (Y.ravel() - positions[lab, 1]) ** 2
    mass = np.bincount(lab, w, n)
    mx = np.bincount(lab, w * X.ravel(), n)
    my = np.bincount(lab, w * Y.ravel(), n)
    return dict(labels=labels, mass=mass, first_moment=np.column_stack([mx, my]),
                coverage=np.bincount(lab, w * r2, n),
                coverage_rate=np.bincount(lab, phi_t.ravel() * h * h * r2, n),
                pixel_count=np.bincount(lab, minlength=n))


# ------------------------------------------------------------------------------ exact-polygon reference
#: Qhull options for the mirrored point set: Qbb scales the paraboloid coordinate (agents 1e-4 apart in a
#: box of 150 stay well conditioned), Qc keeps coplanar points, Qz adds a point at infinity (cocircular agents).
QHULL_OPTIONS = "Qbb Qc Qz"
#: Gauss points per direction of the collapsed triangle rule (order² points per (sub-)triangle).
TRIANGLE_ORDER = 8
#: Largest number of quadrature points evaluated at once by :func:`polygon_integrals` (memory bound).
POINTS_PER_CHUNK = 1 << 20


def _check_box(box):
    """(xmin, xmax, ymin, ymax) as floats; ValueError unless finite with xmin < xmax and ymin < ymax."""
    xmin, xmax, ymin, ymax = (float(v) for v in box)
    if not (np.all(np.isfinite([xmin, xmax, ymin, ymax])) and xmax > xmin and ymax > ymin):
        raise ValueError(f"box must be (xmin, xmax, ymin, ymax) with xmin < xmax and ymin < ymax, got {box!r}")
    return xmin, xmax, ymin, ymax


def _check_agents(positions, box):
    """positions as an (n, 2) float array; ValueError unless finite and inside the closed box."""
    p = np.asarray(positions, float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"positions must have shape (n, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite")
    xmin, xmax, ymin, ymax = box
    outside = (p[:, 0] < xmin) | (p[:, 0] > xmax) | (p[:, 1] < ymin) | (p[:, 1] > ymax)
    if np.any(outside):
        raise ValueError(f"{int(outside.sum())} agent(s) outside the closed box {box}, e.g. agent "
                         f"{int(np.argmax(outside))} at {p[np.argmax(outside)]}")
    return p + 0.0  # -0.0 → 0.0, so that np.unique sees coincident agents as equal


def _clip(poly, box):
    """Sutherland–Hodgman clip of a convex CCW polygon (m, 2) to the box: four half-plane passes."""
    xmin, xmax, ymin, ymax = box
    for axis, bound, sign in ((0, xmin, 1.0), (0, xmax, -1.0), (1, ymin, 1.0), (1, ymax, -1.0)):
        if len(poly) == 0:
            break
        d = sign * (poly[:, axis] - bound)  # ≥ 0 inside
        if np.all(d >= 0):
            continue
        out = []
        for j in range(len(poly)):
            a, b = poly[j], poly[(j + 1) % len(poly)]
            da, db = d[j], d[(j + 1) % len(poly)]
            if da >= 0:
                out.append(a)
            if (da >= 0) != (db >= 0):
                q = a + (da / (da - db)) * (b - a)
                q[axis] = bound  # exactly on the side, whatever the rounding of the interpolation
                out.append(q)
        poly = np.array(out, float).reshape(-1, 2)
    return poly


def _voronoi(positions, box):
    """Clipped cells (list of (m, 2) CCW arrays, one per agent), the Qhull diagram and the dedupe map.

    Returns (cells, vor, first, inverse): ``vor`` is the :class:`scipy.spatial.Voronoi` of the k distinct
    agents followed by their 4k mirrors; distinct agent u is agent ``first[u]`` (its lowest index), and
    agent i is distinct agent ``inverse[i]``.
    """
    from scipy.spatial import Voronoi

    box = _check_box(box)
    p = _check_agents(positions, box)
    n = len(p)
    if n == 0:
        return [], None, np.zeros(0, int), np.zeros(0, int)
    xmin, xmax, ymin, ymax = box
    uniq, first, inverse = np.unique(p, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    k = len(uniq)
    # Mirror across the sides of the box grown by a margin δ > 0: the mirrors lie strictly outside the box
    # (an agent on a side does not coincide with its mirror), each original cell is bounded by the four
    # grown sides, and inside the box every agent is nearer than any mirror, so clipping the cells of the
    # originals to the box gives the Voronoi cells of the agents in the box exactly.
    margin = 0.125 * max(xmax - xmin, ymax - ymin)
    x0, x1, y0, y1 = xmin - margin, xmax + margin, ymin - margin, ymax + margin
    x, y = uniq[:, 0], uniq[:, 1]
    pts = np.concatenate([uniq, np.column_stack([2 * x0 - x, y]), np.column_stack([2 * x1 - x, y]),
                          np.column_stack([x, 2 * y0 - y]), np.column_stack([x, 2 * y1 - y])])
    vor = Voronoi(pts, qhull_options=QHULL_OPTIONS)
    regions = [vor.regions[r] for r in vor.point_region[:k]]
    counts = np.fromiter(map(len, regions), int, k)
    flat = np.fromiter(itertools.chain.from_iterable(regions), int, int(counts.sum()))
    if np.any(counts < 3) or np.any(flat < 0):
        raise RuntimeError("Qhull left an agent's cell unbounded or empty; the mirrored set should prevent it")
    owner = np.repeat(np.arange(k), counts)
    v = vor.vertices[flat]
    centre = np.column_stack([np.bincount(owner, v[:, 0], k), np.bincount(owner, v[:, 1], k)]) / counts[:, None]
    angle = np.arctan2(v[:, 1] - centre[owner, 1], v[:, 0] - centre[owner, 0])
    v = v[np.lexsort((angle, owner))]
    outside = (v[:, 0] < xmin) | (v[:, 0] > xmax) | (v[:, 1] < ymin) | (v[:, 1] > ymax)
    cut = np.bincount(owner, outside, k) > 0
    cells = [np.zeros((0, 2))] * n
    for u, poly in enumerate(np.split(v, np.cumsum(counts)[:-1])):
        cells[first[u]] = _clip(poly, box) if cut[u] else poly
    return cells, vor, first, inverse


def polygon_cells(positions, box):
    """Voronoi cells V_i = {q ∈ Ω : ‖q − p_i‖ ≤ ‖q − p_j‖ ∀j} of the agents, clipped to Ω, as polygons.

    docs/model.md §2. The agents are mirrored across the four sides of the box (grown by a margin, so
    that no mirror coincides with an agent on a side): 5n points, among which Qhull
    (:class:`scipy.spatial.Voronoi`, options :data:`QHULL_OPTIONS`) bounds every original cell. Each cell's
    vertices are put in counter-clockwise order (by angle about their mean; the cells are convex) and the
    cell is clipped to the box by Sutherland–Hodgman.

    Args:
        positions: (n, 2) agent positions p_i, inside the closed box (ValueError otherwise).
        box: (xmin, xmax, ymin, ymax), the workspace Ω.

    Returns:
        list of n float arrays (m_i, 2), the vertices of V_i in counter-clockwise order. Exactly coincident
        agents share one cell: the lowest index gets it, the others an empty (0, 2) array.
    """
    return _voronoi(positions, box)[0]


@functools.lru_cache(maxsize=None)
def _triangle_rule(level):
    """Composite rule on the reference triangle {u, v ≥ 0, u + v ≤ 1}, split into 4^level sub-triangles.

    Returns (u, v, w): points (P,) and weights (P,) summing to 1 (the fraction of the triangle's area), so
    that ∫_T g ≈ area(T) Σ_p w_p g(A + u_p (B − A) + v_p (C − A)). The base rule is the collapsed (Duffy)
    product rule u = s, v = (1 − s) t: Gauss–Jacobi (weight 1 − s) in s and Gauss–Legendre in t, of
    :data:`TRIANGLE_ORDER` points each, exact for polynomials of total degree 2·order − 1 = 15. Level L is L
    midpoint subdivisions, i.e. the uniform split into N² triangles, N = 2^L: "up" triangles
    ((i, j), (i+1, j), (i, j+1))/N for i + j ≤ N − 1 and "down" ones ((i+1, j+1), (i, j+1), (i+1, j))/N for
    i + j ≤ N − 2.
    """
    from scipy.special import roots_jacobi, roots_legendre

    xs, ws = roots_jacobi(TRIANGLE_ORDER, 1.0, 0.0)  # ∫_{-1}^{1} f(x) (1 − x) dx
    xt, wt = roots_legendre(TRIANGLE_ORDER)
    s, t = (xs + 1) / 2, (xt + 1) / 2
    u0 = np.repeat(s, TRIANGLE_ORDER)
    v0 = ((1 - s)[:, None] * t[None, :]).ravel()
    w0 = np.outer(ws, wt).ravel()
    w0 = w0 / w0.sum()
    N = 1 << level
    i, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    up = (i + j <= N - 1)
    down = (i + j <= N - 2)
    iu, ju, idn, jdn = i[up], j[up], i[down], j[down]
    u = np.concatenate([(iu[:, None] + u0) / N, (idn[:, None] + 1 - u0) / N]).ravel()
    v = np.concatenate([(ju[:, None] + v0) / N, (jdn[:, None] + 1 - v0) / N]).ravel()
    w = np.tile(w0 / (N * N), N * N)
    for a in (u, v, w):
        a.flags.writeable = False
    return u, v, w


def _gaussian_field(mean, cov, mean_rate, cov_rate):
    """(X, Y) → (φ_d, ∂φ_d/∂t) of one Gaussian, and the default sub-triangle diameter for it."""
    cov = np.asarray(cov, float)
    if cov.shape != (2, 2) or not np.allclose(cov, cov.T, rtol=1e-12, atol=0) or np.linalg.eigvalsh(cov)[0] <= 0:
        raise ValueError(f"cov must be a symmetric positive definite 2×2 matrix, got {cov!r}")
    return (lambda X, Y: gaussian_and_rate(X, Y, mean, cov, mean_rate, cov_rate),
            0.25 * float(np.sqrt(np.linalg.eigvalsh(cov)[0])))


def _integrate_cells(cells, positions, field, max_diameter):
    """The four integrals of :func:`polygon_integrals` over given CCW cells (one per agent), for the
    density ``field``: (X, Y) → (φ_d, ∂φ_d/∂t)."""
    p = np.asarray(positions, float)
    n = len(p)
    if not max_diameter > 0:
        raise ValueError(f"max_diameter must be positive, got {max_diameter!r}")
    out = dict(mass=np.zeros(n), first_moment=np.zeros((n, 2)), coverage=np.zeros(n), coverage_rate=np.zeros(n),
               area=np.zeros(n))
    counts = np.fromiter(map(len, cells), int, n)
    keep = counts >= 3
    if np.any(keep):
        counts = counts[keep]
        v = np.concatenate([c for c, k in zip(cells, keep) if k])
        cell_owner = np.flatnonzero(keep)
        owner = np.repeat(cell_owner, counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        nxt = start + (np.arange(len(v)) - start + 1) % np.repeat(counts, counts)
        # Shoelace: area(V_i) = ½ Σ_j (x_j y_{j+1} − x_{j+1} y_j).
        out["area"] = 0.5 * np.bincount(owner, v[:, 0] * v[nxt, 1] - v[nxt, 0] * v[:, 1], n)
        # Fan triangles (c_i, v_j, v_{j+1}) from each cell's vertex mean c_i (inside: the cells are convex).
        centre = np.column_stack([np.bincount(owner, v[:, 0], n), np.bincount(owner, v[:, 1], n)])
        centre = centre[owner] / np.repeat(counts, counts)[:, None]
        A, B, C = centre, v, v[nxt]
        e1, e2 = B - A, C - A
        area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        diam = np.sqrt(np.max([np.sum(e1 ** 2, 1), np.sum(e2 ** 2, 1), np.sum((C - B) ** 2, 1)], axis=0))
        level = np.ceil(np.log2(np.maximum(diam / max_diameter, 1.0))).astype(int)
        tri = np.zeros((len(v), 4))  # per triangle: mass, ∫x φ, ∫y φ, coverage, then the rate separately
        tri_rate = np.zeros(len(v))
        for L in np.unique(level):
            u, w_, wq = _triangle_rule(int(L))
            idx = np.flatnonzero(level == L)
            step = max(1, POINTS_PER_CHUNK // len(u))
            for c0 in range(0, len(idx), step):
                ix = idx[c0:c0 + step]
                X = A[ix, 0, None] + e1[ix, 0, None] * u + e2[ix, 0, None] * w_
                Y = A[ix, 1, None] + e1[ix, 1, None] * u + e2[ix, 1, None] * w_
                phi, phi_t = field(X, Y)
                po = p[owner[ix]]
                r2 = (X - po[:, 0, None]) ** 2 + (Y - po[:, 1, None]) ** 2
                a = area[ix]
                tri[ix, 0] = a * (phi @ wq)
                tri[ix, 1] = a * ((phi * X) @ wq)
                tri[ix, 2] = a * ((phi * Y) @ wq)
                tri[ix, 3] = a * ((phi * r2) @ wq)
                tri_rate[ix] = a * ((phi_t * r2) @ wq)
        out["mass"] = np.bincount(owner, tri[:, 0], n)
        out["first_moment"] = np.column_stack([np.bincount(owner, tri[:, 1], n), np.bincount(owner, tri[:, 2], n)])
        out["coverage"] = np.bincount(owner, tri[:, 3], n)
        out["coverage_rate"] = np.bincount(owner, tri_rate, n)
    m = out["mass"]
    ok = m > 0
    centroid = p.copy()
    centroid[ok] = out["first_moment"][ok] / m[ok, None]
    out["centroid"] = centroid
    return out


def polygon_integrals(positions, box, mean=None, cov=None, mean_rate=None, cov_rate=None, *, max_diameter=None,
                      density=None, obstacles=None, breaks=None):
    """Per-cell integrals of φ_d over the exact Voronoi polygons (docs/model.md §2), converged to ≈1e-12.

    Over each cell V_i of :func:`polygon_cells` (clipped to the box):
      - mass m_i = ∫_{V_i} φ_d dq, first moment ∫_{V_i} q φ_d dq, centroid c_i = (1/m_i) ∫_{V_i} q φ_d dq;
      - coverage H_i = ∫_{V_i} ‖q − p_i‖² φ_d dq (eq. 4.8; H = Σ_i H_i);
      - coverage rate Ḣ_i = ∫_{V_i} ‖q − p_i‖² ∂φ_d/∂t dq (eq. 4.33; ∂H/∂t = Σ_i Ḣ_i),
    with φ_d = N(μ_d, Σ_d) (eq. 4.7) and ∂φ_d/∂t = φ_d [aᵀμ̇_d + ½(aᵀΣ̇_d a − tr(Σ_d⁻¹Σ̇_d))], a = Σ_d⁻¹(q − μ_d)
    (eqs. 4.34–4.35), both from :func:`gaussian_and_rate`.

    Quadrature: each cell is fanned into triangles from its vertex mean; a triangle of diameter d is split
    uniformly (L midpoint subdivisions, 4^L sub-triangles) with the smallest L such that d / 2^L ≤
    ``max_diameter``, and each sub-triangle gets the 64-point collapsed Gauss rule of :func:`_triangle_rule`
    (exact for degree 15). All triangles of all cells are evaluated at once (in chunks of
    :data:`POINTS_PER_CHUNK` points) and summed per cell with ``np.bincount``.

    Args:
        positions: (n, 2) agent positions p_i, inside the closed box.
        box: (xmin, xmax, ymin, ymax).
        mean, cov: μ_d (2,) and Σ_d (2, 2), SPD.
        mean_rate, cov_rate: μ̇_d (2,) and Σ̇_d (2, 2) (default zero).
        max_diameter: largest sub-triangle diameter; default a quarter of the target's smallest standard
            deviation √λ_min(Σ_d) (the rule's error is then ≈1e-15 relative).
        density: instead of (mean, cov, ...), any target as a callable (X, Y) → (φ_d, ∂φ_d/∂t) on arrays,
            e.g. ``lambda X, Y: target.evaluate(X, Y, t)`` for a mixture or an image (docs/model.md §8);
            ``max_diameter`` must then be given.
        obstacles: a :class:`kltaichi.obstacles.Obstacles`: each cell becomes V_i ∩ Ω_free, integrated as V_i
            less its intersection with each of the obstacles' disjoint convex pieces (discs by the same inscribed
            polygon as the engine's).
        breaks: (x values, y values) of lines where the density is not smooth (:func:`image_breaks` for an
            image): every cell is cut at them first, so that a piecewise polynomial density is integrated exactly.

    Returns:
        dict of arrays: ``mass`` (n,), ``first_moment`` (n, 2), ``coverage`` (n,), ``coverage_rate`` (n,),
        ``area`` (n,) (shoelace area of V_i, exact up to rounding), ``centroid`` (n, 2) (first_moment / mass,
        the agent's own position where the mass is 0, e.g. for the empty cell of a coincident agent).
    """
    cells = polygon_cells(positions, box)
    if density is None:
        field, default = _gaussian_field(mean, cov, mean_rate, cov_rate)
    else:
        field, default = density, None
        if max_diameter is None:
            raise ValueError("a density given as a callable needs max_diameter")
    p = np.asarray(positions, float)
    n = len(p)
    md = max_diameter or default
    cells = [np.asarray(c, float) for c in cells]
    out = _integrate_parts(cells, np.arange(n), p, field, md, breaks, box)
    if obstacles is not None:  # V_i ∩ Ω_free: less V_i ∩ each (disjoint, convex) obstacle piece
        clips, owner = [], []
        for i, cell in enumerate(cells):
            if len(cell) < 3:
                continue
            for piece in obstacles.pieces:
                part = _clip_convex(cell, np.asarray(piece, float))
                if len(part) >= 3:
                    clips.append(part)
                    owner.append(i)
        if clips:
            cut = _integrate_parts(clips, np.asarray(owner), p, field, md, breaks, box)
            for key in ("mass", "coverage", "coverage_rate", "area", "first_moment"):
                out[key] = out[key] - cut[key]
    m = out["mass"]
    ok = m > 0
    out["centroid"] = p.copy()
    out["centroid"][ok] = out["first_moment"][ok] / m[ok, None]
    return out


def image_breaks(image):
    """The lines (x values, y values) where an :class:`kltaichi.targets.ImageTarget` is not smooth: its
    texel-centre lines and its region's edges; with them as ``breaks``, :func:`polygon_integrals` integrates
    its bilinear pieces exactly (docs/model.md §8)."""
    x0, x1, y0, y1 = image.region
    H, W = image.shape
    tw, th = image.texel
    xs = np.concatenate([[x0, x1], x0 + (np.arange(-1, W + 1) + 0.5) * tw])
    ys = np.concatenate([[y0, y1], y0 + (np.arange(-1, H + 1) + 0.5) * th])
    return np.unique(xs), np.unique(ys)


def _integrate_parts(parts, owner, p, field, max_diameter, breaks, box):
    """The integrals of convex polygons ``parts`` of the cells of agents ``owner``, summed per agent; with
    ``breaks`` (x lines, y lines) each part is first cut at those lines (so that a piecewise density is smooth
    on each piece)."""
    n = len(p)
    if breaks is not None:
        xb, yb = (np.asarray(v, float) for v in breaks)
        split, split_owner = [], []
        for part, i in zip(parts, owner):
            if len(part) < 3:
                continue
            lo, hi = part.min(axis=0), part.max(axis=0)
            xl = np.concatenate([[lo[0]], xb[(xb > lo[0]) & (xb < hi[0])], [hi[0]]])
            yl = np.concatenate([[lo[1]], yb[(yb > lo[1]) & (yb < hi[1])], [hi[1]]])
            for a in range(len(xl) - 1):
                for b_ in range(len(yl) - 1):
                    q = _clip(part, (xl[a], xl[a + 1], yl[b_], yl[b_ + 1]))
                    if len(q) >= 3:
                        split.append(q)
                        split_owner.append(i)
        parts, owner = split, np.asarray(split_owner, dtype=int)
    keys = ("mass", "coverage", "coverage_rate", "area")
    out = {k: np.zeros(n) for k in keys}
    out["first_moment"] = np.zeros((n, 2))
    if len(parts):
        owner = np.asarray(owner, dtype=int)
        r = _integrate_cells(parts, p[owner], field, max_diameter)
        for k in keys:
            out[k] = np.bincount(owner, r[k], n)
        out["first_moment"] = np.column_stack([np.bincount(owner, r["first_moment"][:, 0], n),
                                               np.bincount(owner, r["first_moment"][:, 1], n)])
    return out


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """The convex polygon ``subject`` ∩ the convex counter-clockwise polygon ``clip`` (Sutherland–Hodgman)."""
    out = subject
    for k in range(len(clip)):
        a, b = clip[k], clip[(k + 1) % len(clip)]
        if len(out) == 0:
            break
        side = (b[0] - a[0]) * (out[:, 1] - a[1]) - (b[1] - a[1]) * (out[:, 0] - a[0])  # ≥ 0: inside
        nxt = np.roll(out, -1, axis=0)
        side_n = np.roll(side, -1)
        pts = []
        for v in range(len(out)):
            if side[v] >= 0:
                pts.append(out[v])
            if (side[v] >= 0) != (side_n[v] >= 0):
                t = side[v] / (side[v] - side_n[v])
                pts.append(out[v] + t * (nxt[v] - out[v]))
        out = np.array(pts).reshape(-1, 2)
    return out


def _touches_box(a, b, box):
    """(r,) bool: does the segment a→b ((r, 2) each) meet the closed box? (Liang–Barsky.)"""
    xmin, xmax, ymin, ymax = box
    d = b - a
    lo, hi = np.zeros(len(a)), np.ones(len(a))
    ok = np.ones(len(a), bool)
    for axis, bound, sign in ((0, xmin, 1.0), (0, xmax, -1.0), (1, ymin, 1.0), (1, ymax, -1.0)):
        # inside where sign·(a + s d − bound) ≥ 0, i.e. f + s g ≥ 0
        f, g = sign * (a[:, axis] - bound), sign * d[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -f / g
        ok &= ~((g == 0) & (f < 0))
        lo = np.where(g > 0, np.maximum(lo, s), lo)
        hi = np.where(g < 0, np.minimum(hi, s), hi)
    return ok & (lo <= hi)


class PolygonGrid:
    """Drop-in for the engine's grid (:class:`kltaichi.VoronoiGrid`) in the simulation loop, with exact cells.

    ``simulate(scenario, grid=PolygonGrid(extent))`` runs a scenario with the per-cell integrals of
    :func:`polygon_integrals` instead of the grid's pixel sums (docs/model.md §2, eqs. 4.8, 4.33). Tests and
    benchmarks only; needs SciPy. No pixels: ``pixel_count`` is zero and no labels are made.

    Attributes:
        extent: (xmin, xmax, ymin, ymax), the workspace Ω.
        quadrature: "polygon".
        max_diameter: passed to :func:`polygon_integrals` (None: its default).
        timings: {"labelling": 0.0, "reduction": s, "calls": k}, seconds summed over calls; the whole of a
            call (Qhull, clipping and quadrature) is counted as "reduction".
    """

    quadrature = "polygon"

    def __init__(self, extent, *, max_diameter=None):
        self.extent = _check_box(extent)
        self.max_diameter = max_diameter
        self.timings = {"labelling": 0.0, "reduction": 0.0, "calls": 0}

    def integrate(self, positions, mean, cov, mean_rate=None, cov_rate=None, *, with_labels=False, method=None):
        """Exact-polygon per-cell integrals, as :meth:`VoronoiGrid.integrate` returns them.

        Args:
            positions: (n, 2) agent positions. Agents outside the box are projected onto it (the nearest
                point of Ω, as the simulation loop does after each step) for this reference.
            mean, cov, mean_rate, cov_rate: the target φ_d = N(μ_d, Σ_d) and its rates (eqs. 4.7, 4.34–4.35).
            with_labels: ignored (there is no label image; ``labels`` is None).
            method: None or "polygon" (anything else raises ValueError).

        Returns:
            :class:`kltaichi.cells.CellIntegrals` with mass, first_moment, centroid, coverage (H_i, eq. 4.8)
            and coverage_rate (Ḣ_i, eq. 4.33) from :func:`polygon_integrals`; pixel_count zeros (int64);
            degenerate = ~(mass > 0), whose centroid is the agent's position; labels None; labelling
            "polygon"; neighbour_distance (n,) the distance from p_i to the nearest agent whose clipped cell
            shares a Voronoi ridge with V_i inside Ω (from Qhull's ridge list; inf if none, e.g. for the empty
            cell of a coincident agent).
        """
        from kltaichi.cells import CellIntegrals

        if method not in (None, "polygon"):
            raise ValueError(f"PolygonGrid has only the method 'polygon', got {method!r}")
        t0 = time.perf_counter()
        x0, x1, y0, y1 = self.extent
        p = np.asarray(positions, float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"positions must have shape (n, 2), got {p.shape}")
        p = np.column_stack([np.clip(p[:, 0], x0, x1), np.clip(p[:, 1], y0, y1)])
        n = len(p)
        cells, vor, first, _ = _voronoi(p, self.extent)
        field, default = _gaussian_field(mean, cov, mean_rate, cov_rate)
        r = _integrate_cells(cells, p, field, self.max_diameter or default)
        nd = np.full(n, np.inf)
        if vor is not None:
            k = len(first)
            rp = np.asarray(vor.ridge_points)
            rv = np.asarray(vor.ridge_vertices)
            sel = (rp[:, 0] < k) & (rp[:, 1] < k) & np.all(rv >= 0, axis=1)
            rp, rv = rp[sel], rv[sel]
            sel = _touches_box(vor.vertices[rv[:, 0]], vor.vertices[rv[:, 1]], self.extent)
            i, j = first[rp[sel, 0]], first[rp[sel, 1]]
            d = np.linalg.norm(p[i] - p[j], axis=1)
            np.minimum.at(nd, i, d)
            np.minimum.at(nd, j, d)
        degenerate = ~(r["mass"] > 0)
        self.timings["reduction"] += time.perf_counter() - t0
        self.timings["calls"] += 1
        return CellIntegrals(mass=r["mass"], centroid=r["centroid"], coverage=r["coverage"],
                             coverage_rate=r["coverage_rate"], pixel_count=np.zeros(n, np.int64),
                             degenerate=degenerate, labels=None, labelling="polygon",
                             first_moment=r["first_moment"], neighbour_distance=nd)


class ReferenceGrid:
    """Drop-in for :class:`kltaichi.VoronoiGrid` in NumPy/SciPy: k-d tree labels and midpoint sums
    (:func:`reference_integrals`), no Taichi.

    For runs that must not launch Taichi kernels: mutation testing forks one process per mutant, and Taichi
    must not be forked after initialisation (``make mutate``, docs/mutation.md). The host code (the loop, the
    frames, the figures) then runs unchanged on this grid. Tests and tools only; needs SciPy.
    """

    quadrature = "midpoint"

    def __init__(self, extent=(0.0, 150.0, 0.0, 150.0), resolution: int = 600, labelling: str = "auto",
                 warm_start: bool = True, quadrature: str = "midpoint", obstacles=None):
        if obstacles is not None:
            raise ValueError("ReferenceGrid: obstacles are the engine's (VoronoiGrid); a test of them needs the "
                             "engine (mark it 'engine')")
        self.extent = _check_box(extent)
        self.nx = int(resolution)
        self.h = (self.extent[1] - self.extent[0]) / self.nx
        self.ny = max(1, int(round((self.extent[3] - self.extent[2]) / self.h)))
        self.timings = {"labelling": 0.0, "reduction": 0.0, "calls": 0}

    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        X, Y, _ = pixel_centres(self.extent, self.nx)
        return X[0], Y[:, 0]

    def label(self, positions, *, track: bool = True) -> np.ndarray:
        return reference_labels(np.asarray(positions, float), self.extent, self.nx)[0]

    def integrate(self, positions, mean=None, cov=None, mean_rate=None, cov_rate=None, *, with_labels=True,
                  method=None, density=None):
        from kltaichi.cells import CellIntegrals

        if density is not None:
            raise ValueError("ReferenceGrid: mixture and image targets are the engine's (VoronoiGrid); a test of "
                             "them needs the engine (mark it 'engine')")

        t0 = time.perf_counter()
        p = np.asarray(positions, float)
        r = reference_integrals(p, self.extent, self.nx, mean, cov, mean_rate, cov_rate)
        mass = r["mass"]
        degenerate = ~(mass > 0)
        centroid = np.where(degenerate[:, None], p, r["first_moment"] / np.where(degenerate, 1.0, mass)[:, None])
        self.timings["reduction"] += time.perf_counter() - t0
        self.timings["calls"] += 1
        return CellIntegrals(mass=mass, centroid=centroid, coverage=r["coverage"], coverage_rate=r["coverage_rate"],
                             pixel_count=r["pixel_count"], degenerate=degenerate,
                             labels=r["labels"] if with_labels else None, labelling="reference",
                             first_moment=r["first_moment"], quadrature="midpoint",
                             neighbour_distance=np.full(len(p), np.inf))
