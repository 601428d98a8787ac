"""Key-frame target schedules (kltaichi.targets.KeyframeSchedule, `kind = "keyframes"`): exact rates against
finite differences, a turning target that keeps its semi-axes, smoothstep at rest at its key frames, and the
scenario checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from kltaichi.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from kltaichi.targets import Keyframe, KeyframeSchedule

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
FRAMES = (Keyframe(0.0, (50.0, 50.0), semi_axes=(40.0, 15.0), angle=0.0),
          Keyframe(20.0, (100.0, 90.0), semi_axes=(40.0, 15.0), angle=120.0),
          Keyframe(30.0, (75.0, 75.0), sigma_x=12.0, sigma_y=9.0, rho=0.3))


@pytest.mark.parametrize("interpolation", ["linear", "smoothstep"])
def test_rates_match_finite_differences(interpolation):
    schedule = KeyframeSchedule(FRAMES, interpolation)
    for t in (0.5, 7.3, 13.0, 19.9, 20.4, 26.0, 29.5):
        e = 1e-5
        lo, hi, at = schedule.at(t - e), schedule.at(t + e), schedule.at(t)
        np.testing.assert_allclose(at.mean_rate, (hi.mean - lo.mean) / (2 * e), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(at.cov_rate, (hi.cov - lo.cov) / (2 * e), rtol=1e-6, atol=1e-6)


def test_a_turning_target_keeps_its_semi_axes_and_holds_outside_its_span():
    schedule = KeyframeSchedule(FRAMES[:2], "linear")
    scale = math.sqrt(-2 * math.log(1 - 0.95))
    for t in np.linspace(0.0, 19.9, 17):
        st = schedule.at(float(t))
        semi = np.sqrt(np.linalg.eigvalsh(st.cov)) * scale
        np.testing.assert_allclose(semi, [15.0, 40.0], rtol=1e-12)  # the shape is kept while it turns
    # it turns by 120° the shorter way (−60° modulo 180°): the major axis at t = 10 s is at −30°
    values, vectors = np.linalg.eigh(schedule.at(10.0).cov)
    angle = math.degrees(math.atan2(vectors[1, 1], vectors[0, 1])) % 180.0
    assert angle == pytest.approx(150.0)
    before, after = schedule.at(-5.0), schedule.at(25.0)
    assert np.all(before.mean_rate == 0) and np.all(after.cov_rate == 0)
    np.testing.assert_allclose(after.mean, [100.0, 90.0])


def test_smoothstep_is_at_rest_at_every_key_frame():
    schedule = KeyframeSchedule(FRAMES, "smoothstep")
    for t in (1e-9, 20.0 - 1e-9, 20.0 + 1e-9, 30.0 - 1e-9):
        st = schedule.at(t)
        assert np.abs(st.mean_rate).max() < 1e-6 and np.abs(st.cov_rate).max() < 1e-5
    linear = KeyframeSchedule(FRAMES, "linear").at(10.0)
    assert np.abs(linear.mean_rate).max() > 1.0


def _scenario(frames, interpolation="linear") -> dict:
    d = scenario_to_dict(load_scenario(SCENARIOS / "rotating_target.toml"))
    d["target"]["keyframes"] = frames
    d["target"]["interpolation"] = interpolation
    return d


def test_the_shipped_rotating_target_round_trips_and_runs():
    s = load_scenario(SCENARIOS / "rotating_target.toml")
    assert s.target.kind == "keyframes" and len(s.target.keyframes) >= 3
    assert scenario_from_dict(scenario_to_dict(s), name=s.name) == s
    from kltaichi.simulate import simulate

    tr = simulate(s.with_overrides(resolution=150, t_end=2.0))
    assert tr.info["status"] == "finished" and len(tr.t) == 11


@pytest.mark.parametrize("frames, message", [
    ([{"t": 0.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "at least two"),
    ([{"t": 5.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0},
      {"t": 5.0, "mean": [60.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "keyframes[1].t: 5.0 s does not come after"),
    ([{"t": 0.0, "mean": [50.0, 50.0], "semi_axes": [20.0, 10.0], "sigma_x": 3.0},
      {"t": 5.0, "mean": [60.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "give either semi_axes and angle"),
    ([{"t": 0.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0, "rho": 1.5},
      {"t": 5.0, "mean": [60.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "keyframes[0].rho"),
    ([{"t": 0.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0},
      {"t": 5.0, "mean": [60.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0, "spin": 1.0}], "keyframes[1].spin: unknown"),
    ([{"t": 0.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0},
      {"t": 5.0, "mean": [300.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "of the target's mass lies inside"),
])
def test_bad_key_frames_are_refused_with_one_line(frames, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")) as info:
        scenario_from_dict(_scenario(frames))
    assert "\n" not in str(info.value)
    with pytest.raises(ScenarioError, match="target.interpolation: must be one of"):
        scenario_from_dict(_scenario([{"t": 0.0, "mean": [50.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0},
                                      {"t": 5.0, "mean": [60.0, 50.0], "sigma_x": 10.0, "sigma_y": 10.0}], "cubic"))


def _reference_state(frames, t, confidence=0.95):
    """The key-frame schedule written out for frames given by semi-axes: (mean, Σ, μ̇, Σ̇), linear in the
    mean, the standard deviations and the angle (each leg turning the shorter way, modulo 180°), the rates
    one-sided from the right at a key frame, held with zero rates outside the span."""
    scale = math.sqrt(-2 * math.log(1 - confidence))
    times = [f[0] for f in frames]
    angles = [math.radians(frames[0][4])]
    for f in frames[1:]:
        turn = math.radians(f[4]) - angles[-1]
        turn = turn - math.pi * round(turn / math.pi)  # into [−90°, 90°]
        angles.append(angles[-1] + turn)

    def cov(s1, s2, th):
        R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        return R @ np.diag([s1 * s1, s2 * s2]) @ R.T

    if t < times[0] or t >= times[-1]:
        k = 0 if t < times[0] else len(frames) - 1
        f = frames[k]
        return np.array(f[1], float), cov(f[2] / scale, f[3] / scale, angles[k]), np.zeros(2), np.zeros((2, 2))
    i = max(k for k in range(len(times)) if times[k] <= t)
    (ta, ma, aa, ba, _), (tb, mb, ab, bb, _) = frames[i], frames[i + 1]
    tau = (t - ta) / (tb - ta)

    def state(u):
        return (np.array(ma, float) + u * (np.array(mb, float) - np.array(ma, float)),
                cov((aa + u * (ab - aa)) / scale, (ba + u * (bb - ba)) / scale,
                    angles[i] + u * (angles[i + 1] - angles[i])))

    mean, c = state(tau)
    e = 1e-6  # the rate by a one-sided difference in τ (exact for the mean, O(e) for Σ)
    m2, c2 = state(tau + e)
    return mean, c, (m2 - mean) / (e * (tb - ta)), (c2 - c) / (e * (tb - ta))


def test_three_key_frames_against_a_written_out_schedule():
    """Three legs starting at a non-zero angle (integer means): the state and rates at interior times, at
    each key frame (rates from the leg that starts there), before the start and after the end (the end frame,
    held, with rates of the right shapes), against :func:`_reference_state`."""
    frames = [(0.0, (40, 50), 30.0, 12.0, 20.0), (10.0, (60, 70), 24.0, 16.0, 75.0),
              (25.0, (90, 60), 36.0, 10.0, 170.0), (40.0, (70, 40), 20.0, 20.0, 30.0)]
    schedule = KeyframeSchedule(tuple(Keyframe(t, m, semi_axes=(a, b), angle=ang) for t, m, a, b, ang in frames))
    for t in (-3.0, 0.0, 4.0, 10.0, 17.5, 25.0, 33.0, 39.999, 40.0, 55.0):
        st = schedule.at(t)
        mean, cov, mean_rate, cov_rate = _reference_state(frames, t)
        assert st.mean.dtype == np.float64 and st.mean.shape == (2,)
        assert st.mean_rate.shape == (2,) and st.cov_rate.shape == (2, 2)
        np.testing.assert_allclose(st.mean, mean, rtol=1e-13, atol=1e-12, err_msg=f"t = {t}")
        np.testing.assert_allclose(st.cov, cov, rtol=1e-11, atol=1e-10, err_msg=f"t = {t}")
        np.testing.assert_allclose(st.mean_rate, mean_rate, rtol=1e-8, atol=1e-9, err_msg=f"t = {t}")
        np.testing.assert_allclose(st.cov_rate, cov_rate, rtol=1e-4, atol=1e-4, err_msg=f"t = {t}")
    assert np.abs(schedule.at(0.0).mean_rate).max() > 1.0  # the first leg's velocity, not the hold's zero
