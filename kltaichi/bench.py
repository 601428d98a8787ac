"""Benchmarks: ``kltaichi bench cells``, ``accuracy``, ``record``, ``sweep``, ``robots``, ``thesis``, ``run`` and
``targets`` (also ``python -m kltaichi.bench``).

``targets``: the cost of targets beyond one Gaussian and of obstacles (docs/model.md §8), as ratios to one
Gaussian in an empty box on the same agents, the cases interleaved call by call (median of ``--repeats``).

``cells``: speed of the grid engine against the NumPy/SciPy reference.

For each (n, resolution) it times :meth:`VoronoiGrid.integrate` on the arch in use, cold (a full JFA
or brute-force labelling, as ``labelling="auto"`` picks it without a warm start) and warm (agents
moved by a small random step since the previous call), and the NumPy/SciPy reference
(:mod:`kltaichi.reference`: k-d tree labels on every pixel centre, ``np.bincount`` sums) in the same
process. Each figure is the median over ``--repeats`` calls after one warm-up call; ratios are
reference / engine.

``accuracy``: for each number of agents, the cell integrals of the midpoint and sub-pixel rules at each
resolution against the exact-polygon reference (:func:`kltaichi.reference.polygon_integrals`, converged
to rounding), with the ms per call of each (median of ``--repeats`` after a warm-up) and of the
reference; then, from the midpoint rule's observed order, the resolution (and the time per call, scaled
by the pixel count) at which it would reach the sub-pixel rule's error at 600².

``sweep``: ``--members`` thesis-size runs as a sweep on one worker (in the sweep's process) and on two (spawned
worker processes, each with cores / 2 Taichi threads), each sweep from an empty directory in a new process, the
two alternated ``--repeats`` times: the wall times, the speed-up (the median of the repeats' ratios) and a table
of where the time goes (process start, worker start, imports and Taichi init, kernel builds, the members'
simulation, result collection, results and figures; medians).

``record``: what the streamed record costs. Memory: the peak resident size of a separate process that runs
``--record-size`` (default 1000 agents at 300², the scale scenario's weights) for each of ``--steps``
(default 300 and 3000), streamed into trajectory.h5 as ``kltaichi run`` does, and kept in memory as
``simulate()`` does. Time: ``thesis_5_2_1_multi`` run in this process kept in memory, streamed with the
default checkpoints (every ~10 s), and streamed with a checkpoint every 50 steps; median of ``--repeats``
runs each, interleaved, after a warm-up run, as ratios to the in-memory run.

``thesis``: what a user waits for. Each of ``--scenarios`` (default thesis_5_2_1_multi) is run end to end as
``kltaichi run SCENARIO --no-video --no-figures`` in a fresh process, with the sub-pixel and with the midpoint
rule, alternately (in ABBA order), ``--repeats`` times after one warm-up run of each (which fills Taichi's
kernel cache): the process's wall time (start-up, the kernels' front end and cache loads, and the run), the run
loop's time and ms per step from its summary, and the sub-pixel / midpoint ratios.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

#: The `kltaichi bench --help` text: what each benchmark measures, in plain words.
HELP = """Benchmarks. Every figure is a median over repeated calls or runs after a warm-up, on the arch in use.

  cells     ms per VoronoiGrid.integrate() call for each --sizes pair (agents x pixels), cold and warm (agents
            moved a little since the previous call), against the NumPy/SciPy reference (k-d tree labels,
            bincount sums) in the same process; ratios are reference / engine; max Δm/m is the largest
            difference of the cell masses of the engine's midpoint rule and the reference, over the largest mass
            (rounding only).
  accuracy  the midpoint and sub-pixel rules against exact polygon cell integrals, for each of --agents at
            each of --resolutions: relative mass error and centroid error (length units), ms per call; and
            the resolution at which the midpoint rule would reach the sub-pixel rule's error at 600x600.
  record    peak resident memory (MB) of a separate process running --record-size for each of --steps,
            streamed to trajectory.h5 and kept in memory; and thesis_5_2_1_multi's time streamed against in
            memory (ratios).
  robots    the safety filter's cost inside real runs: its ms per step (mean and median call) and its share of
            the step time, over the whole run and over its first 50 steps (the rush), for the decentralised
            filter at 500 robots (scale_500_robots) and the centralised one at 50 (robots_50_unicycle), median
            of --repeats runs (or their first --filter-steps steps); then the three robot
            scenarios run to the end (or --t-end seconds): collisions, boundary violations, the closest pair
            over 2r, and H and D at the end against the same run from the same start without a radius.
  sweep     --members runs of thesis_5_2_1_multi (--member-size pixels,steps) as a sweep on 1 worker (in the
            sweep's process) and on 2 (spawned processes), each from an empty directory in a new process,
            alternated --repeats times: wall seconds, the speed-up, and where the time goes (s, medians).
  run       SCENARIO replayed as `kltaichi run` streams it (--steps, --set): ms per step split into
            labelling, reduction, the rest of integrate(), the law, the closest-pair distance and the rest
            (ellipse test, row, record), the labelling method of each step, and the k-d tree + bincount
            reference timed on --reference-states states of the same run against the engine's midpoint rule
            on the same states and its rule in the run, as ratios.
  targets   ms per integrate() call at --targets-size (default 500 agents, 600x600) for mixtures of 2, 4, 8 and 16
            Gaussians, an image target and 13 obstacles, as ratios to one Gaussian in an empty box (the same
            agents, moved a little before each call; the cases interleaved).
  thesis    `kltaichi run` end to end in a fresh process for each of --scenarios, sub-pixel and midpoint rule
            alternately: wall seconds (start-up, kernel front end and cache loads, the run), the run loop's seconds and ms per
            step, H and D at the end, and the sub-pixel / midpoint ratio; median of --repeats after a warm-up.
"""

DEFAULT_SIZES = ((8, 600), (100, 1024), (1000, 2048), (10000, 4096))
DEFAULT_ACCURACY_AGENTS = (8, 500, 10000)
DEFAULT_ACCURACY_RESOLUTIONS = (150, 300, 600, 1200, 2400)
EXTENT = (0.0, 150.0, 0.0, 150.0)
MEAN = np.array([80.0, 75.0])
COV = np.array([[22.0 ** 2, 30.0], [30.0, 10.0 ** 2]])
MEAN_RATE = np.array([1.0 / 3.0, 0.0])
COV_RATE = np.array([[0.5, 0.0], [0.0, -0.3]])


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up: compilation and first-touch of buffers
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def agents(n: int, rng: np.random.Generator) -> np.ndarray:
    """Half the agents clustered on the target Gaussian, half uniform: the mix a real run shows."""
    k = n // 2
    clustered = rng.multivariate_normal(MEAN, COV, size=k)
    uniform = rng.uniform(EXTENT[0], EXTENT[1], size=(n - k, 2))
    return np.clip(np.vstack([clustered, uniform]), 0.5, 149.5)


class _Stdout:
    """Writes to whatever ``sys.stdout`` is when it is written to (a default ``out=sys.stdout`` would keep the
    stream of the time of import, which ``contextlib.redirect_stdout`` cannot redirect)."""

    def write(self, text: str) -> int:
        return sys.stdout.write(text)

    def flush(self) -> None:
        sys.stdout.flush()


STDOUT = _Stdout()


def bench_cells(sizes, repeats: int, reference: bool, reference_limit: int, workers: int, out=STDOUT):
    from kltaichi import backend
    from kltaichi.cells import VoronoiGrid

    used = backend.current()
    print(f"kltaichi bench cells: arch={used.arch}, precision={used.precision}, median of {repeats} after "
          f"warm-up, ms per integrate() call; warm = after moving every agent by N(0, (0.02 h)²) per axis; "
          f"reference k-d tree workers={workers}", file=out)
    header = f"{'n':>6} {'res':>5} {'cold ms':>9} {'labels':>9} {'warm ms':>9} {'labels':>11}"
    if reference:
        header += f" {'ref ms':>9} {'ref/cold':>9} {'ref/warm':>9} {'max Δm/m':>10}"
    print(header, file=out)
    rows = []
    for n, res in sizes:
        rng = np.random.default_rng(n)
        p = agents(n, rng)
        cold = VoronoiGrid(EXTENT, res, warm_start=False)
        cold_ms = _median_ms(lambda: cold.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False), repeats)
        cold_tag = cold.integrate(p, MEAN, COV, with_labels=False).labelling

        warm = VoronoiGrid(EXTENT, res)
        state = {"p": p.copy()}
        step = 0.02 * warm.h  # a typical per-step move near convergence

        def warm_call():
            state["p"] = np.clip(state["p"] + rng.normal(0.0, step, size=p.shape), 0.5, 149.5)
            return warm.integrate(state["p"], MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False)

        warm_ms = _median_ms(warm_call, repeats)
        warm_tag = warm_call().labelling
        line = f"{n:>6} {res:>5} {cold_ms:>9.2f} {cold_tag:>9} {warm_ms:>9.2f} {warm_tag:>11}"
        row = dict(n=n, resolution=res, cold_ms=cold_ms, warm_ms=warm_ms, cold=cold_tag, warm=warm_tag)
        if reference and res <= reference_limit:
            from kltaichi.reference import reference_integrals

            ref_ms = _median_ms(lambda: reference_integrals(p, EXTENT, res, MEAN, COV, MEAN_RATE, COV_RATE,
                                                            workers=workers), max(3, repeats // 2))
            # the same midpoint sums from the engine and from the reference: they differ by rounding only
            ref = reference_integrals(p, EXTENT, res, MEAN, COV, MEAN_RATE, COV_RATE, workers=workers)
            mid = VoronoiGrid(EXTENT, res, quadrature="midpoint").integrate(p, MEAN, COV, MEAN_RATE, COV_RATE,
                                                                             with_labels=False)
            scale = max(float(np.max(ref["mass"])), 1e-300)
            diff = float(np.max(np.abs(mid.mass - ref["mass"]))) / scale
            line += f" {ref_ms:>9.1f} {ref_ms / cold_ms:>8.1f}x {ref_ms / warm_ms:>8.1f}x {diff:>10.1e}"
            row.update(ref_ms=ref_ms, mass_difference=diff)
        elif reference:
            line += f" {'(skipped: --reference-limit)':>29}"
        print(line, file=out, flush=True)
        rows.append(row)
    return rows


def _cell_errors(cells, ref):
    """Median and max of the per-cell relative mass error and of the centroid distance (length units),
    over the cells whose exact mass is above 1e-12."""
    live = ref["mass"] > 1e-12
    mass = np.abs(cells.mass - ref["mass"])[live] / ref["mass"][live]
    centroid = np.linalg.norm(cells.centroid - ref["centroid"], axis=1)[live]
    return float(np.median(mass)), float(mass.max()), float(np.median(centroid)), float(centroid.max())


def bench_accuracy(agent_counts, resolutions, repeats: int, out=STDOUT):
    """The accuracy table (see the module docstring); returns its rows as dicts."""
    from kltaichi import backend
    from kltaichi.cells import VoronoiGrid
    from kltaichi.reference import polygon_integrals

    used = backend.current()
    print(f"kltaichi bench accuracy: arch={used.arch}, precision={used.precision}; errors against the exact-polygon "
          f"reference (cells with mass > 1e-12): mass = relative, centroid = length units; ms = median of {repeats} "
          f"calls (small moves between calls, as in a run)", file=out)
    print(f"{'n':>6} {'rule':>9} {'res':>5} {'mass med':>9} {'mass max':>9} {'cen med':>9} {'cen max':>9} "
          f"{'ms':>9}", file=out)
    rows = []
    for n in agent_counts:
        rng = np.random.default_rng(n)
        p = agents(n, rng)
        t0 = time.perf_counter()
        ref = polygon_integrals(p, EXTENT, MEAN, COV, MEAN_RATE, COV_RATE)
        ref_ms = 1e3 * (time.perf_counter() - t0)
        measured = {}
        for rule in ("midpoint", "subpixel"):
            for res in resolutions:
                grid = VoronoiGrid(EXTENT, res, quadrature=rule)
                state = {"p": p.copy()}

                def call():
                    state["p"] = np.clip(state["p"] + rng.normal(0.0, 0.02 * grid.h, size=p.shape), 0.5, 149.5)
                    return grid.integrate(state["p"], MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False)

                ms = _median_ms(call, repeats)
                err = _cell_errors(grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False), ref)
                measured[rule, res] = (err, ms)
                rows.append(dict(n=n, rule=rule, resolution=res, mass_median=err[0], mass_max=err[1],
                                 centroid_median=err[2], centroid_max=err[3], ms=ms))
                print(f"{n:>6} {rule:>9} {res:>5} {err[0]:>9.1e} {err[1]:>9.1e} {err[2]:>9.1e} {err[3]:>9.1e} "
                      f"{ms:>9.2f}", file=out, flush=True)
        print(f"{n:>6} {'polygon':>9} {'-':>5} {'(exact)':>9} {'':>9} {'':>9} {'':>9} {ref_ms:>9.1f}", file=out)
        if len(resolutions) >= 2 and 600 in resolutions:
            e2, t2 = measured["midpoint", resolutions[-1]]
            target = measured["subpixel", 600][0]
            for k, what in ((2, "centroid median"), (0, "mass median")):
                # observed order: least-squares slope of log error against log resolution, all resolutions
                logs = np.log([measured["midpoint", r][0][k] for r in resolutions])
                order = -float(np.polyfit(np.log(resolutions), logs, 1)[0])
                need = resolutions[-1] * (e2[k] / target[k]) ** (1.0 / order) if order > 0 else math.inf
                ms = t2 * (need / resolutions[-1]) ** 2
                print(f"{n:>6} midpoint {what} order {order:.2f} (fit over {resolutions[0]}² to {resolutions[-1]}²): "
                      f"reaches sub-pixel's 600² error {target[k]:.1e} at ≈ {need:,.0f}² pixels, "
                      f"≈ {ms / 1e3:,.1f} s per call (sub-pixel at 600²: {measured['subpixel', 600][1]:.1f} ms)",
                      file=out)
    return rows


def parse_sizes(text: str):
    """'8x600,100x1024' → ((8, 600), (100, 1024)): agents × pixels along x."""
    try:
        sizes = tuple(tuple(int(v) for v in item.lower().split("x")) for item in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or any(len(s) != 2 or s[0] < 1 or s[1] < 2 for s in sizes):
        raise argparse.ArgumentTypeError(f"sizes must look like 8x600,100x1024 (agents x resolution), got {text!r}")
    return sizes


def _int_list(text: str):
    """'8,500' → (8, 500): positive integers."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"must be comma-separated positive integers like 8,500, got {text!r}")
    return values


_CHILD = ("import sys; from kltaichi import init, load_scenario; from kltaichi.simulate import run, simulate; "
          "init('cpu'); s = load_scenario(sys.argv[1]); "
          "run(s, sys.argv[2]) if sys.argv[3] == 'streamed' else simulate(s)")


def _peak_rss_mb(scenario_path, out_dir, mode: str) -> tuple[float, float]:
    """(peak resident MB, wall s) of a fresh process running the scenario ``mode`` = streamed | memory."""
    import os
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(scenario_path), str(out_dir), mode],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"the benchmark run failed: {proc.stderr.read().decode()[-400:]}")
    return usage.ru_maxrss / 1024.0, wall  # ru_maxrss is in KiB on Linux


def bench_record(size, steps_list, repeats: int, t_end: float | None = None, out=STDOUT):
    import tempfile
    from pathlib import Path

    from kltaichi import backend, load_scenario
    from kltaichi.scenario import dumps_toml, scenario_from_dict, scenario_to_dict
    from kltaichi.simulate import run, simulate

    root = _shipped_root()
    n, res = size
    used = backend.current()
    print(f"kltaichi bench record: arch={used.arch}, precision={used.precision}; peak RSS of a separate process "
          f"({n} agents, {res}², scale_500's law), and the streamed record's time on thesis_5_2_1_multi", file=out)
    print(f"{'steps':>6} {'streamed MB':>12} {'in memory MB':>13} {'streamed s':>11} {'in memory s':>12}", file=out)
    base = scenario_to_dict(load_scenario(root / "scale_500.toml"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        peaks = []
        for steps in steps_list:
            d = {**base, "agents": {**base["agents"], "count": n},
                 "workspace": {**base["workspace"], "resolution": res},
                 "time": {**base["time"], "t_end": steps * base["time"]["dt"]},
                 "output": {**base["output"], "video": False, "figures": False}}
            path = tmp / f"bench_{steps}.toml"
            path.write_text(dumps_toml(scenario_to_dict(scenario_from_dict(d, name=f"bench_{steps}"))) + "\n")
            streamed, ts = _peak_rss_mb(path, tmp / f"run_{steps}", "streamed")
            memory, tm = _peak_rss_mb(path, tmp / f"mem_{steps}", "memory")
            peaks.append((steps, streamed, memory))
            print(f"{steps:>6} {streamed:>12.0f} {memory:>13.0f} {ts:>11.1f} {tm:>12.1f}", file=out)
        if len(peaks) > 1:
            (s0, a0, b0), (s1, a1, b1) = peaks[0], peaks[-1]
            print(f"peak RSS growth from {s0} to {s1} steps: streamed {a1 - a0:+.0f} MB, in memory {b1 - b0:+.0f} MB",
                  file=out)
        scenario = load_scenario(root / "thesis_5_2_1_multi.toml").with_overrides(t_end=t_end)
        modes = {"in memory": lambda: simulate(scenario),
                 "streamed, default checkpoints": lambda: run(scenario, tmp / "multi"),
                 "streamed, checkpoint every 50 steps": lambda: run(scenario, tmp / "multi", checkpoint_every=50)}
        for fn in modes.values():  # warm-up: kernel builds
            fn()
        times = {name: [] for name in modes}
        for _ in range(repeats):
            for name, fn in modes.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        ref = statistics.median(times["in memory"])
        for name, ts in times.items():
            med = statistics.median(ts)
            print(f"thesis_5_2_1_multi {name:<36} {med:7.3f} s  ({med / ref:.3f}× in memory)", file=out)


def bench_sweep(members: int, resolution: int, steps: int, repeats: int = 3, out=STDOUT):
    """A sweep of ``members`` thesis-size runs (thesis_5_2_1_multi over the gain: 0.5, 1, 1.5, ...) on 1 and on 2
    workers, each from an empty directory in a new process, alternated ``repeats`` times: the wall times, the
    speed-up and where the time goes (kltaichi.sweep.bench_sweep_parts)."""
    from kltaichi.sweep import bench_sweep_parts

    root = _shipped_root()
    bench_sweep_parts(root / "thesis_5_2_1_multi.toml", members, resolution, steps, repeats, out=out)


ROBOT_SCENARIOS = ("robots_50_unicycle", "thesis_5_2_2_tunnel_robots", "scale_500_robots")


def _shipped_root():
    """The folder of the shipped scenarios, in a clone or an installed package (kltaichi.catalog)."""
    from .catalog import directory

    return directory()


def _scenario_path(name: str):
    """A scenario file's path as given, or a shipped scenario's by its name (kltaichi.catalog.resolve); a
    FileNotFoundError with catalog's one-line message if it is neither."""
    from .catalog import CatalogError, resolve

    try:
        return resolve(name)
    except CatalogError as exc:
        raise FileNotFoundError(str(exc)) from None


def _without_radius(scenario):
    """The same scenario from the same start positions with points for robots (radius 0, no filter)."""
    from .scenario import scenario_from_dict, scenario_to_dict

    d = scenario_to_dict(scenario)
    d["agents"] = {"positions": scenario.initial_positions().tolist()}
    if scenario.initial_headings() is not None:
        d["robots"]["heading"] = scenario.initial_headings().tolist()
    d["robots"]["radius"] = 0.0
    d.pop("safety", None)
    return scenario_from_dict(d, name=f"{scenario.name}_points")


def bench_robots(repeats: int, filter_steps: int | None, t_end: float | None, out=STDOUT):
    from .scenario import load_scenario
    from .simulate import Simulation, simulate

    span = "whole runs" if filter_steps is None else f"the first {filter_steps} steps"
    print(f"safety filter inside real runs ({span}), median of {repeats} runs after a warm-up", file=out)
    print(f"{'scenario':<28} {'robots':>6} {'filter':<14} {'ms/step':>9} {'filter ms/step':>15} "
          f"{'median call':>12} {'share':>7} {'share, first 50 steps':>22}", file=out)
    for name in ("scale_500_robots", "robots_50_unicycle"):
        scenario = load_scenario(_scenario_path(name))
        if filter_steps is not None:
            scenario = scenario.with_overrides(t_end=min(scenario.time.t_end, filter_steps * scenario.time.dt))
        rows = []
        for r in range(repeats + 1):  # run 0 (5 steps) compiles the kernels and is not counted
            sim = Simulation(scenario if r else scenario.with_overrides(t_end=5 * scenario.time.dt))
            calls, steps = [], []
            inner = sim._loop.fleet.filter.apply

            def timed(*a, inner=inner, calls=calls, **k):
                t0 = time.perf_counter()
                res = inner(*a, **k)
                calls.append(time.perf_counter() - t0)
                return res

            sim._loop.fleet.filter.apply = timed
            while not sim.done:
                t0 = time.perf_counter()
                sim.step()
                steps.append(time.perf_counter() - t0)
            calls, steps = np.array(calls), np.array(steps)
            rows.append((1e3 * steps.mean(), 1e3 * calls.mean(), 1e3 * np.median(calls), calls.sum() / steps.sum(),
                         calls[:50].sum() / steps[:50].sum()))
        med = [statistics.median(col) for col in zip(*rows[1:])]
        print(f"{name:<28} {len(sim.positions):>6} {scenario.safety_filter:<14} {med[0]:>9.2f} {med[1]:>15.2f} "
              f"{med[2]:>12.2f} {100 * med[3]:>6.1f}% {100 * med[4]:>21.1f}%", file=out)
    print("", file=out)
    print("robot scenarios against the same runs without a radius (same start)", file=out)
    print(f"{'scenario':<28} {'t_end':>6} {'collisions':>10} {'outside':>7} {'min d/2r':>9} {'H_end':>10} "
          f"{'H/H0':>7} {'D_end':>10} {'D/D0':>7} {'min d (points)':>15} {'filter share':>13}", file=out)
    for name in ROBOT_SCENARIOS:
        scenario = load_scenario(_scenario_path(name))
        if t_end is not None:
            scenario = scenario.with_overrides(t_end=t_end)
        robots = simulate(scenario).summary()
        points = simulate(_without_radius(scenario)).summary()
        share = robots["split_ms_per_step"]["safety_filter"] / robots["ms_per_step"]
        print(f"{name:<28} {robots['t_end']:>6g} {robots['collisions']:>10} {robots['boundary_violations']:>7} "
              f"{robots['min_pair_distance_over_2r']:>9.4f} {robots['H']:>10.4g} {robots['H'] / points['H']:>7.3f} "
              f"{robots['D']:>10.4g} {robots['D'] / points['D']:>7.3f} {points['min_pair_distance']:>15.4g} "
              f"{100 * share:>12.1f}%", file=out)


DEFAULT_THESIS = ("thesis_5_2_1_multi",)


def bench_thesis(names, repeats: int, out=STDOUT):
    """End-to-end ``kltaichi run`` of each scenario with both quadrature rules, alternately, in fresh processes."""
    import json
    import subprocess
    import tempfile
    from pathlib import Path

    from kltaichi import backend

    try:
        paths = [_scenario_path(name) for name in names]
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"--scenarios: {exc}") from None
    used = backend.current()
    print(f"kltaichi bench thesis: `kltaichi run SCENARIO --no-video --no-figures` in a fresh process, arch="
          f"{used.arch}; median of {repeats} runs after a warm-up", file=out)
    print(f"{'scenario':<24} {'rule':<9} {'wall s':>7} {'loop s':>7} {'first s':>7} {'ms/step':>8} "
          f"{'later ms':>8} {'H_end':>10} {'D_end':>11}", file=out)
    rules = ("subpixel", "midpoint")
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in zip(names, paths):
            runs = {rule: [] for rule in rules}
            for rep in range(repeats + 1):
                for rule in (rules if rep % 2 == 0 else rules[::-1]):  # alternate the order: drift cancels
                    target = Path(tmp) / f"{Path(path).stem}_{rule}_{rep}"
                    t0 = time.perf_counter()
                    done = subprocess.run([sys.executable, "-m", "kltaichi.cli", "run", str(path), "--out", str(target),
                                           "--no-video", "--no-figures", "--quadrature", rule, "--arch", used.arch],
                                          capture_output=True, text=True)
                    wall = time.perf_counter() - t0
                    if done.returncode != 0:
                        raise RuntimeError(f"kltaichi run {name} failed: {done.stderr.strip()[-400:]}")
                    summary = json.loads((target / "summary.json").read_text())
                    if rep > 0:  # the first run of each rule is the warm-up
                        runs[rule].append((wall, summary["wall_s"], summary.get("first_step_s", float("nan")),
                                           summary["ms_per_step"], summary.get("ms_per_later_step", float("nan")),
                                           summary["H"], summary["D"]))
            medians = {}
            for rule in rules:
                wall, loop, first, ms, later = (statistics.median(r[i] for r in runs[rule]) for i in range(5))
                medians[rule] = wall, loop
                H, D = runs[rule][-1][5:]
                print(f"{Path(path).stem:<24} {rule:<9} {wall:>7.2f} {loop:>7.2f} {first:>7.2f} {ms:>8.2f} "
                      f"{later:>8.2f} {H:>10.5g} {D:>11.5g}", file=out)
            (ws, ls), (wm, lm) = medians["subpixel"], medians["midpoint"]
            print(f"{Path(path).stem:<24} sub-pixel / midpoint: wall {ws / wm:.3f}×, loop {ls / lm:.3f}×", file=out)


def _runs_of(methods) -> str:
    """'0–12 brute, 13–749 jfa-warm-2': the labelling method of each step, as runs of steps."""
    parts, start = [], 0
    for k in range(1, len(methods) + 1):
        if k == len(methods) or methods[k] != methods[start]:
            parts.append(f"{start}–{k - 1} {methods[start]}" if k - 1 > start else f"{start} {methods[start]}")
            start = k
    return ", ".join(parts)


def bench_run(scenario_path, overrides, steps: int | None, reference_states: int, workers: int, out=STDOUT):
    """Replay a real run (``kltaichi bench run SCENARIO``): streamed as ``kltaichi run`` does, every part of a
    step timed, the labelling method of each step, and the k-d tree + bincount reference on states of the same
    run, in this process, against the engine's midpoint rule on the same states (like for like) and its rule
    in the run."""
    import importlib
    import tempfile
    from pathlib import Path

    from kltaichi import backend, load_scenario
    from kltaichi.cells import VoronoiGrid
    from kltaichi.scenario import parse_assignment

    scenario = load_scenario(scenario_path).with_overrides(dict(parse_assignment(a) for a in overrides or ()))
    if steps is not None:
        scenario = scenario.with_overrides(t_end=steps * scenario.time.dt)
    ws = scenario.workspace
    p0 = scenario.initial_positions()
    n = len(p0)
    # warm-up on a grid of its own (kernels are shared; this run's grid starts cold, as in `kltaichi run`):
    # every labelling method and both rules, so that no kernel is built inside the timing
    warm = VoronoiGrid(ws.extent, ws.resolution, quadrature=ws.quadrature)
    target0 = scenario.schedule().at(0.0)
    for method in ("brute", "jfa-full", "jfa-warm-1"):
        for rule in ("subpixel", "midpoint"):
            warm.integrate(p0, target0.mean, target0.cov, method=method, quadrature=rule, with_labels=False)
    del warm
    grid = VoronoiGrid(ws.extent, ws.resolution, quadrature=ws.quadrature)
    spent = {"integrate": 0.0, "law": 0.0, "closest pair": 0.0}
    methods, states, integrate_ms = [], [], []
    inner = grid.integrate

    def integrate(p, mean, cov, mean_rate=None, cov_rate=None, **kw):
        t0 = time.perf_counter()
        cells = inner(p, mean, cov, mean_rate, cov_rate, **kw)
        dt = time.perf_counter() - t0
        spent["integrate"] += dt
        integrate_ms.append(1e3 * dt)
        methods.append(cells.labelling)
        states.append((np.array(p), mean, cov, mean_rate, cov_rate))
        return cells

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
        return wrapper

    grid.integrate = integrate
    sim = importlib.import_module("kltaichi.simulate")  # the module (the package re-exports a function of that name)
    saved = sim.evaluate, sim.command, sim.closest_pair_distance
    used = backend.current()
    print(f"kltaichi bench run {Path(scenario_path).stem}: {n} agents, {ws.resolution}², {ws.quadrature} rule, "
          f"arch={used.arch}, precision={used.precision}", file=out)
    try:
        sim.evaluate, sim.command = timed("law", sim.evaluate), timed("law", sim.command)
        sim.closest_pair_distance = timed("closest pair", sim.closest_pair_distance)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            sim.run(scenario, Path(tmp) / "run", grid=grid)
            wall = time.perf_counter() - t0
    finally:
        sim.evaluate, sim.command, sim.closest_pair_distance = saved
    k = len(methods)  # steps evaluated (0 … k − 1; one integrate() each without sub-steps)
    labelling, reduction = grid.timings["labelling"], grid.timings["reduction"]
    parts = {"labelling": labelling, "reduction": reduction,
             "integrate(), the rest (checks, method choice, read-back)": spent["integrate"] - labelling - reduction,
             "law (objectives + command)": spent["law"], "closest pair": spent["closest pair"],
             "the rest (ellipse test, row, filter, record, output files)": wall - spent["integrate"] - spent["law"]
             - spent["closest pair"]}
    print(f"{k} integrate() calls in {wall:.2f} s: {1e3 * wall / k:.2f} ms per call", file=out)
    for name, secs in parts.items():
        print(f"  {name:<58} {1e3 * secs / k:9.3f} ms  {100 * secs / wall:5.1f}%", file=out)
    print(f"  labelling method per step: {_runs_of(methods)}", file=out)
    if reference_states > 0:
        from kltaichi.reference import reference_integrals

        picks = sorted({int(round(v)) for v in np.linspace(0, k - 1, min(reference_states, k))})
        ref_ms, mid_ms = [], []
        for i in picks:
            p, mean, cov, mean_rate, cov_rate = states[i]
            t1 = time.perf_counter()
            reference_integrals(p, ws.extent, ws.resolution, mean, cov, mean_rate, cov_rate, workers=workers)
            ref_ms.append(1e3 * (time.perf_counter() - t1))
            t1 = time.perf_counter()
            inner(p, mean, cov, mean_rate, cov_rate, quadrature="midpoint", with_labels=False)
            mid_ms.append(1e3 * (time.perf_counter() - t1))
        engine = statistics.median(integrate_ms[i] for i in picks)
        ref, mid = statistics.median(ref_ms), statistics.median(mid_ms)
        print(f"  reference (k-d tree labels + bincount midpoint sums) on {len(picks)} states of this run: "
              f"{ref:.1f} ms; the engine's midpoint rule on the same states {mid:.2f} ms → {ref / mid:.1f}×; "
              f"its {ws.quadrature} rule in the run {engine:.2f} ms → {ref / engine:.1f}×", file=out)
        _check_method_choice(grid, inner, states, picks, out)


def _check_method_choice(grid, integrate, states, picks, out, repeats: int = 3) -> None:
    """The labelling method the cost model picks on states of the run against every method timed on the
    same state (the warm start from the run's previous state, when it is allowed): labelling ms (min of
    ``repeats``) and what the choice costs against the best, in %. ``integrate`` is the grid's own
    (untimed) integrate()."""
    print(f"  labelling on the same states, ms (min of {repeats}): step, each method, the cost model's choice, "
          "its cost over the best", file=out)
    worst = 0.0
    for i in picks:
        p = states[i][0]
        target = states[i][1:]
        n = len(p)

        def labelling_ms(method, previous=None):
            best = math.inf
            for _ in range(repeats):
                if previous is not None:
                    integrate(previous, *target, with_labels=False, quadrature="midpoint")
                before = grid.timings["labelling"]
                integrate(p, *target, with_labels=False, quadrature="midpoint", method=method)
                best = min(best, 1e3 * (grid.timings["labelling"] - before))
            return best

        times = {m: labelling_ms(m) for m in ("brute", "jfa-full")}
        previous = states[i - 1][0] if i > 0 else None
        if previous is not None:  # the grid as the run left it before this step
            integrate(previous, *target, with_labels=False, quadrature="midpoint")
        else:  # the run's first call: no warm start
            grid._prev_positions = None
        mode, first = grid._choose(n, p)
        chosen = f"jfa-warm-{first}" if mode == "jfa-warm" else mode
        warm = grid.warm_first_step(grid.warm_start_reach(p)) if previous is not None else 0
        if warm:
            times[f"jfa-warm-{warm}"] = labelling_ms(f"jfa-warm-{warm}", previous)
        over = 100.0 * (times[chosen] / min(times.values()) - 1.0)
        worst = max(worst, over)
        listed = ", ".join(f"{m} {t:.1f}" for m, t in times.items())
        print(f"    step {i:>4}: {listed}; chosen {chosen}: +{over:.0f}%", file=out)
    print(f"  the choice costs at most {worst:.0f}% over the best method on these states", file=out)


def _targets_cases(res: int):
    """The cases of ``bench targets``: (name, target density or None for the Gaussian, obstacles or None)."""
    from .obstacles import Obstacles, disc, polygon
    from .scenario import load_density_image
    from .targets import ImageTarget, MixtureTarget, StaticTarget, covariance

    rng = np.random.default_rng(7)
    comps = [StaticTarget(MEAN + rng.normal(0, 12, 2), covariance(*rng.uniform(12, 24, 2), rng.uniform(-0.3, 0.3)))
             for _ in range(16)]
    weights = rng.uniform(0.5, 1.0, 16)
    shelves = [polygon([(x, y), (x + 30, y), (x + 30, y + 6), (x, y + 6)]) for x in (15, 60, 105)
               for y in (35, 65, 95, 125)] + [disc((75, 15), 6.0)]
    obstacles = Obstacles(shelves, (EXTENT[1] - EXTENT[0]) / res)
    root = _shipped_root() / "data" / "letter_k.png"
    cases = [("one Gaussian", None, None)]
    cases += [(f"mixture of {k}", MixtureTarget(tuple(weights[:k]), tuple(comps[:k])).density(0.0), None)
              for k in (2, 4, 8, 16)]
    if root.exists():
        cases.append(("image (128² texels)", ImageTarget([load_density_image(root)], EXTENT, EXTENT).density(0.0),
                      None))
    cases += [("one Gaussian, 13 obstacles", None, obstacles),
              ("mixture of 8, 13 obstacles", MixtureTarget(tuple(weights[:8]), tuple(comps[:8])).density(0.0),
               obstacles)]
    return cases


def bench_targets(size, repeats: int, out=STDOUT):
    """ms per integrate() for targets beyond one Gaussian and with obstacles, as ratios to one Gaussian in an
    empty box (docs/model.md §8): the same agents (drawn from the Gaussian, moved a little before every call, as
    in a run), the cases interleaved call by call, median of ``repeats`` calls each after a warm-up."""
    from .cells import VoronoiGrid

    n, res = size
    rng = np.random.default_rng(0)
    cases = _targets_cases(res)
    grids = {}
    for name, _, obstacles in cases:
        key = id(obstacles)
        if key not in grids:
            grids[key] = VoronoiGrid(EXTENT, res, obstacles=obstacles)
    base = rng.multivariate_normal(MEAN, COV, n)
    base = np.clip(base, 1.0, 149.0)
    for grid in grids.values():  # agents start in free space
        while grid.obstacles is not None and np.any(inside := grid.obstacles.contains(base)):
            base[inside] = rng.uniform(1, 149, (int(inside.sum()), 2))
    times = {name: [] for name, _, _ in cases}
    for r in range(repeats + 1):
        p = base + rng.normal(0, 0.01, base.shape)
        for name, density, obstacles in cases:
            grid = grids[id(obstacles)]
            t0 = time.perf_counter()
            if density is None:
                grid.integrate(p, MEAN, COV, MEAN_RATE, COV_RATE, with_labels=False)
            else:
                grid.integrate(p, density=density, with_labels=False)
            if r > 0:
                times[name].append(time.perf_counter() - t0)
    ref = statistics.median(times[cases[0][0]]) * 1e3
    print(f"# integrate() for other targets and obstacles: {n} agents, {res}x{res} pixels, sub-pixel rule, "
          f"median of {repeats} interleaved calls", file=out)
    print(f"{'case':>30} {'ms/call':>9} {'ratio':>7}", file=out)
    for name, _, _ in cases:
        ms = statistics.median(times[name]) * 1e3
        print(f"{name:>30} {ms:9.2f} {ms / ref:7.2f}", file=out)


def _size(text: str):
    try:
        (n, res), = parse_sizes(text)
    except (argparse.ArgumentTypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must look like 1000x300 (agents x pixels), got {text!r}") from None
    return n, res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["cells", "accuracy", "record", "sweep", "robots", "thesis", "run", "targets"],
                        help="what to benchmark: 'cells' = the grid engine's speed against the NumPy/SciPy "
                             "reference; 'accuracy' = the midpoint and sub-pixel rules against exact polygons; "
                             "'record' = the streamed record's peak memory and time; 'sweep' = a 4-member sweep "
                             "on 2 workers against 1; 'robots' = the safety filter's cost and the robot scenarios' "
                             "collisions and outcomes; 'thesis' = end-to-end runs, sub-pixel against midpoint; "
                             "'run' = a real run of SCENARIO replayed, each part of a step timed; 'targets' = "
                             "mixtures, an image and obstacles against one Gaussian")
    parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                        help="run: the scenario file (or a shipped scenario's name, see `kltaichi scenarios`) to "
                             "replay")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=None,
                        help="run: change a scenario value, as for `kltaichi run` (repeatable), e.g. "
                             "--set agents.count=2000 --set workspace.resolution=2048")
    parser.add_argument("--reference-states", type=int, default=5, metavar="K",
                        help="run: states of the run (evenly spread) on which the reference is timed (default 5; "
                             "0 skips it)")
    parser.add_argument("--scenarios", type=lambda t: tuple(v.strip() for v in t.split(",") if v.strip()),
                        default=DEFAULT_THESIS, metavar="NAME,NAME,...",
                        help="thesis: shipped scenarios' names (see `kltaichi scenarios`) or paths to .toml files, "
                             "to run end to end "
                             "(default thesis_5_2_1_multi)")
    parser.add_argument("--members", type=int, default=4, metavar="M",
                        help="sweep: members of the benchmark sweep (default 4)")
    parser.add_argument("--member-size", type=_int_list, default=(600, 1500), metavar="RES,STEPS",
                        help="sweep: grid pixels along x and steps (of 0.2 s) of each member (default 600,1500: "
                             "t_end 300 s)")
    parser.add_argument("--steps", type=_int_list, default=None, metavar="S,S,...",
                        help="record: run lengths in steps for the peak-memory comparison (default 300,3000); "
                             "run: steps to replay (default: the scenario's whole run)")
    parser.add_argument("--targets-size", type=_size, default=(500, 600), metavar="NxRES",
                        help="targets: agents and grid pixels along x (default 500x600)")
    parser.add_argument("--record-size", type=_size, default=(1000, 300), metavar="NxRES",
                        help="record: agents and grid pixels along x of the memory runs (default 1000x300)")
    parser.add_argument("--t-end", type=float, default=None, metavar="T",
                        help="record: simulated seconds of thesis_5_2_1_multi in the timing (default its 150 s); "
                             "robots: seconds of each robot scenario's full run (default each one's t_end)")
    parser.add_argument("--filter-steps", type=int, default=None, metavar="S",
                        help="robots: time the safety filter over the first S steps of each run (default: the "
                             "whole run)")
    parser.add_argument("--agents", type=_int_list, default=DEFAULT_ACCURACY_AGENTS, metavar="N,N,...",
                        help="accuracy: numbers of agents (default 8,500,10000)")
    parser.add_argument("--resolutions", type=_int_list, default=DEFAULT_ACCURACY_RESOLUTIONS, metavar="R,R,...",
                        help="accuracy: grid pixels along x over [0,150]², increasing (default 150,300,600,1200,2400; "
                             "the extrapolation needs 600 among them)")
    parser.add_argument("--sizes", type=parse_sizes, default=DEFAULT_SIZES,
                        help="comma-separated NxRES pairs: N agents on a RES-pixel-wide grid over [0,150]² "
                             "(default: 8x600,100x1024,1000x2048,10000x4096)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed calls per figure, median reported (default 5; record, robots, thesis: timed runs "
                             "per mode, default 3; sweep: timed sweeps per worker count, default 3)")
    parser.add_argument("--no-reference", dest="reference", action="store_false",
                        help="skip the NumPy/SciPy reference (which needs SciPy)")
    parser.add_argument("--reference-limit", type=int, default=4096,
                        help="largest resolution at which the reference is timed (default 4096)")
    parser.add_argument("--workers", type=int, default=-1,
                        help="threads for the reference k-d tree query (default -1 = all cores, as the engine)")
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "metal", "auto"],
                        help="Taichi backend (default cpu)")


def run(args) -> int:
    import kltaichi

    if (args.reference and args.what in ("cells", "run")) or args.what == "accuracy":
        try:
            import scipy.spatial  # noqa: F401
        except ImportError:
            print("kltaichi bench: error: the reference needs SciPy; install the test extra "
                  "(pip install 'kltaichi[test]') or pass --no-reference", file=sys.stderr)
            return 2
    if args.what != "run" and (args.scenario is not None or args.set):
        print(f"kltaichi bench: error: a SCENARIO and --set are for `bench run` only, not `bench {args.what}`",
              file=sys.stderr)
        return 2
    if args.repeats is None:
        args.repeats = 3 if args.what in ("record", "robots", "thesis", "sweep") else 5
    try:
        kltaichi.init(args.arch)
    except kltaichi.BackendError as exc:
        print(f"kltaichi bench: error: --arch: {exc}", file=sys.stderr)
        return 2
    if args.what == "accuracy":
        if args.repeats < 1 or sorted(args.resolutions) != list(args.resolutions) or min(args.resolutions) < 2:
            print("kltaichi bench: error: --resolutions must increase and be ≥ 2, --repeats ≥ 1", file=sys.stderr)
            return 2
        bench_accuracy(args.agents, args.resolutions, args.repeats)
        return 0
    if args.what == "sweep":
        if len(args.member_size) != 2:
            print("kltaichi bench: error: --member-size must be RES,STEPS", file=sys.stderr)
            return 2
        if args.members < 1 or min(args.member_size) < 1 or args.repeats < 1:
            print("kltaichi bench: error: --members, --member-size and --repeats must be ≥ 1", file=sys.stderr)
            return 2
        bench_sweep(args.members, *args.member_size, args.repeats)
        return 0
    if args.what == "robots":
        bench_robots(max(1, args.repeats), None if args.filter_steps is None else max(1, args.filter_steps),
                     args.t_end)
        return 0
    if args.what == "thesis":
        try:
            bench_thesis(args.scenarios, max(1, args.repeats))
        except (FileNotFoundError, RuntimeError) as exc:
            print(f"kltaichi bench: error: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.what == "run":
        from kltaichi.scenario import ScenarioError

        if args.scenario is None:
            print("kltaichi bench: error: run needs a SCENARIO (a .toml file or a shipped scenario's name, see "
                  "`kltaichi scenarios`)", file=sys.stderr)
            return 2
        if args.steps is not None and (len(args.steps) != 1 or args.steps[0] < 1):
            print("kltaichi bench: error: --steps for run takes one number of steps ≥ 1", file=sys.stderr)
            return 2
        steps = None if args.steps is None else args.steps[0]
        states = max(0, args.reference_states) if args.reference else 0
        try:
            path = str(_scenario_path(args.scenario))
            bench_run(path, args.set, steps, states, args.workers)
        except (ScenarioError, FileNotFoundError) as exc:
            print(f"kltaichi bench: error: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.what == "targets":
        bench_targets(args.targets_size, max(1, args.repeats))
        return 0
    if args.what == "record":
        bench_record(args.record_size, args.steps or (300, 3000), max(1, args.repeats), args.t_end)
        return 0
    bench_cells(args.sizes, args.repeats, args.reference, args.reference_limit, args.workers)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kltaichi.bench", description=HELP,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
