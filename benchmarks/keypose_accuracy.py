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
the accuracy of each key pose index, so a task's weak stage shows. Missing demos are generated
into --cache. Prints markdown tables; --json writes the numbers.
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

import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

METRICS = ("trans_1", "trans", "rot_1", "grip")
NAMES = {"trans_1": "voxel <= 1", "trans": "exact voxel", "rot_1": "rotation <= 1 bin", "grip": "gripper"}


def measure(model, demos: list[dict], cfg, vocab) -> dict:
    """Share of key poses per metric over `demos`, with the count."""
    batches = train.accuracy_batches(demos, cfg, vocab)
    return dict(train.measure_accuracy(model, batches, torch.device("cpu")),
                n=len(train.transition_index(demos)))


def measure_at(model, demos: list[dict], k: int, cfg, vocab) -> dict:
    """measure() over key pose k of every demo that has one."""
    examples = [train.make_example(d, k, cfg, vocab) for d in demos if len(d["action_position"]) > k]
    batches = [train.collate(examples[j:j + 16]) for j in range(0, len(examples), 16)]
    return dict(train.measure_accuracy(model, batches, torch.device("cpu")), n=len(examples))


MISS_KINDS = ("another key pose of the demo", "2-3 voxels off", "elsewhere")


def predicted_voxels(model, demo: dict, cfg, vocab) -> tuple[torch.Tensor, torch.Tensor]:
    """(predicted, expert) translation voxels [K,3] of every key pose of one demo."""
    batch = train.collate([train.make_example(demo, k, cfg, vocab) for k in range(len(demo["action_position"]))])
    with torch.no_grad():
        _, logits = model(batch, teacher=True)
    return model.decode(logits)["trans_index"], batch["trans_index"]


def miss_kind(predicted: torch.Tensor, target: torch.Tensor, k: int) -> str | None:
    """Where key pose k's prediction went, or None if it is within one voxel of its target."""
    off = (predicted[k] - target[k]).abs().max().item()
    if off <= 1:
        return None
    if ((predicted[k] - target).abs().amax(1) <= 1).any():  # its own target is > 1 voxel away: another's
        return MISS_KINDS[0]
    return MISS_KINDS[1] if off <= 3 else MISS_KINDS[2]


def misses(model, demos: list[dict], cfg, vocab) -> tuple[dict, dict]:
    """({miss kind: count}, {key pose index: [hits, key poses]}) over `demos`."""
    kinds, stages = {kind: 0 for kind in MISS_KINDS}, {}
    for demo in demos:
        predicted, target = predicted_voxels(model, demo, cfg, vocab)
        for k in range(len(target)):
            kind = miss_kind(predicted, target, k)
            if kind is not None:
                kinds[kind] += 1
            hit_n = stages.setdefault(k, [0, 0])
            hit_n[0] += kind is None
            hit_n[1] += 1
    return kinds, stages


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
    rows, by_index, every, kinds, stages = {}, {}, [], {}, {}
    for name in names:
        demos = [tasks.load_demo(path) for path in sorted(tasks.list_demos(args.cache, [name], "val"))[: args.demos]]
        every += demos
        rows[name] = measure(model, demos, cfg, vocab)
        kinds[name], stages[name] = misses(model, demos, cfg, vocab)
        print(f"  {name}: {rows[name]['n']} key poses, voxel<=1 {100 * rows[name]['trans_1']:.1f} %", flush=True)
    for k in range(max(len(d["action_position"]) for d in every)):  # key pose k of every demo that has one
        by_index[k] = measure_at(model, every, k, cfg, vocab)
    rows["mean over tasks"] = {m: sum(rows[n][m] for n in names) / len(names) for m in METRICS}
    rows["mean over tasks"]["n"] = sum(rows[n]["n"] for n in names)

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
