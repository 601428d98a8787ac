"""Animations and figures of a saved run (kltaichi.render, kltaichi.figures)."""

import os
import tomllib
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

import kltaichi
from kltaichi.figures import FIGURES, write_figures
from kltaichi.render import AGENT, BOUNDARY, FrameRenderer, confidence_radius2, ellipse_points, render_video
from kltaichi.scenario import scenario_from_dict
from kltaichi.simulate import simulate

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="module", autouse=True)
def _init():
    kltaichi.init(os.environ.get("KLTAICHI_ARCH", "cpu"))


def tiny_run(name="thesis_5_2_1_multi", t_end=2.0, resolution=100, **agents):
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        d = tomllib.load(f)
    d["workspace"]["resolution"] = resolution
    d["time"]["t_end"] = t_end
    if agents:
        d["agents"] = agents
    return simulate(scenario_from_dict(d))


@pytest.fixture(scope="module")
def run8():
    return tiny_run()


@pytest.fixture(scope="module")
def run300():
    return tiny_run("scale_500", t_end=1.0, count=300, placement="uniform", region=[5.0, 70.0, 5.0, 70.0], seed=3)


def test_ellipse_is_the_confidence_contour():
    """Points of the 95% ellipse satisfy (q−μ)ᵀΣ⁻¹(q−μ) = −2 ln(0.05) (docs/model.md §6)."""
    mean, cov = np.array([10.0, -3.0]), np.array([[9.0, 2.0], [2.0, 4.0]])
    e = ellipse_points(mean, cov, 0.95)
    m2 = np.einsum("ki,ij,kj->k", e - mean, np.linalg.inv(cov), e - mean)
    np.testing.assert_allclose(m2, confidence_radius2(0.95), rtol=1e-12)
    assert confidence_radius2(0.95) == pytest.approx(5.991464547, rel=1e-9)


def test_video_decodes_with_the_expected_frames(run8, tmp_path):
    path = tmp_path / "anim.mp4"
    stats = render_video(run8, path, fps=10, every=2, progress=False)
    frames = iio.imread(path, plugin="pyav") if _has_pyav() else np.stack(list(iio.imiter(path)))
    assert frames.shape == (6, 720, 1280, 3) == (stats["frames"], 720, 1280, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["anim.mp4"]  # no temporary file left
    first, last = frames[0].astype(int), frames[-1].astype(int)
    assert first.std() > 10  # not blank
    assert np.abs(first - last).mean() > 0.1  # it moves


def _has_pyav():
    try:
        import av  # noqa: F401
        return True
    except ImportError:
        return False


@pytest.mark.parametrize("size", [(1280, 720), (1920, 1080), (1000, 562), (640, 480)])
def test_frame_shows_agents_and_cell_boundaries(run8, size):
    """Pixels at the agents carry the marker colour; the drawn cell boundaries are where the engine's label
    field changes."""
    r = FrameRenderer(run8, size=size)
    k = len(run8.t) - 1
    img = r.plot_image(k)
    rows, cols = r.to_pixels(run8.positions[k])
    hits = img[np.round(rows).astype(int), np.round(cols).astype(int)]
    assert np.all(np.abs(hits.astype(int) - AGENT).sum(axis=1) < 30)
    labels = r.grid.label(run8.positions[k], track=False)[::-1]
    edge = np.zeros(labels.shape, bool)
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
    drawn = np.all(img == BOUNDARY, axis=-1)
    assert drawn.sum() > 100
    assert np.all(edge[drawn])  # every boundary-coloured pixel is a label change
    # away from markers and ellipses, every label change is drawn
    assert drawn[edge].mean() > 0.8
    frame = r.frame(k)
    assert frame.shape == (size[1], size[0], 3) and frame.dtype == np.uint8


def test_tracked_labels_equal_fresh_labels(run300):
    """The renderer tracks labels from frame to frame (repair sweep only); they equal a fresh labelling."""
    r = FrameRenderer(run300)
    for k in range(len(run300.t)):
        tracked = r.labels(k)
        r._previous_row = k
        fresh = r.grid.label(run300.positions[k], track=False)[::-1]
        r.grid.label(run300.positions[k], track=False)  # leave the grid as the tracked path had it
        assert np.mean(tracked != fresh) < 1e-4


@pytest.mark.parametrize("fixture", ["run8", "run300"])
def test_every_figure_is_written(request, fixture, tmp_path):
    tr = request.getfixturevalue(fixture)
    paths = write_figures(tr, tmp_path)
    assert [p.name for p in paths] == [f"{name}.png" for name in FIGURES]
    for p in paths:
        assert p.stat().st_size > 5000
        img = iio.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.std() > 5
    pdf = write_figures(tr, tmp_path / "pdf", fmt="pdf")
    assert all(p.read_bytes()[:4] == b"%PDF" for p in pdf)


def test_cli_render_and_figures(run8, tmp_path):
    import subprocess
    import sys

    run8.save(tmp_path / "run")
    env = dict(os.environ, KLTAICHI_ARCH="cpu")
    res = subprocess.run([sys.executable, "-m", "kltaichi.cli", "render", str(tmp_path / "run"), "--every", "5",
                          "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "run" / "animation.mp4").stat().st_size > 1000
    res = subprocess.run([sys.executable, "-m", "kltaichi.cli", "figures", str(tmp_path / "run")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert all((tmp_path / "run" / f"{name}.png").exists() for name in FIGURES)


def test_render_size_option_takes_any_even_size_within_limits(run8, tmp_path):
    import subprocess
    import sys

    run8.save(tmp_path / "run")
    for bad, message in (("1001x562", "must be even numbers"), ("100x100", "from 320x240 to 3840x2160"),
                         ("big", "must look like 1280x720")):
        res = subprocess.run([sys.executable, "-m", "kltaichi.cli", "render", str(tmp_path / "run"), "--size", bad],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and message in res.stderr, res.stderr
    res = subprocess.run([sys.executable, "-m", "kltaichi.cli", "render", "--help"], capture_output=True, text=True)
    assert "replaces the run's DIR/animation.mp4" in res.stdout.replace("\n", " ").replace("  ", " ")


def test_trails_are_connected_lines_that_fade(run8):
    """With --trails each agent's recent path is drawn as one connected line (however far it moved per
    step), strongest at the agent and fading towards its tail."""
    from scipy import ndimage

    k = len(run8.t) - 1
    plain = FrameRenderer(run8, trails=False).plot_image(k).astype(int)
    r = FrameRenderer(run8, trails=True, trail_seconds=run8.t[k])
    drawn = r.plot_image(k).astype(int)
    from kltaichi.render import AGENT, AGENT_EDGE, START

    changed = np.abs(drawn - plain).sum(axis=-1) > 30
    rows, cols = r.to_pixels(np.asarray(run8.positions).reshape(-1, 2))
    rows, cols = rows.reshape(len(run8.t), -1), cols.reshape(len(run8.t), -1)
    # markers and start rings are drawn over the trails: count them as part of the line they interrupt
    over = np.zeros(changed.shape, bool)
    for colour in (AGENT, AGENT_EDGE, START):
        over |= np.all(plain == np.asarray(colour), axis=-1)
    faint = np.abs(drawn - plain).sum(axis=-1) > 3
    labels, count = ndimage.label(faint | over, structure=np.ones((3, 3)))
    touched = set(np.unique(labels[changed])) - {0}
    assert 1 <= len(touched) <= run8.positions.shape[1], len(touched)  # at most one connected line per agent
    for i in range(run8.positions.shape[1]):
        path_len = np.hypot(np.diff(rows[:, i]), np.diff(cols[:, i])).sum()
        if path_len < 10:
            continue
        # every recorded position but the oldest (fully faded) lies on or next to a drawn pixel
        for j in range(1, k):
            rr, cc = int(round(rows[j, i])), int(round(cols[j, i]))
            window = (faint | over)[max(rr - 2, 0):rr + 3, max(cc - 2, 0):cc + 3]
            if j > 0.2 * k:
                assert window.any(), (i, j)
    # fading: segment midpoints in the newer half of the trail are drawn stronger than in the older half
    diff = np.abs(drawn - plain).sum(axis=-1).astype(float)
    diff[over] = np.nan

    def strength(js):
        vals = []
        for j in js:
            mr, mc = 0.5 * (rows[j] + rows[j + 1]), 0.5 * (cols[j] + cols[j + 1])
            for rr, cc in zip(np.round(mr).astype(int), np.round(mc).astype(int)):
                if 0 <= rr < diff.shape[0] and 0 <= cc < diff.shape[1] and not np.isnan(diff[rr, cc]):
                    vals.append(diff[rr, cc])
        return np.mean(vals)

    assert strength(range(k // 2, k)) > 1.2 * strength(range(0, k // 2))


def test_live_plot_panel_with_a_moving_cursor(run8):
    """The frame's right side holds the live plots (αH, βD, J and the moment errors on log scales, drawn
    once) and a time cursor that moves with the frame."""
    from kltaichi.render import CURSOR, OKABE_ITO

    r = FrameRenderer(run8)
    assert len(r.panels) == 2
    first, last = r.frame(0), r.frame(len(run8.t) - 1)
    for c0, c1, r0, r1 in r.panels:
        assert c0 > r.layout.col0 + r.layout.width  # beside the workspace, not over it
        region = last[r0:r1, c0:c1].astype(int)
        green = np.abs(region - np.array(OKABE_ITO["green"])).sum(axis=-1) < 60
        blue = np.abs(region - np.array(OKABE_ITO["blue"])).sum(axis=-1) < 60
        assert green.sum() + blue.sum() > 50  # the αH or ‖μ_d − μ_P‖ curve is drawn
        cols0 = np.flatnonzero(np.all(first[r0:r1, c0:c1] == CURSOR, axis=-1).sum(axis=0) > 0.8 * (r1 - r0))
        cols1 = np.flatnonzero(np.all(last[r0:r1, c0:c1] == CURSOR, axis=-1).sum(axis=0) > 0.8 * (r1 - r0))
        assert len(cols0) and len(cols1) and cols0.min() < 3 and cols1.max() > (c1 - c0) - 5


def _footprints(r, k):
    """Each agent's marker pixels in frame row k, as sets of flat indices."""
    rows, cols = r.to_pixels(np.asarray(r.tr.positions[k]))
    radii = r.marker_radii(rows, cols)
    sets = []
    for i, (rr, cc, rad) in enumerate(zip(rows, cols, radii)):
        fill_r, fill_c, edge_r, edge_c = r._triangles(int(rad))
        pr = np.round(rr).astype(int) + np.concatenate([fill_r, edge_r])
        pc = np.round(cc).astype(int) + np.concatenate([fill_c, edge_c])
        sets.append(set((pr * 100000 + pc).tolist()))
    return sets, radii


@pytest.mark.parametrize("n", [8, 50, 500])
def test_markers_are_sized_from_the_local_spacing_and_do_not_overlap(n, run8):
    """Markers take a third of each agent's nearest-neighbour distance (at least the legible minimum, at most
    the frame's largest size): on converged formations of 8, 50 and 500 agents no two share a pixel."""
    from kltaichi.render import MIN_MARKER

    if n == 8:
        tr = run8
    else:
        if n == 500:
            positions = np.load(Path(__file__).parent / "data" / "scale_500_states.npz")["positions"][-1]
        else:
            base = tiny_run("scale_500", t_end=60.0, count=50, placement="uniform", region=[5.0, 70.0, 5.0, 70.0],
                            seed=3)
            positions = base.positions[-1]
        tr = tiny_run("scale_500", t_end=0.2, positions=positions.tolist())
    r = FrameRenderer(tr)
    k = len(tr.t) - 1
    sets, radii = _footprints(r, k)
    assert radii.min() >= MIN_MARKER and radii.max() <= r.max_marker
    seen = {}
    for i, pixels in enumerate(sets):
        for q in pixels:
            assert q not in seen, f"agents {seen[q]} and {i} overlap"
            seen[q] = i
    if n == 8:
        assert radii.max() == r.max_marker  # sparse agents keep the full size


def test_robots_are_drawn_to_scale_with_their_heading():
    """Robots of radius r are discs of r·(pixels per length unit) around the pixel computed from the frame's axes
    (here independently: x right, y up), with a heading line from the centre towards θ."""
    from kltaichi.render import AGENT_EDGE

    with open(SCENARIOS / "robots_50_unicycle.toml", "rb") as f:
        d = tomllib.load(f)
    d["workspace"]["resolution"] = 100
    d["time"]["t_end"] = 0.2
    d["agents"] = {"positions": [[30.0, 40.0], [100.0, 110.0], [120.0, 30.0]]}
    d["law"]["beta"] = 0.0
    d["robots"].update(radius=3.0, heading=[0.0, 1.5707963267948966, 3.141592653589793])
    d["safety"] = {"filter": "none"}
    tr = simulate(scenario_from_dict(d))
    r = FrameRenderer(tr, size=(1280, 720))
    img = r.plot_image(0)
    ny, nx = img.shape[:2]
    scale = nx / 150.0
    radius_px = 3.0 * scale
    assert r.robot_px == pytest.approx(radius_px)
    theta = np.asarray(tr.headings[0])
    for (x, y), th in zip(np.asarray(tr.positions[0]), theta):
        row, col = (150.0 - y) / 150.0 * ny, x / 150.0 * nx  # y up: larger y is nearer the top
        inside = img[int(round(row + 0.5 * radius_px * np.sin(th + 2))), int(round(col + 0.5 * radius_px *
                                                                                   np.cos(th + 2)))]
        assert np.abs(inside.astype(int) - AGENT).sum() < 30  # filled disc
        outside = img[int(round(row)), int(round(col - np.cos(th) * (radius_px + 3)))]
        assert np.abs(outside.astype(int) - AGENT).sum() > 30  # nothing drawn beyond the radius
        tip = img[int(round(row - np.sin(th) * 0.6 * radius_px)), int(round(col + np.cos(th) * 0.6 * radius_px))]
        assert np.abs(tip.astype(int) - AGENT_EDGE).sum() < 30  # the heading line points along θ
        back = img[int(round(row + np.sin(th) * 0.6 * radius_px)), int(round(col - np.cos(th) * 0.6 * radius_px))]
        assert np.abs(back.astype(int) - AGENT).sum() < 30  # and not backwards
