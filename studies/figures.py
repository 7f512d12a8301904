"""What does the foresight look like? Fig. 4 and Fig. 5 at this scale, Table 5 as a curve and one
episode of Algorithm 1 in pictures, as SVG files that any browser shows.

    python studies/figures.py --out runs/reference/figures  # Fig. 4 and Fig. 5 of the reference policy
    python studies/figures.py --log runs/reference/eval --out runs/reference/figures  # and, from an evaluation's
                              # log: Table 5's curve and the first test episode that rolled back, run again
    python studies/figures.py --show open_drawer:2 --out runs/show  # test episode 2 of Algorithm 1 as a strip
    python studies/figures.py --show close_jar:1005 --injected on --out runs/show  # under injected failures

Fig. 4 renders the current Gaussians and the foresight into a supervision view; Fig. 5 draws the
foresight of the objects against the objects observed; the strip shows per key pose the view
before, the foresight over the view after, d against tau and the decision.
"""
from __future__ import annotations

import argparse
import base64
import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from xml.sax.saxutils import escape

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import evaluate  # noqa: E402
import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402
from evaluate import (CLEAN, NOT_OBJECTS, ROW_MEANINGS, TAU_UNITS, Args, JobKey, make_jobs,  # noqa: E402
                      policy_input, run_episode, scene_cloud)

# ----------------------------------------------------------------------------------------------
# SVG, by hand: a figure that explains itself (a title, panel titles, axes with units, a legend);
# raster panels are embedded as PNG (tasks.png_bytes). Plain text that any browser shows.
# ----------------------------------------------------------------------------------------------

SVG_FONT = "Helvetica, Arial, sans-serif"
SERIES_COLOURS = ("#2850dc", "#dc2828", "#28a03c", "#f09614")  # blue, red, green, orange


def text_width(s: str, size: int = 12) -> float:
    """About how wide `s` is in px in a sans-serif font of `size` px (the layout's estimate)."""
    return 0.6 * size * len(s)


def svg_text(x: float, y: float, s: str, size: int = 12, anchor: str = "middle", rotate: bool = False,
             weight: str = "normal", color: str = "black") -> str:
    turn = f' transform="rotate(-90 {x:.1f} {y:.1f})"' if rotate else ""
    return (f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}" font-weight="{weight}" '
            f'fill="{color}"{turn}>{escape(s)}</text>')


def svg_line(x1: float, y1: float, x2: float, y2: float, color: str = "black", width: float = 1,
             dash: str = "") -> str:
    return (f'<line x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" stroke="{color}" stroke-width="{width}" '
            f'stroke-dasharray="{dash or "none"}"/>')


def svg_polyline(points: list, color: str, width: float = 2, dash: str = "") -> str:
    path = " ".join(f"{x:.1f},{y:.1f}" for x, y in points)
    return (f'<polyline points="{path}" fill="none" stroke="{color}" stroke-width="{width}" '
            f'stroke-dasharray="{dash or "none"}"/>')


def svg_circle(x: float, y: float, r: float, color: str) -> str:
    return f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r}" fill="{color}"/>'


def svg_image(x: float, y: float, image: np.ndarray, width: float, height: float) -> str:
    """An [H,W,3] uint8 raster panel as an embedded PNG, stretched to width x height px with its
    pixels kept square-edged."""
    data = base64.b64encode(tasks.png_bytes(image)).decode("ascii")
    return (f'<image x="{x:.1f}" y="{y:.1f}" width="{width:.1f}" height="{height:.1f}" preserveAspectRatio="none" '
            f'style="image-rendering:pixelated" href="data:image/png;base64,{data}"/>')


def svg_axes(box: tuple, x_ticks: list, y_ticks: list, x_title: str, y_title: str) -> list[str]:
    """A plot's frame, box = (left, top, right, bottom) in px; ticks are (px, label) pairs, the y
    ones with a grey grid line across; the axis titles below and (turned) left of it."""
    left, top, right, bottom = box
    out = []
    for y, label in y_ticks:
        out += [svg_line(left, y, right, y, "#dddddd"), svg_text(left - 6, y + 4, label, 11, "end")]
    for x, label in x_ticks:
        out += [svg_line(x, bottom, x, bottom + 4), svg_text(x, bottom + 17, label, 11)]
    out.append(f'<rect x="{left:.1f}" y="{top:.1f}" width="{right - left:.1f}" height="{bottom - top:.1f}" '
               f'fill="none" stroke="black"/>')
    out += [svg_text((left + right) / 2, bottom + 38, x_title), svg_text(left - 46, (top + bottom) / 2, y_title,
                                                                         rotate=True)]
    return out


def svg_legend(x: float, y: float, entries: list, columns: int = 1, column_width: float = 400) -> list[str]:
    """entries: (label, colour, 'line' or 'dot', dash) in rows of `columns`, 18 px apart."""
    out = []
    for n, (label, color, kind, dash) in enumerate(entries):
        ex, ey = x + (n % columns) * column_width, y + 18 * (n // columns)
        out.append(svg_line(ex, ey - 4, ex + 30, ey - 4, color, 2, dash) if kind == "line"
                   else svg_circle(ex + 15, ey - 4, 5, color))
        out.append(svg_text(ex + 38, ey, label, 12, "start"))
    return out


def svg_document(width: float, height: float, title: str, parts: list[str], subtitle: str = "") -> str:
    """A whole SVG on white: `title` in bold along the top (and as its <title>), a subtitle line
    under it when given (18 px more), then the parts."""
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
            f'viewBox="0 0 {width:.0f} {height:.0f}" font-family="{SVG_FONT}">\n<title>{escape(title)}</title>\n'
            f'<rect width="{width:.0f}" height="{height:.0f}" fill="white"/>\n'
            + "\n".join([svg_text(width / 2, 20, title, 15, weight="bold")]
                        + ([svg_text(width / 2, 38, subtitle)] if subtitle else []) + parts) + "\n</svg>\n")


def svg_image_grid(title: str, cells: list, column_titles: list, row_titles=(), cell: int = 256, notes=(),
                   legend=(), subtitle: str = "", wrap: int = 0) -> str:
    """Raster panels in rows (cells[row][column], [H,W,3] uint8 each, drawn cell x cell px), a title
    over each column, the row titles left of the rows, lines of text under each column
    (notes[column] = [(text, colour), ...]) and a legend below. With `wrap`, the columns run in
    bands of at most that many, one band under the other."""
    gap, top = 12, 54 + (18 if subtitle else 0)
    left = 16 + (7 * max(map(len, row_titles)) if row_titles else 0)
    n_cols = len(column_titles)
    band = min(wrap or n_cols, n_cols)
    n_notes = max((len(n) for n in notes), default=0)
    parts = []
    for first in range(0, max(n_cols, 1), max(band, 1)):
        columns = range(first, min(first + band, n_cols))
        x = lambda c: left + (c - first) * (cell + gap)  # noqa: E731
        parts += [svg_text(x(c) + cell / 2, top - 8, column_titles[c], 13, weight="bold") for c in columns]
        for r, row in enumerate(cells):
            y = top + r * (cell + gap)
            if row_titles:
                parts.append(svg_text(left - 8, y + cell / 2, row_titles[r], 12, "end", weight="bold"))
            parts += [svg_image(x(c), y, row[c], cell, cell) for c in columns]
        bottom = top + len(cells) * (cell + gap)
        for c in columns:
            parts += [svg_text(x(c) + cell / 2, bottom + 8 + 16 * i, s, 12, color=color)
                      for i, (s, color) in enumerate(notes[c] if c < len(notes) else [])]
        top = bottom + 16 * n_notes + 32  # the next band's column titles
    bottom += 16 * n_notes + (12 if legend else 0)
    parts += svg_legend(left, bottom + 8, legend)
    width = max([left + band * (cell + gap) + 4, text_width(title, 15) + 24, text_width(subtitle) + 24]
                + [left + 46 + text_width(label) for label, *_ in legend])
    return svg_document(width, bottom + 18 * len(legend) + 8, title, parts, subtitle)


# ----------------------------------------------------------------------------------------------
# Figures: Fig. 4 (rendered views), Fig. 5 (predicted against observed clouds), Table 5's curve,
# and one episode of Algorithm 1 in pictures (Fig. 3 at this scale)
# ----------------------------------------------------------------------------------------------

def upscale(image: np.ndarray, factor: int) -> np.ndarray:
    return image.repeat(factor, 0).repeat(factor, 1)


def to_uint8(x) -> np.ndarray:
    return (np.clip(np.asarray(x, dtype=np.float32), 0, 1) * 255).astype(np.uint8)


def scatter_image(clouds: list, colors: list, camera: sgf.Camera, size: int, background=None) -> np.ndarray:
    """Project world clouds into a camera and draw each point as a 2x2 dot, on white or on
    `background` (that camera's [H,W,3] view, enlarged to size)."""
    img = (np.full((size, size, 3), 255, np.uint8) if background is None
           else upscale(np.asarray(background, np.uint8), size // background.shape[0]).copy())
    s = size / camera.width
    for pts, col in zip(clouds, colors):
        cam = sgf.transform_points(camera.world_to_camera, pts.float())
        front = cam[:, 2] > sgf.NEAR_Z
        uv = (cam[front, :2] / cam[front, 2:]) @ camera.K[:2, :2].T + camera.K[:2, 2]
        uv = (uv.numpy() * s).astype(int)
        for du in (0, 1):
            for dv in (0, 1):
                u, v = uv[:, 0] + du, uv[:, 1] + dv
                ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
                img[v[ok], u[ok]] = col
    return img


FIG4_TASKS = ("stack_blocks", "close_jar")  # the paper's Fig. 4
FIG5_TASKS = ("open_drawer", "turn_tap")  # the paper's Fig. 5
RED, BLUE = (220, 40, 40), (40, 80, 220)  # Fig. 5 and the episode strip: the foresight, the observation


def hex_colour(rgb: tuple) -> str:
    return "#" + "".join(f"{c:02x}" for c in rgb)


def nice_ticks(top: float, most: int = 6) -> list[float]:
    """Tick values 0, step, 2 step, ... <= top, the step 1, 2, 2.5 or 5 x 10^k that gives at most `most`."""
    for k in range(math.floor(math.log10(top)) - 1, math.floor(math.log10(top)) + 2):
        for m in (1, 2, 2.5, 5):
            step = m * 10.0 ** k
            if top / step < most:
                return [n * step for n in range(int(top / step + 1e-9) + 1)]
    return [0.0, top]


def curve_svg(taus: list, series: list, names: list, unit: str, episodes: int, references: list) -> str:
    """Table 5 as a line chart: success (%, y) of each corrected condition against tau (x, linear),
    +- one standard error; series[c] = [(mean, standard error), ...] over taus, `episodes` the
    episodes behind each point; references[c] = (name, success) of the row without correction on
    the same episodes, drawn dashed in the same colour."""
    left, top, right, bottom = 70, 58, 520, 328
    x_max = 1.1 * max(taus)
    if unit.startswith("share"):
        x_max = min(x_max, max(1.0, max(taus)))  # d is a share: a tau of 1 never fires

    def px(t, p):
        return left + (right - left) * t / x_max, bottom - (bottom - top) * p / 100.0

    parts = svg_axes((left, top, right, bottom), [(px(t, 0)[0], f"{t:.3g}") for t in nice_ticks(x_max)],
                     [(px(0, p)[1], f"{p}") for p in range(0, 101, 25)], f"tau, the threshold on d ({unit})",
                     "success (%)")
    entries = []
    for ys, name, (reference, level), color in zip(series, names, references, SERIES_COLOURS):
        points = [px(t, y) for t, (y, _) in zip(taus, ys)]
        parts += [svg_polyline(points, color)] + [svg_circle(x, y, 3.5, color) for x, y in points]
        parts += [svg_line(x, px(0, y - se)[1], x, px(0, y + se)[1], color, 1.5) for (x, _), (y, se) in zip(points, ys)]
        entries.append((f"{name}: {ROW_MEANINGS.get(name, name)}", color, "line", ""))
        if not math.isnan(level):  # the row without correction ran (--self-correction both)
            parts.append(svg_line(left, px(0, level)[1], right, px(0, level)[1], color, 1.5, "6,4"))
            entries.append((f"{reference}: {ROW_MEANINGS.get(reference, reference)} ({level:.1f} %)", color, "line",
                            "6,4"))
    parts += svg_legend(left, bottom + 64, entries)
    title = "Table 5 as a curve: success against tau, seed 0"
    subtitle = f"{episodes} episodes a point; bars: +- one standard error; dashed: the same episodes without correction"
    width = max([right + 24, text_width(title, 15) + 24, text_width(subtitle) + 24]
                + [left + 46 + text_width(label) for label, *_ in entries])
    return svg_document(width, bottom + 64 + 18 * len(entries), title, parts, subtitle)


def write_fig4(args: Args, task: str, out_dir: str) -> str:
    """Fig. 4 at the first key pose of test episode 0 of `task`: the observed supervision view
    before and after, the current Gaussians and the foresight rendered into it."""
    model, cfg, vocab = train.cached_model(args.checkpoint, args.device)
    env = tasks.make(task, image_size=cfg.image_size, n_views=cfg.n_views)
    try:
        obs = env.reset(tasks.SPLIT_SEEDS["test"])
        batch = policy_input(obs, env, cfg, vocab, 0, evaluate.IGNORE_ROBOT)
        with torch.no_grad():
            a, z = model.act(batch)
            current, future = model.foresee(z, batch, a)
        after, _ = env.step(train.env_action(a))
        view = min(1, len(env.cameras) - 1)
        cam = env.cameras[view]
        g0 = {k: v[0] for k, v in current.items()}
        g1 = {k: v[0] for k, v in future.items()}
        with torch.no_grad():
            r0, r1 = (sgf.over_background(sgf.render_in_views(g, cam.K[None], cam.world_to_camera[None],
                                                              cfg.image_size, False)[0], cfg.background)
                      for g in (g0, g1))
        fig4 = svg_image_grid(f'Fig. 4 at this scale, {task}: the first key pose of test episode 0 '
                              f'("{obs["instruction"]}")',
                              [[obs["rgb"][view], to_uint8(r0), to_uint8(r1), after["rgb"][view]]],
                              [f"observed view (supervision camera {view})", "current Gaussians rendered", "foresight rendered",
                               "observed after the action"])
        path = os.path.join(out_dir, f"fig4_{task}.svg")
        with open(path, "w") as f:
            f.write(fig4)
        return path
    finally:
        env.close()


def objects_seen(obs: dict, camera: sgf.Camera) -> torch.Tensor:
    """[M,3] the front camera's points of the task's objects: its cloud without the robot, the
    table and the background."""
    points, labels = scene_cloud(obs, camera, True, labels=True)
    return points[~torch.isin(labels, torch.tensor(NOT_OBJECTS))]


def fig5_svg(task: str, frames: list) -> str:
    """Fig. 5 from one episode's frames (run_episode's on_step): at the key pose that moved the
    objects most, the foresight of the objects against the objects seen before and after the
    action, over the front views."""
    def moved(f):
        before, after = objects_seen(f["before"], f["camera"]), objects_seen(f["after"], f["camera"])
        return float(sgf.chamfer_distance(before, after)) if len(before) and len(after) else 0.0
    n = max(range(len(frames)), key=lambda k: moved(frames[k]))
    f = frames[n]
    cam, predicted = f["camera"], foresight_of_objects(f)
    size = 4 * cam.width
    cells = [[scatter_image([objects_seen(f[when], cam), predicted], [BLUE, RED], cam, size, f[when]["rgb"][0] // 2 + 128)
              for when in ("before", "after")]]
    decision = "rolled back" if f["rolled_back"] else "kept"
    notes = [[("where the objects are now", "black")],
             [(f"d = {f['d']:.3f}, tau {f['tau']:.3f}: {decision}" if not math.isinf(f["tau"])
               else f"d = {f['d']:.3f}", "black")]]
    return svg_image_grid(f"Fig. 5 at this scale, {task}: the foresight against the objects seen, key pose {n + 1}",
                          cells, ["before the action", "after the action"], notes=notes,
                          subtitle=f'"{f["before"]["instruction"]}", front camera; dots: the objects only (no robot, table or background points)',
                          legend=[("foresight: the predicted Gaussians' means of the objects (P~)", hex_colour(RED),
                                   "dot", ""),
                                  ("observed: the front camera's points of the objects (P)", hex_colour(BLUE), "dot",
                                   "")])


def write_fig5(args: Args, task: str, tau: float, out_dir: str) -> str:
    """Run test episode 0 of `task` clean, with Algorithm 1 at tau, and draw Fig. 5 from it."""
    frames = []
    run_episode(make_jobs("figure", [task], [0], 1, ["on"], tau, args, injection=CLEAN)[0], on_step=frames.append)
    path = os.path.join(out_dir, f"fig5_{task}.svg")
    with open(path, "w") as f:
        f.write(fig5_svg(task, frames))
    return path


def foresight_of_objects(frame: dict) -> torch.Tensor:
    """[K,3] the foresight's means of the task's objects: P~ without the table and background, whose
    thousand dots would hide the scene (d compares them too)."""
    labels = frame["batch"]["point_labels"][0]  # [N], one per Gaussian
    if "foresight_mask" in frame["batch"]:
        labels = labels[frame["batch"]["foresight_mask"][0]]  # [N'], as P~
    return frame["predicted"][~torch.isin(labels, torch.tensor(NOT_OBJECTS))]


STRIP_COLUMNS = 6  # key poses per band of an episode strip: six 160 px columns fit a page


def episode_strip(record: dict, frames: list, job: dict) -> str:
    """One episode of Algorithm 1 as a strip, one column per key-pose step (run_episode's on_step
    frames of `job`): the front view before, the foresight of the objects over the view after, the
    view after, d against tau and the decision; titled with the task, the instruction, the outcome,
    the detector and any failure injection."""
    cells = [[f["before"]["rgb"][0] for f in frames],
             [scatter_image([foresight_of_objects(f)], [RED], f["camera"], 2 * f["camera"].width,
                            f["after"]["rgb"][0] // 2 + 128) for f in frames],
             [f["after"]["rgb"][0] for f in frames]]
    notes = []
    for f in frames:
        if math.isinf(f["tau"]):
            comparison = f"d = {f['d']:.3f} (no rollback left)"
        else:
            comparison = f"d = {f['d']:.3f} {'>' if f['d'] > f['tau'] else '<='} tau {f['tau']:.3f}"
        lines = [(comparison, "black"), ("rolled back", "#dc2828") if f["rolled_back"] else ("kept", "#28a03c")]
        notes.append(lines + ([("simulator: failed", "#dc2828")] if f["failure"] else []))
    instruction = frames[0]["before"]["instruction"] if frames else ""
    seed = record["env_seed"] - tasks.SPLIT_SEEDS["test"]
    injected = ", ".join(f"{k.replace('_', ' ')} {job[k]}" for k in CLEAN if job[k])
    title = f'{record["task"]}, test episode {seed}: "{instruction}" - {"success" if record["success"] else "failure"}'
    subtitle = (f'{len(frames)} key poses, {record["rollbacks"]} rolled back; d: {job["detector"]} '
                f'({TAU_UNITS[job["detector"]]})' + (f"; injected: {injected}" if injected else ""))
    return svg_image_grid(title, cells, [f"key pose {n + 1}" for n in range(len(frames))],
                          ["observed before", "foresight (red) on the view after", "observed after"], cell=160,
                          notes=notes, subtitle=subtitle, wrap=STRIP_COLUMNS)


def show_episode(job: dict, out_dir: str) -> tuple[str, dict]:
    """Run one episode's job recording each step's pictures, and write its strip as
    OUT/episode_<task>_<seed>.svg."""
    frames = []
    record = run_episode(job, on_step=frames.append)
    path = os.path.join(out_dir, f"episode_{job['task']}_{job['env_seed'] - tasks.SPLIT_SEEDS['test']}.svg")
    with open(path, "w") as f:
        f.write(episode_strip(record, frames, job))
    return path, record


# ----------------------------------------------------------------------------------------------
# From an evaluation's log: Table 5's curve and the first test episode that rolled back
# ----------------------------------------------------------------------------------------------

def runs_of(log_dir: str, checkpoint: str) -> list[dict]:
    """The episodes of OUT/episodes.jsonl that `checkpoint` (by content) ran."""
    path = os.path.join(log_dir, "episodes.jsonl")
    if not os.path.exists(path):
        raise SystemExit(f"figures.py: error: --log {log_dir}: no episodes.jsonl there (run evaluate.py with that --out)")
    ours = evaluate.checkpoint_id(checkpoint)
    return [r for r in evaluate.load_done(path).values() if JobKey.parse(r["key"]).checkpoint == ours]


def settings_of(r: dict) -> JobKey:
    """The key but for its phase, row, task, seed, episode and tau (perturbation, injection, budget,
    detector, checkpoint, split): two episodes with the same settings belong to one table."""
    return dataclasses.replace(JobKey.parse(r["key"]), phase="", condition="", task="", seed=0, episode=0, tau=None)


def table5_curve(runs: list, detector: str) -> str | None:
    """Table 5's curve from the log's sweep and the test episodes run with the same settings."""
    swept = [r for r in runs if r["phase"] == "sweep"]
    if not swept:
        return None
    same = {settings_of(r) for r in swept}
    test = [r for r in runs if r["phase"] == "test" and settings_of(r) in same]
    sweep = [(t, [r for r in swept if r["tau"] == t]) for t in sorted({r["tau"] for r in swept})]
    rows = [c for c in ROW_MEANINGS if any(r["condition"] == c for r in swept + test)]
    episodes = max(r["episode"] for r in swept) + 1
    swept_rows, series, references = evaluate.sweep_summary(sweep, test, rows, episodes)
    tasks_swept = len({r["task"] for r in swept})
    return curve_svg([t for t, _ in sweep], series, swept_rows, TAU_UNITS[detector], episodes * tasks_swept, references)


def first_rollback(runs: list, args: Args) -> dict | None:
    """The job of the first test episode of Algorithm 1 that rolled back: a clean one before one with
    injected failures, and one whose rollback caught a failed step before one that did not."""
    fired = [(any(injection_of(r).values()), not any(s["rolled_back"] and s["failure"] for s in r["steps"]),
              n, r) for n, r in enumerate(runs)
             if r["phase"] == "test" and r["condition"] == "on" and r["rollbacks"] and r["perturbation"] is None]
    if not fired:
        return None
    *_, r = min(fired, key=lambda f: f[:3])
    jobs = make_jobs("test", [r["task"]], [r["seed"]], r["episode"] + 1, ["on"], r["tau"], args, injection=injection_of(r))
    return next(j for j in jobs if j["key"] == r["key"])


def injection_of(r: dict) -> dict:
    """The failure injection (CLEAN's names) an episode ran with, from its key."""
    key = JobKey.parse(r["key"])
    return {k: getattr(key, k) for k in CLEAN}


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------

@dataclass
class FigureArgs:
    checkpoint: str = train.arg("reference/weights.pt", "a train.py checkpoint or weights.pt")
    tasks: str = train.arg(",".join(FIG4_TASKS + FIG5_TASKS), "comma-separated tasks: Fig. 4 for those of "
                           "FIG4_TASKS, Fig. 5 for the others")
    log: str = train.arg("", "an evaluate.py --out folder: also Table 5's curve and the first test episode of "
                             "Algorithm 1 that rolled back, from its episodes.jsonl")
    show: str = train.arg("", "TASK:SEED: only draw test episode SEED of TASK with Algorithm 1 as a strip")
    injected: bool = train.arg(False, "--show's episode under tasks.INJECTED_FAILURES (slips and knocks)")
    tau: float | None = train.arg(None, "tau for Fig. 5 and --show; None: evaluate.fallback_tau", type=float)
    detector: str = train.arg(Args.detector, "d, as evaluate.py's --detector")
    out: str = train.arg("runs/reference/figures", "folder for the SVG files")


def parse_args(argv=None) -> FigureArgs:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    train.add_arguments(p, dataclasses.fields(FigureArgs), {f.name: f.default for f in dataclasses.fields(FigureArgs)})
    a = FigureArgs(**vars(p.parse_args(argv)))
    if a.show:
        task, sep, seed = a.show.rpartition(":")
        if not sep or not seed.isdigit():
            p.error(f"--show must be TASK:SEED with SEED a non-negative integer, e.g. close_jar:3; got {a.show!r}")
        if task not in tasks.TASKS:
            p.error(f"--show: unknown task {task!r}; valid: {', '.join(tasks.TASK_NAMES + tasks.TABLE2_TASK_NAMES)}")
    if a.detector not in evaluate.DETECTORS:
        p.error(f"--detector must be one of {', '.join(evaluate.DETECTORS)}, got {a.detector!r}")
    try:
        tasks.resolve_tasks(a.tasks)
    except ValueError as e:
        p.error(f"--tasks: {e}")
    return a


def main(argv=None) -> list[str]:
    a = parse_args(argv)
    args = dataclasses.replace(Args(), checkpoint=a.checkpoint, detector=a.detector, out=a.out, tau=a.tau,
                               **(tasks.INJECTED_FAILURES if a.injected else {}))
    _, cfg, _ = evaluate.check_checkpoint(args)
    tau, tau_source = (a.tau, "given by --tau") if a.tau is not None else evaluate.fallback_tau(args, cfg)
    os.makedirs(a.out, exist_ok=True)
    if a.show:
        task, _, seed = a.show.rpartition(":")
        job = {**make_jobs("show", [task], [0], 1, ["on"], tau, args)[0], "episode": int(seed),
               "env_seed": tasks.SPLIT_SEEDS["test"] + int(seed)}
        path, record = show_episode(job, a.out)
        print(f"{task} test episode {seed}: {'success' if record['success'] else 'failure'}, {len(record['steps'])} "
              f"key poses, {record['rollbacks']} rolled back (tau {tau:.3g}: {tau_source})")
        print(f"wrote {path}")
        return [path]
    paths = [write_fig4(args, t, a.out) if t in FIG4_TASKS else write_fig5(args, t, tau, a.out)
             for t in tasks.resolve_tasks(a.tasks)]
    if a.log:
        runs = runs_of(a.log, a.checkpoint)
        curve = table5_curve(runs, a.detector)
        if curve is not None:
            paths.append(os.path.join(a.out, "table5_curve.svg"))
            with open(paths[-1], "w") as f:
                f.write(curve)
        job = first_rollback(runs, args)
        if job is not None:
            paths.append(show_episode(job, a.out)[0])
    for path in paths:
        print(f"wrote {path}")
    return paths


if __name__ == "__main__":
    main()
