"""kltaichi.backend's fast kernel launch (:class:`kltaichi.backend.Launcher`) against Taichi's own call.

No ``from __future__ import annotations`` here: Taichi reads the kernels' annotations as objects.
"""

import os

import numpy as np
import pytest
import taichi as ti

from kltaichi.backend import Launcher, _arch_name

pytestmark = pytest.mark.engine


def _kernel():
    @ti.kernel
    def axpy(x: ti.types.ndarray(dtype=ti.f64, ndim=1), y: ti.types.ndarray(dtype=ti.f64, ndim=1), a: ti.f64,
             n: ti.i32):
        for i in range(n):
            y[i] = a * x[i] + y[i] + ti.cast(n, ti.f64)

    return axpy


def test_launcher_matches_taichi_calls_over_changing_arguments():
    """Taichi ndarrays and NumPy arrays in any mix, sizes, scalars and a sign change: each call of the
    launcher gives what Taichi's own call gives, and the fast path is taken after each signature's first
    call."""
    kernel = _kernel()
    fast = Launcher(kernel)
    rng = np.random.default_rng(3)
    for size, a, mix in ((5, 2.0, "np"), (5, -1.5, "np"), (9, 0.25, "ti"), (3, 3.0, "mixed"), (9, 1.0, "ti"),
                         (7, -2.0, "np")):
        x = rng.normal(size=size)
        y = rng.normal(size=size)
        results = []
        for call in (fast, kernel):
            xs, ys = x.copy(), y.copy()
            if mix in ("ti", "mixed"):
                xt = ti.ndarray(ti.f64, size)
                xt.from_numpy(xs)
                xs = xt
            if mix == "ti":
                yt = ti.ndarray(ti.f64, size)
                yt.from_numpy(ys)
                ys = yt
            call(xs, ys, a, size)
            results.append(ys.to_numpy() if hasattr(ys, "to_numpy") else ys)
        np.testing.assert_array_equal(results[0], results[1])
        np.testing.assert_array_equal(results[0], a * x + y + size)
    assert len(fast._cache) == 3 and all(entry is not None for entry in fast._cache.values())


def test_launcher_leaves_strided_arrays_to_taichi():
    """An array that is not C-contiguous goes through Taichi every time (which refuses a strided view with
    its own message), never through the pointer path."""
    kernel = _kernel()
    fast = Launcher(kernel)
    x = np.arange(10.0)[::2]
    y = np.zeros(5)
    with pytest.raises(ValueError, match="contiguous"):
        fast(x, y, 1.0, 5)
    with pytest.raises(ValueError, match="contiguous"):
        fast(x, y, 1.0, 5)
    assert not any(fast._cache.values())


def test_launcher_keys_on_the_whole_numpy_dtype_and_takes_subclasses(tmp_path):
    """A big-endian array after a native one is a new signature (Taichi's own call then decides, and refuses
    it), and a NumPy subclass (a memory map) takes the array path: the same results as a plain array."""
    kernel = _kernel()
    fast = Launcher(kernel)
    y = np.zeros(4)
    fast(np.ones(4), y, 2.0, 4)
    fast(np.ones(4), y, 2.0, 4)
    np.testing.assert_array_equal(y, 12.0)
    with pytest.raises(Exception):
        kernel(np.ones(4, dtype=">f8"), np.zeros(4), 2.0, 4)  # Taichi's own call refuses it ...
    with pytest.raises(Exception):
        fast(np.ones(4, dtype=">f8"), np.zeros(4), 2.0, 4)  # ... and so does the launcher's
    x = np.lib.format.open_memmap(str(tmp_path / "x.npy"), mode="w+", dtype=np.float64, shape=(4,))
    x[:] = 1.0
    for _ in range(2):
        y = np.zeros(4)
        fast(x, y, 2.0, 4)
        np.testing.assert_array_equal(y, 6.0)


def test_cpu_loops_go_to_the_thread_pool_in_tasks(tmp_path):
    """On the CPU, Taichi's pass that gives each thread one contiguous chunk of at least 512 iterations is off
    (a loop over 128 blocks of rows would run in one thread), so a short parallel loop's iterations go to
    the pool one task at a time; its kernels are cached apart from those compiled with that pass."""
    from taichi.lang import impl

    cfg = impl.current_cfg()
    if _arch_name(cfg.arch) != "cpu":
        pytest.skip("a CPU setting")
    assert cfg.make_cpu_multithreading_loop is False
    assert os.path.basename(cfg.offline_cache_file_path.rstrip("/")) == "kltaichi-pooled-loops" \
        or os.environ.get("TI_OFFLINE_CACHE_FILE_PATH")

    @ti.kernel
    def owners(out: ti.types.ndarray(dtype=ti.i32, ndim=1), sink: ti.types.ndarray(dtype=ti.i32, ndim=1),
               spin: ti.i32):
        ti.loop_config(block_dim=1)
        for b in range(out.shape[0]):
            x = b
            for _ in range(spin):  # a few milliseconds per iteration: long enough for the second thread to start
                x = (x * 1103515245 + 12345) % 2147483647
            sink[b] = x
            out[b] = ti.global_thread_idx()

    threads = int(cfg.cpu_max_num_threads)
    if threads < 2:
        pytest.skip("one CPU thread")
    out, sink = np.full(8, -1, dtype=np.int32), np.zeros(8, dtype=np.int32)
    owners(out, sink, 1)
    # one thread per task: with the chunking pass all 8 iterations ran in thread 0 whatever their length.
    # Without it a second thread takes some once the OS runs it: iterations of growing length (up to ~0.1 s
    # each) give it time even when other processes keep every core busy (pytest-xdist's workers, CI).
    for spin in (2_000_000, 2_000_000, 8_000_000, 32_000_000, 32_000_000):
        owners(out, sink, spin)
        if len(set(out.tolist())) > 1:
            break
    assert len(set(out.tolist())) > 1, out
