"""The mutation score per module from mutmut's results (``make mutate``; docs/mutation.md).

    python tests/mutation_score.py            # after `mutmut run`, in the repository root

A mutant counts as killed when a test failed on it (or it timed out: it changed behaviour so much that the
tests did not finish). The score is killed / (mutants − equivalent), the equivalent mutants being those listed
with a reason in tests/equivalent_mutants.toml (they cannot change behaviour, so no test can kill them).
Survivors that are not listed are printed, so that each is either killed by a new test or recorded.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from collections import Counter, defaultdict
from pathlib import Path

KILLED = {"killed", "timeout"}
TARGETS = {"laws": 0.90, "objectives": 0.90, "targets": 0.90, "geometry": 0.90, "figures": 0.75, "render": 0.75}


def results() -> dict[str, str]:
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], capture_output=True,
                         text=True, check=True).stdout
    status = {}
    for line in out.splitlines():
        name, sep, state = line.strip().rpartition(": ")
        if sep and name.startswith("kltaichi."):
            status[name] = state.strip()
    return status


def main() -> int:
    listed = tomllib.loads((Path(__file__).parent / "equivalent_mutants.toml").read_text())["equivalent"]
    status = results()
    per = defaultdict(Counter)
    survivors = defaultdict(list)
    for name, state in status.items():
        module = name.split(".")[1]
        if name in listed:
            per[module]["equivalent"] += 1
            continue
        per[module]["killed" if state in KILLED else state] += 1
        if state not in KILLED:
            survivors[module].append(f"{name}: {state}")
    print(f"{'module':<12} {'mutants':>8} {'equivalent':>11} {'killed':>7} {'survived':>9} {'no tests':>9} "
          f"{'score':>7} {'target':>7}")
    for module in sorted(per):
        c = per[module]
        total = sum(c.values())
        counted = total - c["equivalent"]
        score = c["killed"] / counted if counted else 1.0
        target = TARGETS.get(module)
        print(f"{module:<12} {total:>8} {c['equivalent']:>11} {c['killed']:>7} {c['survived']:>9} "
              f"{c['no tests']:>9} {100 * score:>6.1f}% {'' if target is None else f'{100 * target:.0f}%':>7}")
    if "--survivors" in sys.argv:
        for module in sorted(survivors):
            print(f"\n{module}:")
            print("\n".join(f"  {s}" for s in sorted(survivors[module])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
