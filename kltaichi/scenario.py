"""Scenario files: TOML → validated, frozen dataclasses (and back, with every default filled in).

A scenario names the workspace and its grid, the agents, the target and its motion, the control law
and its weights, the time step and the output options. Every error names the field and the fix in
one line (:class:`ScenarioError`); nothing is written before a scenario has validated.
"""

from __future__ import annotations

import functools
import math
import tomllib
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .laws import LAWS
from .robots import FILTERS, MODELS
from .geometry import Corridor, PathSchedule
from .targets import (GaussianPose, ImageTarget, Keyframe, KeyframeSchedule, LinearSchedule, MixtureTarget, StaticTarget,
                      covariance)


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the field and the fix."""


#: Limits that keep a scenario within what one machine can run (and reject typos like 1e9 agents).
MAX_RESOLUTION = 16384
MAX_AGENTS = 1_000_000
MAX_STEPS = 10_000_000


@dataclass(frozen=True)
class Workspace:
    """The workspace Ω and its grid: ``resolution`` pixels along x, cell integrals by ``quadrature``
    ("subpixel": pixels cut by cell boundaries are clipped exactly, or "midpoint"; docs/model.md §2.1)."""

    extent: tuple[float, float, float, float] = (0.0, 150.0, 0.0, 150.0)
    resolution: int = 600
    quadrature: str = "subpixel"


@dataclass(frozen=True)
class Agents:
    """Explicit ``positions``, or ``count`` agents placed at random ("uniform" in ``region`` or
    "gaussian" with ``mean``/``cov``, clipped to the region) from ``seed``."""

    positions: tuple[tuple[float, float], ...] | None = None
    count: int | None = None
    placement: str = "uniform"
    region: tuple[float, float, float, float] | None = None
    mean: tuple[float, float] | None = None
    cov: tuple[tuple[float, float], tuple[float, float]] | None = None
    seed: int = 0

    def initial_positions(self, separation: float = 0.0, inset: float = 0.0, avoid=None) -> np.ndarray:
        """(n, 2) start positions, reproducible from the seed.

        For robots of a radius (docs/model.md §9) a random placement keeps every pair at least ``separation``
        apart and every robot ``inset`` inside the region: points that conflict are drawn again, in index
        order, from the same generator (the placement without a radius is unchanged). ``avoid``: a function
        points (m, 2) → bool (m,), True where a point may not start (inside an obstacle, docs/model.md §8);
        such points are drawn again the same way."""
        if self.positions is not None:
            return np.array(self.positions, dtype=float)
        rng = np.random.default_rng(self.seed)
        x0, x1, y0, y1 = self.region
        if inset > 0:
            x0, x1, y0, y1 = x0 + inset, x1 - inset, y0 + inset, y1 - inset
            if not (x0 < x1 and y0 < y1):
                raise ScenarioError(f"agents.region: {list(self.region)} is narrower than two robot radii; "
                                    f"enlarge it or lower robots.radius")

        def draw(count):
            if self.placement == "uniform":
                return np.column_stack([rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)])
            q = rng.multivariate_normal(self.mean, self.cov, size=count)
            return np.column_stack([np.clip(q[:, 0], x0, x1), np.clip(q[:, 1], y0, y1)])

        p = draw(self.count)
        if avoid is not None:
            for _ in range(2000):
                bad = np.flatnonzero(avoid(p))
                if not len(bad):
                    break
                p[bad] = draw(len(bad))
            else:
                raise ScenarioError(f"agents.region: {list(self.region)} is (nearly) covered by obstacles; move the "
                                    f"region or the obstacles")
        if separation <= 0:
            return p
        from .robots import neighbour_pairs

        for _ in range(2000):
            _, later = neighbour_pairs(p, separation)
            if not len(later):
                return p
            redo = np.unique(later)
            p[redo] = draw(len(redo))
            while avoid is not None and np.any(bad := avoid(p[redo])):
                p[redo[bad]] = draw(int(bad.sum()))
        raise ScenarioError(f"agents.count: {self.count} robots {separation:g} apart do not fit in agents.region "
                            f"{list(self.region)}; enlarge the region, or lower agents.count or robots.radius")


@dataclass(frozen=True)
class Geometry:
    """A corridor (walls at ±width/2 around a centre-line from ``start`` through ``pieces``), thesis 5.2.2.

    ``pieces``: dicts {"kind": "line", "to": [x, y]} or {"kind": "arc", "centre": [x, y], "to": [x, y]}.
    """

    width: float
    start: tuple[float, float]
    pieces: tuple
    kind: str = "corridor"
    walls_as_obstacles: bool = False
    wall_thickness: float | tuple[float, float] = 4.0

    def corridor(self) -> Corridor:
        return Corridor.from_points(self.start, self.pieces, self.width)


@dataclass(frozen=True)
class ImageFrame:
    """One frame of an image target: the density image ``file`` (PNG grey levels or .npy) at time ``t`` (s)."""

    t: float
    file: str


@dataclass(frozen=True)
class Target:
    """One Gaussian: ``kind = "static"`` (``start`` only), ``"linear"`` (``start`` → ``end`` over ``duration``),
    ``"path"`` (the ellipse slides along the geometry's centre-line, :class:`kltaichi.geometry.PathSchedule`) or
    ``"keyframes"`` (any number of ``[[target.keyframes]]``, :class:`kltaichi.targets.KeyframeSchedule`).
    Beyond one Gaussian (docs/model.md §8): ``"mixture"`` (``components``: (weight, Target) pairs, each a
    Gaussian with its own schedule, :class:`kltaichi.targets.MixtureTarget`) or ``"image"`` (``frames`` stretched
    over ``region``, :class:`kltaichi.targets.ImageTarget`)."""

    kind: str
    start: GaussianPose | None = None
    end: GaussianPose | None = None
    duration: float | None = None
    t0: float = 0.0
    semi_axes: tuple[float, float] | None = None
    confidence: float | None = None
    s_start: float | None = None
    s_end: float | None = None
    interpolation: str | None = None
    keyframes: tuple | None = None
    components: tuple | None = None
    region: tuple[float, float, float, float] | None = None
    frames: tuple | None = None

    def schedule(self, geometry: Geometry | None = None, extent=None):
        if self.kind == "mixture":
            return MixtureTarget(tuple(w for w, _ in self.components),
                                 tuple(c.schedule(geometry, extent) for _, c in self.components))
        if self.kind == "image":
            return _image_target(tuple((f.t, f.file) for f in self.frames), self.region, tuple(extent))
        if self.kind == "keyframes":
            return KeyframeSchedule(self.keyframes, self.interpolation, self.confidence)
        if self.kind == "static":
            return StaticTarget(np.array(self.start.mean, float),
                                covariance(self.start.sigma_x, self.start.sigma_y, self.start.rho))
        if self.kind == "path":
            return PathSchedule(geometry.corridor(), self.semi_axes, self.confidence, self.s_start, self.s_end,
                                self.t0, self.duration)
        return LinearSchedule(self.start, self.end, self.duration, self.t0)


@dataclass(frozen=True)
class Robots:
    """Robots, not points (docs/model.md §9): a ``radius`` (length; 0 = points), the ``model``
    ("single-integrator", or "unicycle" steered through the point ``lookahead`` ahead, with forward speed
    and turn rate limits ``v_max``, ``omega_max`` and start ``heading``, radians or "random"), and the
    standard deviation ``position_noise`` of the positions the law measures (length)."""

    radius: float = 0.0
    model: str = "single-integrator"
    lookahead: float | None = None
    v_max: float | None = None
    omega_max: float | None = None
    heading: float | str | tuple | None = None
    position_noise: float = 0.0

    @property
    def unicycle(self) -> bool:
        return self.model == "unicycle"


@dataclass(frozen=True)
class Safety:
    """The safety filter between the law and the integrator (docs/model.md §9, eq. 9.2): ``filter`` "none",
    "centralised" (one QP) or "decentralised" (a QP per robot); ``gamma`` (1/s, default 1/h with h the
    integration step) and the sensing ``range`` (length, default the least separation at which two robots
    can meet within a step)."""

    filter: str = "none"
    gamma: float | None = None
    range: float | None = None


@dataclass(frozen=True)
class Law:
    kind: str = "non-autonomous"
    alpha: float = 1.0
    beta: float = 0.0
    gain: float = 1.0
    u_max: float | None = None
    gradient_floor: float = 1e-12


@dataclass(frozen=True)
class Time:
    dt: float = 0.2
    t_end: float = 150.0
    substeps: int = 1

    @property
    def steps(self) -> int:
        return int(math.floor(self.t_end / self.dt + 1e-9))


@dataclass(frozen=True)
class Output:
    video: bool = True
    fps: int = 30
    every: int = 1
    figures: bool = True
    record_every: int = 1
    checkpoint_every: int | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Change one with :meth:`with_overrides` (validated like a file), not with
    ``dataclasses.replace``, which skips every check (``simulate`` validates again and refuses the result)."""

    name: str
    workspace: Workspace
    agents: Agents
    target: Target
    law: Law
    time: Time
    output: Output = field(default_factory=Output)
    description: str = ""
    geometry: Geometry | None = None
    robots: Robots | None = None
    safety: Safety | None = None
    obstacles: tuple | None = None

    @property
    def h(self) -> float:
        """The grid's pixel side, length units."""
        return (self.workspace.extent[1] - self.workspace.extent[0]) / self.workspace.resolution

    def free_space(self):
        """The scenario's obstacles (``[[obstacles]]``, and the corridor's walls when ``geometry.walls_as_obstacles``)
        as a :class:`kltaichi.obstacles.Obstacles`, or None (docs/model.md §8)."""
        return _free_space(self.obstacles or (), self.geometry if self.geometry is not None and
                           self.geometry.walls_as_obstacles else None, self.h)

    @property
    def robot_radius(self) -> float:
        return self.robots.radius if self.robots is not None else 0.0

    @property
    def safety_filter(self) -> str:
        return self.safety.filter if self.safety is not None else "none"

    def start_spacing(self) -> tuple[float, float]:
        """(separation, inset) a random placement keeps: robots 2r apart and r inside the region; with a safety
        filter its safety radius R instead of r (docs/model.md §9), and for unicycles ℓ more on each, so that
        the look-ahead points start outside each other's safety radius and R inside Ω."""
        r = self.robot_radius
        if r <= 0:
            return 0.0, 0.0
        from .robots import SAFETY_MARGIN, Fleet

        if self.safety_filter == "none":
            return 2.0 * r * (1.0 + 10 * SAFETY_MARGIN), r
        radius = Fleet(self).filter.radius
        ell = self.robots.lookahead if self.robots.unicycle else 0.0
        return 2.0 * (radius + ell) * (1.0 + 10 * SAFETY_MARGIN), (radius + ell) * (1.0 + 10 * SAFETY_MARGIN)

    def initial_positions(self) -> np.ndarray:
        """(n, 2) start positions (robot centres), reproducible from ``agents.seed``; a random placement
        draws again the agents that fall inside an obstacle."""
        free = self.free_space()
        return self.agents.initial_positions(*self.start_spacing(), avoid=None if free is None else free.contains)

    def initial_headings(self) -> np.ndarray | None:
        """(n,) start headings of unicycle robots, radians (None for single integrators)."""
        if self.robots is None or not self.robots.unicycle:
            return None
        n = len(self.agents.positions) if self.agents.positions is not None else self.agents.count
        if self.robots.heading == "random":
            return np.random.default_rng([self.agents.seed, 2]).uniform(-math.pi, math.pi, n)
        if isinstance(self.robots.heading, tuple):
            return np.array(self.robots.heading, dtype=float)
        return np.full(n, float(self.robots.heading))

    def schedule(self):
        """The target's schedule: ``.at(t)`` gives μ_d, Σ_d, μ̇_d, Σ̇_d."""
        return self.target.schedule(self.geometry, self.workspace.extent)

    def with_overrides(self, overrides: dict | None = None, *, resolution: int | None = None,
                       t_end: float | None = None, quadrature: str | None = None) -> "Scenario":
        """The scenario with values changed by dotted key (``{"law.gain": 2.0, "agents.count": 300}``) and/or
        a new grid resolution, end time or quadrature rule, validated again exactly like a file (a coarser
        grid can make the target narrower than a pixel, a shorter end time less than a step). This is the
        way to change a scenario: ``dataclasses.replace`` skips the validation."""
        d = scenario_to_dict(self)
        changes = dict(overrides or {})
        def shown(v):  # as the user typed it, with control characters escaped so the message stays one line
            text = v if isinstance(v, str) else _toml_value(v)
            return text if text.isprintable() else text.encode("unicode_escape").decode("ascii")

        used = [f"--set {shown(str(k))}={shown(v)}" for k, v in changes.items()]
        if resolution is not None:
            changes["workspace.resolution"] = resolution
            used.append(f"--resolution {resolution}")
        if t_end is not None:
            changes["time.t_end"] = t_end
            used.append(f"--t-end {t_end:g}")
        if quadrature is not None:
            changes["workspace.quadrature"] = quadrature
            used.append(f"--quadrature {quadrature}")
        try:
            return scenario_from_dict(apply_overrides(d, changes), name=self.name)
        except ScenarioError as exc:
            raise ScenarioError(f"with {' '.join(used)}: {exc}") from None


def apply_overrides(data: dict, overrides: dict) -> dict:
    """A copy of the scenario tree ``data`` with each dotted key of ``overrides`` set (sections created as
    needed); the result still has to pass :func:`scenario_from_dict`, which names any unknown key."""
    import copy

    out = copy.deepcopy(data)
    for key, value in overrides.items():
        parts = str(key).split(".")
        if not all(p.strip() for p in parts):
            raise ScenarioError(f"{key!r}: not a dotted scenario key such as law.gain")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ScenarioError(f"{'.'.join(parts[:i + 1])}: is a value, not a section, so {key} cannot be set")
            node = child
        if isinstance(node.get(parts[-1]), dict) and not isinstance(value, dict):
            raise ScenarioError(f"{key}: is a section ([{key}]); set one of its keys, such as {key}.<name>")
        node[parts[-1]] = value
    return out


def parse_assignment(text: str) -> tuple[str, object]:
    """``"law.gain=2"`` → ("law.gain", 2): the value read as a TOML value (number, boolean, list, quoted
    string), or as a bare string when it is not one (``law.kind=autonomous``)."""
    key, sep, raw = str(text).partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {text!r}: must look like KEY=VALUE, e.g. --set law.gain=2")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


# ---------------------------------------------------------------------------------------------- reading
#: What the validator reads: every key it has been asked for, with its kind, default and constraints, filled in
#: as scenarios are validated (docs/scenarios.md is generated from it, see kltaichi.scenario_docs).
SCHEMA: dict = {}


class _Table:
    """A TOML table with its dotted path, for one-line error messages; tracks which keys were read."""

    def __init__(self, data: dict, path: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: must be a table ([{path}] section), got {type(data).__name__}")
        self.data, self.path, self.used, self.asked = data, path, set(), set()

    def _name(self, key):
        return f"{self.path}.{key}" if self.path else key

    def _note(self, key, kind: str, default=None, **constraints):
        """Record this key in :data:`SCHEMA` (array indices written as [])."""
        import re

        path = re.sub(r"\[\d+\]", "[]", self._name(key))
        entry = SCHEMA.setdefault(path, {"kind": kind, "default": default, "required": False, **constraints})
        if constraints.get("required"):
            entry["required"] = True

    def has(self, key):
        return key in self.data

    def _misspelt(self, key):
        """An unread key of this table that looks like ``key`` (a misspelling), or None."""
        import difflib

        spare = [k for k in self.data if isinstance(k, str) and k not in self.used and k != key]
        close = difflib.get_close_matches(key, spare, n=1, cutoff=0.6)
        return close[0] if close else None

    def raw(self, key, default=None, required=False):
        self.asked.add(key)
        self._note(key, "value", default, required=required)
        if key not in self.data:
            if required:
                typo = self._misspelt(key)
                if typo is not None:  # name the misspelt key rather than the missing one
                    kind = "key" if self.path else ("section" if isinstance(self.data[typo], dict) else "key")
                    raise ScenarioError(f"{self._name(typo)}: unknown {kind}; did you mean {self._name(key)}?")
                where = f"to the [{self.path}] section" if self.path else f"as a [{key}] section"
                raise ScenarioError(f"{self._name(key)}: missing; add it {where}")
            return default
        self.used.add(key)
        return self.data[key]

    def number(self, key, default=None, required=False, positive=False, nonnegative=False, integer=False):
        self._note(key, "integer" if integer else "number", default, required=required,
                   constraint="> 0" if positive else ("≥ 0" if nonnegative else ""))
        v = self.raw(key, default, required)
        if v is None:
            return None
        name = self._name(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(f"{name}: must be a number, got {v!r}")
        if isinstance(v, int) and abs(v) > 1e300:
            raise ScenarioError(f"{name}: must be finite, got an integer of {len(str(abs(v)))} digits")
        if not math.isfinite(v):
            raise ScenarioError(f"{name}: must be finite, got {v}")
        if integer and int(v) != v:
            raise ScenarioError(f"{name}: must be an integer, got {v}")
        if positive and not v > 0:
            raise ScenarioError(f"{name}: must be > 0, got {v}")
        if nonnegative and not v >= 0:
            raise ScenarioError(f"{name}: must be ≥ 0, got {v}")
        return int(v) if integer else float(v)

    def vector(self, key, length, default=None, required=False):
        self._note(key, f"list of {length} numbers", list(default) if default is not None else None,
                   required=required)
        v = self.raw(key, default, required)
        if v is None:
            return None
        name = self._name(key)
        arr = _numbers(v, lambda shape: shape == (length,))
        if arr is None:
            raise ScenarioError(f"{name}: must be a list of {length} numbers, got {v!r}")
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"{name}: contains NaN or infinity ({v!r}); give finite numbers")
        return tuple(float(x) for x in arr)

    def choice(self, key, options, default=None, required=False):
        self._note(key, "one of " + ", ".join(f'"{o}"' for o in options), default, required=required)
        v = self.raw(key, default, required)
        if v not in options:
            raise ScenarioError(f"{self._name(key)}: must be one of {', '.join(map(repr, options))}, got {v!r}")
        return v

    def boolean(self, key, default):
        self._note(key, "true or false", default)
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise ScenarioError(f"{self._name(key)}: must be true or false, got {v!r}")
        return v

    def table(self, key, required=False):
        self._note(key, "section", None, required=required)
        v = self.raw(key, {} if not required else None, required)
        return _Table(v, self._name(key))

    def finish(self):
        import difflib

        extra = sorted(set(self.data) - self.used, key=str)
        if extra:
            where = f"[{self.path}]" if self.path else "the top level"
            close = difflib.get_close_matches(str(extra[0]), sorted(self.asked - self.used), n=1, cutoff=0.6)
            hint = (f"did you mean {self._name(close[0])}?" if close
                    else "check its spelling (docs/scenarios.md and the shipped scenarios/ files list the keys)")
            raise ScenarioError(f"{self._name(extra[0])}: unknown key in {where}; {hint}")


def _numbers(v, shape_ok) -> np.ndarray | None:
    """``v`` as a float array if it is a (nested) list of real numbers (not strings or booleans) whose
    shape passes ``shape_ok``; else None."""
    def flat(x):
        if isinstance(x, (list, tuple)):
            for item in x:
                yield from flat(item)
        else:
            yield x
    if not isinstance(v, (list, tuple)):
        return None
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat(v)):
        return None
    try:
        arr = np.array(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    return arr if shape_ok(arr.shape) else None


def _spd(name, cov):
    c = np.array(cov, float)
    if abs(c[0, 1] - c[1, 0]) > 1e-12 * max(1.0, np.abs(c).max()):
        raise ScenarioError(f"{name}: must be symmetric, got {c.tolist()}")
    if not (c[0, 0] > 0 and c[0, 0] * c[1, 1] - c[0, 1] ** 2 > 0):
        raise ScenarioError(f"{name}: must be symmetric positive definite (positive variances, |ρ| < 1), "
                            f"got {c.tolist()}")
    return c


def _matrix(t: _Table, key, required=False):
    t._note(key, "2×2 symmetric positive definite matrix", None, required=required)
    v = t.raw(key, None, required)
    if v is None:
        return None
    m = _numbers(v, lambda shape: shape == (2, 2))
    if m is None:
        raise ScenarioError(f"{t._name(key)}: must be a 2×2 matrix [[a, b], [b, c]], got {v!r}")
    if not np.all(np.isfinite(m)):
        raise ScenarioError(f"{t._name(key)}: contains NaN or infinity; give finite numbers")
    return _spd(t._name(key), m)


def _pose(t: _Table) -> GaussianPose:
    """A Gaussian given by mean + (cov | sigma_x, sigma_y, rho)."""
    mean = t.vector("mean", 2, required=True)
    if t.has("cov"):
        c = _matrix(t, "cov")
        sx, sy = math.sqrt(c[0, 0]), math.sqrt(c[1, 1])
        pose = GaussianPose(mean, sx, sy, float(c[0, 1] / (sx * sy)))
    else:
        sx = t.number("sigma_x", required=True, positive=True)
        sy = t.number("sigma_y", required=True, positive=True)
        rho = t.number("rho", 0.0)
        if not -1 < rho < 1:
            raise ScenarioError(f"{t._name('rho')}: the correlation must lie strictly between -1 and 1, got {rho}")
        pose = GaussianPose(mean, sx, sy, rho)
    t.finish()
    return pose


#: Below this share of the target's mass inside Ω (at some scheduled time) a scenario is refused; below the
#: second one it is warned about.
TARGET_MASS_REFUSE, TARGET_MASS_WARN = 0.5, 0.9


@functools.cache
def _gauss_legendre(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [−1, 1], computed once (an eigenvalue problem: ~2 ms each)."""
    return np.polynomial.legendre.leggauss(nodes)


def _gaussian_mass_in_box(mean, cov, extent, nodes: int = 96) -> float:
    """∫_Ω φ_d: the x-marginal times the conditional y-probability, by Gauss–Legendre in x (to ~1e-10)."""
    x0, x1, y0, y1 = extent
    mx, my = mean
    sxx, sxy, syy = cov[0][0], cov[0][1], cov[1][1]
    sx = math.sqrt(sxx)
    lo, hi = max(x0, mx - 12 * sx), min(x1, mx + 12 * sx)
    if hi <= lo:
        return 0.0
    u, w = _gauss_legendre(nodes)
    x = 0.5 * (hi - lo) * u + 0.5 * (hi + lo)
    px = np.exp(-0.5 * (x - mx) ** 2 / sxx) / math.sqrt(2 * math.pi * sxx)
    m = my + sxy / sxx * (x - mx)
    s = math.sqrt(max(syy - sxy * sxy / sxx, 1e-300))
    erf = np.vectorize(math.erf)
    py = 0.5 * (erf((y1 - m) / (s * math.sqrt(2))) - erf((y0 - m) / (s * math.sqrt(2))))
    return float(0.5 * (hi - lo) * np.sum(w * px * py))


def _check_target_in_workspace(target, geometry, workspace) -> None:
    class _S:  # the two fields target_mass_in_workspace reads
        pass

    probe = _S()
    probe.target, probe.geometry, probe.workspace = target, geometry, workspace
    mass, t = target_mass_in_workspace(probe)
    if mass < TARGET_MASS_REFUSE:
        where = "target.start" if target.kind == "static" else "target"
        raise ScenarioError(f"{where}: only {100 * mass:.1f}% of the target's mass lies inside the workspace "
                            f"{list(workspace.extent)} at t = {t:g} s; move its mean inside or enlarge "
                            f"workspace.extent")


def target_mass_in_workspace(s) -> tuple[float, float]:
    """(least share of the target's mass inside Ω over its schedule, the time it occurs)."""
    target = s.target
    schedule = target.schedule(s.geometry, s.workspace.extent)
    times = _schedule_times(target)
    worst = (2.0, 0.0)
    if target.kind == "image":  # normalised to mass 1 over Ω
        return 1.0, 0.0
    for t in times:
        if target.kind == "mixture":
            mass = sum(w * _gaussian_mass_in_box(c.mean, c.cov, s.workspace.extent)
                       for w, c in zip(schedule.weights, schedule.states(float(t))))
        else:
            state = schedule.at(float(t))
            mass = _gaussian_mass_in_box(state.mean, state.cov, s.workspace.extent)
        worst = min(worst, (mass, float(t)))
    return worst


_FREE_SPACE: dict = {}


def _free_space(shapes: tuple, geometry, h: float):
    """Obstacles of a scenario, built once per process for the same shapes (see :meth:`Scenario.free_space`)."""
    from .obstacles import Obstacles

    key = (repr(shapes), repr(geometry), h)
    if key not in _FREE_SPACE:
        if len(_FREE_SPACE) > 16:
            _FREE_SPACE.clear()
        if geometry is not None:
            _FREE_SPACE[key] = Obstacles.corridor_walls(geometry.corridor(), geometry.wall_thickness, h, extra=shapes)
        else:
            _FREE_SPACE[key] = Obstacles(shapes, h) if shapes else None
    return _FREE_SPACE[key]


def _obstacles(top: "_Table", extent, h: float) -> tuple | None:
    """``[[obstacles]]``: each a ``polygon = [[x, y], ...]`` or a ``disc = {centre = [x, y], radius = r}``."""
    from .obstacles import disc, polygon

    if not top.has("obstacles"):
        return None
    raw = top.raw("obstacles")
    if not isinstance(raw, list) or not all(isinstance(o, dict) for o in raw):
        raise ScenarioError("obstacles: give one [[obstacles]] table per obstacle, with polygon = [[x, y], ...] or "
                            "disc = {centre = [x, y], radius = r}")
    shapes = []
    x0, x1, y0, y1 = extent
    far = 1e6 * max(x1 - x0, y1 - y0) + max(map(abs, extent))  # beyond this a coordinate is a typo

    def near(values, what):
        if not np.all(np.abs(np.asarray(values, float)) <= far):
            raise ScenarioError(f"obstacles[{k}].{what}: lies absurdly far from the workspace {list(extent)}; check "
                                f"the coordinates")

    for k, data in enumerate(raw):
        ot = _Table(data, f"obstacles[{k}]")
        if ot.has("polygon") == ot.has("disc"):
            raise ScenarioError(f"obstacles[{k}]: give either polygon = [[x, y], ...] or disc = {{centre = [x, y], "
                                f"radius = r}}")
        if ot.has("polygon"):
            v = _numbers(ot.raw("polygon"), lambda shape: len(shape) == 2 and shape[1] == 2 and shape[0] >= 3)
            if v is None or not np.all(np.isfinite(v)):
                raise ScenarioError(f"obstacles[{k}].polygon: must be a list of at least 3 finite [x, y] vertices")
            near(v, "polygon")
            shapes.append(polygon(v.tolist()))
        else:
            dt = ot.table("disc", required=True)
            centre = dt.vector("centre", 2, required=True)
            radius = dt.number("radius", required=True, positive=True)
            dt.finish()
            near(list(centre) + [radius], "disc")
            shapes.append(disc(centre, radius))
        ot.finish()
    return tuple(shapes)


#: The coarse grid's blocked points per free space (built once per process per shapes, see :func:`_free_space`):
#: every validation of a scenario with the same obstacles (a sweep's members, --set overrides) reuses them.
_BLOCKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _blocked(free, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Which of the points (X, Y) lie inside ``free``'s obstacles (``free.contains``), memoised per free space and
    grid."""
    key = (X.shape, X[0, 0], X[0, -1], Y[0, 0], Y[-1, 0])
    cache = _BLOCKED.setdefault(free, {})
    if key not in cache:
        cache[key] = free.contains(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    return cache[key]


def _check_obstacles(scenario: "Scenario") -> None:
    """Obstacles must be valid shapes, leave the agents' start points free and leave some of the target free."""
    try:
        free = scenario.free_space()
    except ValueError as exc:
        raise ScenarioError(str(exc).splitlines()[0]) from None
    if free is None:
        return
    if scenario.agents.positions is not None:
        inside = free.contains(np.array(scenario.agents.positions, float))
        if inside.any():
            i = int(np.argmax(inside))
            raise ScenarioError(f"agents.positions[{i}]: {list(scenario.agents.positions[i])} lies inside an obstacle; "
                                f"move it into free space")
    # the target's mass in Ω_free, on a coarse midpoint grid, at the times the checks sample
    x0, x1, y0, y1 = scenario.workspace.extent
    m = 200
    xs = x0 + (np.arange(m) + 0.5) * (x1 - x0) / m
    ys = y0 + (np.arange(m) + 0.5) * (y1 - y0) / m
    X, Y = np.meshgrid(xs, ys)
    blocked = _blocked(free, X, Y)
    schedule = scenario.schedule()
    from .targets import gaussian_and_rate

    for t in _schedule_times(scenario.target)[::8]:
        if hasattr(schedule, "evaluate"):
            phi = schedule.evaluate(X, Y, float(t))[0]
        else:
            phi = gaussian_and_rate(schedule.at(float(t)), X, Y)[0]
        total = phi.sum()
        if total > 0 and phi[~blocked].sum() < 1e-3 * total:
            raise ScenarioError(f"obstacles: they cover the whole target at t = {t:g} s (under 0.1% of its mass is in "
                                f"free space); move the obstacles or the target")


#: Most components of a mixture target (the engine has no fixed limit; this keeps a typo from costing minutes).
MAX_COMPONENTS = 64


def load_density_image(path) -> np.ndarray:
    """A density image as a float array, row 0 at the bottom (ymin): a .npy array as stored (row 0 = ymin), or a
    PNG/JPEG's grey levels (the mean of its colour channels, alpha ignored), flipped so that the picture's
    top is at ymax (docs/model.md §8)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        data = np.load(path, allow_pickle=False)
        if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
            raise ValueError(f"its values are of type {data.dtype}, not real numbers")
        return np.asarray(data, dtype=float)
    import imageio.v3 as iio

    data = np.asarray(iio.imread(path), dtype=float)
    if data.ndim == 3:
        data = data[..., :3].mean(axis=2) if data.shape[2] >= 3 else data[..., 0]
    return data[::-1].copy()


@functools.lru_cache(maxsize=8)
def _image_target(frames, region, extent) -> ImageTarget:
    """The image target of resolved frames ((t, absolute path), ...), loaded once per process."""
    return ImageTarget([load_density_image(f) for _, f in frames], region, extent, times=[t for t, _ in frames])


def _image_file(t: "_Table", key: str, base: Path | None) -> str:
    """An image file named in the scenario, resolved against the scenario file's folder, checked readable."""
    raw = t.raw(key, required=True)
    if not isinstance(raw, str) or not raw:
        raise ScenarioError(f"{t._name(key)}: must be a file name in quotes, e.g. \"density.png\"")
    path = Path(raw)
    if not path.is_absolute() and base is not None:
        path = base / path
    if path.suffix.lower() not in (".png", ".npy", ".jpg", ".jpeg"):
        raise ScenarioError(f"{t._name(key)}: {raw!r} is not a .png, .jpg or .npy file")
    if not path.is_file():
        raise ScenarioError(f"{t._name(key)}: {str(path)!r} does not exist; give the path relative to the scenario file")
    try:
        data = load_density_image(path)
    except (OSError, ValueError, TypeError) as exc:
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ScenarioError(f"{t._name(key)}: {str(path)!r} cannot be read as an image ({why})") from None
    if data.ndim != 2 or min(data.shape) < 2:
        raise ScenarioError(f"{t._name(key)}: {str(path)!r} must hold a 2-D image of at least 2×2, got shape {data.shape}")
    if not np.all(np.isfinite(data)) or data.min() < 0:
        raise ScenarioError(f"{t._name(key)}: {str(path)!r} has negative or non-finite values; a density is ≥ 0")
    return str(path.resolve())


def _image_target_table(tg: "_Table", extent, base: Path | None, resolution: int) -> Target:
    """``kind = "image"``: ``region`` and ``file``, or ``[[target.frames]]`` with ``t`` and ``file`` each."""
    region = tg.vector("region", 4, tuple(extent))
    if not (region[1] > region[0] and region[3] > region[2]):
        raise ScenarioError(f"target.region: must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax, "
                            f"got {list(region)}")
    if not (region[0] < extent[1] and region[1] > extent[0] and region[2] < extent[3] and region[3] > extent[2]):
        raise ScenarioError(f"target.region: {list(region)} does not overlap the workspace {list(extent)}; move it inside")
    if tg.has("frames") == tg.has("file"):
        raise ScenarioError("target.file: give either file (one image) or [[target.frames]] (images at times t), "
                            "not both or neither")
    if tg.has("file"):
        frames = (ImageFrame(0.0, _image_file(tg, "file", base)),)
    else:
        raw = tg.raw("frames")
        if not isinstance(raw, list) or len(raw) < 2 or not all(isinstance(f, dict) for f in raw):
            raise ScenarioError("target.frames: give at least two [[target.frames]] tables, each with t and file")
        frames = []
        for i, data in enumerate(raw):
            ft = _Table(data, f"target.frames[{i}]")
            t = ft.number("t", required=True, nonnegative=True)
            if frames and not t > frames[-1].t:
                raise ScenarioError(f"target.frames[{i}].t: {t} s does not come after the previous frame's "
                                    f"{frames[-1].t} s; list frames in increasing time")
            frames.append(ImageFrame(t, _image_file(ft, "file", base)))
            ft.finish()
        frames = tuple(frames)
    shapes = {load_density_image(f.file).shape for f in frames}
    if len(shapes) > 1:
        raise ScenarioError(f"target.frames: every frame must have the same shape, got {sorted(shapes)}")
    target = Target("image", t0=None, region=region, frames=frames)
    try:
        image = target.schedule(None, extent)
    except ValueError as exc:
        raise ScenarioError(f"target.file: {str(exc).splitlines()[0]}") from None
    h = (extent[1] - extent[0]) / resolution
    texel = min(image.texel)
    if texel < 0.5 * h:
        need = math.ceil(2 * (extent[1] - extent[0]) / texel)
        raise ScenarioError(f"target.region: the image's texels ({texel:.3g} wide) are smaller than half a pixel "
                            f"(h = {h:.3g}); use a coarser image, a larger region, or workspace.resolution ≥ {need}")
    return target


def _gaussian_target(tg: "_Table", geometry) -> Target:
    """One Gaussian target table: kind static, linear, path or keyframes with that kind's keys."""
    kind = tg.choice("kind", ("static", "linear", "path", "keyframes"), required=True)
    if kind == "keyframes":
        return _keyframes_target(tg)
    if kind == "static":
        return Target("static", _pose(tg.table("start", required=True)))
    if kind == "linear":
        return Target("linear", _pose(tg.table("start", required=True)), _pose(tg.table("end", required=True)),
                      tg.number("duration", required=True, positive=True), tg.number("t0", 0.0))
    if geometry is None:
        raise ScenarioError(f"{tg._name('kind')}: \"path\" slides along a corridor; add a [geometry] section")
    semi = tg.vector("semi_axes", 2, required=True)
    if not (semi[0] > 0 and semi[1] > 0):
        raise ScenarioError(f"{tg._name('semi_axes')}: must be two positive lengths [along, across], got {list(semi)}")
    confidence = tg.number("confidence", 0.95)
    if not 0 < confidence < 1:
        raise ScenarioError(f"{tg._name('confidence')}: must lie strictly between 0 and 1, got {confidence}")
    target = Target("path", duration=tg.number("duration", required=True, positive=True),
                    t0=tg.number("t0", 0.0), semi_axes=semi, confidence=confidence,
                    s_start=tg.number("s_start", required=True), s_end=tg.number("s_end", required=True))
    problem = _path_problem(target, geometry)
    if problem is not None:
        raise ScenarioError(f"{tg._name('semi_axes')}: {problem}")
    return target


#: What :meth:`kltaichi.geometry.PathSchedule.check_inside` said of a path target in a corridor (None: inside),
#: by the two's repr: each validation of the same target and corridor (sweeps, overrides) asks once per process.
_PATH_PROBLEMS: dict = {}


def _path_problem(target: "Target", geometry) -> str | None:
    key = repr((target, geometry))
    if key not in _PATH_PROBLEMS:
        if len(_PATH_PROBLEMS) > 64:
            _PATH_PROBLEMS.clear()
        try:
            target.schedule(geometry).check_inside()
            _PATH_PROBLEMS[key] = None
        except ValueError as exc:
            _PATH_PROBLEMS[key] = str(exc)
    return _PATH_PROBLEMS[key]


def _mixture_target(tg: "_Table", geometry) -> Target:
    """``kind = "mixture"``: ``[[target.components]]``, each a weight and one Gaussian's schedule."""
    raw = tg.raw("components", required=True)
    if not isinstance(raw, list) or not raw or not all(isinstance(c, dict) for c in raw):
        raise ScenarioError("target.components: give one [[target.components]] table per Gaussian, each with weight "
                            "and kind (static, linear, path or keyframes) and that kind's keys")
    if len(raw) > MAX_COMPONENTS:
        raise ScenarioError(f"target.components: at most {MAX_COMPONENTS} components, got {len(raw)}")
    components = []
    for i, data in enumerate(raw):
        ct = _Table(data, f"target.components[{i}]")
        weight = ct.number("weight", required=True, positive=True)
        components.append((weight, _gaussian_target(ct, geometry)))
        ct.finish()
    return Target("mixture", t0=None, components=tuple(components))


def _keyframes_target(tg: "_Table") -> Target:
    """``kind = "keyframes"``: ``interpolation``, ``confidence`` and the ``[[target.keyframes]]`` list."""
    interpolation = tg.choice("interpolation", ("linear", "smoothstep"), "linear")
    confidence = tg.number("confidence", 0.95)
    if not 0 < confidence < 1:
        raise ScenarioError(f"target.confidence: must lie strictly between 0 and 1, got {confidence}")
    raw = tg.raw("keyframes", required=True)
    if not isinstance(raw, list) or len(raw) < 2 or not all(isinstance(k, dict) for k in raw):
        raise ScenarioError("target.keyframes: give at least two [[target.keyframes]] tables (t, mean, and sigmas "
                            "and rho, or semi_axes and angle)")
    frames = []
    for i, data in enumerate(raw):
        k = _Table(data, f"target.keyframes[{i}]")
        t = k.number("t", required=True, nonnegative=True)
        mean = k.vector("mean", 2, required=True)
        if k.has("semi_axes"):
            if k.has("sigma_x") or k.has("sigma_y") or k.has("rho"):
                raise ScenarioError(f"target.keyframes[{i}]: give either semi_axes and angle or sigma_x, sigma_y and "
                                    f"rho, not both")
            semi = k.vector("semi_axes", 2, required=True)
            if not (semi[0] > 0 and semi[1] > 0):
                raise ScenarioError(f"target.keyframes[{i}].semi_axes: must be two positive lengths, got {list(semi)}")
            frame = Keyframe(t, mean, semi_axes=semi, angle=k.number("angle", 0.0))
        else:
            sx = k.number("sigma_x", required=True, positive=True)
            sy = k.number("sigma_y", required=True, positive=True)
            rho = k.number("rho", 0.0)
            if not -1 < rho < 1:
                raise ScenarioError(f"target.keyframes[{i}].rho: the correlation must lie strictly between -1 and 1, "
                                    f"got {rho}")
            frame = Keyframe(t, mean, sigma_x=sx, sigma_y=sy, rho=rho)
        k.finish()
        if frames and not t > frames[-1].t:
            raise ScenarioError(f"target.keyframes[{i}].t: {t} s does not come after the previous key frame's "
                                f"{frames[-1].t} s; list key frames in increasing time")
        frames.append(frame)
    return Target("keyframes", t0=None, interpolation=interpolation, confidence=confidence, keyframes=tuple(frames))


def _schedule_times(target) -> np.ndarray:
    """Times at which the checks sample a schedule: its span, finely, and every key frame."""
    if target.kind == "static":
        return np.array([0.0])
    if target.kind == "mixture":
        return functools.reduce(np.union1d, [_schedule_times(c) for _, c in target.components])
    if target.kind == "image":
        times = [f.t for f in target.frames]
        return np.union1d(np.linspace(times[0], times[-1], 65), times)
    if target.kind == "keyframes":
        times = [k.t for k in target.keyframes]
        return np.union1d(np.linspace(times[0], times[-1], 65), times)
    return np.linspace(target.t0, target.t0 + target.duration, 65)


def _check_target_resolution(target, geometry, workspace) -> None:
    """Σ_d must stay finite and SPD along the schedule, with its smallest standard deviation at least one
    pixel: a target narrower than a pixel has meaningless midpoint integrals."""
    if target.kind == "image":
        return
    if target.kind == "mixture":
        for i, (_, c) in enumerate(target.components):
            try:
                _check_target_resolution(c, geometry, workspace)
            except ScenarioError as exc:
                raise ScenarioError(f"target.components[{i}]: {str(exc).split(': ', 1)[1]}") from None
        return
    h = (workspace.extent[1] - workspace.extent[0]) / workspace.resolution
    schedule = target.schedule(geometry, workspace.extent)
    times = _schedule_times(target)
    where = {"static": "target.start", "linear": "target", "path": "target.semi_axes",
             "keyframes": "target.keyframes"}[target.kind]
    for t in times:
        with np.errstate(over="ignore", invalid="ignore"):
            cov = schedule.at(float(t)).cov
        if not np.all(np.isfinite(cov)):
            raise ScenarioError(f"{where}: the target's covariance overflows at t = {t:g} s; give realistic "
                                f"standard deviations")
        eig = np.linalg.eigvalsh(cov)
        if not eig[0] > 0:
            raise ScenarioError(f"{where}: the target's covariance is not positive definite at t = {t:g} s")
        if math.sqrt(eig[0]) < h:
            need = math.ceil((workspace.extent[1] - workspace.extent[0]) / math.sqrt(eig[0]))
            raise ScenarioError(f"{where}: the target's smallest standard deviation {math.sqrt(eig[0]):.3g} at "
                                f"t = {t:g} s is below the pixel side h = {h:.3g}; widen the target or set "
                                f"workspace.resolution ≥ {need}")


def scenario_warnings(s: "Scenario") -> list[str]:
    """Choices that run but go against docs/model.md §5; the CLI prints them as warnings."""
    out = []
    p = s.agents.initial_positions()
    if len(p) > 1:
        order = np.lexsort((p[:, 1], p[:, 0]))
        same = np.flatnonzero(np.all(p[order[1:]] == p[order[:-1]], axis=1))
        if len(same):
            a, b = sorted((int(order[same[0]]), int(order[same[0] + 1])))
            out.append(f"agents: agents {a} and {b} start at the same point {p[a].tolist()} ({len(same)} such "
                       f"pair{'s' if len(same) > 1 else ''}); coincident agents share one cell until they part")
    mass = target_mass_in_workspace(s)
    if mass[0] < TARGET_MASS_WARN:
        out.append(f"target: only {100 * mass[0]:.0f}% of the target's mass lies in the workspace at t = {mass[1]:g} s; "
                   f"the agents will crowd its edge")
    if s.law.kind == "autonomous" and getattr(s.schedule(), "moving", True):
        out.append("law.kind: the autonomous law (4.28) is derived for static targets; with a moving target "
                   "J may increase (use \"non-autonomous\")")
    if s.safety_filter != "none":
        from .robots import Fleet, SafetyFilter

        f = Fleet(s).filter
        least = SafetyFilter.minimum_reach(f.radius, f.h, f.limits)
        if s.safety.range is not None and s.safety.range < least:
            out.append(f"safety.range: {s.safety.range:g} is shorter than {least:.4g}, the separation at which two "
                       f"robots can meet within one step; pairs beyond the range can collide unfiltered")
        if s.robots.position_noise > 0:
            out.append("robots.position_noise: the filter sees the measured positions (its radius grows by 3σ); "
                       "collisions are counted on the true ones and can still occur")
    if s.robot_radius > 0 and s.agents.positions is not None:
        from .robots import boundary_violations

        if boundary_violations(np.array(s.agents.positions), s.robot_radius, s.workspace.extent):
            out.append(f"agents.positions: some robots of radius {s.robot_radius:g} start partly outside the "
                       f"workspace; they count as boundary violations until they move in")
    if s.law.kind == "non-autonomous" and s.law.beta == 0 and s.law.u_max is None:
        out.append("law.u_max: coverage-only non-autonomous control commands speeds ~1/m_i for agents far from "
                   "the target and can diverge with explicit Euler (docs/model.md §5); set a speed limit")
    return out


def _inside(extent, p):
    x0, x1, y0, y1 = extent
    return (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)


def scenario_from_dict(data: dict, name: str = "scenario", base: Path | None = None) -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario` (raises :class:`ScenarioError`). ``base``: the
    folder that relative file names (an image target's) are read from, the scenario file's."""
    top = _Table(data, "")
    name = top.raw("name", name)
    description = top.raw("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise ScenarioError(f"{key}: must be a string in quotes, got {value!r}")

    ws = top.table("workspace")
    extent = ws.vector("extent", 4, (0.0, 150.0, 0.0, 150.0))
    if not (extent[1] > extent[0] and extent[3] > extent[2]):
        raise ScenarioError(f"workspace.extent: must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax, "
                            f"got {list(extent)}")
    workspace = Workspace(extent, ws.number("resolution", 600, integer=True, positive=True),
                          ws.choice("quadrature", ("subpixel", "midpoint"), "subpixel"))
    if not 2 <= workspace.resolution <= MAX_RESOLUTION:
        raise ScenarioError(f"workspace.resolution: must be an integer from 2 to {MAX_RESOLUTION}, "
                            f"got {workspace.resolution}")
    ws.finish()

    ag = top.table("agents", required=True)
    if ag.has("positions") and ag.has("count"):
        raise ScenarioError("agents.count: give either agents.positions (explicit start points) or agents.count "
                            "(random placement), not both")
    if ag.has("positions"):
        raw = ag.raw("positions")
        pos = _numbers(raw, lambda shape: len(shape) == 2 and shape[1] == 2 and shape[0] >= 1)
        if pos is None:
            raise ScenarioError("agents.positions: must be a list of [x, y] pairs, e.g. [[33, 17], [45, 35]]")
        if not np.all(np.isfinite(pos)):
            bad = int(np.argwhere(~np.isfinite(pos))[0, 0])
            raise ScenarioError(f"agents.positions[{bad}]: contains NaN or infinity; give finite coordinates")
        outside = ~_inside(extent, pos)
        if outside.any():
            i = int(np.argmax(outside))
            raise ScenarioError(f"agents.positions[{i}]: {pos[i].tolist()} lies outside the workspace "
                                f"{list(extent)}; move it inside or enlarge workspace.extent")
        agents = Agents(positions=tuple(map(tuple, pos.tolist())))
    else:
        count = ag.number("count", required=True, integer=True, positive=True)
        if count > MAX_AGENTS:
            raise ScenarioError(f"agents.count: at most {MAX_AGENTS} agents, got {count}")
        placement = ag.choice("placement", ("uniform", "gaussian"), "uniform")
        region = ag.vector("region", 4, extent)
        if not (extent[0] <= region[0] < region[1] <= extent[1] and extent[2] <= region[2] < region[3] <= extent[3]):
            raise ScenarioError(f"agents.region: {list(region)} must be [xmin, xmax, ymin, ymax] inside the "
                                f"workspace {list(extent)}")
        mean = cov = None
        if placement == "gaussian":
            mean = ag.vector("mean", 2, required=True)
            cov = tuple(map(tuple, _matrix(ag, "cov", required=True).tolist()))
        agents = Agents(count=count, placement=placement, region=region, mean=mean, cov=cov,
                        seed=ag.number("seed", 0, integer=True, nonnegative=True))
    ag.finish()
    n = len(agents.initial_positions())

    geometry = None
    if top.has("geometry"):
        gm = top.table("geometry")
        gm.choice("kind", ("corridor",), "corridor")
        width = gm.number("width", required=True, positive=True)
        start = gm.vector("start", 2, required=True)
        raw_pieces = gm.raw("pieces", required=True)
        if not isinstance(raw_pieces, list) or not raw_pieces:
            raise ScenarioError("geometry.pieces: must be a list of pieces, e.g. "
                                "[{kind = \"line\", to = [40, 90]}, {kind = \"arc\", centre = [80, 90], to = [80, 130]}]")
        pieces = []
        for k, piece in enumerate(raw_pieces):
            pt = _Table(piece, f"geometry.pieces[{k}]")
            spec = {"kind": pt.choice("kind", ("line", "arc"), required=True), "to": list(pt.vector("to", 2, required=True))}
            if spec["kind"] == "arc":
                spec["centre"] = list(pt.vector("centre", 2, required=True))
            pt.finish()
            pieces.append(spec)
        walls_as_obstacles = gm.boolean("walls_as_obstacles", False)
        thick = gm.raw("wall_thickness", 4.0)
        if isinstance(thick, (int, float)) and not isinstance(thick, bool):
            thick = float(thick)
        elif (isinstance(thick, list) and len(thick) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in thick)):
            thick = (float(thick[0]), float(thick[1]))
        else:
            thick = None
        if thick is None or not all(v > 0 and math.isfinite(v) for v in np.atleast_1d(thick)):
            raise ScenarioError("geometry.wall_thickness: must be a positive length or [left, right] lengths")
        wall_thickness = thick
        gm.finish()
        geometry = Geometry(width=width, start=start, pieces=tuple(pieces), walls_as_obstacles=walls_as_obstacles,
                            wall_thickness=wall_thickness)
        try:
            geometry.corridor()
        except (ValueError, ArithmeticError) as exc:
            raise ScenarioError(f"geometry.pieces: {exc}") from None

    tg = top.table("target", required=True)
    kind = tg.choice("kind", ("static", "linear", "path", "keyframes", "mixture", "image"), required=True)
    if kind == "mixture":
        target = _mixture_target(tg, geometry)
    elif kind == "image":
        target = _image_target_table(tg, extent, base, workspace.resolution)
    else:
        target = _gaussian_target(tg, geometry)
    tg.finish()

    lw = top.table("law", required=True)
    law = Law(kind=lw.choice("kind", LAWS, required=True),
              alpha=lw.number("alpha", required=True, nonnegative=True),
              beta=lw.number("beta", required=True, nonnegative=True),
              gain=lw.number("gain", required=True, positive=True),
              u_max=lw.number("u_max", None, positive=True),
              gradient_floor=lw.number("gradient_floor", 1e-12, positive=True))
    lw.finish()
    if law.alpha == 0 and law.beta == 0:
        raise ScenarioError("law.alpha: alpha and beta are both 0, so J = 0 and nothing moves; make one positive")
    if n < 2:
        raise ScenarioError(f"agents: at least 2 agents are needed (the agents' covariance uses n − 1), got {n}; "
                            f"add agents")
    if law.beta > 0 and n < 3:
        raise ScenarioError(f"agents: the KL term (law.beta > 0) needs at least 3 agents for an SPD covariance, "
                            f"got {n}; add agents or set law.beta = 0")

    tm = top.table("time", required=True)
    time = Time(dt=tm.number("dt", required=True, positive=True), t_end=tm.number("t_end", required=True, positive=True),
                substeps=tm.number("substeps", 1, integer=True, positive=True))
    if time.substeps > 1000:
        raise ScenarioError(f"time.substeps: at most 1000 Euler sub-steps per step, got {time.substeps}; lower time.dt "
                            f"instead")
    tm.finish()
    if time.t_end < time.dt * (1 - 1e-9):
        raise ScenarioError(f"time.t_end: {time.t_end} is shorter than one step time.dt = {time.dt}; "
                            f"make t_end ≥ dt")
    if time.t_end / time.dt > MAX_STEPS:
        raise ScenarioError(f"time.dt: {time.dt} gives {time.t_end / time.dt:.3g} steps to t_end = {time.t_end}; "
                            f"at most {MAX_STEPS:g}: raise dt or lower t_end")
    _check_target_resolution(target, geometry, workspace)
    _check_target_in_workspace(target, geometry, workspace)
    robots, safety = _robots_and_safety(top, law, time, agents, extent)

    out = top.table("output")
    output = Output(video=out.boolean("video", True), fps=out.number("fps", 30, integer=True, positive=True),
                    every=out.number("every", 1, integer=True, positive=True),
                    figures=out.boolean("figures", True),
                    record_every=out.number("record_every", 1, integer=True, positive=True),
                    checkpoint_every=out.number("checkpoint_every", None, integer=True, positive=True))
    out.finish()
    h = (extent[1] - extent[0]) / workspace.resolution
    obstacles = _obstacles(top, extent, h)
    top.finish()
    scenario = Scenario(name=name, workspace=workspace, agents=agents, target=target, law=law, time=time,
                        output=output, description=description, geometry=geometry, robots=robots, safety=safety,
                        obstacles=obstacles)
    _check_obstacles(scenario)
    if agents.positions is None and (obstacles or (robots is not None and robots.radius > 0)):
        # a region the obstacles cover, or a placement that cannot fit the robots, is refused here, with one line
        scenario.initial_positions()
    return scenario


def _robots_and_safety(top: "_Table", law: Law, time: Time, agents: Agents, extent):
    """The ``[robots]`` and ``[safety]`` sections (docs/model.md §9), or None where absent."""
    robots = safety = None
    if top.has("robots"):
        rb = top.table("robots")
        model = rb.choice("model", MODELS, "single-integrator")
        radius = rb.number("radius", 0.0, nonnegative=True)
        noise = rb.number("position_noise", 0.0, nonnegative=True)
        lookahead = v_max = omega_max = heading = None
        if model == "unicycle":
            lookahead = rb.number("lookahead", required=True, positive=True)
            v_max = rb.number("v_max", required=True, positive=True)
            omega_max = rb.number("omega_max", required=True, positive=True)
            heading = rb.raw("heading", "random")
            n_robots = len(agents.positions) if agents.positions is not None else agents.count
            if isinstance(heading, list):
                arr = _numbers(heading, lambda shape: shape == (n_robots,))
                if arr is None or not np.all(np.isfinite(arr)):
                    raise ScenarioError(f"robots.heading: a list must hold one finite angle (radians) per robot, "
                                        f"{n_robots} in all")
                heading = tuple(float(a) for a in arr)
            elif heading != "random" and (isinstance(heading, bool) or not isinstance(heading, (int, float))
                                          or not math.isfinite(heading)):
                raise ScenarioError(f"robots.heading: must be an angle in radians, a list of one per robot, or "
                                    f"\"random\", got {heading!r}")
            elif heading != "random":
                heading = float(heading)
        else:
            for key in ("lookahead", "v_max", "omega_max", "heading"):
                if rb.has(key):
                    raise ScenarioError(f"robots.{key}: applies to model = \"unicycle\" only; remove it or set "
                                        f"robots.model = \"unicycle\"")
        rb.finish()
        robots = Robots(radius=radius, model=model, lookahead=lookahead, v_max=v_max, omega_max=omega_max,
                        heading=heading, position_noise=noise)
        if radius > 0 and agents.positions is not None:
            from .robots import neighbour_pairs

            p = np.array(agents.positions, dtype=float)
            i, j = neighbour_pairs(p, 2.0 * radius)
            if len(i):
                k = int(np.argmin(np.hypot(*(p[i] - p[j]).T)))
                a, b = sorted((int(i[k]), int(j[k])))
                raise ScenarioError(f"agents.positions[{b}]: {p[b].tolist()} overlaps agents.positions[{a}] "
                                    f"({math.dist(p[a], p[b]):.4g} apart, robots of radius {radius:g} need "
                                    f"{2 * radius:g}); move them apart or lower robots.radius")
    if top.has("safety"):
        sf = top.table("safety")
        kind = sf.choice("filter", FILTERS, "none")
        h = time.dt / time.substeps
        gamma = sf.number("gamma", None, positive=True)
        reach = sf.number("range", None, positive=True)
        sf.finish()
        if gamma is not None and gamma * h > 1 + 1e-12:
            raise ScenarioError(f"safety.gamma: must be at most 1/h = {1 / h:.6g} 1/s (h = time.dt/time.substeps "
                                f"= {h:g} s), got {gamma:g}; lower it")
        safety = Safety(filter=kind, gamma=gamma, range=reach)
        if kind != "none":
            if robots is None or robots.radius <= 0:
                raise ScenarioError("safety.filter: keeps robots of a radius apart; set robots.radius > 0 "
                                    "(a [robots] section) or safety.filter = \"none\"")
            if not robots.unicycle and law.u_max is None:
                raise ScenarioError("safety.filter: needs a speed limit to know which robots can meet within a "
                                    "step; set law.u_max (length/s)")
    return robots, safety


def load_scenario(path) -> Scenario:
    """Read and validate a scenario TOML file (raises :class:`ScenarioError` with a one-line message)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read ({exc.strerror}); check the path") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: is not UTF-8 text (byte {exc.start}); a scenario is a TOML text file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: is not valid TOML ({exc})") from None
    return scenario_from_dict(data, name=path.stem, base=path.parent)


# ---------------------------------------------------------------------------------------------- writing
def scenario_to_dict(s: Scenario) -> dict:
    """The resolved scenario as TOML-ready nested dicts (every default filled in, None omitted)."""
    def clean(d):
        if isinstance(d, dict):
            return {k: clean(v) for k, v in d.items() if v is not None}
        if isinstance(d, (list, tuple)):
            return [clean(v) for v in d]
        return d

    d = clean(asdict(s))
    if s.agents.positions is not None:  # placement options do not apply to an explicit list
        d["agents"] = {"positions": d["agents"]["positions"]}
    target = d["target"]
    if target["kind"] in ("static", "keyframes"):
        target.pop("t0", None)
    if target["kind"] == "mixture":  # [[target.components]]: the weight beside the component's own keys
        parts = []
        for weight, part in target["components"]:
            if part["kind"] in ("static", "keyframes"):
                part.pop("t0", None)
            parts.append({"weight": weight, **part})
        target["components"] = parts
    if s.obstacles:
        d["obstacles"] = [{"polygon": [list(v) for v in o.vertices]} if o.kind == "polygon" else
                          {"disc": {"centre": list(o.centre), "radius": o.radius}} for o in s.obstacles]
    if target["kind"] == "image":
        frames = target.pop("frames")
        if len(frames) == 1:
            target["file"] = frames[0]["file"]
        else:
            target["frames"] = frames
    return d


def _toml_key(k) -> str:
    """A TOML key: bare when it can be, else a quoted string (dotted scenario keys, member names)."""
    k = str(k)
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else _toml_value(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(d: dict, prefix: str = "") -> str:
    """TOML text of nested tables of numbers, strings, booleans and lists, written by ``tomli-w`` (tuples and
    NumPy scalars become TOML arrays and numbers). ``prefix`` nests the whole tree under a dotted table."""
    import tomli_w

    def plain(v):
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items() if x is not None}
        if isinstance(v, (list, tuple, np.ndarray)):
            return [plain(x) for x in v]
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.floating):
            return float(v)
        return v

    tree = plain(d)
    for part in reversed([p for p in prefix.split(".") if p]):
        tree = {part: tree}
    return tomli_w.dumps(tree).rstrip("\n")
