"""Runs that survive: the streamed HDF5 record, checkpoints and resume, signals, the divergence guard and
damaged run directories (kltaichi.record, kltaichi.simulate.run/resume, the CLI)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from kltaichi import record
from kltaichi.scenario import dumps_toml, load_scenario, scenario_from_dict, scenario_to_dict
from kltaichi.simulate import Trajectory, resume, run, simulate

from cli_runner import cli as cli_in_process, subprocess_cli

sim = sys.modules["kltaichi.simulate"]  # the module (kltaichi.simulate the attribute is the function)

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def small(t_end=30.0, **output) -> dict:
    """thesis_5_2_1_multi on a 150² grid for t_end seconds, no video or figures."""
    d = scenario_to_dict(load_scenario(SCENARIOS / "thesis_5_2_1_multi.toml"))
    d["workspace"]["resolution"] = 150
    d["time"]["t_end"] = t_end
    d["output"].update(video=False, figures=False, **output)
    return d


def write_scenario(path: Path, d: dict) -> Path:
    path.write_text(dumps_toml(d) + "\n")
    return path


def cli(*args):
    """``kltaichi ARGS...`` in this process (tests/cli_runner.py); the real processes of the kill and signal tests
    are started with :func:`start_cli`."""
    return cli_in_process(*args)


def start_cli(*args):
    env = dict(os.environ, KLTAICHI_ARCH="cpu")
    return subprocess.Popen([sys.executable, "-m", "kltaichi.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def datasets(directory: Path) -> dict:
    with h5py.File(directory / "trajectory.h5", "r") as f:
        return {k: f[k][:] for k in f}


def assert_same_record(a: Path, b: Path):
    da, db = datasets(a), datasets(b)
    assert sorted(da) == sorted(db)
    for key in da:
        assert da[key].shape == db[key].shape, key
        np.testing.assert_array_equal(da[key], db[key], err_msg=key)  # bit for bit


def wait_for_checkpoint(directory: Path, step: int, proc, timeout=120.0) -> int:
    """Poll the checkpoint until it is at ``step`` or later; return its step."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            at = record.read_checkpoint(directory)["step"]
            if at >= step:
                return at
        except record.RunFileError:
            pass
        time.sleep(0.005)
    raise AssertionError("no checkpoint in time")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted streamed run of small() (and its in-memory twin)."""
    base = tmp_path_factory.mktemp("reference")
    scenario = scenario_from_dict(small(), name="small")
    run(scenario, base / "run")
    return base / "run", simulate(scenario)


# ---------------------------------------------------------------------------------------------- the record
def test_streamed_record_equals_the_in_memory_run(reference):
    directory, memory = reference
    back = Trajectory.load(directory)
    for key, value in memory.arrays.items():
        np.testing.assert_array_equal(back.arrays[key], value, err_msg=key)
    summary = json.loads((directory / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["steps"] == 150
    assert summary["J"] == memory.summary()["J"]
    # the first step's time (kernel builds) and the later steps' rate add up to the wall time
    assert 0 < summary["first_step_s"] < summary["wall_s"]
    rows = 151
    later = summary["first_step_s"] + (rows - 1) * 1e-3 * summary["ms_per_later_step"]
    assert later == pytest.approx(summary["wall_s"], rel=1e-9)
    with h5py.File(directory / "trajectory.h5", "r") as f:
        assert f.attrs["format"] == "kltaichi-record" and f.attrs["rows"] == 151
        assert f["positions"].chunks[0] >= 1 and f["positions"].maxshape == (None, 8, 2)
        assert f["velocities"].attrs["units"] == "length/s" and "bool" == f["saturated"].attrs["kltaichi_dtype"]
        assert f["saturated"].dtype == np.uint8  # readable as numbers by every HDF5 reader
    assert not (directory / "checkpoint.npz").exists()


def test_save_writes_a_run_directory_that_loads_back_bit_for_bit(tmp_path):
    """Trajectory.save writes the four run files, which Trajectory.load reads back as they were (every array bit
    for bit, the scenario, the summary); saving over a previous run leaves no file of it behind (no stale video)
    and no temporary directory, with the directory's mode from the umask; a directory holding anything else is
    refused, untouched. (Moved here from tests/test_simulate.py, on short runs, to be in the loop's mutation
    group.)"""
    first = simulate(scenario_from_dict(small(t_end=2.0)))
    second = simulate(scenario_from_dict(small(t_end=1.0)))
    out = tmp_path / "run"
    first.save(out)
    (out / "animation.mp4").write_bytes(b"old video")
    assert second.save(out) == out
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "scenario.toml", "summary.json", "trajectory.h5"]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temporary directories left
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask
    back = Trajectory.load(out)
    assert back.scenario == second.scenario and back.scenario.time.t_end == 1.0 != first.scenario.time.t_end
    assert sorted(back.arrays) == sorted(second.arrays)
    for key, value in second.arrays.items():
        np.testing.assert_array_equal(np.asarray(back.arrays[key]), np.asarray(value), err_msg=key)
    assert json.loads((out / "summary.json").read_text())["J"] == second.summary()["J"]
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="holds no kltaichi run"):
        first.save(other)
    assert [p.name for p in other.iterdir()] == ["notes.txt"] and (other / "notes.txt").read_text() == "keep me"


INFO_KEYS = ("status", "diverged_step", "diverged_reason", "arch", "precision", "resolution", "quadrature",
             "quadrature_overflow", "wall_s", "ms_per_step", "split_ms_per_step", "versions")


def test_load_gives_the_summary_as_info_and_names_what_is_wrong(reference, tmp_path):
    """Trajectory.load's info is the run's summary.json restricted to what describes the run (status, divergence,
    backend, grid, timings, versions); a missing directory, and a summary that is not a JSON object, are one
    RunFileError each naming the path and the fix."""
    d = reference[0]
    summary = json.loads((d / "summary.json").read_text())
    info = Trajectory.load(d).info
    present = [k for k in INFO_KEYS if k in summary]
    assert {"status", "arch", "precision", "resolution", "quadrature", "wall_s", "ms_per_step", "split_ms_per_step",
            "versions"} <= set(present)
    assert info == {k: summary[k] for k in present}
    missing = tmp_path / "nowhere"
    with pytest.raises(record.RunFileError) as err:
        Trajectory.load(missing)
    assert str(err.value) == f"{missing}: no such run directory; make one with `kltaichi run SCENARIO --out {missing}`"
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    (bad / "summary.json").write_text("[1, 2]")
    with pytest.raises(record.RunFileError) as err:
        Trajectory.load(bad)
    assert str(err.value) == f"{bad / 'summary.json'}: not valid JSON (not a JSON object); the file is damaged"


def test_save_builds_the_run_beside_its_place_and_creates_its_parents(tmp_path, monkeypatch):
    """Trajectory.save writes into a hidden temporary directory named after the run, beside it (the same file
    system, so that the final rename is atomic, and never taken for a run: ``.run.<random>.tmp``), creating
    missing parent directories; a failure while writing removes the temporary directory and leaves any
    previous run as it was."""
    tr = simulate(scenario_from_dict(small(t_end=1.0)))
    out = tmp_path / "a" / "b" / "run"
    seen = []
    original = sim._write_results

    def spy(directory, trajectory):
        seen.append(sorted(p.name for p in out.parent.iterdir()))
        seen.append(Path(directory))
        return original(directory, trajectory)

    monkeypatch.setattr(sim, "_write_results", spy)
    tr.save(out)
    names, written = seen
    assert len(names) == 1 and names[0].startswith(".run.") and names[0].endswith(".tmp") and len(names[0]) > 9
    assert written == out.parent / names[0]
    assert sorted(p.name for p in out.parent.iterdir()) == ["run"]

    def broken(directory, trajectory):
        raise OSError("disk full")

    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(sim, "_write_results", broken)
    with pytest.raises(OSError, match="disk full"):
        tr.save(out)
    assert sorted(p.name for p in out.parent.iterdir()) == ["run"]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_directory_a_starting_run_left_is_a_run_directory(tmp_path):
    """check_run_directory takes for a run's (so that `kltaichi run` may replace it) a directory holding only what
    a run killed while it started can leave: its scenario.toml (first line the run's header), perhaps with
    trajectory.h5 after it, and temporary run files; never a user's scenario.toml, a record without the
    scenario written before it, a subdirectory, a link, or any other file."""
    scenario = scenario_from_dict(small(), name="small")

    def directory(name, *files):
        d = tmp_path / name
        d.mkdir()
        for f in files:
            if f == "scenario.toml":
                sim._write_scenario(d, scenario)
            elif f == "mine.toml":
                (d / "scenario.toml").write_text(dumps_toml(small()) + "\n")
            elif f.endswith("/"):
                (d / f).mkdir()
            else:
                (d / f).write_bytes(b"x")
        return d

    for files in [("scenario.toml",), ("scenario.toml", "trajectory.h5"), (".trajectory.k3j2x.h5",),
                  ("scenario.toml", ".checkpoint.abc12.npz", ".scenario.q1.toml"), ("checkpoint.npz", "notes.txt"),
                  ("summary.json", "animation.mp4")]:
        sim.check_run_directory(directory("_".join(files) or "empty", *files))  # taken for a run's
    for files in [("mine.toml",), ("trajectory.h5",), ("scenario.toml", "notes.txt"), ("scenario.toml", "runs/"),
                  ("scenario.toml", "trajectory.h5", "metrics.csv.bak"), (".notes.txt",), ("trajectory.npz",)]:
        d = directory("refused_" + "_".join(files).replace("/", ""), *files)
        with pytest.raises(ValueError, match="holds no kltaichi run"):
            sim.check_run_directory(d)
    linked = directory("linked")
    (linked / "scenario.toml").symlink_to(directory("target", "scenario.toml") / "scenario.toml")
    with pytest.raises(ValueError, match="holds no kltaichi run"):
        sim.check_run_directory(linked)


def test_record_every_thins_the_per_agent_series(tmp_path):
    scenario = scenario_from_dict(small(t_end=10.0, record_every=4), name="thin")
    tr = run(scenario, tmp_path / "run")
    steps = list(range(0, 51, 4)) + [50]
    assert tr.agent_steps.tolist() == steps and tr.t_agents[-1] == pytest.approx(10.0)
    assert tr.positions.shape == (len(steps), 8, 2) and tr.J.shape == (51,)
    full = simulate(scenario_from_dict(small(t_end=10.0), name="full"))
    np.testing.assert_array_equal(tr.positions, full.positions[steps])
    np.testing.assert_array_equal(tr.J, full.J)
    memory = simulate(scenario)
    np.testing.assert_array_equal(memory.positions, tr.positions)
    # the in-memory record (Simulation.trajectory) is the streamed one, series by series: the same series, which
    # of them are thinned (agent_step and t_agents with the per-agent ones), their values and dtypes
    streamed = {key: np.asarray(tr.arrays[key]) for key in tr.arrays}
    assert sorted(memory.arrays) == sorted(streamed) and {"agent_step", "t_agents"} <= set(streamed)
    for key, value in streamed.items():
        mine = np.asarray(memory.arrays[key])
        assert mine.dtype == value.dtype and mine.shape == value.shape, (key, mine.dtype, value.dtype, mine.shape,
                                                                         value.shape)
        np.testing.assert_array_equal(mine, value, err_msg=key)
    assert memory.arrays["agent_step"].tolist() == steps and len(memory.arrays["J"]) == 51
    from kltaichi.figures import write_figures
    from kltaichi.render import FrameRenderer

    assert len(write_figures(tr, tmp_path / "run")) > 0
    frame = FrameRenderer(tr, size=(640, 360)).frame(len(steps) - 1)
    assert frame.shape == (360, 640, 3)


def test_peak_memory_does_not_hold_the_whole_record(tmp_path, monkeypatch):
    """The writer holds only the rows since its last commit."""
    scenario = scenario_from_dict(small(t_end=10.0, checkpoint_every=5), name="mem")
    pending = []
    original = record.RecordWriter.commit

    def commit(self):
        pending.append(self.pending)
        return original(self)

    monkeypatch.setattr(record.RecordWriter, "commit", commit)
    run(scenario, tmp_path / "run")
    assert max(pending) <= 5


def test_legacy_npz_runs_still_load(tmp_path, reference):
    _, memory = reference
    d = tmp_path / "old"
    d.mkdir()
    legacy = {k: v for k, v in memory.arrays.items() if k not in ("agent_step", "t_agents", "min_wall_distance")}
    np.savez_compressed(d / "trajectory.npz", **legacy)
    sim._write_scenario(d, memory.scenario)
    back = Trajectory.load(d)
    np.testing.assert_array_equal(back.positions, memory.positions)
    assert back.agent_steps.tolist() == list(range(151))
    assert back.summary()["J"] == memory.summary()["J"]


# ---------------------------------------------------------------------------------------------- resume
@pytest.mark.slow
def test_kill_9_then_resume_is_bit_identical(tmp_path, reference):
    """kill -9 at several random steps (checkpoints every 7 steps), then `kltaichi resume`: the record equals
    the uninterrupted run's bit for bit."""
    directory = reference[0]
    path = write_scenario(tmp_path / "small.toml", small())
    out = tmp_path / "run"
    rng = np.random.default_rng(9)
    targets = sorted(rng.choice(np.arange(10, 140), size=3, replace=False).tolist())
    proc = start_cli("run", path, "--out", out, "--quiet", "--checkpoint-every", 7)
    at = wait_for_checkpoint(out, targets[0], proc)
    proc.kill()
    proc.wait()
    assert not (out / "summary.json").exists()
    for target in targets[1:]:
        proc = start_cli("resume", out, "--quiet", "--checkpoint-every", 7)
        at = wait_for_checkpoint(out, max(target, at + 1), proc)
        proc.kill()
        proc.wait()
    res = cli("resume", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert_same_record(out, directory)
    assert json.loads((out / "summary.json").read_text())["J"] == json.loads((directory / "summary.json").read_text())["J"]


def test_kill_9_as_soon_as_the_scenario_appears_then_resume(tmp_path, reference):
    """kill -9 the moment the run directory holds scenario.toml (before any step or checkpoint of the run's own
    cadence): the directory is an interrupted run at step 0, `kltaichi resume` continues it, and the record
    equals the uninterrupted run's bit for bit."""
    path = write_scenario(tmp_path / "small.toml", small())
    out = tmp_path / "run"
    proc = start_cli("run", path, "--out", out, "--quiet", "--checkpoint-every", 10_000)
    deadline = time.monotonic() + 120
    while not (out / "scenario.toml").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no scenario.toml in time"
        time.sleep(0.0005)
    proc.kill()
    proc.wait()
    assert not (out / "summary.json").exists()
    assert record.read_checkpoint(out)["step"] == 0  # the next checkpoint would come after 10,000 steps
    res = cli_in_process("resume", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert_same_record(out, reference[0])
    assert json.loads((out / "summary.json").read_text())["J"] == json.loads((reference[0] / "summary.json").read_text())["J"]


class _KilledAfterTheScenario(Exception):
    pass


def test_resume_from_step_0_whatever_the_kill_left(tmp_path, reference, monkeypatch):
    """The step-0 checkpoint is written first, then scenario.toml, then the record: a kill between any two of
    them, or after rows were flushed to a record the checkpoint does not count, resumes to the same record."""
    scenario = scenario_from_dict(small(), name="small")
    flushed = tmp_path / "flushed"  # a record holding rows (a run stopped after 3 steps)
    with pytest.raises(sim.RunInterrupted):
        _interrupt_after(scenario, flushed, 3)
    assert len(datasets(flushed)["t"]) > 0

    def killed(*args, **kwargs):
        raise _KilledAfterTheScenario

    for left in ("checkpoint only", "checkpoint and scenario", "rows beyond the checkpoint"):
        d = tmp_path / left.replace(" ", "_")
        with monkeypatch.context() as m:  # the run stops where the record would be created
            m.setattr(record, "RecordWriter", killed)
            with pytest.raises(_KilledAfterTheScenario):
                run(scenario, d)
        assert sorted(p.name for p in d.iterdir()) == ["checkpoint.npz", "scenario.toml"]
        assert record.read_checkpoint(d)["step"] == 0
        text = (d / "scenario.toml").read_text()
        if left == "checkpoint only":
            (d / "scenario.toml").unlink()
        elif left == "rows beyond the checkpoint":
            (d / "trajectory.h5").write_bytes((flushed / "trajectory.h5").read_bytes())
        res = cli_in_process("resume", d, "--quiet")
        assert res.returncode == 0, (left, res.stderr)
        assert_same_record(d, reference[0])
        assert (d / "scenario.toml").read_text() == text, left


def test_a_crash_between_commit_and_checkpoint_is_truncated(tmp_path, reference, monkeypatch):
    """Rows written after the last checkpoint (a crash after the record's commit, before the checkpoint
    file) are cut on resume, and the result is still bit-identical."""
    scenario = scenario_from_dict(small(), name="small")
    calls = []
    original = record.write_checkpoint

    def crashing(directory, state):
        calls.append(state["step"])
        if len(calls) == 3:
            raise KeyboardInterrupt  # stands for the process dying here
        original(directory, state)

    monkeypatch.setattr(record, "write_checkpoint", crashing)
    with pytest.raises(KeyboardInterrupt):
        run(scenario, tmp_path / "run", checkpoint_every=10)
    monkeypatch.setattr(record, "write_checkpoint", original)
    with h5py.File(tmp_path / "run" / "trajectory.h5", "r") as f:
        assert f["J"].shape[0] == 30  # committed, though the checkpoint says 20
    assert record.read_checkpoint(tmp_path / "run")["step"] == 20
    resume(tmp_path / "run")
    assert_same_record(tmp_path / "run", reference[0])


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_cleanly_and_resumes(tmp_path, reference, sig, status):
    path = write_scenario(tmp_path / "small.toml", small())
    out = tmp_path / "run"
    proc = start_cli("run", path, "--out", out, "--quiet", "--checkpoint-every", 5)
    wait_for_checkpoint(out, 20, proc)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == status, stderr
    assert "Traceback" not in stderr
    line = stderr.strip().splitlines()[-1]
    assert f"interrupted by {sig.name} at step" in line and f"kltaichi resume {out}" in line
    assert (out / "checkpoint.npz").exists() and not (out / "summary.json").exists()
    step = record.read_checkpoint(out)["step"]
    with h5py.File(out / "trajectory.h5", "r") as f:
        assert f["J"].shape[0] == step  # the record is flushed to the checkpoint's step
    res = cli("resume", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert_same_record(out, reference[0])


def test_a_record_read_mid_run_is_a_consistent_prefix(tmp_path, reference):
    path = write_scenario(tmp_path / "small.toml", small())
    out = tmp_path / "run"
    proc = start_cli("run", path, "--out", out, "--quiet", "--checkpoint-every", 3)
    seen = []
    while proc.poll() is None:
        try:
            tr = Trajectory.load(out)
            seen.append({k: np.asarray(tr.arrays[k]) for k in ("t", "J", "positions", "mu_d", "agent_step")})
        except record.RunFileError:
            pass  # not started yet
        time.sleep(0.01)
    assert proc.returncode == 0, proc.communicate()
    final = datasets(reference[0])
    assert len(seen) >= 3
    for snapshot in seen:
        rows = len(snapshot["t"])
        assert len(snapshot["J"]) == rows and len(snapshot["positions"]) == rows and len(snapshot["mu_d"]) == rows
        for key, value in snapshot.items():
            np.testing.assert_array_equal(value, final[key][:rows], err_msg=key)


def test_resume_refusals_and_messages(tmp_path, reference):
    # a finished run: said so, exit 0, nothing changed
    res = cli("resume", reference[0])
    assert res.returncode == 0 and "holds a finished run; nothing to resume" in res.stdout
    # an interrupted run whose scenario was edited
    scenario = scenario_from_dict(small(), name="small")
    out = tmp_path / "run"
    with pytest.raises(sim.RunInterrupted):
        _interrupt_after(scenario, out, 12)
    text = (out / "scenario.toml").read_text()
    (out / "scenario.toml").write_text(text.replace("gain = 1.0", "gain = 2.0"))
    res = cli("resume", out)
    assert res.returncode == 2 and "does not match the checkpoint's scenario" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    (out / "scenario.toml").write_text(text)
    # a checkpoint from another package version: a warning, then the run continues
    state = record.read_checkpoint(out)
    state["versions"] = {"kltaichi": "0.0.1", "taichi": "1.7.0"}
    record.write_checkpoint(out, state)
    res = cli("resume", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert "warning: the run started with kltaichi 0.0.1" in res.stderr
    assert_same_record(out, reference[0])
    # no checkpoint and no summary
    empty = tmp_path / "empty"
    empty.mkdir()
    sim._write_scenario(empty, scenario)
    res = cli("resume", empty)
    assert res.returncode == 2 and "checkpoint.npz: missing" in res.stderr


def _interrupt_after(scenario, out, steps):
    """run() stopped as a signal would stop it, after ``steps`` steps."""
    original = sim._Loop.step
    count = [0]

    def step(self, k, p):
        count[0] += 1
        if count[0] == steps:
            os.kill(os.getpid(), signal.SIGINT)
        return original(self, k, p)

    sim._Loop.step = step
    try:
        return run(scenario, out)
    finally:
        sim._Loop.step = original


# ---------------------------------------------------------------------------------------------- divergence
_COMMAND = sim.command


def _nan_at(step):
    """The law's command, with a NaN velocity at the given step."""
    original = _COMMAND

    def command(kind, obj, p, *args):
        cmd = original(kind, obj, p, *args)
        if _nan_at.k == step:
            cmd.u[2] = np.nan
        _nan_at.k += 1
        return cmd
    _nan_at.k = 0
    return command


def test_divergence_keeps_the_record_to_the_last_finite_step(tmp_path, monkeypatch):
    scenario = scenario_from_dict(small(t_end=10.0), name="small")
    monkeypatch.setattr(sim, "command", _nan_at(7))
    tr = simulate(scenario)
    assert tr.info["status"] == "diverged" and tr.info["diverged_step"] == 7
    assert "velocity is not finite" in tr.info["diverged_reason"] and tr.J.shape == (7,)
    monkeypatch.setattr(sim, "command", _nan_at(7))
    streamed = run(scenario, tmp_path / "run")
    assert streamed.info["status"] == "diverged"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["diverged_step"] == 7 and summary["steps"] == 6
    np.testing.assert_array_equal(Trajectory.load(tmp_path / "run").positions, tr.positions)


def test_cli_divergence_exits_3_with_one_line(tmp_path):
    d = small(t_end=2.0)
    d["law"]["gain"] = 1e12  # commands ~1e13 length/s: beyond any reachable speed
    # a real process: the exit status and that nothing but the one line reaches stderr
    res = subprocess_cli("run", write_scenario(tmp_path / "wild.toml", d), "--out", tmp_path / "run", "--quiet")
    assert res.returncode == 3, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "the state diverged at step 0" in lines[0] and "beyond any reachable speed" in lines[0]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "diverged"


def test_speed_beyond_u_max_is_divergence(monkeypatch):
    d = small(t_end=2.0)
    d["law"]["u_max"] = 5.0
    original = _COMMAND

    def command(*args):
        cmd = original(*args)
        cmd.u[0] = [6.0, 0.0]  # a law that ignored its own limit
        return cmd

    monkeypatch.setattr(sim, "command", command)
    tr = simulate(scenario_from_dict(d))
    assert tr.info["status"] == "diverged" and "beyond law.u_max" in tr.info["diverged_reason"]


# ---------------------------------------------------------------------------------------------- damaged inputs
def _damage_cases(base: Path):
    """(name, function that damages a copy of the run directory)."""
    def missing_record(d):
        (d / "trajectory.h5").unlink()

    def truncated(d):
        data = (d / "trajectory.h5").read_bytes()
        (d / "trajectory.h5").write_bytes(data[: len(data) // 3])

    def corrupt(d):
        (d / "trajectory.h5").write_bytes(os.urandom(4096))

    def wrong_shape(d):
        with h5py.File(d / "trajectory.h5", "r+") as f:
            del f["positions"]
            f.create_dataset("positions", data=np.zeros((151, 8, 3)))

    def unknown_format(d):
        with h5py.File(d / "trajectory.h5", "r+") as f:
            f.attrs["format"] = "something-else"

    def missing_series(d):
        with h5py.File(d / "trajectory.h5", "r+") as f:
            del f["mu_d"]

    def short_series(d):
        with h5py.File(d / "trajectory.h5", "r+") as f:
            f["J"].resize(40, axis=0)

    def bad_scenario(d):
        (d / "scenario.toml").write_text("[workspace\nextent = 1")

    def bad_npz(d):
        (d / "trajectory.h5").unlink()
        (d / "trajectory.npz").write_bytes(b"PK\x03\x04 not really a zip")

    def bad_summary(d):
        (d / "summary.json").write_text("{not json")

    return [("missing record", missing_record, "trajectory.h5"), ("truncated", truncated, "trajectory.h5"),
            ("corrupt", corrupt, "trajectory.h5"), ("wrong shape", wrong_shape, "positions"),
            ("unknown format", unknown_format, "unknown format"), ("missing series", missing_series, "'mu_d'"),
            ("short series", short_series, "J has 40 rows"), ("bad scenario", bad_scenario, "scenario.toml"),
            ("legacy npz damaged", bad_npz, "trajectory.npz"), ("bad summary", bad_summary, "summary.json")]


def _snapshot(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.mark.parametrize("case", range(10), ids=[c[0] for c in _damage_cases(Path("."))])
@pytest.mark.parametrize("command", ["render", "figures"])
def test_damaged_run_directory_gives_one_line(tmp_path, reference, case, command):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(reference[0], d)
    name, damage, what = _damage_cases(d)[case]
    damage(d)
    before = _snapshot(d)
    res = cli(command, d)
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert what in lines[0], lines[0]
    assert _snapshot(d) == before  # nothing written, nothing changed


def test_damaged_checkpoint_gives_one_line(tmp_path):
    scenario = scenario_from_dict(small(), name="small")
    out = tmp_path / "run"
    with pytest.raises(sim.RunInterrupted):
        _interrupt_after(scenario, out, 12)
    for damage in (b"", b"garbage", (out / "checkpoint.npz").read_bytes()[:100]):
        (out / "checkpoint.npz").write_bytes(damage)
        before = _snapshot(out)
        res = cli("resume", out)
        assert res.returncode == 2 and "checkpoint.npz: unreadable" in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert _snapshot(out) == before
    (out / "checkpoint.npz").unlink()
    (out / "trajectory.h5").write_bytes(b"x" * 100)
    state = {"positions": np.zeros((8, 2)), "step": 12, "rows": 12, "agent_rows": 12,
             "scenario_hash": record.scenario_hash(scenario), "versions": record.versions(),
             "rng_state": np.random.default_rng(0).bit_generator.state, "accumulators": {}}
    record.write_checkpoint(out, state)
    res = cli("resume", out)
    assert res.returncode == 2 and "trajectory.h5" in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_resolved_scenarios_hash_the_same_after_a_round_trip(tmp_path, path):
    """The hash a checkpoint stores is the resolved file's; reading that file back gives the same hash
    (so resume accepts every shipped scenario) and the same scenario."""
    scenario = load_scenario(path)
    sim._write_scenario(tmp_path, scenario)
    back = sim.read_run_scenario(tmp_path)
    assert back == scenario
    assert record.scenario_hash(back) == record.scenario_hash(sim.read_run_scenario(tmp_path))


def test_robots_with_the_centralised_filter_resume_bit_for_bit(tmp_path):
    """robots_50_unicycle (centralised safety filter; 64², 12 steps, a checkpoint every 3): stopped after 5 steps and
    resumed, the record equals an uninterrupted run's bit for bit; the checkpoint carries the filter's warm start
    as a list of floats (OSQP's answer depends on it in the last bits: tests/test_robots.py)."""
    d = scenario_to_dict(load_scenario(SCENARIOS / "robots_50_unicycle.toml"))
    d["workspace"]["resolution"] = 64
    d["time"]["t_end"] = 12 * d["time"]["dt"]
    d["output"].update(video=False, figures=False, checkpoint_every=3)
    scenario = scenario_from_dict(d, name="robots")
    run(scenario, tmp_path / "whole")
    with pytest.raises(sim.RunInterrupted):
        _interrupt_after(scenario, tmp_path / "resumed", 5)
    state = record.read_checkpoint(tmp_path / "resumed")
    warm = state["filter_warm"]
    assert 3 <= state["step"] <= 5 and isinstance(warm, list) and len(warm) > 0
    assert all(isinstance(v, float) for v in warm)
    resume(tmp_path / "resumed")
    assert_same_record(tmp_path / "resumed", tmp_path / "whole")


def test_a_new_run_empties_the_old_one_so_that_a_kill_midway_leaves_a_run_directory(tmp_path, monkeypatch):
    """Replacing a run (its files, a checkpoint and a frames directory): every other file goes first, then
    scenario.toml, summary.json and checkpoint.npz in that order, directories by rmtree and files by unlink, and
    the directory is left empty; a kill after any one removal leaves what check_run_directory still takes for a
    run's, so the next run into it is not refused."""
    import shutil

    out = tmp_path / "run"
    run(scenario_from_dict(small(t_end=1.0), name="old"), out)
    (out / "frames").mkdir()
    (out / "frames" / "0001.png").write_bytes(b"x")
    (out / "checkpoint.npz").write_bytes(b"")  # as a stopped run's (a finished one has removed it)
    names = sorted(p.name for p in out.iterdir())
    assert {"scenario.toml", "summary.json", "checkpoint.npz", "trajectory.h5", "frames"} <= set(names)
    removed = []
    real_unlink, real_rmtree = Path.unlink, shutil.rmtree

    def unlink(self, *args, **kwargs):
        removed.append(("unlink", self.name))
        return real_unlink(self, *args, **kwargs)

    def rmtree(path, *args, **kwargs):
        removed.append(("rmtree", Path(path).name))
        return real_rmtree(path, *args, **kwargs)

    real_iterdir = Path.iterdir

    def iterdir(self):  # the directory listed in reverse order: the removal order must not depend on it
        return iter(sorted(real_iterdir(self), reverse=True))

    monkeypatch.setattr(Path, "unlink", unlink)
    monkeypatch.setattr(shutil, "rmtree", rmtree)
    monkeypatch.setattr(Path, "iterdir", iterdir)
    sim._prepare_directory(out)
    monkeypatch.undo()
    assert out.is_dir() and not any(out.iterdir())
    order = [name for _, name in removed]
    assert sorted(order) == names and order[-3:] == ["scenario.toml", "summary.json", "checkpoint.npz"]
    assert ("rmtree", "frames") in removed and all(kind == "unlink" for kind, name in removed if name != "frames")
    for k in range(len(order)):  # killed after k removals: the rest is still a run directory
        left = tmp_path / f"left{k}"
        left.mkdir()
        for name in order[k:]:
            (left / name).mkdir() if name == "frames" else (left / name).write_bytes(b"")
        sim.check_run_directory(left)


def test_a_thinned_run_stopped_and_resumed_is_bit_identical(tmp_path):
    """record_every = 3 (per-agent rows every third step) with a checkpoint every 4 steps (64², 20 steps), stopped
    after 10 steps:
    the checkpoint counts the record's rows and per-agent rows apart (as the file holds them) and names the arch
    and precision it ran on; resumed, the record equals an uninterrupted run's bit for bit."""
    from kltaichi import backend

    d = small(t_end=4.0, record_every=3, checkpoint_every=4)
    d["workspace"]["resolution"] = 64
    scenario = scenario_from_dict(d, name="thinned")
    run(scenario, tmp_path / "whole")
    with pytest.raises(sim.RunInterrupted):
        _interrupt_after(scenario, tmp_path / "resumed", 10)
    state = record.read_checkpoint(tmp_path / "resumed")
    stored = datasets(tmp_path / "resumed")
    assert state["rows"] == len(stored["t"]) and state["agent_rows"] == len(stored["agent_step"])
    assert state["rows"] != state["agent_rows"]  # the two counts are kept apart
    assert state["arch"] == backend.current().arch and state["precision"] == backend.current().precision
    assert "filter_warm" in state and state["filter_warm"] is None  # no robots
    resume(tmp_path / "resumed")
    assert_same_record(tmp_path / "resumed", tmp_path / "whole")


def test_read_interrupted_run_says_what_is_wrong_in_one_line(tmp_path, monkeypatch):
    """Every refusal of read_interrupted_run names the file and the way on: no directory; a finished run; a
    directory holding no run; a step-0 checkpoint (which carries its scenario) with scenario.toml edited, or
    missing from a checkpoint that carries none, or carrying a scenario that is not text or does not match its
    hash."""
    def refusal(d):
        with pytest.raises(record.RunFileError) as err:
            sim.read_interrupted_run(d)
        text = str(err.value)
        assert "\n" not in text
        return text

    assert refusal(tmp_path / "nowhere") == f"{tmp_path / 'nowhere'}: no such run directory"
    ended = tmp_path / "ended"
    ended.mkdir()
    (ended / "summary.json").write_text("{}")
    assert refusal(ended) == (f"{ended / 'checkpoint.npz'}: missing; the run in {ended} has ended (see its "
                              f"summary.json), there is nothing to continue")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert refusal(empty) == (f"{empty / 'checkpoint.npz'}: missing; {empty} holds no interrupted run, start one "
                              f"with `kltaichi run SCENARIO --out {empty}`")

    def killed(*args, **kwargs):
        raise _KilledAfterTheScenario

    scenario = scenario_from_dict(small(), name="small")
    d = tmp_path / "started"
    with monkeypatch.context() as m:  # a step-0 checkpoint and scenario.toml, then the kill
        m.setattr(record, "RecordWriter", killed)
        with pytest.raises(_KilledAfterTheScenario):
            run(scenario, d)
    state = record.read_checkpoint(d)
    assert isinstance(state.get("scenario_toml"), str)
    assert sim.read_interrupted_run(d)[0] == scenario
    text = (d / "scenario.toml").read_text()
    (d / "scenario.toml").write_text(text.replace("gain = 1.0", "gain = 2.0"))
    assert refusal(d) == (f"{d / 'scenario.toml'}: does not match the checkpoint's scenario (it was edited after "
                          f"the run started); restore it or start a new run")
    (d / "scenario.toml").unlink()
    assert sim.read_interrupted_run(d)[0] == scenario  # the scenario the checkpoint carries
    damaged = "the checkpoint is damaged, start the run again"
    for carried, message in ((None, f"{d / 'scenario.toml'}: missing; the checkpoint cannot be continued without "
                                    f"the run's scenario, start the run again"),
                             (["not", "text"], f"{d / 'checkpoint.npz'}: its scenario is not text; {damaged}"),
                             (state["scenario_toml"].replace("gain = 1.0", "gain = 2.0"),
                              f"{d / 'checkpoint.npz'}: its scenario does not match its hash; {damaged}")):
        changed = dict(state, scenario_toml=carried)
        if carried is None:
            changed.pop("scenario_toml")
        record.write_checkpoint(d, changed)
        assert refusal(d) == message
