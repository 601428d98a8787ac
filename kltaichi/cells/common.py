"""Shared pieces of the grid engine: input errors, the result type, the target's kernel parameters and
the kernel types and helpers every stage uses (docs/model.md §2)."""


import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from .. import backend

#: Upper bound on blocks × agents partial-sum slots (memory: 5 reals + 1 int per slot).
PARTIAL_SLOTS = 1 << 21
#: Pixels between exact exp() restarts of the row recurrence for φ_d.
CHUNK = 64
#: The same on a GPU backend (see the midpoint rule in kltaichi.cells.reduce).
GPU_CHUNK = 4
#: Largest value of the kernels' float type ("no value yet"): kept in step with ``big`` in kernel_types.
_BIG = {np.float64: 1e300, np.float32: 1e38}
#: Length of one Gaussian's parameter block (see gaussian_parameters).
TARGET_PARAMETERS = 16
#: Layout of the target vector the kernels take (see target_vector): a header of TARGET_PARAMETERS reals
#: (header[0] = the number K of Gaussian components, 0 for an image), then the K component blocks from
#: COMPONENTS on, or, for an image, its parameters from IMAGE and its frames from TEXTURE on.
COMPONENTS = TARGET_PARAMETERS
IMAGE = TARGET_PARAMETERS
TEXTURE = 2 * TARGET_PARAMETERS


class GridInputError(ValueError):
    """Invalid input to the grid engine (shapes, NaN, a covariance that is not SPD, ...)."""


@dataclass(frozen=True)
class CellIntegrals:
    """Per-cell integrals of the target density over the Voronoi cells of n agents (docs/model.md §2).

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
        quadrature: the rule that ran, "subpixel" or "midpoint" (docs/model.md §2.1).
        quadrature_overflow: candidate agents dropped because a cut pixel had more than ``CANDIDATES``
            (that pixel's split among the agents is then approximate); 0 in every case seen so far.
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
    quadrature: str = "midpoint"
    quadrature_overflow: int = 0


def gaussian_parameters(mean, cov, mean_rate=None, cov_rate=None) -> np.ndarray:
    """Pack φ_d = N(μ_d, Σ_d) and its rates into the TARGET_PARAMETERS = 16 reals the kernels take.

    Layout: μx, μy, (Σ⁻¹)xx, (Σ⁻¹)xy, (Σ⁻¹)yy, 1/(2π√det Σ), μ̇x, μ̇y, Σ̇xx, Σ̇xy, Σ̇yy,
    tr(Σ⁻¹Σ̇), (Σ⁻¹Σ̇Σ⁻¹)xx, (Σ⁻¹Σ̇Σ⁻¹)xy, (Σ⁻¹Σ̇Σ⁻¹)yy, 0 (the last four for the
    sub-pixel rule's Hessian of ∂φ_d/∂t, docs/model.md §2.1). Raises :class:`GridInputError` for a covariance that is not symmetric positive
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
    sandwich = inv @ cov_rate @ inv
    return np.array([mean[0], mean[1], inv[0, 0], inv[0, 1], inv[1, 1], 1.0 / (2.0 * math.pi * math.sqrt(det)),
                     mean_rate[0], mean_rate[1], cov_rate[0, 0], cov_rate[0, 1], cov_rate[1, 1],
                     trace_term, sandwich[0, 0], sandwich[0, 1], sandwich[1, 1], 0.0])


def target_vector(density) -> np.ndarray:
    """The one real vector the reduction kernels read the target from (docs/model.md §8), from a
    :class:`kltaichi.targets.TargetDensity` or from one Gaussian's :func:`gaussian_parameters`: the header
    (K components, or 0 for an image), then the K blocks, or the image's parameters and frames."""
    header = np.zeros(TARGET_PARAMETERS)
    if isinstance(density, np.ndarray):
        header[0] = 1
        return np.concatenate([header, density])
    params = np.asarray(density.params, dtype=np.float64)
    if density.kind == "gaussian":
        k = int(density.components)
        if k < 1 or params.shape != (k * TARGET_PARAMETERS,):
            raise GridInputError(f"a Gaussian target needs {TARGET_PARAMETERS} parameters per component, "
                                 f"got {params.shape} for {k}")
        header[0] = k
        return np.concatenate([header, params])
    if density.kind == "image":
        if params.shape != (TARGET_PARAMETERS,) or density.texture is None:
            raise GridInputError("an image target needs its parameters and texture")
        if not np.all(np.isfinite(density.texture)):
            raise GridInputError("the image target's texture contains NaN or infinity")
        return np.concatenate([header, params, np.asarray(density.texture, dtype=np.float64)])
    raise GridInputError(f"target density kind must be 'gaussian' or 'image', got {density.kind!r}")




_TYPES: dict = {}
#: ln 2 in two parts (fdlibm's): the first has 32 significant bits, so k·EXP_LN2_HI is exact for |k| < 2²¹.
EXP_LN2_HI, EXP_LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
#: 1/d!, d = 0..13: e^r's Taylor coefficients.
EXP_TAYLOR = tuple(1.0 / math.factorial(d) for d in range(14))


def kernel_types(real) -> SimpleNamespace:
    """The kernel argument types, constants and shared ``ti.func`` helpers for one precision (built once).

    Image buffers are flat (index j·nx + i) and the grid shape is passed as scalar arguments: with
    the shape known to be loop-invariant the compiler hoists the address arithmetic, which makes the
    passes ~1.5× faster than 2-D ndarray indexing. Positions are flat too: (x_a, y_a) = pos[2a], pos[2a+1].
    """
    if real in _TYPES:
        return _TYPES[real]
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

    @ti.func
    def bucket_of(v: real, lo: real, side: real, count: ti.i32) -> ti.i32:
        """The index of the bucket of side ``side`` from ``lo`` that holds coordinate v, clamped to [0, count)."""
        return ti.cast(ti.max(0.0, ti.min(count - 1.0, ti.floor((v - lo) / side))), ti.i32)

    @ti.func
    def bucket_span(v: real, radius: real, lo: real, side: real, count: ti.i32):
        """First and last bucket index (clamped to [0, count)) of the interval [v − radius, v + radius]."""
        return bucket_of(v - radius, lo, side, count), bucket_of(v + radius, lo, side, count)

    @ti.func
    def column_range(lo_v: real, hi_v: real, lo: real, side: real, count: ti.i32):
        """The buckets [i0, i1] of side ``side`` from ``lo`` that meet [lo_v, hi_v], within [0, count) (i1 < i0:
        none). Unlike :func:`bucket_span`, an interval beside the grid meets no bucket (clamped indices would
        name the edge one); the indices are clamped in floating point before the cast, so that a far interval
        cannot overflow them."""
        i0 = ti.cast(ti.min(ti.max(ti.floor((lo_v - lo) / side), 0.0), ti.cast(count, real)), ti.i32)
        i1 = ti.cast(ti.max(ti.min(ti.floor((hi_v - lo) / side), count - 1.0), -1.0), ti.i32)
        return i0, i1

    @ti.func
    def exp64(x: real) -> real:
        """exp(x) in f64 from additions, multiplications and the exponent's bits, for a backend with no 64-bit
        exp() (Vulkan: SPIR-V's GLSL.std.450 Exp is 32-bit only). x = k ln 2 + r with k = round(x / ln 2) and
        |r| ≤ ½ ln 2, r from ln 2 in two parts (Cody and Waite; k·LN2_HI is exact for |k| < 2²¹); e^r by its
        Taylor polynomial to r¹³ (remainder below 4e-18 relative) in Horner's form; times 2^k by adding k to its
        exponent bits, or for a result below 2⁻¹⁰⁰⁰ by two powers of two, so that it comes out subnormal as NumPy's
        does. 0 below −745.2, and the largest finite value's neighbourhood clamped at 709.78 (docs/model.md §2.1,
        "On a GPU"). Within 1 ulp of NumPy on lavapipe for every normal result (tests/test_gpu.py)."""
        v = real(0.0)
        if x > -745.2:
            xc = ti.min(x, 709.78)
            k = ti.round(xc * 1.4426950408889634)
            r = (xc - k * EXP_LN2_HI) - k * EXP_LN2_LO
            p = real(EXP_TAYLOR[13])
            for d in ti.static(range(12, -1, -1)):
                p = p * r + EXP_TAYLOR[d]
            ki = ti.cast(k, ti.i64)
            if ki >= -1000:  # k added to p's exponent bits: exact, and no intermediate overflows
                v = ti.bit_cast(ti.bit_cast(p, ti.i64) + (ki << 52), ti.f64)
            else:  # a subnormal result: two normal powers of two, one rounding
                k1 = ki // 2
                v = p * ti.bit_cast((k1 + 1023) << 52, ti.f64) * ti.bit_cast((ki - k1 + 1023) << 52, ti.f64)
        return v

    native_exp = real != ti.f64 or backend.current().arch != "vulkan"
    types = SimpleNamespace(ti=ti, real=real, ivec=ivec, rvec=rvec, kvec=kvec, key_t=key_t, key_empty=key_empty,
                            big=big, tiny=tiny, dist2=dist2, seed_pixel=seed_pixel, bucket_of=bucket_of,
                            bucket_span=bucket_span, column_range=column_range, exp64=exp64,
                            exp=ti.exp if native_exp else exp64)
    _TYPES[real] = types
    return types
