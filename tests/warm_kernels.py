"""Build the engine's kernels into Taichi's offline cache before a test run's processes start.

    python tests/warm_kernels.py PART PARTS

Taichi writes its offline cache when a process exits. On a machine whose cache is empty (a fresh CI machine)
every process of a test run would therefore compile the same kernels again: each pytest-xdist worker, and each
CLI process of the kill, signal, sweep and benchmark tests, at up to 7 s each. ``tests/conftest.py`` runs
this script first when the cache is empty, in one process per core (PART of PARTS: whole kernel families,
balanced by their compile times), so that the kernels are compiled once and every later process loads them.
The workloads are short runs of the shipped scenarios that together take the variants of the kernels the tests
use most: both quadrature rules; one Gaussian, a mixture, an image; obstacles; the serial, block and pooled
loops (8, 300 and 1200 agents); small and large grids (the labelling method chosen by size); robots; and grids
with each labelling method.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: The kernel families, each (seconds its first workload took to build on an empty cache, on one of this
#: machine's 2 cores with the other busy; its workloads: (scenario, overrides of its resolved dict), each run for a
#: few steps; its grids: (quadrature, labelling, serial loops or None for the default, agents), grids the cell
#: tests build directly). The rest of a family reuses its first workload's kernels (0.1-1.5 s each); the reduction
#: kernel of one target kind, loop variant and rule is one large kernel (4-7 s), so the families are split by
#: those, and each part runs whole families.
FAMILIES = [
    (5, [("thesis_5_2_1_multi", {"workspace.resolution": 150}),  # the sub-pixel rule, serial loops
          ("thesis_5_2_1_multi", {"workspace.resolution": 600}),
          ("mixture_3", {"workspace.resolution": 150}),
          ("thesis_5_2_2_tunnel", {"workspace.resolution": 150}),
          ("robots_50_unicycle", {"workspace.resolution": 64})],
     [("subpixel", lab, True, 60) for lab in ("jfa", "brute")]),
    (6, [("scale_500", {"workspace.resolution": 128, "agents.count": 300})],  # blocks of rows on the pool
     [("subpixel", lab, serial, n) for lab in ("jfa", "brute") for serial, n in ((False, 60), (None, 300))]),
    (4.5, [("scale_500", {"workspace.resolution": 300, "agents.count": 1200})], []),  # the pooled loop
    (4.5, [("image_density", {"workspace.resolution": 150})], []),  # an image target
    (7.5, [("warehouse_obstacles", {"workspace.resolution": 150}),  # obstacles, and corridor walls
          ("thesis_5_2_2_tunnel_walls", {"workspace.resolution": 150})], []),
    (1, [("thesis_5_2_1_multi", {"workspace.resolution": 150, "workspace.quadrature": "midpoint"}),  # midpoint
         ("thesis_5_2_1_multi", {"workspace.resolution": 100, "workspace.quadrature": "midpoint",
                                 "agents.count": 300})],
     [("midpoint", lab, serial, n) for lab in ("jfa", "brute") for serial, n in ((True, 60), (False, 60),
                                                                              (None, 300))]),
]


def schedule(parts: int) -> list[list[int]]:
    """The families' indices for each of ``parts`` processes: longest first, each to the least loaded part."""
    load, out = [0.0] * parts, [[] for _ in range(parts)]
    for k in sorted(range(len(FAMILIES)), key=lambda k: -FAMILIES[k][0]):
        j = load.index(min(load))
        out[j].append(k)
        load[j] += FAMILIES[k][0]
    return out


def _set(tree: dict, dotted: str, value) -> None:
    *parents, key = dotted.split(".")
    for name in parents:
        tree = tree.setdefault(name, {})
    tree[key] = value


def run(part: int, parts: int) -> None:
    import numpy as np

    import kltaichi
    from kltaichi.scenario import load_scenario, scenario_from_dict, scenario_to_dict

    kltaichi.init("cpu", "f64")
    mine = [FAMILIES[k] for k in schedule(parts)[part]]
    for name, overrides in (w for _, workloads, _ in mine for w in workloads):
        d = scenario_to_dict(load_scenario(ROOT / "scenarios" / f"{name}.toml"))
        if "agents.count" in overrides:  # a random start of that many agents in place of fixed positions
            agents = d["agents"]
            agents.pop("positions", None)
            agents.setdefault("placement", "uniform")
            agents.setdefault("seed", 1)
        for key, value in overrides.items():
            _set(d, key, value)
        d["time"]["t_end"] = 3 * d["time"]["dt"]
        s = scenario_from_dict(d)
        tr = kltaichi.simulate(s)
        # the frames' and figures' labelling (tracked from the previous frame, then fresh)
        grid = kltaichi.VoronoiGrid(s.workspace.extent, s.workspace.resolution, quadrature=s.workspace.quadrature)
        grid.label(np.asarray(tr.positions[0])[:, :2])
        grid.label(np.asarray(tr.positions[-1])[:, :2], track=True)
    mean, cov = np.array([75.0, 70.0]), np.array([[200.0, 40.0], [40.0, 120.0]])
    rates = (np.array([0.3, -0.2]), np.array([[1.0, 0.2], [0.2, -0.5]]))
    for quadrature, labelling, serial, n in (g for _, _, grids in mine for g in grids):
        grid = kltaichi.VoronoiGrid((0.0, 150.0, 0.0, 150.0), 128, labelling=labelling, warm_start=False,
                                    quadrature=quadrature)
        if serial is not None:
            grid.serial = serial
        p = np.random.default_rng(n).uniform(5.0, 145.0, (n, 2))
        grid.integrate(p, mean, cov, *rates)
        grid.label(p)


if __name__ == "__main__":
    run(int(sys.argv[1]), int(sys.argv[2]))
