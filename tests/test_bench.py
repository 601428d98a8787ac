"""The benchmark command runs end to end (a smoke test in a tiny size; timings are not asserted)."""

import subprocess
import sys


def test_bench_cells_runs():
    res = subprocess.run([sys.executable, "-m", "kltaichi.bench", "cells", "--sizes", "8x64,50x128", "--repeats", "1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "arch=cpu" in lines[0] and "ref/warm" in lines[1]
    assert len(lines) == 4 and lines[2].split()[:2] == ["8", "64"] and lines[3].split()[:2] == ["50", "128"]


def test_bench_rejects_bad_sizes():
    res = subprocess.run([sys.executable, "-m", "kltaichi.bench", "cells", "--sizes", "8by64"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "sizes must look like" in res.stderr
