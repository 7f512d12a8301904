"""Benchmark of tasks.py: expert success per task, demo throughput, render time per view.

    python benchmarks/bench_tasks.py [--seeds 50] [--demos 4] [--workers 2] [--tasks table2]

Prints a markdown table. Targets (issue 3): expert success >= 95% on every task over 50 seeds.
"""
import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import tasks  # noqa: E402


def expert_success(name: str, seeds: int) -> tuple:
    """(successes, seconds per episode, keyframes per episode) over seeds 0..seeds-1 of `name`."""
    env = tasks.make(name)
    ok = keyframes = 0
    start = time.time()
    for seed in range(seeds):
        env.reset(seed)
        for action in env.expert():
            env.step(action)
            keyframes += 1
        ok += env.success()
    env.close()
    return ok, (time.time() - start) / seeds, keyframes / seeds


def render_ms_per_view(name: str, repeats: int = 50) -> float:
    env = tasks.make(name)
    env.reset(0)
    start = time.time()
    for _ in range(repeats):
        env.render()
    ms = (time.time() - start) / repeats / len(env.cameras) * 1000
    env.close()
    return ms


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seeds", type=int, default=50, help="expert episodes per task for the success rate")
    parser.add_argument("--demos", type=int, default=4, help="demos per task for the throughput run")
    parser.add_argument("--workers", type=int, default=2, help="processes for the demo throughput run")
    parser.add_argument("--tasks", default="all", help="all (Table 1's ten), table2, all16 or comma-separated names")
    args = parser.parse_args()
    try:
        names = tasks.resolve_tasks(args.tasks)
    except ValueError as e:
        parser.error(str(e))

    print(f"| task | category | variations | expert success ({args.seeds} seeds) | s/episode | keyframes | render ms/view |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    total = 0
    for name in names:
        ok, seconds, keyframes = expert_success(name, args.seeds)
        total += ok
        n_var = tasks.TASKS[name].n_variations
        print(f"| {name} | {tasks.CATEGORIES.get(name, '-')} | {n_var} | {ok}/{args.seeds} ({100 * ok / args.seeds:.0f}%) | "
              f"{seconds:.2f} | {keyframes:.1f} | {render_ms_per_view(name):.2f} |", flush=True)
    print(f"\nall tasks: {total}/{args.seeds * len(names)}; "
          f"variations: {sum(tasks.TASKS[n].n_variations for n in names)}")

    with tempfile.TemporaryDirectory() as cache:
        result = tasks.generate_demos(names, args.demos, cache, workers=args.workers)
    rate = result["transitions"] / result["seconds"]
    print(f"demo generation: {result['transitions']} keyframe transitions (4 supervision views, 64x64) in "
          f"{result['seconds']:.1f} s with {args.workers} workers: {rate:.1f} transitions/s; "
          f"kept {result['kept']}, dropped {result['dropped']}")


if __name__ == "__main__":
    main()
