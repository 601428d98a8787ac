"""The reductions: per-cell integrals of the target over the labelled cells (docs/model.md §2, §2.1).

* **midpoint** (:func:`reduce_blocks`): each pixel wholly to the agent nearest its centre, φ_d at the
  centre (an exact row recurrence instead of an exp() per pixel);
* **sub-pixel** (:func:`subpixel_block`, then :func:`cut_block`): pixels that lie wholly in one
  cell (proved by a uniform 3×3 neighbourhood, or by the candidate test of :func:`has_rival`) are
  integrated a row strip at a time, exactly along the row (incomplete Gaussian moments from erfc) and to
  O(h⁶) across it (:func:`strip_integrals`); a pixel a cell boundary cuts is clipped into one convex
  polygon per candidate agent, and each polygon gets the integrals of the target's third-order Taylor expansion
  about the pixel centre against its raw moments (:func:`cut_pixel`, :func:`jet_polygon`; an image's polygons:
  A g(c) + ½ tr(∇²g(c) I) at their centroids).

Both split the rows into fixed blocks; one thread walks a block in row-major order and adds into that
block's partial sums; :func:`combine_blocks` adds the blocks of each cell in increasing block order. No
float atomics are involved, so the output is bit-identical for a fixed input, whatever the thread schedule.
"""


import numpy as np

from .. import backend
from .common import CHUNK, COMPONENTS, GPU_CHUNK, IMAGE, TARGET_PARAMETERS, TEXTURE, kernel_types

#: Longest rival list kept per agent (see rival_lists_body); a cell with more rivals (a large cell among many
#: agents, e.g. an outer cell of a cluster) has its pixels searched on the bucket grid instead.
RIVALS_MAX = 32
#: Most candidate agents per cut pixel (beyond: counted in ``CellIntegrals.quadrature_overflow``).
CANDIDATES = 16
#: erfcx(z) = exp(z²) erfc(z), z ≥ 0, in two forms (see erfcx in reduction_kernels): for z < 14, t = 2/(2 + z) in
#: one of seven intervals [k/8, (k + 1)/8], k = 1..7, and erfcx(z)/t a degree-9 polynomial (monomial coefficients,
#: lowest first) in s = 16t − (2k + 1) ∈ [−1, 1]; for z ≥ 14, z·erfcx(z) a degree-6 polynomial in
#: s = 2·196/z² − 1. Fitted at Chebyshev nodes against 40-digit values; max relative error 1.1e-15 on [0, 1e6].
ERFCX_PIECES = (
    (0.34492707690405633, 0.024708662682065743, 0.001414385607105581, 5.565262612226899e-05, 5.932550642188469e-07, -9.440559548868747e-08, -5.5877347004429e-09, 9.739116071850394e-11, 2.3459260993061104e-11, 2.1917399155307168e-13),
    (0.4004532977220636, 0.031044463337481284, 0.001753753673131087, 5.582496393640106e-05, -6.327873246740274e-07, -1.4306920822197502e-07, -1.7764270225949715e-09, 4.0809728767982434e-10, 9.498320629228636e-12, -1.51889976443803e-12),
    (0.4699890761785198, 0.0386975307944618, 0.002061928824215291, 4.499290135230462e-05, -2.051406840886797e-06, -1.2896883146767372e-07, 3.969638678977936e-09, 3.4451694968800606e-10, -1.5162616451593204e-11, -8.58354786326332e-13),
    (0.5559551406336152, 0.047410097604746716, 0.0022734886089859382, 2.421999342091978e-05, -3.0261117269274067e-06, -6.040993964326412e-08, 6.7412009014887515e-09, 4.425816707551643e-11, -1.817773215163563e-11, 3.998250570496973e-13),
    (0.660013131992185, 0.05669432014038292, 0.002342966248453996, -1.3319742536408744e-06, -3.2317501909936917e-06, 1.707597000141403e-08, 5.680674325392281e-09, -1.6573185125297217e-10, -7.330529919103374e-12, 6.408694759263621e-13),
    (0.7827121606967979, 0.06594916189693804, 0.002260020204900225, -2.5696650319543183e-05, -2.772301579726558e-06, 6.924892049085169e-08, 2.9320916124786482e-09, -2.0281910531615316e-10, 1.6285799443244174e-12, 3.1876794698905065e-13),
    (0.923403013514943, 0.07459818363914908, 0.0020454166730998835, -4.474507406753701e-05, -1.9577220617645576e-06, 8.866626206937322e-08, 4.427659655925677e-10, -1.448229012700591e-10, 4.691912516775361e-12, 4.035309649393898e-14),
)
ERFCX_ASYMPTOTIC = (0.5634726902547491, -0.0007141742686244386, 2.701922469385261e-06, -1.695206685851683e-08, 1.4816635176320588e-10, -1.6576533608920577e-12, 2.2317561654838486e-14)
#: Vertex capacity of a clipped polygon: the square's 4 plus one per clipping half-plane.
POLYGON_VERTICES = CANDIDATES + 4
#: Raw moment sums kept per polygon (see polygon_edge): area, first, second and third moments.
RAW_MOMENTS = 10
#: A cut pixel of a Gaussian or mixture target is integrated from one Taylor expansion about its centre (eq. 8.2)
#: where the target varies little across it, h²(|Σ⁻¹(q − μ)|² + tr Σ⁻¹) ≤ JET_SPREAD_MAX for every component;
#: elsewhere (a target a few pixels wide, or far in its tail) each polygon is expanded about its own centroid.
JET_SPREAD_MAX = 0.02
#: Vertex capacity of a cell's polygon clipped by an obstacle piece: the polygon's 20, 4 more from an image's texel
#: lines, and one per edge of the piece (at most 12, see kltaichi.obstacles.PIECE_VERTICES).
CLIP_VERTICES = POLYGON_VERTICES + 16

_KERNELS: dict = {}
_ERFCX_TABLES: dict = {}


def _erfcx_table(ti, real):
    """ERFCX_PIECES as a Taichi field, one per precision (shared by every kernel variant)."""
    if real not in _ERFCX_TABLES:
        table = ti.field(real, shape=(len(ERFCX_PIECES), len(ERFCX_PIECES[0])))
        table.from_numpy(np.array(ERFCX_PIECES, dtype=np.float64 if real == ti.f64 else np.float32))
        _ERFCX_TABLES[real] = table
    return _ERFCX_TABLES[real]


# Polynomials in u for strip_integrals: lists of coefficients, lowest degree first, each a Taichi value or a
# Python number. The helpers below are plain Python that runs while Taichi builds the kernel (macros, in effect):
# they emit only the products and sums of non-zero terms, and cost the compiler far less than the same algebra
# as ti.func calls with static loops (every ti.func call site is transformed anew). They are called from
# strip_algebra, itself plain Python, because a list assigned in a kernel becomes kernel variables (its zeros
# too). A product's coefficients, the moments and a few reused terms are stored in fresh kernel variables
# (expr_init, as a Taichi assignment does), so that the trees they head are emitted once; sums stay
# expressions (storing them too made the strips ~5% slower).
# ``_is_taichi_function = False`` tells Taichi that calling them from a kernel is intended (no warning; Taichi
# checks only that the attribute exists).


def _compile_time(fn):
    fn._is_taichi_function = False
    return fn


def _zero(c) -> bool:
    return isinstance(c, (int, float)) and c == 0


def _stored(c):
    """A Taichi value in a variable of its own (Python numbers stay constants)."""
    from taichi.lang.impl import expr_init

    return c if isinstance(c, (int, float)) else expr_init(c)


@_compile_time
def padd(*polys):
    """Σ of polynomials."""
    out = [0.0] * max(len(q) for q in polys)
    for q in polys:
        for k, c in enumerate(q):
            if not _zero(c):
                out[k] = c if _zero(out[k]) else out[k] + c
    return out


@_compile_time
def pscale(s, a):
    """s·a for a scalar s."""
    return [0.0 if _zero(c) else s * c for c in a]


@_compile_time
def pmul(a, b):
    """a·b."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for k, y in enumerate(b):
            if not (_zero(x) or _zero(y)):
                out[i + k] = x * y if _zero(out[i + k]) else out[i + k] + x * y
    return [_stored(c) for c in out]


@_compile_time
def pdot(a, moments):
    """Σ_k a_k M_k: the polynomial a integrated against the moments M_k (of the row's Gaussian)."""
    total = 0.0
    for c, m in zip(a, moments):
        if not _zero(c):
            total = c * m if _zero(total) else total + c * m
    return total


@_compile_time
def incomplete_moments(j0, j1, fa, fb, ua, ub, ixx, order: int):
    """J_0..J_order by J_k = ((k − 1)J_{k−2} − [u^(k−1) φ]_a^b)/(Σ⁻¹)xx (see strip_integrals)."""
    moments = [_stored(j0), _stored(j1)]
    pa = _stored(fa * ua)  # u^(k−1) φ at the ends
    pb = _stored(fb * ub)
    for k in range(2, order + 1):
        moments.append(_stored(((k - 1) * moments[k - 2] - (pb - pa)) / ixx))
        pa = _stored(pa * ua)
        pb = _stored(pb * ub)
    return moments


@_compile_time
def strip_algebra(moments, m, ey, ixx, ixy, iyy, vx, vy, sxx, sxy, syy, tr, kyy, y, h, px, py):
    """The five strip integrals of strip_integrals (docs/model.md §2.1) from the moments J_k, as polynomial
    algebra in u run while the kernel compiles (plain Python: its lists never become kernel variables, so
    structural zeros stay Python zeros and emit nothing). kyy = ∂²ρ/∂y² = (Σ⁻¹Σ̇Σ⁻¹)yy."""
    wx = [0.0, ixx]
    wy = [_stored((iyy - ixy * ixy / ixx) * ey), ixy]
    wy2 = pmul(wy, wy)
    h1 = pscale(-1.0, wy)
    h2 = padd(wy2, [-iyy])
    h3 = padd(pscale(-1.0, pmul(wy2, wy)), pscale(3.0 * iyy, wy))
    h4 = padd(pmul(wy2, wy2), pscale(-6.0 * iyy, wy2), [3.0 * iyy * iyy])
    xpoly = [m, 1.0]
    dx = [_stored(m - px), 1.0]
    dy = _stored(y - py)
    r2 = padd(pmul(dx, dx), [dy * dy])
    rho = padd(pscale(0.5 * sxx, pmul(wx, wx)), pscale(sxy, pmul(wx, wy)), pscale(0.5 * syy, wy2),
               [-0.5 * tr], pscale(vx, wx), pscale(vy, wy))
    ux = padd(pscale(sxx, wx), pscale(sxy, wy), [vx])  # μ̇ + Σ̇w
    uy = padd(pscale(sxy, wx), pscale(syy, wy), [vy])
    ry = padd(pscale(ixy, ux), pscale(iyy, uy))  # ∂ρ/∂y
    c3 = h * h * h / 24.0
    c5 = h * h * h * h * h / 1920.0
    # s, ∂_y s, ..., ∂_y⁴ s for s = 1, x, y, ‖q − p‖², ‖q − p‖²ρ; only the non-zero terms are written
    mass = pdot(padd([h], pscale(c3, h2), pscale(c5, h4)), moments)
    fx = pdot(padd(pscale(h, xpoly), pscale(c3, pmul(xpoly, h2)), pscale(c5, pmul(xpoly, h4))), moments)
    fy = y * mass + pdot(padd(pscale(2.0 * c3, h1), pscale(4.0 * c5, h3)), moments)
    coverage = pdot(padd(pscale(h, r2), pscale(c3, padd(pmul(r2, h2), pscale(4.0 * dy, h1), [2.0])),
                         pscale(c5, padd(pmul(r2, h4), pscale(8.0 * dy, h3), pscale(12.0, h2)))), moments)
    s0 = pmul(r2, rho)
    s1 = padd(pmul(r2, ry), pscale(2.0 * dy, rho))
    s2 = padd(pscale(2.0, rho), pscale(kyy, r2), pscale(4.0 * dy, ry))
    s3 = padd(pscale(6.0, ry), [6.0 * dy * kyy])
    term3 = padd(pmul(s0, h2), pscale(2.0, pmul(s1, h1)), s2)
    term5 = padd(pmul(s0, h4), pscale(4.0, pmul(s1, h3)), pscale(6.0, pmul(s2, h2)), pscale(4.0, pmul(s3, h1)),
                 [12.0 * kyy])
    rate = h * pdot(s0, moments) + c3 * pdot(term3, moments) + c5 * pdot(term5, moments)
    return mass, fx, fy, coverage, rate


def reduction_kernels(real, image: bool = False, obstacles: bool = False) -> dict:
    """Build (once per precision and variant) the reduction kernels; everything that changes is an argument.

    The variant fixes what code is compiled: Gaussian targets (one or a mixture, any number of components) or
    an image (``image``), and with or without obstacle handling (``obstacles``). The default, one Gaussian in
    an empty box, then carries none of the image's or the obstacles' code: less to compile (the first call of
    a process JIT-compiles the kernels even from Taichi's offline cache) and a smaller loop body.
    """
    key = (real, bool(image), bool(obstacles))
    if key in _KERNELS:
        return _KERNELS[key]
    IMAGE_CODE, OBSTACLE_CODE = bool(image), bool(obstacles)
    # CPU threads take one block of rows at a time (see subpixel_integrals); a GPU keeps Taichi's default. The loops
    # over the n cells (rival lists, combining the blocks) are parallel (one thread per cell on a GPU) or serial, by
    # kernel variant (see make_integrals and choice.reduction_variant).
    BLOCK_DIM = 1 if backend.current().arch == "cpu" else None
    # the midpoint rule's row recurrence (docs/model.md §2.1, "On a GPU") restarts from exp() every RESTART pixels:
    # CHUNK on the CPU, where exp() is correctly rounded; GPU_CHUNK on a GPU, whose exp() may be off by 3 + 2|x| ulp
    # (SPIR-V's bound; lavapipe's f32 exp() measured up to 32 ulp at x ∈ [−40, −20], biased by +1e-7 to +5e-7
    # relative), which the recurrence would carry over CHUNK pixels (the midpoint sums measured 3.5e-5 low in f32)
    RESTART = CHUNK if backend.current().arch == "cpu" else GPU_CHUNK
    t = kernel_types(real)
    ti, ivec, rvec, big, tiny, dist2, bucket_span = t.ti, t.ivec, t.rvec, t.big, t.tiny, t.dist2, t.bucket_span
    column_range = t.column_range
    exp = t.exp  # Taichi's exp(), or in f64 on Vulkan kernel_types' exp64
    # how much nearer than p_c (relative, in squared distance) a bucket must lie wholly to be skipped by the
    # annulus search (annulus_columns): above the rounding of the buckets' corners and of the distances
    annulus_margin = 1e-9 if real == ti.f64 else 1e-4
    erfcx_pieces = _erfcx_table(ti, real)

    @ti.func
    def flush_run(sums: ti.template(), stamps: ti.template(), count: ti.template(), rows: ti.template(),
                  slot: ti.i32, lab: ti.i32, b: ti.i32, stamp: ti.i32, run_len: ti.i32, s0: real, s1: real, s2: real,
                  s3: real, s4: real):
        """Add a run's five sums into partial-sum slot ``slot`` and count its pixels, the run and its block.
        (The cells' radii come from the labelling: see ``note_radius`` and ``cell_radii``.)"""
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

    @ti.func
    def flush_cell_run(sums: ti.template(), stamps: ti.template(), count: ti.template(), rows: ti.template(),
                       slot: ti.i32, lab: ti.i32, b: ti.i32, stamp: ti.i32, first: ti.i32, end: ti.i32,
                       acc: ti.template()):
        """The run of pixels [first, end) of one row labelled ``lab``: its sums and bookkeeping, as
        :func:`flush_run`."""
        flush_run(sums, stamps, count, rows, slot, lab, b, stamp, end - first, acc[0], acc[1], acc[2], acc[3], acc[4])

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

    @ti.func
    def reduce_blocks_body(labels: ti.template(), pos: ti.template(), g: ti.template(), sums: ti.template(), stamps: ti.template(), count: ti.template(), rows: ti.template(),
                      neighbour2: ti.template(), stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                      nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real, ofree: ti.template(), obstacles: ti.i32,
                      serial: ti.template()):
        """Fused per-cell sums of φ_d, qφ_d, ‖q−p_i‖²φ_d, ‖q−p_i‖²∂φ_d/∂t (docs/model.md §2; eqs. 4.7, 4.8, 4.33,
        4.34–4.35) by the midpoint rule. With obstacles each pixel's terms are weighted by its free fraction
        ``ofree`` (docs/model.md §8).

        Along a row the exponent of φ_d is quadratic in x, so φ at consecutive pixels follows the
        exact recurrence φ_{k+1} = φ_k r_k, r_{k+1} = r_k e^{−(Σ⁻¹)xx h²}; it is restarted from a fresh
        exp() every CHUNK pixels, which bounds the rounding drift to ~CHUNK ulps, and at every pixel
        where φ is below ``tiny`` (so an underflowed start cannot zero a chunk of a narrow target).
        """
        nblocks = (ny + rows_per_block - 1) // rows_per_block
        o = COMPONENTS  # one Gaussian: the recurrence below; a mixture or an image: target_point per pixel
        single = ti.cast(g[0], ti.i32) == 1
        mx, my, ixx, ixy, iyy, coef = g[o + 0], g[o + 1], g[o + 2], g[o + 3], g[o + 4], g[o + 5]
        vx, vy, sxx, sxy, syy, tr = g[o + 6], g[o + 7], g[o + 8], g[o + 9], g[o + 10], g[o + 11]
        area = h * h
        ratio_step = exp(-ixx * h * h)
        # CPU threads take one block at a time (see subpixel_integrals); ``serial``: all in the launching thread
        ti.loop_config(block_dim=BLOCK_DIM, serialize=serial)
        for b in range(nblocks):
            for j in range(b * rows_per_block, ti.min((b + 1) * rows_per_block, ny)):
                row = j * nx
                y = y0 + (j + 0.5) * h
                ey = y - my
                lab = labels[row]
                px, py = pos[2 * lab], pos[2 * lab + 1]
                s0, s1, s3, s4 = real(0.0), real(0.0), real(0.0), real(0.0)
                run_len = 0
                seen_a, seen_c = -1, -1  # last neighbour pair recorded, to skip repeated atomics
                phi = real(0.0)
                phit = real(0.0)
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
                    if not single:
                        phi, phit = target_point(g, x, y)
                        phi *= area
                        chunk_left = 1
                    elif chunk_left == 0 or phi < tiny:  # tiny: restart at every pixel in the far tail,
                        chunk_left = RESTART           # where φ may underflow and the ratio overflow
                        e0 = ex * (ixx * ex + 2.0 * ixy * ey) + iyy * ey * ey
                        phi = coef * area * exp(-0.5 * e0)  # eq. 4.7, times the pixel area
                        # exponent difference to the next pixel: −ixx ex h − ½ ixx h² − ixy ey h
                        ratio = exp(-ixx * ex * h - 0.5 * ixx * h * h - ixy * ey * h)
                    else:
                        phi *= ratio
                        ratio *= ratio_step
                    chunk_left -= 1
                    c = labels[row + i]
                    if c != lab:
                        flush_run(sums, stamps, count, rows, b * n + lab, lab, b, stamp, run_len, s0, s1, s0 * y, s3,
                                  s4)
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
                    free = real(1.0)
                    if ti.static(OBSTACLE_CODE):
                        free = ofree[row + i]
                    pf = phi * free
                    w = pf * r2
                    s0 += pf
                    s1 += pf * x
                    s3 += w
                    if single:
                        s4 += w * rate
                    else:
                        s4 += r2 * phit * area * free
                    run_len += 1
                flush_run(sums, stamps, count, rows, b * n + lab, lab, b, stamp, run_len, s0, s1, s0 * y, s3, s4)

    @ti.func
    def add_slot(sums: ti.template(), stamps: ti.template(), slot: ti.i32, stamp: ti.i32, v: ti.template()):
        """Add the 5 sums ``v`` into partial-sum slot ``slot`` (the first write of a call overwrites)."""
        base = 5 * slot
        if stamps[slot] != stamp:
            stamps[slot] = stamp
            for q in ti.static(range(5)):
                sums[base + q] = v[q]
        else:
            for q in ti.static(range(5)):
                sums[base + q] += v[q]

    @ti.func
    def relative_rate(g: ti.template(), o: ti.i32, wx: real, wy: real) -> real:
        """ρ = (∂φ/∂t)/φ = wᵀμ̇ + ½(wᵀΣ̇w − tr(Σ⁻¹Σ̇)) of the Gaussian block at offset o, w = Σ⁻¹(q − μ)
        (eqs. 4.34–4.35)."""
        return wx * g[o + 6] + wy * g[o + 7] + 0.5 * (g[o + 8] * wx * wx + 2.0 * g[o + 9] * wx * wy
                                                     + g[o + 10] * wy * wy - g[o + 11])

    @ti.func
    def region_integrals(g: ti.template(), o: ti.i32, phi: real, area: real, cx: real, cy: real, jxx: real, jxy: real,
                         jyy: real, k30: real, k21: real, k12: real, k03: real, px: real, py: real):
        """∫_P g ≈ A g(c) + ½ tr(∇²g(c) J) + ⅙ ∇³g(c)·K (docs/model.md §2.1) for the five integrands of one
        cell, g = φ_d, xφ_d, yφ_d, ‖q − p‖²φ_d (eq. 4.8) and ‖q − p‖² ∂φ_d/∂t (eq. 4.33), over a region P of
        area A, centroid c, central second moment J and central third moments K = (k30, k21, k12, k03)
        (k_ab = ∫(x − c_x)^a (y − c_y)^b); ``phi`` = φ_d(c) (eq. 4.7), p = (px, py).

        With g = sφ: tr(∇²g J) = s tr(∇²φ J) + 2∇sᵀJ∇φ + φ tr(∇²s J), where ∇φ = −φw,
        ∇²φ = φ(wwᵀ − Σ⁻¹), w = Σ⁻¹(c − μ_d), and ∂φ_d/∂t = ρφ with ρ = wᵀμ̇ + ½(wᵀΣ̇w − tr Σ⁻¹Σ̇)
        (eqs. 4.34–4.35), ∇ρ = Σ⁻¹(μ̇ + Σ̇w), ∇²ρ = Σ⁻¹Σ̇Σ⁻¹. The third-order term (zero for a centrally
        symmetric region such as a whole pixel) uses ∂³φ = φ(−w⊗w⊗w + 3 sym(Σ⁻¹⊗w)) and is kept for the
        first four integrands, where it is what a cut pixel in the target's tail contributes most: with
        A₃ = ∇³φ·K and B = (∇²φ·K)_m, ∇³(sφ)·K is A₃ for s = 1, c_m A₃ + 3B_m for s = x_m, and
        ‖d‖²A₃ + 6 d·B − 6φ Σ_k w_k(K_xxk + K_yyk) for s = ‖q − p‖², d = c − p.
        """
        ixx, ixy, iyy = g[o + 2], g[o + 3], g[o + 4]
        ex = cx - g[o + 0]
        ey = cy - g[o + 1]
        wx = ixx * ex + ixy * ey
        wy = ixy * ex + iyy * ey
        gx = -phi * wx  # ∇φ
        gy = -phi * wy
        tphi = phi * ((wx * wx - ixx) * jxx + 2.0 * (wx * wy - ixy) * jxy + (wy * wy - iyy) * jyy)
        jgx = jxx * gx + jxy * gy  # J∇φ
        jgy = jxy * gx + jyy * gy
        trj = jxx + jyy
        m = area * phi + 0.5 * tphi
        dx = cx - px
        dy = cy - py
        r2 = dx * dx + dy * dy
        coverage = r2 * m + 2.0 * (dx * jgx + dy * jgy) + phi * trj
        vx, vy, sxx, sxy, syy = g[o + 6], g[o + 7], g[o + 8], g[o + 9], g[o + 10]
        rho = relative_rate(g, o, wx, wy)
        ux = vx + sxx * wx + sxy * wy
        uy = vy + sxy * wx + syy * wy
        rx = ixx * ux + ixy * uy  # ∇ρ
        ry = ixy * ux + iyy * uy
        tk = g[o + 12] * jxx + 2.0 * g[o + 13] * jxy + g[o + 14] * jyy  # tr(Σ⁻¹Σ̇Σ⁻¹ J)
        hess_s = 2.0 * rho * trj + 4.0 * (dx * (jxx * rx + jxy * ry) + dy * (jxy * rx + jyy * ry)) + r2 * tk
        rate = r2 * rho * m + (2.0 * dx * rho + r2 * rx) * jgx + (2.0 * dy * rho + r2 * ry) * jgy + 0.5 * phi * hess_s
        # third order: K contracted with ∇³φ (a3), with ∇²φ along each axis (bx, by), and with Σ⁻¹
        www = k30 * wx * wx * wx + 3.0 * wy * wx * (k21 * wx + k12 * wy) + k03 * wy * wy * wy
        swk = wx * (ixx * k30 + 2.0 * ixy * k21 + iyy * k12) + wy * (ixx * k21 + 2.0 * ixy * k12 + iyy * k03)
        a3 = phi * (3.0 * swk - www) / 6.0
        hxx, hxy, hyy = wx * wx - ixx, wx * wy - ixy, wy * wy - iyy
        bx = phi * (hxx * k30 + 2.0 * hxy * k21 + hyy * k12) / 6.0
        by = phi * (hxx * k21 + 2.0 * hxy * k12 + hyy * k03) / 6.0
        k3 = r2 * a3 + 6.0 * (dx * bx + dy * by) - phi * (wx * (k30 + k12) + wy * (k21 + k03))
        return ti.Vector([m + a3, cx * (m + a3) + jgx + 3.0 * bx, cy * (m + a3) + jgy + 3.0 * by, coverage + k3,
                          rate], dt=real)

    @ti.func
    def gaussian_at(g: ti.template(), o: ti.i32, x: real, y: real) -> real:
        """φ_d(x, y) (eq. 4.7)."""
        ex = x - g[o + 0]
        ey = y - g[o + 1]
        return g[o + 5] * exp(-0.5 * (ex * (g[o + 2] * ex + 2.0 * g[o + 3] * ey) + g[o + 4] * ey * ey))

    @ti.func
    def polygon_edge(raw: ti.template(), ax: real, ay: real, bx: real, by: real):
        """Add the edge (a → b) of a counter-clockwise polygon to its raw moment sums: 2A, 6A c_x, 6A c_y,
        12∫x², 12∫y², 24∫xy, 20∫x³, 20∫y³, 60∫x²y, 60∫xy² (shoelace forms, coordinates relative to the
        pixel centre)."""
        cr = ax * by - bx * ay
        ax2, bx2, ay2, by2 = ax * ax, bx * bx, ay * ay, by * by
        return raw + cr * ti.Vector([1.0, ax + bx, ay + by, ax2 + ax * bx + bx2, ay2 + ay * by + by2,
                                     ax * by + 2.0 * ax * ay + 2.0 * bx * by + bx * ay,
                                     (ax + bx) * (ax2 + bx2), (ay + by) * (ay2 + by2),
                                     ax2 * (3.0 * ay + by) + 2.0 * ax * bx * (ay + by) + bx2 * (ay + 3.0 * by),
                                     ay2 * (3.0 * ax + bx) + 2.0 * ay * by * (ax + bx) + by2 * (ax + 3.0 * bx)],
                                    dt=real)

    @ti.func
    def square_raw(h: real):
        """The raw moment sums of :func:`polygon_edge` for the whole pixel [−h/2, h/2]²: 2A = 2h²,
        12∫x² = 12∫y² = h⁴, the odd moments and ∫xy zero."""
        h2 = h * h
        return ti.Vector([2.0 * h2, 0.0, 0.0, h2 * h2, h2 * h2, 0.0, 0.0, 0.0, 0.0, 0.0], dt=real)

    @ti.func
    def mixture_jet(g: ti.template(), x: real, y: real, h: real):
        """The Taylor data of a mixture target at (x, y), summed over its components (docs/model.md §8):
        φ, ∂x, ∂y, ∂xx, ∂xy, ∂yy, ∂xxx, ∂xxy, ∂xyy, ∂yyy of φ_d (eq. 8.1), then ψ = ∂φ_d/∂t, ∂x, ∂y, ∂xx, ∂xy, ∂yy,
        the largest h²(|w|² + tr A) over the components, how far the target varies across the pixel
        (:data:`JET_SPREAD_MAX`), and ψ's ∂xxx, ∂xxy, ∂xyy, ∂yyy. Per component, with A = Σ⁻¹ and w = A(q − μ): ∂_i φ = −w_i φ,
        ∂_ij φ = (w_i w_j − A_ij) φ, ∂_ijk φ = (−w_i w_j w_k + A_ij w_k + A_ik w_j + A_jk w_i) φ, and ψ = ρφ with
        ρ as in :func:`region_integrals` (∇ρ = A(μ̇ + Σ̇w), ∇²ρ = AΣ̇A)."""
        jet = ti.Vector([0.0] * 21, dt=real)
        for c in range(ti.cast(g[0], ti.i32)):
            o = COMPONENTS + TARGET_PARAMETERS * c
            f = gaussian_at(g, o, x, y)
            axx, axy, ayy = g[o + 2], g[o + 3], g[o + 4]
            ex = x - g[o + 0]
            ey = y - g[o + 1]
            wx = axx * ex + axy * ey
            wy = axy * ex + ayy * ey
            hxx, hxy, hyy = wx * wx - axx, wx * wy - axy, wy * wy - ayy
            vx, vy, sxx, sxy, syy = g[o + 6], g[o + 7], g[o + 8], g[o + 9], g[o + 10]
            rho = relative_rate(g, o, wx, wy)
            ux = vx + sxx * wx + sxy * wy
            uy = vy + sxy * wx + syy * wy
            rx = axx * ux + axy * uy
            ry = axy * ux + ayy * uy
            kxx, kxy, kyy = g[o + 12], g[o + 13], g[o + 14]  # K = ∇²ρ
            # ∂³φ/φ, and the third derivatives of ψ = ρφ (ρ is quadratic, ∂³ρ = 0):
            # ψ_ijk = Σ_cyc K_ij φ_k + Σ_cyc ρ_i φ_jk + ρ φ_ijk
            pxxx = -wx * wx * wx + 3.0 * axx * wx
            pxxy = -wx * wx * wy + axx * wy + 2.0 * axy * wx
            pxyy = -wx * wy * wy + ayy * wx + 2.0 * axy * wy
            pyyy = -wy * wy * wy + 3.0 * ayy * wy
            jet += f * ti.Vector([1.0, -wx, -wy, hxx, hxy, hyy, pxxx, pxxy, pxyy, pyyy,
                                  rho, rx - rho * wx, ry - rho * wy,
                                  kxx - 2.0 * rx * wx + rho * hxx,
                                  kxy - rx * wy - ry * wx + rho * hxy,
                                  kyy - 2.0 * ry * wy + rho * hyy, 0.0,
                                  -3.0 * kxx * wx + 3.0 * rx * hxx + rho * pxxx,
                                  -(kxx * wy + 2.0 * kxy * wx) + ry * hxx + 2.0 * rx * hxy + rho * pxxy,
                                  -(kyy * wx + 2.0 * kxy * wy) + rx * hyy + 2.0 * ry * hxy + rho * pxyy,
                                  -3.0 * kyy * wy + 3.0 * ry * hyy + rho * pyyy], dt=real)
            jet[16] = ti.max(jet[16], h * h * (wx * wx + wy * wy + axx + ayy))
        return jet

    @ti.func
    def jet_polygon(jet: ti.template(), raw: ti.template(), x: real, y: real, px: real, py: real):
        """The five integrals over a polygon of raw moment sums ``raw`` (:func:`polygon_edge`, about the pixel
        centre (x, y)) from the target's Taylor data at the centre (:func:`mixture_jet`): each integrand
        expanded to third order in u = q − (x, y) and integrated against the polygon's moments M_ab = ∫ u_x^a u_y^b (eq. 8.2,
        docs/model.md §2.1, §8). Used for the cut pixels of a Gaussian or a mixture target: one evaluation of the
        components per pixel, shared by its polygons."""
        return jet_assemble(jet_base(jet, raw), x, y, px, py)

    @ti.func
    def jet_base(jet: ti.template(), raw: ti.template()):
        """The part of :func:`jet_polygon` that is linear in the polygon's raw moments and does not depend on
        the agent: ∫φ, ∫u φ (two), ∫‖u‖² φ and the same four of ∂φ/∂t, from the jet's expansion (eq. 8.2). Linear:
        the sums of two polygons that partition the pixel add up to the square's."""
        m00, m10, m01 = 0.5 * raw[0], raw[1] / 6.0, raw[2] / 6.0
        m20, m02, m11 = raw[3] / 12.0, raw[4] / 12.0, raw[5] / 24.0
        m30, m03, m21, m12 = raw[6] / 20.0, raw[7] / 20.0, raw[8] / 60.0, raw[9] / 60.0
        c00, c10, c01 = jet[0], jet[1], jet[2]
        c20, c11, c02 = 0.5 * jet[3], jet[4], 0.5 * jet[5]
        c30, c21, c12, c03 = jet[6] / 6.0, 0.5 * jet[7], 0.5 * jet[8], jet[9] / 6.0
        i0 = (c00 * m00 + c10 * m10 + c01 * m01 + c20 * m20 + c11 * m11 + c02 * m02 + c30 * m30 + c21 * m21
              + c12 * m12 + c03 * m03)
        ix = c00 * m10 + c10 * m20 + c01 * m11 + c20 * m30 + c11 * m21 + c02 * m12
        iy = c00 * m01 + c10 * m11 + c01 * m02 + c20 * m21 + c11 * m12 + c02 * m03
        iq = c00 * (m20 + m02) + c10 * (m30 + m12) + c01 * (m21 + m03)
        e00, e10, e01 = jet[10], jet[11], jet[12]
        e20, e11, e02 = 0.5 * jet[13], jet[14], 0.5 * jet[15]
        j0 = (e00 * m00 + e10 * m10 + e01 * m01 + e20 * m20 + e11 * m11 + e02 * m02 + jet[17] / 6.0 * m30
              + 0.5 * jet[18] * m21 + 0.5 * jet[19] * m12 + jet[20] / 6.0 * m03)
        jx = e00 * m10 + e10 * m20 + e01 * m11 + e20 * m30 + e11 * m21 + e02 * m12
        jy = e00 * m01 + e10 * m11 + e01 * m02 + e20 * m21 + e11 * m12 + e02 * m03
        jq = e00 * (m20 + m02) + e10 * (m30 + m12) + e01 * (m21 + m03)
        return ti.Vector([i0, ix, iy, iq, j0, jx, jy, jq], dt=real)

    @ti.func
    def jet_assemble(base: ti.template(), x: real, y: real, px: real, py: real):
        """The five integrals of :func:`jet_polygon` for the agent at (px, py) from :func:`jet_base`: with
        d = (x, y) − p and q = (x, y) + u, ∫qφ = (x, y)∫φ + ∫uφ and ‖q − p‖² = ‖d‖² + 2d·u + ‖u‖²."""
        dx = x - px
        dy = y - py
        d2 = dx * dx + dy * dy
        return ti.Vector([base[0], x * base[0] + base[1], y * base[0] + base[2],
                          d2 * base[0] + 2.0 * (dx * base[1] + dy * base[2]) + base[3],
                          d2 * base[4] + 2.0 * (dx * base[5] + dy * base[6]) + base[7]], dt=real)

    @ti.func
    def add_polygon(g: ti.template(), pos: ti.template(), sums: ti.template(), stamps: ti.template(),
                    rows: ti.template(), stamp: ti.i32, b: ti.i32, n: ti.i32, a: ti.i32, x: real, y: real,
                    raw: ti.template(), jet: ti.template()):
        """Integrate over the polygon with raw moment sums ``raw`` (pixel centre (x, y)) for agent a: its
        area A, centroid c and central second moment J give A g(c) + ½ tr(∇²g(c) J) for an image, and for
        Gaussians ``jet`` (the target's Taylor data at the pixel centre, :func:`mixture_jet`) is integrated
        against its raw moments (:func:`jet_polygon`); into block b's slot."""
        a2 = raw[0]
        if a2 > 0.0:
            vals = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
            if ti.static(IMAGE_CODE):
                vals = centroid_polygon(g, raw, x, y, pos[2 * a], pos[2 * a + 1])
            elif jet[16] <= JET_SPREAD_MAX:  # Gaussians: the pixel's shared Taylor data (eq. 8.2)
                vals = jet_polygon(jet, raw, x, y, pos[2 * a], pos[2 * a + 1])
            else:
                vals = centroid_polygon(g, raw, x, y, pos[2 * a], pos[2 * a + 1])
            add_values(sums, stamps, rows, stamp, b, n, a, vals)

    @ti.func
    def add_values(sums: ti.template(), stamps: ti.template(), rows: ti.template(), stamp: ti.i32, b: ti.i32,
                   n: ti.i32, a: ti.i32, vals: ti.template()):
        """Add a piece's five integrals ``vals`` into block b's slot for agent a, and b into a's block range."""
        add_slot(sums, stamps, b * n + a, stamp, vals)
        # the block range only narrows, so a plain read that already covers b stays true; the
        # atomics are needed only for a cell that has no labelled pixel in this block (a sliver)
        if rows[2 * a] > b:
            ti.atomic_min(rows[2 * a], b)
        if rows[2 * a + 1] < b:
            ti.atomic_max(rows[2 * a + 1], b)

    @ti.func
    def centroid_polygon(g: ti.template(), raw: ti.template(), x: real, y: real, px: real, py: real):
        """The five integrals over the polygon with raw moment sums ``raw`` (about the pixel centre (x, y)),
        expanded about its centroid from its area, central second and third moments (:func:`target_region`,
        docs/model.md §2.1)."""
        a2 = raw[0]
        area = 0.5 * a2
        ccx = raw[1] / (3.0 * a2)
        ccy = raw[2] / (3.0 * a2)
        jxx = raw[3] / 12.0 - area * ccx * ccx
        jyy = raw[4] / 12.0 - area * ccy * ccy
        jxy = raw[5] / 24.0 - area * ccx * ccy
        # central third moments from the raw ones (∫x², ∫xy, ∫y² from the sums above)
        ixx_, iyy_, ixy_ = raw[3] / 12.0, raw[4] / 12.0, raw[5] / 24.0
        k30 = raw[6] / 20.0 - 3.0 * ccx * ixx_ + 2.0 * area * ccx * ccx * ccx
        k03 = raw[7] / 20.0 - 3.0 * ccy * iyy_ + 2.0 * area * ccy * ccy * ccy
        k21 = raw[8] / 60.0 - 2.0 * ccx * ixy_ - ccy * ixx_ + 2.0 * area * ccx * ccx * ccy
        k12 = raw[9] / 60.0 - 2.0 * ccy * ixy_ - ccx * iyy_ + 2.0 * area * ccx * ccy * ccy
        return target_region(g, area, x + ccx, y + ccy, jxx, jxy, jyy, k30, k21, k12, k03, px, py)

    @ti.func
    def reaches_square(pos: ti.template(), a: ti.i32, c: ti.i32, da: real, dc: real, h: real) -> ti.i32:
        """Whether the half-plane {‖q − p_a‖ ≤ ‖q − p_c‖} holds a corner of the pixel of side h whose centre
        is at squared distances da from p_a and dc from p_c: a half-plane that holds no corner misses the
        whole square. f(q) = ‖q − p_a‖² − ‖q − p_c‖² is linear, f(q) = f(centre) + 2(q − centre)·(p_c − p_a),
        so its least corner value is da − dc − h(|Δx| + |Δy|), Δ = p_c − p_a. The slack (1e-9 h², plus the
        rounding of da and dc) only ever admits more candidates."""
        ddx = ti.abs(pos[2 * c] - pos[2 * a])
        ddy = ti.abs(pos[2 * c + 1] - pos[2 * a + 1])
        return da - dc - h * (ddx + ddy) <= 1e-9 * h * h + 1e-15 * (da + dc)

    @ti.func
    def has_rival(pos: ti.template(), lids: ti.template(), rivals: ti.template(),
                  bstart: ti.template(), bids: ti.template(), c: ti.i32, guess: ti.i32, x: real, y: real, h: real,
                  nbx: ti.i32, nby: ti.i32, bx0: real, by0: real, bside: real, exact: ti.i32) -> ti.i32:
        """Whether a cell other than V_c may meet the pixel of centre (x, y): some agent b within
        ‖centre − p_c‖ + √2 h whose half-plane {‖q − p_b‖ ≤ ‖q − p_c‖} holds a corner (the candidate test
        of :func:`cut_pixel`, stopping at the first such agent), among c's rivals (:func:`rival_lists_body`)
        or, for a cell with more than RIVALS_MAX of them, the agents of the buckets that meet the annulus of
        candidates around the pixel (:func:`annulus_columns`).
        False proves the pixel lies in V_c.
        ``guess`` (a neighbouring pixel's label other than c, or −1) is tried first: a pixel next to
        another label is usually cut, and then one test settles it (a "true" only sends the pixel to
        :func:`cut_pixel`, which finds its candidates itself)."""
        found = 0
        if guess >= 0 and guess != c:
            found = reaches_square(pos, guess, c, dist2(pos, guess, x, y), dist2(pos, c, x, y), h)
        if found == 0:
            # (first_only never counts an overflow: bids stands in for the counter it never writes)
            nc = candidates(pos, lids, rivals, bstart, bids, bids, c, x, y, h, nbx, nby, bx0, by0, bside, exact,
                            True)[0]
            found = nc > 1
        return found

    @ti.func
    def candidates(pos: ti.template(), lids: ti.template(), rivals: ti.template(), bstart: ti.template(),
                   bids: ti.template(), overflow: ti.template(), c: ti.i32, x: real, y: real, h: real, nbx: ti.i32,
                   nby: ti.i32, bx0: real, by0: real, bside: real, exact: ti.i32, first_only: ti.template()):
        """The candidate agents of the pixel of centre (x, y) labelled c (see :func:`cut_pixel`): (nc, cand), c
        first, then every agent b within ‖centre − p_c‖ + √2 h whose half-plane {‖q − p_b‖ ≤ ‖q − p_c‖} holds
        a corner, in the order scanned, from c's rival list (:func:`rival_lists_body`) or, for a cell with
        more than RIVALS_MAX rivals, the buckets that meet the annulus of :func:`annulus_columns`. Beyond
        CANDIDATES, each one more is counted in ``overflow[0]``. ``exact``: the labels come from the row sweep
        (see :func:`annulus_columns`). ``first_only``: stop at the first other agent (:func:`has_rival`)."""
        cand = ti.Vector([0] * CANDIDATES, dt=ti.i32)
        cand[0] = c
        nc = 1
        dc = dist2(pos, c, x, y)
        radius = ti.sqrt(dc) + 1.4142135623730951 * h * (1.0 + 1e-6)
        r2max = radius * radius
        if rivals[c] <= RIVALS_MAX:  # c's rival list
            for s in range(c * RIVALS_MAX, c * RIVALS_MAX + rivals[c]):
                a = lids[s]
                da = dist2(pos, a, x, y)
                if da <= r2max and reaches_square(pos, a, c, da, dc, h):
                    nc = add_candidate(cand, nc, a, overflow, first_only)
                if ti.static(first_only):
                    if nc > 1:
                        break
        else:  # the buckets that meet the annulus around the pixel (see annulus_columns)
            qj0, qj1 = annulus_rows(x, y, r2max, nbx, nby, bx0, by0, bside)
            for bj in range(qj0, qj1 + 1):
                s, s_end, s_skip, s_resume = annulus_slots(bstart, x, y, bj, r2max, dc, exact, nbx, bx0, by0,
                                                           bside)
                while s < s_end:
                    if s == s_skip:
                        s = s_resume  # buckets wholly nearer than p_c: empty
                    if s < s_end:
                        a = bids[s]
                        da = dist2(pos, a, x, y)
                        if a != c and da <= r2max and reaches_square(pos, a, c, da, dc, h):
                            nc = add_candidate(cand, nc, a, overflow, first_only)
                        s += 1
                    if ti.static(first_only):
                        if nc > 1:
                            break
                if ti.static(first_only):
                    if nc > 1:
                        break
        return nc, cand

    @ti.func
    def add_candidate(cand: ti.template(), nc: ti.i32, a: ti.i32, overflow: ti.template(),
                      first_only: ti.template()) -> ti.i32:
        """Append agent a to the candidates (or count it in ``overflow[0]`` when they are full); returns the new
        count. (``first_only`` searches stop at nc = 2 and never overflow.)"""
        if nc < CANDIDATES:
            cand[nc] = a
            nc += 1
        elif ti.static(not first_only):
            ti.atomic_add(overflow[0], 1)
        return nc

    @ti.func
    def annulus_slots(bstart: ti.template(), x: real, y: real, bj: ti.i32, r2max: real, dc: real, exact: ti.i32,
                      nbx: ti.i32, bx0: real, by0: real, bside: real):
        """The agents of bucket row bj that :func:`annulus_columns` leaves to test, as slots of the bucket grid
        (the buckets of a row are stored one after another): the run [s, s_end), less [s_skip, s_resume) (−1: no
        gap) for the columns wholly inside the inner disc."""
        i0, i1, e0, e1 = annulus_columns(x, y, bj, r2max, dc, exact, nbx, bx0, by0, bside)
        row = bj * nbx
        s, s_end, s_skip, s_resume = 0, 0, -1, -1
        if i0 <= i1:  # (i0 may lie past the grid's last column)
            s, s_end = bstart[row + i0], bstart[row + i1 + 1]
        if e0 >= 0:
            s_skip, s_resume = bstart[row + e0], bstart[row + e1 + 1]
        return s, s_end, s_skip, s_resume

    @ti.func
    def annulus_rows(x: real, y: real, r2max: real, nbx: ti.i32, nby: ti.i32, bx0: real, by0: real, bside: real):
        """The bucket rows [j0, j1] that the disc of squared radius ``r2max`` about (x, y) meets within the bucket
        grid's columns: for a pixel beside the grid (outside the agents' bounding box in x, at gx from it) only the
        rows within √(r2max − gx²) of y (j1 < j0: none)."""
        gx = ti.max(0.0, ti.max(bx0 - x, x - (bx0 + nbx * bside)))
        j0, j1 = bucket_span(y, ti.sqrt(ti.max(r2max - gx * gx, 0.0)), by0, bside, nby)
        if gx * gx > r2max:
            j1 = j0 - 1
        return j0, j1

    @ti.func
    def annulus_columns(x: real, y: real, bj: ti.i32, r2max: real, dc: real, exact: ti.i32, nbx: ti.i32,
                        bx0: real, by0: real, bside: real):
        """The bucket columns [i0, i1] of bucket row bj that meet the disc of squared radius ``r2max`` about
        the pixel centre q = (x, y), and the stretch [e0, e1] of them (e0 = −1: none) that lies wholly inside
        the disc of squared radius dc(1 − m), dc being the squared distance from q to its nearest agent p_c and
        m = ``annulus_margin`` (10⁻⁹ in f64, 10⁻⁴ in f32, above the rounding of the corners and distances): no
        agent lies there, so only the buckets that meet the annulus of candidates
        ‖q − p_c‖ ≤ ‖q − p_b‖ ≤ ‖q − p_c‖ + √2 h are read. For a pixel far from its agent (the boundary of a
        large outer cell) the annulus is a thin ring and its buckets a small part of the disc's (10⁴ agents of a
        scale run at 4096²: 167 buckets per test on the disc). It relies on p_c being the agent nearest q, which
        the row sweep guarantees (``exact`` = 1: its labels follow the distances' float comparison); after JFA
        (whose repair stops after REPAIR_ROUNDS) the whole disc is read, so that a pixel's true nearest agent is
        a candidate even where its label is wrong."""
        ylo = by0 + bj * bside
        yhi = ylo + bside
        gy = ti.max(0.0, ti.max(ylo - y, y - yhi))  # nearest and farthest y-distance from q to the row
        fy = ti.max(ti.abs(y - ylo), ti.abs(y - yhi))
        half = ti.sqrt(ti.max(r2max - gy * gy, 0.0))
        # the columns that meet the chord, unclamped first: a chord beside the bucket grid (a pixel outside the
        # agents' bounding box) meets no bucket, where clamped indices would read the edge column
        i0, i1 = column_range(x - half, x + half, bx0, bside, nbx)
        if gy * gy > r2max:
            i1 = i0 - 1
        e0, e1 = -1, -2
        rin2 = dc * (1.0 - annulus_margin)
        if exact == 1 and fy * fy < rin2:
            w = ti.sqrt(rin2 - fy * fy)  # columns within [x − w, x + w] lie wholly in the inner disc
            lo_w = ti.ceil((x - w - bx0) / bside)
            hi_w = ti.floor((x + w - bx0) / bside) - 1.0
            a = ti.max(ti.cast(ti.min(ti.max(lo_w, -1.0), ti.cast(nbx, real)), ti.i32), i0)
            b = ti.min(ti.cast(ti.max(ti.min(hi_w, ti.cast(nbx, real)), -1.0), ti.i32), i1)
            if a <= b:
                e0, e1 = a, b
        return i0, i1, e0, e1

    @ti.func
    def clip_polygon(vx: ti.template(), vy: ti.template(), wx: ti.template(), wy: ti.template(), nv: ti.i32,
                     nxv: real, nyv: real, rhs: real) -> ti.i32:
        """Sutherland–Hodgman: clip the convex polygon (vx, vy)[:nv] to the half-plane {nxv·x + nyv·y ≤ rhs}, in
        place (wx, wy are scratch of the same capacity); returns its new vertex count, 0 below three."""
        m = 0
        for v in range(nv):
            w = v + 1
            if w == nv:
                w = 0
            fa = nxv * vx[v] + nyv * vy[v] - rhs
            fb = nxv * vx[w] + nyv * vy[w] - rhs
            if fa <= 0.0 and m < ti.static(vx.n):
                wx[m], wy[m] = vx[v], vy[v]
                m += 1
            if (fa <= 0.0) != (fb <= 0.0) and m < ti.static(vx.n):
                t = fa / (fa - fb)
                wx[m] = vx[v] + t * (vx[w] - vx[v])
                wy[m] = vy[v] + t * (vy[w] - vy[v])
                m += 1
        for v in range(m):
            vx[v], vy[v] = wx[v], wy[v]
        if m < 3:
            m = 0
        return m

    @ti.func
    def obstacle_raw(olists: ti.template(), ostart: ti.template(), overt: ti.template(), ol: ti.i32,
                     vx: ti.template(), vy: ti.template(), nv: ti.i32, x: real, y: real):
        """The raw moment sums (:func:`polygon_edge`) of the part of a polygon (vertices relative to the pixel
        centre (x, y)) that lies in obstacles (eq. 8.8, docs/model.md §8): the polygon clipped by each convex obstacle
        piece listed for the pixel at ``olists[ol]`` (its count, then the pieces), summed (the pieces are
        disjoint). Sutherland–Hodgman against each counter-clockwise piece edge a → b, keeping the side
        cross(b − a, q − a) ≥ 0."""
        total = ti.Vector([0.0] * RAW_MOMENTS, dt=real)
        for q in range(olists[ol]):
            piece = olists[ol + 1 + q]
            ux = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
            uy = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
            tx = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
            ty = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
            m = nv
            for v in range(nv):
                ux[v], uy[v] = vx[v], vy[v]
            first, last = ostart[piece], ostart[piece + 1]
            for e in range(first, last):
                if m > 0:
                    e1 = e + 1
                    if e1 == last:
                        e1 = first
                    ax = overt[2 * e] - x
                    ay = overt[2 * e + 1] - y
                    ex = overt[2 * e1] - x - ax
                    ey = overt[2 * e1 + 1] - y - ay
                    # inside: cross(e, u − a) ≥ 0, i.e. (ey, −ex)·u ≤ ey·ax − ex·ay
                    m = clip_polygon(ux, uy, tx, ty, m, ey, -ex, ey * ax - ex * ay)
            total += polygon_raw(ux, uy, m)
        return total

    @ti.func
    def polygon_raw(vx: ti.template(), vy: ti.template(), nv: ti.i32):
        """The raw moment sums (:func:`polygon_edge`) of the counter-clockwise polygon (vx, vy)[:nv]."""
        raw = ti.Vector([0.0] * RAW_MOMENTS, dt=real)
        for v in range(nv):
            w = v + 1
            if w == nv:
                w = 0
            raw = polygon_edge(raw, vx[v], vy[v], vx[w], vy[w])
        return raw

    @ti.func
    def add_piece(g: ti.template(), pos: ti.template(), sums: ti.template(), stamps: ti.template(),
                  rows: ti.template(), stamp: ti.i32, b: ti.i32, n: ti.i32, a: ti.i32, x: real, y: real,
                  jet: ti.template(), vx: ti.template(), vy: ti.template(), nv: ti.i32, olists: ti.template(),
                  ostart: ti.template(), overt: ti.template(), ol: ti.i32):
        """:func:`add_polygon` for agent a of the polygon (vx, vy)[:nv] (relative to the pixel centre (x, y)),
        less its part in the obstacles listed for the pixel at ``olists[ol]`` (``ol`` ≥ 0)."""
        raw = polygon_raw(vx, vy, nv)
        if ti.static(OBSTACLE_CODE):
            if ol >= 0:
                raw -= obstacle_raw(olists, ostart, overt, ol, vx, vy, nv, x, y)
        add_polygon(g, pos, sums, stamps, rows, stamp, b, n, a, x, y, raw, jet)

    @ti.func
    def cut_pixel(g: ti.template(), pos: ti.template(), sums: ti.template(), stamps: ti.template(),
                  rows: ti.template(), lids: ti.template(), rivals: ti.template(),
                  bstart: ti.template(), bids: ti.template(), overflow: ti.template(), stamp: ti.i32, b: ti.i32,
                  n: ti.i32, c: ti.i32, x: real, y: real, h: real, nbx: ti.i32, nby: ti.i32, bx0: real, by0: real,
                  bside: real, olists: ti.template(), ostart: ti.template(), overt: ti.template(),
                  ol: ti.i32, exact: ti.i32) -> ti.i32:
        """Integrate the pixel of centre (x, y), nearest agent c, that a cell boundary may cut
        (docs/model.md §2.1). Returns the number of candidates; 1 means the pixel lies wholly in V_c and
        nothing was added (the caller adds it as an uncut pixel), unless obstacles meet the pixel (``ol`` ≥ 0,
        its entry in ``olists``): then every candidate's polygon, the whole square for one candidate, is
        integrated less its part in the obstacles (:func:`obstacle_raw`, docs/model.md §8).

        Candidates: every agent b whose half-plane {‖q − p_b‖ ≤ ‖q − p_c‖} holds a corner of the pixel,
        among c's rivals within ‖centre − p_c‖ + √2 h of the centre (:func:`rival_lists_body`; for a cell with
        more than RIVALS_MAX rivals, the buckets that meet the annulus of :func:`annulus_columns`). Every agent
        whose cell meets the pixel passes both tests: for z in the pixel and in V_b,
        ‖centre − p_b‖ ≤ ‖z − p_b‖ + h/√2 ≤ ‖z − p_c‖ + h/√2 ≤ ‖centre − p_c‖ + √2 h. Each candidate's
        polygon is the pixel clipped by its bisector half-planes with the other candidates (exactly
        coincident agents: the lower index keeps the cell, as in the labels).
        """
        hh = 0.5 * h
        nc, cand = candidates(pos, lids, rivals, bstart, bids, overflow, c, x, y, h, nbx, nby, bx0, by0, bside, exact,
                              False)
        jet = ti.Vector([0.0] * 21, dt=real)
        general = nc > 1 or ol >= 0  # clip every candidate's polygon (below)
        two = False  # one boundary line: both polygons in one streamed pass over the square's edges
        if ti.static(not IMAGE_CODE):
            if general:
                jet = mixture_jet(g, x, y, h)
            two = nc == 2 and ol < 0
        if two:
            general = False
            a, o = cand[0], cand[1]
            ax = pos[2 * a] - x
            ay = pos[2 * a + 1] - y
            ox = pos[2 * o] - x
            oy = pos[2 * o + 1] - y
            nxv = ox - ax
            nyv = oy - ay
            raw_s = ti.Vector([0.0] * RAW_MOMENTS, dt=real)  # the streamed side's raw moments (see below)
            sgn = real(1.0)  # which side is streamed: a's (f ≤ 0) for sgn > 0, o's (f ≥ 0) for sgn < 0
            if nxv == 0.0 and nyv == 0.0:  # coincident agents: the lower index keeps the pixel (the other's
                if a < o:                  # side, streamed, is empty)
                    sgn = -1.0
            else:
                rhs = 0.5 * ((ox * ox + oy * oy) - (ax * ax + ay * ay))
                # one polygon streamed over the square's edges, the other the square's moments minus its
                # (raw moments add over a partition): the side holding at most two corners is streamed, so the
                # subtraction gives a side holding at least two, and its rounding is that of the square's sums
                inside_a = 0
                for k in ti.static(range(4)):
                    if nxv * (hh if (k == 1 or k == 2) else -hh) + nyv * (hh if k >= 2 else -hh) - rhs <= 0.0:
                        inside_a += 1
                if inside_a > 2:  # stream {sgn·f ≤ 0}
                    sgn = -1.0
                fs_x, fs_y, ps_x, ps_y, started = real(0.0), real(0.0), real(0.0), real(0.0), 0
                for k in range(4):  # corners (−,−), (+,−), (+,+), (−,+), counter-clockwise
                    k1 = (k + 1) % 4
                    px_ = hh * (1.0 if (k == 1 or k == 2) else -1.0)
                    py_ = hh * (1.0 if k >= 2 else -1.0)
                    qx_ = hh * (1.0 if (k1 == 1 or k1 == 2) else -1.0)
                    qy_ = hh * (1.0 if k1 >= 2 else -1.0)
                    f0 = sgn * (nxv * px_ + nyv * py_ - rhs)
                    f1 = sgn * (nxv * qx_ + nyv * qy_ - rhs)
                    if f0 <= 0.0:
                        if started == 1:
                            raw_s = polygon_edge(raw_s, ps_x, ps_y, px_, py_)
                        else:
                            fs_x, fs_y, started = px_, py_, 1
                        ps_x, ps_y = px_, py_
                    if (f0 < 0.0 and f1 > 0.0) or (f0 > 0.0 and f1 < 0.0):
                        t = f0 / (f0 - f1)
                        cx_ = px_ + t * (qx_ - px_)
                        cy_ = py_ + t * (qy_ - py_)
                        if started == 1:
                            raw_s = polygon_edge(raw_s, ps_x, ps_y, cx_, cy_)
                        else:
                            fs_x, fs_y, started = cx_, cy_, 1
                        ps_x, ps_y = cx_, cy_
                if started == 1:
                    raw_s = polygon_edge(raw_s, ps_x, ps_y, fs_x, fs_y)
            if jet[16] <= JET_SPREAD_MAX:
                # the pixel's Taylor data (eq. 8.2): the integrals are linear in the raw moments, so the larger
                # side's are the square's less the streamed side's, and only the assembly is per agent
                base_s = jet_base(jet, raw_s)
                base_l = jet_base(jet, square_raw(h)) - base_s
                for side in range(2):  # side 0: a, 1: o; one call site
                    agent = a if side == 0 else o
                    base = base_l
                    if (side == 0) == (sgn > 0.0):  # this agent's side is the streamed one
                        base = base_s
                    if (side == 0) != (sgn > 0.0) or raw_s[0] > 0.0:
                        add_values(sums, stamps, rows, stamp, b, n, agent,
                                   jet_assemble(base, x, y, pos[2 * agent], pos[2 * agent + 1]))
            else:  # far in the target's tail: each polygon expanded about its own centroid
                for side in range(2):
                    agent = a if side == 0 else o
                    raw = square_raw(h) - raw_s
                    if (side == 0) == (sgn > 0.0):
                        raw = raw_s
                    add_polygon(g, pos, sums, stamps, rows, stamp, b, n, agent, x, y, raw, jet)
        if general:  # clip each candidate's polygon (an image's also at its texel lines)
            vx = ti.Vector([0.0] * POLYGON_VERTICES, dt=real)
            vy = ti.Vector([0.0] * POLYGON_VERTICES, dt=real)
            wx = ti.Vector([0.0] * POLYGON_VERTICES, dt=real)
            wy = ti.Vector([0.0] * POLYGON_VERTICES, dt=real)
            for k in range(nc):
                a = cand[k]
                ax = pos[2 * a] - x  # local coordinates: origin at the pixel centre
                ay = pos[2 * a + 1] - y
                vx[0], vy[0] = -hh, -hh
                vx[1], vy[1] = hh, -hh
                vx[2], vy[2] = hh, hh
                vx[3], vy[3] = -hh, hh
                nv = 4
                for l in range(nc):
                    o = cand[l]
                    if l != k and nv > 0:
                        ox = pos[2 * o] - x
                        oy = pos[2 * o + 1] - y
                        nxv = ox - ax
                        nyv = oy - ay
                        if nxv == 0.0 and nyv == 0.0:
                            if o < a:
                                nv = 0
                        else:
                            # keep ‖u − a‖ ≤ ‖u − o‖, i.e. (o − a)·u ≤ (‖o‖² − ‖a‖²)/2
                            rhs = 0.5 * ((ox * ox + oy * oy) - (ax * ax + ay * ay))
                            nv = clip_polygon(vx, vy, wx, wy, nv, nxv, nyv, rhs)
                if nv >= 3:
                    if ti.static(not IMAGE_CODE):  # Gaussians: the polygon's moments, less its part in obstacles
                        add_piece(g, pos, sums, stamps, rows, stamp, b, n, a, x, y, jet, vx, vy, nv, olists, ostart,
                                  overt, ol)
                    else:
                        # an image's φ_d is bilinear only between texel-centre lines: the polygon is split at those
                        # that cross the pixel (at most two per axis), each piece integrated on its own (eq. 8.4)
                        lx0, lx1, ncx = texel_lines(x - hh, x + hh, g[IMAGE + 0], g[IMAGE + 2])
                        ly0, ly1, ncy = texel_lines(y - hh, y + hh, g[IMAGE + 1], g[IMAGE + 3])
                        xs = ti.Vector([-hh, lx0 - x, lx1 - x, hh], dt=real)
                        ys = ti.Vector([-hh, ly0 - y, ly1 - y, hh], dt=real)
                        if ncx < 2:
                            xs[ncx + 1] = hh
                        if ncy < 2:
                            ys[ncy + 1] = hh
                        ux = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
                        uy = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
                        tx = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
                        ty = ti.Vector([0.0] * CLIP_VERTICES, dt=real)
                        for q in range(ncy + 1):
                            for r in range(ncx + 1):
                                for v in range(nv):
                                    ux[v], uy[v] = vx[v], vy[v]
                                m = nv
                                if ncx + ncy > 0:
                                    m = clip_polygon(ux, uy, tx, ty, m, 1.0, 0.0, xs[r + 1])
                                    m = clip_polygon(ux, uy, tx, ty, m, -1.0, 0.0, -xs[r])
                                    m = clip_polygon(ux, uy, tx, ty, m, 0.0, 1.0, ys[q + 1])
                                    m = clip_polygon(ux, uy, tx, ty, m, 0.0, -1.0, -ys[q])
                                if m >= 3:
                                    add_piece(g, pos, sums, stamps, rows, stamp, b, n, a, x, y, jet, ux, uy, m, olists,
                                              ostart, overt, ol)
        return nc

    @ti.func
    def erfcx(z: real) -> real:
        """exp(z²) erfc(z) for z ≥ 0, to 1.1e-15 relative, with no exp(): piecewise polynomials by Horner's
        rule (ERFCX_PIECES, ERFCX_ASYMPTOTIC), one division."""
        v = real(0.0)
        if z < 14.0:
            t = 2.0 / (2.0 + z)
            k = ti.min(ti.max(ti.cast(8.0 * t, ti.i32), 1), 7)
            s = 16.0 * t - (2 * k + 1)
            for d in ti.static(range(len(ERFCX_PIECES[0]) - 1, -1, -1)):
                v = v * s + erfcx_pieces[k - 1, d]
            v *= t
        else:
            r = 1.0 / z
            s = 392.0 * r * r - 1.0
            for d in ti.static(range(len(ERFCX_ASYMPTOTIC) - 1, -1, -1)):
                v = v * s + ERFCX_ASYMPTOTIC[d]
            v *= r
        return v

    @ti.func
    def strip_integrals(g: ti.template(), o: ti.i32, xa: real, xb: real, y: real, h: real, px: real, py: real):
        """The five integrals of :func:`region_integrals` over the strip [xa, xb] × [y − h/2, y + h/2] of
        uncut pixels of one row, one cell (docs/model.md §2.1): exact along x, to O(h⁷) across.

        Across the strip, ∫g dy' = h g + (h³/24) g_yy + (h⁵/1920) g_yyyy at height y. Along the row
        φ_d(x, y) = φ_d(m, y) exp(−½(Σ⁻¹)xx u²) with u = x − m, m = μx − ((Σ⁻¹)xy/(Σ⁻¹)xx)(y − μy), and for
        g = sφ each term is φ_d times a polynomial in u: ∂_y^k φ = φ H_k(w_y) (H₁ = −w_y,
        H₂ = w_y² − (Σ⁻¹)yy, H₃, H₄ the next Hermite forms), ∂_y⁴(sφ) = Σ C(4,k) ∂_y^k s ∂_y^(4−k) φ, with
        w = Σ⁻¹(q − μ_d) linear in u. So the strip integral is Σ_k P_k J_k over the incomplete Gaussian
        moments J_k = ∫ u^k φ du (k ≤ 8): J₀ from erfc (via :func:`erfcx`, which keeps the tails exact),
        J₁ = [φ]/(Σ⁻¹)xx and J_k = ((k − 1)J_{k−2} − [u^(k−1) φ])/(Σ⁻¹)xx.
        """
        ixx, ixy, iyy = g[o + 2], g[o + 3], g[o + 4]
        ey = y - g[o + 1]
        m = g[o + 0] - ixy / ixx * ey
        ua = xa - m
        ub = xb - m
        fa = gaussian_at(g, o, xa, y)
        fb = gaussian_at(g, o, xb, y)
        q = ti.sqrt(0.5 * ixx)
        za = ua * q
        zb = ub * q
        ea = fa * erfcx(ti.abs(za))  # φ(xa)·erfcx(|za|) = φ(m)·exp(−za²)·erfcx(|za|)
        eb = fb * erfcx(ti.abs(zb))
        d = eb * 0.0
        if za >= 0.0:
            d = ea - eb
        elif zb <= 0.0:
            d = eb - ea
        else:
            d = 2.0 * gaussian_at(g, o, m, y) - ea - eb
        # the Python lists below are built while the kernel compiles (see padd, pmul)
        moments = incomplete_moments(ti.sqrt(0.5 * 3.141592653589793 / ixx) * d, (fa - fb) / ixx, fa, fb, ua, ub,
                                     ixx, 8)
        vx, vy, sxx, sxy, syy, tr = g[o + 6], g[o + 7], g[o + 8], g[o + 9], g[o + 10], g[o + 11]
        mass, fx, fy, coverage, rate = strip_algebra(moments, m, ey, ixx, ixy, iyy, vx, vy, sxx, sxy, syy, tr,
                                                     g[o + 14], y, h, px, py)
        return ti.Vector([mass, fx, fy, coverage, rate], dt=real)

    @ti.func
    def image_texel(g: ti.template(), frame: ti.i32, i: ti.i32, j: ti.i32) -> real:
        """Texel (i, j) of the frame at offset ``frame``, zero outside the W × H image (the zero padding)."""
        w = ti.cast(g[IMAGE + 4], ti.i32)
        hgt = ti.cast(g[IMAGE + 5], ti.i32)
        v = real(0.0)
        if 0 <= i < w and 0 <= j < hgt:
            v = g[TEXTURE + frame + j * w + i]
        return v

    @ti.func
    def image_frame_jet(g: ti.template(), frame: ti.i32, x: real, y: real):
        """φ, ∂φ/∂x, ∂φ/∂y and ∂²φ/∂x∂y of one image frame at (x, y) (eq. 8.4, docs/model.md §8): bilinear between
        texel centres, so ∂²/∂x² = ∂²/∂y² = 0 inside a texel square; zero outside the region."""
        x0, y0, sx, sy = g[IMAGE + 0], g[IMAGE + 1], g[IMAGE + 2], g[IMAGE + 3]
        u = (x - x0) * sx - 0.5
        v = (y - y0) * sy - 0.5
        fi = ti.floor(u)
        fj = ti.floor(v)
        fx = u - fi
        fy = v - fj
        i = ti.cast(fi, ti.i32)
        j = ti.cast(fj, ti.i32)
        t00 = image_texel(g, frame, i, j)
        t10 = image_texel(g, frame, i + 1, j)
        t01 = image_texel(g, frame, i, j + 1)
        t11 = image_texel(g, frame, i + 1, j + 1)
        out = ti.Vector([0.0, 0.0, 0.0, 0.0], dt=real)
        if x0 <= x <= g[IMAGE + 6] and y0 <= y <= g[IMAGE + 7]:
            out = ti.Vector([(1.0 - fy) * ((1.0 - fx) * t00 + fx * t10) + fy * ((1.0 - fx) * t01 + fx * t11),
                             ((1.0 - fy) * (t10 - t00) + fy * (t11 - t01)) * sx,
                             ((1.0 - fx) * (t01 - t00) + fx * (t11 - t10)) * sy,
                             (t11 - t10 - t01 + t00) * sx * sy], dt=real)
        return out

    @ti.func
    def image_jet(g: ti.template(), x: real, y: real):
        """(φ_d, ∂φ_d/∂t) jets of the image target at (x, y): each [value, ∂x, ∂y, ∂xy], blending frames a
        and b as (1 − s) F_a + s F_b, with ∂φ/∂t = (F_b − F_a)/interval (eq. 8.5, docs/model.md §8)."""
        fa = image_frame_jet(g, ti.cast(g[IMAGE + 8], ti.i32), x, y)
        fb = fa
        if g[IMAGE + 9] != g[IMAGE + 8]:
            fb = image_frame_jet(g, ti.cast(g[IMAGE + 9], ti.i32), x, y)
        s = g[IMAGE + 10]
        return (1.0 - s) * fa + s * fb, (fb - fa) * g[IMAGE + 11]

    @ti.func
    def jet_integrals(phi: ti.template(), psi: ti.template(), area: real, cx: real, cy: real, jxx: real, jxy: real,
                      jyy: real, px: real, py: real):
        """The five integrals of :func:`region_integrals` over a region of area A, centroid c and central
        second moment J, for a density given by its jet at c: ``phi`` = [φ, ∂xφ, ∂yφ, ∂xyφ] and ``psi`` the
        same of ∂φ/∂t, with ∂xx = ∂yy = 0 (bilinear): ∫ sφ ≈ A sφ + ½ tr(∇²(sφ) J), ∇²(sφ) = s∇²φ + ∇s∇φᵀ
        + ∇φ∇sᵀ + φ∇²s (docs/model.md §2.1, §8)."""
        m = area * phi[0] + phi[3] * jxy
        jgx = jxx * phi[1] + jxy * phi[2]
        jgy = jxy * phi[1] + jyy * phi[2]
        dx = cx - px
        dy = cy - py
        r2 = dx * dx + dy * dy
        trj = jxx + jyy
        mr = area * psi[0] + psi[3] * jxy
        coverage = r2 * m + 2.0 * (dx * jgx + dy * jgy) + phi[0] * trj
        rate = r2 * mr + 2.0 * (dx * (jxx * psi[1] + jxy * psi[2]) + dy * (jxy * psi[1] + jyy * psi[2])) \
            + psi[0] * trj
        return ti.Vector([m, cx * m + jgx, cy * m + jgy, coverage, rate], dt=real)

    @ti.func
    def texel_lines(lo: real, hi: real, start: real, scale: real):
        """The texel-centre lines start + (k + ½)/scale inside (lo, hi), at most two (where the bilinear image
        has kinks), and how many; more than two only happen for texels under half a pixel."""
        k = ti.floor((lo - start) * scale - 0.5) + 1.0
        a = start + (k + 0.5) / scale
        b = start + (k + 1.5) / scale
        count = 0
        if a < hi:
            count = 1
            if b < hi:
                count = 2
        return a, b, count

    @ti.func
    def image_rectangle(g: ti.template(), xa: real, xb: real, ya: real, yb: real, px: real, py: real):
        """The five integrals over the rectangle [xa, xb] × [ya, yb] of an image target (docs/model.md §8):
        split at the texel-centre lines that cross it, so that φ_d is bilinear on each piece, and each piece
        by :func:`jet_integrals` (exact for the mass and first moment, O(h⁶) for the rest)."""
        ax, bx, cx_ = texel_lines(xa, xb, g[IMAGE + 0], g[IMAGE + 2])
        ay, by, cy_ = texel_lines(ya, yb, g[IMAGE + 1], g[IMAGE + 3])
        xs = ti.Vector([xa, ax, bx, xb], dt=real)
        ys = ti.Vector([ya, ay, by, yb], dt=real)
        if cx_ < 2:
            xs[cx_ + 1] = xb
        if cy_ < 2:
            ys[cy_ + 1] = yb
        vals = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
        for q in range(cy_ + 1):
            y0_ = ys[q]
            y1_ = ys[q + 1]
            for r in range(cx_ + 1):
                x0_ = xs[r]
                x1_ = xs[r + 1]
                w = x1_ - x0_
                hh = y1_ - y0_
                cx = 0.5 * (x0_ + x1_)
                cy = 0.5 * (y0_ + y1_)
                phi, psi = image_jet(g, cx, cy)
                vals += jet_integrals(phi, psi, w * hh, cx, cy, w * w * w * hh / 12.0, 0.0, w * hh * hh * hh / 12.0,
                                      px, py)
        return vals

    @ti.func
    def target_region(g: ti.template(), area: real, cx: real, cy: real, jxx: real, jxy: real, jyy: real, k30: real,
                      k21: real, k12: real, k03: real, px: real, py: real):
        """The five integrals over a region (area, centroid, central second and third moments) for the
        target in ``g`` (docs/model.md §2.1, §8): a sum over its Gaussian components (:func:`region_integrals`,
        the weights folded into each one's constant), or the image's jet (:func:`jet_integrals`)."""
        vals = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
        if ti.static(not IMAGE_CODE):
            for c in range(ti.cast(g[0], ti.i32)):
                o = COMPONENTS + TARGET_PARAMETERS * c
                vals += region_integrals(g, o, gaussian_at(g, o, cx, cy), area, cx, cy, jxx, jxy, jyy, k30, k21,
                                         k12, k03, px, py)
        else:
            phi, psi = image_jet(g, cx, cy)
            vals = jet_integrals(phi, psi, area, cx, cy, jxx, jxy, jyy, px, py)
        return vals

    @ti.func
    def target_strip(g: ti.template(), xa: real, xb: real, y: real, h: real, px: real, py: real):
        """The five integrals over a strip [xa, xb] × [y − h/2, y + h/2] of uncut pixels (docs/model.md §2.1):
        :func:`strip_integrals` per Gaussian component, or, for an image, :func:`image_rectangle` per pixel."""
        vals = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
        if ti.static(not IMAGE_CODE):
            for c in range(ti.cast(g[0], ti.i32)):
                vals += strip_integrals(g, COMPONENTS + TARGET_PARAMETERS * c, xa, xb, y, h, px, py)
        else:
            count = ti.cast(ti.round((xb - xa) / h), ti.i32)
            for q in range(count):
                vals += image_rectangle(g, xa + q * h, xa + (q + 1) * h, y - 0.5 * h, y + 0.5 * h, px, py)
        return vals

    @ti.func
    def target_point(g: ti.template(), x: real, y: real):
        """φ_d and ∂φ_d/∂t at (x, y) for the target in ``g`` (eqs. 4.7, 4.34–4.35; docs/model.md §8)."""
        phi = real(0.0)
        rate = real(0.0)
        if ti.static(not IMAGE_CODE):
            for c in range(ti.cast(g[0], ti.i32)):
                o = COMPONENTS + TARGET_PARAMETERS * c
                f = gaussian_at(g, o, x, y)
                ex = x - g[o + 0]
                ey = y - g[o + 1]
                wx = g[o + 2] * ex + g[o + 3] * ey
                wy = g[o + 3] * ex + g[o + 4] * ey
                rho = relative_rate(g, o, wx, wy)
                phi += f
                rate += f * rho
        else:
            a, b = image_jet(g, x, y)
            phi = a[0]
            rate = b[0]
        return phi, rate

    @ti.func
    def column_label(labels: ti.template(), row: ti.i32, nx: ti.i32, k: ti.i32, inner_row: ti.i32) -> ti.i32:
        lab = -1
        if inner_row:
            here = labels[row + k]
            if labels[row - nx + k] == here and labels[row + nx + k] == here:
                lab = here
        return lab

    @ti.func
    def subpixel_block(labels: ti.template(), pos: ti.template(), g: ti.template(), sums: ti.template(),
                       stamps: ti.template(), count: ti.template(), rows: ti.template(),
                       neighbour2: ti.template(), stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                       nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real, cuts: ti.template(),
                       lids: ti.template(), rivals: ti.template(), bstart: ti.template(),
                       bids: ti.template(), nbx: ti.i32, nby: ti.i32, bx0: real, by0: real, bside: real,
                       ostatus: ti.template(), runs: ti.template(), nruns: ti.template(), run_slots: ti.i32,
                       runs_valid: ti.i32, b: ti.i32) -> ti.i32:
        """Per-cell sums of φ_d, qφ_d, ‖q−p_i‖²φ_d, ‖q−p_i‖²∂φ_d/∂t (eqs. 4.7, 4.8, 4.33, 4.34–4.35) by the
        sub-pixel rule (docs/model.md §2.1). With obstacles (docs/model.md §8) a pixel they cover wholly adds
        nothing and one they cover in part is listed for the cut pass.

        A pixel whose 3×3 neighbourhood holds one label lies wholly in that cell (the cell is convex and
        holds the nine centres, whose hull covers the pixel); so is any other pixel (a border pixel, or one
        next to a boundary) that :func:`has_rival` clears. Each row's consecutive uncut pixels form a strip
        integrated at once by :func:`strip_integrals`; the pixels a boundary does cut are listed for
        :func:`cut_block`. Inside a strip, where the rows j−1, j, j+1 have their runs listed by the row
        sweep (``runs``, ``nruns``; ``runs_valid`` = 1), the scan jumps to the next run start of the three
        rows instead of reading every pixel's window. Pixel counts, run counts and neighbour distances
        are those of the labels, as in the midpoint kernel.
        """
        ncut = 0
        for j in range(b * rows_per_block, ti.min((b + 1) * rows_per_block, ny)):
            row = j * nx
            y = y0 + (j + 0.5) * h
            lab = labels[row]
            run_start = 0
            acc = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
            seen_a, seen_c = -1, -1
            inner_row = 0 < j < ny - 1
            # the runs of rows j−1, j, j+1 (listed by the row sweep), to jump over a strip's inside: for
            # each row, the slot of its next run start after the current pixel
            listed = 0
            if runs_valid == 1 and inner_row:
                if nruns[j - 1] >= 0 and nruns[j] >= 0 and nruns[j + 1] >= 0:
                    listed = 1
            next_run = ti.Vector([1, 1, 1], dt=ti.i32)
            # sliding 3×3 window: column_label(k) is the label of column k of rows j−1..j+1 when the
            # three agree, else −1 (also off the grid and on the border rows)
            col_prev = -1
            col_here = column_label(labels, row, nx, 0, inner_row)
            strip_start = -1  # first pixel of the open strip of uncut pixels, −1 when none is open
            i = 0
            while i <= nx:  # i = nx: past the row's end, to close the last strip and run
                if strip_start >= 0 and col_prev == lab and col_here == lab:
                    # inside an open strip: skip every pixel whose right-hand column is lab's too (its
                    # 3×3 window is then uniform, it starts no run and meets no other label below)
                    if ti.static(not OBSTACLE_CODE):
                        if listed == 1:
                            # columns i..e−1 hold lab in all three rows, e being the first run start
                            # after i among them: jump to e − 1 (runs are maximal, so column e is not
                            # lab's in all three)
                            e = nx
                            for q in ti.static(range(3)):
                                base = (j - 1 + q) * run_slots
                                listed_runs = nruns[j - 1 + q]
                                while next_run[q] < listed_runs:  # (nested: Taichi's and/or read every operand)
                                    if runs[base + next_run[q]] > i:
                                        break
                                    next_run[q] += 1
                                if next_run[q] < listed_runs:
                                    e = ti.min(e, runs[base + next_run[q]])
                            i = ti.max(i, e - 1)
                    # pixel by pixel (the reads sit inside the loop: Taichi's and/or evaluate every operand)
                    while i + 1 < nx:
                        nxt = row + i + 1
                        if labels[nxt] != lab or labels[nxt - nx] != lab or labels[nxt + nx] != lab:
                            break
                        if ti.static(OBSTACLE_CODE):
                            if ostatus[row + i] != -1:
                                break
                        i += 1
                c = -1
                uncut = False
                if i < nx:
                    c = labels[row + i]
                    col_next = -1
                    if i + 1 < nx:
                        col_next = column_label(labels, row, nx, i + 1, inner_row)
                    uncut = col_prev == c and col_here == c and col_next == c
                    col_prev = col_here
                    col_here = col_next
                    if not uncut:  # the window does not prove it: look for a cell that reaches the pixel
                        # a label next to the pixel other than c, tried first (nested ifs: Taichi's
                        # `and` reads both operands, and the neighbour may lie off the image)
                        guess = -1
                        if i + 1 < nx:
                            if labels[row + i + 1] != c:
                                guess = labels[row + i + 1]
                        if guess < 0 and i > 0:
                            if labels[row + i - 1] != c:
                                guess = labels[row + i - 1]
                        if guess < 0 and j + 1 < ny:
                            if labels[row + nx + i] != c:
                                guess = labels[row + nx + i]
                        if guess < 0 and j > 0:
                            if labels[row - nx + i] != c:
                                guess = labels[row - nx + i]
                        uncut = has_rival(pos, lids, rivals, bstart, bids, c, guess, x0 + (i + 0.5) * h, y,
                                          h, nbx, nby, bx0, by0, bside, runs_valid) == 0
                blocked = False  # wholly inside an obstacle: no density, neither a strip nor a cut
                if ti.static(OBSTACLE_CODE):
                    if i < nx:
                        st = ostatus[row + i]
                        if st != -1:
                            uncut = False
                            blocked = st == -2
                if strip_start >= 0 and (not uncut or c != lab):  # a strip is one cell's
                    acc += target_strip(g, x0 + strip_start * h, x0 + i * h, y, h, pos[2 * lab],
                                           pos[2 * lab + 1])
                    strip_start = -1
                if i == nx:
                    flush_cell_run(sums, stamps, count, rows, b * n + lab, lab, b, stamp, run_start, nx, acc)
                elif c != lab:
                    flush_cell_run(sums, stamps, count, rows, b * n + lab, lab, b, stamp, run_start, i, acc)
                    if lab != seen_a or c != seen_c:
                        note_neighbours(neighbour2, pos, lab, c)
                        seen_a, seen_c = lab, c
                    lab = c
                    run_start = i
                    acc = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
                if j > 0 and i < nx:
                    below = labels[row - nx + i]
                    if below != c and (below != seen_a or c != seen_c):
                        note_neighbours(neighbour2, pos, c, below)
                        seen_a, seen_c = below, c
                if uncut:
                    if strip_start < 0:
                        strip_start = i
                elif i < nx and not blocked:  # for cut_block, in this block's own stretch of the list
                    cuts[b * rows_per_block * nx + ncut] = row + i
                    ncut += 1
                i += 1
        return ncut

    @ti.func
    def cut_block(labels: ti.template(), pos: ti.template(), g: ti.template(), sums: ti.template(),
                  stamps: ti.template(), rows: ti.template(), stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                  nx: ti.i32, x0: real, y0: real, h: real, lids: ti.template(), rivals: ti.template(),
                  bstart: ti.template(), bids: ti.template(), nbx: ti.i32, nby: ti.i32, bx0: real, by0: real,
                  bside: real, overflow: ti.template(), cuts: ti.template(), ostatus: ti.template(),
                  olists: ti.template(), ostart: ti.template(), overt: ti.template(), b: ti.i32, ncut: ti.i32,
                  exact: ti.i32):
        """The second pass of the sub-pixel rule over block b: the ``ncut`` pixels that :func:`subpixel_block`
        listed as possibly cut, in the order listed (so the sums stay deterministic), through
        :func:`cut_pixel`; one that no boundary crosses gets h²g + (h⁴/24)Δg at its centre. Listing them
        first keeps the row loop small and fast."""
        moment = h * h * h * h / 12.0  # central second moment of the square, per axis
        base = b * rows_per_block * nx
        for s in range(ncut):
            k = cuts[base + s]
            j = k // nx
            i = k - j * nx
            x = x0 + (i + 0.5) * h
            y = y0 + (j + 0.5) * h
            c = labels[k]
            ol = -1  # the pixel's entry in the obstacle lists, −1 for a free pixel
            if ti.static(OBSTACLE_CODE):
                ol = ostatus[k]
            if cut_pixel(g, pos, sums, stamps, rows, lids, rivals, bstart, bids, overflow, stamp, b, n, c, x,
                         y, h, nbx, nby, bx0, by0, bside, olists, ostart, overt, ol, exact) == 1 and ol < 0:
                vals = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], dt=real)
                if ti.static(not IMAGE_CODE):
                    vals = target_region(g, h * h, x, y, moment, 0.0, moment, 0.0, 0.0, 0.0, 0.0, pos[2 * c],
                                         pos[2 * c + 1])
                else:
                    vals = image_rectangle(g, x - 0.5 * h, x + 0.5 * h, y - 0.5 * h, y + 0.5 * h, pos[2 * c],
                                           pos[2 * c + 1])
                add_slot(sums, stamps, b * n + c, stamp, vals)

    @ti.func
    def combine_blocks_body(sums: ti.template(), stamps: ti.template(), count: ti.template(), rows: ti.template(), radius2: ti.template(), neighbour2: ti.template(),
                       out: ti.template(), n: ti.i32, stamp: ti.i32, nblocks: ti.i32, serial: ti.template()):
        """Add each cell's block partials in increasing block order; reset the per-cell counters.

        out[9a + k]: k = 0..4 the five sums, 5 pixel count, 6 run count, 7 max r², 8 min neighbour d².
        """
        ti.loop_config(serialize=serial)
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
            radius2[a] = 0.0  # the labelling's cell radii: 0 on entry to the next call's labelling
            neighbour2[a] = big

    @ti.func
    def rival_lists_body(pos: ti.template(), cell_r2: ti.template(), bstart: ti.template(), bids: ti.template(),
                         lids: ti.template(), rivals: ti.template(), n: ti.i32, h: real, nbx: ti.i32, nby: ti.i32,
                         bx0: real, by0: real, bside: real, serial: ti.template()):
        """Each agent's rivals, for the sub-pixel rule's candidate tests: every agent b ≠ c within
        2R_c + √2 h of p_c, R_c being the distance from p_c to the farthest pixel centre labelled c
        (``cell_r2``, docs/model.md §2.1), in bucket order, into lids[c·RIVALS_MAX:], and their number
        into rivals[c] (a number above RIVALS_MAX once there are more: the scan stops there and that cell's
        pixels are searched on the bucket grid). They hold every agent whose cell may meet a pixel
        labelled c: for such a pixel with centre q and z in the pixel and in V_b,
        ‖q − p_b‖ ≤ ‖q − p_c‖ + √2 h ≤ R_c + √2 h, so ‖p_b − p_c‖ ≤ 2R_c + √2 h. In a centroidal
        tessellation that is the first ring of neighbours (about 6 agents), a shorter scan than the
        buckets around each pixel."""
        ti.loop_config(serialize=serial)
        for c in range(n):
            radius = (2.0 * ti.sqrt(cell_r2[c]) + 1.4142135623730951 * h) * (1.0 + 1e-6)
            r2max = radius * radius
            px = pos[2 * c]
            py = pos[2 * c + 1]
            qi0, qi1 = bucket_span(px, radius, bx0, bside, nbx)
            qj0, qj1 = bucket_span(py, radius, by0, bside, nby)
            k = 0
            bj = qj0
            while bj <= qj1 and k <= RIVALS_MAX:  # beyond RIVALS_MAX the count does not matter
                for s in range(bstart[bj * nbx + qi0], bstart[bj * nbx + qi1 + 1]):  # the row's columns: one run
                    a = bids[s]
                    if a != c and dist2(pos, a, px, py) <= r2max:
                        if k < RIVALS_MAX:
                            lids[c * RIVALS_MAX + k] = a
                        k += 1
                bj += 1
            rivals[c] = k

    def make_integrals(serial: bool, serial_cells: bool):
        """The two rules' kernels: their blocks of rows in parallel, or (``serial``) one after another in the
        launching thread; the loops over the cells in parallel, or (``serial_cells``) in the launching thread (see
        choice.reduction_variant). A block's sums do not depend on which thread adds them; the compilations
        agree to rounding."""

        @ti.kernel
        def midpoint_integrals(labels: ivec, pos: rvec, g: rvec, sums: rvec, stamps: ivec, count: ivec, rows: ivec,
                               radius2: rvec, neighbour2: rvec, stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                               nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real, out: rvec, nblocks: ti.i32,
                               ostatus: ivec, olists: ivec, ostart: ivec, overt: rvec, ofree: rvec, obstacles: ti.i32):
            """The midpoint rule's cell integrals in one launch: :func:`reduce_blocks_body`, then
            :func:`combine_blocks_body` (the second starts when the first is done)."""
            reduce_blocks_body(labels, pos, g, sums, stamps, count, rows, neighbour2, stamp, rows_per_block, n,
                               nx, ny, x0, y0, h, ofree, obstacles, serial)
            combine_blocks_body(sums, stamps, count, rows, radius2, neighbour2, out, n, stamp, nblocks, serial_cells)

        @ti.kernel
        def subpixel_integrals(labels: ivec, pos: rvec, g: rvec, sums: rvec, stamps: ivec, count: ivec, rows: ivec,
                               radius2: rvec, neighbour2: rvec, stamp: ti.i32, rows_per_block: ti.i32, n: ti.i32,
                               nx: ti.i32, ny: ti.i32, x0: real, y0: real, h: real, cuts: ivec,
                               lids: ivec, rivals: ivec, bstart: ivec, bids: ivec, nbx: ti.i32, nby: ti.i32,
                               bx0: real, by0: real, bside: real,
                               overflow: ivec, out: rvec, nblocks: ti.i32, runs: ivec, nruns: ivec, run_slots: ti.i32,
                               runs_valid: ti.i32,
                               ostatus: ivec, olists: ivec, ostart: ivec, overt: rvec, ofree: rvec, obstacles: ti.i32):
            """The sub-pixel rule's cell integrals in one launch (docs/model.md §2.1): the rival lists
            (:func:`rival_lists_body`); then, in one loop over the blocks of rows, each block's pass 1
            (:func:`subpixel_block`) followed by its cut pixels (:func:`cut_block`); then
            :func:`combine_blocks_body`. Each stage starts when the one before it is done; a block's sums are
            written by its own thread only."""
            overflow[0] = 0
            rival_lists_body(pos, radius2, bstart, bids, lids, rivals, n, h, nbx, nby, bx0, by0, bside, serial_cells)
            # threads take one block at a time, as they free up: blocks differ in cost (the cut pixels gather where
            # the cells are small). (Taichi's own CPU pass would give each thread one contiguous chunk of at least
            # 512 blocks, i.e. all of them to one thread; kltaichi.backend turns it off.)
            ti.loop_config(block_dim=BLOCK_DIM, serialize=serial)
            for b in range(nblocks):
                ncut = subpixel_block(labels, pos, g, sums, stamps, count, rows, neighbour2, stamp, rows_per_block, n,
                                      nx, ny, x0, y0, h, cuts, lids, rivals, bstart, bids, nbx, nby, bx0, by0, bside,
                                      ostatus, runs, nruns, run_slots, runs_valid, b)
                cut_block(labels, pos, g, sums, stamps, rows, stamp, rows_per_block, n, nx, x0, y0, h, lids, rivals,
                          bstart, bids, nbx, nby, bx0, by0, bside, overflow, cuts, ostatus, olists, ostart, overt, b,
                          ncut, runs_valid)
            combine_blocks_body(sums, stamps, count, rows, radius2, neighbour2, out, n, stamp, nblocks, serial_cells)

        return midpoint_integrals, subpixel_integrals

    variants = {"": (False, False), "_blocks": (False, True), "_serial": (True, True)}  # see choice.reduction_variant
    kernels = {}
    for suffix, (serial, serial_cells) in variants.items():
        kernels["midpoint_integrals" + suffix], kernels["subpixel_integrals" + suffix] = make_integrals(serial,
                                                                                                      serial_cells)

    @ti.kernel
    def erfcx_values(z: rvec, out: rvec):
        """:func:`erfcx` at each z ≥ 0 (for its accuracy test)."""
        for k in range(z.shape[0]):
            out[k] = erfcx(z[k])

    kernels["erfcx_values"] = erfcx_values

    @ti.kernel
    def exp64_values(z: rvec, out: rvec):
        """kernel_types' :func:`exp64` at each z (for its accuracy test; f64 only)."""
        for k in range(z.shape[0]):
            out[k] = t.exp64(z[k])

    if real == ti.f64:
        kernels["exp64_values"] = exp64_values
    kernels = {name: backend.Launcher(k) for name, k in kernels.items()}
    _KERNELS[key] = kernels
    return kernels
