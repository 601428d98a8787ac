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

