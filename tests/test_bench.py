"""The benchmark command runs end to end (a smoke test in a tiny size; timings are not asserted), in this
process (tests/cli_runner.py): what it prints and returns."""

import pytest

from cli_runner import bench


def test_bench_cells_runs():
    res = bench("cells", "--sizes", "8x64,50x128", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "arch=cpu" in lines[0] and "ref/warm" in lines[1]
    assert len(lines) == 4 and lines[2].split()[:2] == ["8", "64"] and lines[3].split()[:2] == ["50", "128"]


def test_bench_cells_engine_and_reference_agree():
    """The printed difference between the engine's and the reference's midpoint cell masses is rounding."""
    res = bench("cells", "--sizes", "50x128", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    header, row = [line for line in res.stdout.splitlines() if line.split() and line.split()[0] in ("n", "50")]
    assert header.split()[-1] == "Δm/m"
    assert float(row.split()[-1]) < 1e-10


def test_bench_rejects_bad_sizes():
    res = bench("cells", "--sizes", "8by64")
    assert res.returncode == 2 and "sizes must look like" in res.stderr


def test_bench_accuracy_runs():
    """`bench accuracy` in a tiny size: one row per rule and resolution, the polygon reference, and the
    midpoint rule's extrapolated resolution; the sub-pixel rule is the more accurate at every resolution."""
    res = bench("accuracy", "--agents", "8", "--resolutions", "150,300,600", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    rows = [line.split() for line in lines[2:8]]
    assert [r[1] for r in rows] == ["midpoint"] * 3 + ["subpixel"] * 3
    for mid, sub in zip(rows[:3], rows[3:]):
        assert float(sub[3]) < 1e-2 * float(mid[3])  # median mass error
    assert "polygon" in lines[8] and "reaches sub-pixel's 600² error" in lines[9]


def test_bench_record_runs():
    """`bench record` in a tiny size: the peak-memory rows for two run lengths and the timing rows."""
    res = bench("record", "--steps", "5,20", "--record-size", "20x64", "--repeats", "1", "--t-end", "10")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "peak RSS" in lines[0] and lines[2].split()[0] == "5" and lines[3].split()[0] == "20"
    assert "peak RSS growth from 5 to 20 steps" in lines[4]
    assert [line.split("×")[0].split()[-1] for line in lines[5:8]][0].startswith("(1.000")


def test_bench_sweep_runs():
    """`bench sweep` in a tiny size, one repeat: both sweeps' wall times, the speed-up, and the table of where the
    time goes, whose parts add up to the wall time of each sweep (to the printed rounding)."""
    res = bench("sweep", "--members", "2", "--member-size", "64,5", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "--workers 1" in lines[1] and "(2/2 members ok)" in lines[2] and "speed-up of 2 workers over 1" in lines[3]
    table = lines[lines.index(next(line for line in lines if line.strip().startswith("part"))) + 1:]
    rows = {line[:62].strip(): line[62:].split() for line in table if line.strip()}
    wall = rows.pop("wall (the process, end to end)")
    rows.pop("every member run, summed (one or two at a time)")
    for k in range(2):
        parts = [float(v[k]) for v in rows.values() if v[k] != "–"]
        assert all(p >= 0 for p in parts) and abs(sum(parts) - float(wall[k])) <= 0.005 * len(parts) + 0.01


def test_bench_robots_runs():
    """`bench robots` in a tiny size: the filter-cost rows and one row per robot scenario, with no collisions."""
    res = bench("robots", "--repeats", "1", "--filter-steps", "3", "--t-end", "0.4")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(line.startswith("scale_500_robots") and "decentralised" in line for line in lines)
    rows = [line.split() for line in lines if line.split() and line.split()[0] in
            ("robots_50_unicycle", "thesis_5_2_2_tunnel_robots", "scale_500_robots") and "%" in line]
    full = [r for r in rows if r[1] == "0.4"]
    assert len(full) == 3 and all(r[2] == "0" and r[3] == "0" for r in full)  # collisions, boundary violations


def test_bench_thesis_runs(tmp_path):
    """`bench thesis` on a small copy of a thesis scenario: one row per rule with the run's H and D, and the
    sub-pixel / midpoint ratios; an unknown scenario is refused with one line."""
    import tomllib
    from pathlib import Path

    from kltaichi.scenario import dumps_toml

    src = Path(__file__).resolve().parents[1] / "scenarios" / "thesis_5_2_1_multi.toml"
    d = tomllib.loads(src.read_text())
    d["workspace"]["resolution"] = 64
    d["time"]["t_end"] = 1.0
    small = tmp_path / "small_multi.toml"
    small.write_text(dumps_toml(d) + "\n")
    res = bench("thesis", "--scenarios", str(small), "--repeats", "1")
    assert res.returncode == 0, res.stderr
    rows = [line.split() for line in res.stdout.splitlines() if line.startswith("small_multi")]
    assert [r[1] for r in rows[:2]] == ["subpixel", "midpoint"]
    for r in rows[:2]:
        wall, loop, first, ms, later = map(float, r[2:7])
        assert wall > loop > first > 0 and ms > later > 0  # the first step (kernel builds) costs most
    assert "sub-pixel / midpoint: wall" in " ".join(rows[2])
    bad = bench("thesis", "--scenarios", "no_such_scenario")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "no_such_scenario" in bad.stderr


def test_bench_run_replays_a_real_run():
    """`bench run` on a small scale run: the per-part split sums to the step, every step's labelling method is
    listed, the reference ratio is printed; a missing scenario or a bad --set is refused with one line."""
    res = bench("run", "scale_500", "--steps", "6", "--set", "agents.count=60", "--set", "workspace.resolution=128",
                "--reference-states", "2")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "60 agents, 128²" in lines[0] and lines[1].startswith("7 integrate() calls")
    total = float(lines[1].split(": ")[1].split()[0])
    parts = [float(line.split(" ms ")[0].split()[-1]) for line in lines[2:8]]
    # every part is a measured time or a non-negative remainder (nothing counted twice), and they add up to
    # the step to the printed rounding
    assert all(v >= 0 for v in parts) and parts[0] > 0 and parts[1] > 0
    assert abs(sum(parts) - total) <= 0.005 + 6 * 0.0005
    assert lines[8].strip().startswith("labelling method per step: 0–6 ")
    assert "on 2 states of this run" in lines[9] and lines[9].count("×") == 2
    # the method choice checked on the same states: every method's time, the choice and its cost over the best
    checks = lines[11:13]
    assert lines[10].strip().startswith("labelling on the same states") and len(checks) == 2
    for line in checks:
        times = dict(part.rsplit(" ", 1) for part in line.split(": ", 1)[1].split("; ")[0].split(", "))
        assert {"brute", "jfa-full"} <= set(times) and all(float(v) > 0 for v in times.values())
        chosen, over = line.split("; chosen ")[1].split(": +")
        assert chosen in times
        assert float(over.rstrip("%")) == pytest.approx(100 * (float(times[chosen]) / min(map(float, times.values()))
                                                              - 1), abs=1.0)
    assert lines[13].strip().startswith("the choice costs at most")
    for bad in (["no_such_scenario"], ["scale_500", "--set", "law.gain=-1"], ["scale_500", "--steps", "3,4"]):
        res = bench("run", *bad)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_bench_scenario_is_only_for_run():
    res = bench("cells", "scale_500")
    assert res.returncode == 2 and "for `bench run` only" in res.stderr


def test_bench_targets_runs():
    """`bench targets` in a tiny size: one row per case, one Gaussian's ratio 1."""
    res = bench("targets", "--targets-size", "40x150", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    rows = [line for line in res.stdout.splitlines()[2:] if line.strip()]
    names = [r.rsplit(None, 2)[0].strip() for r in rows]
    assert names[:5] == ["one Gaussian", "mixture of 2", "mixture of 4", "mixture of 8", "mixture of 16"]
    assert "one Gaussian, 13 obstacles" in names and float(rows[0].split()[-1]) == 1.0
