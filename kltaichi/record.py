"""A run on disk: the streamed HDF5 record, checkpoints, and reading a run directory back.

A run directory holds

- ``trajectory.h5``: every recorded series (see :data:`kltaichi.simulate.ARRAYS`), one dataset each, chunked
  and resizable along time, with units and a description in its attributes. The scalar series have a row
  per step; the per-agent series (:data:`AGENT_SERIES`) a row every ``output.record_every`` steps and at the
  last step, with ``agent_step`` (the step index of each such row) and ``t_agents`` (its time) beside them.
  Booleans are stored as uint8 with the attribute ``kltaichi_dtype = "bool"``. The file is written only at
  checkpoints (opened, appended, flushed, closed), so between them any HDF5 reader (h5py, pandas, MATLAB's
  ``h5read``, Julia's HDF5.jl) sees a consistent prefix of the run.
- ``checkpoint.npz`` while the run is unfinished: what continuing needs (the positions at the next step,
  the step index, the RNG state, a hash of the resolved scenario, the package and Taichi versions, the
  record's committed row counts and the run's accumulated timings). It is replaced atomically. The first
  one, at step 0, is written before anything else of the run (:func:`begin_run`), so that a run killed at
  any instant can be continued.
- ``scenario.toml`` (the resolved scenario), and at the end ``metrics.csv`` and ``summary.json``.

Runs written before the HDF5 record (``trajectory.npz``) are still read. Every problem with a run
directory is reported as a :class:`RunFileError`: one line naming the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .atomic import atomic_path

RECORD = "trajectory.h5"
LEGACY_RECORD = "trajectory.npz"
CHECKPOINT = "checkpoint.npz"
SCENARIO = "scenario.toml"
SUMMARY = "summary.json"
METRICS = "metrics.csv"
#: The format tag and version written into the record's attributes.
FORMAT, FORMAT_VERSION = "kltaichi-record", 1
#: Series with one row per agent, recorded every ``output.record_every`` steps.
AGENT_SERIES = ("positions", "velocities", "dist_cH", "dist_cD", "dist_ct", "saturated", "mass", "stalled",
                "wall_distance", "law_positions", "headings", "unicycle_v", "unicycle_omega")
#: Units of each series (length and time in the workspace's units; J in the objective's).
UNITS = {
    "t": "s", "t_agents": "s", "agent_step": "step index", "positions": "length", "velocities": "length/s",
    "H": "J units (mass x length^2)", "D": "1", "J": "J units", "dJdt": "J units/s", "dJdt_partial": "J units/s",
    "mu_P": "length", "Sigma_P": "length^2", "mu_d": "length", "Sigma_d": "length^2", "dist_cH": "length",
    "dist_cD": "length", "dist_ct": "length", "saturated": "bool", "mass": "target mass (1 over the plane)",
    "min_pair_distance": "length", "saturated_count": "agents", "drift_floored": "bool",
    "sigma_p_regularised": "bool", "stalled": "bool", "mean_error": "length", "cov_error": "length^2",
    "in_target_ellipse": "bool", "wall_distance": "length", "outside_count": "agents",
    "min_wall_distance": "length", "law_positions": "length", "headings": "rad", "unicycle_v": "length/s",
    "unicycle_omega": "rad/s", "collision_count": "pairs", "boundary_violations": "robots",
    "actuator_saturations": "robots", "filter_intervention_mean": "length/s", "filter_intervention_max": "length/s",
    "filter_slack": "length/s (decentralised) or length^2/s (centralised)",
}
#: The writer commits on its own once its buffer holds this many bytes (between checkpoints).
BUFFER_BYTES = 8 << 20
#: Open retries while a reader holds the record (HDF5 file locks), seconds.
LOCK_WAIT_S = 30.0


class RunFileError(ValueError):
    """A run directory that cannot be used: the message names the file and the problem (one line)."""


def scenario_hash(scenario) -> str:
    """SHA-256 of the resolved scenario's TOML text: what a checkpoint was computed for."""
    from .scenario import dumps_toml, scenario_to_dict

    return hashlib.sha256(dumps_toml(scenario_to_dict(scenario)).encode()).hexdigest()


def versions() -> dict:
    """The package and Taichi versions, as recorded in checkpoints and summaries."""
    from . import __version__

    try:
        from importlib.metadata import version

        taichi = version("taichi")
    except Exception:  # noqa: BLE001 - metadata missing in odd installs
        taichi = "unknown"
    return {"kltaichi": __version__, "taichi": taichi}


def _h5py():
    import h5py

    return h5py


def _open(path: Path, mode: str):
    """h5py.File(path, mode), waiting (up to LOCK_WAIT_S) while another process holds the file's lock."""
    h5py = _h5py()
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            return h5py.File(path, mode)
        except (BlockingIOError, OSError) as exc:
            text = str(exc).lower()
            locked = isinstance(exc, BlockingIOError) or "unable to lock file" in text or "errno = 11" in text
            if not locked or time.monotonic() > deadline:
                raise
            time.sleep(0.02)


# ---------------------------------------------------------------------------------------------- writing
class RecordWriter:
    """Streams rows into ``trajectory.h5``: :meth:`append` buffers one step, :meth:`commit` writes the
    buffer (the file is open only then). Memory holds at most the rows since the last commit.

    ``layout`` maps each series to (row shape, numpy dtype); ``agent_keys`` are the per-agent ones.
    """

    def __init__(self, path, layout: dict, descriptions: dict, attrs: dict, *, existing: tuple | None = None):
        self.path = Path(path)
        self.layout = dict(layout)
        self.agent_keys = tuple(k for k in self.layout if k in AGENT_SERIES or k in ("agent_step", "t_agents"))
        self.scalar_keys = tuple(k for k in self.layout if k not in self.agent_keys)
        self._buffers = {k: [] for k in self.layout}
        self._row_bytes = sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
                              for shape, dtype in self.layout.values())
        if existing is None:
            self._create(descriptions, attrs)
            self.rows, self.agent_rows = 0, 0
        else:
            self.rows, self.agent_rows = existing
            self._truncate()

    def _create(self, descriptions: dict, attrs: dict) -> None:
        with atomic_path(self.path) as tmp:
            with _h5py().File(tmp, "w") as f:
                f.attrs["format"] = FORMAT
                f.attrs["format_version"] = FORMAT_VERSION
                for key, value in attrs.items():
                    f.attrs[key] = value
                for key, (shape, dtype) in self.layout.items():
                    stored = np.uint8 if dtype == np.bool_ else dtype
                    row_bytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(stored).itemsize
                    chunk = max(1, min(4096, (1 << 20) // max(1, row_bytes)))
                    ds = f.create_dataset(key, shape=(0, *shape), maxshape=(None, *shape), dtype=stored,
                                          chunks=(chunk, *shape))
                    ds.attrs["units"] = UNITS.get(key, "")
                    ds.attrs["description"] = descriptions.get(key, "")
                    if dtype == np.bool_:
                        ds.attrs["kltaichi_dtype"] = "bool"
                f.attrs["rows"] = 0
                f.attrs["agent_rows"] = 0

    def _truncate(self) -> None:
        """Cut every series back to the committed counts (rows written after the last checkpoint)."""
        with _open(self.path, "r+") as f:
            for key in self.layout:
                length = self.agent_rows if key in self.agent_keys else self.rows
                if key not in f or f[key].shape[0] < length:
                    raise RunFileError(f"{self.path}: {key} holds fewer rows than the checkpoint says were written "
                                       f"({f[key].shape[0] if key in f else 0} < {length}); the record is damaged")
                f[key].resize(length, axis=0)
            f.attrs["rows"] = self.rows
            f.attrs["agent_rows"] = self.agent_rows

    def append(self, row: dict, agent_row: bool) -> None:
        """Buffer one step: every scalar series, and the per-agent ones when ``agent_row``."""
        for key in self.scalar_keys:
            self._buffers[key].append(row[key])
        if agent_row:
            for key in self.agent_keys:
                self._buffers[key].append(np.array(row[key], copy=True))
        if self.pending * self._row_bytes >= BUFFER_BYTES:  # bounded memory whatever the checkpoint interval
            self.commit()

    @property
    def pending(self) -> int:
        return len(self._buffers[self.scalar_keys[0]]) if self.scalar_keys else 0

    def extend(self, arrays: dict) -> None:
        """Buffer whole series at once (a run kept in memory, being saved)."""
        for key in self.layout:
            self._buffers[key].extend(np.asarray(arrays[key]))

    def commit(self) -> tuple[int, int]:
        """Append the buffered rows to the file, flush and close it; return (rows, agent_rows) on disk."""
        if not self.scalar_keys or not any(self._buffers[k] for k in self.layout):
            return self.rows, self.agent_rows
        with _open(self.path, "r+") as f:
            for key, buf in self._buffers.items():
                if not buf:
                    continue
                shape, dtype = self.layout[key]
                block = np.asarray(buf, dtype=np.uint8 if dtype == np.bool_ else dtype).reshape(len(buf), *shape)
                ds = f[key]
                start = ds.shape[0]
                ds.resize(start + len(buf), axis=0)
                ds[start:] = block
            self.rows += len(self._buffers[self.scalar_keys[0]])
            self.agent_rows += len(self._buffers[self.agent_keys[0]]) if self.agent_keys else 0
            f.attrs["rows"] = self.rows
            f.attrs["agent_rows"] = self.agent_rows
            f.flush()
        for buf in self._buffers.values():
            buf.clear()
        return self.rows, self.agent_rows


def write_checkpoint(directory, state: dict) -> None:
    """Write ``checkpoint.npz`` atomically: ``positions`` (the state: [n, 2] positions, or [n, 3] with the
    headings of unicycle robots) and everything else as JSON. It is synced to disk before it replaces the
    previous one, so a crash leaves the old checkpoint or the new one, never a mixture."""
    _write_npz(Path(directory) / CHECKPOINT, state)


def begin_run(directory, state: dict, scenario_text: str) -> None:
    """Start a run in an empty ``directory``: its step-0 checkpoint (``state``, with ``scenario_text`` in it),
    then ``scenario.toml`` (``scenario_text``), each atomically and in that order.

    The order is the point: whenever a directory holds a run's scenario.toml it also holds a checkpoint to
    continue from, so a ``kill -9`` at any instant, even before the first step or before ``trajectory.h5``
    exists, leaves a run that ``kltaichi resume`` continues. A kill between the two files leaves the
    checkpoint alone; it carries the scenario's text so that resume can write the missing file.
    """
    d = Path(directory)
    _write_npz(d / CHECKPOINT, {**state, "scenario_toml": scenario_text})
    with atomic_path(d / SCENARIO) as tmp:
        Path(tmp).write_text(scenario_text, encoding="utf-8")


def _write_npz(path: Path, state: dict) -> None:
    meta = {k: v for k, v in state.items() if k != "positions"}
    buf = io.BytesIO()
    np.savez(buf, positions=np.asarray(state["positions"], dtype=np.float64),
             meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())


def read_checkpoint(directory) -> dict:
    """The state :func:`write_checkpoint` (or :func:`begin_run`) wrote, or a :class:`RunFileError` naming what is
    wrong."""
    path = Path(directory) / CHECKPOINT
    try:
        with np.load(path, allow_pickle=False) as z:
            positions = np.array(z["positions"])
            meta = json.loads(bytes(z["meta"]).decode())
    except FileNotFoundError:
        raise RunFileError(f"{path}: missing; there is no checkpoint to continue a run from") from None
    except Exception as exc:  # noqa: BLE001 - zip, JSON and key errors all mean a damaged file
        raise RunFileError(f"{path}: unreadable ({type(exc).__name__}: {_short(exc)}); the checkpoint is damaged, "
                           f"start the run again") from None
    needed = ("step", "rows", "agent_rows", "scenario_hash", "versions", "rng_state", "accumulators")
    missing = [k for k in needed if k not in meta]
    if missing:
        raise RunFileError(f"{path}: no {missing[0]!r} entry; the checkpoint is damaged, start the run again")
    if positions.ndim != 2 or positions.shape[1] not in (2, 3) or not np.all(np.isfinite(positions)):
        raise RunFileError(f"{path}: positions have shape {positions.shape} or are not finite; the checkpoint is "
                           f"damaged, start the run again")
    return {"positions": positions, **meta}


def _short(exc) -> str:
    return str(exc).splitlines()[0][:120] if str(exc) else "no detail"


# ---------------------------------------------------------------------------------------------- reading
class LazyArrays(Mapping):
    """The series of a ``trajectory.h5``, each read (and cached) on first access; the file is open only
    during a read, so a running writer is not blocked."""

    def __init__(self, path: Path, shapes: dict, rows: int, agent_rows: int):
        self.path, self._keys, self.rows, self.agent_rows = path, tuple(shapes), rows, agent_rows
        per_agent = AGENT_SERIES + ("agent_step", "t_agents")
        #: each series' shape as read (the committed rows), without reading it
        self.shapes = {k: ((agent_rows if k in per_agent else rows), *v[1:]) for k, v in shapes.items()}
        self._cache: dict = {}

    def __getitem__(self, key):
        if key not in self._keys:
            raise KeyError(key)
        if key not in self._cache:
            with _open(self.path, "r") as f:
                ds = f[key]
                length = self.agent_rows if key in AGENT_SERIES or key in ("agent_step", "t_agents") else self.rows
                value = ds[:length]
                if ds.attrs.get("kltaichi_dtype") == "bool":
                    value = value.astype(bool)
            self._cache[key] = value
        return self._cache[key]

    def row(self, key, index: int):
        """One row of a series, read without loading the rest (or from the cache)."""
        if key in self._cache:
            return self._cache[key][index]
        length = self.agent_rows if key in AGENT_SERIES or key in ("agent_step", "t_agents") else self.rows
        with _open(self.path, "r") as f:
            ds = f[key]
            value = ds[range(length)[index]]
            return value.astype(bool) if ds.attrs.get("kltaichi_dtype") == "bool" else value

    def __contains__(self, key):  # by name: Mapping's default would read the series
        return key in self._keys

    def __iter__(self):
        return iter(self._keys)

    def __len__(self):
        return len(self._keys)


def read_record(directory) -> Mapping:
    """The record of a run directory, validated: ``trajectory.h5`` (lazily) or a legacy ``trajectory.npz``."""
    d = Path(directory)
    if (d / RECORD).exists():
        return _read_h5(d / RECORD)
    if (d / LEGACY_RECORD).exists():
        return _read_npz(d / LEGACY_RECORD)
    raise RunFileError(f"{d}: no {RECORD} (or {LEGACY_RECORD}); not a run directory, make one with "
                       f"`kltaichi run SCENARIO --out {d}`")


def _read_h5(path: Path) -> Mapping:
    h5py = _h5py()
    try:
        f = _open(path, "r")
    except Exception as exc:  # noqa: BLE001 - h5py raises OSError for every kind of damage
        raise RunFileError(f"{path}: not a readable HDF5 file ({_short(exc)}); the record is damaged or truncated") \
            from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise RunFileError(f"{path}: unknown format {f.attrs.get('format')!r} (expected {FORMAT!r}); not a kltaichi "
                               f"record")
        version = int(f.attrs.get("format_version", -1))
        if version > FORMAT_VERSION:
            raise RunFileError(f"{path}: format version {version} is newer than this kltaichi reads "
                               f"({FORMAT_VERSION}); upgrade kltaichi")
        rows, agent_rows = int(f.attrs.get("rows", -1)), int(f.attrs.get("agent_rows", -1))
        shapes = {k: f[k].shape for k in f.keys() if isinstance(f[k], h5py.Dataset)}
        _check_shapes(path, shapes, rows, agent_rows)
    return LazyArrays(path, shapes, rows, agent_rows)


def _read_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, ...
        raise RunFileError(f"{path}: unreadable ({type(exc).__name__}: {_short(exc)}); the record is damaged or "
                           f"truncated") from None
    rows = len(arrays["t"]) if "t" in arrays else -1
    _check_shapes(path, {k: v.shape for k, v in arrays.items()}, rows, rows)
    return arrays


def _check_shapes(path: Path, shapes: dict, rows: int, agent_rows: int) -> None:
    """Every series the figures and renderer need is there, with consistent lengths and agent counts."""
    for key in ("t", "positions", "H", "D", "J", "mu_d", "Sigma_d", "mu_P", "Sigma_P"):
        if key not in shapes:
            raise RunFileError(f"{path}: no {key!r} series; the record is incomplete or not a kltaichi record")
    if rows < 1 or agent_rows < 1:
        raise RunFileError(f"{path}: holds no recorded step; the run stopped before its first checkpoint")
    pos = shapes["positions"]
    if len(pos) != 3 or pos[2] != 2 or pos[0] < agent_rows:
        raise RunFileError(f"{path}: positions has shape {pos}, expected ({agent_rows}, n, 2); the record is damaged")
    n = pos[1]
    expected = {"mu_d": (2,), "Sigma_d": (2, 2), "mu_P": (2,), "Sigma_P": (2, 2)}
    for key, shape in shapes.items():
        per_agent = key in AGENT_SERIES or key in ("agent_step", "t_agents")
        length = agent_rows if per_agent else rows
        if len(shape) == 0 or shape[0] < length:
            raise RunFileError(f"{path}: {key} has {shape[0] if shape else 0} rows, expected {length}; the record is "
                               f"damaged or truncated")
        if key in AGENT_SERIES and (len(shape) < 2 or shape[1] != n):
            raise RunFileError(f"{path}: {key} has shape {shape}, expected {n} agents; the record is damaged")
        if key in expected and tuple(shape[1:]) != expected[key]:
            raise RunFileError(f"{path}: {key} has shape {shape}, expected ({length}, "
                               f"{', '.join(map(str, expected[key]))}); the record is damaged")
