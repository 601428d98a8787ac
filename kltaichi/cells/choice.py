"""The method choice: which labelling (exact row sweep, full JFA or warm-started JFA) is cheapest for a
call, from a cost model fitted on this CPU (docs/model.md §2)."""

from __future__ import annotations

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


#: With at most two CPU threads, grids up to this many pixels run the labelling and the reduction in the launching
#: thread (see serial_loops).
SERIAL_PIXELS = 1 << 21


def serial_loops(arch: str, pixels: int) -> bool:
    """Whether a grid of ``pixels`` pixels runs its kernels' loops in the launching thread rather than on
    Taichi's CPU thread pool: on the CPU, with at most two threads, up to SERIAL_PIXELS pixels. Each block of
    rows keeps its own partial sums either way, so both are deterministic; the two variants are compiled
    separately and their integrals agree to rounding (the compiler may order a sum's terms differently).

    Why: handing a parallel loop to the pool costs about 0.1 ms even when the loop is empty, and waking the
    second thread more, while two threads run these branchy, memory-bound loops barely faster than one. On
    the 2-core CPU, median ms per integrate() (sub-pixel rule, agents moved a little between calls), pool
    against serial: 8 agents at 600², 2.4–3.0 against 1.7–1.8; at 1024², 4.4–5.3 against 2.9–3.2; 500 at
    600², 18.4–21.4 against 15.9–16.7; 2000 at 1024², 55.6–66.2 against 51.1–56.9; 2000 at 2048², 90.7–97.8
    against 93.6–93.7 (even); 10⁴ at 4096², 389.9–391.3 against 428.3–431.2 (the pool 10% faster). With more
    threads the pool wins at every size.
    """
    if arch != "cpu" or pixels > SERIAL_PIXELS:
        return False
    try:
        from taichi.lang import impl

        threads = int(impl.current_cfg().cpu_max_num_threads)
    except (ImportError, AttributeError):  # pragma: no cover - another Taichi layout
        return False
    return threads <= 2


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

