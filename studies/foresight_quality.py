"""Is the foresight right on correct steps (f_predict on the expert's clean validation transitions)?

    python studies/foresight_quality.py --checkpoint reference/weights.pt

f_predict driven by the expert's action against what happened, on the expert's validation
transitions (clean, so every step is a correct one): for every keyframe transition of --val-demos
validation demos per task (generated into --cache when missing), un-augmented:
- hand-only steps (no object class moved, see below): the share of the scene's Gaussians (not the
  robot's) that the foresight moves more than sgf.OUTLIER_RADIUS (1.5 cm), over the whole scene
  and within NEAR_HAND_M of the gripper; the truth is 0;
- steps where an object moved: for each object class that moved, the Chamfer distance of that
  class's foresight Gaussians to its observed points against doing nothing (its current points),
  both where the front camera sees the scene in both frames; ratio = do-nothing / foresight
  (> 1: the foresight beats standing still);
- d = sgf.visible_outlier_distance (the default detector) on every step, and the gate m on the
  objects that moved.
An object class moved when its visible points' Chamfer distance between the frames exceeds
OBJECT_MOVED_M^2. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import evaluate  # noqa: E402
import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

OBJECT_MOVED_M = 0.01  # an object class "moved" when its points' Chamfer distance exceeds (1 cm)^2
NEAR_HAND_M = 0.08  # "near the hand": within 8 cm of the gripper's position


def moved_classes(e: dict, seen_now: torch.Tensor, seen_next: torch.Tensor, objects: torch.Tensor) -> list[int]:
    """The object classes of example e whose visible points moved between the frames (seen_now,
    seen_next: which current and next points the camera sees in both frames)."""
    labels, nxt, next_labels = e["point_labels"][0], e["next_points"][0], e["next_point_labels"][0]
    out = []
    for c in torch.unique(labels[objects]).tolist():
        a, b = e["points"][0][seen_now & (labels == c)], nxt[seen_next & (next_labels == c)]
        if len(a) and len(b) and float(sgf.chamfer_distance(a, b)) > OBJECT_MOVED_M ** 2:
            out.append(c)
    return out


@torch.no_grad()
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default="reference/weights.pt", help="a train.py checkpoint or weights.pt")
    p.add_argument("--cache", default="cache/demos", help="demo cache; the validation demos are generated into it when missing")
    p.add_argument("--val-demos", type=int, default=5, help="validation demos per task")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    model, cfg, vocab, _ = train.load_checkpoint(args.checkpoint)
    model.eval()
    tasks.generate_demos(list(tasks.TASK_NAMES), args.val_demos, args.cache, split="val", workers=2,
                         image_size=cfg.image_size, n_views=cfg.n_views)
    static = torch.tensor(evaluate.NOT_OBJECTS)
    hand_share, near_share, ratios, gates, d_ok = [], [], {}, [], []
    for task in tasks.TASK_NAMES:
        for path in sorted(tasks.list_demos(args.cache, [task], "val"))[: args.val_demos]:
            demo = tasks.load_demo(path)
            for k in range(len(demo["action_position"])):
                e = train.collate([train.make_example(demo, k, cfg, vocab)])
                current, future = model.foresee(model.f_sem(e["voxels"]), e, sgf.expert_action(e))
                labels = e["point_labels"][0]
                scene, objects = labels != train.ROBOT_LABEL, ~torch.isin(labels, static)
                mu, mu_plus = current["means"][0], future["means"][0]
                far = (mu_plus - mu).norm(dim=1) > sgf.OUTLIER_RADIUS  # [N]
                camera = sgf.Camera(K=e["front_K"][0], world_to_camera=e["front_T"][0], width=cfg.image_size,
                                    height=cfg.image_size)
                before, after = e["robot_pixels"][0], e["next_robot_pixels"][0]
                nxt, next_labels = e["next_points"][0], e["next_point_labels"][0]
                seen_now = sgf.visible_points(e["points"][0], camera, before | after)  # [N]
                seen_next = sgf.visible_points(nxt, camera, before | after)  # [M]
                seen_plus = sgf.visible_points(mu_plus, camera, before | after)  # [N]
                moved = moved_classes(e, seen_now, seen_next, objects)
                if not moved:
                    hand_share.append(float(far[scene].float().mean()))
                    near = scene & ((mu - e["gripper_pose"][0, :3]).norm(dim=1) < NEAR_HAND_M)
                    if near.any():
                        near_share.append(float(far[near].float().mean()))
                for c in moved:
                    pred, obs = mu_plus[seen_plus & (labels == c)], nxt[seen_next & (next_labels == c)]
                    still = e["points"][0][seen_now & (labels == c)]
                    if len(pred) and len(obs) and len(still):
                        ratio = float(sgf.chamfer_distance(still, obs)) / max(float(sgf.chamfer_distance(pred, obs)), 1e-12)
                        ratios.setdefault(task, []).append(ratio)
                    gates.append(float(future["gate"][0][labels == c].mean()))
                d_ok.append(float(sgf.visible_outlier_distance(mu_plus[scene], nxt[next_labels != train.ROBOT_LABEL],
                                                               camera, before, after)))
    every = np.array([r for v in ratios.values() for r in v])
    print(json.dumps({
        "checkpoint": args.checkpoint, "val_demos_per_task": args.val_demos, "steps": len(d_ok),
        "hand_only_steps": len(hand_share),
        "hand_only_scene_moved_over_1.5cm_mean": round(float(np.mean(hand_share)), 4),
        "hand_only_near_hand_moved_over_1.5cm_mean": round(float(np.mean(near_share)), 4),
        "moved_object_cases": int(len(every)),
        "do_nothing_over_foresight_median": round(float(np.median(every)), 3),
        "do_nothing_over_foresight_geomean": round(float(np.exp(np.log(every).mean())), 3),
        "share_of_cases_at_least_3x": round(float((every >= 3).mean()), 3),
        "per_task_median": {t: round(float(np.median(v)), 2) for t, v in ratios.items()},
        "gate_on_moved_objects_mean": round(float(np.mean(gates)), 3),
        "d_correct_steps_median": round(float(np.median(d_ok)), 4),
        "d_correct_steps_q95": round(float(np.quantile(d_ok, 0.95)), 4),
    }, indent=1))


if __name__ == "__main__":
    main()
