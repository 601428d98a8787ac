"""The host loop: grid → cell integrals → objectives → law → explicit Euler, recorded as a Trajectory.

No plotting here. Row k of every recorded series holds the state at t_k = k·Δt and the quantities
evaluated there (the velocity commanded at t_k, J at t_k, ...); the first row is the initial state.

:func:`simulate` keeps the record in memory. :func:`run` streams it into a run directory
(``trajectory.h5``, see :mod:`kltaichi.record`) with checkpoints, stops cleanly on SIGINT or SIGTERM
(:class:`RunInterrupted`), and :func:`resume` continues such a run; the result equals an uninterrupted run
bit for bit. Both stop at a diverging state (a non-finite position, velocity or J, or an impossible speed)
and keep the record up to the last finite step (``info["status"] == "diverged"``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import backend, record
from .cells import VoronoiGrid
from .geometry import confidence_radius2
from .laws import command
from .objectives import evaluate
from .scenario import Scenario, ScenarioError, dumps_toml, scenario_from_dict, scenario_to_dict
from .progress import Progress
from .robots import Fleet, boundary_violations, collisions

#: Scalar series (T,) written to metrics.csv, in this order.
SCALARS = ("t", "H", "D", "J", "dJdt", "dJdt_partial", "min_pair_distance", "saturated_count", "drift_floored",
           "sigma_p_regularised", "mean_error", "cov_error")
#: Every recorded series with its shape: T = steps + 1 rows (one per step), T_a rows for the per-agent series
#: (every ``output.record_every`` steps and the last one; T_a = T by default), n agents.
ARRAYS = {
    "t": "(T,)", "positions": "(T_a, n, 2)",
    "velocities": "(T_a, n, 2) the command for the point the law steers (after a safety filter; for unicycles the "
                  "look-ahead point's velocity, while positions holds the robots' centres)",
    "H": "(T,)", "D": "(T,)", "J": "(T,)",
    "dJdt": "(T,) J̇ along the commanded velocities: Σ ∂J/∂p_i·u_i + ∂J/∂t",
    "dJdt_partial": "(T,) ∂J/∂t (agents held fixed), eqs. 4.32–4.37",
    "mu_P": "(T, 2)", "Sigma_P": "(T, 2, 2)", "mu_d": "(T, 2)", "Sigma_d": "(T, 2, 2)",
    "dist_cH": "(T_a, n) ‖p_i − c_iᴴ‖", "dist_cD": "(T_a, n) ‖p_i − c_iᴰ‖ (0 where β = 0)",
    "dist_ct": "(T_a, n) ‖p_i − c̃_i‖", "saturated": "(T_a, n) bool, u_max acted", "mass": "(T_a, n) m_i",
    "min_pair_distance": "(T,)", "saturated_count": "(T,)", "drift_floored": "(T,) bool",
    "sigma_p_regularised": "(T,) bool", "stalled": "(T_a, n) bool", "mean_error": "(T,) ‖μ_d − μ_P‖",
    "cov_error": "(T,) ‖Σ_d − Σ_P‖_F",
    "in_target_ellipse": "(T,) bool, every agent inside the target's 95% ellipse",
    "mean_dist_ct": "(T,) mean over the agents of ‖p_i − c̃_i‖",
    "agent_step": "(T_a,) step index of each row of the per-agent series",
    "t_agents": "(T_a,) time of each row of the per-agent series",
    "wall_distance": "(T_a, n) signed distance to the nearer corridor wall, > 0 between the walls (with a geometry)",
    "min_wall_distance": "(T,) least wall_distance over the agents (with a geometry)",
    "outside_count": "(T,) agents outside the corridor (with a geometry)",
    "obstacle_pushes": "(T,) agents moved out of an obstacle onto its boundary in the step that led here (obstacles)",
    "inside_obstacle": "(T,) agents strictly inside an obstacle (obstacles; 0 at every step)",
    "law_positions": "(T_a, n, 2) the points the law steered: measured (noisy) and/or look-ahead points (robots)",
    "headings": "(T_a, n) unicycle heading θ, radians (robots.model = unicycle)",
    "unicycle_v": "(T_a, n) unicycle forward speed v (robots.model = unicycle)",
    "unicycle_omega": "(T_a, n) unicycle turn rate ω, rad/s (robots.model = unicycle)",
    "collision_count": "(T,) pairs of robots closer than 2r (robots)",
    "boundary_violations": "(T,) robots whose disc reaches outside the workspace (robots)",
    "actuator_saturations": "(T,) robots whose command an actuator limit cut (u_max, v_max, omega_max) (robots)",
    "filter_intervention_mean": "(T,) mean over the robots of ‖u_i − u⁰_i‖, the safety filter's change (robots)",
    "filter_intervention_max": "(T,) largest ‖u_i − u⁰_i‖ (robots)",
    "filter_slack": "(T,) relaxation an infeasible filter step needed, 0 when every constraint held (robots)",
}
#: The series recorded only for robots (a [robots] or [safety] section; docs/model.md §9).
ROBOT_SERIES = ("law_positions", "headings", "unicycle_v", "unicycle_omega", "collision_count", "boundary_violations",
                "actuator_saturations", "filter_intervention_mean", "filter_intervention_max", "filter_slack")
#: A speed beyond this many workspace diagonals per step is divergence when the scenario sets no u_max.
SPEED_BOUND_DIAGONALS = 100.0
#: Default wall time between checkpoints of a streamed run, seconds.
CHECKPOINT_WALL_S = 10.0
#: Exit statuses of a stopped run (the shell's 128 + signal number).
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}


class RunInterrupted(Exception):
    """A streamed run stopped at a signal after writing a checkpoint; ``step`` is where it resumes."""

    def __init__(self, signum: int, step: int, steps: int, directory: Path):
        super().__init__(f"interrupted by {signal.Signals(signum).name} at step {step} of {steps}")
        self.signum, self.step, self.steps, self.directory = signum, step, steps, directory

    @property
    def exit_status(self) -> int:
        return EXIT_SIGNAL.get(self.signum, 128 + self.signum)


@dataclass
class Trajectory:
    """A recorded run: ``arrays`` (see :data:`ARRAYS`; a dict, or a lazy mapping for a run read from disk),
    the resolved ``scenario`` and run ``info``."""

    arrays: dict
    scenario: Scenario
    info: dict = field(default_factory=dict)

    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def agent_steps(self) -> np.ndarray:
        """Step index of each row of the per-agent series (all steps unless ``output.record_every`` > 1)."""
        if "agent_step" in self.arrays:
            return np.asarray(self.arrays["agent_step"])
        return np.arange(len(self.arrays["t"]))

    @property
    def t_agents(self) -> np.ndarray:
        """Time of each row of the per-agent series."""
        return np.asarray(self.arrays["t"])[self.agent_steps]

    def summary(self) -> dict:
        """Final-state figures of merit plus the run's info (status, arch, wall time, ms per step)."""
        a = self.arrays
        J = np.asarray(a["J"])
        saturated_count = np.asarray(a["saturated_count"])
        dist_ct = np.asarray(a.row("dist_ct", -1) if hasattr(a, "row") else a["dist_ct"][-1])
        corridor = {}
        if "min_wall_distance" in a:
            corridor = {"min_wall_clearance": float(np.min(a["min_wall_distance"])),
                        "final_outside_count": int(a["outside_count"][-1])}
        elif "wall_distance" in a:  # runs recorded before min_wall_distance existed
            corridor = {"min_wall_clearance": float(np.min(a["wall_distance"])),
                        "final_outside_count": int(a["outside_count"][-1])}
        if "obstacle_pushes" in a:  # agents pushed out of obstacles (docs/model.md §8)
            corridor.update(obstacle_pushes=int(np.sum(a["obstacle_pushes"])),
                            steps_pushed=int(np.sum(np.asarray(a["obstacle_pushes"]) > 0)),
                            max_inside_obstacle=int(np.max(a["inside_obstacle"])))
        robots = {}
        if "collision_count" in a:  # what a testbed counts (docs/model.md §9)
            collided, outside = np.asarray(a["collision_count"]), np.asarray(a["boundary_violations"])
            slack = np.asarray(a["filter_slack"])
            r = self.scenario.robot_radius
            robots = {"robot_radius": r, "robot_model": (self.scenario.robots.model if self.scenario.robots
                                                         else "single-integrator"),
                      "safety_filter": self.scenario.safety_filter,
                      "collisions": int(collided.sum()), "steps_with_collision": int(np.sum(collided > 0)),
                      "boundary_violations": int(outside.sum()), "steps_with_boundary_violation": int(np.sum(outside > 0)),
                      "actuator_saturations": int(np.sum(a["actuator_saturations"])),
                      "filter_intervention_mean": float(np.mean(a["filter_intervention_mean"])),
                      "filter_intervention_max": float(np.max(a["filter_intervention_max"])),
                      "filter_slack_steps": int(np.sum(slack > 0)), "filter_slack_max": float(np.max(slack)),
                      "min_pair_distance_over_2r": (float(np.min(a["min_pair_distance"])) / (2 * r) if r > 0
                                                    else None)}
        return {
            "scenario": self.scenario.name,
            "status": self.info.get("status", "finished"),
            "agents": int((a.shapes["positions"] if hasattr(a, "shapes") else a["positions"].shape)[1]),
            "steps": int(len(a["t"]) - 1),
            "t_end": float(a["t"][-1]),
            "H": float(a["H"][-1]), "D": float(a["D"][-1]), "J": float(J[-1]),
            "alpha_H": float(self.scenario.law.alpha * a["H"][-1]),
            "beta_D": float(self.scenario.law.beta * a["D"][-1]),
            "mean_error": float(a["mean_error"][-1]), "cov_error": float(a["cov_error"][-1]),
            "mean_dist_ct": float(np.mean(dist_ct)), "max_dist_ct": float(np.max(dist_ct)),
            "J_increases": int(np.sum(np.diff(J) > 1e-9 * np.abs(J[:-1]))),
            **_j_rises(J, np.asarray(a["dJdt"]) if "dJdt" in a else None, self.scenario.time.dt),
            "saturation_count": int(np.sum(saturated_count)),
            "steps_saturated": int(np.sum(saturated_count > 0)),
            "drift_floored_steps": int(np.sum(a["drift_floored"])),
            "min_pair_distance": float(np.min(a["min_pair_distance"])),
            **corridor,
            **robots,
            **convergence_metrics(a["t"], a["D"], J, a["H"], a["mean_dist_ct"] if "mean_dist_ct" in a else None,
                                  int((a.shapes["positions"] if hasattr(a, "shapes") else a["positions"].shape)[1]),
                                  self.scenario.workspace.extent),
            **{k: v for k, v in self.info.items() if k != "status"},
        }

    # ------------------------------------------------------------------ persistence
    def save(self, directory) -> Path:
        """Write trajectory.h5, metrics.csv, scenario.toml and summary.json as the run directory.

        The files are written into a fresh temporary directory beside ``directory``, which then
        replaces it by renames: a reader sees the previous run or this one, never a mixture, and files
        of a previous run in that directory (an old video, old figures) do not survive. A directory
        that holds anything but a kltaichi run is refused (see :func:`check_run_directory`).
        """
        d = Path(directory)
        check_run_directory(d)
        d.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{d.name}.", suffix=".tmp", dir=d.parent))
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)
            arrays = {k: np.asarray(v) for k, v in self.arrays.items()}
            layout = {k: (v.shape[1:], v.dtype.type) for k, v in arrays.items()}
            writer = record.RecordWriter(tmp / record.RECORD, layout, ARRAYS, _record_attrs(self.scenario))
            writer.extend(arrays)
            writer.commit()
            _write_scenario(tmp, self.scenario)
            _write_results(tmp, self)
            if d.exists():
                old = d.parent / f".{d.name}.{os.getpid()}.old"
                os.rename(d, old)
                os.rename(tmp, d)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(tmp, d)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return d

    @classmethod
    def load(cls, directory) -> "Trajectory":
        """Read a run directory (``trajectory.h5`` lazily, or a legacy ``trajectory.npz``); every problem
        is a :class:`kltaichi.record.RunFileError` naming the file."""
        d = Path(directory)
        if not d.is_dir():
            raise record.RunFileError(f"{d}: no such run directory; make one with `kltaichi run SCENARIO --out {d}`")
        scenario = read_run_scenario(d)
        arrays = record.read_record(d)
        info = {}
        path = d / record.SUMMARY
        if path.exists():
            try:
                summary = json.loads(path.read_text())
                if not isinstance(summary, dict):
                    raise ValueError("not a JSON object")
            except (ValueError, UnicodeDecodeError) as exc:
                raise record.RunFileError(f"{path}: not valid JSON ({record._short(exc)}); the file is damaged") \
                    from None
            info = {k: summary[k] for k in ("status", "diverged_step", "diverged_reason", "arch", "precision",
                                            "resolution", "quadrature", "quadrature_overflow", "wall_s",
                                            "ms_per_step", "split_ms_per_step", "versions") if k in summary}
        return cls(arrays=arrays, scenario=scenario, info=info)


def _j_rises(J, dJdt, dt) -> dict:
    """Steps where J rose although the law predicted it would fall (dJ/dt < 0): explicit Euler's error at
    this Δt (docs/model.md §5; more ``time.substeps`` shrink it). The largest discrepancy is the actual
    change minus the predicted one, ΔJ − Δt·dJ/dt, at its step."""
    if dJdt is None or len(J) < 2:
        return {}
    change = np.diff(J)
    against = (change > 1e-9 * np.abs(J[:-1])) & (dJdt[:-1] < 0)
    gap = change - dt * dJdt[:-1]
    worst = int(np.argmax(np.where(against, gap, -np.inf))) if against.any() else None
    return {"J_rises_against_prediction": int(against.sum()),
            "largest_J_discrepancy": float(gap[worst]) if worst is not None else 0.0,
            "largest_J_discrepancy_step": worst}


#: Thresholds of the convergence metrics: D, the mean distance to c̃_i as a share of the mean cell radius, and
#: the band around J's final value.
CONVERGED_D, CONVERGED_CENTROID, SETTLED_J = 1e-3, 0.01, 0.01


def convergence_metrics(t, D, J, H, mean_dist_ct, n: int, extent) -> dict:
    """The run's convergence metrics (every summary has them): ``t_D``, the first time D ≤ 1e-3;
    ``t_centroid``, the first time the mean ‖p_i − c̃_i‖ ≤ 1% of the mean cell radius √(|Ω|/(πn));
    ``t_J_settled``, the time from which J stays within 1% of its final value; ``H_times_n``, the final H·n
    (constant across n for a centroidal tessellation of a fixed density). A time never reached is None."""
    t, D, J = np.asarray(t), np.asarray(D), np.asarray(J)

    def first(mask):
        idx = np.flatnonzero(mask)
        return float(t[idx[0]]) if len(idx) else None

    x0, x1, y0, y1 = extent
    radius = math.sqrt((x1 - x0) * (y1 - y0) / (math.pi * max(n, 1)))
    outside = np.flatnonzero(np.abs(J - J[-1]) > SETTLED_J * abs(J[-1]))
    return {"t_D": first(D <= CONVERGED_D),
            "t_centroid": first(np.asarray(mean_dist_ct) <= CONVERGED_CENTROID * radius)
            if mean_dist_ct is not None else None,
            "t_J_settled": float(t[outside[-1] + 1]) if len(outside) else float(t[0]),
            "H_times_n": float(np.asarray(H)[-1] * n)}


def read_run_scenario(directory) -> Scenario:
    """The resolved scenario of a run directory (a :class:`kltaichi.record.RunFileError` if it is missing or
    does not validate)."""
    path = Path(directory) / record.SCENARIO
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise record.RunFileError(f"{path}: missing; not a run directory") from None
    except UnicodeDecodeError as exc:
        raise record.RunFileError(f"{path}: not valid TOML ({record._short(exc)}); the file is damaged") from None
    return _parse_run_scenario(text, str(path), "the file is damaged")


def _parse_run_scenario(text: str, where: str, damage: str) -> Scenario:
    """The scenario of a resolved scenario's TOML ``text``; ``where`` starts and ``damage`` ends the message of
    a :class:`kltaichi.record.RunFileError` if it does not parse or validate."""
    import tomllib

    try:
        return scenario_from_dict(tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise record.RunFileError(f"{where}: not valid TOML ({record._short(exc)}); {damage}") from None
    except ScenarioError as exc:
        raise record.RunFileError(f"{where}: {exc}") from None


def _record_attrs(scenario: Scenario) -> dict:
    return {"scenario": scenario.name, "dt": scenario.time.dt, "steps": scenario.time.steps,
            "record_every": scenario.output.record_every, **{f"version_{k}": v for k, v in record.versions().items()}}


#: The first line of every scenario.toml a run writes: it tells a run's file from a scenario a user wrote (which
#: :func:`check_run_directory` must never let a run delete).
SCENARIO_HEADER = "# Resolved scenario of this run (every default filled in).\n"


def _scenario_text(scenario: Scenario) -> str:
    """The text of a run's scenario.toml: the resolved scenario, every default filled in."""
    return SCENARIO_HEADER + dumps_toml(scenario_to_dict(scenario)) + "\n"


def _write_scenario(directory: Path, scenario: Scenario) -> None:
    with record.atomic_path(directory / record.SCENARIO) as tmp:
        Path(tmp).write_text(_scenario_text(scenario), encoding="utf-8")


def _write_results(directory: Path, trajectory: Trajectory) -> None:
    """metrics.csv and summary.json, each replaced atomically."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(SCALARS)
    columns = [np.asarray(trajectory.arrays[k]) for k in SCALARS]
    for row in zip(*columns):
        writer.writerow([f"{float(v):.17g}" for v in row])
    with record.atomic_path(directory / record.METRICS) as tmp:
        Path(tmp).write_text(text.getvalue())
    with record.atomic_path(directory / record.SUMMARY) as tmp:
        Path(tmp).write_text(json.dumps(_json_safe(trajectory.summary()), indent=2, allow_nan=False) + "\n")


RUN_FILES = (record.RECORD, record.LEGACY_RECORD, record.CHECKPOINT, record.SCENARIO, record.SUMMARY, record.METRICS)


def check_run_directory(directory) -> None:
    """Raise ValueError unless ``directory`` is missing, empty, or a kltaichi run directory: a new run replaces
    the whole directory. A run directory has a summary.json or a checkpoint, or holds only what a run killed
    while it started can leave (see :func:`_left_by_a_starting_run`)."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise ValueError(f"{d} exists and is not a directory; choose another path")
    for parent in d.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{parent} is a file, so {d} cannot be created; choose another path")
            break
    if d.is_dir() and any(d.iterdir()) and not ((d / record.SUMMARY).is_file() or (d / record.CHECKPOINT).is_file()
                                                 or _left_by_a_starting_run(d)):
        raise ValueError(f"{d} is not empty and holds no kltaichi run (no summary.json or checkpoint.npz); a run "
                         f"replaces its output directory, so choose a new or empty one")


def _partial_file(name: str) -> bool:
    """Whether ``name`` is the temporary file :func:`kltaichi.atomic.atomic_path` writes a run file into
    (``.trajectory.k3j2x.h5``): a process killed while replacing that file leaves it behind."""
    return any(name.startswith(f".{stem}.") and name.endswith(suffix)
               for stem, suffix in map(os.path.splitext, RUN_FILES))


def _left_by_a_starting_run(d: Path) -> bool:
    """Whether ``d`` holds only what a run killed before its first checkpoint can leave: temporary run files,
    and a scenario.toml that a run wrote (its first line is :data:`SCENARIO_HEADER`, so a user's own scenario
    file is never taken for one), perhaps with a trajectory.h5. This release writes its checkpoint first, so
    such a directory holds temporary files only; runs started by earlier releases left the scenario and the
    record without a checkpoint."""
    names = {child.name: child for child in d.iterdir()}
    for name, child in names.items():
        if not child.is_file() or child.is_symlink():
            return False
        if name == record.SCENARIO:
            with open(child, "rb") as fh:
                if fh.readline() != SCENARIO_HEADER.encode():
                    return False
        elif name != record.RECORD and not _partial_file(name):
            return False
    return record.RECORD not in names or record.SCENARIO in names  # the scenario is written before the record


def _json_safe(value):
    """Summary values with inf/NaN as null, so summary.json is valid JSON."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def closest_pair_distance(positions: np.ndarray) -> float:
    """The smallest distance between two agents, exactly: agents sorted by x, then offsets k = 1, 2, …
    compared until every remaining x-gap exceeds the best distance found (O(n) per offset)."""
    n = len(positions)
    if n < 2:
        return math.inf
    p = positions[np.argsort(positions[:, 0], kind="stable")]
    best = math.inf
    for k in range(1, n):
        gaps = p[k:, 0] - p[:-k, 0]
        if gaps.min() >= best:
            break
        best = min(best, float(np.min(np.hypot(gaps, p[k:, 1] - p[:-k, 1]))))
    return best


def project(positions: np.ndarray, extent) -> np.ndarray:
    """Keep agents in Ω by projection onto the rectangle (the nearest point of Ω)."""
    x0, x1, y0, y1 = extent
    return np.column_stack([np.clip(positions[:, 0], x0, x1), np.clip(positions[:, 1], y0, y1)])


def agent_steps(steps: int, every: int) -> np.ndarray:
    """The steps at which the per-agent series are recorded: 0, every, 2·every, … and always the last."""
    rows = np.arange(0, steps + 1, every)
    return rows if rows[-1] == steps else np.append(rows, steps)


def validated(scenario: Scenario) -> Scenario:
    """The scenario validated again as a whole, exactly like a file: a scenario changed with
    ``dataclasses.replace`` (which skips the checks; use :meth:`Scenario.with_overrides`) is refused here
    with a :class:`kltaichi.ScenarioError` naming the field, not deep inside the loop."""
    try:
        return scenario_from_dict(scenario_to_dict(scenario), name=scenario.name)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"the scenario does not validate ({exc}); build it from a file or with "
                            f"Scenario.with_overrides, not dataclasses.replace") from None


class _Loop:
    """One run's fixed parts (grid, schedule, corridor) and its step: the state p at step k → that step's
    recorded row and the next state (docs/model.md §5)."""

    def __init__(self, scenario: Scenario, grid: VoronoiGrid | None, target=None):
        validated(scenario)  # a scenario changed with dataclasses.replace is checked here, with a clear message
        ws = scenario.workspace
        self.scenario = scenario
        #: obstacles removed from Ω (docs/model.md §8), or None; agents are pushed out of them after each step
        self.free = scenario.free_space()
        self.grid = grid or VoronoiGrid(ws.extent, ws.resolution, quadrature=ws.quadrature, obstacles=self.free)
        self.pushed = 0  # agents moved out of an obstacle since the last recorded step
        if target is None:
            self.schedule = scenario.schedule()
        else:
            from .targets import CallableTarget

            self.schedule = CallableTarget(target)
        #: t → the engine's TargetDensity for targets other than one Gaussian (None for one Gaussian)
        self.density = getattr(self.schedule, "density", None)
        self.corridor = scenario.geometry.corridor() if scenario.geometry is not None else None
        self.chi2_95 = confidence_radius2(0.95)  # Mahalanobis² of the 95% ellipse (docs/model.md §6)
        self.steps = scenario.time.steps
        self.recorded = set(agent_steps(self.steps, scenario.output.record_every).tolist())
        x0, x1, y0, y1 = ws.extent
        law = scenario.law
        self.speed_bound = (law.u_max * (1.0 + 1e-9) if law.u_max is not None
                            else SPEED_BOUND_DIAGONALS * math.hypot(x1 - x0, y1 - y0) / scenario.time.dt)
        #: Generator for any randomness drawn inside the loop; its state is checkpointed and restored.
        self.rng = np.random.default_rng([scenario.agents.seed, 1])
        self.overflow = 0  # candidate agents the sub-pixel rule dropped (cells smaller than a pixel)
        self.host = 0.0
        self.first_step_s: float | None = None  # wall time of this process's first step (see step)
        #: The robots' side (radius, filter, unicycles, noise; docs/model.md §9), None for the thesis's points.
        self.fleet = Fleet(scenario) if scenario.robots is not None or scenario.safety is not None else None
        self.filter_time = 0.0
        self._pending = None  # (step, reason) when a sub-step diverged: that step reports it

    def layout(self, n: int) -> dict:
        """Each recorded series → (row shape, dtype)."""
        f, b, i = np.float64, np.bool_, np.int64
        out = {"t": ((), f), "H": ((), f), "D": ((), f), "J": ((), f), "dJdt": ((), f), "dJdt_partial": ((), f),
               "mu_P": ((2,), f), "Sigma_P": ((2, 2), f), "mu_d": ((2,), f), "Sigma_d": ((2, 2), f),
               "min_pair_distance": ((), f), "saturated_count": ((), i), "drift_floored": ((), b),
               "sigma_p_regularised": ((), b), "mean_error": ((), f), "cov_error": ((), f),
               "in_target_ellipse": ((), b), "mean_dist_ct": ((), f),
               "positions": ((n, 2), f), "velocities": ((n, 2), f), "dist_cH": ((n,), f), "dist_cD": ((n,), f),
               "dist_ct": ((n,), f), "saturated": ((n,), b), "mass": ((n,), f), "stalled": ((n,), b),
               "agent_step": ((), i), "t_agents": ((), f)}
        if self.corridor is not None:
            out.update({"wall_distance": ((n,), f), "min_wall_distance": ((), f), "outside_count": ((), i)})
        if self.free is not None:
            out.update({"obstacle_pushes": ((), i), "inside_obstacle": ((), i)})
        if self.fleet is not None:
            out.update({"collision_count": ((), i), "boundary_violations": ((), i), "actuator_saturations": ((), i),
                        "filter_intervention_mean": ((), f), "filter_intervention_max": ((), f),
                        "filter_slack": ((), f)})
            if self.fleet.points_differ:
                out["law_positions"] = ((n, 2), f)
            if self.fleet.unicycle:
                out.update({"headings": ((n,), f), "unicycle_v": ((n,), f), "unicycle_omega": ((n,), f)})
        return out

    def filter_warm(self, value=None):
        """The centralised safety filter's warm start (its previous solution), as a list for the checkpoint;
        with ``value``, restore it (so a resumed run solves the same QPs from the same start, bit for bit)."""
        f = self.fleet.filter if self.fleet is not None else None
        if f is None:
            return None
        if value is not None:
            f._warm = np.array(value, dtype=np.float64)
        return None if f._warm is None else f._warm.tolist()

    def initial_state(self) -> np.ndarray:
        """The state at step 0: robot centres [n, 2], with headings [n, 3] for unicycles."""
        s = self.scenario
        p = project(s.initial_positions(), s.workspace.extent)
        return self.fleet.initial_state(p, s.initial_headings()) if self.fleet is not None else p

    def _evaluate(self, t: float, state: np.ndarray):
        """(target, cells, objective, command, robots' control or None, divergence reason or None) at time t
        and state (positions, or the robots' state, see :class:`kltaichi.robots.Fleet`)."""
        law = self.scenario.law
        target = self.schedule.at(t)
        p = state if self.fleet is None else self.fleet.law_points(state, self.rng)
        if self.density is not None:  # a mixture or an image (docs/model.md §8): the law uses its moments
            cells = self.grid.integrate(p, density=self.density(t), with_labels=False)
        else:
            cells = self.grid.integrate(p, target.mean, target.cov, target.mean_rate, target.cov_rate,
                                        with_labels=False)
        h0 = time.perf_counter()
        obj = evaluate(p, cells, target, law.alpha, law.beta)
        cmd = command(law.kind, obj, p, law.gain, law.u_max, law.gradient_floor)
        control = None
        if self.fleet is not None and np.all(np.isfinite(cmd.u)) and np.all(np.isfinite(state)):
            f0 = time.perf_counter()
            control = self.fleet.control(state, p, cmd.u)
            self.filter_time += time.perf_counter() - f0
        speed = np.hypot(cmd.u[:, 0], cmd.u[:, 1]) if len(p) else np.zeros(0)
        reason = None
        if not np.all(np.isfinite(state)):
            reason = "a position is not finite"
        elif not np.all(np.isfinite(cmd.u)) or (control is not None and not np.all(np.isfinite(control.u))):
            reason = "a commanded velocity is not finite"
        elif not math.isfinite(obj.J):
            reason = f"J is not finite ({obj.J})"
        elif speed.max(initial=0.0) > self.speed_bound:
            a = int(np.argmax(speed))
            reason = (f"agent {a} commanded {speed[a]:.4g} length/s, beyond "
                      f"{'law.u_max' if law.u_max is not None else 'any reachable speed'} ({self.speed_bound:.4g})")
        self.host += time.perf_counter() - h0
        return target, cells, obj, cmd, control, reason

    def _move(self, state: np.ndarray, cmd, control, h: float) -> np.ndarray:
        """One integration step of length h: Π_Ω(p + u h), or the robots' own step (kept in Ω)."""
        extent = self.scenario.workspace.extent
        if self.fleet is None:
            return self._push_out(project(state + cmd.u * h, extent))
        nxt = self.fleet.advance(state, control, h)
        nxt[:, :2] = self._push_out(project(nxt[:, :2], extent))
        return nxt

    def _push_out(self, p: np.ndarray) -> np.ndarray:
        """Agents inside an obstacle moved to the nearest point of ∂Ω_free (eq. 8.9, docs/model.md §8), and counted."""
        if self.free is None:
            return p
        q, moved = self.free.project(p)
        self.pushed += int(np.count_nonzero(moved))
        return q

    def _advance(self, k: int, state: np.ndarray, cmd, control):
        """The state at step k + 1: ``time.substeps`` explicit-Euler sub-steps of Δt/S from the state, the first
        with the command already evaluated at step k, each later one with the command at its own state."""
        tm = self.scenario.time
        h = tm.dt / tm.substeps
        state = self._move(state, cmd, control, h)
        for s in range(1, tm.substeps):
            *_, cmd, control, reason = self._evaluate(k * tm.dt + s * h, state)
            if reason is not None:
                return None, f"{reason} (sub-step {s} of {tm.substeps})"
            state = self._move(state, cmd, control, h)
        return state, None

    def step(self, k: int, state: np.ndarray):
        """(row, next state, divergence reason or None) at step k from the state (positions, or the robots'
        state [n, 2 or 3], see :class:`kltaichi.robots.Fleet`). The first call's wall time is kept in
        ``first_step_s``: it includes building the kernels (once per process), which later steps do not pay."""
        if self.first_step_s is not None:
            return self._step(k, state)
        t0 = time.perf_counter()
        out = self._step(k, state)
        self.first_step_s = time.perf_counter() - t0
        return out

    def _step(self, k: int, state: np.ndarray):
        if self._pending is not None and self._pending[0] == k:  # a sub-step towards this step diverged
            return None, None, self._pending[1]
        t = k * self.scenario.time.dt
        target, cells, obj, cmd, control, reason = self._evaluate(t, state)
        if reason is not None:
            return None, None, reason
        h0 = time.perf_counter()
        p = state if self.fleet is None else state[:, :2]  # the true positions
        steered = p if control is None else control.points  # the points the law steered
        e = p - target.mean
        row = {
            "t": t, "H": obj.H, "D": obj.D, "J": obj.J, "dJdt": cmd.dJ_dt_predicted, "dJdt_partial": obj.dJ_dt,
            "mu_P": obj.mu_p, "Sigma_P": obj.sigma_p, "mu_d": target.mean, "Sigma_d": target.cov,
            "min_pair_distance": closest_pair_distance(p), "saturated_count": int(cmd.saturated.sum()),
            "drift_floored": cmd.drift_floored, "sigma_p_regularised": obj.sigma_p_regularised,
            "mean_error": float(np.linalg.norm(target.mean - obj.mu_p)),
            "cov_error": float(np.linalg.norm(target.cov - obj.sigma_p)),
            "in_target_ellipse": bool(np.all(np.einsum("ni,ij,nj->n", e, np.linalg.inv(target.cov), e)
                                             <= self.chi2_95)),
            "positions": p, "velocities": cmd.u if control is None else control.u,
            "dist_cH": np.linalg.norm(steered - obj.coverage_point, axis=1),
            "dist_cD": np.linalg.norm(steered - obj.kl_point, axis=1),
            "dist_ct": (dist_ct := np.linalg.norm(steered - obj.combined_point, axis=1)),
            "mean_dist_ct": float(np.mean(dist_ct)) if len(dist_ct) else 0.0,
            "saturated": cmd.saturated, "mass": cells.mass, "stalled": obj.stalled, "agent_step": k, "t_agents": t,
        }
        self.overflow += cells.quadrature_overflow
        if self.free is not None:
            row.update(obstacle_pushes=self.pushed, inside_obstacle=int(np.count_nonzero(self.free.contains(p))))
            self.pushed = 0
        if self.corridor is not None:
            clearance, inside = self.corridor.clearance(p)
            row.update(wall_distance=clearance, min_wall_distance=float(np.min(clearance)),
                       outside_count=int(np.sum(~inside)))
        if self.fleet is not None:
            row.update(self._robot_row(state, cmd, control))
        self.host += time.perf_counter() - h0
        if k == self.steps:
            return row, state, None
        state_next, reason = self._advance(k, state, cmd, control)
        if reason is not None:  # this step is finite and recorded; the next one is where it diverged
            self._pending = (k + 1, reason)
            state_next = state
        return row, state_next, None

    def _robot_row(self, state: np.ndarray, cmd, control) -> dict:
        """What a testbed counts at this step (docs/model.md §9): collisions, boundary violations, actuator
        saturations, the filter's intervention and slack; with the look-ahead/measured points and (v, ω)."""
        fleet, p = self.fleet, state[:, :2]
        filtered = control.filtered
        intervention = filtered.intervention if filtered is not None else np.zeros(len(p))
        saturated = cmd.saturated if control.actuator_saturated is None else (cmd.saturated
                                                                               | control.actuator_saturated)
        row = {"collision_count": collisions(p, fleet.radius),
               "boundary_violations": boundary_violations(p, fleet.radius, self.scenario.workspace.extent),
               "actuator_saturations": int(np.sum(saturated)),
               "filter_intervention_mean": float(np.mean(intervention)) if len(p) else 0.0,
               "filter_intervention_max": float(np.max(intervention, initial=0.0)),
               "filter_slack": filtered.slack if filtered is not None else 0.0}
        if fleet.points_differ:
            row["law_positions"] = control.points
        if fleet.unicycle:
            row.update(headings=state[:, 2], unicycle_v=control.v, unicycle_omega=control.omega)
        return row


def _info(loop: _Loop, wall: float, rows: int, grid_time: dict, status: str, diverged=None) -> dict:
    split = {key: 1e3 * grid_time[key] / max(rows, 1) for key in ("labelling", "reduction")}
    split["host_law"] = 1e3 * loop.host / max(rows, 1)
    if loop.fleet is not None:
        split["safety_filter"] = 1e3 * loop.filter_time / max(rows, 1)  # part of host_law
    info = {"status": status, "arch": backend.current().arch, "precision": backend.current().precision,
            "device": backend.current().device, "resolution": loop.scenario.workspace.resolution,
            "quadrature": getattr(loop.grid, "quadrature", loop.scenario.workspace.quadrature),
            "quadrature_overflow": loop.overflow, "wall_s": wall, "ms_per_step": 1e3 * wall / max(rows, 1),
            "split_ms_per_step": split, "versions": record.versions()}
    if loop.first_step_s is not None:  # this process's first step, kernel builds included
        info["first_step_s"] = loop.first_step_s
        if rows > 1:
            info["ms_per_later_step"] = 1e3 * max(wall - loop.first_step_s, 0.0) / (rows - 1)
    if diverged is not None:
        info["diverged_step"], info["diverged_reason"] = diverged
    return info


class Diverged(RuntimeError):
    """A step of a :class:`Simulation` met a diverging state; ``step`` and ``reason`` say where and why."""

    def __init__(self, step: int, reason: str):
        super().__init__(f"the state diverged at step {step}: {reason}")
        self.step, self.reason = step, reason


class Simulation:
    """A run one step at a time, for notebooks and hardware in the loop (docs/model.md §5).

    ``sim = Simulation(scenario)``; ``row = sim.step()`` evaluates the current state (cell integrals,
    objectives, the command) and advances it by one step of explicit Euler, returning that step's recorded
    row (``row["positions"]``, ``row["velocities"]``, ``row["J"]``, … as in :data:`ARRAYS`); ``sim.run(until=t)``
    steps up to time t (default: the scenario's end) and returns the steps taken as a :class:`Trajectory`.
    Between steps ``sim.positions`` can be set (measured robot positions; kept inside Ω). :func:`simulate` is
    ``Simulation(scenario).run()``, bit for bit. ``target``, a callable ``t -> (mean, cov, mean_rate,
    cov_rate)``, replaces the scenario's target (:class:`kltaichi.targets.CallableTarget`).
    """

    def __init__(self, scenario: Scenario, grid: VoronoiGrid | None = None, target=None):
        self._loop = _Loop(scenario, grid, target)
        self.scenario = scenario
        self._p = self._loop.initial_state()
        self.k = 0
        self._rows: list[dict] = []
        self._wall = 0.0
        self._grid_before = dict(self._loop.grid.timings)

    @property
    def t(self) -> float:
        """The time of the state the next :meth:`step` evaluates, seconds."""
        return self.k * self.scenario.time.dt

    @property
    def done(self) -> bool:
        return self.k > self._loop.steps

    @property
    def positions(self) -> np.ndarray:
        """The agents' positions (robot centres) at the current step (a copy)."""
        return self._p[:, :2].copy()

    @positions.setter
    def positions(self, value) -> None:
        p = np.array(value, dtype=np.float64)
        if p.shape != (len(self._p), 2):
            raise ValueError(f"positions: expected shape {(len(self._p), 2)}, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("positions: contain NaN or infinity; give finite coordinates")
        state = self._p.copy()
        state[:, :2] = project(p, self.scenario.workspace.extent)
        self._p = state

    def step(self) -> dict:
        """Evaluate and record the current step, then advance the state; a :class:`Diverged` if it diverges."""
        if self.done:
            raise RuntimeError(f"the run ended at step {self._loop.steps} (t_end = {self.scenario.time.t_end} s)")
        t0 = time.perf_counter()
        row, p_next, reason = self._loop.step(self.k, self._p)
        self._wall += time.perf_counter() - t0
        if reason is not None:
            raise Diverged(self.k, reason)
        self._rows.append(row)
        self.k += 1
        self._p = p_next
        return row

    def run(self, until: float | None = None, progress: bool = False) -> Trajectory:
        """Step up to time ``until`` (default the scenario's end), then return every step taken so far as a
        Trajectory. A diverging state ends it there (``info["status"] == "diverged"``)."""
        last = self._loop.steps if until is None else min(self._loop.steps,
                                                          int(math.floor(until / self.scenario.time.dt + 1e-9)))
        bar = Progress(last + 1 - self.k, f"{self.scenario.name}: {len(self._p)} agents, {self._loop.steps} steps",
                       enabled=progress)
        diverged = None
        start = self.k
        while self.k <= last:
            try:
                row = self.step()
            except Diverged as exc:
                diverged = (exc.step, exc.reason)
                break
            bar.update(self.k - start, f"J={row['J']:.4g}")
        bar.close()
        return self.trajectory(diverged)

    def trajectory(self, diverged=None) -> Trajectory:
        """The steps taken so far as a Trajectory (per-agent series every ``output.record_every`` steps)."""
        loop = self._loop
        layout = loop.layout(len(self._p))
        kept = [k for k in range(len(self._rows)) if k in loop.recorded]
        rec = {}
        for key, (shape, dtype) in layout.items():
            picked = kept if key in record.AGENT_SERIES or key in ("agent_step", "t_agents") else range(len(self._rows))
            rec[key] = np.array([self._rows[k][key] for k in picked], dtype=dtype).reshape(len(picked), *shape)
        grid_time = {key: loop.grid.timings[key] - self._grid_before[key] for key in ("labelling", "reduction")}
        info = _info(loop, self._wall, max(len(self._rows), 1), grid_time, "diverged" if diverged else "finished",
                     diverged)
        return Trajectory(arrays=rec, scenario=self.scenario, info=info)


def simulate(scenario: Scenario, progress: bool = False, grid: VoronoiGrid | None = None, target=None) -> Trajectory:
    """Run ``scenario`` with explicit Euler p ← Π_Ω(p + u Δt) (docs/model.md §5) and record every step in
    memory (per-agent series every ``output.record_every`` steps): ``Simulation(scenario, grid).run()``. A
    diverging state ends the record at the last finite step, with ``info["status"] = "diverged"``. For long or
    large runs use :func:`run`, which streams the record to disk. ``target``: a callable ``t -> (mean, cov,
    mean_rate, cov_rate)`` in place of the scenario's target (see :class:`Simulation`)."""
    return Simulation(scenario, grid, target).run(progress=progress)


# ---------------------------------------------------------------------------------------------- streamed runs
class _Signals:
    """While active, SIGINT and SIGTERM only set ``received`` (the run stops at the end of its step)."""

    def __init__(self):
        self.received = None
        self._old = {}

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):  # noqa: ARG002 - signal handler signature
        if self.received is None:
            self.received = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _prepare_directory(directory: Path) -> None:
    """Empty a previous run out of ``directory`` (refusing one that holds other files) and create it.

    scenario.toml, summary.json and the checkpoint go last, in that order: a kill while emptying leaves a
    directory that :func:`check_run_directory` still takes for a run's, so the next ``kltaichi run`` into it
    is not refused.
    """
    check_run_directory(directory)
    if directory.is_dir():
        last = {record.SCENARIO: 1, record.SUMMARY: 2, record.CHECKPOINT: 3}
        for child in sorted(directory.iterdir(), key=lambda c: last.get(c.name, 0)):
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    directory.mkdir(parents=True, exist_ok=True)


#: The accumulators of a run that has not taken a step: timings (s) and the sub-pixel rule's dropped candidates.
_NOTHING_YET = {"wall": 0.0, "host": 0.0, "filter": 0.0, "overflow": 0, "labelling": 0.0, "reduction": 0.0}


def _checkpoint_state(loop: _Loop, step: int, state: np.ndarray, committed: tuple[int, int], scenario_hash: str,
                      accumulators: dict) -> dict:
    """What continuing from ``step`` needs (see :func:`kltaichi.record.write_checkpoint`): the state there, the
    loop's generator and the filter's warm start as they are now, and the record's ``committed`` row counts."""
    return {"positions": state, "step": step, "rows": committed[0], "agent_rows": committed[1],
            "scenario_hash": scenario_hash, "versions": record.versions(), "rng_state": loop.rng.bit_generator.state,
            "arch": backend.current().arch, "precision": backend.current().precision,
            "filter_warm": loop.filter_warm(), "accumulators": accumulators}


def run(scenario: Scenario, directory, progress: bool = False, grid: VoronoiGrid | None = None,
        checkpoint_every: int | None = None) -> Trajectory:
    """Run ``scenario`` into ``directory``, streaming the record to ``trajectory.h5`` with checkpoints (see
    :mod:`kltaichi.record`). A previous run in the directory is replaced as soon as this one starts.

    Returns the run read back lazily. Raises :class:`RunInterrupted` after a SIGINT/SIGTERM (the directory
    can then be continued with :func:`resume`); a diverging state ends the run with status "diverged".
    ``checkpoint_every`` (steps) overrides ``output.checkpoint_every``.

    The first checkpoint, at step 0, is written before scenario.toml and the record
    (:func:`kltaichi.record.begin_run`): a run killed at any instant, even before its first step, can be
    resumed, and it holds the generator's state before the first step draws from it.
    """
    directory = Path(directory)
    loop = _Loop(scenario, grid)
    p = loop.initial_state()
    text = _scenario_text(scenario)
    # the hash of the file as resume will read it back, not of the object (what a checkpoint is checked against)
    hash_ = record.scenario_hash(_parse_run_scenario(text, str(directory / record.SCENARIO), "the file is damaged"))
    _prepare_directory(directory)
    record.begin_run(directory, _checkpoint_state(loop, 0, p, (0, 0), hash_, dict(_NOTHING_YET)), text)
    writer = record.RecordWriter(directory / record.RECORD, loop.layout(len(p)), ARRAYS, _record_attrs(scenario))
    return _stream(loop, directory, writer, p, 0, dict(_NOTHING_YET), progress, checkpoint_every)


def read_interrupted_run(directory) -> tuple[Scenario, dict]:
    """The scenario and the checkpoint of the interrupted run in ``directory``, checked against each other,
    without changing anything; a :class:`kltaichi.record.RunFileError` (one line naming the file) if there is
    nothing to continue. A step-0 checkpoint whose scenario.toml was never written (the run was killed between
    the two) gives the scenario it carries."""
    d = Path(directory)
    checkpoint = d / record.CHECKPOINT
    if not d.is_dir():
        raise record.RunFileError(f"{d}: no such run directory")
    if not checkpoint.exists():
        if (d / record.SUMMARY).is_file():
            raise record.RunFileError(f"{checkpoint}: missing; the run in {d} has ended (see its summary.json), "
                                      f"there is nothing to continue")
        if (d / record.SCENARIO).is_file():
            raise record.RunFileError(f"{checkpoint}: missing, so the run in {d} cannot be continued (no checkpoint "
                                      f"was written, or it was removed); start it again with `kltaichi run "
                                      f"{d / record.SCENARIO} --out {d}`")
        raise record.RunFileError(f"{checkpoint}: missing; {d} holds no interrupted run, start one with "
                                  f"`kltaichi run SCENARIO --out {d}`")
    state = record.read_checkpoint(d)
    path = d / record.SCENARIO
    carried = state.get("scenario_toml")
    if path.exists() or carried is None:
        if not path.exists():
            raise record.RunFileError(f"{path}: missing; the checkpoint cannot be continued without the run's "
                                      f"scenario, start the run again")
        scenario = read_run_scenario(d)
        if state["scenario_hash"] != record.scenario_hash(scenario):
            raise record.RunFileError(f"{path}: does not match the checkpoint's scenario (it was edited after the run "
                                      f"started); restore it or start a new run")
        return scenario, state
    damaged = "the checkpoint is damaged, start the run again"
    if not isinstance(carried, str):
        raise record.RunFileError(f"{checkpoint}: its scenario is not text; {damaged}")
    scenario = _parse_run_scenario(carried, f"{checkpoint} (its scenario)", damaged)
    if state["scenario_hash"] != record.scenario_hash(scenario):
        raise record.RunFileError(f"{checkpoint}: its scenario does not match its hash; {damaged}")
    return scenario, state


def resume(directory, progress: bool = False, grid: VoronoiGrid | None = None,
           checkpoint_every: int | None = None) -> Trajectory:
    """Continue the interrupted run in ``directory`` from its last checkpoint; the result equals an
    uninterrupted run bit for bit. A :class:`kltaichi.record.RunFileError` if there is nothing to continue
    or the directory does not match its checkpoint (see :func:`read_interrupted_run`).

    From the step-0 checkpoint nothing of the record is needed: a trajectory.h5 that is missing, half
    written, or holding rows a buffer flush wrote before the kill is made again, and a missing scenario.toml
    is written from the checkpoint.
    """
    directory = Path(directory)
    scenario, state = read_interrupted_run(directory)
    for child in directory.iterdir():  # half-written temporary files of a process killed while replacing one
        if _partial_file(child.name) and child.is_file():
            child.unlink(missing_ok=True)
    loop = _Loop(scenario, grid)
    n = len(state["positions"])
    rows, agent_rows = int(state["rows"]), int(state["agent_rows"])
    path = directory / record.RECORD
    if not (directory / record.SCENARIO).exists():  # killed between the step-0 checkpoint and scenario.toml
        with record.atomic_path(directory / record.SCENARIO) as tmp:
            Path(tmp).write_text(state["scenario_toml"], encoding="utf-8")
    if rows == 0 and agent_rows == 0:
        writer = record.RecordWriter(path, loop.layout(n), ARRAYS, _record_attrs(scenario))
    elif not path.exists():
        raise record.RunFileError(f"{path}: missing, though the checkpoint at step {state['step']} says {rows} steps "
                                  f"were recorded; the record is lost, start the run again")
    else:
        try:
            writer = record.RecordWriter(path, loop.layout(n), ARRAYS, {}, existing=(rows, agent_rows))
        except record.RunFileError:
            raise
        except Exception as exc:  # noqa: BLE001 - h5py reports damage as OSError/KeyError
            raise record.RunFileError(f"{path}: unreadable ({record._short(exc)}); the record is damaged, start the "
                                      f"run again") from None
    loop.rng.bit_generator.state = state["rng_state"]
    loop.filter_warm(state.get("filter_warm"))
    acc = state["accumulators"]
    loop.overflow = int(acc["overflow"])
    return _stream(loop, directory, writer, state["positions"], int(state["step"]), acc, progress, checkpoint_every)


def _stream(loop: _Loop, directory: Path, writer, p, k0: int, acc: dict, progress: bool,
            checkpoint_every: int | None) -> Trajectory:
    scenario, steps = loop.scenario, loop.steps
    rows = steps + 1
    every = checkpoint_every or scenario.output.checkpoint_every
    loop.host = float(acc["host"])
    loop.filter_time = float(acc.get("filter", 0.0))
    grid_before = dict(loop.grid.timings)
    bar = Progress(rows, f"{scenario.name}: {len(p)} agents, {steps} steps", enabled=progress)
    wall0 = time.perf_counter()
    last_checkpoint = wall0
    diverged = None
    hash_ = record.scenario_hash(read_run_scenario(directory))  # of the file resume will read

    def checkpoint(step, positions):
        committed = writer.commit()
        grid_time = {key: loop.grid.timings[key] - grid_before[key] + float(acc[key])
                     for key in ("labelling", "reduction")}
        record.write_checkpoint(directory, _checkpoint_state(loop, step, positions, committed, hash_, {
            "wall": float(acc["wall"]) + time.perf_counter() - wall0, "host": loop.host, "filter": loop.filter_time,
            "overflow": loop.overflow, **grid_time}))

    with _Signals() as signals:
        for k in range(k0, rows):
            row, p_next, reason = loop.step(k, p)
            if reason is not None:
                diverged = (k, reason)
                break
            writer.append(row, k in loop.recorded)
            bar.update(k + 1, f"J={row['J']:.4g}")
            if k == steps:
                break
            p = p_next
            now = time.perf_counter()
            if loop._pending is not None:  # the next step reports a divergence: nothing worth a checkpoint
                continue
            if signals.received is not None:
                checkpoint(k + 1, p)
                bar.close()
                raise RunInterrupted(signals.received, k + 1, steps, directory)
            if (every is not None and (k + 1) % every == 0) or (every is None and now - last_checkpoint
                                                                   >= CHECKPOINT_WALL_S):
                checkpoint(k + 1, p)
                last_checkpoint = time.perf_counter()
        writer.commit()
    bar.close()
    wall = float(acc["wall"]) + time.perf_counter() - wall0
    done = writer.rows
    grid_time = {key: loop.grid.timings[key] - grid_before[key] + float(acc[key]) for key in ("labelling", "reduction")}
    info = _info(loop, wall, max(done, 1), grid_time, "diverged" if diverged else "finished", diverged)
    if done == 0:  # diverged at the first step: nothing to record, the summary says why
        with record.atomic_path(directory / record.SUMMARY) as tmp:
            Path(tmp).write_text(json.dumps(_json_safe({"scenario": scenario.name, "steps": 0, **info}), indent=2)
                                 + "\n")
        (directory / record.CHECKPOINT).unlink(missing_ok=True)
        return Trajectory(arrays={}, scenario=scenario, info=info)
    trajectory = Trajectory(arrays=record.read_record(directory), scenario=scenario, info=info)
    _write_results(directory, trajectory)
    (directory / record.CHECKPOINT).unlink(missing_ok=True)
    return trajectory
