"""Per-key-pose accuracy of a trained policy on held-out validation demos, task by task.

    python benchmarks/keypose_accuracy.py --checkpoint reference/weights.pt          # 10 val demos per task
    python benchmarks/keypose_accuracy.py --checkpoint runs/default/weights.pt --demos 4 --tasks close_jar

Every key pose of the scripted expert's demos on validation seeds (tasks.SPLIT_SEEDS["val"] + i,
never trained on) is fed to the policy un-augmented, with the expert's earlier key poses as
history (teacher forcing, as train.py measures it), and the predicted key pose is compared with
the expert's: translation voxel exact and within one voxel on every axis, the three Euler bins
within one bin (circularly), the gripper flag. Also split by the index of the key pose in its
demo, since the first key pose is the hardest. Each miss (more than one voxel off on some axis)
is sorted by where the prediction went: onto another key pose of the same demo (within one voxel
of its target: the wrong stage), a near miss (2-3 voxels off), or elsewhere; and for every task,
the accuracy of each key pose index, so a task's weak stage shows. The key poses that must choose
an object by its colour word (CHOOSING) are also reported apart from the rest. Missing demos are
generated into --cache. Prints markdown tables; --json writes the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import tasks  # noqa: E402
import train  # noqa: E402

METRICS = ("trans_1", "trans", "rot_1", "grip")
NAMES = {"trans_1": "voxel <= 1", "trans": "exact voxel", "rot_1": "rotation <= 1 bin", "grip": "gripper"}
MISS_KINDS = ("another key pose of the demo", "2-3 voxels off", "elsewhere")
# The key poses (by index in the expert's demo) whose target is an object named by its colour word:
# push buttons' approach to and press of the first button, stack blocks' reach for each block of the
# named colour, reach and drag's drag toward the named target, slide block's approach (its side
# depends on where the named target is).
CHOOSING = {"push_buttons": (0, 1), "stack_blocks": (0, 3, 6), "reach_and_drag": (2,), "slide_block_to_target": (0,)}


def miss_kind(predicted: torch.Tensor, target: torch.Tensor, k: int) -> str | None:
    """Where key pose k's prediction went, or None if it is within one voxel of its target."""
    off = (predicted[k] - target[k]).abs().max().item()
    if off <= 1:
        return None
    if ((predicted[k] - target).abs().amax(1) <= 1).any():  # its own target is > 1 voxel away: another's
        return MISS_KINDS[0]
    return MISS_KINDS[1] if off <= 3 else MISS_KINDS[2]


def key_poses(model, demos: list[dict], cfg, vocab) -> list[tuple[int, dict, str | None]]:
    """One pass of the model over every key pose of `demos` (a batch per demo): for each, its
    index in the demo, {metric: hit} and where it went if it missed (miss_kind)."""
    out = []
    for demo in demos:
        batch = train.collate([train.make_example(demo, k, cfg, vocab) for k in range(len(demo["action_position"]))])
        with torch.no_grad():
            hits, a = model.key_pose_hits(batch)
        out += [(k, {m: bool(hits[m][k]) for m in METRICS}, miss_kind(a["trans_index"], batch["trans_index"], k))
                for k in range(len(batch["trans_index"]))]
    return out


def split_choosing(task: str, results: list) -> tuple[list, list]:
    """key_poses results of one task -> (those at a CHOOSING index of that task, the others)."""
    picks = CHOOSING.get(task, ())
    return [r for r in results if r[0] in picks], [r for r in results if r[0] not in picks]


def shares(results: list) -> dict:
    """The share of hits per metric over key_poses results, with their count."""
    return dict({m: sum(hit[m] for _, hit, _ in results) / len(results) for m in METRICS}, n=len(results))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default="reference/weights.pt", help="a train.py checkpoint or weights file")
    p.add_argument("--tasks", default="all", help="comma-separated task names, or 'all' (Table 1's ten)")
    p.add_argument("--demos", type=int, default=10, help="validation demos per task")
    p.add_argument("--cache", default="cache/demos", help="demo cache; missing demos are generated into it")
    p.add_argument("--json", default="", help="also write the numbers to this file")
    args = p.parse_args(argv)
    if args.demos < 1:
        p.error(f"--demos must be at least 1, got {args.demos}")
    try:
        names = tasks.resolve_tasks(args.tasks)
    except ValueError as e:
        p.error(str(e))
    try:
        model, cfg, vocab, _ = train.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    torch.set_num_threads(1)
    model.eval()
    start = time.time()
    tasks.generate_demos(names, args.demos, args.cache, split="val", workers=1, image_size=cfg.image_size,
                         n_views=cfg.n_views)
    torch.set_num_threads(1)
    rows, every, kinds, stages, choosing, others = {}, [], {}, {}, [], []
    for name in names:
        demos = [tasks.load_demo(path) for path in sorted(tasks.list_demos(args.cache, [name], "val"))[: args.demos]]
        results = key_poses(model, demos, cfg, vocab)
        every += results
        chosen, rest = split_choosing(name, results)
        choosing, others = choosing + chosen, others + rest
        rows[name] = shares(results)
        kinds[name] = {kind: sum(miss == kind for _, _, miss in results) for kind in MISS_KINDS}
        stages[name] = {k: [sum(miss is None for j, _, miss in results if j == k), sum(j == k for j, _, _ in results)]
                        for k in sorted({j for j, _, _ in results})}
        print(f"  {name}: {rows[name]['n']} key poses, voxel<=1 {100 * rows[name]['trans_1']:.1f} %", flush=True)
    by_index = {k: shares([r for r in every if r[0] == k]) for k in sorted({r[0] for r in every})}
    rows["mean over tasks"] = {m: sum(rows[n][m] for n in names) / len(names) for m in METRICS}
    rows["mean over tasks"]["n"] = sum(rows[n]["n"] for n in names)
    if choosing:
        rows["choosing by colour word"] = shares(choosing)
        rows["all others"] = shares(others)

    print(f"\n{args.checkpoint}: {args.demos} validation demos per task ({time.time() - start:.0f} s)\n")
    print("| task | key poses | " + " | ".join(NAMES[m] for m in METRICS) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in METRICS) + " |")
    for name, row in rows.items():
        print(f"| {name} | {row['n']} | " + " | ".join(f"{100 * row[m]:.1f} %" for m in METRICS) + " |")
    print("\n| key pose index | key poses | " + " | ".join(NAMES[m] for m in METRICS) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in METRICS) + " |")
    for k, row in by_index.items():
        print(f"| {k} | {row['n']} | " + " | ".join(f"{100 * row[m]:.1f} %" for m in METRICS) + " |")
    print("\n| task | misses | " + " | ".join(MISS_KINDS) + " | voxel <= 1 by key pose index |")
    print("| --- | --- | " + " | ".join("---" for _ in MISS_KINDS) + " | --- |")
    for name in names:
        total = sum(kinds[name].values())
        share = " | ".join(f"{100 * kinds[name][kind] / max(total, 1):.0f} %" for kind in MISS_KINDS)
        per_index = ", ".join(f"{k}: {hits}/{n}" for k, (hits, n) in sorted(stages[name].items()))
        print(f"| {name} | {total} | {share} | {per_index} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": args.checkpoint, "demos_per_task": args.demos, "tasks": rows,
                       "by_index": by_index, "misses": kinds, "by_task_and_index": stages}, f, indent=2)


if __name__ == "__main__":
    main()
