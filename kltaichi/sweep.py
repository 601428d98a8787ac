"""Sweeps: many runs of one base scenario over axes of values (``kltaichi sweep``).

A sweep file (``scenarios/sweeps/*.toml``)::

    [sweep]
    base = "../scale_500.toml"   # relative to this file, or absolute
    mode = "product"             # every combination of the axes; "zip": axes of equal length, element-wise
    repeats = 1                  # runs per combination; repeat r adds r to agents.seed (a random start)
    [sweep.axes]
    "agents.count" = [50, 100, 200]
    [sweep.set]                  # applied to every member
    "output.video" = false

Every member is validated before anything runs; an invalid member refuses the whole sweep. Members run as
ordinary streamed runs (:func:`kltaichi.simulate.run`) in ``DIR/runs/<member>/``. Where they run
(:func:`run_sweep`): one worker runs them in this process, one after another (no second process, no cluster);
N ≥ 2 workers are N spawned processes on this machine (a process pool, no Dask); ``--scheduler`` submits them to
a Dask cluster. Each worker process initialises Taichi once (with cores / workers threads) and reuses one grid
per extent and resolution. ``DIR/results.csv`` has a row per member; ``DIR/sweep.toml`` is the resolved sweep;
the figures are ``DIR/sweep_*.png``. A rerun skips members whose directory holds a complete run of the same
resolved scenario, resumes the ones interrupted at a checkpoint, and starts no worker when nothing is left.

Fixed costs, measured by ``kltaichi bench sweep`` (see :func:`bench_sweep_parts`) on two cores: a spawned worker
costs its start (spawn, Python, this module's import: 0.3–0.4 s), the run's imports and Taichi's initialisation
(0.3 s) and its kernel builds (0.6–0.8 s with Taichi's offline cache filled), the workers side by side; one worker
in this process pays the last two only. Building the kernels once before the workers start does not pay on two
cores: with an empty cache two workers compile side by side in the time one takes (10.7–10.9 s, 13.4 s alone).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import re
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import record
from .atomic import atomic_path
from .scenario import (Scenario, ScenarioError, _toml_value, apply_overrides, dumps_toml, scenario_from_dict,
                       scenario_to_dict)

MODES = ("product", "zip")
#: Summary scalars copied into results.csv (in this order), then the flattened step-time split.
RESULT_SCALARS = ("steps", "t_end", "H", "D", "J", "alpha_H", "beta_D", "mean_error", "cov_error", "mean_dist_ct",
                  "max_dist_ct", "J_increases", "saturation_count", "min_pair_distance", "t_D", "t_centroid",
                  "t_J_settled", "H_times_n", "wall_s", "ms_per_step", "ms_labelling", "ms_reduction", "ms_host_law")


class SweepError(ValueError):
    """A sweep file or member that cannot run: one line naming the member and the field."""


@dataclass(frozen=True)
class Member:
    """One run of a sweep: its index, directory name, axis values, repeat and validated scenario."""

    index: int
    name: str
    values: dict
    repeat: int
    scenario: Scenario

    @property
    def work(self) -> int:
        """Pixels × steps, the estimate of its cost."""
        ws = self.scenario.workspace
        x0, x1, y0, y1 = ws.extent
        ny = round((y1 - y0) / ((x1 - x0) / ws.resolution))
        return ws.resolution * ny * (self.scenario.time.steps + 1)


@dataclass(frozen=True)
class Sweep:
    path: Path
    base: Path
    mode: str
    repeats: int
    axes: dict
    overrides: dict
    members: tuple = field(default_factory=tuple)

    def resolved(self) -> dict:
        """The resolved sweep (absolute base, every setting, the member table) as TOML-ready tables."""
        return {"sweep": {"base": str(self.base), "mode": self.mode, "repeats": self.repeats,
                          "axes": {k: list(v) for k, v in self.axes.items()}, "set": dict(self.overrides)},
                "members": {m.name: {"index": m.index, "repeat": m.repeat, **{k: v for k, v in m.values.items()}}
                            for m in self.members}}


def _describe(values: dict) -> str:
    return ", ".join(f"{k}={_toml_value(v) if not isinstance(v, str) else v}" for k, v in values.items())


def _slug(value) -> str:
    text = _toml_value(value) if not isinstance(value, str) else value
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-")[:24] or "x"


def _read_toml(path: Path, label: str) -> dict:
    """A TOML file's tables, or a :class:`SweepError` starting with ``label``."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SweepError(f"{label} cannot be read ({exc.strerror}); check the path") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SweepError(f"{label} is not valid TOML ({exc})") from None


def load_sweep(path) -> Sweep:
    """Read a sweep file and validate every member (a :class:`SweepError` with one line otherwise)."""
    path = Path(path)
    data = _read_toml(path, f"{path}:")
    extra = sorted(set(data) - {"sweep"})
    if "sweep" not in data or not isinstance(data["sweep"], dict):
        raise SweepError(f"{path}: needs a [sweep] section (base, mode, repeats, [sweep.axes], [sweep.set])")
    if extra:
        raise SweepError(f"{path}: {extra[0]}: unknown section; a sweep file holds only [sweep]")
    s = data["sweep"]
    unknown = sorted(set(s) - {"base", "mode", "repeats", "axes", "set"})
    if unknown:
        raise SweepError(f"sweep.{unknown[0]}: unknown key in [sweep]; the keys are base, mode, repeats, axes, set")
    if not isinstance(s.get("base"), str):
        raise SweepError("sweep.base: missing or not a string; give the base scenario's path, relative to this file")
    base = Path(s["base"])
    base = (path.parent / base).resolve() if not base.is_absolute() else base
    mode = s.get("mode", "product")
    if mode not in MODES:
        raise SweepError(f"sweep.mode: must be one of 'product', 'zip', got {mode!r}")
    repeats = s.get("repeats", 1)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise SweepError(f"sweep.repeats: must be a positive integer, got {repeats!r}")
    axes = s.get("axes", {})
    if not isinstance(axes, dict) or not axes:
        raise SweepError("sweep.axes: missing or empty; give at least one dotted key with a list of values")
    for key, values in axes.items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"sweep.axes.{key}: must be a non-empty list of values, got {values!r}")
    if mode == "zip" and len({len(v) for v in axes.values()}) > 1:
        lengths = ", ".join(f"{k}: {len(v)}" for k, v in axes.items())
        raise SweepError(f"sweep.axes: mode = \"zip\" needs axes of equal length ({lengths})")
    overrides = s.get("set", {})
    if not isinstance(overrides, dict):
        raise SweepError("sweep.set: must be a table of dotted keys and values ([sweep.set])")
    base_data = _read_toml(base, f"sweep.base: {base}")
    keys = list(axes)
    combos = (list(itertools.product(*axes.values())) if mode == "product" else list(zip(*axes.values())))
    members = []
    for combo in combos:
        values = dict(zip(keys, combo))
        for r in range(repeats):
            index = len(members)
            label = f"member {index} ({_describe(values)}{f', repeat {r}' if repeats > 1 else ''})"
            try:
                tree = apply_overrides(base_data, {**overrides, **values})
                if r:
                    agents = tree.setdefault("agents", {})
                    if isinstance(agents, dict) and "positions" in agents:
                        raise SweepError(
                            f"sweep.repeats: {repeats} repeats need a seeded random start, but agents.positions fixes "
                            f"it, so every repeat would be the same run; set repeats = 1, or place the agents at "
                            f"random (agents.count and agents.seed instead of agents.positions)")
                    agents["seed"] = (agents.get("seed", 0) if isinstance(agents.get("seed", 0), int) else 0) + r
                scenario = scenario_from_dict(tree, name=f"{base.stem}_{index:03d}")
            except ScenarioError as exc:
                raise SweepError(f"{label}: {exc}") from None
            name = f"{index:03d}_" + "_".join(f"{k.split('.')[-1]}={_slug(v)}" for k, v in values.items())
            members.append(Member(index, name + (f"_r{r}" if repeats > 1 else ""), values, r, scenario))
    return Sweep(path=path, base=base, mode=mode, repeats=repeats, axes=axes, overrides=overrides,
                 members=tuple(members))


# ---------------------------------------------------------------------------------------------- one member
#: This process's worker state: its grids (one per extent, resolution and quadrature) and, for the timings of
#: ``kltaichi bench sweep``, when it began its set-up (``entry``) and when Taichi was ready (``ready``), epoch s.
_WORKER = {"grids": {}, "entry": None, "ready": None}


def _init_worker(threads: int | None) -> None:
    """Import the run's modules and initialise Taichi (CPU, ``threads`` threads) once in this process; a backend
    that cannot start is left for the first member to report."""
    if _WORKER["ready"] is not None:
        return
    _WORKER["entry"] = time.time()
    from . import backend, simulate  # noqa: F401 - the imports are part of what is timed
    from .cells import VoronoiGrid  # noqa: F401

    try:
        backend.init("cpu", threads=threads)
    except backend.BackendError:
        pass
    _WORKER["ready"] = time.time()


def _pool_worker(threads: int, pids, stop) -> None:
    """A pool process's set-up: its pid to the parent (which stops it with SIGTERM on Ctrl-C), the parent's
    stop event, SIGINT ignored outside a run (a terminal's Ctrl-C reaches every process of the group: the
    parent decides), then Taichi."""
    import signal

    pids.put(os.getpid())
    _WORKER["stop"] = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the parent while it started us
    _init_worker(threads)


def _worker_grid(scenario: Scenario, threads: int | None):
    """This process's Taichi (initialised once, with ``threads`` CPU threads) and its grid for the member's
    extent, resolution and quadrature (allocated once per worker)."""
    from . import backend
    from .cells import VoronoiGrid

    backend.init("cpu", threads=threads)
    ws = scenario.workspace
    key = (tuple(ws.extent), ws.resolution, ws.quadrature)
    grid = _WORKER["grids"].get(key)
    if grid is None:
        grid = _WORKER["grids"][key] = VoronoiGrid(ws.extent, ws.resolution, quadrature=ws.quadrature)
    return grid


def _run_member(tree: dict, name: str, directory: str, threads: int | None) -> dict:
    """Run one member (its resolved scenario tree) into ``directory``: its row fields (status ``ok`` or
    ``failed`` with the error) and its timings (``pid``, ``t_start``, ``t_end``, ``kernel_s``). A signal during
    the run raises :class:`kltaichi.simulate.RunInterrupted` after a checkpoint; nothing else is raised."""
    from .simulate import RunInterrupted

    t_start = time.time()
    timing = {"pid": os.getpid(), "t_start": t_start, "entry": _WORKER["entry"], "ready": _WORKER["ready"],
              "kernel_s": 0.0}
    try:
        scenario = scenario_from_dict(tree, name=name)
        grid = _worker_grid(scenario, threads)
        from .simulate import resume, run

        trajectory = None
        if (Path(directory) / record.CHECKPOINT).exists():  # interrupted earlier: continue it if it is this member
            try:
                if record.read_checkpoint(directory)["scenario_hash"] == record.scenario_hash(scenario):
                    trajectory = resume(directory, grid=grid)
            except record.RunFileError:
                trajectory = None
        if trajectory is None:
            trajectory = run(scenario, directory, grid=grid)
        info = trajectory.info
        if info.get("first_step_s") is not None:  # the first step's excess over a later one: kernel builds
            timing["kernel_s"] = max(0.0, info["first_step_s"] - 1e-3 * (info.get("ms_per_later_step") or 0.0))
        if info.get("status") == "diverged":
            return {"status": "failed", "error": f"diverged at step {info['diverged_step']}: "
                                                 f"{info['diverged_reason']}", **timing, "t_end": time.time()}
        if scenario.output.figures:
            from .figures import write_figures

            write_figures(trajectory, directory)
        if scenario.output.video:
            from .render import render_video

            render_video(trajectory, Path(directory) / "animation.mp4", fps=scenario.output.fps,
                         every=scenario.output.every, progress=False)
        return {"status": "ok", "error": "", **timing, "t_end": time.time()}
    except RunInterrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - a failed member is recorded and the sweep goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                **timing, "t_end": time.time()}


def run_member(tree: dict, name: str, directory: str, threads: int | None) -> dict:
    """Run one member on a Dask worker (a thread, where no signal reaches the run); never raises: returns its
    row fields (status ``ok``, ``failed`` with the error, or ``interrupted``) and its timings."""
    from .simulate import RunInterrupted

    _init_worker(threads)
    try:
        return _run_member(tree, name, directory, threads)
    except RunInterrupted as exc:
        return {"status": "interrupted", "error": str(exc)}


def _pool_member(tree: dict, name: str, directory: str, threads: int) -> dict:
    """Run one member in a pool process. Stopped by a signal (the parent's on Ctrl-C, or the pool's when another
    worker died), the run writes its checkpoint, then this process exits: the member resumes there on a rerun."""
    from .simulate import RunInterrupted

    if _WORKER.get("stop") is not None and _WORKER["stop"].is_set():  # the sweep stopped before this member began
        return {"status": "interrupted", "error": ""}
    try:
        return _run_member(tree, name, directory, threads)
    except RunInterrupted as exc:
        status = exc.exit_status
    import gc

    gc.collect()  # the traceback's frames held the record's file: closed now
    sys.stderr.flush()
    os._exit(status)


def completed(member: Member, directory: Path) -> bool:
    """Whether ``directory`` holds a complete run of exactly this member's resolved scenario."""
    from .simulate import read_run_scenario

    summary = directory / record.SUMMARY
    if not summary.is_file() or (directory / record.CHECKPOINT).exists():
        return False
    try:
        done = read_run_scenario(directory)
        status = json.loads(summary.read_text()).get("status")
    except (record.RunFileError, ValueError):
        return False
    return status == "finished" and record.scenario_hash(done) == record.scenario_hash(member.scenario)


# ---------------------------------------------------------------------------------------------- the sweep
def member_row(sweep: Sweep, member: Member, outcome: dict, directory: Path) -> dict:
    """results.csv's row: axis values, repeat, status, error, the summary's scalars and convergence metrics."""
    row = {"member": member.index, "name": member.name, **member.values, "repeat": member.repeat,
           "status": outcome["status"], "error": outcome.get("error", "")}
    summary = {}
    if outcome["status"] == "ok":
        try:
            summary = json.loads((directory / record.SUMMARY).read_text())
        except (OSError, ValueError):
            row.update(status="failed", error="summary.json unreadable")
    split = summary.get("split_ms_per_step", {})
    flat = {**summary, "ms_labelling": split.get("labelling"), "ms_reduction": split.get("reduction"),
            "ms_host_law": split.get("host_law"), "ms_safety_filter": split.get("safety_filter")}
    for key in RESULT_SCALARS:
        row[key] = flat.get(key)
    for key, value in flat.items():  # every other scalar of the summary
        if key not in row and (value is None or isinstance(value, (int, float))):
            row[key] = value
    return row


def results_text(sweep: Sweep, rows: list) -> str:
    """results.csv's text for these rows (sorted by member)."""
    keys = ["member", "name", *sweep.axes, "repeat", "status", "error", *RESULT_SCALARS]
    for row in rows:
        keys += [k for k in row if k not in keys]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in sorted(rows, key=lambda r: r["member"]):
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in keys})
    return text.getvalue()


def _write_text(path: Path, text: str) -> bool:
    """Replace ``path`` atomically with ``text`` unless it holds that text already; whether it wrote."""
    try:
        if path.read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return True


def write_results(directory: Path, sweep: Sweep, rows: list) -> bool:
    """Write results.csv (atomically; untouched when it holds these rows already); whether it wrote."""
    return _write_text(directory / "results.csv", results_text(sweep, rows))


def read_results(directory: Path) -> list[dict]:
    with open(directory / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def read_sweep_directory(directory) -> tuple[dict, str, list[dict]]:
    """(axes, mode, rows) of a sweep directory, from its sweep.toml and results.csv."""
    directory = Path(directory)
    try:
        resolved = tomllib.loads((directory / "sweep.toml").read_text(encoding="utf-8"))["sweep"]
        rows = read_results(directory)
        return resolved["axes"], resolved["mode"], rows
    except (OSError, KeyError, ValueError, UnicodeDecodeError) as exc:
        raise SweepError(f"{directory}: not a readable sweep directory ({type(exc).__name__}: {exc})") from None


def check_sweep_directory(directory: Path) -> None:
    if directory.exists() and not directory.is_dir():
        raise SweepError(f"--out: {directory} exists and is not a directory; choose another path")
    if directory.is_dir() and any(directory.iterdir()) and not (directory / "sweep.toml").is_file():
        raise SweepError(f"--out: {directory} is not empty and holds no sweep (no sweep.toml); choose a new or empty "
                         f"directory")


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def _figures_current(directory: Path, sweep: Sweep) -> bool:
    """Whether every sweep figure exists and was written after results.csv (so it shows these results)."""
    from .sweep_figures import figure_names

    try:
        results = (directory / "results.csv").stat().st_mtime_ns
        return all((directory / name).stat().st_mtime_ns >= results for name in figure_names(sweep.axes, sweep.mode))
    except OSError:
        return False


def run_sweep(sweep: Sweep, directory, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, timings: dict | None = None) -> list[dict]:
    """Run every member not already complete in ``directory``; returns results.csv's rows.

    Without ``scheduler``, on this machine with ``workers`` workers (default: one per core), at most one per
    member left: one worker runs the members in this process, one after another, with all of Taichi's CPU
    threads; N ≥ 2 are N spawned processes, each with cores / N Taichi threads. With ``scheduler``, on the Dask
    cluster at that address (its workers must see ``directory``). Nothing is started when every member is
    complete, and then results.csv and the figures are rewritten only if they changed. Ctrl-C (SIGINT) or
    SIGTERM stops the sweep (a ``KeyboardInterrupt``): finished members stay, running ones on this machine write
    a checkpoint, and a rerun skips the first and resumes the others. ``timings``, a dict, gets where the wall
    time went (seconds; see :func:`_breakdown`).
    """
    t0 = time.time()
    directory = Path(directory)
    check_sweep_directory(directory)
    (directory / "runs").mkdir(parents=True, exist_ok=True)
    _write_text(directory / "sweep.toml", "# Resolved sweep (every member validated).\n"
                + dumps_toml(sweep.resolved()) + "\n")
    rows, todo = [], []
    for m in sweep.members:
        d = directory / "runs" / m.name
        if completed(m, d):
            rows.append(member_row(sweep, m, {"status": "ok"}, d))
        else:
            todo.append(m)
    skipped = len(rows)
    if skipped and not todo and progress:
        print(f"sweep: all {skipped} members already complete, skipped")
    changed = write_results(directory, sweep, rows)
    clock = {"t0": t0, "runner": "none", "outcomes": [], "retried": 0, "checked": time.time()}
    if todo:
        workers = max(1, min(workers or default_workers(), len(todo)))
        clock["begin"] = time.time()
        if scheduler:
            clock["runner"] = "dask"
            _run_on_dask(sweep, directory, todo, rows, scheduler, progress, skipped, clock)
        elif workers == 1 and _here_ok():
            clock["runner"] = "here"
            _run_here(sweep, directory, todo, rows, progress, skipped, clock)
        else:
            clock["runner"] = "pool"
            _run_on_pool(sweep, directory, todo, rows, workers, progress, skipped, clock)
        clock["end"] = time.time()
        changed = write_results(directory, sweep, rows) or changed
    if changed or todo or not _figures_current(directory, sweep):
        try:
            from .sweep_figures import write_sweep_figures

            write_sweep_figures(directory, sweep.axes, sweep.mode, rows)
        except Exception as exc:  # noqa: BLE001 - a figure never loses the results
            print(f"kltaichi: warning: sweep figures not written ({type(exc).__name__}: {exc})", file=sys.stderr)
    if timings is not None:
        timings.update(_breakdown(clock, time.time()))
    return rows


def _breakdown(clock: dict, t_done: float) -> dict:
    """Where a sweep's wall time went, along the worker that finished last (seconds).

    ``runner`` (``none``: nothing to run; ``here``: this process; ``pool``: spawned processes; ``dask``),
    ``wall``; then parts that add up to it: ``setup`` (directory, sweep.toml, the checks of finished members),
    ``start`` (pool: spawning that worker, Python's start and this module's import), ``init`` (the worker's
    imports of the run's modules and Taichi's initialisation), ``kernels`` (its kernel builds: its members'
    first steps less a later step), ``simulation`` (the rest of its members' runs), ``idle`` (its waits between
    members), ``collect`` (from its last member's end until every result is in and the workers have stopped),
    ``figures`` (results.csv and the sweep's figures) and ``other``. Also ``members_s`` (every member's run time,
    summed), ``members`` (how many ran) and ``retried`` (members run again after their worker process died)."""
    out = {"runner": clock["runner"], "wall": t_done - clock["t0"], "members": len(clock["outcomes"]),
           "retried": clock["retried"], "members_s": sum(o["t_end"] - o["t_start"] for o in clock["outcomes"])}
    parts = dict.fromkeys(("setup", "start", "init", "kernels", "simulation", "idle", "collect", "figures"), 0.0)
    if "begin" not in clock:  # nothing to run
        parts["setup"] = clock["checked"] - clock["t0"]
        parts["figures"] = t_done - clock["checked"]
    else:
        parts["setup"] = clock["begin"] - clock["t0"]
        parts["figures"] = t_done - clock["end"]
        mine = []
        if clock["outcomes"]:
            last = max(clock["outcomes"], key=lambda o: o["t_end"])
            mine = sorted((o for o in clock["outcomes"] if o["pid"] == last["pid"] and o["t_start"] >= (
                last["ready"] or 0)), key=lambda o: o["t_start"])
        if mine and mine[0]["entry"] is not None and mine[0]["ready"] is not None:
            first = mine[0]
            start = clock.get("pool_start", clock["begin"])
            parts["setup"] += start - clock["begin"]
            parts["start"] = max(0.0, first["entry"] - start) if clock["runner"] == "pool" else 0.0
            parts["init"] = max(0.0, first["ready"] - max(first["entry"], start))  # 0: set up by an earlier sweep
            runs = sum(o["t_end"] - o["t_start"] for o in mine)
            parts["kernels"] = sum(o["kernel_s"] for o in mine)
            parts["simulation"] = runs - parts["kernels"]
            parts["idle"] = max(0.0, (mine[-1]["t_end"] - max(first["ready"], start)) - runs)
            parts["collect"] = clock["end"] - mine[-1]["t_end"]
    out.update(parts)
    out["other"] = out["wall"] - sum(parts.values())
    return out


class _Stop:
    """While active (in the main thread), SIGINT and SIGTERM raise KeyboardInterrupt; the old handlers after."""

    def __enter__(self):
        import signal
        import threading

        def stop(signum, frame):  # noqa: ARG001 - signal handler signature
            raise KeyboardInterrupt

        self._old = {}
        if threading.current_thread() is threading.main_thread():
            self._old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        import signal

        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        return False


def _here_ok() -> bool:
    """Whether members can run in this process: its Taichi not yet initialised, or on the CPU in double
    precision (as a worker's)."""
    from . import backend

    used = backend._current
    return used is None or (used.arch == "cpu" and used.precision == "f64")


def _record_interrupted(sweep, directory, todo, rows) -> None:
    """After an interruption: every member that finished, also while the workers stopped, gets its row."""
    recorded = {r["member"] for r in rows}
    for m in todo:
        d = directory / "runs" / m.name
        if m.index not in recorded and completed(m, d):
            rows.append(member_row(sweep, m, {"status": "ok"}, d))
    write_results(directory, sweep, rows)


def _finished(sweep, directory, m, outcome, rows, bar, clock) -> None:
    rows.append(member_row(sweep, m, outcome, directory / "runs" / m.name))
    if "t_end" in outcome:
        clock["outcomes"].append(outcome)
    write_results(directory, sweep, rows)
    bar.done(outcome["status"] == "ok", m.name, outcome.get("error", ""))


def _run_here(sweep, directory, todo, rows, progress, skipped, clock) -> None:
    """One worker: the members in this process, in order, with every CPU thread; no second process."""
    from .progress import SweepProgress
    from .simulate import RunInterrupted

    threads = default_workers()
    bar = SweepProgress(len(sweep.members), skipped, enabled=progress)
    interrupted = False
    try:
        with _Stop():
            try:
                _init_worker(threads)
                bar.running(1)
                for m in todo:
                    outcome = _run_member(scenario_to_dict(m.scenario), m.scenario.name,
                                          str(directory / "runs" / m.name), threads)
                    _finished(sweep, directory, m, outcome, rows, bar, clock)
            except RunInterrupted:  # the member wrote its checkpoint: a rerun resumes it
                raise KeyboardInterrupt from None
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        bar.close()
        _WORKER["grids"].clear()  # the caller's process keeps no grid of the sweep's
        if interrupted:
            _record_interrupted(sweep, directory, todo, rows)


def _run_on_pool(sweep, directory, todo, rows, workers, progress, skipped, clock) -> None:
    """N ≥ 2 workers: spawned processes of a pool, each with cores / N Taichi threads, the largest members first,
    never more submitted than there are workers. A worker process that dies (killed, out of memory, crashed)
    breaks the pool, whose other runs stop at a checkpoint: the members it held run again (resuming there), each
    alone, in a new pool, and a member whose worker dies while it runs alone is recorded as failed."""
    import multiprocessing
    import signal
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from .progress import SweepProgress

    threads = max(1, default_workers() // workers)
    context = multiprocessing.get_context("spawn")
    queue = sorted(todo, key=lambda m: -m.work)  # largest first: the last ones to finish are short
    suspects: set[int] = set()  # members that were running when a worker died: each runs alone
    running: dict = {}  # future -> member
    pool = pids = stop = None
    bar = SweepProgress(len(sweep.members), skipped, enabled=progress)
    interrupted = False

    def may_submit() -> bool:
        if not queue or len(running) >= workers:
            return False
        if any(m.index in suspects for m in running.values()):
            return False  # a suspect runs alone
        return not (running and queue[0].index in suspects)  # the next is a suspect: it waits to run alone

    def again(m) -> None:
        suspects.add(m.index)
        queue.insert(0, m)
        clock["retried"] += 1

    try:
        with _Stop():
            while queue or running:
                if pool is None:
                    pids, stop = context.SimpleQueue(), context.Event()
                    clock.setdefault("pool_start", time.time())
                    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_pool_worker,
                                               initargs=(threads, pids, stop))
                broken = False
                while may_submit():
                    m = queue.pop(0)
                    # a submission may start a worker: it begins with SIGINT blocked, so that a terminal's Ctrl-C
                    # does not interrupt its imports (it ignores SIGINT before unblocking it)
                    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
                    try:
                        fut = pool.submit(_pool_member, scenario_to_dict(m.scenario), m.scenario.name,
                                          str(directory / "runs" / m.name), threads)
                    except (BrokenProcessPool, RuntimeError):  # a worker died before this submission
                        queue.insert(0, m)
                        broken = True
                        break
                    finally:
                        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                    running[fut] = m
                bar.running(len(running))
                done = wait(running, return_when=FIRST_COMPLETED).done if running and not broken else ()
                for fut in list(done):
                    m = running.pop(fut)
                    try:
                        outcome = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        if completed(m, directory / "runs" / m.name):  # it finished, its result was lost
                            outcome = {"status": "ok", "error": ""}
                        elif m.index in suspects and not running:
                            outcome = {"status": "failed", "error": (
                                "its worker process died while it ran alone (killed, out of memory or crashed); "
                                f"try it alone with `kltaichi run {directory / 'runs' / m.name / 'scenario.toml'}`")}
                        else:
                            again(m)
                            continue
                    _finished(sweep, directory, m, outcome, rows, bar, clock)
                if broken:  # every other future fails too: their members run again, each alone, in a new pool
                    for fut, m in list(running.items()):
                        try:
                            _finished(sweep, directory, m, fut.result(), rows, bar, clock)
                        except BrokenProcessPool:
                            again(m)
                    running.clear()
                    pool.shutdown(wait=True)
                    pool = None
    except KeyboardInterrupt:
        interrupted = True
        for fut in running:
            fut.cancel()
        if stop is not None:  # a worker still starting runs nothing; a running one writes its checkpoint and exits
            stop.set()
            while not pids.empty():
                try:
                    os.kill(pids.get(), signal.SIGTERM)
                except (ProcessLookupError, PermissionError):
                    pass
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        if interrupted:
            _record_interrupted(sweep, directory, todo, rows)


def _run_on_dask(sweep, directory, todo, rows, scheduler, progress, skipped, clock) -> None:
    """``--scheduler``: the members on the Dask cluster at that address, the largest first. Ctrl-C cancels the
    members still running; finished ones stay."""
    from distributed import Client, as_completed

    from .progress import SweepProgress

    client = Client(scheduler)
    bar = SweepProgress(len(sweep.members), skipped, enabled=progress)
    futures = {}
    interrupted = False
    try:
        with _Stop():
            for m in sorted(todo, key=lambda m: -m.work):  # largest first: the last ones to finish are short
                fut = client.submit(run_member, scenario_to_dict(m.scenario), m.scenario.name,
                                    str(directory / "runs" / m.name), None, key=f"member-{m.index}-{m.name}",
                                    pure=False)
                futures[fut] = m
            bar.running(len(futures))
            for fut in as_completed(futures):
                m = futures[fut]
                _finished(sweep, directory, m, fut.result(), rows, bar, clock)
    except KeyboardInterrupt:
        interrupted = True
        for fut in futures:
            fut.cancel()
        raise
    finally:
        bar.close()
        client.close()
        if interrupted:
            _record_interrupted(sweep, directory, todo, rows)


def dry_run_table(sweep: Sweep) -> str:
    keys = list(sweep.axes)
    lines = [f"{'member':>6}  {'name':<40} " + " ".join(f"{k:>14}" for k in keys) + f" {'pixels x steps':>16}"]
    for m in sweep.members:
        lines.append(f"{m.index:>6}  {m.name:<40} " + " ".join(f"{_describe({k: m.values[k]}).split('=', 1)[1]:>14}"
                                                             for k in keys) + f" {m.work:>16.3g}")
    total = sum(m.work for m in sweep.members)
    lines.append(f"{len(sweep.members)} members, {total:.3g} pixel-steps in all (mode {sweep.mode}, "
                 f"{sweep.repeats} repeat{'s' if sweep.repeats > 1 else ''})")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- bench sweep
#: (key of run_sweep's timings, label) of the parts of ``kltaichi bench sweep``'s table, in their order.
BENCH_PARTS = (("process", "process start and exit: Python, imports, reading the sweep"),
               ("setup", "setup: directory, sweep.toml, finished members checked"),
               ("start", "worker processes started (spawn, Python, import)"),
               ("init", "worker imports of the run's modules, Taichi init"),
               ("kernels", "kernel builds (first steps less a later step)"),
               ("simulation", "members' simulation"),
               ("idle", "waits between members"),
               ("collect", "result collection, workers stopped"),
               ("figures", "results.csv and the sweep's figures"),
               ("other", "other"))


def _timed_sweep() -> None:
    """The process of one timed sweep of ``kltaichi bench sweep``: ``python -c "from kltaichi.sweep import
    _timed_sweep; _timed_sweep()" SWEEP DIR WORKERS`` runs SWEEP into DIR on WORKERS workers, as ``kltaichi
    sweep --quiet`` does, and prints one JSON line: the members ok, the members, and run_sweep's timings."""
    path, out, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
    timings: dict = {}
    rows = run_sweep(load_sweep(path), out, workers=workers, progress=False, timings=timings)
    print(json.dumps({"ok": sum(r["status"] == "ok" for r in rows), "members": len(rows), "timings": timings}))


def bench_sweep_parts(base, members: int = 4, resolution: int = 600, steps: int = 1500, repeats: int = 3,
                      out=None) -> dict:
    """``kltaichi bench sweep``: ``members`` runs of the scenario ``base`` (thesis_5_2_1_multi) over the gain (0.5,
    1, 1.5, ...) at ``resolution`` pixels along x for ``steps`` steps, as a sweep on 1 and on 2 workers.

    Each timed sweep runs from an empty directory in a new process, as ``kltaichi sweep`` does (one worker runs
    the members in that process, and would find Taichi initialised and its kernels built if it ran in this
    one); the two worker counts alternate, ``repeats`` times each. Prints the wall times (medians and ranges),
    the speed-up (the median of the repeats' ratios) and a table of where the time went (medians of each part;
    for 2 workers along the worker that finished last: see :func:`_breakdown`). Returns {workers: [results]}.
    """
    import shutil
    import statistics
    import subprocess
    import tempfile

    out = out or sys.stdout
    gains = [0.5 * (i + 1) for i in range(members)]
    print(f"kltaichi bench sweep: {members} members of {Path(base).stem} ({resolution}², {steps} steps = t_end "
          f"{steps * 0.2:g} s, gain {_toml_value(gains)}); each sweep from an empty directory in a new process, "
          f"1 and 2 workers alternated, {repeats} repeats, medians", file=out)
    results: dict = {1: [], 2: []}
    code = "from kltaichi.sweep import _timed_sweep; _timed_sweep()"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = tmp / "bench.toml"
        path.write_text(f'[sweep]\nbase = {_toml_value(str(base))}\n[sweep.axes]\n"law.gain" = {_toml_value(gains)}\n'
                        f'[sweep.set]\n"time.t_end" = {steps * 0.2!r}\n"workspace.resolution" = {resolution}\n'
                        f'"output.video" = false\n"output.figures" = false\n')
        for r in range(repeats):
            for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
                directory = tmp / f"w{workers}_r{r}"
                t0 = time.perf_counter()
                res = subprocess.run([sys.executable, "-c", code, str(path), str(directory), str(workers)],
                                     capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if res.returncode != 0:
                    last = (res.stderr.strip().splitlines() or ["no message"])[-1]
                    raise RuntimeError(f"the sweep on {workers} workers failed (exit status {res.returncode}): {last}")
                data = json.loads(res.stdout.strip().splitlines()[-1])
                data["wall"] = wall
                data["timings"]["process"] = wall - data["timings"]["wall"]
                results[workers].append(data)
                shutil.rmtree(directory, ignore_errors=True)

    def med(values):
        return statistics.median(values)

    for workers in (1, 2):
        walls = [d["wall"] for d in results[workers]]
        ok = min(d["ok"] for d in results[workers])
        where = "in the sweep's own process" if workers == 1 else f"{workers} spawned worker processes"
        print(f"  --workers {workers}: {med(walls):7.2f} s  ({ok}/{members} members ok)  range {min(walls):.2f}–"
              f"{max(walls):.2f} s; {where}", file=out)
    ratios = [a["wall"] / b["wall"] for a, b in zip(results[1], results[2])]
    print(f"speed-up of 2 workers over 1: {med(ratios):.2f}× (median of the {repeats} repeats' ratios; range "
          f"{min(ratios):.2f}–{max(ratios):.2f}×)", file=out)
    print("", file=out)
    print(f"where the time goes (s, median of {repeats}; 2 workers: along the worker that finished last)", file=out)
    print(f"  {'part':<58} {'1 worker':>9} {'2 workers':>10}", file=out)
    for key, label in BENCH_PARTS:
        cells = [med([d["timings"][key] for d in results[w]]) for w in (1, 2)]
        text = ["–" if key == "start" and w == 1 else f"{c:.2f}" for w, c in zip((1, 2), cells)]
        print(f"  {label:<58} {text[0]:>9} {text[1]:>10}", file=out)
    print(f"  {'wall (the process, end to end)':<58} {med([d['wall'] for d in results[1]]):>9.2f} "
          f"{med([d['wall'] for d in results[2]]):>10.2f}", file=out)
    print(f"  {'every member run, summed (one or two at a time)':<58} "
          f"{med([d['timings']['members_s'] for d in results[1]]):>9.2f} "
          f"{med([d['timings']['members_s'] for d in results[2]]):>10.2f}", file=out)
    return results
