"""Obstacles (docs/model.md §8): validation, convex pieces, the per-pixel table, contains/project, corridor walls."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.path import Path
from scipy.spatial import ConvexHull

from kltaichi.geometry import THESIS_TUNNEL, Corridor
from kltaichi.obstacles import Obstacle, Obstacles, PixelTable, disc, polygon

H = 0.25
EXTENT = (0.0, 10.0, 0.0, 10.0)
NX = NY = 40

RECT = [(1.3, 1.1), (4.05, 1.1), (4.05, 2.6), (1.3, 2.6)]
TRIANGLE = [(6.1, 1.2), (8.7, 1.9), (6.9, 4.3)]
L_SHAPE = [(1.1, 4.2), (4.3, 4.2), (4.3, 5.3), (2.2, 5.3), (2.2, 8.6), (1.1, 8.6)]  # clockwise would work too
STAR = [(7.0 + (1.9 if k % 2 == 0 else 0.8) * math.cos(k * math.pi / 5),
         7.0 + (1.9 if k % 2 == 0 else 0.8) * math.sin(k * math.pi / 5)) for k in range(10)]
DISC = ((6.4, 6.9), 1.37)


# ---------------------------------------------------------------------------------------------- brute force
def area(v) -> float:
    v = np.asarray(v, float)
    return 0.5 * float(np.dot(v[:, 0], np.roll(v[:, 1], -1)) - np.dot(np.roll(v[:, 0], -1), v[:, 1]))


def clip_to_box(v, box) -> np.ndarray:
    """Sutherland–Hodgman of any simple polygon by an axis-aligned box (a convex window), for the areas."""
    out = [tuple(p) for p in v]
    x0, x1, y0, y1 = box
    for inside, cut in ((lambda p: p[0] >= x0, lambda p, q: (x0, p[1] + (q[1] - p[1]) * (x0 - p[0]) / (q[0] - p[0]))),
                        (lambda p: p[0] <= x1, lambda p, q: (x1, p[1] + (q[1] - p[1]) * (x1 - p[0]) / (q[0] - p[0]))),
                        (lambda p: p[1] >= y0, lambda p, q: (p[0] + (q[0] - p[0]) * (y0 - p[1]) / (q[1] - p[1]), y0)),
                        (lambda p: p[1] <= y1, lambda p, q: (p[0] + (q[0] - p[0]) * (y1 - p[1]) / (q[1] - p[1]), y1))):
        src, out = out, []
        for k, p in enumerate(src):
            q = src[(k + 1) % len(src)]
            if inside(p):
                out.append(p)
            if inside(p) != inside(q):
                out.append(cut(p, q))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def boundary_distance(points, v) -> np.ndarray:
    p = np.asarray(points, float).reshape(-1, 2)
    a = np.asarray(v, float)
    b = np.roll(a, -1, axis=0)
    ab = b - a
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0, 1)
    return np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)


def dense_boundary(v, step=1e-3) -> np.ndarray:
    a = np.asarray(v, float)
    pts = []
    for p, q in zip(a, np.roll(a, -1, axis=0)):
        n = max(2, int(np.linalg.norm(q - p) / step) + 1)
        pts.append(p + np.linspace(0, 1, n)[:, None] * (q - p))
    return np.concatenate(pts)


def pixel_box(k, nx=NX, extent=EXTENT, h=H):
    i, j = k % nx, k // nx
    return extent[0] + i * h, extent[0] + (i + 1) * h, extent[2] + j * h, extent[2] + (j + 1) * h


def inside_closed(points, v, tol=1e-9) -> np.ndarray:
    return Path(np.asarray(v)).contains_points(points) | (boundary_distance(points, v) <= tol)


SHAPES = {"rectangle": polygon(RECT), "triangle": polygon(TRIANGLE), "L": polygon(L_SHAPE[::-1]),
          "star": polygon(STAR), "disc": disc(*DISC)}


def outline(obs: Obstacles, k: int = 0) -> np.ndarray:
    """The region the pieces cover: the polygon, or the disc's inscribed N-gon."""
    return np.concatenate([obs.pieces[p] for p in np.flatnonzero(obs.piece_owner == k)]) \
        if obs.shapes[k].kind == "disc" else np.asarray(obs.shapes[k].vertices)


@pytest.fixture(scope="module", params=list(SHAPES))
def single(request):
    obs = Obstacles([SHAPES[request.param]], H)
    return request.param, obs, obs.pixel_table(EXTENT, NX, NY)


# ---------------------------------------------------------------------------------------------- pieces
def test_pieces_convex_ccw_disjoint(single):
    name, obs, _ = single
    total = 0.0
    for v in obs.pieces:
        d_in, d_out = v - np.roll(v, 1, axis=0), np.roll(v, -1, axis=0) - v
        assert np.all(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0] >= -1e-12), name
        total += area(v)
    shape = obs.shapes[0]
    if shape.kind == "polygon":
        assert total == pytest.approx(abs(area(shape.vertices)), rel=1e-12)
        if name in ("L", "star"):
            assert len(obs.pieces) < len(shape.vertices) - 2  # triangles were merged
    else:
        n = len(obs.pieces[0])
        r = shape.radius
        assert 16 <= n <= 1024
        assert r * (1 - math.cos(math.pi / n)) <= 0.01 * H  # sagitta
        assert np.allclose(np.hypot(*(obs.pieces[0] - shape.centre).T), r)
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (20000, 2))
    hits = sum(Path(v).contains_points(pts, radius=-1e-9).astype(int) for v in obs.pieces)
    assert hits.max() <= 1


def test_pixel_table_layout(single):
    _, obs, tab = single
    assert isinstance(tab, PixelTable)
    assert tab.status.dtype == np.int32 and tab.lists.dtype == np.int32 and tab.piece_start.dtype == np.int32
    assert tab.status.shape == tab.covered_area.shape == (NX * NY,)
    for p, v in enumerate(obs.table_pieces):
        assert np.array_equal(tab.vertices[2 * tab.piece_start[p]:2 * tab.piece_start[p + 1]], v.ravel())
    listed = np.flatnonzero(tab.status >= 0)
    assert listed.size
    for k in listed:
        c = tab.lists[tab.status[k]]
        ids = tab.lists[tab.status[k] + 1:tab.status[k] + 1 + c]
        assert c >= 1 and np.all(np.diff(ids) > 0) and np.all(ids < len(obs.table_pieces))
    assert np.all(tab.covered_area[tab.status == -1] == 0)
    assert np.all(tab.covered_area[tab.status == -2] == H * H)
    assert np.all((tab.covered_area[listed] > 0) & (tab.covered_area[listed] < H * H))


def test_covered_area_total(single):
    name, obs, tab = single
    expected = sum(area(v) for v in obs.pieces)  # all shapes lie inside Ω
    assert tab.covered_area.sum() == pytest.approx(expected, rel=1e-9)
    if name == "disc":
        (_, r) = DISC
        assert abs(tab.covered_area.sum() - math.pi * r * r) <= 0.01 * H * 2 * math.pi * r


@pytest.mark.parametrize("name", ["rectangle", "L", "triangle"])
def test_covered_area_clipped_to_omega(name):
    """Shapes reaching past Ω: only the part over the grid is counted."""
    shift = {"rectangle": (-2.0, 0.0), "L": (0.0, 2.7), "triangle": (3.1, 7.2)}[name]
    v = np.asarray({"rectangle": RECT, "L": L_SHAPE, "triangle": TRIANGLE}[name]) + shift
    tab = Obstacles([polygon(v)], H).pixel_table(EXTENT, NX, NY)
    expected = abs(area(clip_to_box(v, EXTENT)))
    assert 0 < expected < abs(area(v))
    assert tab.covered_area.sum() == pytest.approx(expected, rel=1e-9)


def test_covered_area_against_subsampling(single):
    _, obs, tab = single
    rng = np.random.default_rng(2)
    listed = np.flatnonzero(tab.status >= 0)
    m = 200
    u = (np.arange(m) + 0.5) / m
    for k in rng.choice(listed, size=min(25, listed.size), replace=False):
        x0, x1, y0, y1 = pixel_box(k)
        gx, gy = np.meshgrid(x0 + u * H, y0 + u * H)
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        inside = np.zeros(len(pts), bool)
        for v in obs.pieces:
            inside |= Path(v).contains_points(pts)
        assert tab.covered_area[k] == pytest.approx(inside.mean() * H * H, abs=2 * H * H / m)


def test_status_consistency(single):
    _, obs, tab = single
    shape = outline(obs)
    for k in np.flatnonzero(tab.status == -2):
        x0, x1, y0, y1 = pixel_box(k)
        probe = [(x0, y0), (x1, y0), (x0, y1), (x1, y1), ((x0 + x1) / 2, (y0 + y1) / 2)]
        assert inside_closed(probe, shape).all()
    # free pixels next to the shape: no sub-sample strictly inside any piece
    u = (np.arange(12) + 0.5) / 12
    near = [k for k in np.flatnonzero(tab.status == -1)
            if boundary_distance([[(pixel_box(k)[0] + pixel_box(k)[1]) / 2, (pixel_box(k)[2] + pixel_box(k)[3]) / 2]],
                                 shape)[0] < 1.5 * H]
    assert near
    for k in near:
        x0, _, y0, _ = pixel_box(k)
        gx, gy = np.meshgrid(x0 + u * H, y0 + u * H)
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        for v in obs.pieces:
            assert not Path(v).contains_points(pts, radius=-1e-9).any()


def sat(v, nx=NX, ny=NY, extent=EXTENT, h=H, tol=1e-12 * H):
    """Separating-axis test of every pixel against the convex piece v: (meets, all 4 corners inside)."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    x0, x1 = extent[0] + i.ravel() * h, extent[0] + (i.ravel() + 1) * h
    y0, y1 = extent[2] + j.ravel() * h, extent[2] + (j.ravel() + 1) * h
    corners = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x0, y1], 1), np.stack([x1, y1], 1)], 1)
    apart = (x1 <= v[:, 0].min() + tol) | (x0 >= v[:, 0].max() - tol) | (y1 <= v[:, 1].min() + tol) \
        | (y0 >= v[:, 1].max() - tol)
    covered = np.ones(len(x0), bool)
    for p, q in zip(v, np.roll(v, -1, axis=0)):
        n = np.array([q[1] - p[1], p[0] - q[0]]) / np.hypot(*(q - p))
        proj = corners @ n - n @ p
        apart |= proj.min(axis=1) >= -tol
        covered &= proj.max(axis=1) <= tol
    return ~apart, covered


def test_classification_against_separating_axes():
    """Grid-aligned edges, a vertex on a pixel corner, a disc centred on a corner, a random convex polygon."""
    cloud = np.random.default_rng(8).uniform((6.0, 0.5), (9.5, 3.5), (12, 2))
    hull = cloud[ConvexHull(cloud).vertices]
    shapes = [polygon([(1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0)]),  # on pixel edges
              polygon([(2.0, 1.0), (3.0, 1.0), (2.5, 1.75)]),  # touching the square, vertex on a pixel corner
              polygon([(1.0, 2.5), (3.25, 2.5), (3.25, 5.0), (2.0, 5.0), (2.0, 3.0), (1.0, 3.0)]),  # non-convex
              polygon([(4.0, 4.0), (5.5, 4.1), (4.1, 5.5)]),
              disc((7.5, 7.5), 1.5), polygon(hull)]
    obs = Obstacles(shapes, H)
    tab = obs.pixel_table(EXTENT, NX, NY)
    meets = np.zeros((len(obs.table_pieces), NX * NY), bool)
    covered = np.zeros(NX * NY, bool)
    for p, v in enumerate(obs.table_pieces):
        m, c = sat(v)
        meets[p] = m & ~c
        covered |= c
    assert np.all(tab.status[covered] == -2)
    none = ~covered & ~meets.any(axis=0)
    assert np.array_equal(tab.status == -1, none)
    for k in np.flatnonzero(~covered & ~none):
        if tab.status[k] == -2:
            assert tab.covered_area[k] == H * H
            continue
        c = tab.lists[tab.status[k]]
        assert tab.lists[tab.status[k] + 1:tab.status[k] + 1 + c].tolist() == np.flatnonzero(meets[:, k]).tolist()
    assert tab.covered_area.sum() == pytest.approx(sum(area(v) for v in obs.table_pieces), rel=1e-12)
    # the aligned square covers exactly its 16 pixels and nothing is listed along its edges
    sq = tab.status.reshape(NY, NX)
    assert np.all(sq[4:8, 4:8] == -2) and np.all(sq[3, 4:8] == -1) and np.all(sq[4:8, 3] == -1)


def test_union_of_partial_pieces_covers():
    """Two triangles that make a square (touching along the diagonal): the diagonal's pixels are −2."""
    a = polygon([(2.0, 2.0), (7.0, 2.0), (7.0, 7.0)])
    b = polygon([(2.0, 2.0), (7.0, 7.0), (2.0, 7.0)])
    obs = Obstacles([a, b], H)
    tab = obs.pixel_table(EXTENT, NX, NY)
    i = np.arange(8, 28)
    assert np.all(tab.status[i * NX + i] == -2)
    assert np.all(tab.status.reshape(NY, NX)[8:28, 8:28] == -2)
    assert not np.any(tab.status >= 0)
    assert tab.covered_area.sum() == pytest.approx(25.0, rel=1e-12)
    # an L is ear-clipped and merged: no listed pixel is wholly covered
    tab = Obstacles([polygon([(1.0, 1.0), (9.0, 1.0), (9.0, 3.0), (3.0, 3.0), (3.0, 9.0), (1.0, 9.0)])], H) \
        .pixel_table(EXTENT, NX, NY)
    assert not np.any(tab.status >= 0)
    assert tab.covered_area.sum() == pytest.approx(28.0, rel=1e-12)


def test_off_grid_and_partial_grid():
    """Pixels outside the grid are ignored; a grid with rectangular pixels works too."""
    obs = Obstacles([polygon([(-5.0, -5.0), (-1.0, -5.0), (-1.0, -1.0)]), disc((3.0, 3.0), 1.0)], H)
    tab = obs.pixel_table((0.0, 10.0, 0.0, 5.0), 40, 40)
    assert tab.covered_area.sum() == pytest.approx(area(obs.pieces[1]), rel=1e-9)


# ---------------------------------------------------------------------------------------------- exact shapes
def test_contains_polygons_against_matplotlib():
    obs = Obstacles([polygon(RECT), polygon(TRIANGLE), polygon(L_SHAPE), polygon(STAR[::-1])], H)
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 10, (20000, 2))
    got = obs.contains(pts)
    want = np.zeros(len(pts), bool)
    far = np.ones(len(pts), bool)
    for v in (RECT, TRIANGLE, L_SHAPE, STAR):
        want |= Path(np.asarray(v)).contains_points(pts)
        far &= boundary_distance(pts, v) > 1e-6
    assert want[far].any()
    assert np.array_equal(got[far], want[far])
    for v in (RECT, TRIANGLE, L_SHAPE, STAR):  # the boundary is not inside
        edge = dense_boundary(v, 0.05)
        assert not obs.contains(edge).any()


def test_contains_true_disc():
    (c, r) = DISC
    obs = Obstacles([disc(c, r)], H)
    theta = np.linspace(0, 2 * np.pi, 1000)
    u = np.stack([np.cos(theta), np.sin(theta)], 1)
    assert not obs.contains(np.asarray(c) + r * u).any()  # on the circle: outside
    assert obs.contains(np.asarray(c) + (r - 1e-6) * u).all()  # inside the circle, though outside the N-gon
    assert not Path(obs.pieces[0]).contains_points(np.asarray(c) + (r - 1e-6) * u).all()
    assert not obs.contains(np.asarray(c) + (r + 1e-6) * u).any()


def _check_projection(obs, pts, boundary, free_boundary):
    new, moved = obs.project(pts)
    assert np.array_equal(moved, obs.contains(pts))
    assert moved.any() and not moved.all()
    assert np.array_equal(new[~moved], pts[~moved])  # bit for bit
    assert not obs.contains(new).any()
    q = new[moved]
    d = np.linalg.norm(q - pts[moved], axis=1)
    assert np.all(boundary(q) < 1e-9)
    # nearest: no sample of the free boundary is closer
    dense = np.linalg.norm(pts[moved][:, None, :] - free_boundary[None], axis=-1).min(axis=1)
    assert np.all(d <= dense + 1e-9)
    assert np.all(d >= dense - 1e-3)


@pytest.mark.parametrize("name", ["rectangle", "triangle", "L", "star"])
def test_project_polygon(name):
    v = {"rectangle": RECT, "triangle": TRIANGLE, "L": L_SHAPE, "star": STAR}[name]
    obs = Obstacles([polygon(v)], H)
    lo, hi = np.min(v, axis=0) - 0.3, np.max(v, axis=0) + 0.3
    pts = np.random.default_rng(4).uniform(lo, hi, (400, 2))
    _check_projection(obs, pts, lambda q: boundary_distance(q, v), dense_boundary(v, 5e-4))


def test_project_true_circle():
    (c, r) = DISC
    obs = Obstacles([disc(c, r)], H)
    pts = np.random.default_rng(5).uniform(np.asarray(c) - r - 0.5, np.asarray(c) + r + 0.5, (400, 2))
    pts[0] = c  # the centre: any point of the circle
    theta = np.linspace(0, 2 * np.pi, 20000)
    circle = np.asarray(c) + r * np.stack([np.cos(theta), np.sin(theta)], 1)
    _check_projection(obs, pts, lambda q: np.abs(np.linalg.norm(q - c, axis=1) - r), circle)


def test_project_touching_obstacles_avoids_seams():
    """Obstacles touching along an edge: the shared piece of boundary is inside the union, not on ∂Ω_free."""
    a = [(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)]
    b = [(1.0, 1.0), (2.0, 1.0), (2.0, 3.0), (1.0, 3.0)]
    d = ((3.0, 1.5), 0.5)  # a disc resting on a's top edge
    obs = Obstacles([polygon(a), polygon(b), disc(*d)], H)
    new, moved = obs.project(np.array([[1.5, 0.9], [1.5, 1.1], [5.0, 5.0]]))
    assert moved.tolist() == [True, True, False]
    assert np.linalg.norm(new[0] - [1.5, 0.9]) == pytest.approx(math.hypot(0.5, 0.1), abs=1e-12)
    assert new[1][0] in (1.0, 2.0)
    # against the free boundary sampled densely: a's and b's edges less the seam x ∈ [1, 2], y = 1, and the circle
    union = np.concatenate([dense_boundary(a, 1e-3), dense_boundary(b, 1e-3)])
    seam = (np.abs(union[:, 1] - 1.0) < 1e-12) & (union[:, 0] > 1.0 + 1e-9) & (union[:, 0] < 2.0 - 1e-9)
    theta = np.linspace(0, 2 * np.pi, 5000)
    circle = np.asarray(d[0]) + d[1] * np.stack([np.cos(theta), np.sin(theta)], 1)
    free = np.concatenate([union[~seam], circle])

    def on_boundary(q):
        return np.minimum(np.minimum(boundary_distance(q, a), boundary_distance(q, b)),
                          np.abs(np.linalg.norm(q - d[0], axis=1) - d[1]))

    pts = np.random.default_rng(6).uniform((-0.3, -0.3), (4.3, 3.3), (600, 2))
    _check_projection(obs, pts, on_boundary, free)
    new, moved = obs.project(pts)
    on_seam = (np.abs(new[moved, 1] - 1.0) < 1e-9) & (new[moved, 0] > 1.0 + 1e-9) & (new[moved, 0] < 2.0 - 1e-9)
    assert not on_seam.any()


def test_project_shapes():
    obs = Obstacles([polygon(RECT)], H)
    new, moved = obs.project(np.array([2.0, 2.0]))
    assert new.shape == (2,) and moved.shape == () and bool(moved)
    new, moved = obs.project(np.zeros((0, 2)))
    assert new.shape == (0, 2) and moved.shape == (0,)


# ---------------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("shapes, match", [
    ([polygon([(0, 0), (1, 1), (1, 0), (0, 1)])], r"^obstacles\[0\]: .*self-intersecting"),
    ([polygon(RECT), polygon([(0, 0), (2, 0), (2, 2), (1, -1), (0, 2)])], r"^obstacles\[1\]: .*self-intersecting"),
    ([polygon([(0, 0), (2, 0), (2, 2), (1, 0), (0, 2)])], r"^obstacles\[0\]: .*self-intersecting"),  # touches
    ([polygon([(0, 0), (1, 0)])], r"^obstacles\[0\]: a polygon needs at least 3 vertices"),
    ([polygon([(0, 0), (1, float("nan")), (0, 1)])], r"^obstacles\[0\]: vertex 1 is not finite"),
    ([polygon([(0, 0), (1, 0), (1, 0), (0, 1)])], r"^obstacles\[0\]: vertices 1 and 2 coincide"),
    ([polygon([(0, 0), (1, 0), (0, 1), (0, 0)])], r"^obstacles\[0\]: the last vertex repeats the first"),
    ([polygon([(0, 0), (1, 1), (2, 2)])], r"^obstacles\[0\]: the polygon has zero area"),
    ([polygon([(0, 0), (2, 0), (1, 0), (1, 1)])], r"^obstacles\[0\]: edges .* overlap"),
    ([disc((0, 0), 0.0)], r"^obstacles\[0\]: the disc's radius must be finite and > 0"),
    ([disc((0, 0), 1.0), disc((5, 5), -1.0)], r"^obstacles\[1\]: the disc's radius"),
    ([Obstacle("square")], r"^obstacles\[0\]: kind must be 'polygon' or 'disc'"),
    ([polygon(RECT), polygon([(2, 2), (5, 2), (5, 5)])], r"^obstacles\[0\] and obstacles\[1\] overlap; merge them"),
    ([polygon(RECT), polygon(RECT[::-1])], r"^obstacles\[0\] and obstacles\[1\] overlap"),
    ([disc((0, 0), 1.0), disc((1.9, 0), 1.0)], r"^obstacles\[0\] and obstacles\[1\] overlap"),
    ([polygon(RECT), disc((2, 3.0), 0.5)], r"^obstacles\[0\] and obstacles\[1\] overlap"),
    ([polygon(L_SHAPE), polygon([(1.5, 5.0), (1.8, 5.0), (1.8, 5.1)])], r"^obstacles\[0\] and obstacles\[1\] overlap"),
    ([polygon(RECT), polygon([(4.0499, 2.0), (5.0, 1.99999), (5.0, 2.00001)])],  # a needle: depth, not area
     r"^obstacles\[0\] and obstacles\[1\] overlap"),
])
def test_refused(shapes, match):
    with pytest.raises(ValueError, match=match) as err:
        Obstacles(shapes, H)
    assert "\n" not in str(err.value)


def test_touching_accepted():
    a = polygon([(0, 0), (1, 0), (1, 1), (0, 1)])
    b = polygon([(1, 0.5), (2, 0.5), (2, 2), (1, 2)])  # along part of an edge
    c = polygon([(2, 2), (3, 2), (3, 3)])  # at a corner
    d = disc((0.5, 1.5), 0.5)  # tangent to a's top edge and b's left edge
    e = disc((2.5, 1.0), 0.5)  # tangent to b's right edge
    obs = Obstacles([a, b, c, d, e], H)
    assert len(obs.shapes) == 5
    assert obs.piece_owner.tolist() == [0, 1, 2, 3, 4]
    tab = obs.pixel_table((0.0, 4.0, 0.0, 4.0), 16, 16)
    assert tab.covered_area.sum() == pytest.approx(sum(area(v) for v in obs.pieces), rel=1e-9)


# ---------------------------------------------------------------------------------------------- corridor walls
@pytest.fixture(scope="module")
def tunnel():
    return Corridor.from_points(**THESIS_TUNNEL)


@pytest.mark.parametrize("thickness", [1.0, 4.0])
def test_corridor_walls(tunnel, thickness):
    obs = Obstacles.corridor_walls(tunnel, thickness, H, extra=[disc((10.0, 10.0), 2.0)])
    assert [s.kind for s in obs.shapes] == ["polygon", "polygon", "disc"]
    assert set(obs.piece_owner.tolist()) == {0, 1, 2}
    for k in (0, 1):
        quads = [obs.pieces[p] for p in np.flatnonzero(obs.piece_owner == k)]
        assert all(len(q) == 4 for q in quads)
        for q in quads:
            d_in, d_out = q - np.roll(q, 1, axis=0), np.roll(q, -1, axis=0) - q
            assert np.all(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0] > 0)
        assert sum(area(q) for q in quads) == pytest.approx(abs(area(obs.shapes[k].vertices)), rel=1e-10)
        # the band's area is close to the exact one (chords of the arc)
        inner = tunnel.width / 2
        exact = tunnel.length * thickness + (1 if k == 0 else -1) * thickness * (inner + thickness / 2) * math.pi / 2
        assert sum(area(q) for q in quads) == pytest.approx(exact, rel=1e-4)
    pts = np.random.default_rng(7).uniform(20, 140, (20000, 2))
    hits = sum(Path(q).contains_points(pts, radius=-1e-9).astype(int) for q in obs.pieces)
    assert hits.max() <= 1
    s = np.linspace(0.5, tunnel.length - 0.5, 200)
    centre, tangent, _ = tunnel.centreline(s)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    assert not obs.contains(centre).any()
    off = tunnel.width / 2 + thickness / 2
    assert obs.contains(centre + off * normal).all() and obs.contains(centre - off * normal).all()
    assert not obs.contains(centre + (tunnel.width / 2 + thickness + 0.01) * normal).any()
    tab = obs.pixel_table((0.0, 150.0, 0.0, 150.0), 600, 600)
    assert tab.covered_area.sum() == pytest.approx(sum(area(v) for v in obs.pieces), rel=1e-9)
    # away from the ends, agents that stepped into a wall come back to its corridor side (up to the chords)
    mid = (s > 2 * thickness) & (s < tunnel.length - 2 * thickness)
    new, moved = obs.project(centre + (tunnel.width / 2 + 0.4 * thickness) * normal)
    assert moved.all() and not obs.contains(new).any()
    assert np.all(np.abs(np.abs(tunnel.project(new[mid])[1]) - tunnel.width / 2) <= 0.01 * H + 1e-12)


def test_corridor_walls_refused(tunnel):
    with pytest.raises(ValueError, match=r"^obstacles\[0\] and obstacles\[2\] overlap"):
        Obstacles.corridor_walls(tunnel, 2.0, H, extra=[disc((29.0, 70.0), 1.0)])
    with pytest.raises(ValueError, match=r"^obstacles\[1\] \(right wall\): .*make its thickness < 30"):
        Obstacles.corridor_walls(tunnel, 31.0, H)
    corner = Corridor.from_points([0.0, 0.0], [{"kind": "line", "to": [10.0, 0.0]},
                                              {"kind": "line", "to": [10.0, 10.0]}], 2.0)
    with pytest.raises(ValueError, match="meet at a corner"):
        Obstacles.corridor_walls(corner, 1.0, H)
