"""Mutation testing in groups, and the score per module (``make mutate``; docs/mutation.md).

    python tests/mutate.py [--jobs N] [--group core|frames|loop] [--sample K] [--survivors]
                           [--report-only | --rerun-survivors]

Each group mutates some modules against the tests that check them: ``core`` (laws, objectives, targets,
geometry; pure-NumPy unit tests, fast), ``frames`` (figures, render) and ``loop`` (simulate), the last two with
small runs on the reference grid. A group runs in its own copy of the repository (under ``mutants-work/``) with its own ``[tool.mutmut]``
section, so that each mutant runs only the tests of its group. The environment sets ``KLTAICHI_MUTATE=1``:
the host code then runs on :class:`kltaichi.reference.ReferenceGrid`, since mutmut forks a process per mutant
and Taichi must not be forked after launching kernels.

A mutant counts as killed when a test failed on it (or it timed out). The score is killed / (mutants −
equivalent), the equivalent mutants being listed with a reason in tests/equivalent_mutants.toml.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tomllib
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "mutants-work"
GROUPS = {
    "core": (["laws", "objectives", "targets", "geometry"],
             ["test_laws", "test_objectives", "test_geometry", "test_keyframes", "test_targets", "test_general_targets",
              "test_targets_density"], []),
    # the frames' and figures' tests, without those that run the CLI in a subprocess (10 s each)
    "frames": (["figures", "render"], ["test_host", "test_render"], ["-k", "not cli_render and not size_option"]),
    # the loop's own record checks (the figure and frame tests, which also run the loop, are the frames group's),
    # and the streamed record, checkpoints and resume, less the tests that start a real process (it would run
    # the mutant on the engine, several seconds each)
    "loop": (["simulate"], ["test_host", "test_record", "test_simulate"],
             ["-k", "(mahalanobis or threshold or corridor or dJdt or euler or summary or robot_record or step_api or "
                    "exceptions_say or series_as_attributes) or (test_record and not kill_9 and not signal_stops and "
                    "not mid_run and not exits_3)"]),
}
KILLED = {"killed", "timeout"}
TARGETS = {"laws": 0.90, "objectives": 0.90, "targets": 0.90, "geometry": 0.90, "figures": 0.75, "render": 0.75}


def _config(modules, tests, extra) -> str:
    def toml_list(items):
        return "[" + ", ".join(f'"{i}"' for i in items) + "]"

    return ("[tool.mutmut]\n"
            'source_paths = ["kltaichi"]\n'
            f"only_mutate = {toml_list(f'kltaichi/{m}.py' for m in modules)}\n"
            f"pytest_add_cli_args_test_selection = {toml_list([*(f'tests/{t}.py' for t in tests), *extra])}\n"
            'also_copy = ["scenarios"]\n'
            "timeout_multiplier = 4.0\n"
            "timeout_constant = 10.0\n")


def run_group(name: str, jobs: int, sample: int = 1) -> Path:
    """Run group ``name`` in its own copy; with ``sample`` = K > 1 only every K-th mutant (in name order)."""
    modules, tests, extra = GROUPS[name]
    work = WORK / name
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    for part in ("kltaichi", "tests", "scenarios"):
        shutil.copytree(ROOT / part, work / part, ignore=shutil.ignore_patterns("__pycache__"))
    text = (ROOT / "pyproject.toml").read_text()
    head = text.split("[tool.mutmut]")[0]
    (work / "pyproject.toml").write_text(head + _config(modules, tests, extra))
    env = dict(os.environ, KLTAICHI_MUTATE="1", KLTAICHI_ARCH="cpu")
    names = []
    if sample > 1:
        # generate the mutants (and the test statistics) without running any, then pick every K-th
        subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs), "no-such-mutant"],
                       cwd=work, env=env, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        names = sorted(results(work))[::sample]
        if not names:
            raise SystemExit(f"mutate: group {name!r}: mutmut generated no mutants to sample (see mutmut run in {work})")
    subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs), *names], cwd=work,
                   env=env, check=False, stdout=subprocess.DEVNULL)
    return work


def rerun_survivors(name: str, jobs: int, sample: int = 0) -> Path:
    """Run again, with the current tests, only the mutants of group ``name`` that survived its last run (and are
    not listed as equivalent). The other verdicts stand: mutmut forgets every verdict of a function whose tests
    sit in an edited test file, and they are put back as they were. That is sound when tests were only added or
    made stricter since the full run (a stricter suite kills at least what it killed); after weakening a test,
    run the group again in full."""
    import json

    work = WORK / name
    if not (work / "mutants").is_dir():
        raise SystemExit(f"mutate: no earlier run of group {name!r} under {work}; run it first")
    modules, tests, extra = GROUPS[name]
    changed = [m for m in modules if (work / "kltaichi" / f"{m}.py").read_bytes() != (ROOT / "kltaichi" / f"{m}.py")
               .read_bytes()]
    if changed:
        raise SystemExit(f"mutate: {', '.join(changed)} changed since group {name!r} ran: run the group again in full")
    metas = sorted((work / "mutants").rglob("*.meta"))
    before = {m: json.loads(m.read_text())["exit_code_by_key"] for m in metas}
    status = results(work)  # read before anything changes: mutmut reads the configuration too
    # the current tests, the other modules as they are now (the tests may use what they added), and the group's
    # current test list
    for part in ("tests", "kltaichi", "scenarios"):
        shutil.rmtree(work / part)
        shutil.copytree(ROOT / part, work / part, ignore=shutil.ignore_patterns("__pycache__"))
    head = (ROOT / "pyproject.toml").read_text().split("[tool.mutmut]")[0]
    (work / "pyproject.toml").write_text(head + _config(modules, tests, extra))
    listed = tomllib.loads((ROOT / "tests" / "equivalent_mutants.toml").read_text())["equivalent"]
    # the survivors, and the mutants no test of the group reached (a test added since may reach them)
    names = sorted(m for m, state in status.items() if state in ("survived", "no tests") and m not in listed)
    if sample:  # and every K-th of the mutants a stopped run did not reach
        names += sorted(m for m, state in status.items() if state == "not checked")[::sample]
    if names:
        env = dict(os.environ, KLTAICHI_MUTATE="1", KLTAICHI_ARCH="cpu")
        subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs), *names], cwd=work,
                       env=env, check=False, stdout=subprocess.DEVNULL)
    rerun = set(names)
    for meta in metas:
        data = json.loads(meta.read_text())
        codes = data["exit_code_by_key"]
        for key, old in before[meta].items():
            if key not in rerun and codes.get(key) is None and old is not None:
                codes[key] = old
        meta.write_text(json.dumps(data))
    return work


def results(work: Path) -> dict[str, str]:
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=work,
                         capture_output=True, text=True, check=True,
                         env=dict(os.environ, KLTAICHI_MUTATE="1")).stdout
    status = {}
    for line in out.splitlines():
        name, sep, state = line.strip().rpartition(": ")
        if sep and name.startswith("kltaichi."):
            status[name] = state.strip()
    return status


def report(status: dict, survivors: bool) -> None:
    listed = tomllib.loads((ROOT / "tests" / "equivalent_mutants.toml").read_text())["equivalent"]
    per, left = defaultdict(Counter), defaultdict(list)
    for name, state in status.items():
        module = name.split(".")[1]
        if name in listed:
            per[module]["equivalent"] += 1
            continue
        per[module]["killed" if state in KILLED else state] += 1
        per[module]["timeouts"] += state == "timeout"
        if state not in KILLED:
            left[module].append(f"{name}: {state}")
    print(f"{'module':<12} {'mutants':>8} {'equivalent':>11} {'killed':>7} {'(timeout)':>9} {'survived':>9} "
          f"{'no tests':>9} {'unrun':>6} {'score':>7} {'target':>7}")
    for module in sorted(per):
        c = per[module]
        total = sum(v for k, v in c.items() if k != "timeouts")
        counted = total - c["equivalent"] - c["not checked"]  # a run stopped early: score what ran
        score = c["killed"] / counted if counted else 1.0
        target = TARGETS.get(module)
        print(f"{module:<12} {total:>8} {c['equivalent']:>11} {c['killed']:>7} {c['timeouts']:>9} {c['survived']:>9} "
              f"{c['no tests']:>9} {c['not checked']:>6} {100 * score:>6.1f}% "
              f"{'' if target is None else f'{100 * target:.0f}%':>7}")
    if survivors:
        for module in sorted(left):
            print(f"\n{module}:")
            print("\n".join(f"  {s}" for s in sorted(left[module])))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="mutants run at once (default: cores)")
    parser.add_argument("--group", choices=sorted(GROUPS), action="append",
                        help="run only this group (repeatable; default: all)")
    parser.add_argument("--report-only", action="store_true", help="score the last runs without running again")
    parser.add_argument("--rerun-survivors", action="store_true",
                        help="run only the last run's survivors again, with the current tests (after adding tests); "
                             "with --sample K also every K-th mutant the last run did not reach")
    parser.add_argument("--survivors", action="store_true", help="list every survivor")
    parser.add_argument("--sample", type=int, default=1, metavar="K",
                        help="run only every K-th mutant of each group, in name order (default 1: all); the "
                             "others are shown as unrun and the score is over the mutants that ran")
    args = parser.parse_args(argv)
    status = {}
    for name in args.group or sorted(GROUPS):
        if args.report_only:
            work = WORK / name
        elif args.rerun_survivors:
            work = rerun_survivors(name, args.jobs, args.sample if args.sample > 1 else 0)
        else:
            work = run_group(name, args.jobs, args.sample)
        status.update(results(work))
    report(status, args.survivors)
    return 0


if __name__ == "__main__":
    sys.exit(main())
