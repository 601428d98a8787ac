"""The shipped scenarios by name (kltaichi.catalog, `kltaichi scenarios`): resolving a SCENARIO or SWEEP
argument, the listing, `scenarios copy`, pyproject's package list, and a built wheel installed outside the
repository, where only the packaged copy of scenarios/ can be found."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from cli_runner import cli

from kltaichi import catalog
from kltaichi.scenario import load_scenario
from kltaichi.sweep import load_sweep

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
NAMES = sorted(p.stem for p in SCENARIOS.glob("*.toml"))
SWEEP_NAMES = sorted(p.stem for p in (SCENARIOS / "sweeps").glob("*.toml"))


def one_line_error(res, *fragments, prefix="kltaichi: error: "):
    """A refusal as the CLI's rule wants it: exit 2, one line on stderr naming what is wrong, no traceback."""
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), res.stderr
    assert "Traceback" not in res.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


# ---------------------------------------------------------------------------------------------- resolving
def test_the_clone_serves_the_shipped_scenarios():
    # an editable install or a checkout has no kltaichi/scenarios: catalog falls back to the clone's folder
    assert catalog.directory().resolve() == SCENARIOS.resolve()
    assert catalog.names() == NAMES and catalog.names("sweep") == SWEEP_NAMES
    assert "thesis_5_2_1_multi" in NAMES and "gains_8" in SWEEP_NAMES
    assert not set(NAMES) & set(SWEEP_NAMES), "`scenarios copy NAME` needs names unique across both kinds"


def test_resolve_an_existing_file_as_given(tmp_path, monkeypatch):
    path = tmp_path / "mine.toml"
    shutil.copyfile(SCENARIOS / "thesis_5_1.toml", path)
    assert catalog.resolve(path) == path and catalog.resolve(str(path)) == path
    # a file in the working directory comes before the shipped scenario of the same name
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(path, tmp_path / "thesis_5_2_1_multi.toml")
    assert catalog.resolve("thesis_5_2_1_multi.toml") == Path("thesis_5_2_1_multi.toml")
    assert catalog.resolve("thesis_5_2_1_multi").resolve() == (SCENARIOS / "thesis_5_2_1_multi.toml").resolve()


@pytest.mark.parametrize("argument", ["thesis_5_2_1_multi", "thesis_5_2_1_multi.toml"])
def test_resolve_a_shipped_name(argument, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing of that name here
    path = catalog.resolve(argument)
    assert path.resolve() == (SCENARIOS / "thesis_5_2_1_multi.toml").resolve()
    assert load_scenario(path).name == "thesis_5_2_1_multi"
    assert catalog.resolve("gains_8", "sweep").resolve() == (SCENARIOS / "sweeps" / "gains_8.toml").resolve()
    assert catalog.resolve("gains_8.toml", "sweep") == catalog.resolve("gains_8", "sweep")


@pytest.mark.parametrize("argument, kind, fragments", [
    ("thesis_5_2_1_mult", "scenario", ["thesis_5_2_1_mult:", "no such file and no shipped scenario",
                                        "did you mean thesis_5_2_1_multi?"]),
    ("nothing_like_it", "scenario", ["nothing_like_it:", "give the path of a scenario TOML file"]),
    ("missing/thesis_5_2_1_multi.toml", "scenario", ["cannot be read (no such file)",
                                                      "given as thesis_5_2_1_multi"]),
    ("missing/mine.toml", "scenario", ["missing/mine.toml: cannot be read", "check the path"]),
    ("gains_8", "scenario", ["gains_8: is a shipped sweep", "kltaichi sweep"]),
    ("thesis_5_2_1_multi", "sweep", ["is a shipped scenario", "kltaichi run"]),
    ("gains_9.toml", "sweep", ["gains_9.toml:", "no shipped sweep", "did you mean gains_8?"]),
])
def test_resolve_refuses_with_one_line(argument, kind, fragments, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(catalog.CatalogError) as info:
        catalog.resolve(argument, kind)
    message = str(info.value)
    assert "\n" not in message and "`kltaichi scenarios` lists the shipped ones" in message
    for fragment in fragments:
        assert fragment in message, message
    with pytest.raises(catalog.CatalogError, match="is a directory"):
        catalog.resolve(tmp_path, kind)


def test_commands_take_shipped_names_and_refuse_unknown_ones(tmp_path):
    out = tmp_path / "out"
    one_line_error(cli("run", "thesis_5_2_1_mult", "--out", out, cwd=tmp_path), "thesis_5_2_1_mult:",
                   "`kltaichi scenarios`")
    assert not out.exists()  # nothing written before the input validated
    one_line_error(cli("sweep", "gain_8", "--dry-run", cwd=tmp_path), "gain_8:", "did you mean gains_8?")
    res = cli("sweep", "gains_8", "--dry-run", cwd=tmp_path)
    assert res.returncode == 0 and "25 members" in res.stdout
    one_line_error(cli("bench", "run", "thesis_5_2_1_mult", cwd=tmp_path), "thesis_5_2_1_mult:",
                   prefix="kltaichi bench: error: ")


# ---------------------------------------------------------------------------------------------- listing
def test_listing_names_every_shipped_file_with_a_description():
    res = cli("scenarios")
    assert res.returncode == 0 and res.stderr == ""
    lines = res.stdout.splitlines()
    assert str(catalog.directory()) in lines[0]
    for name in NAMES + SWEEP_NAMES:
        line, = (line for line in lines if line.split()[:1] == [name])
        assert len(line.split(maxsplit=1)) == 2, f"{name} has no description"
        assert len(line) < 130
    multi, = (line for line in lines if line.split()[:1] == ["thesis_5_2_1_multi"])
    assert tomllib.loads((SCENARIOS / "thesis_5_2_1_multi.toml").read_text())["description"] in multi
    scale, = (line for line in lines if line.split()[:1] == ["scale_500"])  # no description key: its comment
    assert scale.endswith("Scaling the thesis's multi-objective experiment (§5.2.1) to 500 agents")
    assert lines.index(next(line for line in lines if line.startswith("Sweeps"))) > lines.index(scale)
    assert "kltaichi scenarios copy NAME DIR" in res.stdout
    assert cli("scenarios", "list").stdout == res.stdout


def test_descriptions_are_cut_at_a_word(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("# " + "word " * 40 + "\n#\n# more\nname = 'x'\n")
    text = catalog.describe(path)
    assert len(text) <= catalog.DESCRIPTION_WIDTH and text.endswith("word…")
    path.write_text("# First sentence. Second one.\n" + 'description = ""\n')
    assert catalog.describe(path) == "First sentence"


def test_help_explains_every_option():
    res = cli("scenarios", "--help")
    assert res.returncode == 0 and "list" in res.stdout and "copy" in res.stdout and "ACTION" in res.stdout
    res = cli("scenarios", "copy", "--help")
    assert res.returncode == 0 and "NAME" in res.stdout and "DIR" in res.stdout
    assert "never overwritten" in res.stdout and "created if missing" in res.stdout
    for command in ("run", "sweep"):
        assert "shipped" in cli(command, "--help").stdout


# ---------------------------------------------------------------------------------------------- copying
def test_copy_a_scenario_with_its_image(tmp_path):
    dest = tmp_path / "mine"
    res = cli("scenarios", "copy", "image_density", dest)
    assert res.returncode == 0, res.stderr
    assert sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()) == \
        ["data/letter_k.png", "image_density.toml"]
    for rel in ("image_density.toml", "data/letter_k.png"):
        assert (dest / rel).read_bytes() == (SCENARIOS / rel).read_bytes()
        assert str(dest / rel) in res.stdout
    assert f"kltaichi run {dest / 'image_density.toml'}" in res.stdout
    scenario = load_scenario(dest / "image_density.toml")  # its relative image path resolves in the copy
    assert Path(scenario.target.frames[0].file).resolve() == (dest / "data" / "letter_k.png").resolve()


def test_copy_a_sweep_with_its_base(tmp_path):
    res = cli("scenarios", "copy", "gains_8.toml", tmp_path / "s")
    assert res.returncode == 0, res.stderr
    sweep = load_sweep(tmp_path / "s" / "sweeps" / "gains_8.toml")
    assert sweep.base == (tmp_path / "s" / "thesis_5_2_1_multi.toml").resolve()
    assert "kltaichi sweep" in res.stdout


def test_copy_refuses_to_overwrite_and_unknown_names(tmp_path):
    dest = tmp_path / "mine"
    (dest / "data").mkdir(parents=True)
    (dest / "data" / "letter_k.png").write_bytes(b"mine")
    one_line_error(cli("scenarios", "copy", "image_density", dest), "letter_k.png already exists",
                   "nothing was copied")
    assert not (dest / "image_density.toml").exists() and (dest / "data" / "letter_k.png").read_bytes() == b"mine"
    assert cli("scenarios", "copy", "thesis_5_1", dest).returncode == 0
    one_line_error(cli("scenarios", "copy", "thesis_5_1", dest), "thesis_5_1.toml already exists")
    one_line_error(cli("scenarios", "copy", "thesis_5_", dest), "thesis_5_:", "no shipped scenario or sweep",
                   "`kltaichi scenarios`")
    (tmp_path / "file").write_text("")
    one_line_error(cli("scenarios", "copy", "thesis_5_1", tmp_path / "file"), "is not a directory")


# ---------------------------------------------------------------------------------------------- packaging
def _setuptools():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_pyproject_lists_every_package_and_scenario_folder():
    config = _setuptools()
    listed = set(config["packages"])
    code = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "kltaichi").rglob("__init__.py")}
    folders = {"kltaichi.scenarios." + ".".join(p.relative_to(SCENARIOS).parts) for p in SCENARIOS.rglob("*")
               if p.is_dir() and "__pycache__" not in p.parts}
    assert code <= listed, f"packages missing from pyproject's [tool.setuptools] packages: {sorted(code - listed)}"
    assert folders <= listed, f"folders of scenarios/ missing from pyproject's packages: {sorted(folders - listed)}"
    assert listed == code | folders | {"kltaichi.scenarios"}, sorted(listed - code - folders)
    assert config["package-dir"] == {"kltaichi.scenarios": "scenarios"}
    assert set(config["package-data"]) <= listed


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel of the sources as they are, built from a copy (so that no build/ left in the checkout, and
    no file outside what the build takes, can leak into it), and installed with pip --target."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copyfile(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("kltaichi", "scenarios"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", tmp / "dist", src],
                   check=True, capture_output=True, timeout=120, cwd=tmp)
    built, = (tmp / "dist").glob("kltaichi-*.whl")
    target = tmp / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "--target", target, built],
                   check=True, capture_output=True, timeout=120, cwd=tmp)
    home = tmp / "elsewhere"  # a working directory outside the repository
    home.mkdir()
    return built, target, home


def _installed(wheel, *args, timeout=120):
    _, target, home = wheel
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(PYTHONPATH=str(target), KLTAICHI_ARCH="cpu")
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=home)


def test_the_wheel_carries_every_scenario_file(wheel):
    built, _, _ = wheel
    shipped = {f"kltaichi/scenarios/{p.relative_to(SCENARIOS).as_posix()}" for p in SCENARIOS.rglob("*")
               if p.is_file() and "__pycache__" not in p.parts}
    with zipfile.ZipFile(built) as z:
        carried = {n for n in z.namelist() if n.startswith("kltaichi/scenarios/")}
        assert "kltaichi/catalog.py" in z.namelist()
    assert carried == shipped
    assert "kltaichi/scenarios/data/letter_k.png" in carried and "kltaichi/scenarios/sweeps/gains_8.toml" in carried


def test_an_installed_wheel_lists_and_loads_the_shipped_scenarios(wheel):
    _, target, home = wheel
    res = _installed(wheel, "-m", "kltaichi.cli", "scenarios")
    assert res.returncode == 0, res.stderr
    assert str(target / "kltaichi" / "scenarios") in res.stdout.splitlines()[0]
    for name in ("thesis_5_2_1_multi", "image_density", "gains_8"):
        assert any(line.split()[:1] == [name] for line in res.stdout.splitlines()), res.stdout
    script = """if True:
        import sys
        from pathlib import Path
        import kltaichi
        from kltaichi import catalog
        from kltaichi.scenario import load_scenario
        from kltaichi.sweep import load_sweep
        target = Path(sys.argv[1]).resolve()
        assert Path(kltaichi.__file__).resolve().is_relative_to(target), kltaichi.__file__
        for name in ("thesis_5_2_1_multi", "image_density.toml"):
            path = catalog.resolve(name)
            assert path.resolve().is_relative_to(target), path
            scenario = load_scenario(path)
        image = Path(scenario.target.frames[0].file).resolve()
        assert image == target / "kltaichi" / "scenarios" / "data" / "letter_k.png", image
        sweep = load_sweep(catalog.resolve("gains_8", "sweep"))
        assert sweep.base == target / "kltaichi" / "scenarios" / "thesis_5_2_1_multi.toml", sweep.base
        print("loaded", len(sweep.members))
    """
    res = _installed(wheel, "-c", script, target)
    assert res.returncode == 0 and "loaded 25" in res.stdout, res.stderr
    res = _installed(wheel, "-m", "kltaichi.cli", "run", "scenarios/thesis_5_2_1_multi.toml", "--out", "m")
    line = one_line_error(res, "given as thesis_5_2_1_multi")
    assert not (home / "m").exists(), line


def test_an_installed_wheel_runs_a_shipped_scenario_by_name(wheel):
    _, _, home = wheel
    res = _installed(wheel, "-m", "kltaichi.cli", "run", "thesis_5_2_1_multi", "--out", "out/m", "--resolution",
                     "40", "--t-end", "1", "--no-video", "--no-figures", "--quiet", timeout=300)
    assert res.returncode == 0, res.stderr
    assert (home / "out" / "m" / "summary.json").is_file()
    res = _installed(wheel, "-m", "kltaichi.cli", "scenarios", "copy", "image_density", "mine")
    assert res.returncode == 0, res.stderr
    assert (home / "mine" / "data" / "letter_k.png").is_file()
