"""studies/figures.py: the SVG writer against an XML parser and a PNG decoder, Fig. 5's objects
against the scene cloud, Table 5's curve, and on a tiny checkpoint: the figures from an
evaluation's log, and --show's strip of the same episode against its record."""
from __future__ import annotations

import base64
import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import evaluate
import tasks
from run_scripts import run_until_stopped, tiny_checkpoint_path
from test_evaluate import TASK, decode_png

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "studies"))
import figures  # noqa: E402


SVG = "{http://www.w3.org/2000/svg}"


def svg_texts(text: str) -> list[str]:
    """Parse an SVG (ET raises on malformed XML) and give every <text>'s string, in order."""
    return [t.text for t in ET.fromstring(text).iter(SVG + "text")]


def test_the_svg_writer_is_well_formed_xml_with_the_titles_axes_and_legend_it_is_given():
    box = (60, 40, 300, 200)
    parts = figures.svg_axes(box, [(60, "0"), (300, "0.2")], [(200, "0"), (40, "100")], "tau <m^2> & more",
                              "success (%)")
    parts += [figures.svg_polyline([(60, 200), (300, 40)], "#2850dc")]
    parts += figures.svg_legend(60, 240, [("on: Algorithm 1", "#2850dc", "line", ""), ("dots", "#dc2828", "dot", "")])
    doc = figures.svg_document(400, 280, 'Fig. "x" < y', parts)
    root = ET.fromstring(doc)
    assert root.find(SVG + "title").text == 'Fig. "x" < y'
    texts = svg_texts(doc)
    assert texts[0] == 'Fig. "x" < y'  # drawn along the top, first
    for s in ("tau <m^2> & more", "success (%)", "on: Algorithm 1", "dots", "0.2", "100"):
        assert s in texts
    assert [t.get("transform", "").startswith("rotate(-90") for t in root.iter(SVG + "text")
            if t.text == "success (%)"] == [True]  # the y axis's title runs up the axis


def test_an_embedded_panel_decodes_back_to_its_pixels():
    image = np.random.default_rng(1).integers(0, 256, (6, 9, 3), dtype=np.uint8)
    doc = figures.svg_image_grid("one panel", [[image]], ["its title"], cell=64)
    (element,) = ET.fromstring(doc).iter(SVG + "image")
    head, data = element.get("href").split(",", 1)
    assert head == "data:image/png;base64"
    np.testing.assert_array_equal(decode_png(base64.b64decode(data)), image)
    assert (element.get("width"), element.get("height")) == ("64.0", "64.0")
    assert svg_texts(doc) == ["one panel", "its title"]


def test_fig_5_draws_the_objects_and_leaves_out_the_table_the_background_and_the_robot():
    env = tasks.make(TASK, image_size=32, n_views=2)
    try:
        obs = env.reset(tasks.SPLIT_SEEDS["test"])
        cam = env.cameras[0]
        points, labels = evaluate.scene_cloud(obs, cam, False, labels=True)
        seen = figures.objects_seen(obs, cam)
    finally:
        env.close()
    objects = ~torch.isin(labels, torch.tensor(evaluate.NOT_OBJECTS))
    assert 0 < len(seen) == int(objects.sum()) < len(points)
    assert torch.equal(seen, points[objects])


@given(st.floats(1e-4, 1e4))
def test_ticks_start_at_zero_stay_inside_the_axis_and_step_by_a_round_number(top):
    ticks = figures.nice_ticks(top)
    step = ticks[1] - ticks[0]
    assert ticks[0] == 0.0 and 2 <= len(ticks) <= 6
    assert ticks[-1] <= top * (1 + 1e-9) < ticks[-1] + step  # the last tick inside, the next one past the axis
    assert np.allclose(np.diff(ticks), step)
    mantissa = step / 10.0 ** math.floor(math.log10(step) + 1e-12)
    assert min(abs(mantissa - m) for m in (1, 2, 2.5, 5)) < 1e-6


def test_table_5s_curve_keeps_a_share_inside_0_1_and_draws_each_row_without_correction():
    taus = [0.3, 0.6, 0.9, 0.95]  # 10 % of room past the last tau would pass 1, which a share cannot
    text = figures.curve_svg(taus, [[(50.0, 5.0)] * 4], ["on"], "share of points", 40, [("off", 40.0)])
    root = ET.fromstring(text)
    ticks = [float(t.text) for t in root.iter(SVG + "text") if t.text.replace(".", "").isdigit()
             and float(t.attrib["y"]) > 328]  # below the plot: the x axis
    assert ticks and max(ticks) <= 1.0
    legend = [t.text for t in root.iter(SVG + "text")]
    assert f"off: {evaluate.ROW_MEANINGS['off']} (40.0 %)" in legend and "40 episodes a point; bars: +- one standard " \
        "error; dashed: the same episodes without correction" in legend
    dashed = [l for l in root.iter(SVG + "line") if l.attrib["stroke-dasharray"] == "6,4"]
    bars = [l for l in root.iter(SVG + "line") if l.attrib["x1"] == l.attrib["x2"]
            and abs(float(l.attrib["y1"]) - float(l.attrib["y2"])) == pytest.approx(2 * 5.0 * (328 - 58) / 100, abs=0.2)]
    assert len(bars) == 4 and any(l.attrib["y1"] == l.attrib["y2"] for l in dashed)


# ----------------------------------------------------------------------------------------------
# The script on a tiny checkpoint
# ----------------------------------------------------------------------------------------------

def run_figures(stop, *argv: str) -> subprocess.CompletedProcess:
    return run_until_stopped([sys.executable, str(ROOT / "studies" / "figures.py"), *argv], stop)


def evaluation_and_figures(folder: Path, stop) -> dict:
    """An evaluation at tau 0 (every step rolls back while rollbacks are left) with Table 5's sweep,
    then figures.py on its log, then figures.py --show of its test episode 0 (early work:
    conftest.py's starts_early)."""
    checkpoint = str(tiny_checkpoint_path())
    run = run_until_stopped([sys.executable, str(ROOT / "evaluate.py"), "--checkpoint", checkpoint, "--tasks", TASK,
                             "--episodes", "1", "--seeds", "0", "--set", "val_episodes=0", "--tau", "0", "--set", "sweep=0,0.5",
                             "--set", "sweep_episodes=1", "--perturbations", "none", "--set", "injected_episodes=0",
                             "--workers", "1", "--out", str(folder / "eval")], stop)
    drawn = run_figures(stop, "--checkpoint", checkpoint, "--tasks", TASK, "--log", str(folder / "eval"), "--tau", "0",
                        "--out", str(folder / "figures")) if run.returncode == 0 else None
    shown = run_figures(stop, "--checkpoint", checkpoint, "--show", f"{TASK}:0", "--tau", "0", "--out",
                        str(folder / "show"))
    return {"folder": folder, "run": run, "drawn": drawn, "shown": shown}


@pytest.mark.starts_early(body=evaluation_and_figures, seconds=30)
def test_the_figures_of_an_evaluation_and_show_draw_the_same_episode_that_rolled_back(started):
    """Fig. 5 of the task, Table 5's curve with each swept row and its row without correction, and
    the strip of the test episode that rolled back, run again; --show of that episode writes the
    same SVG, one column per key-pose step of the episode's record, each with its d and decision,
    titled with the task and the outcome."""
    folder, run, drawn, shown = started["folder"], started["run"], started["drawn"], started["shown"]
    assert run.returncode == 0, run.stderr[-2000:]
    assert drawn.returncode == 0, drawn.stderr[-2000:]
    out = folder / "figures"
    fig5 = svg_texts((out / f"fig5_{TASK}.svg").read_text())  # open_drawer is one of Fig. 5's tasks, not Fig. 4's
    assert fig5[0].startswith(f"Fig. 5 at this scale, {TASK}") and {"before the action", "after the action"} <= set(fig5)
    curve = svg_texts((out / "table5_curve.svg").read_text())
    unit = evaluate.TAU_UNITS[evaluate.parse_args([]).detector]
    assert {"success (%)", f"tau, the threshold on d ({unit})"} <= set(curve)
    assert [t.split(" (")[0] for t in curve if t.startswith(("on: ", "off: "))] == [
        f"{c}: {evaluate.ROW_MEANINGS[c]}".split(" (")[0] for c in ("on", "off")]
    records = [json.loads(line) for line in (folder / "eval" / "episodes.jsonl").read_text().splitlines()]
    (record,) = [r for r in records if r["phase"] == "test" and r["condition"] == "on"]
    assert record["rollbacks"] > 0
    strip = out / f"episode_{TASK}_0.svg"
    assert drawn.stdout.strip().splitlines() == [f"wrote {out / name}" for name in
                                                 (f"fig5_{TASK}.svg", "table5_curve.svg", strip.name)]

    assert shown.returncode == 0, shown.stderr[-2000:]
    assert shown.stdout.strip().splitlines()[-1] == f"wrote {folder / 'show' / strip.name}"
    text = (folder / "show" / strip.name).read_text()
    assert text == strip.read_text()  # the same episode, the same pictures
    texts, steps = svg_texts(text), record["steps"]
    outcome = "success" if record["success"] else "failure"
    assert texts[0].startswith(f"{TASK}, test episode 0: ") and texts[0].endswith(f" - {outcome}")
    assert [t for t in texts if t.startswith("key pose ")] == [f"key pose {n + 1}" for n in range(len(steps))]
    assert len(list(ET.fromstring(text).iter(SVG + "image"))) == 3 * len(steps)  # before, foresight, after
    assert [t for t in texts if t in ("kept", "rolled back")] == ["rolled back" if s["rolled_back"] else "kept"
                                                                  for s in steps]
    d_lines = [t for t in texts if t.startswith("d = ")]
    assert [t.split()[2] for t in d_lines] == [f"{s['d']:.3f}" for s in steps]
    assert all(t.endswith("> tau 0.000") for t, s in zip(d_lines, steps) if s["rolled_back"])


@pytest.mark.parametrize("argv, phrase", [
    (["--show", "fly_to_the_moon:1"], "--show: unknown task 'fly_to_the_moon'"), (["--show", "close_jar"], "TASK:SEED"),
    (["--show", "close_jar:-1"], "TASK:SEED"), (["--show", ":3"], "--show: unknown task ''"),
    (["--show", "close_jar:x"], "TASK:SEED"), (["--detector", "x"], "--detector"), (["--tasks", "nope"], "--tasks"),
])
def test_bad_arguments_get_one_error_line_and_exit_2(argv, phrase, capsys):
    with pytest.raises(SystemExit) as e:
        figures.parse_args(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and phrase in err and "Traceback" not in err


def test_a_log_that_does_not_exist_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no episodes.jsonl there"):
        figures.runs_of(str(tmp_path), str(ROOT / "reference" / "weights.pt"))
