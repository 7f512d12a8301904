"""The learning curve of a training run as a PNG: action accuracy on training and validation
transitions against iteration, and the closed-loop success of intermediate checkpoints.

    python benchmarks/learning_curve.py --run runs/default --out docs/learning_curve.png
    python benchmarks/learning_curve.py --run runs/default --success 2000=12.5,4000=40,8000=55

Reads RUN/metrics.jsonl (train.py logs train_* and val_* accuracies every --eval-every
iterations). --success takes ITERATION=PERCENT pairs measured with evaluate.py on snapshots of
the run. Lines: training voxel<=1 (dark blue), validation voxel<=1 (light blue), training
rotation<=1 (dark green), validation rotation<=1 (light green), closed-loop success (red dots).
The y axis runs from 0 to 100 %. Uses only numpy and the PNG writer of evaluate.py.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import evaluate  # noqa: E402

WIDTH, HEIGHT, MARGIN = 640, 400, 48
SERIES = (("train_trans_1", (20, 40, 160)), ("val_trans_1", (110, 160, 240)),
          ("train_rot_1", (20, 120, 40)), ("val_rot_1", (120, 210, 120)))
SUCCESS_COLOR = (210, 30, 30)

# A 3x5 pixel font: each glyph is five rows of three bits.
FONT = {
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111", "%": "101001010100101", "k": "100101110101101",
    " ": "000000000000000",
}


def draw_text(img: np.ndarray, text: str, x: int, y: int, scale: int = 2, color=(0, 0, 0)) -> None:
    for n, ch in enumerate(text):
        bits = FONT[ch]
        for r in range(5):
            for c in range(3):
                if bits[3 * r + c] == "1":
                    y0, x0 = y + r * scale, x + (4 * n + c) * scale
                    img[y0:y0 + scale, x0:x0 + scale] = color


def draw_line(img: np.ndarray, p: tuple, q: tuple, color, width: int = 2) -> None:
    n = int(max(abs(q[0] - p[0]), abs(q[1] - p[1]))) + 1
    for t in np.linspace(0.0, 1.0, n):
        x, y = int(round(p[0] + t * (q[0] - p[0]))), int(round(p[1] + t * (q[1] - p[1])))
        img[max(y - width // 2, 0):y + width - width // 2, max(x - width // 2, 0):x + width - width // 2] = color


def parse_success(spec: str) -> list[tuple[int, float]]:
    points = []
    for item in filter(None, spec.split(",")):
        iteration, sep, percent = item.partition("=")
        if not sep:
            raise SystemExit(f"learning_curve.py: error: --success item {item!r} is not ITERATION=PERCENT")
        points.append((int(iteration), float(percent)))
    return points


def plot(records: list[dict], success: list[tuple[int, float]], iterations: int) -> np.ndarray:
    img = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    x0, x1, y0, y1 = MARGIN, WIDTH - 16, HEIGHT - MARGIN, 16  # plot box in pixels

    def to_px(iteration: float, percent: float) -> tuple[int, int]:
        return (x0 + (x1 - x0) * iteration / iterations, y0 - (y0 - y1) * percent / 100.0)

    for percent in range(0, 101, 25):  # horizontal grid and y labels
        _, y = to_px(0, percent)
        draw_line(img, (x0, y), (x1, y), (225, 225, 225), 1)
        draw_text(img, f"{percent}%", 4, int(y) - 5)
    for k in range(5):  # x labels in thousands of iterations
        it = iterations * k / 4
        x, _ = to_px(it, 0)
        draw_line(img, (x, y0), (x, y0 + 4), (0, 0, 0), 1)
        draw_text(img, f"{it / 1000:.0f}k" if it >= 1000 or it == 0 else f"{it:.0f}", int(x) - 8, y0 + 10)
    draw_line(img, (x0, y0), (x1, y0), (0, 0, 0), 1)
    draw_line(img, (x0, y0), (x0, y1), (0, 0, 0), 1)
    for key, color in SERIES:
        points = [to_px(r["iteration"], 100 * r[key]) for r in records if key in r]
        for p, q in zip(points, points[1:]):
            draw_line(img, p, q, color)
    for iteration, percent in success:
        x, y = to_px(iteration, percent)
        img[int(y) - 4:int(y) + 5, int(x) - 4:int(x) + 5] = SUCCESS_COLOR
    return img


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", default="runs/default", help="a train.py output folder holding metrics.jsonl")
    p.add_argument("--success", default="", help="closed-loop success of snapshots, ITERATION=PERCENT,...; empty: none drawn")
    p.add_argument("--out", default="docs/learning_curve.png", help="the PNG to write")
    args = p.parse_args(argv)
    path = os.path.join(args.run, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"learning_curve.py: error: no metrics.jsonl in {args.run}")
    with open(path) as f:
        records = [json.loads(line) for line in f if line.strip()]
    if not any("train_trans_1" in r for r in records):
        raise SystemExit(f"learning_curve.py: error: {path} has no accuracy records (train.py --eval-every)")
    iterations = max(r["iterations"] for r in records)
    evaluate.write_png(args.out, plot(records, parse_success(args.success), iterations))
    for r in records:
        if "train_trans_1" in r:
            print(f"it {r['iteration']:>6}: train voxel<=1 {100 * r['train_trans_1']:5.1f}%  rot<=1 "
                  f"{100 * r['train_rot_1']:5.1f}%  | val voxel<=1 {100 * r.get('val_trans_1', float('nan')):5.1f}%  "
                  f"rot<=1 {100 * r.get('val_rot_1', float('nan')):5.1f}%")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
