"""Fuzzing the scenario reader: every input is a valid Scenario or one ScenarioError, never another exception.

Three generators, 500 examples each (hypothesis): random TOML-like trees built from the scenario's own
section and key names (right and wrong types, unknown keys), random edits of the shipped scenarios, and
random bytes or corrupted text of the shipped files read through ``load_scenario``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kltaichi.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "scenarios").glob("*.toml"))
SHIPPED_DICTS = [tomllib.loads(p.read_text()) for p in SHIPPED]
SHIPPED_TEXT = [p.read_bytes() for p in SHIPPED]


def _keys(tree, prefix=()):
    for key, value in tree.items():
        yield prefix + (key,)
        if isinstance(value, dict):
            yield from _keys(value, prefix + (key,))


#: Every dotted key path the shipped scenarios use, for realistic edits.
PATHS = sorted({path for tree in SHIPPED_DICTS for path in _keys(tree)})
NAMES = sorted({path[-1] for path in PATHS} | {"gian", "laws", "extra", ""})

scalars = st.one_of(
    st.booleans(), st.integers(-10**6, 10**6), st.integers(), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.sampled_from(["static", "linear", "path", "autonomous", "non-autonomous", "uniform",
                                          "gaussian", "subpixel", "midpoint", "corridor"]))
numbers = st.one_of(st.integers(-1000, 1000), st.floats(-1e3, 1e3), st.floats(allow_nan=True, allow_infinity=True))
values = st.recursive(
    st.one_of(scalars, st.lists(numbers, max_size=4), st.lists(st.lists(numbers, max_size=3), max_size=9)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.sampled_from(NAMES), inner, max_size=5)),
    max_leaves=12)
trees = st.dictionaries(st.sampled_from(NAMES), values, max_size=8)


def outcome(read):
    """A Scenario or a one-line ScenarioError; anything else fails the test."""
    try:
        s = read()
    except ScenarioError as exc:
        text = str(exc)
        assert text and "\n" not in text, text
        return None
    assert isinstance(s, Scenario)
    assert s.time.dt > 0 and math.isfinite(s.time.t_end) and s.workspace.resolution >= 2
    return s


FUZZ = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(trees)
def test_random_trees(tree):
    outcome(lambda: scenario_from_dict(tree))


@FUZZ
@given(st.integers(0, len(SHIPPED_DICTS) - 1),
       st.lists(st.tuples(st.sampled_from(["delete", "replace", "add", "rename"]), st.sampled_from(PATHS), values,
                          st.sampled_from(NAMES)), min_size=1, max_size=4))
def test_random_edits_of_shipped_scenarios(index, edits):
    import copy

    tree = copy.deepcopy(SHIPPED_DICTS[index])
    for action, path, value, name in edits:
        parent = tree
        for key in path[:-1]:
            parent = parent.get(key) if isinstance(parent, dict) else None
            if not isinstance(parent, dict):
                break
        if not isinstance(parent, dict) or path[-1] not in parent:
            continue
        if action == "delete":
            del parent[path[-1]]
        elif action == "replace":
            parent[path[-1]] = value
        elif action == "add":
            parent[name or "x"] = value
        else:
            parent[name or "x"] = parent.pop(path[-1])
    outcome(lambda: scenario_from_dict(tree))


@FUZZ
@given(st.one_of(st.binary(max_size=400),
                 st.tuples(st.integers(0, len(SHIPPED_TEXT) - 1), st.lists(st.tuples(st.floats(0, 1), st.binary(
                     min_size=0, max_size=3)), min_size=1, max_size=6))))
def test_random_bytes_and_corrupted_files(tmp_path_factory, data):
    if isinstance(data, tuple):
        index, cuts = data
        text = bytearray(SHIPPED_TEXT[index])
        for where, junk in cuts:
            at = int(where * len(text))
            text[at:at + len(junk)] = junk
        data = bytes(text)
    path = tmp_path_factory.mktemp("fuzz") / "scenario.toml"
    path.write_bytes(data)
    outcome(lambda: load_scenario(path))


# ---------------------------------------------------------------------------------------------- sweeps, --set
from kltaichi.scenario import parse_assignment  # noqa: E402
from kltaichi.sweep import Sweep, SweepError, load_sweep  # noqa: E402

SWEEP_KEYS = ["base", "mode", "repeats", "axes", "set", "extra"]
DOTTED = sorted({".".join(p) for p in PATHS} | {"law.gian", "laws.gain", "agents", "x.y.z", ""})
sweep_values = st.one_of(st.lists(values, max_size=3), values)
sweep_tables = st.fixed_dictionaries(
    {}, optional={"base": st.one_of(st.sampled_from([str(p) for p in SHIPPED] + ["../missing.toml", ""]), values),
                  "mode": st.one_of(st.sampled_from(["product", "zip", "grid"]), values),
                  "repeats": st.one_of(st.integers(-2, 3), values),
                  "axes": st.one_of(st.dictionaries(st.sampled_from(DOTTED), sweep_values, max_size=3), values),
                  "set": st.one_of(st.dictionaries(st.sampled_from(DOTTED), values, max_size=3), values),
                  "extra": values})


@FUZZ
@given(st.one_of(st.fixed_dictionaries({"sweep": sweep_tables}), trees))
def test_random_sweep_files(tmp_path_factory, tree):
    from kltaichi.scenario import dumps_toml

    try:
        text = dumps_toml(tree)
    except TypeError:
        return  # not writable as TOML (e.g. a None): not a file a user can have
    path = tmp_path_factory.mktemp("sweep") / "sweep.toml"
    path.write_text(text)
    try:
        sweep = load_sweep(path)
    except SweepError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)
        return
    assert isinstance(sweep, Sweep) and sweep.members
    assert all(isinstance(m.scenario, Scenario) for m in sweep.members)


_LOADED: dict = {}


def _shipped(index: int) -> Scenario:
    """The shipped scenario ``index``, read once (a Scenario is immutable: with_overrides makes a new one)."""
    if index not in _LOADED:
        _LOADED[index] = load_scenario(SHIPPED[index])
    return _LOADED[index]


@FUZZ
@given(st.integers(0, len(SHIPPED) - 1), st.lists(st.tuples(st.sampled_from(DOTTED), st.one_of(
    st.text(max_size=12), st.sampled_from(["2", "-1", "nan", "inf", "[1, 2]", "true", "fast", '"x"', "{a = 1}",
                                           "1e400", "[[1, 2], [3]]"]))), min_size=1, max_size=4))
def test_random_set_overrides(index, assignments):
    scenario = _shipped(index)

    def read():
        overrides = dict(parse_assignment(f"{key}={raw}") for key, raw in assignments)
        return scenario.with_overrides(overrides)

    outcome(read)
