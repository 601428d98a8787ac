"""Sweeps: many runs of one base scenario over axes of values, on a Dask cluster (``kltaichi sweep``).

A sweep file (``scenarios/sweeps/*.toml``)::

    [sweep]
    base = "../scale_500.toml"   # relative to this file, or absolute
    mode = "product"             # every combination of the axes; "zip": axes of equal length, element-wise
    repeats = 1                  # runs per combination; repeat r adds r to agents.seed
    [sweep.axes]
    "agents.count" = [50, 100, 200]
    [sweep.set]                  # applied to every member
    "output.video" = false

Every member is validated before anything runs; an invalid member refuses the whole sweep. Members run as
ordinary streamed runs (:func:`kltaichi.simulate.run`) in ``DIR/runs/<member>/``, on worker processes that
each initialise Taichi once (with cores / workers threads) and reuse one grid per extent and resolution.
``DIR/results.csv`` has a row per member; ``DIR/sweep.toml`` is the resolved sweep; the figures are
``DIR/sweep_*.png``. A rerun skips members whose directory holds a complete run of the same resolved
scenario.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import re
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
                    agents["seed"] = (agents.get("seed", 0) if isinstance(agents.get("seed", 0), int) else 0) + r
                scenario = scenario_from_dict(tree, name=f"{base.stem}_{index:03d}")
            except ScenarioError as exc:
                raise SweepError(f"{label}: {exc}") from None
            name = f"{index:03d}_" + "_".join(f"{k.split('.')[-1]}={_slug(v)}" for k, v in values.items())
            members.append(Member(index, name + (f"_r{r}" if repeats > 1 else ""), values, r, scenario))
    return Sweep(path=path, base=base, mode=mode, repeats=repeats, axes=axes, overrides=overrides,
                 members=tuple(members))


# ---------------------------------------------------------------------------------------------- one member
_WORKER = {"threads": None, "grids": {}}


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


def run_member(tree: dict, name: str, directory: str, threads: int | None) -> dict:
    """Run one member (its resolved scenario tree) into ``directory``; never raises: returns its row
    fields (status ``ok`` or ``failed`` with the error)."""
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
        if trajectory.info.get("status") == "diverged":
            return {"status": "failed", "error": f"diverged at step {trajectory.info['diverged_step']}: "
                                                 f"{trajectory.info['diverged_reason']}"}
        if scenario.output.figures:
            from .figures import write_figures

            write_figures(trajectory, directory)
        if scenario.output.video:
            from .render import render_video

            render_video(trajectory, Path(directory) / "animation.mp4", fps=scenario.output.fps,
                         every=scenario.output.every, progress=False)
        return {"status": "ok", "error": ""}
    except Exception as exc:  # noqa: BLE001 - a failed member is recorded and the sweep goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}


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


def write_results(directory: Path, sweep: Sweep, rows: list) -> None:
    keys = ["member", "name", *sweep.axes, "repeat", "status", "error", *RESULT_SCALARS]
    for row in rows:
        keys += [k for k in row if k not in keys]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in sorted(rows, key=lambda r: r["member"]):
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in keys})
    with atomic_path(directory / "results.csv") as tmp:
        Path(tmp).write_text(text.getvalue())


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


def run_sweep(sweep: Sweep, directory, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True) -> list[dict]:
    """Run every member not already complete in ``directory`` on a Dask cluster; returns results.csv's rows.

    Without ``scheduler``, a ``LocalCluster`` of ``workers`` spawned processes (default: one per core), each
    with cores / workers Taichi threads. With ``scheduler``, the cluster at that address (its workers must
    see ``directory``). Ctrl-C cancels the members still running; finished ones stay, and a rerun skips them.
    """
    directory = Path(directory)
    check_sweep_directory(directory)
    (directory / "runs").mkdir(parents=True, exist_ok=True)
    with atomic_path(directory / "sweep.toml") as tmp:
        Path(tmp).write_text("# Resolved sweep (every member validated).\n" + dumps_toml(sweep.resolved()) + "\n")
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
    write_results(directory, sweep, rows)
    if todo:
        _run_on_dask(sweep, directory, todo, rows, workers, scheduler, progress, skipped)
    write_results(directory, sweep, rows)
    try:
        from .sweep_figures import write_sweep_figures

        write_sweep_figures(directory, sweep.axes, sweep.mode, rows)
    except Exception as exc:  # noqa: BLE001 - a figure never loses the results
        import sys

        print(f"kltaichi: warning: sweep figures not written ({type(exc).__name__}: {exc})", file=sys.stderr)
    return rows


def _run_on_dask(sweep, directory, todo, rows, workers, scheduler, progress, skipped):
    import dask
    from distributed import Client, LocalCluster, as_completed

    from .progress import SweepProgress

    cores = default_workers()
    cluster = None
    if scheduler:
        client = Client(scheduler)
        threads = None
    else:
        workers = workers or cores
        threads = max(1, cores // workers)
        with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                              "distributed.worker.daemon": False, "logging.distributed": "error"}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=50)
            client = Client(cluster)
    bar = SweepProgress(len(sweep.members), skipped, enabled=progress)
    futures = {}
    import signal
    import threading

    def stop(signum, frame):  # noqa: ARG001 - signal handler signature
        raise KeyboardInterrupt

    old_handlers, interrupted = {}, False
    if threading.current_thread() is threading.main_thread():  # Ctrl-C or SIGTERM: stop, keep what finished
        old_handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for m in sorted(todo, key=lambda m: -m.work):  # largest first: the last ones to finish are short
            tree = scenario_to_dict(m.scenario)
            fut = client.submit(run_member, tree, m.scenario.name, str(directory / "runs" / m.name), threads,
                                key=f"member-{m.index}-{m.name}", pure=False)
            futures[fut] = m
        bar.running(min(len(futures), workers or len(futures)))
        for fut in as_completed(futures):
            m = futures[fut]
            outcome = fut.result()
            rows.append(member_row(sweep, m, outcome, directory / "runs" / m.name))
            write_results(directory, sweep, rows)
            bar.done(outcome["status"] == "ok", m.name, outcome.get("error", ""))
    except KeyboardInterrupt:
        interrupted = True
        for fut in futures:
            fut.cancel()
        raise
    finally:
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        if interrupted:  # the table gets every member that finished, also while the cluster shut down
            recorded = {r["member"] for r in rows}
            for m in todo:
                d = directory / "runs" / m.name
                if m.index not in recorded and completed(m, d):
                    rows.append(member_row(sweep, m, {"status": "ok"}, d))
            write_results(directory, sweep, rows)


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
