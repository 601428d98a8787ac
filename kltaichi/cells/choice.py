"""The method choice: which labelling (exact row sweep, full JFA or warm-started JFA) is cheapest for a
call, from a cost model fitted on this CPU (docs/model.md §2)."""

from __future__ import annotations

import functools
import math

import numpy as np

#: Cost model for choosing the exact row sweep or JFA (see MethodChoiceMixin._choose), wall-clock ns per
#: unit on the 2-core CPU, fitted to labelling timings on states of recorded runs (`scale_500` at 500 agents
#: on 600², 2000 on 2048² and 10⁴ on 4096², from the first step to convergence): the sweep to ±42 %, JFA to
#: ±50 %. On every one of those states the sweep was the faster, by 4× to 40× (`kltaichi bench run` checks
#: the choice on the states of a run and prints what it costs against the best method).
SWEEP_PIXEL_NS = 0.5
SWEEP_EVENT_NS = 260.0
JFA_PASS_NS = 10.0
REPAIR_NS = 5.0
JFA_CALL_NS = 5e5


#: With at most two CPU threads, calls with up to SERIAL_AGENTS agents on grids of up to SERIAL_PIXELS pixels run the
#: labelling and the reduction in the launching thread (see serial_loops).
SERIAL_PIXELS = 1 << 21
SERIAL_AGENTS = 200


def serial_loops(arch: str, pixels: int, agents: int) -> bool:
    """Whether a call with ``agents`` agents on a grid of ``pixels`` pixels runs its kernels' loops in the
    launching thread rather than on Taichi's CPU thread pool: on the CPU, with at most two threads, up to
    SERIAL_AGENTS agents and SERIAL_PIXELS pixels. Each block of rows keeps its own partial sums either way, so
    both are deterministic; the variants are compiled separately and their integrals agree to rounding (the
    compiler may order a sum's terms differently).

    Why: handing a parallel loop to the pool costs about 0.1 ms even when the loop is empty, and the second
    thread's share arrives late and unevenly on this machine, so a small call gains nothing from it. On the
    2-core CPU, median ms per integrate() (sub-pixel rule, agents moved a little between calls, both variants
    alternated in one process), serial against pool: at 600², 8 agents 1.9–2.1 against 1.9–2.4; 32, 4.0
    against 4.8; 100, 6.7 against 7.1; 200, 9.8 against 10.7; 300, 12.3 against 11.5; 500, 15.8–15.9
    against 12.1–12.7; 1000, 22.6 against 18.6. At 1024², 8 agents 3.3–3.4 against 3.4–3.7; 100, 11.4
    against 11.0; 300, 18.3 against 12.2. At 2048², 2000 agents, 97 against 65. With more threads the pool
    wins at every size.
    """
    if arch != "cpu" or pixels > SERIAL_PIXELS or agents > SERIAL_AGENTS:
        return False
    return _cpu_threads() <= 2


#: With at most two CPU threads, calls with fewer agents than this run the reduction's loops over the cells (the
#: rival lists, combining the blocks) in the launching thread (see reduction_variant).
PARALLEL_CELL_AGENTS = 1000


def reduction_variant(arch: str, agents: int, serial: bool) -> str:
    """Which compilation of the reduction kernels a call runs (the suffix of its name in
    kltaichi.cells.reduce.reduction_kernels): ``"_serial"`` (every loop in the launching thread: ``serial``, as
    :func:`serial_loops` decides or a caller forces), ``"_blocks"`` (the blocks of rows on the thread pool, the
    loops over the cells in the launching thread: on the CPU with at most two threads, below
    PARALLEL_CELL_AGENTS agents) or ``""`` (every loop on the pool; always on a GPU).

    Why: each parallel loop costs a hand-off to the pool and back, which a loop of a few hundred short
    iterations does not repay. Median ms per integrate() on the 2-core CPU, both variants alternated in one
    process (sub-pixel rule, agents moved a little between calls), cells serial against parallel: 300 agents at
    600², 8.07 against 9.45; 500 at 600², 14.50 against 13.98; 1000 at 1024², 20.69 against 20.49; 2000 at 2048²,
    54.00 against 53.98; 10⁴ at 4096², 247.4 against 237.7 (the two loops: 4.6–6.0 ms serial, 2.7–3.5 parallel).
    From 500 to 2000 agents the two are even within this machine's noise (at 500, in alternated processes, serial
    cells gave 9.2–11.4 ms against 10.3–12.1), so the pool takes over at 1000."""
    if serial:
        return "_serial"
    if arch != "cpu" or agents >= PARALLEL_CELL_AGENTS or _cpu_threads() > 2:
        return ""
    return "_blocks"


@functools.lru_cache(maxsize=1)
def _cpu_threads() -> int:
    """Taichi's CPU thread count (fixed once Taichi is initialised, which happens once per process)."""
    try:
        from taichi.lang import impl

        return int(impl.current_cfg().cpu_max_num_threads)
    except (ImportError, AttributeError):  # pragma: no cover - another Taichi layout
        return 1 << 30


class MethodChoiceMixin:
    """The cost model of :class:`~kltaichi.cells.VoronoiGrid` (uses its shape, options and last call)."""

    def _choose(self, n: int, positions: np.ndarray) -> tuple[str, int]:
        """Pick ("brute", 0), ("jfa-warm", s) or ("jfa-full", 0) for this call.

        Cost model (wall-clock ns on the 2-core CPU, fitted on states of recorded runs, see
        SWEEP_PIXEL_NS): the row sweep costs ~SWEEP_PIXEL_NS per pixel plus ~SWEEP_EVENT_NS per label
        change along a row (an event searches a dozen buckets of about one agent each, whatever n; the
        count is the previous call's run count, or ny(1 + 2√n) before the first); JFA ~JFA_PASS_NS per
        pixel and pass, ~REPAIR_NS per pixel for the neighbour lists and the repair sweep, and
        JFA_CALL_NS for its dozen kernel launches.
        """
        if self.labelling == "brute":
            return "brute", 0
        first = 0
        if self.warm_start:
            first = self.warm_first_step(self.warm_start_reach(positions))
        if self.labelling == "auto":
            pixels = self.nx * self.ny
            passes = len(self.jfa_steps(first)) if first else len(self.jfa_steps())
            if self._sweep_ns_per_pixel(n) * pixels <= (JFA_PASS_NS * passes + REPAIR_NS) * pixels + JFA_CALL_NS:
                return "brute", 0
        return ("jfa-warm", first) if first else ("jfa-full", 0)

    def _sweep_ns_per_pixel(self, n: int) -> float:
        """The cost model's estimate of the exact row sweep, ns per pixel (see :meth:`_choose`)."""
        runs = self._prev_runs if self._prev_runs is not None else self.ny * (1 + 2 * math.sqrt(n))
        return SWEEP_PIXEL_NS + SWEEP_EVENT_NS * runs / (self.nx * self.ny)

