"""Scenario files and the command line: validation (one test per kind of bad input), the shipped
files, and `kltaichi run` end to end as a subprocess."""

import dataclasses
import json
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cli_runner import cli, subprocess_cli
from kltaichi.scenario import (Law, Output, ScenarioError, Time, Workspace, dumps_toml, load_scenario,
                               scenario_from_dict, scenario_to_dict)

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
SHIPPED = ("thesis_5_1", "thesis_5_2_1_coverage", "thesis_5_2_1_kl", "thesis_5_2_1_multi", "scale_500")


def base():
    with open(SCENARIOS / "thesis_5_2_1_multi.toml", "rb") as f:
        return tomllib.load(f)


def run_cli(*args):
    """``kltaichi ARGS...`` in this process (tests/cli_runner.py): what it prints, writes and returns. What only a
    real process shows (its exit status and that nothing else reaches stderr) is checked with subprocess_cli."""
    return cli(*args)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name):
    s = load_scenario(SCENARIOS / f"{name}.toml")
    assert s.name == name
    assert s.workspace.resolution == 600 and s.time.dt == 0.2


def test_thesis_parameters():
    """The shipped files carry docs/model.md §7's parameters."""
    start = [[33, 17], [45, 35], [54, 10], [56, 24], [23, 30], [56, 19], [49, 13], [16, 48]]
    expect = {"thesis_5_1": ("autonomous", 2.5, 5000.0, 0.15), "thesis_5_2_1_coverage": ("non-autonomous", 10.0, 0.0, 0.5),
              "thesis_5_2_1_kl": ("non-autonomous", 0.0, 2e4, 1.0), "thesis_5_2_1_multi": ("non-autonomous", 10.0, 2e4, 1.0)}
    for name, (kind, alpha, beta, gain) in expect.items():
        s = load_scenario(SCENARIOS / f"{name}.toml")
        assert (s.law.kind, s.law.alpha, s.law.beta, s.law.gain) == (kind, alpha, beta, gain)
        np.testing.assert_array_equal(s.agents.initial_positions(), start)
        assert s.time.t_end == 150.0
    s51 = load_scenario(SCENARIOS / "thesis_5_1.toml").target.schedule().at(0.0)
    np.testing.assert_allclose(s51.mean, [100, 70])
    np.testing.assert_allclose(s51.cov, [[400, -100], [-100, 600]])
    moving = load_scenario(SCENARIOS / "thesis_5_2_1_kl.toml").target.schedule()
    np.testing.assert_allclose(moving.at(150.0).cov, [[22 ** 2, 0], [0, 10 ** 2]])
    np.testing.assert_allclose(moving.at(0.0).mean, [30, 75])


def test_every_law_time_output_option_is_documented_in_a_shipped_file():
    """Config/code sync: every option the dataclasses take appears in the multi scenario (with a comment)."""
    text = (SCENARIOS / "thesis_5_2_1_multi.toml").read_text()
    for cls in (Workspace, Law, Time, Output):
        for f in dataclasses.fields(cls):
            assert f"{f.name} =" in text or f"# {f.name} =" in text, f"{cls.__name__}.{f.name} is undocumented"


def test_resolved_scenario_round_trips():
    for name in SHIPPED:
        s = load_scenario(SCENARIOS / f"{name}.toml")
        again = scenario_from_dict(tomllib.loads(dumps_toml(scenario_to_dict(s))))
        assert again == s
        np.testing.assert_array_equal(again.agents.initial_positions(), s.agents.initial_positions())


def mutate(path, value):
    d = base()
    node = d
    *parents, last = path
    for key in parents:
        node = node[key]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return d


DELETE = object()
BAD = [
    ("missing key", ("law", "alpha"), DELETE, "law.alpha: missing"),
    ("missing section", ("time",), DELETE, "time: missing"),
    ("non-SPD covariance", ("target", "start"), {"mean": [30.0, 75.0], "cov": [[1.0, 2.0], [2.0, 1.0]]},
     "target.start.cov: must be symmetric positive definite"),
    ("correlation out of range", ("target", "end", "rho"), 1.0, "target.end.rho"),
    ("agent outside the workspace", ("agents", "positions"), [[33, 17], [45, 35], [160, 10]],
     "agents.positions[2]: [160.0, 10.0] lies outside the workspace"),
    ("too few agents for a covariance", ("agents", "positions"), [[33, 17], [45, 35]],
     "needs at least 3 agents"),
    ("NaN", ("agents", "positions"), [[33, 17], [float("nan"), 35], [1, 2]], "agents.positions[1]: contains NaN"),
    ("non-positive step", ("time", "dt"), 0.0, "time.dt: must be > 0"),
    ("negative weight", ("law", "beta"), -1.0, "law.beta: must be ≥ 0"),
    ("unknown law", ("law", "kind"), "lloyd", "law.kind: must be one of"),
    ("misspelt key", ("law", "gian"), 1.0, "law.gian: unknown key"),
    ("bad resolution", ("workspace", "resolution"), 1.5, "workspace.resolution: must be an integer"),
    ("huge resolution", ("workspace", "resolution"), 2_000_000_000, "workspace.resolution: must be an integer from 2"),
    ("strings as numbers", ("target", "start", "mean"), ["30", "75"], "target.start.mean: must be a list of 2 numbers"),
    ("booleans as coordinates", ("agents", "positions"), [[True, False], [1, 2], [3, 4]], "agents.positions: must be"),
    ("name not a string", ("name",), {"a": 1}, "name: must be a string"),
    ("too many steps", ("time", "dt"), 1e-300, "time.dt: 1e-300 gives"),
    ("overflowing sigma", ("target", "end", "sigma_x"), 1e200, "covariance overflows"),
    ("target narrower than a pixel", ("target", "end", "sigma_y"), 0.01, "below the pixel side h = 0.25"),
]


@pytest.mark.parametrize("what,path,value,message", BAD, ids=[b[0] for b in BAD])
def test_bad_scenario_is_rejected(what, path, value, message):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(mutate(path, value))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("what,path,value,message", BAD, ids=[b[0] for b in BAD])
def test_cli_rejects_bad_scenario_without_writing(tmp_path, what, path, value, message):
    """One line on stderr naming the field, exit status 2, no traceback, no output directory."""
    d = mutate(path, value)
    scenario = tmp_path / "bad.toml"
    scenario.write_text(dumps_toml(d))
    out = tmp_path / "out"
    res = run_cli("run", scenario, "--out", out, "--no-video")
    assert res.returncode == 2
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert message in lines[0]
    assert not out.exists()


def test_a_real_process_refuses_a_bad_scenario_in_one_line(tmp_path):
    """The same contract from `python -m kltaichi.cli` itself: exit status 2, one line on stderr (nothing from
    Taichi or Python around it), no output directory."""
    what, path, value, message = BAD[0]
    scenario = tmp_path / "bad.toml"
    scenario.write_text(dumps_toml(mutate(path, value)))
    res = subprocess_cli("run", scenario, "--out", tmp_path / "out", "--no-video", timeout=120)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and message in res.stderr and "Traceback" not in res.stderr
    assert res.stdout == "" and not (tmp_path / "out").exists()


def test_more_bad_inputs():
    d = base()
    d["agents"] = {"count": 10 ** 12}
    with pytest.raises(ScenarioError, match="agents.count: at most"):
        scenario_from_dict(d)
    with open(SCENARIOS / "thesis_5_2_2_tunnel.toml", "rb") as f:
        tunnel = tomllib.load(f)
    tunnel["geometry"]["pieces"][1]["centre"] = [40.0, 90.0]
    with pytest.raises(ScenarioError, match="geometry.pieces: piece 1: the arc's centre is its start point"):
        scenario_from_dict(tunnel)


def test_overrides_are_validated_again():
    s = load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml")
    with pytest.raises(ScenarioError, match=r"with --t-end 0.1: time.t_end: 0.1 is shorter than one step"):
        s.with_overrides(t_end=0.1)
    with pytest.raises(ScenarioError, match=r"with --resolution 10: target: .*set workspace.resolution ≥ 11"):
        s.with_overrides(resolution=10)
    assert s.with_overrides(resolution=150).workspace.resolution == 150


def test_warnings_for_choices_against_the_spec():
    from kltaichi.scenario import scenario_warnings

    assert scenario_warnings(load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml")) == []
    d = base()
    d["law"]["kind"] = "autonomous"
    assert "static targets" in scenario_warnings(scenario_from_dict(d))[0]
    d = base()
    d["law"]["beta"] = 0.0
    assert "u_max" in scenario_warnings(scenario_from_dict(d))[0]


def test_cli_rejects_missing_file_and_bad_options(tmp_path):
    res = run_cli("run", tmp_path / "nope.toml", "--out", tmp_path / "o")
    assert res.returncode == 2 and "cannot be read" in res.stderr and "Traceback" not in res.stderr
    res = run_cli("run", SCENARIOS / "thesis_5_1.toml", "--out", tmp_path / "o", "--t-end", "-3")
    assert res.returncode == 2 and "--t-end" in res.stderr
    res = run_cli("run", SCENARIOS / "thesis_5_1.toml", "--out", tmp_path / "o", "--t-end", "0.1")
    assert res.returncode == 2 and "with --t-end 0.1" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists()


def test_cli_run_end_to_end(tmp_path):
    out = tmp_path / "run"
    res = run_cli("run", SCENARIOS / "thesis_5_2_1_multi.toml", "--out", out, "--resolution", "150",
                  "--t-end", "2", "--no-video")
    assert res.returncode == 0, res.stderr
    assert "H (coverage, 4.8)" in res.stdout and "arch / precision" in res.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 10 and summary["arch"] == "cpu" and summary["agents"] == 8
    from kltaichi.devices import cpu_name

    assert summary["device"] == cpu_name() != "" and f"on {summary['device']}" in res.stdout
    resolved = load_scenario(out / "scenario.toml")
    assert resolved.workspace.resolution == 150 and resolved.time.t_end == 2.0
    import h5py

    with h5py.File(out / "trajectory.h5", "r") as f:
        assert f["positions"].shape == (11, 8, 2) and f["J"].shape == (11,)
        assert f["positions"].attrs["units"] == "length"
    assert not (out / "checkpoint.npz").exists()  # a finished run keeps no checkpoint


def test_cli_help_explains_options():
    res = run_cli("run", "--help")
    assert res.returncode == 0
    for option in ("--out", "--arch", "--resolution", "--t-end", "--no-video"):
        assert option in res.stdout
    assert "seconds" in res.stdout and "pixels" in res.stdout


# ---------------------------------------------------------------------------------------------- messages
def _write(tmp_path, data) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(dumps_toml(data) + "\n")
    return path


def _one_line_refusal(tmp_path, data, message, *extra):
    out = tmp_path / "out"
    res = run_cli("run", _write(tmp_path, data), "--out", out, *extra)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0] == f"kltaichi: error: {message}", lines[0]
    assert not out.exists()


def test_misspelt_keys_and_sections_are_named_with_a_suggestion(tmp_path):
    d = base()
    d["law"]["gian"] = d["law"].pop("gain")
    _one_line_refusal(tmp_path, d, "law.gian: unknown key; did you mean law.gain?")
    d = base()
    d["laws"] = d.pop("law")
    _one_line_refusal(tmp_path, d, "laws: unknown section; did you mean law?")
    d = base()
    d["law"]["u_mx"] = 5.0
    _one_line_refusal(tmp_path, d, "law.u_mx: unknown key in [law]; did you mean law.u_max?")


def test_positions_and_count_exclude_each_other(tmp_path):
    d = base()
    d["agents"]["count"] = 8
    _one_line_refusal(tmp_path, d, "agents.count: give either agents.positions (explicit start points) or "
                                   "agents.count (random placement), not both")


def test_one_agent_gets_one_consistent_message(tmp_path):
    for beta in (2.0e4, 0.0):
        d = base()
        d["agents"]["positions"] = [[30.0, 40.0]]
        d["law"]["beta"] = beta
        _one_line_refusal(tmp_path, d, "agents: at least 2 agents are needed (the agents' covariance uses n − 1), "
                                       "got 1; add agents")


def test_target_outside_the_workspace_is_refused_or_warned(tmp_path):
    d = base()
    d["target"]["end"]["mean"] = [200.0, 75.0]  # at t = 150 s the target sits outside Ω
    with pytest.raises(ScenarioError, match=r"^target: only 1\.2% of the target's mass lies inside the workspace "
                                            r"\[0\.0, 150\.0, 0\.0, 150\.0\] at t = 150 s; move its mean inside"):
        scenario_from_dict(d)
    d["target"]["end"]["mean"] = [150.0, 75.0]  # half of it outside at the end: refused (< 50%)
    with pytest.raises(ScenarioError, match="only 50.0% of the target's mass"):
        scenario_from_dict(d)
    d["target"]["end"]["mean"] = [100.0, 75.0]  # 98.8% of the x-marginal inside: runs, no warning
    from kltaichi.scenario import scenario_warnings, target_mass_in_workspace

    s = scenario_from_dict(d)
    assert target_mass_in_workspace(s)[0] > 0.9 and not any("target:" in w for w in scenario_warnings(s))
    d["target"]["end"]["mean"] = [140.0, 75.0]  # 67% inside at the end: runs, with a warning
    s = scenario_from_dict(d)
    mass, t = target_mass_in_workspace(s)
    assert 0.5 < mass < 0.9 and t == 150.0
    assert any(w.startswith(f"target: only {100 * mass:.0f}% of the target's mass") for w in scenario_warnings(s))


def test_coincident_start_positions_are_named(tmp_path):
    from kltaichi.scenario import scenario_warnings

    d = base()
    d["agents"]["positions"][5] = d["agents"]["positions"][2]
    warnings = scenario_warnings(scenario_from_dict(d))
    assert any(w.startswith("agents: agents 2 and 5 start at the same point [54.0, 10.0]") for w in warnings), warnings


def test_out_under_a_regular_file_and_an_unavailable_arch(tmp_path):
    (tmp_path / "file").write_text("x")
    res = run_cli("run", SCENARIOS / "thesis_5_1.toml", "--out", tmp_path / "file" / "run")
    assert res.returncode == 2 and res.stderr.strip() == (f"kltaichi: error: --out: {tmp_path / 'file'} is a file, "
                                                          f"so {tmp_path / 'file' / 'run'} cannot be created; "
                                                          f"choose another path")
    # a real process: in this one Taichi already runs on the CPU, which would refuse any other arch anyway
    res = subprocess_cli("run", SCENARIOS / "thesis_5_1.toml", "--out", tmp_path / "o", "--arch", "metal", "--t-end",
                         "0.4")
    if res.returncode == 2:  # no Metal on this machine (always so on Linux)
        assert res.stderr.strip() == ("kltaichi: error: --arch metal: the Taichi backend 'metal' is not available on "
                                      "this machine; use --arch cpu, or --arch auto for the first GPU backend found")
        assert not (tmp_path / "o").exists()


def test_version_and_bench_help():
    import kltaichi

    res = run_cli("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"kltaichi {kltaichi.__version__}"
    res = run_cli("bench", "--help")
    assert res.returncode == 0 and "``" not in res.stdout and ":func:" not in res.stdout
    assert "peak resident memory" in res.stdout and "speed-up" in res.stdout


def test_replaced_scenarios_are_validated_again_by_simulate():
    import kltaichi

    s = load_scenario(SCENARIOS / "thesis_5_1.toml")
    for gain, message in (("fast", "law.gain: must be a number, got 'fast'"), (-1.0, "law.gain: must be > 0")):
        with pytest.raises(ScenarioError, match=message):
            kltaichi.simulate(dataclasses.replace(s, law=dataclasses.replace(s.law, gain=gain)))


def test_python_floor_and_resolved_files_written_by_tomli_w(tmp_path):
    """The package needs Python ≥ 3.11 (tomllib) and says so; the resolved scenario is written by tomli-w and
    every shipped scenario round-trips through it unchanged."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11" and sys.version_info >= (3, 11)
    assert any(dep.startswith("tomli-w") for dep in project["dependencies"])
    for path in sorted(SCENARIOS.glob("*.toml")):
        s = load_scenario(path)
        text = dumps_toml(scenario_to_dict(s))
        assert scenario_from_dict(tomllib.loads(text), name=s.name) == s, path.name


def test_docs_scenarios_md_is_generated_from_the_validator():
    """docs/scenarios.md is what `python -m kltaichi.scenario_docs` writes now, and every key the validator
    has read in this test session (any branch) is documented."""
    from kltaichi import scenario as S
    from kltaichi.scenario_docs import KEY_DOCS, render

    assert (ROOT / "docs" / "scenarios.md").read_text() == render(), \
        "docs/scenarios.md is stale: run python -m kltaichi.scenario_docs > docs/scenarios.md"
    assert set(S.SCHEMA) <= set(KEY_DOCS), sorted(set(S.SCHEMA) - set(KEY_DOCS))
    text = (ROOT / "docs" / "scenarios.md").read_text()
    for key in ("law.gain", "time.substeps", "target.keyframes[].angle", "output.checkpoint_every", "agents.cov"):
        assert f"| `{key}` |" in text
