"""The ``kltaichi`` command line: thin, it parses, calls the library and reports.

Errors in the user's input (a scenario file, an option) are printed as one line naming the field and
the fix, with exit status 2 and no traceback; nothing is written before the input has validated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_INPUT = 2
EXIT_DIVERGED = 3


class InputError(Exception):
    """A user-facing error: one line, exit status 2."""


def _int_at_least(minimum: int, what: str):
    """An argparse type: an integer ≥ ``minimum`` (``what`` names it in the message)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum} {what}, got {value}")
        return value
    return parse


def _positive_time(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a time in seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive, finite time in seconds, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kltaichi",
        description="Density-driven multi-agent formation control: Voronoi coverage (H) plus KL divergence "
                    "(D) to a Gaussian target, on Taichi kernels.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"kltaichi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run", help="simulate a scenario file and write the record, metrics and summary",
        description="Simulate SCENARIO (a TOML file, or the name of a shipped scenario: `kltaichi scenarios` lists "
                    "them) and write into DIR: trajectory.h5 (every "
                    "recorded series, streamed during the run: HDF5, readable by h5py, pandas, MATLAB and Julia), "
                    "metrics.csv (the scalar series), scenario.toml (the resolved scenario) and summary.json (final "
                    "figures, arch, timings). A checkpoint is written about every 10 s (output.checkpoint_every); "
                    "Ctrl-C or SIGTERM stops at the end of the current step, and `kltaichi resume DIR` continues. "
                    "Exit status: 0 done, 2 bad input, 3 the state diverged, 130/143 interrupted.")
    run.add_argument("scenario", metavar="SCENARIO", help="path of a scenario TOML file, or the name of a shipped "
                     "scenario, with or without .toml (e.g. thesis_5_2_1_multi; an existing file of that name "
                     "comes first)")
    run.add_argument("--out", metavar="DIR", required=True, help="output directory (created if missing; a previous "
                     "run in it is replaced when this one starts; a directory holding other files is refused)")
    run.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "metal", "auto"],
                     help="Taichi backend (default cpu; auto = CUDA, else a Vulkan GPU (software renderers such as "
                          "lavapipe are passed over), else cpu; summary.json names the device)")
    run.add_argument("--precision", default="f64", choices=["f64", "f32"],
                     help="floating-point precision of the kernels (default f64; f32 on a GPU without 64-bit floats)")
    run.add_argument("--resolution", type=_int_at_least(2, "pixels"), metavar="N",
                     help="grid pixels along x, overriding workspace.resolution (pixel side = width/N length units)")
    run.add_argument("--quadrature", choices=["subpixel", "midpoint"],
                     help="rule for the cell integrals, overriding workspace.quadrature: 'subpixel' (default; pixels "
                          "cut by a cell boundary are split exactly, error O(h^5)) or 'midpoint' (each pixel wholly "
                          "to the agent nearest its centre, error O(h) per boundary pixel); docs/model.md §2.1")
    run.add_argument("--t-end", type=_positive_time, metavar="T",
                     help="end time in seconds, overriding time.t_end")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override one scenario key by its dotted name, validated like the file (repeatable), e.g. "
                          "--set law.gain=2 --set agents.count=300 --set law.kind=autonomous")
    run.add_argument("--checkpoint-every", type=_int_at_least(1, "steps"), metavar="N",
                     help="steps between checkpoints, overriding output.checkpoint_every (default: about every 10 s "
                          "of wall time)")
    _finish_options(run)

    resume = sub.add_parser(
        "resume", help="continue an interrupted run from its last checkpoint",
        description="Continue the run in DIR (stopped by Ctrl-C, SIGTERM, kill or a crash) from its last checkpoint, "
                    "on the arch and precision it started with. The result equals an uninterrupted run bit for bit. "
                    "A finished run is left as it is (exit 0); a DIR whose scenario.toml was edited is refused.")
    resume.add_argument("directory", metavar="DIR", help="output directory of an interrupted `kltaichi run`")
    resume.add_argument("--checkpoint-every", type=_int_at_least(1, "steps"), metavar="N",
                        help="steps between checkpoints from now on (default: the run's setting)")
    _finish_options(resume)

    render = sub.add_parser(
        "render", help="render DIR/animation.mp4 from a saved run (no new simulation)",
        description="Render the animation of a run saved by `kltaichi run`. It replaces the run's DIR/animation.mp4 "
                    "unless --video names another file (the replacement is atomic: the old video stays until the "
                    "new one is complete).")
    render.add_argument("directory", metavar="DIR", help="output directory of a previous `kltaichi run`")
    _video_options(render)
    render.add_argument("--video", metavar="FILE", help="write the MP4 here instead of replacing DIR/animation.mp4")
    render.add_argument("--quiet", action="store_true", help="no progress bar")

    sweep = sub.add_parser(
        "sweep", help="run a sweep file's members side by side and tabulate them",
        description="Run every member of SWEEP (a TOML file, or the name of a shipped sweep: `kltaichi scenarios` "
                    "lists them) as an ordinary run in "
                    "DIR/runs/<member>/: with one worker in this process, with N ≥ 2 in N spawned processes on this "
                    "machine, each initialising Taichi once with cores/N threads (or on a Dask cluster, "
                    "--scheduler). Every member is validated "
                    "first; an invalid one refuses the whole sweep and nothing is written. DIR/results.csv has a "
                    "row per member (axis values, repeat, status, error, the summary's scalars and convergence "
                    "metrics), DIR/sweep.toml the resolved sweep, DIR/sweep_*.png the figures. Rerunning skips "
                    "members already complete; Ctrl-C leaves the finished ones in place.")
    sweep.add_argument("sweep", metavar="SWEEP", help="path of a sweep TOML file, or the name of a shipped sweep, "
                       "with or without .toml (e.g. gains_8; an existing file of that name comes first)")
    sweep.add_argument("--out", metavar="DIR", help="sweep directory (created if missing; a rerun skips its complete "
                       "members); required unless --dry-run")
    sweep.add_argument("--workers", type=_int_at_least(1, "workers"), metavar="N",
                       help="workers on this machine (default: one per core, here "
                            f"{__import__('os').cpu_count()}); 1 runs the members in this process, N ≥ 2 in N "
                            "spawned processes with cores/N Taichi threads each")
    sweep.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster at this scheduler address "
                       "(tcp://host:8786) instead of a local one; its workers must see DIR")
    sweep.add_argument("--dry-run", action="store_true", help="print the member table and the estimated work "
                       "(pixels × steps), then exit")
    sweep.add_argument("--quiet", action="store_true", help="no progress display")

    figures = sub.add_parser(
        "figures", help="write the thesis's figure set for a saved run",
        description="Write the figure set (snapshots, αH/βD/J, moments, moment errors, distances to the stationary "
                    "points; for robots the safety figure) of a run saved by `kltaichi run` into DIR; for a sweep directory (`kltaichi sweep`), "
                    "the sweep's figures.")
    figures.add_argument("directory", metavar="DIR", help="output directory of a previous `kltaichi run`")
    figures.add_argument("--format", choices=["png", "pdf"], default="png", help="file format (default png)")

    scenarios = sub.add_parser(
        "scenarios", help="list the shipped scenarios and sweeps, or copy one to start from",
        description="Without a subcommand (or with `list`): list the scenarios and sweeps shipped with kltaichi, one "
                    "line each (name and description), and the folder that holds them. `kltaichi run NAME` and "
                    "`kltaichi sweep NAME` take these names, from any directory. `copy NAME DIR` copies one into DIR "
                    "to edit.")
    listing = scenarios.add_subparsers(dest="action", metavar="ACTION",
                                       help="list (the default) or copy; `kltaichi scenarios ACTION --help` for each")
    listing.add_parser("list", help="list the shipped scenarios and sweeps (the default)",
                       description="List the shipped scenarios and sweeps, one line each, and the folder holding them.")
    copying = listing.add_parser(
        "copy", help="copy a shipped scenario or sweep, with the files it names, into DIR",
        description="Copy the shipped scenario or sweep NAME into DIR (created if missing), with the files it names "
                    "by relative paths, in the same layout, so that the copy runs as it is: a scenario becomes "
                    "DIR/NAME.toml (its images DIR/data/...), a sweep DIR/sweeps/NAME.toml with its base scenario in "
                    "DIR/. Existing files are never overwritten: if one is in the way nothing is copied.")
    copying.add_argument("name", metavar="NAME", help="a shipped scenario's or sweep's name, with or without .toml "
                         "(`kltaichi scenarios` lists them)")
    copying.add_argument("directory", metavar="DIR", help="directory to copy into (created if missing)")

    from . import bench

    bench.add_arguments(sub.add_parser("bench", help="benchmarks: engine speed, quadrature accuracy, the record's "
                                                     "cost, sweep speed-up",
                                       description=bench.HELP,
                                       formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def _finish_options(parser) -> None:
    parser.add_argument("--no-video", action="store_true", help="do not write animation.mp4")
    parser.add_argument("--no-figures", action="store_true", help="do not write the figure set")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")


def _video_size(text: str):
    from .render import SIZE_LIMITS

    (wlo, whi), (hlo, hi) = SIZE_LIMITS
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like 1280x720 (width x height in pixels), got {text!r}") from None
    if not (wlo <= w <= whi and hlo <= h <= hi) or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"must be even numbers from {wlo}x{hlo} to {whi}x{hi} pixels (H.264 needs "
                                         f"even sizes), got {text!r}")
    return w, h


def _video_options(parser) -> None:
    parser.add_argument("--fps", type=_int_at_least(1, "frames per second"), help="frames per second of the video (default: the "
                        "scenario's output.fps, 30)")
    parser.add_argument("--every", type=_int_at_least(1, "steps"), metavar="N", help="simulation steps per frame (default: "
                        "the scenario's output.every, 1)")
    parser.add_argument("--size", type=_video_size, default=(1280, 720), metavar="WxH",
                        help="frame size in pixels, WIDTHxHEIGHT, even, from 320x240 to 3840x2160 (default 1280x720; "
                             "1920x1080 for talks)")
    parser.add_argument("--trails", action="store_true", help="draw each agent's recent path as an anti-aliased "
                        "line that fades with age")
    parser.add_argument("--trail-seconds", type=_positive_time, default=8.0, metavar="S",
                        help="length of the trails in simulated seconds (default 8)")
    parser.add_argument("--tint-cells", action="store_true", help="tint each Voronoi cell by its target mass")


_SPLIT_NAMES = {"labelling": "labels", "reduction": "sums", "host_law": "law", "safety_filter": "of which filter"}


def _summary_table(summary: dict) -> str:
    rows = [
        ("agents / steps", f"{summary['agents']} / {summary['steps']} (t_end = {summary['t_end']:g} s)"),
        ("H (coverage, 4.8)", f"{summary['H']:.6g}"),
        ("D (KL, 4.9)", f"{summary['D']:.6g}"),
        ("J = αH + βD", f"{summary['J']:.6g}  (αH = {summary['alpha_H']:.4g}, βD = {summary['beta_D']:.4g})"),
        ("‖μ_d − μ_P‖", f"{summary['mean_error']:.4g}"),
        ("‖Σ_d − Σ_P‖_F", f"{summary['cov_error']:.4g}"),
        ("‖p_i − c̃_i‖ mean / max", f"{summary['mean_dist_ct']:.4g} / {summary['max_dist_ct']:.4g}"),
        ("steps where J rose", f"{summary['J_increases']}"),
        ("speed-limit activations", f"{summary['saturation_count']} agent-steps in {summary['steps_saturated']} steps"),
        ("min distance between agents", f"{summary['min_pair_distance']:.4g}"),
        ("arch / precision / quadrature", f"{summary['arch']} / {summary['precision']} / "
                                           f"{summary.get('quadrature', 'midpoint')}"
                                           + (f" on {summary['device']}" if summary.get("device") else "")),
        ("wall time", f"{summary['wall_s']:.2f} s, {summary['ms_per_step']:.2f} ms per step"
                      + (f" (first step {summary['first_step_s']:.2f} s with the kernel builds, then "
                         f"{summary['ms_per_later_step']:.2f} ms)" if "ms_per_later_step" in summary else "")),
        ("per step: " + " / ".join(_SPLIT_NAMES.get(k, k) for k in summary["split_ms_per_step"]),
         " / ".join(f"{v:.2f}" for v in summary["split_ms_per_step"].values()) + " ms"),
    ]
    if "obstacle_pushes" in summary:  # docs/model.md §8
        rows[-3:-3] = [("pushed out of obstacles", f"{summary['obstacle_pushes']} agent-steps in "
                                                  f"{summary['steps_pushed']} steps (inside at a step: at most "
                                                  f"{summary['max_inside_obstacle']})")]
    if "collisions" in summary:  # robots (docs/model.md §9): what a testbed checks before hardware
        ratio = summary.get("min_pair_distance_over_2r")
        rows[-3:-3] = [
            ("robots", f"{summary['robot_model']}, radius {summary['robot_radius']:g}, "
                       f"safety filter {summary['safety_filter']}"),
            ("collisions (pairs < 2r)", f"{summary['collisions']} pair-steps in {summary['steps_with_collision']} steps"
                                        + (f"; closest pair {ratio:.4g}·2r" if ratio is not None else "")),
            ("boundary violations", f"{summary['boundary_violations']} robot-steps"),
            ("actuator saturations", f"{summary['actuator_saturations']} robot-steps"),
            ("filter ‖u − u⁰‖ mean / max", f"{summary['filter_intervention_mean']:.4g} / "
                                           f"{summary['filter_intervention_max']:.4g} length/s"),
            ("filter slack", f"{summary['filter_slack_steps']} steps, largest {summary['filter_slack_max']:.4g}"),
        ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _resolve(argument, kind: str) -> Path:
    """A SCENARIO or SWEEP argument as a file (a path, or a shipped name; see kltaichi.catalog)."""
    from .catalog import CatalogError, resolve

    try:
        return resolve(argument, kind)
    except CatalogError as exc:
        raise InputError(str(exc)) from None


def cmd_scenarios(args) -> int:
    from . import catalog

    try:
        if args.action == "copy":
            kind, _ = catalog.files_of(args.name)
            written = catalog.copy(args.name, args.directory)
            for path in written:
                print(f"kltaichi scenarios copy: {path}")
            command = "run" if kind == "scenario" else "sweep"
            print(f"kltaichi scenarios copy: edit it, then: kltaichi {command} {written[0]} "
                  f"--out out/{written[0].stem}")
            return 0
        print(catalog.format_listing())
    except catalog.CatalogError as exc:
        raise InputError(str(exc)) from None
    return 0


def cmd_run(args) -> int:
    from . import backend
    from .scenario import ScenarioError, load_scenario, parse_assignment, scenario_warnings

    from .simulate import check_run_directory

    out = Path(args.out)
    try:
        check_run_directory(out)
    except ValueError as exc:
        raise InputError(f"--out: {exc}") from None
    try:
        scenario = load_scenario(_resolve(args.scenario, "scenario")).with_overrides(
            dict(parse_assignment(a) for a in args.set or ()), resolution=args.resolution, t_end=args.t_end,
            quadrature=args.quadrature)
    except ScenarioError as exc:
        raise InputError(str(exc)) from None
    for warning in scenario_warnings(scenario):
        print(f"kltaichi: warning: {warning}", file=sys.stderr)
    try:
        backend.init(args.arch, args.precision)
    except backend.BackendError as exc:
        if str(exc) == backend.VULKAN_F64:
            raise InputError(f"--arch vulkan --precision f64: {backend.VULKAN_F64_REASON}; use --precision f32 on "
                             f"vulkan, or --arch cpu or cuda for f64") from None
        raise InputError(f"--arch {args.arch}: the Taichi backend {args.arch!r} is not available on this machine; "
                         f"use --arch cpu, or --arch auto for the first GPU backend found") from None
    from .simulate import run

    return _streamed(lambda: run(scenario, out, progress=not args.quiet, checkpoint_every=args.checkpoint_every),
                     args, out)


def cmd_resume(args) -> int:
    from . import backend, record
    from .simulate import read_interrupted_run, resume

    d = Path(args.directory)
    if not d.is_dir():
        raise InputError(f"{d}: no such run directory")
    summary = d / record.SUMMARY
    if summary.is_file() and not (d / record.CHECKPOINT).exists():
        import json

        try:
            status = json.loads(summary.read_text()).get("status", "finished")
        except (ValueError, AttributeError, UnicodeDecodeError):
            raise InputError(f"{summary}: not valid JSON; the file is damaged") from None
        print(f"kltaichi resume: {d} holds a {status} run; nothing to resume")
        return 0
    try:
        _, state = read_interrupted_run(d)  # checked before Taichi starts, and nothing is changed if it fails
    except record.RunFileError as exc:
        raise InputError(str(exc)) from None
    now = record.versions()
    if state["versions"] != now:
        print(f"kltaichi: warning: the run started with kltaichi {state['versions'].get('kltaichi')} / taichi "
              f"{state['versions'].get('taichi')} and resumes with {now['kltaichi']} / {now['taichi']}; the result may "
              f"differ from an uninterrupted run", file=sys.stderr)
    try:
        backend.init(state.get("arch", "cpu"), state.get("precision", "f64"))
    except backend.BackendError as exc:
        raise InputError(f"the run started on {state.get('arch')}: {exc}") from None
    if not args.quiet:
        print(f"kltaichi resume: {d} from step {state['step']}")
    return _streamed(lambda: resume(d, progress=not args.quiet, checkpoint_every=args.checkpoint_every), args, d)


def _streamed(start, args, out: Path) -> int:
    """Run a streamed simulation, then the figures and the video; report interruption and divergence."""
    from . import record
    from .simulate import RunInterrupted

    try:
        trajectory = start()
    except RunInterrupted as stop:
        print(f"kltaichi: {stop}; checkpoint written, continue with: kltaichi resume {out}", file=sys.stderr)
        return stop.exit_status
    except record.RunFileError as exc:
        raise InputError(str(exc)) from None
    info = trajectory.info
    if info.get("status") == "diverged":
        print(f"kltaichi: error: the state diverged at step {info['diverged_step']} "
              f"(t = {info['diverged_step'] * trajectory.scenario.time.dt:g} s): {info['diverged_reason']}; the record "
              f"up to the last finite step is in {out}/", file=sys.stderr)
        return EXIT_DIVERGED
    scenario = trajectory.scenario
    if scenario.output.figures and not args.no_figures:
        from .figures import write_figures

        write_figures(trajectory, out)
    if scenario.output.video and not args.no_video:
        from .render import render_video

        stats = render_video(trajectory, out / "animation.mp4", fps=scenario.output.fps, every=scenario.output.every,
                             progress=not args.quiet)
        if not args.quiet:
            print(f"kltaichi run: animation.mp4, {stats['frames']} frames {stats['size']} in {stats['seconds']:.1f} s "
                  f"({stats['fps']:.0f} frames/s)")
    if not args.quiet:
        print(f"kltaichi run: {scenario.name} → {out}/")
        print(_summary_table(trajectory.summary()))
    dropped = info.get("quadrature_overflow", 0)
    if dropped:
        print(f"kltaichi: warning: the sub-pixel rule dropped {dropped} candidate agents at pixels cut by more cells "
              f"than it holds (cells smaller than a pixel); raise workspace.resolution", file=sys.stderr)
    return 0


def _load_run(directory):
    from . import record
    from .simulate import Trajectory

    try:
        trajectory = Trajectory.load(directory)
        trajectory.arrays["positions"]  # read now, so that damage shows before anything is written
    except record.RunFileError as exc:
        raise InputError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - a record that validated but fails to read is damaged
        raise InputError(f"{Path(directory) / record.RECORD}: unreadable ({type(exc).__name__}); the record is "
                         f"damaged") from None
    return trajectory


def cmd_render(args) -> int:
    from . import backend
    from .render import render_video

    trajectory = _load_run(args.directory)
    backend.init("cpu")
    output = trajectory.scenario.output
    path = Path(args.video) if args.video else Path(args.directory) / "animation.mp4"
    stats = render_video(trajectory, path, fps=args.fps or output.fps, every=args.every or output.every,
                         size=args.size, trails=args.trails, tint_cells=args.tint_cells, progress=not args.quiet,
                         trail_seconds=args.trail_seconds)
    print(f"kltaichi render: {path}, {stats['frames']} frames {stats['size']} in {stats['seconds']:.1f} s "
          f"({stats['fps']:.0f} frames/s)")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import SweepError, dry_run_table, load_sweep, run_sweep

    try:
        sweep = load_sweep(_resolve(args.sweep, "sweep"))
    except SweepError as exc:
        raise InputError(str(exc)) from None
    if args.dry_run:
        print(dry_run_table(sweep))
        return 0
    if not args.out:
        raise InputError("--out: missing; give the sweep directory (or use --dry-run)")
    from .sweep import check_sweep_directory

    out = Path(args.out)
    try:
        check_sweep_directory(out)
    except SweepError as exc:
        raise InputError(str(exc)) from None
    if args.scheduler is not None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise InputError("--scheduler: a Dask cluster needs Dask, which is not installed; install it with "
                             "pip install 'kltaichi[sweep]'") from None
    try:
        rows = run_sweep(sweep, out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"kltaichi: sweep interrupted; finished members are in {out}/runs, rerun the same command to go on",
              file=sys.stderr)
        return 130
    failed = [r for r in rows if r["status"] != "ok"]
    if not args.quiet:
        print(f"kltaichi sweep: {len(rows) - len(failed)} of {len(rows)} members ok → {out}/results.csv")
    for r in failed:
        print(f"kltaichi: member {r['name']} failed: {r['error']}", file=sys.stderr)
    return 0


def cmd_figures(args) -> int:
    from . import backend
    from .figures import write_figures

    if (Path(args.directory) / "sweep.toml").is_file():
        from .sweep import SweepError, read_sweep_directory
        from .sweep_figures import write_sweep_figures

        try:
            axes, mode, rows = read_sweep_directory(args.directory)
        except SweepError as exc:
            raise InputError(str(exc)) from None
        for path in write_sweep_figures(args.directory, axes, mode, rows, args.format):
            print(f"kltaichi figures: {path}")
        return 0

    trajectory = _load_run(args.directory)
    backend.init("cpu")
    for path in write_figures(trajectory, args.directory, args.format):
        print(f"kltaichi figures: {path}")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return cmd_run(args)
        if args.command == "resume":
            return cmd_resume(args)
        if args.command == "sweep":
            return cmd_sweep(args)
        if args.command == "render":
            return cmd_render(args)
        if args.command == "figures":
            return cmd_figures(args)
        if args.command == "scenarios":
            return cmd_scenarios(args)
        if args.command == "bench":
            from . import bench

            return bench.run(args)
    except InputError as exc:
        print(f"kltaichi: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("kltaichi: interrupted; files already complete were kept, the unfinished one was not written",
              file=sys.stderr)
        return 130
    return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
