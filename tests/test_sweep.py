"""Sweeps (kltaichi.sweep, `kltaichi sweep`): on two spawned workers and in the test's own process (one worker)
at small resolution, a worker killed, Ctrl-C in both, the `--set` overrides, and the convergence metrics every
summary carries. The CLI runs in this process (tests/cli_runner.py) except where a real process is under test
(a signal to `python -m kltaichi.cli`, its exit status)."""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli_runner import cli
from kltaichi import sweep as sweep_module
from kltaichi.record import CHECKPOINT
from kltaichi.scenario import ScenarioError, load_scenario, parse_assignment
from kltaichi.simulate import convergence_metrics, run
from kltaichi.sweep import SweepError, load_sweep, run_sweep
from kltaichi.sweep_figures import power_law

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def sweep_file(path: Path, axes: str, extra_set: str = "", mode: str = "product", repeats: int = 1,
               t_end: float = 4.0) -> Path:
    path.write_text(f'''[sweep]
base = "{SCENARIOS / 'thesis_5_2_1_multi.toml'}"
mode = "{mode}"
repeats = {repeats}
[sweep.axes]
{axes}
[sweep.set]
"time.t_end" = {t_end}
"workspace.resolution" = 100
"output.video" = false
"output.figures" = false
{extra_set}
''')
    return path


def same_records(a_dir: Path, b_dir: Path, label: str = "") -> None:
    """The two runs' trajectory.h5 hold the same arrays, bit for bit."""
    with h5py.File(a_dir / "trajectory.h5") as a, h5py.File(b_dir / "trajectory.h5") as b:
        assert sorted(a) == sorted(b)
        for key in a:
            np.testing.assert_array_equal(a[key][:], b[key][:], err_msg=f"{label}: {key}")


def equals_solo_runs(out: Path, names, tmp_path: Path) -> None:
    """Each named member's record is bit for bit that of `run` on its resolved scenario (its scenario.toml)."""
    for name in names:
        run(load_scenario(out / "runs" / name / "scenario.toml"), tmp_path / name)
        same_records(out / "runs" / name, tmp_path / name, name)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    """A 2 × 2 sweep run once on 2 spawned workers: (sweep, directory, rows, timings)."""
    base = tmp_path_factory.mktemp("sweep")
    sweep = load_sweep(sweep_file(base / "four.toml", '"law.gain" = [0.5, 1.0]\n"law.alpha" = [5.0, 10.0]'))
    timings = {}
    rows = run_sweep(sweep, base / "out", workers=2, progress=False, timings=timings)
    return sweep, base / "out", rows, timings


def test_four_member_sweep_rows(four):
    sweep, out, _, timings = four
    rows = read_csv(out / "results.csv")
    assert [r["name"] for r in rows] == [m.name for m in sweep.members]
    assert [(float(r["law.gain"]), float(r["law.alpha"])) for r in rows] == [(0.5, 5.0), (0.5, 10.0), (1.0, 5.0),
                                                                             (1.0, 10.0)]
    for r in rows:
        assert r["status"] == "ok" and r["error"] == "" and r["repeat"] == "0" and int(r["steps"]) == 20
        assert float(r["ms_per_step"]) > 0 and float(r["H_times_n"]) == pytest.approx(8 * float(r["H"]))
    assert rows[0]["J"] != rows[3]["J"]
    assert (out / "sweep.toml").is_file() and (out / "sweep_law_gain.png").is_file()
    assert (out / "sweep_heatmap.png").is_file()
    assert sorted(p.name for p in (out / "runs").iterdir()) == [m.name for m in sweep.members]
    # where the time went: spawned workers, parts that add up to the wall time
    assert timings["runner"] == "pool" and timings["members"] == 4 and timings["retried"] == 0
    parts = [timings[k] for k in ("setup", "start", "init", "kernels", "simulation", "idle", "collect", "figures")]
    assert min(parts) >= 0 and timings["start"] > 0 and timings["init"] > 0 and timings["simulation"] > 0
    assert abs(timings["other"]) < 1e-6 and timings["members_s"] > timings["simulation"]


def test_each_member_equals_its_own_run(four, tmp_path):
    """A member's record is bit for bit the record of `run` on its resolved scenario (its directory's
    scenario.toml), though the worker ran it with 1 Taichi thread and a reused grid."""
    sweep, out, _, _ = four
    equals_solo_runs(out, [m.name for m in sweep.members], tmp_path)


def test_rerun_skips_complete_members_and_reruns_changed_ones(four, tmp_path, monkeypatch):
    """A rerun with every member complete starts no worker (in this process or another) and leaves results.csv
    and the figures alone; a figure gone is drawn again."""
    sweep, out, _, _ = four

    def no_worker(*args, **kwargs):
        raise AssertionError("a complete sweep started a worker")

    for runner in ("_run_here", "_run_on_pool", "_run_on_dask"):
        monkeypatch.setattr(sweep_module, runner, no_worker)
    files = [out / "runs" / m.name / "trajectory.h5" for m in sweep.members] + sorted(out.glob("sweep_*.png")) + [
        out / "results.csv", out / "sweep.toml"]
    stamps = {f: f.stat().st_mtime_ns for f in files}
    timings = {}
    rows = run_sweep(sweep, out, workers=2, progress=False, timings=timings)
    assert [r["status"] for r in rows] == ["ok"] * 4 and timings["runner"] == "none"
    assert stamps == {f: f.stat().st_mtime_ns for f in files}
    assert sorted(rows, key=lambda r: r["member"]) == sorted(four[2], key=lambda r: r["member"])  # the same rows
    (out / "sweep_law_alpha.png").unlink()
    run_sweep(sweep, out, workers=2, progress=False)
    assert (out / "sweep_law_alpha.png").is_file()
    # a changed base value: the same member names, other scenarios, so nothing may be skipped
    from kltaichi.sweep import completed

    changed = load_sweep(sweep_file(tmp_path / "changed.toml", '"law.gain" = [0.5, 1.0]\n"law.alpha" = [5.0, 10.0]',
                                    '"law.beta" = 1.0e4'))
    assert [m.name for m in changed.members] == [m.name for m in sweep.members]
    assert not any(completed(m, out / "runs" / m.name) for m in changed.members)
    assert all(completed(m, out / "runs" / m.name) for m in sweep.members)


def test_sweep_figures_from_the_directory(four):
    _, out, _, _ = four
    (out / "sweep_law_alpha.png").unlink()
    res = cli("figures", out)
    assert res.returncode == 0, res.stderr
    assert (out / "sweep_law_alpha.png").is_file() and "sweep_law_alpha.png" in res.stdout


def test_an_invalid_member_refuses_the_sweep(tmp_path):
    path = sweep_file(tmp_path / "bad.toml", '"law.gain" = [1.0, -1.0]')
    res = cli("sweep", path, "--out", tmp_path / "out")
    assert res.returncode == 2
    line = res.stderr.strip()
    assert "\n" not in line and "member 1 (law.gain=-1.0): law.gain: must be > 0" in line, line
    assert not (tmp_path / "out").exists()
    for axes, message in (('"law.gian" = [1.0]', "law.gian: unknown key"),
                          ('"law.gain" = []', "must be a non-empty list"),
                          ('"law.gain" = [1.0, 2.0]\n"law.alpha" = [1.0]', None)):
        path = sweep_file(tmp_path / "bad.toml", axes, mode="zip")
        res = cli("sweep", path, "--out", tmp_path / "out")
        assert res.returncode == 2 and not (tmp_path / "out").exists(), res.stderr
        assert message is None or message in res.stderr, res.stderr
    assert "needs axes of equal length" in res.stderr
    with pytest.raises(SweepError, match="sweep.mode"):
        load_sweep(sweep_file(tmp_path / "m.toml", '"law.gain" = [1.0]', mode="grid"))


def test_a_member_that_fails_at_run_time_is_recorded(tmp_path):
    """gain = 1e12 commands an impossible speed: that member is `failed` with the reason, the others finish (one
    worker: in this process; the spawned workers' case is in the test of a killed worker)."""
    path = sweep_file(tmp_path / "wild.toml", '"law.gain" = [1.0, 1.0e12, 2.0]')
    res = cli("sweep", path, "--out", tmp_path / "out", "--workers", 1, "--quiet")
    assert res.returncode == 0, res.stderr
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "diverged at step 0" in rows[1]["error"] and "beyond any reachable speed" in rows[1]["error"]
    assert f"kltaichi: member {rows[1]['name']} failed: diverged at step 0" in res.stderr, res.stderr
    assert multiprocessing.active_children() == []  # no process was started


def test_a_killed_worker_is_replaced_and_its_members_run_again(tmp_path):
    """SIGKILL to a spawned worker while members run: the pool breaks, the members it held run again (each
    alone, resuming at their checkpoint) in a new pool and match solo runs bit for bit; a member that fails at
    run time on a worker is recorded with its reason."""
    path = sweep_file(tmp_path / "kill.toml", '"law.gain" = [0.5, 1.0e12, 1.5, 2.0]')
    out = tmp_path / "out"
    killed = []

    def kill_a_worker():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            children = multiprocessing.active_children()
            if children and any((out / "runs").glob("*/" + CHECKPOINT)):
                os.kill(children[0].pid, signal.SIGKILL)
                killed.append(children[0].pid)
            time.sleep(0.01)

    killer = threading.Thread(target=kill_a_worker)
    killer.start()
    timings = {}
    try:
        rows = run_sweep(load_sweep(path), out, workers=2, progress=False, timings=timings)
    finally:
        killer.join()
    assert killed and timings["runner"] == "pool" and timings["retried"] >= 1
    rows = sorted(rows, key=lambda r: r["member"])
    assert [r["status"] for r in rows] == ["ok", "failed", "ok", "ok"], [r["error"] for r in rows]
    assert "diverged at step 0" in rows[1]["error"] and "beyond any reachable speed" in rows[1]["error"]
    assert not list(out.glob("runs/*/" + CHECKPOINT))
    equals_solo_runs(out, [r["name"] for r in rows if r["status"] == "ok"], tmp_path / "solo")


def test_repeats_change_the_seed_and_dry_run(tmp_path):
    path = tmp_path / "rep.toml"
    path.write_text(f'''[sweep]
base = "{SCENARIOS / 'scale_500.toml'}"
repeats = 2
[sweep.axes]
"agents.count" = [20, 40]
''')
    sweep = load_sweep(path)
    assert [(m.values["agents.count"], m.repeat, m.scenario.agents.seed) for m in sweep.members] == \
        [(20, 0, 7), (20, 1, 8), (40, 0, 7), (40, 1, 8)]
    res = cli("sweep", path, "--dry-run")
    assert res.returncode == 0 and "4 members" in res.stdout and "pixel-steps" in res.stdout
    assert "001_count=20_r1" in res.stdout


def test_repeats_of_a_fixed_start_are_refused_with_the_fix(tmp_path):
    """thesis_5_2_1_multi places its 8 agents at fixed positions: repeats would be the same run. One line names
    sweep.repeats, why, and the two ways out; repeats = 1 is fine."""
    path = sweep_file(tmp_path / "rep.toml", '"law.gain" = [1.0, 2.0]', repeats=2)
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith("sweep.repeats: 2 repeats need a seeded random start"), message
    assert "agents.positions" in message and "set repeats = 1" in message and "agents.count" in message
    assert "unknown key" not in message
    res = cli("sweep", path, "--dry-run")
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [f"kltaichi: error: {message}"], res.stderr
    assert len(load_sweep(sweep_file(tmp_path / "one.toml", '"law.gain" = [1.0, 2.0]')).members) == 2


# ---------------------------------------------------------------------------------------------- --set
def test_set_overrides_are_validated_like_the_file(tmp_path):
    assert parse_assignment("law.gain=2") == ("law.gain", 2)
    assert parse_assignment("law.kind=autonomous") == ("law.kind", "autonomous")
    assert parse_assignment("agents.region=[1, 2, 3, 4]") == ("agents.region", [1, 2, 3, 4])
    assert parse_assignment('output.video = false') == ("output.video", False)
    s = load_scenario(SCENARIOS / "scale_500.toml")
    t = s.with_overrides({"law.gain": 2.0, "agents.count": 30, "time.t_end": 10.0})
    assert (t.law.gain, t.agents.count, t.time.t_end) == (2.0, 30, 10.0)
    for overrides, message in (({"law.gain": "fast"}, "law.gain: must be a number"),
                               ({"law.gain": -1.0}, "law.gain: must be > 0"),
                               ({"law.gian": 1.0}, "law.gian: unknown key"),
                               ({"law": 1.0}, "law: is a section"),
                               ({"law.gain.x": 1.0}, "law.gain: is a value, not a section"),
                               ({"": 1.0}, "not a dotted scenario key")):
        with pytest.raises(ScenarioError, match=message):
            s.with_overrides(overrides)
    out = tmp_path / "o"
    for args, message in ((("--set", "law.gain=fast"), "with --set law.gain=fast: law.gain: must be a number"),
                          (("--set", "gain"), "must look like KEY=VALUE"),
                          (("--set", "law.gian=1"), "law.gian: unknown key")):
        res = cli("run", SCENARIOS / "thesis_5_1.toml", "--out", out, *args)
        assert res.returncode == 2 and message in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not out.exists()


# ---------------------------------------------------------------------------------------------- metrics
def test_convergence_metrics_against_hand_computed_series():
    t = np.arange(11) * 0.5
    D = np.array([1.0, 0.5, 0.1, 0.01, 2e-3, 9e-4, 5e-4, 2e-3, 1e-4, 1e-4, 1e-4])
    J = np.array([100.0, 50.0, 20.0, 12.0, 10.5, 10.2, 9.95, 10.05, 10.0, 10.0, 10.0])
    H = np.full(11, 3.0)
    dist = np.array([5.0, 4.0, 3.0, 1.0, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.01])
    m = convergence_metrics(t, D, J, H, dist, 8, (0.0, 150.0, 0.0, 150.0))
    radius = np.sqrt(150.0 * 150.0 / (np.pi * 8))  # 29.9: 1% is 0.299
    assert m["t_D"] == 2.5  # first D ≤ 1e-3 (it rises again after, still the first time)
    assert m["t_centroid"] == 2.5 and dist[5] <= 0.01 * radius < dist[4]
    assert m["t_J_settled"] == 3.0  # |J − 10| ≤ 0.1 from t = 3.0 on (10.2 at t = 2.5 is outside the band)
    assert m["H_times_n"] == 24.0
    never = convergence_metrics(t, np.ones(11), J, H, dist * 100, 8, (0, 150, 0, 150))
    assert never["t_D"] is None and never["t_centroid"] is None


def test_power_law_fit():
    x = np.array([25, 50, 100, 200, 500, 1000, 2000], float)
    rng = np.random.default_rng(0)
    y = 3.0 * x ** 1.5 * np.exp(rng.normal(0, 0.01, x.size))
    a, ci, c = power_law(np.repeat(x, 3), np.repeat(y, 3))
    assert a == pytest.approx(1.5, abs=0.02) and 0 < ci < 0.02 and c == pytest.approx(3.0, rel=0.1)
    assert power_law([1, 1, 1], [1, 2, 3]) is None


def test_ctrl_c_stops_the_sweep_and_a_rerun_finishes_it(tmp_path):
    """SIGINT to `python -m kltaichi.cli sweep` on 2 spawned workers: exit status 130, no traceback from it or
    its workers, which stop too, the finished members tabulated, the running ones stopped at a checkpoint; a rerun
    (here on one worker, in this process) resumes them and finishes the sweep, each resumed member bit for bit its
    solo run."""
    path = sweep_file(tmp_path / "six.toml", '"law.gain" = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]', t_end=20.0)
    out = tmp_path / "out"
    env = dict(os.environ, KLTAICHI_ARCH="cpu")
    proc = subprocess.Popen([sys.executable, "-m", "kltaichi.cli", "sweep", str(path), "--out", str(out), "--workers",
                             "2", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list((out / "runs").glob("*/summary.json"))) < 1:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    import psutil

    workers = psutil.Process(proc.pid).children()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert len(workers) >= 2 and not psutil.wait_procs(workers, timeout=30)[1]  # its workers stopped too
    assert proc.returncode == 130, stderr
    assert "sweep interrupted" in stderr and "Traceback" not in stderr
    done = [p.parent.name for p in (out / "runs").glob("*/summary.json")]
    assert 1 <= len(done) < 6
    rows = read_csv(out / "results.csv")
    assert {r["name"] for r in rows} == set(done)  # the table holds what finished
    started = [p for p in (out / "runs").iterdir() if p.name not in done]  # stopped at a checkpoint (or before)
    assert all((p / CHECKPOINT).is_file() or not list(p.glob("*.toml")) for p in started)
    res = cli("sweep", path, "--out", out, "--workers", 1, "--quiet")
    assert res.returncode == 0, res.stderr
    assert [r["status"] for r in read_csv(out / "results.csv")] == ["ok"] * 6
    equals_solo_runs(out, [p.name for p in started if (p / "scenario.toml").is_file()], tmp_path / "solo")


def test_ctrl_c_stops_a_sweep_in_this_process_and_a_rerun_resumes_it(tmp_path):
    """One worker runs the members in this process: SIGINT stops the member running at a checkpoint and the
    sweep with KeyboardInterrupt, the finished members tabulated; a rerun resumes the stopped one, and every
    member's record is bit for bit its solo run (the grid reused from member to member)."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach only the main thread")
    sweep = load_sweep(sweep_file(tmp_path / "three.toml", '"law.gain" = [0.5, 1.0, 1.5]', t_end=40.0))
    out = tmp_path / "out"
    second = out / "runs" / sweep.members[1].name

    def interrupt():  # while the second member runs: its step-0 checkpoint is there, then a few steps
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (second / CHECKPOINT).is_file():
            time.sleep(0.002)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt)
    sender.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_sweep(sweep, out, workers=1, progress=False)
    finally:
        sender.join()
    done = {p.parent.name for p in (out / "runs").glob("*/summary.json")}
    assert done == {sweep.members[0].name} and {r["name"] for r in read_csv(out / "results.csv")} == done
    assert (second / CHECKPOINT).is_file() and not (out / "runs" / sweep.members[2].name).exists()
    with h5py.File(second / "trajectory.h5") as f:
        assert 0 < len(f["t"]) < 201  # stopped part of the way, its rows up to the checkpoint on disk
    timings = {}
    rows = run_sweep(sweep, out, workers=1, progress=False, timings=timings)
    assert [r["status"] for r in rows] == ["ok"] * 3 and timings["runner"] == "here"
    assert timings["members"] == 2 and multiprocessing.active_children() == []
    equals_solo_runs(out, [m.name for m in sweep.members], tmp_path / "solo")


def test_sweep_rows_carry_what_a_testbed_counts(tmp_path):
    """Robot members (docs/model.md §9): results.csv holds collisions, boundary violations, the filter's
    intervention and cost, per member."""
    path = sweep_file(tmp_path / "robots.toml", '"safety.filter" = ["none", "centralised"]',
                      '"robots.radius" = 2.5\n"law.u_max" = 20.0')
    rows = run_sweep(load_sweep(path), tmp_path / "out", workers=1, progress=False)
    by_filter = {json.loads((tmp_path / "out" / "runs" / r["name"] / "summary.json").read_text())["safety_filter"]: r
                 for r in rows}
    assert set(by_filter) == {"none", "centralised"}
    table = {r["name"]: r for r in read_csv(tmp_path / "out" / "results.csv")}
    filtered = table[by_filter["centralised"]["name"]]
    assert int(filtered["collisions"]) == 0 and int(filtered["boundary_violations"]) == 0
    assert float(filtered["filter_intervention_max"]) >= 0 and float(filtered["ms_safety_filter"]) > 0
    assert float(filtered["min_pair_distance_over_2r"]) >= 1.0
    assert "collisions" in table[by_filter["none"]["name"]]
