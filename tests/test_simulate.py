"""The simulation loop: Lyapunov behaviour, the thesis's outcomes (reduced resolution), records."""

import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

import kltaichi
from kltaichi.cells import VoronoiGrid
from kltaichi.laws import command
from kltaichi.objectives import evaluate
from kltaichi.scenario import load_scenario, scenario_from_dict
from kltaichi.simulate import ARRAYS, ROBOT_SERIES, Trajectory, project, simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
#: CI runs the thesis's experiments at h = 1 (resolution 150); the scenarios' resolution 600 by hand.
CI_RESOLUTION = 150


@pytest.fixture(scope="module", autouse=True)
def _init():
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))


def thesis(name, resolution=CI_RESOLUTION, **time):
    s = load_scenario(SCENARIOS / f"{name}.toml").with_overrides(resolution=resolution, t_end=time.get("t_end"))
    return s


@pytest.fixture(scope="module")
def runs():
    names = ("thesis_5_1", "thesis_5_2_1_coverage", "thesis_5_2_1_kl", "thesis_5_2_1_multi")
    return {name: simulate(thesis(name)) for name in names}


def test_record_shapes(runs):
    tr = runs["thesis_5_2_1_multi"]
    T, n = 751, 8
    need_more = {"wall_distance", "min_wall_distance", "outside_count", "obstacle_pushes", "inside_obstacle",
                 *ROBOT_SERIES}  # a geometry, obstacles, robots
    assert set(ARRAYS) - need_more <= set(tr.arrays) and not set(ROBOT_SERIES) & set(tr.arrays)
    assert tr.positions.shape == (T, n, 2) and tr.velocities.shape == (T, n, 2)
    for key in ("t", "H", "D", "J", "dJdt", "min_pair_distance"):
        assert tr.arrays[key].shape == (T,)
    for key in ("dist_cH", "dist_cD", "dist_ct", "saturated"):
        assert tr.arrays[key].shape == (T, n)
    assert tr.Sigma_P.shape == (T, 2, 2) and tr.mu_d.shape == (T, 2)
    np.testing.assert_allclose(tr.positions[0], load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml")
                               .agents.initial_positions())
    np.testing.assert_allclose(tr.t[[0, -1]], [0.0, 150.0])
    np.testing.assert_allclose(tr.mu_d[-1], [80.0, 75.0])
    # row k is the state at t_k and the command there: p_{k+1} = Π_Ω(p_k + u_k Δt), explicit Euler
    np.testing.assert_array_equal(tr.positions[1:], np.stack([project(tr.positions[k] + tr.velocities[k] * 0.2,
                                                                      (0, 150, 0, 150)) for k in range(T - 1)]))
    np.testing.assert_allclose(tr.mu_P, tr.positions.mean(axis=1), rtol=1e-13)


def test_autonomous_J_decreases_every_step(runs):
    """5.1 (autonomous law 4.28, static target): J is a Lyapunov function, decreasing at every step."""
    J = runs["thesis_5_1"].J
    assert np.all(np.diff(J) < 0)
    assert J[-1] < 0.01 * J[0]


@pytest.mark.parametrize("name", ["thesis_5_2_1_coverage", "thesis_5_2_1_multi"])
def test_non_autonomous_J_non_increasing(runs, name):
    """Non-autonomous law (4.30–4.31): J̇ = −kΣ‖c̃_i − p_i‖² ≤ 0; with Euler, J never rises by more
    than the O(Δt²) step error (10⁻⁵ J₀)."""
    J = runs[name].J
    assert np.max(np.diff(J)) <= 1e-5 * J[0]
    assert J[-1] < 0.1 * J[0]


def test_kl_run_J_non_increasing_until_the_tracking_floor(runs):
    """KL control: J falls monotonically until D reaches Euler's tracking floor (~10⁻⁵ with Δt = 0.2 and a
    moving target), then fluctuates at the O(Δt²) level, never by more than 10⁻⁵ J₀."""
    tr = runs["thesis_5_2_1_kl"]
    dJ = np.diff(tr.J)
    far = tr.D[:-1] > 1e-3
    assert far[:10].all() and np.all(dJ[far] < 0)
    assert np.max(dJ) <= 1e-5 * tr.J[0]


def test_thesis_outcomes(runs):
    """docs/model.md §7: coverage ends with H ≈ 88 and D not converged; KL with D ≈ 0 and H ≈ 142;
    multi-objective with H near the coverage optimum and D near zero."""
    cov, kl, multi = (runs[k].summary() for k in ("thesis_5_2_1_coverage", "thesis_5_2_1_kl", "thesis_5_2_1_multi"))
    assert 84.0 < cov["H"] < 93.0
    assert cov["D"] > 0.05 and cov["mean_error"] > 2.0  # the moments do not match
    assert kl["D"] < 1e-3 and 136.0 < kl["H"] < 150.0
    assert multi["H"] < 1.02 * cov["H"] and multi["D"] < 2e-3
    assert multi["mean_dist_ct"] < 1.0  # at the stationary points c̃_i
    assert cov["saturation_count"] > 0  # the speed limit acted (far agents' 1/m_i speeds)
    s51 = runs["thesis_5_1"].summary()
    assert s51["D"] < 1e-3 and s51["mean_dist_ct"] < 0.1


def test_non_autonomous_step_matches_lemma_1_to_first_order():
    """J_{k+1} − J_k = −kΔt Σ‖c̃_i − p_i‖² + O(Δt²): the relative error halves with Δt."""
    s = thesis("thesis_5_2_1_multi", resolution=600)
    grid = VoronoiGrid(s.workspace.extent, 600)
    sched = s.target.schedule()
    p = s.agents.initial_positions()
    law = s.law

    def J(q, t):
        tg = sched.at(t)
        return evaluate(q, grid.integrate(q, tg.mean, tg.cov, tg.mean_rate, tg.cov_rate, with_labels=False), tg,
                        law.alpha, law.beta)

    obj = J(p, 0.0)
    cmd = command(law.kind, obj, p, law.gain)
    errors = []
    for dt in (0.02, 0.01, 0.005):
        predicted = -law.gain * dt * np.sum((obj.combined_point - p) ** 2)
        actual = J(p + cmd.u * dt, dt).J - obj.J
        errors.append(abs(actual - predicted) / abs(predicted))
    assert errors[-1] < 0.05
    for a, b in zip(errors, errors[1:]):
        assert 1.5 < a / b < 2.7  # first order in Δt


def test_agents_stay_in_the_workspace():
    """A target against the wall pushes agents outward; projection keeps them in Ω."""
    with open(SCENARIOS / "thesis_5_2_1_multi.toml", "rb") as f:
        d = tomllib.load(f)
    d["target"] = {"kind": "static", "start": {"mean": [148.0, 75.0], "sigma_x": 30.0, "sigma_y": 30.0}}
    d["workspace"]["resolution"] = 100
    d["time"]["t_end"] = 20.0
    d["law"]["u_max"] = 50.0
    tr = simulate(scenario_from_dict(d))
    x, y = tr.positions[..., 0], tr.positions[..., 1]
    assert x.min() >= 0 and x.max() <= 150 and y.min() >= 0 and y.max() <= 150
    assert x.max() > 140  # they did go to the wall
    np.testing.assert_array_equal(project(np.array([[-1.0, 5.0], [151.0, 200.0]]), (0, 150, 0, 150)),
                                  [[0.0, 5.0], [150.0, 150.0]])


def test_trajectory_round_trip(runs, tmp_path):
    tr = runs["thesis_5_1"]
    tr.save(tmp_path / "run")
    files = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert files == ["metrics.csv", "scenario.toml", "summary.json", "trajectory.h5"]  # no temp files left
    back = Trajectory.load(tmp_path / "run")
    assert back.scenario == tr.scenario
    for key, value in tr.arrays.items():
        np.testing.assert_array_equal(back.arrays[key], value)
    header = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["t", "H", "D", "J"]


@pytest.mark.slow
def test_scale_500_converges_reduced():
    """scale_500 at h = 0.5 and t_end = 40 s: the agents settle towards their stationary points and D
    falls by orders of magnitude (the full run is reported by hand)."""
    tr = simulate(thesis("scale_500", resolution=300, t_end=40.0))
    assert tr.positions.shape[1] == 500
    assert np.median(tr.dist_ct[-1]) < 0.2 * np.median(tr.dist_ct[0])
    assert tr.D[-1] < 1e-2 * tr.D[0]
    assert np.max(np.diff(tr.J)) <= 1e-5 * tr.J[0]


def test_closest_pair_distance_is_exact():
    """Against brute force, including coincident agents and agents whose cells hold no pixel."""
    from kltaichi.simulate import closest_pair_distance

    rng = np.random.default_rng(11)
    for n in (2, 3, 10, 300):
        p = rng.uniform(0, 150, size=(n, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(n, np.inf))
        assert closest_pair_distance(p) == pytest.approx(d.min(), rel=1e-15)
    assert closest_pair_distance(np.array([[10.0, 10.0], [10.0, 10.0], [50.0, 50.0]])) == 0.0
    assert closest_pair_distance(np.array([[10.0, 10.0], [10.1, 10.0], [10.05, 10.0], [80.0, 80.0]])) == \
        pytest.approx(0.05)


# ---------------------------------------------------------------------------------------------- step API, sub-steps
def test_step_api_equals_simulate_bit_for_bit():
    from kltaichi.simulate import Simulation

    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml").with_overrides(resolution=150, t_end=6.0)
    whole = simulate(s)
    sim = Simulation(s)
    first = sim.step()
    np.testing.assert_array_equal(first["positions"], whole.positions[0])
    assert sim.k == 1 and sim.t == pytest.approx(0.2)
    part = sim.run(until=3.0)
    assert len(part.t) == 16 and sim.t == pytest.approx(3.2)
    rest = sim.run()
    assert sim.done and len(rest.t) == len(whole.t)
    for key, value in whole.arrays.items():
        np.testing.assert_array_equal(rest.arrays[key], value, err_msg=key)
    with pytest.raises(RuntimeError, match="the run ended at step 30"):
        sim.step()


def test_step_api_takes_measured_positions():
    from kltaichi.simulate import Simulation

    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml").with_overrides(resolution=150, t_end=2.0)
    sim = Simulation(s)
    sim.step()
    measured = sim.positions + 0.5
    measured[0] = [-3.0, 40.0]  # outside Ω: kept inside, as the integrator does
    sim.positions = measured
    row = sim.step()
    assert row["positions"][0].tolist() == [0.0, 40.0]
    np.testing.assert_array_equal(row["positions"][1:], measured[1:])
    with pytest.raises(ValueError, match="expected shape"):
        sim.positions = np.zeros((3, 2))
    with pytest.raises(ValueError, match="NaN"):
        sim.positions = np.full((8, 2), np.nan)


def test_step_api_progress_counts_the_steps_it_takes(capsys):
    """run(until=t, progress=True) takes the steps up to t (t = k·Δt included, rounding aside), and its progress
    lines (stderr is not a terminal: one per tenth) count those steps, not the run's; until beyond t_end stops at
    the end."""
    from kltaichi.simulate import Simulation

    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml").with_overrides(resolution=150, t_end=2.0)
    sim = Simulation(s)
    sim.step()
    capsys.readouterr()
    part = sim.run(until=1.0, progress=True)  # steps 1..5 (t = 0.2 .. 1.0)
    assert sim.k == 6 and len(part.t) == 6
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines and all(line.startswith("thesis_5_2_1_multi: 8 agents, 10 steps: ") for line in lines)
    assert "100% (5/5)" in lines[-1] and "(1/5)" in lines[0]
    rest = sim.run(until=1e9)
    assert sim.done and len(rest.t) == 11 and capsys.readouterr().err == ""  # no progress unless asked


def test_a_trajectory_gives_its_series_as_attributes():
    """tr.J is tr.arrays["J"]; an unknown name is an AttributeError naming it (so getattr's default and hasattr
    work), also on an object whose arrays are not set yet (copy and pickle create such objects)."""
    import copy
    import pickle

    from kltaichi.simulate import Trajectory

    tr = Trajectory(arrays={"J": np.arange(3.0)}, scenario=None)
    assert tr.J is tr.arrays["J"] and not hasattr(tr, "H") and getattr(tr, "H", "none") == "none"
    with pytest.raises(AttributeError, match="^no_such_series$"):
        tr.no_such_series
    bare = Trajectory.__new__(Trajectory)
    assert getattr(bare, "J", "unset") == "unset"
    np.testing.assert_array_equal(copy.copy(tr).J, tr.J)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(tr)).J, tr.J)


def test_the_exceptions_say_where_and_why():
    """RunInterrupted names the signal and the step of the steps; Diverged the step and the reason."""
    import signal

    from kltaichi.simulate import Diverged, RunInterrupted

    stop = RunInterrupted(signal.SIGTERM, 12, 150, Path("out"))
    assert str(stop) == "interrupted by SIGTERM at step 12 of 150" and stop.exit_status == 143
    assert str(RunInterrupted(signal.SIGINT, 3, 9, Path("out"))) == "interrupted by SIGINT at step 3 of 9"
    err = Diverged(7, "positions are not finite")
    assert str(err) == "the state diverged at step 7: positions are not finite" and (err.step, err.reason) == (
        7, "positions are not finite")


def test_substeps_shrink_the_rises_of_j_against_its_prediction():
    """scale_500's law with 100 agents: explicit Euler at Δt = 0.2 lets J rise where the law predicts dJ/dt < 0;
    sub-steps shrink the largest rise against the prediction (ΔJ − Δt·dJ/dt), and the summary reports it."""
    s = load_scenario(SCENARIOS / "scale_500.toml")
    gaps = []
    for sub in (1, 2, 4):
        t = s.with_overrides({"agents.count": 100, "law.alpha": 35.355, "time.substeps": sub}, resolution=200,
                             t_end=40.0)
        summary = simulate(t).summary()
        assert summary["J_rises_against_prediction"] > 0
        gaps.append(summary["largest_J_discrepancy"])
    assert gaps[0] > gaps[1] > gaps[2] > 0, gaps
    assert gaps[2] < 0.6 * gaps[0]
    one = simulate(load_scenario(SCENARIOS / "thesis_5_1.toml").with_overrides(resolution=150, t_end=4.0))
    assert one.summary()["J_rises_against_prediction"] == 0  # the autonomous law: J falls every step


def test_a_python_callable_can_be_the_target():
    """The scenario's own schedule passed as a callable gives the same run bit for bit; a rotating target
    written by hand runs, and its rates are checked against finite differences of the callable."""
    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml").with_overrides(resolution=150, t_end=4.0)
    schedule = s.schedule()

    def same(t):
        st = schedule.at(t)
        return st.mean, st.cov, st.mean_rate, st.cov_rate

    a, b = simulate(s), simulate(s, target=same)
    for key in a.arrays:
        np.testing.assert_array_equal(a.arrays[key], b.arrays[key], err_msg=key)

    def rotating(t, w=0.05):
        c, si = np.cos(w * t), np.sin(w * t)
        R, dR = np.array([[c, -si], [si, c]]), w * np.array([[-si, -c], [c, -si]])
        L = np.diag([20.0 ** 2, 8.0 ** 2])
        cov = R @ L @ R.T
        return [60 + t, 75.0], cov, [1.0, 0.0], dR @ L @ R.T + R @ L @ dR.T

    for t in (0.0, 1.0, 3.3):
        e = 1e-6
        fd = (np.asarray(rotating(t + e)[1]) - np.asarray(rotating(t - e)[1])) / (2 * e)
        np.testing.assert_allclose(rotating(t)[3], fd, rtol=1e-6, atol=1e-6)
    tr = simulate(s, target=rotating)
    np.testing.assert_allclose(tr.Sigma_d[-1], rotating(4.0)[1])
    with pytest.raises(ValueError, match=r"target\(0\): cov must be symmetric positive definite"):
        simulate(s, target=lambda t: ([75.0, 75.0], [[1.0, 2.0], [2.0, 1.0]]))


def test_step_api_uses_the_grid_and_the_target_it_is_given():
    """simulate(scenario, grid=..., target=...) and Simulation(scenario, grid, target) integrate on the grid passed
    (every call goes to it) and follow the callable target (the record's μ_d, Σ_d are the callable's), not the
    scenario's own."""
    from kltaichi.reference import ReferenceGrid
    from kltaichi.simulate import Simulation

    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml").with_overrides(resolution=48, t_end=0.8)

    class Counting(ReferenceGrid):
        calls = 0

        def integrate(self, *args, **kwargs):
            Counting.calls += 1
            return super().integrate(*args, **kwargs)

    mean, cov = np.array([60.0, 80.0]), np.array([[150.0, 20.0], [20.0, 90.0]])
    fixed = lambda t: (mean, cov, np.zeros(2), np.zeros((2, 2)))  # noqa: E731
    for make in (lambda g: simulate(s, grid=g, target=fixed), lambda g: Simulation(s, g, fixed).run()):
        Counting.calls = 0
        grid = Counting(s.workspace.extent, s.workspace.resolution)
        tr = make(grid)
        rows = len(np.asarray(tr.t))
        assert rows == 5 and Counting.calls >= rows - 1
        np.testing.assert_array_equal(np.asarray(tr.mu_d), np.tile(mean, (rows, 1)))
        np.testing.assert_array_equal(np.asarray(tr.Sigma_d), np.tile(cov, (rows, 1, 1)))
