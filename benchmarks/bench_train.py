"""Time per training iteration at the default sizes, phase 1 and phase 2, with a breakdown by part.

    python benchmarks/bench_train.py            # about a minute on 2 cores
    python benchmarks/bench_train.py --against HEAD~1   # that revision first, then this tree

Batches are real demo transitions (one demo per task, generated into --cache when missing) at
the default batch size (sgf.Config.batch_size) with augmentation, as train.py draws them (in one
process: train.py splits the batch over its --processes). Each part is timed forward + backward on
its own inputs (detached from the parts before it), median of --repeats runs after a warm-up:
encoder f_sem, transformer f_action, regressor f_reg, predictor f_predict, renderer (every
render of Eq. 4 and Eq. 7 for the batch) and Chamfer (Eq. 7's term for the batch). Target: a
phase-2 iteration <= 0.3 s on 2 cores.

Then a whole training step (train.train_step: forward, backward, clipping, LAMB) on one thread at
one process's batch (train.py's default splits the batch over 2 processes), in float32 and with
Config.bfloat16, the two alternated in one process; the fastest of --repeats of each. On a CPU
without bfloat16 units that comparison is skipped with a line saying so (train.py falls back to
float32 there).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402
from benchmarks.profile_episode import against  # noqa: E402 (a namespace package under ROOT)

TARGET_PHASE2_S = 0.3


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def backward(*outputs):
    sum(o.float().sum() for o in outputs).backward()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--cache", default="cache/demos", help="demo cache; one demo per task is generated into it when missing")
    p.add_argument("--repeats", type=int, default=10, help="timed runs per part (the median is reported)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--against", default="", help="a git revision to measure first, in a temporary worktree, "
                   "with the same arguments (the same demo cache)")
    args = p.parse_args(argv)
    if args.against:
        against(args.against, "bench_train.py", ["--cache", os.path.abspath(args.cache), "--repeats", str(args.repeats),
                                                 "--threads", str(args.threads)])
        print("this tree:")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = sgf.Config()
    vocab = sgf.Vocabulary(tasks.instruction_vocabulary())
    tasks.generate_demos(list(tasks.TASK_NAMES), 1, args.cache, workers=2, image_size=cfg.image_size, n_views=cfg.n_views)
    torch.set_num_threads(args.threads)
    demos = [tasks.load_demo(sorted(tasks.list_demos(args.cache, [t], "train"))[0]) for t in tasks.TASK_NAMES]
    g = torch.Generator().manual_seed(0)
    batches = []
    for i in range(args.repeats + 1):
        examples = []
        for j in range(cfg.batch_size):
            demo = demos[(2 * i + j) % len(demos)]
            k = int(torch.randint(len(demo["action_position"]), (1,), generator=g))
            examples.append(train.make_example(demo, k, cfg, vocab, train.sample_augmentation(g, cfg)))
        batches.append(train.collate(examples))
    model = sgf.ForesightPolicy(cfg, vocab)
    it = iter(range(10 ** 9))

    def batch():
        return batches[next(it) % len(batches)]

    def step(phase):
        model.zero_grad(set_to_none=True)
        model.losses(batch(), phase)["total"].backward()

    def data(red_blue: bool):
        demo = demos[next(it) % len(demos)]
        train.make_example(demo, 0, cfg, vocab, {**train.sample_augmentation(g, cfg), "red_blue": red_blue})

    b0 = batches[0]
    z0 = model.f_sem(b0["voxels"]).detach()
    expert = sgf.expert_action(b0)

    def encoder():
        backward(model.f_sem(b0["voxels"]))

    def transformer():
        z = z0.clone().requires_grad_(True)
        out = model.f_action(z, b0["tokens"], b0["proprio"], b0["trans_index"])
        backward(*out.values())

    def regressor():
        z = z0.clone().requires_grad_(True)
        backward(*[v for v in model.f_reg(z, b0["points"], b0["point_colors"]).values()])

    with torch.no_grad():
        current = model.f_reg(z0, b0["points"], b0["point_colors"])

    def predictor():
        g_in = {k: v.clone().requires_grad_(True) for k, v in current.items()}
        out = model.f_predict(g_in, b0["gripper_pose"], b0["proprio"][:, 0], expert["position"],
                              expert["quaternion"], expert["gripper_open"])
        backward(out["means"], out["quats"])

    def renderer():
        outs = []
        for b in range(cfg.batch_size):
            g_in = {k: v[b].clone().requires_grad_(True) for k, v in current.items()}
            for _ in range(2):  # Eq. (4) with features, Eq. (7) without
                for out in sgf.render_in_views(g_in, b0["sup_K"][b], b0["sup_T"][b], cfg.image_size, features=True):
                    outs += [out["rgb"], out["coverage"]]
        backward(*outs)

    def chamfer():
        means = current["means"].clone().requires_grad_(True)
        backward(*[sgf.chamfer_distance(means[b], b0["next_points"][b]) for b in range(cfg.batch_size)])

    rows = [("data (one make_example, times the batch)", median_time(lambda: data(False), args.repeats) * cfg.batch_size),
            ("data, every example red-blue swapped", median_time(lambda: data(True), args.repeats) * cfg.batch_size),
            ("encoder f_sem", median_time(encoder, args.repeats)),
            ("transformer f_action", median_time(transformer, args.repeats)),
            ("regressor f_reg", median_time(regressor, args.repeats)),
            ("predictor f_predict", median_time(predictor, args.repeats)),
            (f"renderer ({2 * cfg.batch_size * cfg.render_views} renders)", median_time(renderer, args.repeats)),
            ("Chamfer", median_time(chamfer, args.repeats))]
    phase1 = median_time(lambda: step(1), args.repeats)
    phase2 = median_time(lambda: step(2), args.repeats)
    print(f"torch threads: {torch.get_num_threads()}; batch {cfg.batch_size}; {cfg.n_gaussians} Gaussians; "
          f"{cfg.voxel_resolution}^3 voxels; {cfg.image_size}x{cfg.image_size} views\n")
    print("| part (forward + backward) | ms |\n|---|---|")
    for name, t in rows:
        print(f"| {name} | {1e3 * t:.1f} |")
    print(f"| **phase-1 iteration** (model, without data) | {1e3 * phase1:.1f} |")
    print(f"| **phase-2 iteration** (model, without data) | {1e3 * phase2:.1f} |")
    total = phase2 + (1 - cfg.aug_red_blue) * rows[0][1] + cfg.aug_red_blue * rows[1][1]  # the default's share swapped
    print(f"\nphase-2 iteration with data: {total:.3f} s (target <= {TARGET_PHASE2_S} s: "
          f"{'met' if total <= TARGET_PHASE2_S else 'NOT met'})")
    compare_precisions(cfg, vocab, batches, args.repeats)


def compare_precisions(cfg, vocab, batches, repeats: int) -> None:
    """train_step in float32 and with cfg.bfloat16, alternated, one thread, one process's batch."""
    print(f"\nfloat32 against bfloat16 autocast: {os.cpu_count()} cores, bfloat16 units: "
          f"{'yes' if train.has_bfloat16_units('cpu') else 'no'}")
    if not train.has_bfloat16_units("cpu"):
        print("no bfloat16 units on this CPU (autocast would emulate them, slower): train.py trains in float32 here")
        return
    torch.set_num_threads(1)
    share = cfg.batch_size // 2
    small = [{k: v[:share] for k, v in b.items()} for b in batches]
    trainers = {}
    for name, bf16 in (("float32", False), ("bfloat16", True)):
        c = dataclasses.replace(cfg, bfloat16=bf16)
        torch.manual_seed(0)
        model = sgf.ForesightPolicy(c, vocab)
        trainers[name] = (train.PolicyLoss(model), train.make_optimizer(model, c))
    print(f"\n| train_step, batch {share}, 1 thread (fastest of {repeats}) | float32 ms | bfloat16 ms | speed-up |")
    print("|---|---|---|---|")
    for phase in (1, 2):
        best = {name: float("inf") for name in trainers}
        for i in range(repeats + 1):  # the first round warms up
            for name, (trainer, optimizer) in trainers.items():
                t0 = time.perf_counter()
                train.train_step(trainer, optimizer, small[i % len(small)], phase, lr=1e-4, grad_clip=cfg.grad_clip)
                if i:
                    best[name] = min(best[name], time.perf_counter() - t0)
        print(f"| phase {phase} | {1e3 * best['float32']:.0f} | {1e3 * best['bfloat16']:.0f} | "
              f"{best['float32'] / best['bfloat16']:.2f}x |")


if __name__ == "__main__":
    main()
