"""Can train.py's default recipe fit one task's demos (phase 1, l_action only)?

    python studies/probe_policy.py                       # open_drawer, 10 demos, 1500 iterations, ~8 min
    python studies/probe_policy.py --task stack_blocks --iterations 1000

Trains with train.py's default recipe (its optimiser, lr schedule, warm-up, targets and
augmentation) on one task, phase 1 only (l_action), one torch thread, and prints the action
accuracy on the task's un-augmented training transitions and on held-out validation demos:
within one voxel (every axis of the translation index off by at most 1) and within one rotation
bin (every Euler bin off by at most 1, circularly). Target: >= 95 % of both on the training
transitions within 1500 iterations.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import tasks  # noqa: E402
import train  # noqa: E402

TARGET = 0.95


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="open_drawer", choices=tasks.TASK_NAMES, help="the one task to fit")
    p.add_argument("--demos", type=int, default=10, help="training demos")
    p.add_argument("--val-demos", type=int, default=3, help="held-out validation demos")
    p.add_argument("--iterations", type=int, default=1500, help="training iterations, all in phase 1 (l_action)")
    p.add_argument("--cache", default="cache/demos", help="demo cache; missing demos are generated into it")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a sgf.Config change on top of the default recipe (repeatable)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as out:
        argv = ["--tasks", args.task, "--demos-per-task", str(args.demos), "--iterations", str(args.iterations),
                "--val-demos", str(args.val_demos), "--eval-every", "250", "--log-every", "250",
                "--cache", args.cache, "--out", out, "--threads", "1", "--set", "phase1_fraction=1.0"]
        for item in args.overrides:
            argv += ["--set", item]
        start = time.time()
        train.main(argv)
        wall = time.time() - start
        with open(os.path.join(out, "metrics.jsonl")) as f:
            last = [json.loads(line) for line in f][-1]
    print(f"\n{args.task}, {args.demos} demos, {args.iterations} phase-1 iterations, {wall / 60:.1f} min:")
    for name in ("train", "val"):
        print(f"  {name:5s} voxel<=1 {100 * last[name + '_trans_1']:5.1f}%  exact voxel {100 * last[name + '_trans']:5.1f}%  "
              f"rotation<=1 {100 * last[name + '_rot_1']:5.1f}%  gripper {100 * last[name + '_grip']:5.1f}%")
    met = last["train_trans_1"] >= TARGET and last["train_rot_1"] >= TARGET
    print(f"target >= {100 * TARGET:.0f}% voxel<=1 and rotation<=1 on the training transitions: "
          f"{'met' if met else 'MISSED'}")


if __name__ == "__main__":
    main()
