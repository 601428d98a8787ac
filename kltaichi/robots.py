"""Robots, not points (docs/model.md §9): neighbour pairs, the safety filter, unicycles, what a testbed counts.

Pure NumPy (and OSQP for the centralised filter), vectorised over robots; no Python loop runs over agents.

* :func:`neighbour_pairs`: the pairs closer than a range, from a spatial hash (never all n² pairs).
* :class:`SafetyFilter`: the control-barrier-function filter between the law and the integrator (eq. 9.2).
  It changes the law's command u⁰ as little as possible, Σ‖u_i − u⁰_i‖² → min, so that no two robots overlap
  and none leaves Ω, under the actuator limits. ``"centralised"``: one sparse QP per step (OSQP, warm-started);
  ``"decentralised"``: each robot takes half of every pair's constraint and solves its own 2-variable QP
  exactly (incremental half-plane algorithm, all robots at once). Infeasible steps (crowding against a wall,
  or a start inside the safety margin) are relaxed by a slack that is recorded.
* :func:`unicycle_command`, :func:`unicycle_step`, :func:`lookahead_points`: the near-identity
  diffeomorphism (eq. 9.3) that maps the law's velocity for the point ℓ ahead of a robot to (v, ω) exactly.
* :func:`collisions`, :func:`boundary_violations`: the counts a testbed checks before running on hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FILTERS = ("none", "centralised", "decentralised")
MODELS = ("single-integrator", "unicycle")
#: The filter keeps robots this much (relative) beyond 2r apart and r inside Ω, so that a solver's residual
#: (OSQP solves to ~1e-9) cannot turn a touching pair into a recorded collision.
SAFETY_MARGIN = 1e-5
#: Weight of the slack in the relaxed centralised QP (the safety rows normalised, so the slack is in length/s).
SLACK_WEIGHT = 1e3


# ------------------------------------------------------------------------------------------------ pairs
def neighbour_pairs(points: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, of every pair with ‖p_i − p_j‖ < ``reach``, from a uniform spatial hash
    of cell side ``reach`` (each robot is compared with its own and four neighbouring cells only)."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    empty = np.zeros(0, dtype=np.int64)
    if n < 2 or not reach > 0:
        return empty, empty
    cell = np.floor((p - p.min(axis=0)) / reach).astype(np.int64)
    width = int(cell[:, 1].max()) + 3  # keys of (cx, cy) with room for cy ± 1
    key = (cell[:, 0] + 1) * width + cell[:, 1] + 1
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    firsts, seconds = [], []
    for dx, dy in ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1)):  # half of the 3×3 block: each pair once
        wanted = sorted_key + dx * width + dy
        lo = np.searchsorted(sorted_key, wanted, side="left")
        hi = np.searchsorted(sorted_key, wanted, side="right")
        if dx == 0 and dy == 0:
            lo = np.maximum(lo, np.arange(n) + 1)  # later robots of the same cell
        count = np.maximum(hi - lo, 0)
        total = int(count.sum())
        if total == 0:
            continue
        a = np.repeat(np.arange(n), count)
        start = np.cumsum(count) - count
        b = lo[a] + (np.arange(total) - start[a])
        firsts.append(order[a])
        seconds.append(order[b])
    if not firsts:
        return empty, empty
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    d = p[i] - p[j]
    close = np.hypot(d[:, 0], d[:, 1]) < reach
    i, j = i[close], j[close]
    return np.minimum(i, j), np.maximum(i, j)


def collisions(positions: np.ndarray, radius: float) -> int:
    """Pairs of robots of radius r that overlap, ‖p_i − p_j‖ < 2r (eq. 9.1); 0 for points (r = 0)."""
    if radius <= 0:
        return 0
    i, _ = neighbour_pairs(positions, 2.0 * radius)
    return int(len(i))


def boundary_violations(positions: np.ndarray, radius: float, extent) -> int:
    """Robots whose disc of radius r reaches outside Ω = [x0, x1] × [y0, y1]."""
    x0, x1, y0, y1 = extent
    p = np.asarray(positions)
    tol = 1e-12 * max(abs(x1 - x0), abs(y1 - y0))
    out = ((p[:, 0] - radius < x0 - tol) | (p[:, 0] + radius > x1 + tol)
           | (p[:, 1] - radius < y0 - tol) | (p[:, 1] + radius > y1 + tol))
    return int(np.sum(out))


# ------------------------------------------------------------------------------------------------ unicycles
def lookahead_points(centres: np.ndarray, headings: np.ndarray, lookahead: float) -> np.ndarray:
    """p_ℓ = (x, y) + ℓ (cos θ, sin θ), eq. 9.3: the point the law steers, ℓ ahead of each robot."""
    return centres + lookahead * np.stack([np.cos(headings), np.sin(headings)], axis=-1)


def unicycle_command(u: np.ndarray, headings: np.ndarray, lookahead: float) -> tuple[np.ndarray, np.ndarray]:
    """(v, ω) = (cos θ u_x + sin θ u_y, (−sin θ u_x + cos θ u_y)/ℓ), eq. 9.3: the unicycle inputs under which
    the look-ahead point moves with velocity u exactly (before any limit acts)."""
    c, s = np.cos(headings), np.sin(headings)
    return c * u[:, 0] + s * u[:, 1], (-s * u[:, 0] + c * u[:, 1]) / lookahead


def unicycle_velocity(v: np.ndarray, omega: np.ndarray, headings: np.ndarray, lookahead: float) -> np.ndarray:
    """ṗ_ℓ = R(θ) (v, ℓω): the look-ahead point's velocity under the inputs (v, ω) (inverse of eq. 9.3)."""
    c, s = np.cos(headings), np.sin(headings)
    w = lookahead * omega
    return np.stack([c * v - s * w, s * v + c * w], axis=1)


def unicycle_step(centres: np.ndarray, headings: np.ndarray, v: np.ndarray, omega: np.ndarray,
                  h: float) -> tuple[np.ndarray, np.ndarray]:
    """ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω integrated exactly over h with (v, ω) held (an arc, or a line
    where ω h is negligible; eq. 9.3). Returns (centres, headings), headings wrapped to (−π, π]."""
    turn = omega * h
    theta1 = headings + turn
    small = np.abs(turn) < 1e-6
    safe = np.where(small, 1.0, omega)
    # sinc-like forms: (sin θ₁ − sin θ)/ω and (cos θ − cos θ₁)/ω, with their series where ωh → 0
    dx = np.where(small, v * h * (np.cos(headings) - 0.5 * turn * np.sin(headings)),
                  v * (np.sin(theta1) - np.sin(headings)) / safe)
    dy = np.where(small, v * h * (np.sin(headings) + 0.5 * turn * np.cos(headings)),
                  v * (np.cos(headings) - np.cos(theta1)) / safe)
    wrapped = np.angle(np.exp(1j * theta1))
    return centres + np.stack([dx, dy], axis=1), wrapped


# ------------------------------------------------------------------------------------------------ the filter
@dataclass(frozen=True)
class Limits:
    """The actuator limits of a robot as bounds on its velocity u (a half-plane pair per direction):
    a single integrator's ‖u‖∞ ≤ u_max, or a unicycle's |v| ≤ v_max, |ω| ≤ ω_max written on the look-ahead
    point's velocity through eq. 9.3 (|R(θ)ᵀu| ≤ (v_max, ℓ ω_max))."""

    u_max: float | None = None
    v_max: float | None = None
    omega_max: float | None = None
    lookahead: float = 0.0

    def speed_bound(self) -> float:
        """The largest ‖u‖ the limits allow (the filter needs one to know which pairs can meet in a step)."""
        if self.v_max is not None:
            return math.hypot(self.v_max, self.lookahead * self.omega_max)
        return math.sqrt(2.0) * self.u_max if self.u_max is not None else math.inf

    def rows(self, headings: np.ndarray | None, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(directions [n, 2, 2], bounds [n, 2]): |directions[i, k]·u_i| ≤ bounds[i, k]; empty without limits."""
        if self.v_max is not None:
            c, s = np.cos(headings), np.sin(headings)
            dirs = np.stack([np.stack([c, s], axis=1), np.stack([-s, c], axis=1)], axis=1)
            bounds = np.tile([self.v_max, self.lookahead * self.omega_max], (n, 1))
            return dirs, bounds
        if self.u_max is not None:
            return np.tile(np.eye(2), (n, 1, 1)), np.full((n, 2), self.u_max)
        return np.zeros((n, 0, 2)), np.zeros((n, 0))


@dataclass(frozen=True)
class Filtered:
    """The filter's result: u [n, 2]; intervention [n] ‖u_i − u⁰_i‖; slack ≥ 0, the largest relaxation an
    infeasible step needed (0 when every constraint held); active: constraint rows that bind."""

    u: np.ndarray
    intervention: np.ndarray
    slack: float
    active: int


class SafetyFilter:
    """The safety filter of docs/model.md §9 (eq. 9.2) for robots of (effective) radius ``radius`` in Ω.

    Constraints at the current points p, for the step h (the integrator's, Δt / substeps), γ ∈ (0, 1/h]:

    * each pair closer than ``reach``: 2(p_i − p_j)ᵀ(u_i − u_j) ≥ −γ h_ij, h_ij = ‖p_i − p_j‖² − (2R)²
      (the linearised discrete-time barrier condition; its remainder ‖u_i − u_j‖² h² ≥ 0, so it implies
      h_ij(p + u h) ≥ (1 − γh) h_ij(p) and, from a safe state, no overlap can begin);
    * each wall of Ω within reach: the signed clearance c = (distance to the wall) − R obeys ċ ≥ −γ c;
    * the actuator limits (:class:`Limits`).

    ``kind = "centralised"`` solves the joint QP with OSQP; ``"decentralised"`` gives each robot half of each
    pair's constraint (2(p_i − p_j)ᵀu_i ≥ −½γ h_ij, whose sum over the pair is the joint one) and solves the
    robots' small QPs exactly, together. Pairs farther apart than ``reach`` (by default 2R + 2 U h, U the
    largest speed the limits allow) cannot meet within one step and are left out.
    """

    def __init__(self, kind: str, radius: float, extent, h: float, gamma: float, limits: Limits,
                 reach: float | None = None):
        if kind not in FILTERS[1:]:
            raise ValueError(f"filter kind must be one of {FILTERS[1:]}, got {kind!r}")
        self.kind, self.extent, self.h, self.gamma, self.limits = kind, tuple(extent), float(h), float(gamma), limits
        self.radius = float(radius) * (1.0 + SAFETY_MARGIN)
        self.reach = float(reach) if reach is not None else self.minimum_reach(radius, h, limits)
        self._warm = None  # the previous centralised solution, for OSQP's warm start

    @staticmethod
    def minimum_reach(radius: float, h: float, limits: Limits) -> float:
        """2R + 2 U h (with a small margin): the separation below which two robots could meet in one step."""
        return (2.0 * radius + 2.0 * limits.speed_bound() * h) * (1.0 + 1e-6) + 1e-12

    # ---------------------------------------------------------------- constraint rows
    def _pairs(self, p):
        i, j = neighbour_pairs(p, self.reach)
        d = p[i] - p[j]
        barrier = np.einsum("ij,ij->i", d, d) - (2.0 * self.radius) ** 2
        return i, j, d, barrier

    def _walls(self, p):
        """(agent, axis, sign, clearance) of every wall within reach: sign·u[axis] ≥ −γ·clearance."""
        x0, x1, y0, y1 = self.extent
        clear = np.stack([p[:, 0] - x0, x1 - p[:, 0], p[:, 1] - y0, y1 - p[:, 1]], axis=1) - self.radius
        agent, wall = np.nonzero(clear < self.reach)
        axis = wall // 2
        sign = np.where(wall % 2 == 0, 1.0, -1.0)
        return agent, axis, sign, clear[agent, wall]

    def _constraints(self, p, headings):
        """Every row's data: the pairs (i, j, p_i − p_j, h_ij), the walls (agent, axis, sign, clearance) and the
        actuator limits (directions, bounds)."""
        return (*self._pairs(p), *self._walls(p), *self.limits.rows(headings, len(p)))

    def apply(self, points: np.ndarray, u0: np.ndarray, headings: np.ndarray | None = None) -> Filtered:
        """The filtered velocities for robots at ``points`` commanded ``u0`` [n, 2]."""
        p = np.asarray(points, dtype=np.float64)
        u0 = np.asarray(u0, dtype=np.float64)
        if self.kind == "centralised":
            u, slack, active = self._centralised(p, u0, headings)
        else:
            u, slack, active = self._decentralised(p, u0, headings)
        return Filtered(u=u, intervention=np.hypot(*(u - u0).T), slack=slack, active=active)

    # ---------------------------------------------------------------- centralised: one sparse QP (OSQP)
    def _centralised(self, p, u0, headings):
        import osqp
        import scipy.sparse as sp

        n, g = len(p), self.gamma
        i, j, d, barrier, agent, axis, sign, clear, dirs, bounds = self._constraints(p, headings)
        m_pair, m_wall, per = len(i), len(agent), dirs.shape[1]
        rows = [np.repeat(np.arange(m_pair), 4), m_pair + np.arange(m_wall),
                m_pair + m_wall + np.repeat(np.arange(n * per), 2)]
        cols = [np.stack([2 * i, 2 * i + 1, 2 * j, 2 * j + 1], axis=1).ravel(), 2 * agent + axis,
                np.tile(np.arange(2 * n).reshape(n, 1, 2), (1, per, 1)).ravel()]
        vals = [np.concatenate([2 * d, -2 * d], axis=1).ravel(), sign, dirs.ravel()]
        lower = np.concatenate([-g * barrier, -g * clear, -bounds.ravel()])
        upper = np.concatenate([np.full(m_pair + m_wall, np.inf), bounds.ravel()])
        m = m_pair + m_wall + n * per
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, 2 * n))
        if m == 0 or (np.all(A @ u0.ravel() >= lower - 1e-12) and np.all(A @ u0.ravel() <= upper + 1e-12)):
            return u0.copy(), 0.0, 0  # nothing binds: u⁰ unchanged, no solver call
        settings = dict(verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=20000)
        solver = osqp.OSQP()
        solver.setup(sp.identity(2 * n, format="csc") * 2.0, -2.0 * u0.ravel(), A, lower, upper, **settings)
        if self._warm is not None and len(self._warm) == 2 * n:
            solver.warm_start(x=self._warm)
        res = solver.solve(raise_error=False)
        slack = 0.0
        if res.info.status_val not in (1, 2):  # infeasible (or not solved): relax the safety rows
            relaxed = self._relaxed(A, lower, upper, u0, m_pair + m_wall, settings)
            if relaxed is None:  # OSQP did not converge even loosely: each robot's exact relaxed QP instead
                u, slack, active = self._decentralised(p, u0, headings)
                self._warm = None
                return u, slack, active
            x, slack = relaxed
        else:
            x = res.x
        x = np.asarray(x[:2 * n], dtype=np.float64)
        self._warm = x.copy()
        u = x.reshape(n, 2)
        if per:  # the actuator rows hold to the solver's tolerance; make them exact
            u = _clip_rows(u, dirs, bounds)
        active = int(np.sum(np.abs(A @ u.ravel() - lower) < 1e-7 * (1 + np.abs(lower))))
        return u, slack, active

    @staticmethod
    def _relaxed(A, lower, upper, u0, soft: int, settings):
        """The least change with the ``soft`` safety rows, normalised to unit length, all relaxed by one slack
        s ≥ 0 (length/s) weighted SLACK_WEIGHT: (u, s), or None if OSQP does not solve it (tightly, then
        loosely). The actuator rows stay hard; u = 0 satisfies them, so the relaxed problem is feasible."""
        import osqp
        import scipy.sparse as sp

        m, k = A.shape
        norms = np.sqrt(np.asarray(A[:soft].multiply(A[:soft]).sum(axis=1)).ravel())
        norms = np.where(norms > 0, norms, 1.0)
        scale = sp.diags(np.concatenate([1.0 / norms, np.ones(m - soft)]))
        column = sp.csc_matrix(np.concatenate([np.ones(soft), np.zeros(m - soft)])[:, None])
        S = sp.vstack([sp.hstack([scale @ A, column]),
                       sp.hstack([sp.csc_matrix((1, k)), sp.identity(1)])]).tocsc()
        lo = np.concatenate([lower[:soft] / norms, lower[soft:], [0.0]])
        hi = np.concatenate([upper[:soft], upper[soft:], [np.inf]])
        P = sp.block_diag([sp.identity(k) * 2.0, sp.identity(1) * 2.0 * SLACK_WEIGHT], format="csc")
        q = np.concatenate([-2.0 * u0.ravel(), [0.0]])
        for eps in (settings["eps_abs"], 1e-7):
            solver = osqp.OSQP()
            solver.setup(P, q, S, lo, hi, **{**settings, "eps_abs": eps, "eps_rel": eps, "max_iter": 50000})
            res = solver.solve(raise_error=False)
            if res.info.status_val in (1, 2) and np.all(np.isfinite(res.x)):
                return res.x[:k], float(max(res.x[k], 0.0))
        return None

    # ---------------------------------------------------------------- decentralised: n small exact QPs
    def _decentralised(self, p, u0, headings):
        n, g = len(p), self.gamma
        i, j, d, barrier, agent, axis, sign, clear, dirs, bounds = self._constraints(p, headings)
        # half-planes a·u ≥ b per robot: its half of each pair, its walls, then its actuator box (both sides)
        owner = np.concatenate([i, j, agent])
        normal = np.concatenate([2 * d, -2 * d, np.stack([np.where(axis == 0, sign, 0.0),
                                                          np.where(axis == 1, sign, 0.0)], axis=1)])
        bound = np.concatenate([-0.5 * g * barrier, -0.5 * g * barrier, -g * clear])
        soft = np.ones(len(owner), dtype=bool)
        per = dirs.shape[1]
        if per:
            owner = np.concatenate([owner, np.repeat(np.arange(n), 2 * per)])
            box_normal = np.concatenate([dirs, -dirs], axis=1).reshape(-1, 2)
            box_bound = -np.concatenate([bounds, bounds], axis=1).ravel()
            normal = np.concatenate([normal, box_normal])
            bound = np.concatenate([bound, box_bound])
            soft = np.concatenate([soft, np.zeros(len(box_bound), dtype=bool)])
        violated = normal[:, 0] * u0[owner, 0] + normal[:, 1] * u0[owner, 1] < bound
        u = u0.copy()
        if not violated.any():
            return u, 0.0, 0
        robots = np.unique(owner[violated])  # only robots with a violated constraint change
        keep = np.isin(owner, robots)
        # Where u_i = 0 is feasible (every soft row has b ≤ 0: a safe state), the optimum lies within ‖u⁰_i‖ of
        # u⁰_i, so a row that holds on that whole disc, a·u⁰_i − ‖a‖‖u⁰_i‖ ≥ b, cannot bind: leave it out.
        zero_ok = np.ones(n, dtype=bool)
        np.logical_and.at(zero_ok, owner[soft], bound[soft] <= 0)
        speed0 = np.hypot(u0[:, 0], u0[:, 1])
        slack_on_disc = (normal[:, 0] * u0[owner, 0] + normal[:, 1] * u0[owner, 1]
                         - np.hypot(normal[:, 0], normal[:, 1]) * speed0[owner] - bound)
        keep &= ~(zero_ok[owner] & (slack_on_disc >= 0))
        owner, normal, bound, soft = owner[keep], normal[keep], bound[keep], soft[keep]
        # pad into [robots, m] with the box rows first (hard, always satisfiable by u = 0)
        local = np.searchsorted(robots, owner)
        order = np.lexsort((soft, local))  # within each robot: hard rows, then soft ones
        local, normal, bound, soft = local[order], normal[order], bound[order], soft[order]
        counts = np.bincount(local, minlength=len(robots))
        slot = np.arange(len(local)) - (np.cumsum(counts) - counts)[local]
        m = int(counts.max())
        A = np.zeros((len(robots), m, 2))
        B = np.full((len(robots), m), -1.0)  # padding rows 0·u ≥ −1 always hold
        S = np.zeros((len(robots), m), dtype=bool)
        A[local, slot], B[local, slot], S[local, slot] = normal, bound, soft
        target = u0[robots]
        x, ok = _half_plane_projection(A, B, target)
        slack = 0.0
        if not ok.all():  # relax the soft rows of those robots uniformly by the least slack that suffices
            bad = np.nonzero(~ok)[0]
            scale = np.hypot(A[bad, :, 0], A[bad, :, 1])
            scale = np.where(scale > 0, scale, 1.0)  # a zero row (coincident robots) relaxes by s itself
            hi = np.max(np.where(S[bad], B[bad] / scale, 0.0), axis=1)  # u = 0 feasible
            lo = np.zeros(len(bad))
            best = np.zeros((len(bad), 2))
            for _ in range(48):
                mid = 0.5 * (lo + hi)
                trial, feasible = _half_plane_projection(A[bad], B[bad] - S[bad] * (mid[:, None] * scale),
                                                         target[bad])
                hi = np.where(feasible, mid, hi)
                lo = np.where(feasible, lo, mid)
                best = np.where(feasible[:, None], trial, best)
            final, feasible = _half_plane_projection(A[bad], B[bad] - S[bad] * (hi[:, None] * scale), target[bad])
            x[bad] = np.where(feasible[:, None], final, best)
            slack = float(hi.max())
        u[robots] = x
        active = int(np.sum(np.abs(np.einsum("rmk,rk->rm", A, x) - B) < 1e-9 * (1 + np.abs(B))))
        return u, slack, active


def _clip_rows(u, dirs, bounds):
    """u with each |dirs[i, k]·u_i| ≤ bounds[i, k] enforced exactly (the rows are orthonormal)."""
    coeff = np.einsum("nkj,nj->nk", dirs, u)
    return np.einsum("nkj,nk->nj", dirs, np.clip(coeff, -bounds, bounds))


def _half_plane_projection(A: np.ndarray, B: np.ndarray, target: np.ndarray):
    """The point nearest ``target[r]`` satisfying A[r, k]·x ≥ B[r, k] for every k, for all r at once.

    An incremental (active-set) algorithm, as in the linear programs of optimal reciprocal collision
    avoidance: with x optimal for a set S of rows, a row k that x violates moves the optimum for S ∪ {k} onto
    k's line, where the problem is one interval, clamped. Rows are taken most violated first, so a robot needs
    about as many rounds as rows bind at its optimum; each row joins S once, and x then satisfies S. Exact,
    vectorised over robots. Returns (x [r, 2], feasible [r]); an empty interval means no x satisfies the rows."""
    r, m, _ = A.shape
    x = target.copy()
    feasible = np.ones(r, dtype=bool)
    norm2 = np.einsum("rmk,rmk->rm", A, A)
    valid = norm2 > 0
    scale = np.sqrt(np.where(valid, norm2, 1.0))
    tol = 1e-12 * (1.0 + np.abs(B))
    in_set = np.zeros((r, m), dtype=bool)
    feasible &= ~np.any(~valid & (B > tol), axis=1)  # 0·x ≥ b > 0 (coincident robots): no x satisfies it
    for _ in range(m):
        gap = np.einsum("rmk,rk->rm", A, x) - B
        viol = valid & ~in_set & (gap < -tol) & feasible[:, None]
        todo = viol.any(axis=1)
        if not todo.any():
            break
        idx = np.nonzero(todo)[0]
        k = np.argmin(np.where(viol[idx], gap[idx] / scale[idx], np.inf), axis=1)  # the most violated row
        ak, bk, nk = A[idx, k], B[idx, k], norm2[idx, k]
        base = ak * (bk / nk)[:, None]  # the line's point nearest the origin
        along = np.stack([-ak[:, 1], ak[:, 0]], axis=1) / np.sqrt(nk)[:, None]
        t = np.einsum("rk,rk->r", along, target[idx] - base)
        held = in_set[idx]
        den = np.einsum("rmk,rk->rm", A[idx], along)
        num = B[idx] - np.einsum("rmk,rk->rm", A[idx], base)
        small = np.abs(den) < 1e-14
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = num / np.where(small, 1.0, den)
        lower = np.max(np.where(held & (den > 0) & ~small, ratio, -np.inf), axis=1)
        upper = np.min(np.where(held & (den < 0) & ~small, ratio, np.inf), axis=1)
        parallel_bad = np.any(held & small & (num > tol[idx]), axis=1)
        bad = parallel_bad | (lower > upper + 1e-12 * (1.0 + np.abs(lower)))
        feasible[idx[bad]] = False
        t = np.clip(t, lower, np.maximum(upper, lower))
        x[idx] = base + t[:, None] * along
        in_set[idx, k] = True
    return x, feasible


# ------------------------------------------------------------------------------------------------ the fleet
@dataclass
class Control:
    """One evaluation of the robots' side of a step: the points the law steered (look-ahead and/or measured
    positions, [n, 2]), the law's command u⁰ and the velocity u those points get after the filter; for
    unicycles the inputs (v, ω); the filter's result (None without one); agents an actuator limit acted on."""

    points: np.ndarray
    u0: np.ndarray
    u: np.ndarray
    v: np.ndarray | None = None
    omega: np.ndarray | None = None
    filtered: Filtered | None = None
    actuator_saturated: np.ndarray | None = None


class Fleet:
    """The robots of a scenario (docs/model.md §9) between the law and the integrator.

    The state is an array [n, 2] of robot centres, or [n, 3] (x, y, θ) for unicycles. Each evaluation forms
    the points the law sees (:meth:`law_points`: centre + measurement noise, + ℓ(cos θ, sin θ) for unicycles,
    kept in Ω), then :meth:`control` filters the law's command and maps it to the robots' inputs, and
    :meth:`advance` integrates the true state over one integration step h.
    """

    def __init__(self, scenario):
        rb, law, tm = scenario.robots, scenario.law, scenario.time
        self.extent = tuple(scenario.workspace.extent)
        self.h = tm.dt / tm.substeps
        self.radius = rb.radius if rb is not None else 0.0
        self.unicycle = rb is not None and rb.unicycle
        self.noise = rb.position_noise if rb is not None else 0.0
        self.lookahead = rb.lookahead if self.unicycle else 0.0
        self.limits = (Limits(v_max=rb.v_max, omega_max=rb.omega_max, lookahead=rb.lookahead) if self.unicycle
                       else Limits(u_max=law.u_max))
        kind = scenario.safety_filter
        self.filter = None
        if kind != "none":
            gamma = scenario.safety.gamma if scenario.safety.gamma is not None else 1.0 / self.h
            radius = self.radius
            if self.unicycle:
                # the look-ahead point stays within ½h²ω_max·U of p_ℓ + u h over a step (eq. 9.3 with (v, ω)
                # held); a safety radius r + ℓ + that error (spread over 1/(γh) steps) keeps the centres 2r apart
                error = 0.5 * self.h ** 2 * rb.omega_max * self.limits.speed_bound()
                radius = self.radius + self.lookahead + error / min(1.0, gamma * self.h)
            # the filter sees measured positions: 3σ more radius keeps noisy robots apart all but rarely
            radius += 3.0 * self.noise
            self.filter = SafetyFilter(kind, radius, self.extent, self.h, gamma, self.limits, scenario.safety.range)

    @property
    def points_differ(self) -> bool:
        """Whether the law steers points other than the true centres (look-ahead points or noisy ones)."""
        return self.unicycle or self.noise > 0

    def initial_state(self, positions: np.ndarray, headings: np.ndarray | None) -> np.ndarray:
        return np.column_stack([positions, headings]) if self.unicycle else positions

    def law_points(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The points the law and the cells use: p̂_i = p_i + ε_i (ε_i ~ N(0, σ²I) from ``rng``), then the
        look-ahead point of a unicycle (eq. 9.3), projected into Ω."""
        p = state[:, :2]
        if self.noise > 0:
            p = p + rng.normal(0.0, self.noise, size=p.shape)
        if self.unicycle:
            p = lookahead_points(p, state[:, 2], self.lookahead)
        if self.points_differ:
            x0, x1, y0, y1 = self.extent
            p = np.column_stack([np.clip(p[:, 0], x0, x1), np.clip(p[:, 1], y0, y1)])
        return p

    def control(self, state: np.ndarray, points: np.ndarray, u0: np.ndarray) -> Control:
        """The law's command u⁰ for ``points`` → filtered velocity u and, for unicycles, (v, ω) within limits."""
        headings = state[:, 2] if self.unicycle else None
        filtered = self.filter.apply(points, u0, headings) if self.filter is not None else None
        u = filtered.u if filtered is not None else u0
        saturated = None
        v = omega = None
        if self.unicycle:
            dirs, bounds = self.limits.rows(headings, len(u0))
            saturated = np.any(np.abs(np.einsum("nkj,nj->nk", dirs, u0)) > bounds * (1 + 1e-12), axis=1)
            v, omega = unicycle_command(u, headings, self.lookahead)
            v = np.clip(v, -self.limits.v_max, self.limits.v_max)
            omega = np.clip(omega, -self.limits.omega_max, self.limits.omega_max)
            u = unicycle_velocity(v, omega, headings, self.lookahead)
        return Control(points=points, u0=u0, u=u, v=v, omega=omega, filtered=filtered, actuator_saturated=saturated)

    def advance(self, state: np.ndarray, control: Control, h: float) -> np.ndarray:
        """The true state after h: p + u h (single integrator), or the unicycle's exact arc."""
        if not self.unicycle:
            return state + control.u * h
        centres, headings = unicycle_step(state[:, :2], state[:, 2], control.v, control.omega, h)
        return np.column_stack([centres, headings])
