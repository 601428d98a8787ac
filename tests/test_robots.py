"""Robots, not points (docs/model.md §9): neighbour pairs, the safety filter, unicycles, noise, and what a
testbed counts. Every constraint is checked independently of the solvers, over all n² pairs."""

from __future__ import annotations

import itertools
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from kltaichi import robots as R
from kltaichi.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from kltaichi.simulate import resume, run, simulate

sim = sys.modules["kltaichi.simulate"]
SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
EXTENT = (0.0, 30.0, 0.0, 30.0)


def separated(rng, n, radius, extent=EXTENT, gap=1.0):
    """n centres at least 2r·gap apart and r inside the box (dart throwing, written independently)."""
    x0, x1, y0, y1 = extent
    pts = []
    while len(pts) < n:
        c = rng.uniform([x0 + radius, y0 + radius], [x1 - radius, y1 - radius])
        if all(np.hypot(*(c - q)) >= 2 * radius * gap for q in pts):
            pts.append(c)
    return np.array(pts)


def limited(rng, n, u_max):
    u = rng.normal(0.0, u_max, (n, 2))
    speed = np.hypot(u[:, 0], u[:, 1])
    return u * np.minimum(1.0, u_max / speed)[:, None]


def check_constraints(p, u, radius, gamma, h, u_max, extent=EXTENT, joint_tol=1e-7):
    """Every constraint of eq. 9.2, over all pairs and walls, without the filter's code."""
    x0, x1, y0, y1 = extent
    q = p + u * h
    sensing = 2 * radius + 2 * np.sqrt(2) * u_max * h  # pairs that can meet within a step under ‖u‖∞ ≤ u_max
    for i, j in itertools.combinations(range(len(p)), 2):
        before = np.sum((p[i] - p[j]) ** 2) - 4 * radius ** 2
        after = np.sum((q[i] - q[j]) ** 2) - 4 * radius ** 2
        if np.hypot(*(p[i] - p[j])) < sensing:  # the barrier condition binds the pairs within the range
            assert after >= (1 - gamma * h) * before - joint_tol, (i, j, before, after)
        assert np.hypot(*(q[i] - q[j])) >= 2 * radius * (1 - 1e-9)  # and no pair overlaps
    clear_before = np.stack([p[:, 0] - x0, x1 - p[:, 0], p[:, 1] - y0, y1 - p[:, 1]], axis=1) - radius
    clear_after = np.stack([q[:, 0] - x0, x1 - q[:, 0], q[:, 1] - y0, y1 - q[:, 1]], axis=1) - radius
    near = clear_before < sensing  # the walls within the range
    assert np.all(clear_after[near] >= (1 - gamma * h) * clear_before[near] - joint_tol)
    assert np.all(clear_after >= -1e-9)  # no robot leaves Ω
    assert np.all(np.abs(u) <= u_max * (1 + 1e-9))


# ---------------------------------------------------------------------------------------------- pairs
@pytest.mark.parametrize("seed", range(4))
def test_neighbour_pairs_are_every_close_pair(seed):
    rng = np.random.default_rng(seed)
    p = np.vstack([rng.uniform(0, 20, (60, 2)), rng.normal(5, 0.3, (40, 2)), [[5.0, 5.0], [5.0, 5.0]]])
    for reach in (0.2, 1.0, 3.7, 50.0):
        i, j = R.neighbour_pairs(p, reach)
        assert np.all(i < j)
        brute = {(a, b) for a, b in itertools.combinations(range(len(p)), 2) if np.hypot(*(p[a] - p[b])) < reach}
        assert set(zip(i.tolist(), j.tolist())) == brute and len(i) == len(brute)


def test_collision_and_boundary_counts():
    p = np.array([[1.0, 1.0], [2.5, 1.0], [10.0, 10.0], [29.5, 10.0]])
    assert R.collisions(p, 0.8) == 1  # 1.5 apart < 1.6
    assert R.collisions(p, 0.7) == 0
    assert R.boundary_violations(p, 0.8, EXTENT) == 1  # 29.5 + 0.8 > 30
    assert R.boundary_violations(p, 0.4, EXTENT) == 0


# ---------------------------------------------------------------------------------------------- the filter
@pytest.mark.parametrize("kind", ["centralised", "decentralised"])
@pytest.mark.parametrize("seed", range(3))
def test_filter_output_satisfies_every_constraint(kind, seed):
    rng = np.random.default_rng(seed)
    radius, h, u_max = 1.0, 0.2, 5.0
    gamma = [1.0 / h, 2.0, 0.5][seed]
    p = separated(rng, 40, radius, gap=1.02)
    u0 = limited(rng, 40, u_max)
    out = R.SafetyFilter(kind, radius, EXTENT, h, gamma, R.Limits(u_max=u_max)).apply(p, u0)
    assert out.slack == 0.0
    assert out.intervention.max() > 0  # the case is not trivial
    check_constraints(p, out.u, radius, gamma, h, u_max)
    np.testing.assert_allclose(out.intervention, np.hypot(*(out.u - u0).T))


@pytest.mark.parametrize("kind", ["centralised", "decentralised"])
def test_filter_returns_the_command_unchanged_when_nothing_binds(kind):
    rng = np.random.default_rng(5)
    p = separated(rng, 12, 0.2, gap=8.0)
    u0 = limited(rng, 12, 1.0)
    out = R.SafetyFilter(kind, 0.2, EXTENT, 0.2, 5.0, R.Limits(u_max=1.0)).apply(p, u0)
    np.testing.assert_array_equal(out.u, u0)
    assert out.intervention.max() == 0.0 and out.slack == 0.0


def test_decentralised_halves_are_feasible_for_the_joint_constraints():
    rng = np.random.default_rng(11)
    radius, h, gamma = 1.0, 0.2, 5.0
    p = separated(rng, 60, radius, gap=1.01)
    u0 = limited(rng, 60, 6.0)
    u = R.SafetyFilter("decentralised", radius, EXTENT, h, gamma, R.Limits(u_max=6.0)).apply(p, u0).u
    R_ = radius * (1 + R.SAFETY_MARGIN)
    for i, j in itertools.combinations(range(len(p)), 2):
        d = p[i] - p[j]
        barrier = d @ d - 4 * R_ ** 2
        # each robot's half: 2dᵀu_i ≥ −½γh_ij and −2dᵀu_j ≥ −½γh_ij, so their sum holds
        if np.hypot(*d) < 2 * R_ + 2 * np.sqrt(2) * 6.0 * h:
            assert 2 * d @ u[i] >= -0.5 * gamma * barrier - 1e-9
            assert -2 * d @ u[j] >= -0.5 * gamma * barrier - 1e-9
        assert 2 * d @ (u[i] - u[j]) >= -gamma * barrier - 1e-9


def _exact_projection(A, b, u0, candidates):
    """The least change x of u0 with A x ≥ b, by exact active-set enumeration over the rows ``candidates``.

    For a strictly convex QP the KKT conditions are sufficient: a point with A_S x = b_S for a set S of rows,
    x − u0 = A_Sᵀλ with λ ≥ 0 (stationarity, dual feasibility), A x ≥ b on every row (primal feasibility) and
    λ = 0 off S (complementary slackness) is the unique optimum, however S was found. Every subset of the
    candidate rows is tried, smallest first, with NumPy's direct solves: no iterative solver, so nothing here can
    fail to converge. Returns (x, S, λ), or None when no subset of the candidates satisfies the conditions.
    """
    for size in range(len(candidates) + 1):
        for S in itertools.combinations(candidates, size):
            S = list(S)
            if S:
                M = A[S] @ A[S].T
                if np.linalg.matrix_rank(M) < len(S):
                    continue
                lam = np.linalg.solve(M, b[S] - A[S] @ u0)
                x = u0 + A[S].T @ lam
            else:
                lam, x = np.zeros(0), u0.copy()
            if np.all(lam >= -1e-12) and np.all(A @ x >= b - 1e-9 * (1 + np.abs(b))):
                return x, S, lam
    return None


def test_centralised_is_the_least_change_the_optimality_conditions_give():
    """The centralised filter's u against the QP of eq. 9.2 solved exactly: rows written here (every pair, every
    wall, the actuator bounds), the optimum found by active-set enumeration and certified by its KKT conditions
    (:func:`_exact_projection`), not by a third-party iterative solver, whose convergence would decide the test."""
    rng = np.random.default_rng(2)
    radius, h, gamma, u_max = 1.0, 0.2, 5.0, 4.0
    n = 6
    p = separated(rng, n, radius, extent=(0, 8, 0, 8), gap=1.05)
    u0 = limited(rng, n, u_max)
    out = R.SafetyFilter("centralised", radius, (0, 8, 0, 8), h, gamma, R.Limits(u_max=u_max)).apply(p, u0)
    R_ = radius * (1 + R.SAFETY_MARGIN)
    A, b = [], []
    for i, j in itertools.combinations(range(n), 2):  # 2dᵀ(u_i − u_j) ≥ −γ(‖d‖² − 4R²)
        d = p[i] - p[j]
        row = np.zeros(2 * n)
        row[2 * i:2 * i + 2], row[2 * j:2 * j + 2] = 2 * d, -2 * d
        A.append(row)
        b.append(-gamma * (d @ d - 4 * R_ ** 2))
    for k in range(n):
        for axis in (0, 1):
            for sign, clear in ((1.0, p[k, axis] - 0 - R_), (-1.0, 8 - p[k, axis] - R_)):  # walls
                row = np.zeros(2 * n)
                row[2 * k + axis] = sign
                A.append(row)
                b.append(-gamma * clear)
                A.append(row.copy())  # the actuator bound ±u_k,a ≥ −u_max
                b.append(-u_max)
    A, b = np.array(A), np.array(b)
    u = out.u.ravel()
    assert np.all(A @ u >= b - 1e-6)  # primal feasibility of the filter's answer, to the solver's tolerance
    # the candidates: rows the filter's answer holds nearly tight (ADMM's error is far below 1e-3)
    candidates = [r for r in range(len(b)) if A[r] @ u - b[r] <= 1e-3 * (1 + abs(b[r]))]
    assert 0 < len(candidates) <= 14  # the case is not trivial, and the enumeration stays small
    exact = _exact_projection(A, b, u0.ravel(), candidates)
    assert exact is not None, "no subset of the nearly active rows satisfies the KKT conditions"
    x, active, lam = exact
    assert len(active) > 0 and np.all(lam > 0)
    np.testing.assert_allclose(u, x, atol=1e-5)


def test_half_plane_projection_against_enumeration():
    """The incremental solver against the KKT enumeration: the optimum is the target, a projection onto one
    line, or a vertex of two; the nearest feasible candidate."""
    rng = np.random.default_rng(4)
    r, m = 300, 6
    A = rng.normal(size=(r, m, 2))
    B = rng.normal(size=(r, m)) - 0.5
    target = rng.normal(scale=2.0, size=(r, 2))
    x, ok = R._half_plane_projection(A, B, target)
    for s in range(r):
        a, b, t = A[s], B[s], target[s]
        cands = [t] + [t + a[k] * (b[k] - a[k] @ t) / (a[k] @ a[k]) for k in range(m)]
        for k, l in itertools.combinations(range(m), 2):
            M = np.array([a[k], a[l]])
            if abs(np.linalg.det(M)) > 1e-12:
                cands.append(np.linalg.solve(M, [b[k], b[l]]))
        feas = [c for c in cands if np.all(a @ c >= b - 1e-9)]
        if not feas:
            assert not ok[s]
            continue
        best = min(feas, key=lambda c: np.sum((c - t) ** 2))
        assert ok[s]
        np.testing.assert_allclose(x[s], best, atol=1e-8)


def _normalised_rows(f, p, extent):
    """The safety rows of filter f at p, as (A [m, 2n], b [m]) normalised to unit length, written here."""
    n = len(p)
    R_ = f.radius
    A, b = [], []
    for i, j in itertools.combinations(range(n), 2):
        d = p[i] - p[j]
        if np.hypot(*d) < f.reach:
            row = np.zeros(2 * n)
            row[2 * i:2 * i + 2], row[2 * j:2 * j + 2] = 2 * d, -2 * d
            A.append(row)
            b.append(-f.gamma * (d @ d - 4 * R_ ** 2))
    x0, x1, y0, y1 = extent
    for k in range(n):
        for axis, sign, wall in ((0, 1.0, x0), (0, -1.0, x1), (1, 1.0, y0), (1, -1.0, y1)):
            clear = sign * (p[k, axis] - wall) - R_
            if clear < f.reach:
                row = np.zeros(2 * n)
                row[2 * k + axis] = sign
                A.append(row)
                b.append(-f.gamma * clear)
    A, b = np.array(A), np.array(b)
    norm = np.linalg.norm(A, axis=1)
    norm[norm == 0] = 1.0
    return A / norm[:, None], b / norm


@pytest.mark.parametrize("seed", range(3))
def test_infeasible_centralised_steps_take_the_least_uniform_slack(seed):
    """Overlapping robots in a box too small to part them within the limits: the relaxed QP's u satisfies every
    normalised safety row relaxed by the reported slack, the limits hold, and the slack is the least uniform
    relaxation to 1%.

    The least slack s* = min s over A u + s ≥ b, |u| ≤ 1, s ≥ 0 is bounded below by weak duality: for any y ≥ 0
    with Σy ≤ 1, s* ≥ yᵀb − ‖Aᵀy‖₁. The multipliers y come from SciPy's LP solver, but the bound is computed
    here and holds whatever the solver did, so a solver that stops early can only make the test stricter, never
    pass a wrong slack; the filter's (u, slack) being feasible gives s* ≤ slack."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(seed)
    n = 12
    p = rng.uniform(0.3, 4.7, (n, 2))
    u0 = rng.normal(size=(n, 2)) * 3
    f = R.SafetyFilter("centralised", 0.5, (0, 5, 0, 5), 0.1, 10.0, R.Limits(u_max=1.0))
    A, b = _normalised_rows(f, p, (0, 5, 0, 5))
    out = f.apply(p, u0)
    assert out.slack > 0
    assert np.all(np.abs(out.u) <= 1.0 + 1e-9)
    assert np.max(b - A @ out.u.ravel()) <= out.slack + 1e-7
    c = np.zeros(2 * n + 1)
    c[-1] = 1.0
    lp = linprog(c, A_ub=-np.hstack([A, np.ones((len(A), 1))]), b_ub=-b, bounds=[(-1, 1)] * (2 * n) + [(0, None)])
    y = np.maximum(-lp.ineqlin.marginals, 0.0)  # the dual of the rows −(A u + s) ≤ −b
    y /= max(1.0, y.sum())
    lower = y @ b - np.abs(A.T @ y).sum()  # weak duality: s* ≥ yᵀb − ‖Aᵀy‖₁
    assert lower > 0
    assert out.slack <= 1.01 * lower + 1e-7


def test_coincident_robots_are_infeasible_and_relaxed():
    p = np.array([[10.0, 10.0], [10.0, 10.0], [20.0, 20.0]])
    for kind in ("centralised", "decentralised"):
        out = R.SafetyFilter(kind, 1.0, EXTENT, 0.2, 5.0, R.Limits(u_max=1.0)).apply(p, np.zeros((3, 2)))
        assert out.slack > 0 and np.all(np.isfinite(out.u))


def test_crowding_relaxes_with_a_recorded_slack():
    """Robots already overlapping (measured with noise, say) in a corner: the barrier asks more than the
    actuators allow; the filter relaxes it, records the slack and still returns limited velocities."""
    p = np.array([[1.0, 1.0], [1.5, 1.0], [1.0, 1.5]])
    u0 = np.zeros((3, 2))
    for kind in ("centralised", "decentralised"):
        out = R.SafetyFilter(kind, 1.0, EXTENT, 0.2, 5.0, R.Limits(u_max=0.5)).apply(p, u0)
        assert out.slack > 0
        assert np.all(np.abs(out.u) <= 0.5 + 1e-9) and np.all(np.isfinite(out.u))


# ---------------------------------------------------------------------------------------------- unicycles
def test_unicycle_mapping_moves_the_lookahead_point_with_u():
    """d/dt p_ℓ = u under (v, ω) of eq. 9.3, by central differences of the exact unicycle step."""
    rng = np.random.default_rng(8)
    c, theta = rng.uniform(0, 10, (50, 2)), rng.uniform(-np.pi, np.pi, 50)
    u, ell = rng.normal(size=(50, 2)), 0.7
    v, omega = R.unicycle_command(u, theta, ell)
    eps = 1e-5
    plus = R.lookahead_points(*R.unicycle_step(c, theta, v, omega, eps), ell)
    minus = R.lookahead_points(*R.unicycle_step(c, theta, v, omega, -eps), ell)
    np.testing.assert_allclose((plus - minus) / (2 * eps), u, atol=1e-8)
    np.testing.assert_allclose(R.unicycle_velocity(v, omega, theta, ell), u, atol=1e-12)


def test_unicycle_step_is_the_exact_arc():
    """Against RK4 of ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω with many small steps (and ω → 0)."""
    rng = np.random.default_rng(9)
    c, theta = rng.uniform(0, 10, (20, 2)), rng.uniform(-np.pi, np.pi, 20)
    v, omega = rng.normal(size=20), np.concatenate([rng.normal(size=18), [0.0, 1e-9]])
    h = 0.3
    got_c, got_t = R.unicycle_step(c, theta, v, omega, h)
    state = np.column_stack([c, theta])

    def f(s):
        return np.column_stack([v * np.cos(s[:, 2]), v * np.sin(s[:, 2]), omega])

    dt = h / 2000
    for _ in range(2000):
        k1 = f(state); k2 = f(state + dt / 2 * k1); k3 = f(state + dt / 2 * k2); k4 = f(state + dt * k3)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(got_c, state[:, :2], atol=1e-10)
    np.testing.assert_allclose(np.cos(got_t), np.cos(state[:, 2]), atol=1e-10)


# ---------------------------------------------------------------------------------------------- runs
def small_robots(**changes) -> dict:
    d = scenario_to_dict(load_scenario(SCENARIOS / "robots_50_unicycle.toml"))
    d["workspace"]["resolution"] = 150
    d["agents"]["count"] = 24
    d["time"]["t_end"] = 8.0
    d["output"].update(video=False, figures=False)
    for key, value in changes.items():
        section, name = key.split(".")
        d.setdefault(section, {})[name] = value
    return d


@pytest.mark.parametrize("model, kind", [("single-integrator", "centralised"), ("single-integrator", "decentralised"),
                                         ("unicycle", "centralised"), ("unicycle", "decentralised")])
def test_filtered_runs_have_no_collisions_and_stay_inside(model, kind):
    d = small_robots(**{"safety.filter": kind, "robots.radius": 1.5, "law.u_max": 10.0})
    if model == "single-integrator":
        d["robots"] = {"radius": 1.5, "model": model}
    tr = simulate(scenario_from_dict(d))
    assert tr.info["status"] == "finished"
    assert np.all(tr.collision_count == 0) and np.all(tr.boundary_violations == 0)
    assert np.min(tr.min_pair_distance) >= 3.0
    assert tr.filter_intervention_max.max() > 0  # the filter acted
    if model == "unicycle":
        assert tr.headings.shape == tr.unicycle_v.shape == (len(tr.t), 24)
        assert np.all(np.abs(tr.unicycle_v) <= 10.0 + 1e-9) and np.all(np.abs(tr.unicycle_omega) <= 2.0 + 1e-9)
        # the law steers the look-ahead points
        ell = d["robots"]["lookahead"]
        np.testing.assert_allclose(tr.law_positions[0], R.lookahead_points(tr.positions[0], tr.headings[0], ell))
    summary = tr.summary()
    assert summary["collisions"] == 0 and summary["boundary_violations"] == 0
    assert summary["min_pair_distance_over_2r"] >= 1.0


def test_without_the_filter_the_same_robots_collide():
    """The case above is a real test: unfiltered, these robots overlap."""
    d = small_robots(**{"safety.filter": "none", "robots.radius": 1.5, "law.u_max": 10.0})
    d["robots"] = {"radius": 1.5, "model": "single-integrator"}
    tr = simulate(scenario_from_dict(d))
    assert tr.collision_count.sum() > 0
    # counted independently: pairs closer than 2r in every recorded row
    brute = sum(int(np.sum(np.triu(np.linalg.norm(p[:, None] - p[None, :], axis=-1) < 3.0, 1)))
                for p in np.asarray(tr.positions))
    assert brute == tr.collision_count.sum()


def test_noise_is_reproducible_from_the_seed():
    d = small_robots(**{"robots.position_noise": 0.3, "safety.filter": "none"})
    a, b = simulate(scenario_from_dict(d)), simulate(scenario_from_dict(d))
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.law_positions, b.law_positions)
    d["agents"]["seed"] = 4
    c = simulate(scenario_from_dict(d))
    assert not np.array_equal(a.law_positions[1:], c.law_positions[1:])
    # the law saw p + ε (+ the look-ahead): ε has the scenario's σ
    ell = d["robots"]["lookahead"]
    eps = a.law_positions - R.lookahead_points(a.positions, a.headings, ell)
    assert 0.25 < np.std(eps) < 0.35


def test_random_unicycle_starts_put_lookahead_points_outside_the_safety_radius():
    """Whatever the headings, filtered unicycles start with their look-ahead points 2R apart and R inside Ω."""
    from kltaichi.robots import Fleet

    s = load_scenario(SCENARIOS / "robots_50_unicycle.toml")
    fleet = Fleet(s)
    look = R.lookahead_points(s.initial_positions(), s.initial_headings(), s.robots.lookahead)
    R_ = fleet.filter.radius
    assert len(R.neighbour_pairs(look, 2 * R_)[0]) == 0
    assert R.boundary_violations(look, R_, s.workspace.extent) == 0


@pytest.mark.parametrize("changes", [{"robots.position_noise": 0.2},
                                     {"agents.count": 150, "robots.model": "single-integrator"}],
                         ids=["unicycle-noise", "centralised-150"])
def test_a_robot_run_resumes_bit_for_bit(tmp_path, changes):
    """The state [x, y, θ], the noise generator and the centralised filter's warm start survive a checkpoint."""
    d = small_robots(**{k: v for k, v in changes.items() if k != "robots.model"})
    if changes.get("robots.model") == "single-integrator":
        d["robots"] = {"radius": 1.0, "model": "single-integrator"}
        d["law"]["u_max"] = 15.0
        d["agents"]["region"] = [5.0, 90.0, 5.0, 90.0]
    scenario = scenario_from_dict(d)
    full = run(scenario, tmp_path / "full")
    original = sim._Loop.step
    count = [0]

    def step(self, k, p):
        count[0] += 1
        if count[0] == 17:
            os.kill(os.getpid(), signal.SIGINT)
        return original(self, k, p)

    sim._Loop.step = step
    try:
        with pytest.raises(sim.RunInterrupted):
            run(scenario, tmp_path / "cut")
    finally:
        sim._Loop.step = original
    resumed = resume(tmp_path / "cut")
    for key in ("positions", "headings", "law_positions", "unicycle_omega", "velocities", "filter_intervention_max",
                "J"):
        if key in full.arrays:
            np.testing.assert_array_equal(np.asarray(resumed.arrays[key]), np.asarray(full.arrays[key]))


# ---------------------------------------------------------------------------------------------- refusals
def _message(d) -> str:
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(d)
    assert "\n" not in str(exc.value)
    return str(exc.value)


def test_scenario_refusals_name_the_field():
    base = scenario_to_dict(load_scenario(SCENARIOS / "thesis_5_2_2_tunnel_robots.toml"))
    d = {**base, "robots": {"radius": 10.0}}
    assert _message(d).startswith("agents.positions[") and "overlaps" in _message(d)
    d = {**base, "robots": {"radius": 0.0}}
    assert _message(d).startswith("safety.filter:")
    d = {**base, "law": {**base["law"]}}
    d["law"].pop("u_max")
    assert "law.u_max" in _message(d)
    d = {**base, "safety": {"filter": "centralised", "gamma": 10.0}}
    assert _message(d).startswith("safety.gamma:")
    d = {**base, "robots": {"radius": 1.0, "lookahead": 1.0}}
    assert _message(d).startswith("robots.lookahead:")
    d = {**base, "robots": {"radius": 1.0, "model": "unicycle", "v_max": 1.0, "omega_max": 1.0}}
    assert _message(d).startswith("robots.lookahead:")
    crowded = small_robots(**{"robots.radius": 3.0})
    crowded["agents"]["count"] = 400
    assert _message(crowded).startswith("agents.count:")


def test_safety_figure_plots_the_record(tmp_path):
    from kltaichi.figures import safety, write_figures

    d = small_robots(**{"safety.filter": "centralised", "robots.radius": 1.5, "law.u_max": 10.0})
    tr = simulate(scenario_from_dict(d))
    fig = safety(tr)
    top, middle, bottom = fig.axes
    np.testing.assert_allclose(top.lines[0].get_ydata(), tr.min_pair_distance / 3.0)
    np.testing.assert_allclose(top.lines[1].get_ydata(), [1.0, 1.0])
    np.testing.assert_allclose(middle.lines[0].get_ydata(), tr.filter_intervention_max)
    np.testing.assert_allclose(middle.lines[1].get_ydata(), tr.filter_intervention_mean)
    np.testing.assert_array_equal(bottom.lines[2].get_ydata(), tr.actuator_saturations)
    names = [p.name for p in write_figures(tr, tmp_path)]
    assert "safety.png" in names


def test_the_centralised_warm_start_is_part_of_the_state():
    """OSQP's answer depends (in the last bits) on its warm start, so a checkpoint keeps it: a filter restored
    from the JSON the checkpoint writes continues bit for bit, a cold one does not."""
    import json

    rng = np.random.default_rng(5)
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(6)), -1).reshape(-1, 2) * 1.2 + 1.0
    p = grid.astype(float)
    make = lambda: R.SafetyFilter("centralised", 0.5, EXTENT, 0.1, 10.0, R.Limits(u_max=3.0))  # noqa: E731
    running = make()
    commands = [(np.array([8.0, 5.0]) - p) + rng.normal(size=p.shape) for _ in range(30)]
    for u0 in commands[:10]:
        p = p + running.apply(p, u0).u * 0.1
    restored, cold = make(), make()
    restored._warm = np.array(json.loads(json.dumps(running._warm.tolist())))
    differs = 0
    for u0 in commands[10:]:
        a, b, c = running.apply(p, u0), restored.apply(p, u0), cold.apply(p, u0)
        np.testing.assert_array_equal(a.u, b.u)
        differs += not np.array_equal(a.u, c.u)
        cold._warm = None
        p = p + a.u * 0.1
    assert differs > 0
