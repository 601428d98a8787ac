"""The command line run in the test's own process: ``cli("run", path, "--out", out)``.

A new Python process costs 3–5 s before it runs a step (importing Taichi, initialising it, loading the
kernels), so tests that check what a command does, prints or writes call :func:`kltaichi.cli.main`
directly, in the session's Taichi (initialised once by conftest.py, on ``KLTAICHI_ARCH``). Tests of what
only a real process shows (a signal, ``kill -9``, an exit status from ``python -m``, a traceback that must not
appear, another arch) keep :func:`subprocess_cli`.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class CliResult:
    """What a command gave: its exit status and what it printed (the fields of subprocess.CompletedProcess)."""

    returncode: int
    stdout: str
    stderr: str


def cli(*args, cwd: Path | str = ROOT) -> CliResult:
    """``kltaichi ARGS...`` in this process, from ``cwd`` (default: the repository), capturing its output.

    argparse's exits (``--help``, a usage error) give their status; any other exception propagates, so that a
    traceback the command would print fails the test where it arises.
    """
    from kltaichi.cli import main

    return _in_process(main, args, cwd)


def bench(*args, cwd: Path | str = ROOT) -> CliResult:
    """``python -m kltaichi.bench ARGS...`` in this process (as :func:`cli`)."""
    from kltaichi.bench import main

    return _in_process(main, args, cwd)


def _in_process(main, args, cwd) -> CliResult:
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as stop:
                code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    finally:
        os.chdir(here)
    return CliResult(int(code), out.getvalue(), err.getvalue())


def subprocess_cli(*args, timeout: float = 300, cwd: Path | str = ROOT, **popen) -> subprocess.CompletedProcess:
    """``python -m kltaichi.cli ARGS...`` in a new process on the CPU backend."""
    env = dict(os.environ, KLTAICHI_ARCH="cpu")
    return subprocess.run([sys.executable, "-m", "kltaichi.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=cwd, **popen)
