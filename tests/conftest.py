"""Shared test set-up: one Taichi initialisation per process, and tolerances keyed on the float type.

Taichi can be initialised only once per process (a second ``kltaichi.init`` with another arch or
precision raises), so a session-scoped autouse fixture does it before any test runs. The arch comes
from ``KLTAICHI_ARCH`` (default ``cpu``) and the precision from ``KLTAICHI_PRECISION`` (default
``f64``; the other test modules assume f64, so set f32 only when running ``tests/test_cells.py`` alone).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest

import kltaichi

#: ``KLTAICHI_MUTATE=1`` (set by ``make mutate``): mutation testing forks a process per mutant, and Taichi must not
#: be forked after initialisation. The host code then runs on :class:`kltaichi.reference.ReferenceGrid` (NumPy/SciPy
#: midpoint sums) in place of the engine, so that no Taichi kernel runs (Taichi is initialised, once, before the
#: forks), and tests marked ``engine`` (they check the engine itself, or need its sub-pixel accuracy) are
#: skipped. See docs/mutation.md.
MUTATING = os.environ.get("KLTAICHI_MUTATE") == "1"
if MUTATING:
    import sys

    import kltaichi.cells
    import kltaichi.simulate
    from kltaichi.reference import ReferenceGrid

    # the modules from sys.modules: ``kltaichi.simulate`` is the function the package re-exports
    for name in ("kltaichi", "kltaichi.cells", "kltaichi.simulate"):
        sys.modules[name].VoronoiGrid = ReferenceGrid

    def _no_engine(self, *args, **kwargs):
        raise RuntimeError("the Taichi engine was built under KLTAICHI_MUTATE=1 (a forked child would hang): "
                           "mark the test 'engine' or pass it a ReferenceGrid")

    kltaichi.cells.grid.VoronoiGrid.__init__ = _no_engine


def _kernel_cache() -> str:
    """The directory of kltaichi's CPU kernels in Taichi's offline cache (see kltaichi.backend._try_init)."""
    if os.environ.get("TI_OFFLINE_CACHE_FILE_PATH"):
        return os.environ["TI_OFFLINE_CACHE_FILE_PATH"]
    from taichi.lang import impl

    return os.path.join(impl.default_cfg().offline_cache_file_path, "kltaichi-pooled-loops")


def pytest_configure(config):
    """On a machine whose Taichi cache holds no kltaichi kernel (a fresh CI machine), build the common ones
    first, once, in one process per worker (tests/warm_kernels.py): Taichi writes its cache when a process
    exits, so otherwise every worker and every CLI process of the run compiles them again. Skipped in the
    workers of pytest-xdist (the controller did it), under mutation testing, on other archs, and when the
    cache has kernels already."""
    import glob
    import subprocess
    import sys
    import time

    if hasattr(config, "workerinput") or MUTATING or os.environ.get("KLTAICHI_ARCH", "cpu") != "cpu":
        return
    cache = _kernel_cache()
    if glob.glob(os.path.join(cache, "*.tic")):
        return
    workers = config.getoption("numprocesses", None) if config.pluginmanager.hasplugin("xdist") else None
    workers = (os.cpu_count() or 1) if workers in ("auto", "logical") else workers
    parts = max(1, min(int(workers) if isinstance(workers, int) else 1, os.cpu_count() or 1))
    script = os.path.join(os.path.dirname(__file__), "warm_kernels.py")
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, script, str(k), str(parts)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for k in range(parts)]
    errors = [p.communicate()[1] for p in procs]
    failed = [e for p, e in zip(procs, errors) if p.returncode != 0]
    print(f"kltaichi: Taichi's kernel cache was empty: built the common kernels in {parts} process(es) in "
          f"{time.perf_counter() - t0:.0f} s" + (f"; {len(failed)} failed:\n{failed[0]}" if failed else ""),
          file=sys.stderr)


def pytest_sessionstart(session):
    """Forget the scenario validator's memoised checks: mutation testing forks each mutant's session from a
    process that has validated the shipped scenarios with the unmutated code, and a remembered verdict would
    hide a mutant of the check."""
    import kltaichi.scenario

    for memo in (kltaichi.scenario._PATH_PROBLEMS, kltaichi.scenario._BLOCKED, kltaichi.scenario._FREE_SPACE):
        memo.clear()


def pytest_collection_modifyitems(config, items):
    if MUTATING:
        skip = pytest.mark.skip(reason="needs the Taichi engine; mutation testing runs on the reference grid")
        for item in items:
            if "engine" in item.keywords:
                item.add_marker(skip)


@dataclass(frozen=True)
class Tolerances:
    """Tolerances of the engine's results, for one float type of the Taichi kernels.

    integral: relative error of a per-cell integral against :func:`kltaichi.reference.reference_integrals`
        computed with the same labels (only summation order and the engine's φ recurrence differ).
    total: relative error of the summed mass against the reference's np.sum over the same pixel centres.
    label_rel, label_abs: a pixel counts as wrongly labelled when d²(label) > d²_nearest·(1 + label_rel)
        + label_abs, i.e. when it is not a tie up to rounding of the squared distances.
    fd_eps, fd: step in t and relative tolerance of the central finite difference of the coverage.
    """

    integral: float
    total: float
    label_rel: float
    label_abs: float
    fd_eps: float
    fd: float


_TOLERANCES = {
    np.dtype(np.float64): Tolerances(integral=1e-9, total=1e-12, label_rel=1e-10, label_abs=1e-12,
                                     fd_eps=1e-4, fd=1e-6),
    # f32: positions are rounded to f32 before labelling (~1e-5 units in [0, 150]); the φ row recurrence,
    # restarted every CHUNK = 64 pixels, drifts by up to ~CHUNK² ulps ≈ 1e-4 for narrow targets.
    np.dtype(np.float32): Tolerances(integral=1e-3, total=1e-3, label_rel=1e-5, label_abs=1e-5,
                                     fd_eps=1e-2, fd=1e-2),
}


def tolerances_for(dtype) -> Tolerances:
    """The :class:`Tolerances` for kernels computing in ``dtype`` (np.float64 or np.float32)."""
    return _TOLERANCES[np.dtype(dtype)]


@pytest.fixture(scope="session", autouse=True)
def taichi_backend():
    """Initialise Taichi once for the whole session; returns the :class:`kltaichi.backend.Backend`."""
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"), os.environ.get("KLTAICHI_PRECISION", "f64"))
    return kltaichi.backend.current()


@pytest.fixture(scope="session")
def tol(taichi_backend) -> Tolerances:
    """Tolerances for the precision the engine runs in."""
    return tolerances_for(taichi_backend.numpy_real)
