"""The learning curve of a training run as an SVG: action accuracy on training and validation
transitions against iteration and against minutes, and the closed-loop success of snapshots.

    python benchmarks/learning_curve.py --run runs/default --out docs/learning_curve.svg
    python benchmarks/learning_curve.py --run runs/default --success 2000=12.5,4500=40

Reads RUN/metrics.jsonl (train.py logs train_* and val_* accuracies every --eval-every
iterations, and the elapsed time). --success takes ITERATION=PERCENT pairs measured with
evaluate.py on snapshots of the run. SVG is plain text with real fonts (evaluate.py's SVG writer): any
browser and GitHub show it, and no plotting library is needed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "studies"))

from figures import svg_axes, svg_circle, svg_document, svg_legend, svg_polyline, svg_text  # noqa: E402

PANEL_W, PANEL_H, LEFT, RIGHT, TOP, BOTTOM = 430, 300, 62, 16, 40, 52  # px
SERIES = (("train_trans_1", "#1f3fa0", "", "training: translation within one voxel"),
          ("val_trans_1", "#1f3fa0", "6,4", "validation: translation within one voxel"),
          ("train_rot_1", "#1a8a3a", "", "training: rotation within one bin"),
          ("val_rot_1", "#1a8a3a", "6,4", "validation: rotation within one bin"))
SUCCESS = ("#d21e1e", "closed-loop success, clean test episodes")


def parse_success(spec: str) -> list[tuple[int, float]]:
    points = []
    for item in filter(None, spec.split(",")):
        iteration, sep, percent = item.partition("=")
        if not sep:
            raise SystemExit(f"learning_curve.py: error: --success item {item!r} is not ITERATION=PERCENT")
        points.append((int(iteration), float(percent)))
    return points


def panel(records: list[dict], success: list, x_of, x_max: float, x_title: str, title: str, dx: float) -> list[str]:
    """One plot: x_of(record) -> x value in [0, x_max]; the panel's left edge at dx."""
    x0, x1, y0, y1 = dx + LEFT, dx + PANEL_W - RIGHT, TOP + PANEL_H - BOTTOM, TOP + 10
    px = lambda x, p: (x0 + (x1 - x0) * x / x_max, y0 - (y0 - y1) * p / 100.0)  # noqa: E731
    out = [svg_text((x0 + x1) / 2, TOP - 8, title, 14, weight="bold")]
    out += svg_axes((x0, y1, x1, y0), [(px(x_max * k / 4, 0)[0], f"{x_max * k / 4:.0f}") for k in range(5)],
                    [(px(0, p)[1], f"{p}") for p in range(0, 101, 25)], x_title, "share of key poses / episodes (%)")
    for key, color, dash, _ in SERIES:
        points = [px(x_of(r), 100 * r[key]) for r in records if key in r]
        if points:
            out.append(svg_polyline(points, color, 2, dash))
    for iteration, percent in success:
        nearest = min(records, key=lambda r: abs(r["iteration"] - iteration))
        out.append(svg_circle(*px(x_of(dict(nearest, iteration=iteration)), percent), 5, SUCCESS[0]))
    return out


def svg(records: list[dict], success: list, run: str) -> str:
    # the axes end where the policy's accuracy does: phase 3 (f_predict alone) logs none
    records = [r for r in records if "train_trans_1" in r]
    iterations = max(r["iteration"] for r in records)
    minutes = max(r["elapsed_s"] for r in records) / 60
    width, legend_y = 2 * PANEL_W, TOP + PANEL_H + 8
    parts = panel(records, success, lambda r: r["iteration"], iterations, "training iteration",
                  "against iterations", 0)
    parts += panel(records, success, lambda r: r["elapsed_s"] / 60 if "elapsed_s" in r else 0.0, minutes,
                   "wall-clock minutes (two processes, two cores)", "against minutes", PANEL_W)
    entries = [(label, c, "line", d) for _, c, d, label in SERIES] + ([(SUCCESS[1], SUCCESS[0], "dot", "")]
                                                                       if success else [])
    parts += svg_legend(70, legend_y, entries, columns=2, column_width=400)
    height = legend_y + 18 * ((len(entries) + 1) // 2) + 6
    return svg_document(width, height, f"Learning curve of {run} (phases 1-2): action accuracy on held-out and "
                        f"training key poses",
                        parts)


def main(argv=None):
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", default="runs/default", help="a train.py output folder holding metrics.jsonl")
    p.add_argument("--success", default="", help="closed-loop success of snapshots, ITERATION=PERCENT,...; empty: none drawn")
    p.add_argument("--out", default="docs/learning_curve.svg", help="the SVG to write")
    args = p.parse_args(argv)
    path = os.path.join(args.run, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"learning_curve.py: error: no metrics.jsonl in {args.run}")
    with open(path) as f:
        records = [json.loads(line) for line in f if line.strip()]
    if not any("train_trans_1" in r for r in records):
        raise SystemExit(f"learning_curve.py: error: {path} has no accuracy records (train.py --eval-every)")
    with open(args.out, "w") as f:
        f.write(svg(records, parse_success(args.success), args.run))
    for r in records:
        if "train_trans_1" in r:
            print(f"it {r['iteration']:>6} ({r.get('elapsed_s', 0) / 60:5.1f} min): train voxel<=1 "
                  f"{100 * r['train_trans_1']:5.1f}%  rot<=1 {100 * r['train_rot_1']:5.1f}%  | val voxel<=1 "
                  f"{100 * r.get('val_trans_1', float('nan')):5.1f}%  rot<=1 {100 * r.get('val_rot_1', float('nan')):5.1f}%")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
