"""docs/scenarios.md, generated from what the validator reads (:data:`kltaichi.scenario.SCHEMA`).

The validator records every key it is asked for, with its kind, default and constraint, as it validates. This
module validates the shipped scenarios and a few probes that take the other branches (a Gaussian placement, a
covariance-form pose, semi-axes key frames), then writes one table row per key, adding the unit and meaning from
:data:`KEY_DOCS`. A key the validator reads that KEY_DOCS does not describe is an error, so the two cannot
drift: ``python -m kltaichi.scenario_docs > docs/scenarios.md`` regenerates the file, and a test checks it.
"""

from __future__ import annotations

import copy
import sys
import tomllib

from . import scenario as S
from .catalog import directory

#: dotted key → (unit, meaning[, kind shown instead of the validator's generic "value"]).
KEY_DOCS = {
    "name": ("", "the scenario's name (default: the file name)", "string"),
    "description": ("", "one line saying what the scenario is", "string"),
    "workspace": ("", "the workspace Ω and its grid"),
    "workspace.extent": ("length", "[xmin, xmax, ymin, ymax] of Ω"),
    "workspace.resolution": ("pixels", "grid pixels along x; the pixel side is h = (xmax − xmin)/resolution"),
    "workspace.quadrature": ("", "cell-integral rule: sub-pixel (exact cuts, O(h⁵)) or midpoint (docs/model.md §2.1)"),
    "agents": ("", "the agents' start: explicit positions, or count agents placed at random"),
    "agents.positions": ("length", "explicit start points [[x, y], ...], inside Ω (excludes count)",
                         "list of [x, y] pairs"),
    "agents.count": ("agents", "number of agents placed at random (excludes positions)"),
    "agents.placement": ("", "random placement: uniform in region, or Gaussian (mean, cov) clipped to region"),
    "agents.region": ("length", "[xmin, xmax, ymin, ymax] of the start region (default: the workspace extent)"),
    "agents.mean": ("length", "mean of a Gaussian placement"),
    "agents.cov": ("length²", "covariance of a Gaussian placement"),
    "agents.seed": ("", "random seed of the placement (a sweep's repeat r adds r)"),
    "geometry": ("", "an optional corridor (thesis §5.2.2), drawn and measured against"),
    "geometry.kind": ("", "the geometry's kind"),
    "geometry.width": ("length", "the corridor's width between its walls"),
    "geometry.start": ("length", "start point of the centre-line"),
    "geometry.pieces": ("", "the centre-line's pieces, in order: lines and circular arcs",
                        "list of {kind, to[, centre]} tables"),
    "geometry.pieces[].kind": ("", "a straight line or a circular arc"),
    "geometry.pieces[].to": ("length", "end point of the piece"),
    "geometry.pieces[].centre": ("length", "centre of an arc"),
    "geometry.walls_as_obstacles": ("", "make the corridor's walls obstacles: no density on them, cells stop at "
                                    "them, agents pushed off them (docs/model.md §8)"),
    "geometry.wall_thickness": ("length", "thickness of the walls as obstacles: one value, or [left, right] of the "
                                "direction of travel", "number or [left, right]"),
    "obstacles": ("", "obstacles removed from Ω (docs/model.md §8): one [[obstacles]] table each, a polygon or a "
                  "disc; they may touch but not overlap", "array of tables"),
    "obstacles[].polygon": ("length", "a simple polygon's vertices [[x, y], ...], either orientation, not closed",
                            "list of [x, y] pairs"),
    "obstacles[].disc": ("", "a disc {centre, radius} (the integrals use its inscribed polygon, sagitta ≤ 0.01 h)"),
    "obstacles[].disc.centre": ("length", "centre of the disc"),
    "obstacles[].disc.radius": ("length", "radius of the disc"),
    "target": ("", "the target density φ_d and its motion (docs/model.md §1, §7, §8)"),
    "target.kind": ("", "one Gaussian: static (start only), linear (start → end), path (along the corridor) or "
                    "keyframes; mixture (components) or image (file or frames), docs/model.md §8"),
    "target.components": ("", "mixture: one [[target.components]] per Gaussian, each a weight and a Gaussian "
                          "target's keys (kind static, linear, path or keyframes)", "array of tables"),
    "target.components[].weight": ("", "the component's weight w_k (the weights are normalised to sum 1)"),
    "target.components[].kind": ("", "the component's schedule, as target.kind for one Gaussian"),
    "target.components[].start": ("", "the component at t0, as target.start"),
    "target.components[].start.mean": ("length", "μ_k at t0"),
    "target.components[].start.sigma_x": ("length", "standard deviation along x"),
    "target.components[].start.sigma_y": ("length", "standard deviation along y"),
    "target.components[].start.rho": ("", "correlation, strictly between −1 and 1"),
    "target.components[].start.cov": ("length²", "Σ_k, instead of sigma_x, sigma_y, rho"),
    "target.components[].end": ("", "the component at t0 + duration (linear), as target.end"),
    "target.components[].end.mean": ("length", "μ_k at the end"),
    "target.components[].end.sigma_x": ("length", "standard deviation along x at the end"),
    "target.components[].end.sigma_y": ("length", "standard deviation along y at the end"),
    "target.components[].end.rho": ("", "correlation at the end"),
    "target.components[].end.cov": ("length²", "Σ_k at the end, instead of the sigmas"),
    "target.components[].duration": ("s", "time from t0 to the end (linear)"),
    "target.components[].t0": ("s", "start time of the component's motion"),
    "target.file": ("", "image: a PNG (grey levels, top row at ymax) or .npy (row 0 at ymin) density, relative to the "
                    "scenario file (excludes frames)", "file name"),
    "target.region": ("length", "image: [xmin, xmax, ymin, ymax] the image is stretched over (default: Ω); bilinear "
                      "between texel centres, zero outside, normalised to mass 1 over Ω"),
    "target.frames": ("", "image: at least two [[target.frames]] (t, file), linear in t between them "
                      "(excludes file)", "array of tables"),
    "target.frames[].t": ("s", "time of the frame"),
    "target.frames[].file": ("", "the frame's image, as target.file", "file name"),
    "target.start": ("", "the target at t0 (static, linear): mean and sigma_x, sigma_y, rho, or cov"),
    "target.start.mean": ("length", "μ_d"),
    "target.start.sigma_x": ("length", "standard deviation along x"),
    "target.start.sigma_y": ("length", "standard deviation along y"),
    "target.start.rho": ("", "correlation, strictly between −1 and 1"),
    "target.start.cov": ("length²", "Σ_d, instead of sigma_x, sigma_y, rho"),
    "target.end": ("", "the target at t0 + duration (linear), as target.start"),
    "target.end.mean": ("length", "μ_d at the end"),
    "target.end.sigma_x": ("length", "standard deviation along x at the end"),
    "target.end.sigma_y": ("length", "standard deviation along y at the end"),
    "target.end.rho": ("", "correlation at the end"),
    "target.end.cov": ("length²", "Σ_d at the end, instead of the sigmas"),
    "target.duration": ("s", "time from t0 to the end (linear, path)"),
    "target.t0": ("s", "start time of the motion (before it, the target is held)"),
    "target.semi_axes": ("length", "path: semi-axes [along, across] of the confidence ellipse"),
    "target.confidence": ("", "the confidence level whose ellipse semi_axes give (path, keyframes)"),
    "target.s_start": ("length", "path: arc length along the centre-line at t0"),
    "target.s_end": ("length", "path: arc length at t0 + duration"),
    "target.interpolation": ("", "keyframes: constant speed per leg, or smoothstep (at rest at every key frame)"),
    "target.keyframes": ("", "keyframes: at least two [[target.keyframes]], in increasing time",
                         "array of tables"),
    "target.keyframes[].t": ("s", "time of the key frame"),
    "target.keyframes[].mean": ("length", "μ_d at t"),
    "target.keyframes[].sigma_x": ("length", "standard deviation along x (or give semi_axes)"),
    "target.keyframes[].sigma_y": ("length", "standard deviation along y"),
    "target.keyframes[].rho": ("", "correlation"),
    "target.keyframes[].semi_axes": ("length", "semi-axes [a, b] of the confidence ellipse (or give the sigmas)"),
    "target.keyframes[].angle": ("degrees", "direction of the a axis from +x, counter-clockwise"),
    "law": ("", "the control law and its weights (docs/model.md §4, §5)"),
    "law.kind": ("", "autonomous (4.28, static targets) or non-autonomous (4.30–4.31)"),
    "law.alpha": ("1/length² (J units)", "weight α of the coverage metric H"),
    "law.beta": ("", "weight β of the KL divergence D"),
    "law.gain": ("1/s", "tracking gain k"),
    "law.u_max": ("length/s", "speed limit (omit for none)"),
    "law.gradient_floor": ("J²/length²", "floor on Σ_j ‖∂J/∂p_j‖² in the drift term"),
    "time": ("", "the time steps"),
    "time.dt": ("s", "explicit-Euler step Δt (the thesis's 0.2)"),
    "time.t_end": ("s", "end time"),
    "time.substeps": ("", "explicit-Euler sub-steps of Δt/substeps per recorded step"),
    "robots": ("", "robots, not points: radius, model, measurement noise (docs/model.md §9)"),
    "robots.radius": ("length", "robot radius r; robots collide when closer than 2r (0 = points)"),
    "robots.model": ("", "single-integrator (ṗ = u) or unicycle (ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω)"),
    "robots.lookahead": ("length", "unicycle: the law steers the point ℓ ahead of each robot (eq. 9.3)"),
    "robots.v_max": ("length/s", "unicycle: forward speed limit, −v_max ≤ v ≤ v_max"),
    "robots.omega_max": ("rad/s", "unicycle: turn rate limit, −omega_max ≤ ω ≤ omega_max"),
    "robots.heading": ("rad", "unicycle: start heading of every robot, one per robot (a list), or \"random\" "
                       "(from agents.seed)", "number, list of numbers or \"random\""),
    "robots.position_noise": ("length", "σ of the positions the law measures, p̂ = p + N(0, σ²I) per step"),
    "safety": ("", "the safety filter between the law and the integrator (docs/model.md §9, eq. 9.2)"),
    "safety.filter": ("", "none, centralised (one sparse QP per step, OSQP) or decentralised (a QP per robot)"),
    "safety.gamma": ("1/s", "barrier rate γ, at most 1/h with h = dt/substeps (default 1/h)"),
    "safety.range": ("length", "sensing range of the pair constraints (default 2R + 2·U·h, the least that is safe)"),
    "output": ("", "what a run writes"),
    "output.video": ("", "write animation.mp4"),
    "output.fps": ("frames/s", "frames per second of the video"),
    "output.every": ("steps", "simulation steps per video frame"),
    "output.figures": ("", "write the figure set"),
    "output.record_every": ("steps", "record the per-agent series every k-th step (scalars: every step)"),
    "output.checkpoint_every": ("steps", "steps between checkpoints (default: about every 10 s of wall time)"),
}

#: Scenarios (besides the shipped ones) that take the validator's other branches.
def _probes(shipped: dict) -> list[dict]:
    multi = copy.deepcopy(shipped["thesis_5_2_1_multi"])
    gaussian = copy.deepcopy(multi)
    gaussian["agents"] = {"count": 10, "placement": "gaussian", "mean": [40.0, 40.0],
                          "cov": [[50.0, 5.0], [5.0, 40.0]], "region": [0.0, 150.0, 0.0, 150.0], "seed": 1}
    cov_form = copy.deepcopy(multi)
    cov_form["target"]["start"] = {"mean": [30.0, 75.0], "cov": [[256.0, 0.0], [0.0, 256.0]]}
    cov_form["target"]["end"] = {"mean": [80.0, 75.0], "cov": [[484.0, 0.0], [0.0, 100.0]]}
    obstacle = copy.deepcopy(shipped["warehouse_obstacles"])
    obstacle["obstacles"] = [{"disc": {"centre": [75.0, 140.0], "radius": 4.0}}]
    obstacle["target"]["components"][0]["start"] = {"mean": [55.0, 85.0], "cov": [[400.0, 0.0], [0.0, 500.0]]}
    obstacle["target"]["components"][1] = {"weight": 0.4, "kind": "linear", "duration": 10.0,
                                           "start": {"mean": [100.0, 60.0], "cov": [[300.0, 0.0], [0.0, 300.0]]},
                                           "end": {"mean": [105.0, 60.0], "cov": [[300.0, 0.0], [0.0, 300.0]]}}
    frames = copy.deepcopy(shipped["image_density"])
    del frames["target"]["file"]
    frames["target"]["frames"] = [{"t": 0.0, "file": "data/letter_k.png"}, {"t": 10.0, "file": "data/letter_k.png"}]
    return [gaussian, cov_form, obstacle, frames]


def collect() -> dict:
    """The validator's table after validating the shipped scenarios and the probes."""
    root = directory()
    shipped = {p.stem: tomllib.loads(p.read_text()) for p in sorted(root.glob("*.toml"))}
    before = dict(S.SCHEMA)  # what this process validated so far stays, but the docs depend only on these
    S.SCHEMA.clear()
    try:
        for name, data in shipped.items():
            S.scenario_from_dict(data, name=name, base=root)
        for data in _probes(shipped):
            S.scenario_from_dict(data, base=root)
        return dict(S.SCHEMA)
    finally:
        for key, value in before.items():
            S.SCHEMA.setdefault(key, value)


def render() -> str:
    """docs/scenarios.md as text; a ValueError if a key the validator reads has no entry in KEY_DOCS."""
    schema = collect()
    undocumented = sorted(set(schema) - set(KEY_DOCS))
    if undocumented:
        raise ValueError(f"scenario keys without documentation in kltaichi.scenario_docs.KEY_DOCS: {undocumented}")
    lines = ["# Scenario keys", "",
             "Generated by `python -m kltaichi.scenario_docs` from what the validator reads "
             "(`kltaichi/scenario.py`); do not edit by hand. Every key, its type, unit, default and constraint. "
             "Lengths are in workspace units and times in seconds. The model behind the keys is "
             "[docs/model.md](model.md); the shipped files in `scenarios/` show each in use.", ""]
    sections = {}
    for key in schema:
        head = key.split(".")[0].split("[")[0]
        sections.setdefault("top level" if "." not in key and schema[key]["kind"] != "section" else head,
                            []).append(key)
    order = ["top level", "workspace", "agents", "geometry", "obstacles", "target", "law", "time", "output"]
    for top in sorted(sections, key=lambda k: order.index(k) if k in order else len(order)):
        lines += [f"## `[{top}]`" if top != "top level" else "## Top level", "",
                  "| key | type | unit | default | needed | meaning |", "|---|---|---|---|---|---|"]
        for key in sorted(sections[top], key=lambda k: (k.count("."), k) if k == top else (1, k)):
            entry, doc = schema[key], KEY_DOCS[key]
            kind = doc[2] if len(doc) > 2 else entry["kind"]
            if entry.get("constraint"):
                kind += f", {entry['constraint']}"
            default = entry["default"]
            if key in ("name", "agents.region") or default is None or kind == "section":
                default = "—" if key not in ("name", "agents.region") else "see meaning"
            else:
                default = f"`{S._toml_value(default)}`"
            needed = "yes" if entry["required"] else "no"
            lines.append(f"| `{key}` | {kind} | {doc[0] or '—'} | {default} | {needed} | {doc[1]} |")
        lines.append("")
    lines += ["\"needed: yes\" means the key must be there when its section or form is used (for example "
              "`target.end` for a linear target, `semi_axes` for a semi-axes key frame).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.stdout.write(render())
