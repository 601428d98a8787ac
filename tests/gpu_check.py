"""One backend's results on fixed layouts, for the GPU tests (tests/test_gpu.py): run in a process of its own,
since Taichi initialises once per process.

    python tests/gpu_check.py ARCH PRECISION OUT.npz WHAT [METHODS]

WHAT is one or more of ``labels``, ``integrals``, ``exp64``, ``run`` joined by "+": for each layout of
:func:`layouts`, the label image by each labelling method of METHODS (default "brute,jfa"), or the row sweep's
label image and the per-cell integrals of both quadrature rules; (f64) the kernels' exp64 at :func:`exp_points`; the record of
:func:`thesis_run`. One process does them all, so that each kernel is built once.
"""

from __future__ import annotations

import sys

import numpy as np

EXTENT = (0.0, 150.0, 0.0, 150.0)
MEAN, COV = np.array([75.0, 70.0]), np.array([[300.0, 40.0], [40.0, 220.0]])
RATES = (np.array([0.3, -0.2]), np.array([[1.0, 0.2], [0.2, -0.5]]))


def layouts() -> dict:
    """(positions, resolution) by name: few and many agents (8 to 2000, the 2000 at 320² to keep lavapipe's time),
    clustered agents, and exact ties (agents placed symmetrically about pixel-centre lines, so that many pixel
    centres are equidistant from two of them)."""
    rng = np.random.default_rng(7)
    ties = np.array([[37.5, 75.0], [112.5, 75.0], [75.0, 37.5], [75.0, 112.5], [75.0, 75.0]])
    return {"8": (rng.uniform(5, 145, (8, 2)), 300), "300": (rng.uniform(5, 145, (300, 2)), 256),
            "clustered": (np.clip(rng.normal(75, 6, (200, 2)), 1, 149), 256), "ties": (ties, 120),
            "2000": (rng.uniform(1, 149, (2000, 2)), 320)}


def mixture_density():
    """A three-component Gaussian mixture with moving components, at t = 30 (the "mixture" target of the
    integrals: the same kernels as one Gaussian, a sum over components)."""
    from kltaichi.targets import GaussianPose, LinearSchedule, MixtureTarget, StaticTarget, covariance

    return MixtureTarget((0.5, 0.3, 0.2), (
        LinearSchedule(GaussianPose((40, 50), 12, 9, 0.3), GaussianPose((80, 80), 14, 14, 0.0), 100.0),
        LinearSchedule(GaussianPose((110, 60), 10, 16, -0.2), GaussianPose((80, 80), 14, 14, 0.0), 100.0),
        StaticTarget(np.array([75.0, 120.0]), covariance(9.0, 7.0, 0.15)))).density(30.0)


def exp_points() -> np.ndarray:
    """Where exp64 is checked: a fine grid over the whole f64 range (results from 2⁻¹⁰⁷⁵ to the largest finite
    value), random points where the engine evaluates it (the Gaussian's exponents), and special points."""
    rng = np.random.default_rng(0)
    return np.concatenate([np.linspace(-745.0, 709.7, 100001), rng.uniform(-60.0, 1.0, 100000),
                           [0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 0.5 * np.log(2.0), -0.5 * np.log(2.0), 709.78]])


def thesis_run(steps: int = 25):
    """The first ``steps`` steps of thesis_5_2_1_multi at 150² (the shipped scenario, shortened)."""
    import kltaichi
    from kltaichi.catalog import shipped
    from kltaichi.scenario import scenario_from_dict, scenario_to_dict

    d = scenario_to_dict(kltaichi.load_scenario(shipped("thesis_5_2_1_multi")))
    d["workspace"]["resolution"] = 150
    d["time"]["t_end"] = steps * d["time"]["dt"]
    return kltaichi.simulate(scenario_from_dict(d))


def image_density():
    """A two-blob picture on 80 × 64 texels over part of Ω, half-way between two frames 8 texels apart (t = 25)."""
    from kltaichi.targets import ImageTarget

    yy, xx = np.mgrid[0:64, 0:80]
    img = np.exp(-((xx - 40) ** 2 / 200 + (yy - 30) ** 2 / 80)) + 0.5 * np.exp(-((xx - 15) ** 2 + (yy - 50) ** 2) / 30)
    return ImageTarget([img, np.roll(img, 8, axis=1)], (20, 130, 30, 120), EXTENT, times=[0.0, 50.0]).density(25.0)


def obstacles():
    """A rectangle, a disc, a triangle and a non-convex L, one of them past Ω's corner."""
    from kltaichi.obstacles import Obstacles, disc, polygon

    return Obstacles([polygon([(60, 60), (90, 60), (90, 70), (60, 70)]), disc((50, 100), 8.3),
                      polygon([(100, 20), (130, 30), (110, 50)]),
                      polygon([(20, 20), (45, 20), (45, 28), (28, 28), (28, 45), (20, 45)]),
                      polygon([(140, 140), (160, 140), (160, 160), (140, 160)])], 0.25)


def main(arch: str, precision: str, out: str, what: str = "labels", methods: str = "brute,jfa") -> None:
    """``what``: one or more of labels, integrals, exp64, run, joined by "+"."""
    import kltaichi

    used = kltaichi.init(arch, precision)
    results = {"arch": np.array(used)}
    parts = what.split("+")
    if "exp64" in parts:
        from kltaichi import backend
        from kltaichi.cells.reduce import reduction_kernels

        z = exp_points()
        values = np.zeros_like(z)
        reduction_kernels(backend.current().real, image=False, obstacles=False)["exp64_values"](z, values)
        results.update(exp_z=z, exp=values)
    for name, (p, resolution) in layouts().items():
        for labelling in methods.split(","):
            grid = kltaichi.VoronoiGrid(EXTENT, resolution, labelling=labelling, warm_start=False)
            key = f"{name}-{labelling}"
            if "labels" in parts:
                results[key] = grid.label(p)
            if "integrals" in parts and labelling == "brute":  # (JFA's labels are the same: see labels)
                targets = {"": None, "mixture-": mixture_density()} if name == "300" else {"": None}
                for prefix, density in targets.items():
                    for rule in ("subpixel", "midpoint"):
                        if density is None:
                            cells = grid.integrate(p, MEAN, COV, *RATES, quadrature=rule)
                        else:
                            cells = grid.integrate(p, density=density, quadrature=rule)
                        results[f"{prefix}{key}-{rule}-labels"] = cells.labels
                        for field in ("mass", "coverage", "coverage_rate"):
                            results[f"{prefix}{key}-{rule}-{field}"] = getattr(cells, field)
    if "integrals" in parts and (precision == "f32" or used == "cpu"):  # an image target, and obstacles (each its
        # own kernels: on a GPU in f32 only and for the sub-pixel rule only, to keep the tests' time), 150 of the 300
        # agents (on the CPU the kernel variant that tests/warm_kernels.py builds first)
        p, resolution = layouts()["300"]
        p = p[:150]
        free = p[~obstacles().contains(p)]
        for prefix, grid, args, kwargs in (
                ("image-", kltaichi.VoronoiGrid(EXTENT, resolution), (p,), {"density": image_density()}),
                ("obstacles-", kltaichi.VoronoiGrid(EXTENT, resolution, obstacles=obstacles()),
                 (free, MEAN, COV, *RATES), {})):
            for rule in ("subpixel",):
                cells = grid.integrate(*args, quadrature=rule, **kwargs)
                results[f"{prefix}150-brute-{rule}-labels"] = cells.labels
                for field in ("mass", "coverage", "coverage_rate"):
                    results[f"{prefix}150-brute-{rule}-{field}"] = getattr(cells, field)
    if "run" in parts:
        tr = thesis_run()
        results.update(run_positions=np.asarray(tr.positions), run_H=np.asarray(tr.H), run_D=np.asarray(tr.D))
    np.savez(out, **results)


if __name__ == "__main__":
    main(*sys.argv[1:])
