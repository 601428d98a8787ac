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


def _changes(image):
    """Pixels whose value differs from the next one to the right or below (how frames mark cell boundaries
    and contours), written out independently of the renderer."""
    out = np.zeros(image.shape, bool)
    out[:, :-1] |= image[:, :-1] != image[:, 1:]
    out[:-1, :] |= image[:-1, :] != image[1:, :]
    return out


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
    edge = _changes(labels)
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
    from cli_runner import cli

    run8.save(tmp_path / "run")
    res = cli("render", tmp_path / "run", "--every", "5", "--quiet")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "run" / "animation.mp4").stat().st_size > 1000
    res = cli("figures", tmp_path / "run")
    assert res.returncode == 0, res.stderr
    assert all((tmp_path / "run" / f"{name}.png").exists() for name in FIGURES)


def test_render_size_option_takes_any_even_size_within_limits(run8, tmp_path):
    from cli_runner import cli

    run8.save(tmp_path / "run")
    for bad, message in (("1001x562", "must be even numbers"), ("100x100", "from 320x240 to 3840x2160"),
                         ("big", "must look like 1280x720")):
        res = cli("render", tmp_path / "run", "--size", bad)
        assert res.returncode == 2 and message in res.stderr, res.stderr
        assert not (tmp_path / "run" / "animation.mp4").exists()
    res = cli("render", "--help")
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

    tr = _three_robots(3.0, heading=[0.0, 1.5707963267948966, 3.141592653589793], lookahead=1.0)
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


def _trail_reference(shape, positions, times, k, trail_seconds, extent, nx, ny, frame_height):
    """The trail overlay written out, sample by sample (docs of FrameRenderer._trails): each agent's segments
    over the last ``trail_seconds`` sampled at ≤ ½ pixel, each sample's opacity 0.9(1 − age/trail_seconds)
    splatted bilinearly from four points ±half a line width around it, the largest weight kept per pixel,
    then ×1.8 (at most 1) as the blend of the trail colour over the image."""
    import math

    from kltaichi.render import TRAIL

    xmin, xmax, ymin, ymax = extent
    cover = np.zeros(shape[:2], np.float32)
    lo = next(j for j in range(len(times)) if times[j] >= times[k] - trail_seconds)
    if k - lo < 1:
        return cover
    half = 0.5 * max(1.0, round(frame_height / 720))
    for i in range(positions.shape[1]):
        for j in range(lo, k):
            (x0, y0), (x1, y1) = positions[j, i], positions[j + 1, i]
            r0, c0 = (ymax - y0) / (ymax - ymin) * ny, (x0 - xmin) / (xmax - xmin) * nx
            r1, c1 = (ymax - y1) / (ymax - ymin) * ny, (x1 - xmin) / (xmax - xmin) * nx
            a0, a1 = (times[k] - times[j]) / trail_seconds, (times[k] - times[j + 1]) / trail_seconds
            m = max(1, math.ceil(2 * max(abs(r1 - r0), abs(c1 - c0))))
            for q in range(m):
                f = q / m
                R, C = r0 + f * (r1 - r0) - 0.5, c0 + f * (c1 - c0) - 0.5
                alpha = 0.9 * min(max(1.0 - (a0 + f * (a1 - a0)), 0.0), 1.0)
                for orr in (-half, half):
                    for occ in (-half, half):
                        fr, fc = math.floor(R + orr), math.floor(C + occ)
                        wr, wc = R + orr - fr, C + occ - fc
                        for dr, dc, w in ((0, 0, (1 - wr) * (1 - wc)), (1, 0, wr * (1 - wc)), (0, 1, (1 - wr) * wc),
                                          (1, 1, wr * wc)):
                            rr, cc = fr + dr, fc + dc
                            if 0 <= rr < shape[0] and 0 <= cc < shape[1]:
                                cover[rr, cc] = max(cover[rr, cc], np.float32(w * alpha))
    return np.minimum(cover * 1.8, 1.0)


@pytest.mark.parametrize("size, trail_seconds, k", [((1280, 720), 1.0, 10), ((1280, 720), 5.0, 6),
                                                    ((1920, 1080), 0.8, 9), ((1280, 720), 0.5, 0)])
def test_trails_against_a_written_out_overlay(run8, size, trail_seconds, k):
    """The trail pixels, blended over a uniform grey, equal the written-out overlay to within one grey level."""
    from kltaichi.render import TRAIL

    r = FrameRenderer(run8, size=size, trails=True, trail_seconds=trail_seconds)
    grey = np.full((r.ny, r.nx, 3), 200, np.uint8)
    img = grey.copy()
    r._trails(img, k)
    cover = _trail_reference(img.shape, np.asarray(run8.positions), np.asarray(run8.t_agents), k, trail_seconds,
                             run8.scenario.workspace.extent, r.nx, r.ny, size[1])[..., None]
    expected = (grey * (1 - cover) + np.asarray(TRAIL, np.float32) * cover).astype(np.uint8)
    assert np.abs(img.astype(int) - expected.astype(int)).max() <= 1
    if k > 0:
        assert (cover > 0.5).sum() > 20  # a visible line, not an empty overlay compared with an empty one


@pytest.mark.parametrize("radius", [2.0, 3.5, 6.2])
def test_disc_offsets_are_the_disc_and_its_rim(radius):
    """_disc_offsets: every offset within ``radius`` of the centre, split into the one-pixel rim
    (radius − 1 < d ≤ radius) and the inside, each pixel once."""
    from kltaichi.render import _disc_offsets

    fill_r, fill_c, rim_r, rim_c = _disc_offsets(radius)
    span = range(-int(radius) - 2, int(radius) + 3)
    want_fill = {(a, b) for a in span for b in span if np.hypot(a, b) <= radius - 1.0}
    want_rim = {(a, b) for a in span for b in span if radius - 1.0 < np.hypot(a, b) <= radius}
    assert set(zip(fill_r.tolist(), fill_c.tolist())) == want_fill and len(fill_r) == len(want_fill)
    assert set(zip(rim_r.tolist(), rim_c.tolist())) == want_rim and len(rim_r) == len(want_rim)


def _decode(path):
    import imageio.v2 as imageio

    reader = imageio.get_reader(path, format="FFMPEG")
    meta = reader.get_meta_data()
    frames = np.stack([f for f in reader])
    reader.close()
    return frames, meta


def test_render_video_defaults(run8, tmp_path, capsys):
    """The documented defaults: 30 fps, every record row, 1280×720, H.264 in yuv420p, no trails, no tinted
    cells, a progress line naming the file; the file lands in a directory created for it, and the frames are
    the renderer's (to within the codec's error, away from where trails or tints would change them)."""
    path = tmp_path / "nested" / "dir" / "anim.mp4"
    stats = render_video(run8, path)
    frames, meta = _decode(path)
    n = len(run8.agent_steps)
    assert frames.shape == (n, 720, 1280, 3)
    assert meta["fps"] == pytest.approx(30.0) and meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert stats["frames"] == n and stats["size"] == "1280x720" and stats["fps"] == pytest.approx(n / stats["seconds"])
    assert "rendering anim.mp4" in capsys.readouterr().err
    # the encoder's settings, as x264 records them in the stream: constant quality 20, the veryfast preset
    settings = path.read_bytes().split(b"x264 - core", 1)[1][:2000]
    assert b" crf=20.0 " in settings and b" subme=2 " in settings and b" ref=1 " in settings
    k = n - 1
    plain = FrameRenderer(run8).frame(k).astype(int)
    for other in (FrameRenderer(run8, trails=True).frame(k), FrameRenderer(run8, tint_cells=True).frame(k)):
        differs = np.abs(other.astype(int) - plain).sum(axis=-1) > 120
        assert differs.sum() > 100
        got = frames[k].astype(int)[differs]
        assert np.abs(got - plain[differs]).mean() < np.abs(got - other.astype(int)[differs]).mean() / 3


@pytest.mark.parametrize("size", [(1281, 720), (1280, 721), (7, 9)])
def test_odd_frame_sizes_are_refused(run8, tmp_path, size):
    with pytest.raises(ValueError, match=r"frame size must be even for yuv420p, got \(\d+, \d+\)"):
        render_video(run8, tmp_path / "x.mp4", size=size, progress=False)
    assert not (tmp_path / "x.mp4").exists()


def test_render_video_options_reach_the_frames(tmp_path):
    """A size whose height (182) is even but not a multiple of 16 (nor of 3) is kept as it is; ``every`` thins the rows;
    ``trails`` and ``trail_seconds`` (on a run longer than the default 8 s) reach the renderer; fps is
    recorded."""
    tr = tiny_run(t_end=12.0, resolution=64)
    path = tmp_path / "opts.mp4"
    stats = render_video(tr, path, fps=12, every=3, size=(320, 182), trails=True, trail_seconds=10.0, progress=False)
    frames, meta = _decode(path)
    rows = list(range(0, len(tr.agent_steps), 3))
    assert frames.shape == (len(rows), 182, 320, 3) and stats["frames"] == len(rows)
    assert meta["fps"] == pytest.approx(12.0)
    k = rows[-1]
    want = FrameRenderer(tr, size=(320, 182), trails=True, trail_seconds=10.0, every=3).frame(k).astype(int)
    short = FrameRenderer(tr, size=(320, 182), trails=True, trail_seconds=8.0, every=3).frame(k).astype(int)
    differs = np.abs(want - short).sum(axis=-1) > 60
    assert differs.sum() > 5
    got = frames[-1].astype(int)[differs]
    assert np.abs(got - want[differs]).mean() < np.abs(got - short[differs]).mean()


def test_render_video_trail_default_tint_and_quiet(capsys, tmp_path):
    """With trails on, the default trail is 8 s long; tint_cells reaches the renderer; progress=False prints
    nothing."""
    tr = tiny_run(t_end=12.0, resolution=64)
    size = (320, 182)
    path = tmp_path / "trails.mp4"
    render_video(tr, path, every=6, size=size, trails=True, progress=False)
    frames, _ = _decode(path)
    assert capsys.readouterr().err == ""
    k = list(range(0, len(tr.agent_steps), 6))[-1]
    eight = FrameRenderer(tr, size=size, trails=True, trail_seconds=8.0, every=6).frame(k).astype(int)
    nine = FrameRenderer(tr, size=size, trails=True, trail_seconds=9.0, every=6).frame(k).astype(int)
    differs = np.abs(eight - nine).sum(axis=-1) > 20  # the faded tail: opacity 0.9(1 − age/8) vs 0.9(1 − age/9)
    assert differs.sum() > 5
    got = frames[-1].astype(int)[differs]
    assert np.abs(got - eight[differs]).mean() < np.abs(got - nine[differs]).mean()
    tinted = tmp_path / "tint.mp4"
    render_video(tr, tinted, every=6, size=size, tint_cells=True, progress=False)
    frames, _ = _decode(tinted)
    plain = FrameRenderer(tr, size=size, every=6).frame(k).astype(int)
    tint = FrameRenderer(tr, size=size, tint_cells=True, every=6).frame(k).astype(int)
    differs = np.abs(plain - tint).sum(axis=-1) > 60
    assert differs.sum() > 100
    got = frames[-1].astype(int)[differs]
    assert np.abs(got - tint[differs]).mean() < np.abs(got - plain[differs]).mean() / 3


def test_a_failing_encoder_raises_its_error_and_leaves_no_file(run8, tmp_path, monkeypatch):
    """An error in the encoder thread is raised in the caller as it was (not swallowed, not a hang), and no
    partial file is left behind."""
    import imageio.v2 as imageio

    real = imageio.get_writer

    class Broken:
        def __init__(self, *a, **k):
            self.inner = real(*a, **k)

        def append_data(self, frame):
            raise OSError("disk full (simulated)")

        def close(self):
            self.inner.close()

    monkeypatch.setattr(imageio, "get_writer", Broken)
    with pytest.raises(OSError, match="disk full"):
        render_video(run8, tmp_path / "broken.mp4", size=(320, 182), progress=False)
    assert list(tmp_path.iterdir()) == []


def _three_robots(radius, heading=(0.3, 2.0, -2.6), lookahead=None):
    """Three unicycle robots of ``radius`` at fixed places and headings, a 0.2 s run without a filter."""
    with open(SCENARIOS / "robots_50_unicycle.toml", "rb") as f:
        d = tomllib.load(f)
    d["workspace"]["resolution"] = 100
    d["time"]["t_end"] = 0.2
    d["agents"] = {"positions": [[30.0, 40.0], [100.0, 110.0], [120.0, 30.0]]}
    d["law"]["beta"] = 0.0
    d["robots"].update(radius=radius, lookahead=min(1.0, radius) if lookahead is None else lookahead,
                       heading=list(heading))
    d["safety"] = {"filter": "none"}
    return simulate(scenario_from_dict(d))


@pytest.fixture(scope="module")
def robots3():
    return _three_robots(3.0)


@pytest.fixture(scope="module")
def robots_tiny():
    return _three_robots(0.3)  # under 2 px at 1280 × 720: drawn at the 2 px minimum


@pytest.mark.parametrize("fixture, size", [("robots3", (1280, 720)), ("robots3", (1920, 1080)),
                                           ("robots3", (640, 360)), ("robots_tiny", (1280, 720))])
def test_robot_discs_and_heading_lines_written_out(request, fixture, size):
    """Each robot's pixels, stamped on a blank image, equal the written-out drawing: the disc (offsets within
    R px of the centre's nearest pixel; its one-pixel rim in the edge colour), then the heading line, max(3,
    ⌈R⌉ + 1) evenly spaced points from the centre to the rim along θ (y up), each a square of side
    max(1, round(R/4)) pixels."""
    import math

    from kltaichi.render import AGENT_EDGE

    robots3 = request.getfixturevalue(fixture)
    r = FrameRenderer(robots3, size=size)
    R = r.robot_px
    x0, x1, y0, y1 = robots3.scenario.workspace.extent
    p = np.asarray(robots3.positions[0])
    theta = np.asarray(robots3.headings[0])
    rows, cols = (y1 - p[:, 1]) / (y1 - y0) * r.ny, (p[:, 0] - x0) / (x1 - x0) * r.nx
    got = np.zeros((r.ny, r.nx, 3), np.uint8)
    r._robots(got, 0, rows, cols)
    want = np.zeros_like(got)
    span = range(-math.ceil(R) - 1, math.ceil(R) + 2)
    for row, col, th in zip(rows, cols, theta):
        cr, cc = int(np.round(row)), int(np.round(col))
        for a in span:
            for b in span:
                d = math.hypot(a, b)
                if d <= R:
                    want[cr + a, cc + b] = AGENT if d <= R - 1 else AGENT_EDGE
    width = max(1, round(R / 4))
    offs = [o - (width - 1) // 2 for o in range(width)]
    for row, col, th in zip(rows, cols, theta):
        m = max(3, math.ceil(R) + 1)
        for q in range(m):
            s = q / (m - 1)
            pr, pc = int(np.round(row - math.sin(th) * R * s)), int(np.round(col + math.cos(th) * R * s))
            for a in offs:
                for b in offs:
                    want[pr + a, pc + b] = AGENT_EDGE
    # lines wider than one pixel, one pixel wide, and the smallest robots (2 px) are all exercised
    assert (R > 6) == (fixture == "robots3" and size[0] >= 1280) and (R == 2.0) == (fixture == "robots_tiny")
    np.testing.assert_array_equal(got, want)


def test_glyphs_blend_each_character_into_its_cell():
    """_Glyphs.draw: character k's mask m blends the colour over the frame (f(1 − m) + c·m) in the cell at
    column col + k·width; characters without a glyph are skipped and keep their cell empty."""
    from kltaichi.render import _Glyphs

    g = _Glyphs(20)
    frame = np.full((100, 400, 3), 200, np.uint8)  # taller than row + 2 glyphs: a wrong row span shows
    text, row, col, colour = "t = 1.5Qe", 7, 11, (10, 40, 90)
    g.draw(frame, text, row, col, colour)
    want = np.full_like(frame, 200)
    for k, ch in enumerate(text):
        if ch not in g.masks:
            continue
        m = g.masks[ch][..., None]
        c0 = col + k * g.width
        want[row:row + g.height, c0:c0 + g.width] = (200 * (1 - m) + np.asarray(colour, np.float32) * m).astype(np.uint8)
    np.testing.assert_array_equal(frame, want)
    assert "Q" not in g.masks and (frame != 200).any()


@pytest.mark.parametrize("size", [(1280, 720), (960, 540)])
def test_frame_composition_written_out(run8, size):
    """FrameRenderer.frame(k): the background, the plot image in the layout's rectangle, the four caption lines
    (t, H, D, J) one glyph height apart from (0.255 H, col0 + width + 0.035 W), and in each live panel a
    cursor max(1, round(H/480)) px wide at the column of t between the record's first and last times."""
    from kltaichi.render import CURSOR

    r = FrameRenderer(run8, size=size)
    W, H = size
    L = r.layout
    for k in (0, 4, len(run8.t) - 1):
        got = r.frame(k)
        want = r.background.copy()
        h, w = min(r.ny, L.height), min(r.nx, L.width)
        want[L.row0:L.row0 + h, L.col0:L.col0 + w] = r.plot_image(k)[:h, :w]
        s = r.steps[k]
        lines = [f"t = {run8.t[s]:.2f} s", f"H = {run8.H[s]:.5g}", f"D = {run8.D[s]:.4e}", f"J = {run8.J[s]:.5g}"]
        for i, line in enumerate(lines):
            r.glyphs.draw(want, line, int(0.255 * H) + i * r.glyphs.height, L.col0 + L.width + int(0.035 * W))
        t0, t1 = float(run8.t[0]), float(run8.t[-1])
        for c0, c1, r0, r1 in r.panels:
            c = min(max(int(round(c0 + (float(run8.t[s]) - t0) / (t1 - t0) * (c1 - c0))), c0), c1 - 1)
            want[r0:r1, c:c + max(1, round(H / 480))] = CURSOR
        np.testing.assert_array_equal(got, want, err_msg=f"row {k}")
    assert len(r.panels) >= 1


@pytest.mark.parametrize("case", ["slow", "one_segment", "borders"])
def test_trails_against_a_written_out_overlay_synthetic(run8, case):
    """Trails of made-up paths against the written-out overlay: agents creeping by less than half a pixel per
    row (one sample per segment), a window holding a single segment, and paths along and just outside the
    image's borders (the splat clipped to the image, never wrapped)."""
    from types import SimpleNamespace

    from kltaichi.render import TRAIL

    r = FrameRenderer(run8, size=(1280, 720), trails=True)
    x0, x1, y0, y1 = run8.scenario.workspace.extent
    T = 12
    times = np.arange(T) * 0.5
    steps = np.arange(T)[:, None]
    if case == "slow":
        px = (x1 - x0) / r.nx
        pos = np.stack([np.column_stack([50.0 + 0.3 * px * steps[:, 0], 60.0 + 0.1 * px * steps[:, 0]]),
                        np.column_stack([90.0 - 0.45 * px * steps[:, 0], 80.0 + 0.0 * steps[:, 0]])], axis=1)
        trail_seconds, k = 8.0, T - 1
    elif case == "one_segment":
        pos = np.stack([np.column_stack([40.0 + 3.0 * steps[:, 0], 50.0 + 2.0 * steps[:, 0]])], axis=1)
        trail_seconds, k = 0.7, 7  # times ≥ 3.5 − 0.7: rows 6 and 7 only
    else:
        along = np.linspace(x0, x1, T)
        pos = np.stack([np.column_stack([along, np.full(T, y1)]),  # the top edge
                        np.column_stack([np.full(T, x0), np.linspace(y1, y0, T)]),  # the left edge
                        np.column_stack([along[::-1], np.full(T, y0 - 0.1)])], axis=1)  # just below the bottom
        trail_seconds, k = 10.0, T - 1
    r.tr = SimpleNamespace(t_agents=times, positions=pos)
    r.trail_seconds = trail_seconds
    grey = np.full((r.ny, r.nx, 3), 200, np.uint8)
    img = grey.copy()
    r._trails(img, k)
    cover = _trail_reference(img.shape, pos, times, k, trail_seconds, (x0, x1, y0, y1), r.nx, r.ny, 720)[..., None]
    expected = (grey * (1 - cover) + np.asarray(TRAIL, np.float32) * cover).astype(np.uint8)
    assert np.abs(img.astype(int) - expected.astype(int)).max() <= 1
    assert (cover > 0.1).sum() > 3


def _bare_plot_image(r, k, tint=False):
    """plot_image(k) with the overlays (ellipses, walls, rings, markers) switched off and the labels computed
    independently (k-d tree on the pixel centres, y up): what is left is the density shading, the contour
    lines, the cell boundaries and the tint."""
    from scipy.spatial import cKDTree

    x0, x1, y0, y1 = r.extent
    h = (x1 - x0) / r.nx
    xs = x0 + (np.arange(r.nx) + 0.5) * h
    ys = y1 - (np.arange(r.ny) + 0.5) * h  # image rows from the top
    X, Y = np.meshgrid(xs, ys)
    p = np.asarray(r.tr.positions[k])
    _, lab = cKDTree(p).query(np.column_stack([X.ravel(), Y.ravel()]))
    lab = lab.reshape(r.ny, r.nx)
    r._curve = lambda *a, **kw: None
    r._stamp = lambda *a, **kw: None
    if not tint:
        r.labels = lambda k: lab
    return r.plot_image(k), X, Y, lab


@pytest.fixture(scope="module")
def tilted():
    """A short run towards a correlated target (ρ = 0.6), so that the Mahalanobis cross term matters."""
    with open(SCENARIOS / "thesis_5_2_1_multi.toml", "rb") as f:
        d = tomllib.load(f)
    d["workspace"]["resolution"] = 100
    d["time"]["t_end"] = 1.0
    d["target"]["start"]["rho"] = 0.6
    d["target"]["end"]["rho"] = 0.5
    return simulate(scenario_from_dict(d))


@pytest.mark.parametrize("fixture", ["run8", "tilted"])
def test_plot_image_layers_written_out(request, fixture):
    """The frame's background: each pixel shaded by its quantised Mahalanobis² (4096 bins over [0, 40), the
    'Blues' map at 0.04 + 0.56 exp(−m²/2) of the bin's centre), contour pixels where the 25/50/75 % band changes
    to the right or below, cell boundaries where the label changes to the right or below."""
    import matplotlib

    from kltaichi.geometry import confidence_radius2
    from kltaichi.render import BOUNDARY, TARGET

    run8 = request.getfixturevalue(fixture)
    r = FrameRenderer(run8, size=(960, 540))
    k = len(run8.t) // 2
    img, X, Y, lab = _bare_plot_image(r, k)
    s = r.steps[k]
    e = np.stack([X - run8.mu_d[s][0], Y - run8.mu_d[s][1]], axis=-1)
    m2 = np.einsum("...i,ij,...j->...", e, np.linalg.inv(run8.Sigma_d[s]), e)
    idx = np.minimum(np.floor(m2 * 4096 / 40.0), 4095).astype(int)
    centre = (idx + 0.5) * 40.0 / 4096
    shade = (255.0 * matplotlib.colormaps["Blues"](0.04 + 0.56 * np.exp(-0.5 * centre))[..., :3]).astype(np.uint8)
    band = np.searchsorted([confidence_radius2(c) for c in (0.25, 0.5, 0.75)], centre)
    contour = _changes(band)
    edge = _changes(lab)
    drawn_edge = np.all(img == np.asarray(BOUNDARY, np.uint8), axis=-1)
    assert edge.sum() > 100 and np.sum(drawn_edge != edge) <= 0.01 * edge.sum()
    contour_colour = (np.asarray(TARGET) * 0.5 + 255 * 0.5).astype(np.uint8)
    drawn_contour = np.all(img == contour_colour, axis=-1) & ~edge
    want_contour = contour & ~edge
    assert want_contour.sum() > 100 and np.sum(drawn_contour != want_contour) <= 0.03 * want_contour.sum()
    rest = ~edge & ~contour & ~drawn_contour
    diff = np.abs(img.astype(int) - shade.astype(int)).max(axis=-1)[rest]
    assert np.mean(diff <= 1) > 0.998 and diff.max() <= 3  # bin edges rounded in float32 by the renderer


def test_tinted_cells_written_out(run8):
    """With tint_cells each cell is blended towards yellow by 0.35 m_i / max_j m_j (the engine's masses, here the
    reference's), its boundary pixels untinted."""
    from kltaichi.reference import reference_integrals
    from kltaichi.render import OKABE_ITO

    k = len(run8.t) - 1
    plain, *_ = _bare_plot_image(FrameRenderer(run8, size=(640, 360)), k)
    r = FrameRenderer(run8, size=(640, 360), tint_cells=True)
    tinted, X, Y, lab = _bare_plot_image(r, k, tint=True)
    s = r.steps[k]
    mass = reference_integrals(run8.positions[k], r.extent, r.nx, run8.mu_d[s], run8.Sigma_d[s])["mass"]
    t = (mass / mass.max())[lab][..., None]
    edge = _changes(lab)
    t = t * ~edge[..., None]
    want = plain * (1 - 0.35 * t) + np.asarray(OKABE_ITO["yellow"], float) * 0.35 * t
    inside = ~edge
    for dy in (-1, 0, 1):  # away from boundaries (where label ties may differ)
        for dx in (-1, 0, 1):
            inside &= ~np.roll(np.roll(edge, dy, 0), dx, 1)
    diff = np.abs(tinted.astype(float) - want)[inside]
    assert np.mean(diff <= 1.01) > 0.999 and diff.max() <= 2.01
    from kltaichi.render import BOUNDARY

    on_edges = np.all(tinted == np.asarray(BOUNDARY, np.uint8), axis=-1)
    assert on_edges.sum() > 0.9 * np.all(plain == np.asarray(BOUNDARY, np.uint8), axis=-1).sum() > 50
    assert np.abs(tinted.astype(int) - plain.astype(int))[inside].max() > 30  # the tint is visible


def test_curve_pixels_written_out(run8):
    """_curve: each point's nearest pixel, a thickness × thickness square around it (default 2: offsets 0, 1),
    every other run of ``dash`` points when dashed."""
    r = FrameRenderer(run8, size=(640, 360))
    x0, x1, y0, y1 = r.extent
    pts = np.column_stack([np.linspace(20.0, 120.0, 60), np.linspace(30.0, 100.0, 60)])
    rows = (y1 - pts[:, 1]) / (y1 - y0) * r.ny
    cols = (pts[:, 0] - x0) / (x1 - x0) * r.nx
    for kwargs, thickness, dash in (({}, 2, 0), ({"thickness": 3}, 3, 0), ({"thickness": 4, "dash": 7}, 4, 7)):
        got = np.zeros((r.ny, r.nx, 3), np.uint8)
        r._curve(got, pts, (9, 99, 199), **kwargs)
        want = np.zeros_like(got)
        offs = [o - (thickness - 1) // 2 for o in range(thickness)]
        for q, (row, col) in enumerate(zip(rows, cols)):
            if dash and (q // dash) % 2:
                continue
            for a in offs:
                for b in offs:
                    want[int(np.round(row)) + a, int(np.round(col)) + b] = (9, 99, 199)
        np.testing.assert_array_equal(got, want, err_msg=str(kwargs))


@pytest.mark.parametrize("n", [1, 2, 3, 17, 400])
def test_nearest_neighbour_distances_against_a_kd_tree(n):
    """Each point's distance to its nearest other point, against scipy's k-d tree (inf for a lone point), for
    clustered points, duplicates and points spread more in y than in x."""
    from scipy.spatial import cKDTree

    from kltaichi.render import nearest_neighbour_distances

    rng = np.random.default_rng(n)
    pts = np.column_stack([rng.normal(0.0, 1.0, n), rng.normal(0.0, 30.0, n)])
    if n > 3:
        pts[3] = pts[1]  # a duplicate: distance 0 for both
    got = nearest_neighbour_distances(pts)
    assert got.dtype == np.float64 and got.shape == (n,)
    if n == 1:
        assert got.tolist() == [np.inf]
        return
    want = cKDTree(pts).query(pts, k=2)[0][:, 1]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)


def test_stamp_clips_at_the_image_borders(run8):
    """_stamp writes each offset pixel of each point that falls inside the image and nothing else (no wrap-around
    of negative indices), at all four borders."""
    r = FrameRenderer(run8, size=(640, 360))
    img = np.zeros((40, 50, 3), np.uint8)
    rows = np.array([0.2, 39.4, 20.0, -0.6, 10.0])
    cols = np.array([0.4, 49.2, -1.0, 25.0, 50.4])
    dr, dc = np.meshgrid(np.arange(-2, 3), np.arange(-2, 3))
    r._stamp(img, rows, cols, dr.ravel(), dc.ravel(), (1, 2, 3))
    want = np.zeros_like(img)
    for row, col in zip(rows, cols):
        for a in range(-2, 3):
            for b in range(-2, 3):
                rr, cc = int(np.round(row)) + a, int(np.round(col)) + b
                if 0 <= rr < 40 and 0 <= cc < 50:
                    want[rr, cc] = (1, 2, 3)
    np.testing.assert_array_equal(img, want)


def _away_from_markers(r, tr, k, shape):
    """Pixels farther than the largest marker (+3 px) from every agent at row k and every start point."""
    x0, x1, y0, y1 = r.extent
    pts = np.vstack([np.asarray(tr.positions[k]), np.asarray(tr.positions[0])])
    rows = (y1 - pts[:, 1]) / (y1 - y0) * r.ny
    cols = (pts[:, 0] - x0) / (x1 - x0) * r.nx
    R, C = np.mgrid[0:shape[0], 0:shape[1]]
    free = np.ones(shape, bool)
    for row, col in zip(rows, cols):
        free &= np.hypot(R - row, C - col) > r.max_marker + 3
    return free


def _ellipse_mask(shape, extent, mean, cov, width_px):
    """Pixels within ``width_px`` of the 95 % ellipse of (mean, cov), y up, from the Mahalanobis radius along
    each pixel's direction (an independent parametrisation: x = mean + ρ(θ)(cos θ, sin θ))."""
    ny, nx = shape
    x0, x1, y0, y1 = extent
    h = (x1 - x0) / nx
    X, Y = np.meshgrid(x0 + (np.arange(nx) + 0.5) * h, y1 - (np.arange(ny) + 0.5) * h)
    e = np.stack([X - mean[0], Y - mean[1]], axis=-1)
    dist = np.hypot(e[..., 0], e[..., 1])
    u = e / np.maximum(dist, 1e-300)[..., None]
    rho = np.sqrt(-2 * np.log(0.05) / np.einsum("...i,ij,...j->...", u, np.linalg.inv(cov), u))
    return np.abs(dist - rho) <= width_px * h


def test_ellipse_overlays_written_out(run8):
    """The target's 95 % ellipse drawn solid, max(2, round(H/300)) px thick (4 px at 1080 rows), along its whole
    length; the agents' 95 % ellipse dashed (on for 24 points, off for 24): about half of it."""
    from kltaichi.render import AGENTS_ELLIPSE, TARGET

    r = FrameRenderer(run8, size=(1920, 1080))
    k = len(run8.t) - 1
    s = r.steps[k]
    img = r.plot_image(k)
    free = _away_from_markers(r, run8, k, img.shape[:2])
    target = np.all(img == np.asarray(TARGET, np.uint8), axis=-1) & free
    near = _ellipse_mask(target.shape, r.extent, run8.mu_d[s], run8.Sigma_d[s], 2.5)
    core = _ellipse_mask(target.shape, r.extent, run8.mu_d[s], run8.Sigma_d[s], 0.5) & free
    assert target.sum() > 500 and target[~near].sum() <= 0.02 * target.sum()  # on the ellipse
    assert target[core].mean() > 0.97  # the whole ellipse, without gaps
    # 4 px thick: across the line about 4 pixels are drawn (a 1 or 2 px line would give ~1–2 or fewer)
    assert 3.3 < target.sum() / core.sum() < 5.0
    agents = np.all(img == np.asarray(AGENTS_ELLIPSE, np.uint8), axis=-1) & free
    core_p = _ellipse_mask(agents.shape, r.extent, run8.mu_P[s], run8.Sigma_P[s], 0.5) & free
    assert agents.sum() > 200 and 0.3 < agents[core_p].mean() < 0.7  # dashed
    assert 3.3 < agents.sum() / agents[core_p].sum() < 5.0  # as thick as the target's
    small = FrameRenderer(run8, size=(640, 360))  # max(2, round(H/300)) = 2 px below 450 rows
    img = small.plot_image(k)
    free = _away_from_markers(small, run8, k, img.shape[:2])
    target = np.all(img == np.asarray(TARGET, np.uint8), axis=-1) & free
    core = _ellipse_mask(target.shape, small.extent, run8.mu_d[s], run8.Sigma_d[s], 0.5) & free
    assert 1.5 < target.sum() / core.sum() < 2.8


def test_no_agents_ellipse_for_a_singular_formation(run8):
    """Σ_P singular (or not finite): no agents' ellipse is drawn; a small but regular Σ_P (det < 1) is drawn."""
    from types import SimpleNamespace

    from kltaichi.render import AGENTS_ELLIPSE

    r = FrameRenderer(run8, size=(640, 360))
    k = 2
    s = r.steps[k]
    free = None
    for sigma, drawn in ((np.array([[4.0, 2.0], [2.0, 1.0]]), False), (np.full((2, 2), np.nan), False),
                         (np.array([[0.6, 0.0], [0.0, 0.5]]), True)):
        arrays = {key: np.asarray(getattr(run8, key)) for key in ("mu_d", "Sigma_d", "mu_P", "positions")}
        sp = np.array(run8.Sigma_P, float)
        sp[s] = sigma
        r.tr = SimpleNamespace(**arrays, Sigma_P=sp, agent_steps=run8.agent_steps, arrays=run8.arrays,
                               law_positions=None)
        r.tr.arrays = {key: v for key, v in run8.arrays.items() if key != "law_positions"}
        img = r.plot_image(k)
        free = _away_from_markers(r, run8, k, img.shape[:2]) if free is None else free
        count = (np.all(img == np.asarray(AGENTS_ELLIPSE, np.uint8), axis=-1) & free).sum()
        assert (count > 10) == drawn, (sigma.tolist(), count)


def test_trails_from_the_second_row_and_walls_and_law_points():
    """Trails are drawn from the second record row on; a corridor's walls are drawn (thick + 1 px, WALL colour)
    along the corridor's walls; for unicycles the cells drawn are those of the points the law steered."""
    from kltaichi.render import WALL

    fast = tiny_run(t_end=0.6)
    with_trails = FrameRenderer(fast, size=(640, 360), trails=True).plot_image(1)
    without = FrameRenderer(fast, size=(640, 360)).plot_image(1)
    assert (np.abs(with_trails.astype(int) - without.astype(int)).sum(axis=-1) > 30).sum() > 3
    tunnel_run = tiny_run("thesis_5_2_2_tunnel", t_end=0.4)
    r = FrameRenderer(tunnel_run, size=(640, 360))
    img = r.plot_image(0)
    drawn = np.all(img == np.asarray(WALL, np.uint8), axis=-1)
    x0, x1, y0, y1 = r.extent
    walls = np.vstack(tunnel_run.scenario.geometry.corridor().walls(samples_per_unit=8.0))
    rows = (y1 - walls[:, 1]) / (y1 - y0) * r.ny
    cols = (walls[:, 0] - x0) / (x1 - x0) * r.nx
    inside = (rows >= 0) & (rows < r.ny) & (cols >= 0) & (cols < r.nx)
    hit = drawn[np.clip(np.round(rows).astype(int), 0, r.ny - 1), np.clip(np.round(cols).astype(int), 0, r.nx - 1)]
    assert inside.sum() > 100 and hit[inside].mean() > 0.9
    R, C = np.nonzero(drawn)
    d = np.min(np.hypot(R[:, None] - rows[None, inside], C[:, None] - cols[None, inside]), axis=1)
    thick = max(2, round(r.layout.height / 300)) + 1
    assert d.max() <= thick  # on the walls
    per_unit = drawn.sum() / (inside.sum() / 8.0 * r.px_per_unit)  # pixels per pixel of wall length
    assert thick - 0.8 < per_unit < thick + 1.5


def test_unicycle_cells_are_those_of_the_law_points(robots3):
    from scipy.spatial import cKDTree

    r = FrameRenderer(robots3, size=(640, 360))
    law = np.asarray(robots3.law_positions[0])
    assert np.abs(law - np.asarray(robots3.positions[0])).max() > 0.5
    x0, x1, y0, y1 = r.extent
    h = (x1 - x0) / r.nx
    X, Y = np.meshgrid(x0 + (np.arange(r.nx) + 0.5) * h, y1 - (np.arange(r.ny) + 0.5) * h)
    _, lab = cKDTree(law).query(np.column_stack([X.ravel(), Y.ravel()]))
    assert np.mean(r.labels(0) == lab.reshape(r.ny, r.nx)) > 0.999
