"""The shipped scenarios and sweeps, found by name (``kltaichi scenarios``, ``kltaichi run NAME``).

The scenario files live in the repository's top-level ``scenarios/`` (the docs and the tests name them there),
and a wheel carries that folder as the package data of ``kltaichi.scenarios`` (pyproject.toml maps the package
to the folder), with the same layout: ``NAME.toml``, ``data/`` (the images the scenarios name) and
``sweeps/NAME.toml`` (whose ``base`` is ``../NAME.toml``). Relative paths inside the files therefore resolve in
the installed copy as in a clone. An editable install or a plain checkout has no ``kltaichi/scenarios``; there
the clone's ``scenarios/`` next to the package is used.

:func:`resolve` turns a command's SCENARIO or SWEEP argument into a file: an existing path is taken as it is,
else a shipped name (with or without ``.toml``), else a :class:`CatalogError` with one line naming the
argument and the fix.
"""

from __future__ import annotations

import difflib
import shutil
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

PACKAGE = "kltaichi.scenarios"
SWEEPS = "sweeps"
KINDS = ("scenario", "sweep")
#: The longest description :func:`listing` gives (longer ones are cut at a word and end in "…").
DESCRIPTION_WIDTH = 88
_HINT = "`kltaichi scenarios` lists the shipped ones"


class CatalogError(ValueError):
    """A scenario or sweep argument that names no file and no shipped one (a one-line message)."""


def _installed() -> Path | None:
    """The folder of ``kltaichi.scenarios`` in an installed package, or None where there is none."""
    try:
        files = resources.files(PACKAGE)
    except ModuleNotFoundError:  # an editable install or a checkout: kltaichi/ holds no scenarios/
        return None
    if isinstance(files, Path):
        return files
    # a namespace package (no __init__.py) gives a MultiplexedPath over its folders; kltaichi is a regular
    # package, so there is one, the parent of each of its entries
    for entry in files.iterdir():
        if isinstance(entry, Path):
            return entry.parent
    return None


def directory() -> Path:
    """The folder holding the shipped scenarios (``data/`` and ``sweeps/`` inside it)."""
    found = _installed()
    if found is None or not found.is_dir():
        found = Path(__file__).resolve().parents[1] / "scenarios"
    if not found.is_dir():
        raise CatalogError("this installation of kltaichi has no shipped scenarios (kltaichi/scenarios is "
                           "missing); reinstall it (pip install --force-reinstall kltaichi) or give a file path")
    return found


def _folder(kind: str) -> Path:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return directory() / SWEEPS if kind == "sweep" else directory()


def names(kind: str = "scenario") -> list[str]:
    """The shipped scenarios' (or sweeps') names, sorted: the file names without ``.toml``."""
    folder = _folder(kind)
    return sorted(p.stem for p in folder.glob("*.toml") if p.is_file()) if folder.is_dir() else []


def _name(argument: str) -> str:
    return argument[:-len(".toml")] if argument.endswith(".toml") else argument


def shipped(name: str, kind: str = "scenario") -> Path:
    """The shipped scenario (or sweep) file called ``name`` (``.toml`` optional), or a :class:`CatalogError`."""
    stem = _name(name)
    if stem in names(kind):
        return _folder(kind) / f"{stem}.toml"
    close = difflib.get_close_matches(stem, names(kind), n=1)
    guess = f" (did you mean {close[0]}?)" if close else ""
    raise CatalogError(f"{name}: no shipped {kind} of that name{guess}; {_HINT}")


def resolve(argument, kind: str = "scenario") -> Path:
    """A command's SCENARIO (or SWEEP) argument as a file: an existing file as given, else the shipped file of
    that name (``thesis_5_2_1_multi`` or ``thesis_5_2_1_multi.toml``), else a :class:`CatalogError`."""
    text = str(argument)
    path = Path(text)
    if path.is_file():
        return path
    if path.is_dir():
        raise CatalogError(f"{text}: is a directory; give a {kind} TOML file or the name of a shipped {kind} "
                           f"({_HINT})")
    plain = bool(text) and "/" not in text and "\\" not in text and text not in (".", "..")
    if plain and _name(text) in names(kind):
        return _folder(kind) / f"{_name(text)}.toml"
    if not plain:  # a path: worded as load_scenario and load_sweep word an unreadable file
        fix = (f"the shipped {kind} of that name is given as {path.stem}" if path.stem in names(kind)
               and path.suffix in ("", ".toml") else f"check the path, or give the name of a shipped {kind}")
        raise CatalogError(f"{text}: cannot be read (no such file); {fix} ({_HINT})")
    other = "sweep" if kind == "scenario" else "scenario"
    if _name(text) in names(other):
        command = "kltaichi sweep" if other == "sweep" else "kltaichi run"
        raise CatalogError(f"{text}: is a shipped {other}, not a {kind}; give it to `{command}` ({_HINT})")
    close = difflib.get_close_matches(_name(text), names(kind), n=1)
    guess = f" (did you mean {close[0]}?)" if close else ""
    raise CatalogError(f"{text}: no such file and no shipped {kind} of that name{guess}; give the path of a "
                       f"{kind} TOML file or a shipped name ({_HINT})")


# ---------------------------------------------------------------------------------------------- listing
@dataclass(frozen=True)
class Entry:
    """One shipped file: its kind ("scenario" or "sweep"), name, one-line description and path."""

    kind: str
    name: str
    description: str
    path: Path


def _leading_comment(text: str) -> str:
    """The first paragraph of a file's leading ``#`` comment, joined into one line."""
    words = []
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped.startswith("#"):
            break
        body = stripped.lstrip("#").strip()
        if not body:
            if words:
                break
            continue
        words.append(body)
    return " ".join(words)


def _first_sentence(text: str) -> str:
    end = text.find(". ")
    return (text[:end] if end >= 0 else text).rstrip(".")


def _shorten(text: str, width: int = DESCRIPTION_WIDTH) -> str:
    text = " ".join(text.split())
    if len(text) <= width:
        return text
    cut = text.rfind(" ", 0, width)
    return text[:cut if cut > 0 else width - 1].rstrip(" ,;:(") + "…"


def describe(path: Path) -> str:
    """A file's one-line description: its ``description`` key if it has one, else the first sentence of its
    leading comment."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        description = tomllib.loads(text).get("description")
    except tomllib.TOMLDecodeError:
        description = None
    if not isinstance(description, str) or not description.strip():
        description = _first_sentence(_leading_comment(text))
    return _shorten(description)


def listing() -> list[Entry]:
    """Every shipped scenario, then every shipped sweep, by name."""
    return [Entry(kind, name, describe(_folder(kind) / f"{name}.toml"), _folder(kind) / f"{name}.toml")
            for kind in KINDS for name in names(kind)]


def format_listing() -> str:
    """The text of ``kltaichi scenarios``."""
    entries = listing()
    width = max((len(e.name) for e in entries), default=0)
    lines = [f"Shipped scenarios, in {directory()}:", "  run one with: kltaichi run NAME --out DIR", ""]
    for kind, title in (("scenario", None), ("sweep", "Sweeps (kltaichi sweep NAME --out DIR):")):
        if title:
            lines += ["", title]
        lines += [f"  {e.name:<{width}}  {e.description}" for e in entries if e.kind == kind]
    lines += ["", "Start your own from one: kltaichi scenarios copy NAME DIR"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- copying
def _named_files(path: Path, root: Path) -> list[Path]:
    """The shipped files a TOML file names by a relative path (its images; a sweep's base), inside ``root``."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError:
        return []
    found, stack = [], [data]
    while stack:
        value = stack.pop()
        if isinstance(value, dict):
            stack.extend(value.values())
        elif isinstance(value, list):
            stack.extend(value)
        elif isinstance(value, str) and value and not Path(value).is_absolute():
            target = (path.parent / value).resolve()
            if target.is_file() and target.is_relative_to(root):
                found.append(target)
    return found


def files_of(name: str) -> tuple[str, list[Path]]:
    """The kind of the shipped scenario or sweep ``name`` and the files a copy of it needs (itself first, then
    the files it names, recursively: a sweep's base scenario and that scenario's images)."""
    kind = "scenario" if _name(name) in names("scenario") else "sweep" if _name(name) in names("sweep") else None
    if kind is None:
        every = names("scenario") + names("sweep")
        close = difflib.get_close_matches(_name(name), every, n=1)
        guess = f" (did you mean {close[0]}?)" if close else ""
        raise CatalogError(f"NAME {name}: no shipped scenario or sweep of that name{guess}; {_HINT}")
    root = directory().resolve()
    todo, seen = [(_folder(kind) / f"{_name(name)}.toml").resolve()], []
    while todo:
        path = todo.pop(0)
        if path in seen:
            continue
        seen.append(path)
        if path.suffix == ".toml":
            todo.extend(_named_files(path, root))
    return kind, seen


def copy(name: str, destination) -> list[Path]:
    """Copy the shipped scenario or sweep ``name`` and the files it names into ``destination`` (created if
    missing), with their layout relative to the shipped folder, so that the copy's relative paths stay valid
    (a sweep lands in DIR/sweeps/, its base in DIR/). Refuses, writing nothing, if any of them exists. Returns
    the written paths, the scenario or sweep first."""
    destination = Path(destination)
    _, sources = files_of(name)
    root = directory().resolve()
    if destination.exists() and not destination.is_dir():
        raise CatalogError(f"DIR {destination}: exists and is not a directory; give a directory to copy into")
    targets = [destination / source.relative_to(root) for source in sources]
    for target in targets:
        if target.exists() or target.is_symlink():
            raise CatalogError(f"DIR {destination}: {target} already exists; copy into another directory or "
                               f"remove it first (nothing was copied)")
    for source, target in zip(sources, targets):
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
    return targets
