"""How good is a trained checkpoint? Training-set action accuracy, and the foresight's Chamfer
distance to the true next cloud on validation transitions against the do-nothing baseline.

    python benchmarks/foresight_quality.py --checkpoint runs/default/checkpoint.pt

For every keyframe transition of the validation demos (generated into --cache when missing):
  foresight  = D(means of f_predict(f_reg(z), expert action), next cloud)   (Eq. 7's / Eq. 8's D)
  do-nothing = D(current cloud, next cloud)
reported over all transitions and over those where an object (not the robot, not the table)
moved by more than OBJECT_MOVED_M. The ratio do-nothing / foresight is the factor by which the
foresight beats standing still.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

OBJECT_MOVED_M = 0.01  # an object "moved" when its points' Chamfer distance exceeds (1 cm)^2
STATIC_CLASSES = ("background", "table", "robot")


def object_points(demo: dict, k: int) -> torch.Tensor:
    """Front-camera world points of frame k that belong to task objects."""
    cam = sgf.Camera(K=torch.as_tensor(demo["intrinsics"][0]), world_to_camera=torch.as_tensor(demo["world_to_camera"][0]),
                     width=demo["depth"].shape[-1], height=demo["depth"].shape[-2])
    points = sgf.depth_to_points(torch.as_tensor(demo["depth"][k, 0]), cam)
    seg = torch.as_tensor(demo["seg"][k, 0].astype(np.int64)).reshape(-1)
    static = torch.tensor([tasks.SEMANTIC_CLASSES.index(c) for c in STATIC_CLASSES])
    keep = ~torch.isin(seg, static) & sgf.in_bounds(points, tasks.WORKSPACE_BOUNDS)
    return points[keep]


def object_moved(demo: dict, k: int) -> bool:
    a, b = object_points(demo, k), object_points(demo, k + 1)
    if len(a) == 0 or len(b) == 0:
        return len(a) != len(b)
    return float(sgf.chamfer_distance(a, b)) > OBJECT_MOVED_M ** 2


@torch.no_grad()
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default="runs/default/checkpoint.pt", help="a train.py checkpoint or weights.pt")
    p.add_argument("--cache", default="cache/demos", help="demo cache; the validation demos are generated into it when missing")
    p.add_argument("--val-demos", type=int, default=5, help="validation demos per task")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    model, cfg, vocab, payload = train.load_checkpoint(args.checkpoint)
    model.eval()
    spec = payload["args"].get("tasks", "all")
    names = list(tasks.TASK_NAMES) if spec in ("all", "", None) else spec.split(",")
    n_train = payload["args"].get("demos_per_task", 20)

    # training-set action accuracy (no augmentation)
    acc = {"trans": [], "rot": [], "grip": [], "coll": []}
    paths = [p for t in names for p in sorted(tasks.list_demos(args.cache, [t], "train"))[:n_train]]
    for path in paths:  # the demos train.py used
        demo = tasks.load_demo(path)
        batch = sgf.collate([sgf.make_example(demo, k, cfg, vocab) for k in range(len(demo["action_position"]))])
        for key, value in model.action_accuracy(batch).items():
            acc[key] += [value] * len(demo["action_position"])
    print("training-set action accuracy (%): " + ", ".join(f"{k} {100 * np.mean(v):.1f}" for k, v in acc.items()))

    # foresight quality on validation transitions
    tasks.generate_demos(names, args.val_demos, args.cache, split="val", workers=2,
                         image_size=cfg.image_size, n_views=cfg.n_views)
    rows = []
    for task in names:
        for path in tasks.list_demos(args.cache, [task], "val")[: args.val_demos]:
            demo = tasks.load_demo(path)
            for k in range(len(demo["action_position"])):
                batch = sgf.collate([sgf.make_example(demo, k, cfg, vocab)])
                z = model.f_sem(batch["voxels"])
                expert = {"position": batch["action_position"], "quaternion": batch["action_quaternion"],
                          "gripper_open": batch["grip"].float()}
                _, future = model.foresee(z, batch, expert)
                nxt = batch["next_points"][0]
                rows.append((task, object_moved(demo, k), float(sgf.chamfer_distance(future["means"][0], nxt)),
                             float(sgf.chamfer_distance(batch["points"][0], nxt))))

    def line(label, sel):
        if not sel:
            return f"| {label} | 0 | - | - | - |"
        f, d = np.mean([r[2] for r in sel]), np.mean([r[3] for r in sel])
        return f"| {label} | {len(sel)} | {1e4 * f:.2f} | {1e4 * d:.2f} | {d / f:.2f}x |"

    print("\nChamfer distance to the true next cloud, in cm^2 (validation transitions)\n")
    print("| transitions | n | foresight | do-nothing | do-nothing / foresight |\n|---|---|---|---|---|")
    print(line("all", rows))
    print(line("an object moved", [r for r in rows if r[1]]))
    print(line("no object moved", [r for r in rows if not r[1]]))
    for task in names:
        print(line(f"{task}, object moved", [r for r in rows if r[0] == task and r[1]]))


if __name__ == "__main__":
    main()
