"""Benchmark: where the time of one closed-loop evaluation episode goes.

Runs evaluate.run_episode on a few test episodes of the learned policy (the committed reference by
default) under cProfile, one thread, and splits the time into the parts an episode is made of:
the policy network (voxel encoder, transformer, Gaussian regressor and predictor: sgf's modules),
the simulator (PyBullet stepping, inverse kinematics), the cameras (PyBullet rendering), the
detectors (Chamfer and visible-outlier distances, including the ones only logged) and the rest.
Each part is the cumulative time of its entry functions, so nested calls are not counted twice.

    python benchmarks/profile_episode.py [--tasks open_drawer,stack_blocks] [--episodes 2]
    python benchmarks/profile_episode.py --against 642b69a   # that commit first, then this tree, one after the other

It is what evaluate.py's time budget (the full default protocol within 60 minutes on two cores)
is checked against: an episode's cost is the sum of these parts.
"""
import argparse
import cProfile
import inspect
import os
import pstats
import subprocess
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate  # noqa: E402
import sgf  # noqa: E402
import train  # noqa: E402


def forward_of(module: type) -> tuple:
    return ("sgf.py", inspect.getsourcelines(module.forward)[1], "forward")


# part -> entry functions (file suffix, [line,] function name); a function's cumulative time is its part's
PARTS = {
    "policy network": [forward_of(m) for m in (sgf.VoxelEncoder, sgf.ActionTransformer, sgf.GaussianRegressor,
                                               sgf.ForesightPredictor)],
    "simulator steps and IK": [("tasks.py", "_substep"), ("tasks.py", "ik")],
    "cameras": [("tasks.py", "render")],
    "detectors (Chamfer, visible outliers)": [("sgf.py", "chamfer_distance"), ("sgf.py", "visible_outlier_distance")],
    "voxelisation and inputs": [("evaluate.py", "policy_input")],
}


def matches(function: tuple, entry: tuple) -> bool:
    path, line, name = function
    return path.endswith(entry[0]) and name == entry[-1] and (len(entry) == 2 or line == entry[1])


def parts_of(stats: pstats.Stats) -> dict:
    """{part: seconds}: the cumulative time of each part's entry functions (none of them calls
    another of its own part, so nothing is counted twice)."""
    return {part: sum(row[3] for function, row in stats.stats.items() if any(matches(function, e) for e in entries))
            for part, entries in PARTS.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--checkpoint", default="reference/weights.pt", help="a train.py checkpoint or weights.pt")
    parser.add_argument("--tasks", default="open_drawer,stack_blocks,sweep_to_dustpan", help="comma-separated tasks")
    parser.add_argument("--episodes", type=int, default=2, help="test episodes per task (seed 0)")
    parser.add_argument("--condition", default="on", help="off or on (self-correction, Algorithm 1)")
    parser.add_argument("--tau", type=float, default=evaluate.FALLBACK_TAU["visible-outliers"], help="threshold of the 'on' rows")
    parser.add_argument("--against", default="", help="a git revision to measure first, in a temporary worktree, "
                        "with the same arguments (the same checkpoint file)")
    a = parser.parse_args()
    if a.against:
        against(a.against, "profile_episode.py", ["--checkpoint", os.path.abspath(a.checkpoint), "--tasks", a.tasks,
                                                  "--episodes", str(a.episodes), "--condition", a.condition,
                                                  "--tau", str(a.tau)])
        print("this tree:")
    torch.set_num_threads(1)
    args = evaluate.parse_args(["--checkpoint", a.checkpoint, "--tau", str(a.tau)])
    jobs = evaluate.make_jobs("test", a.tasks.split(","), [0], a.episodes, [a.condition], a.tau, args)
    _, cfg, _ = train.cached_model(a.checkpoint, "cpu")  # loading is once per worker, not per episode
    start = time.perf_counter()  # the budget's clean expert run, shared by every condition of an episode
    for job in jobs:
        evaluate.expert_keyframes(job["task"], job["env_seed"], None, cfg.image_size, evaluate.EPISODE_VIEWS)
    budget_wall = time.perf_counter() - start
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    results = [evaluate.run_episode(job) for job in jobs]
    profile.disable()
    wall = time.perf_counter() - start
    parts = parts_of(pstats.Stats(profile))
    steps = sum(r["key_poses"] for r in results)
    print(f"{len(jobs)} episodes ({a.condition}), {steps} key poses: {wall / len(jobs):.2f} s per episode, "
          f"{wall / max(steps, 1) * 1000:.0f} ms per key pose (one thread, profiler on)")
    for part, seconds in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {part:<40} {seconds / len(jobs):6.2f} s per episode  {100 * seconds / wall:5.1f} %")
    rest = wall - sum(parts.values())
    print(f"  {'the rest':<40} {rest / len(jobs):6.2f} s per episode  {100 * rest / wall:5.1f} %")
    print(f"and before each episode, once for all its conditions: the clean expert run that sets the key-pose "
          f"budget, {budget_wall / len(jobs):.2f} s (no profiler)")


def against(revision: str, script: str, argv: list) -> None:
    """benchmarks/SCRIPT at `revision`, run in a temporary git worktree of it, its lines printed."""
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    with tempfile.TemporaryDirectory() as folder:
        tree = os.path.join(folder, "tree")
        subprocess.run(["git", "-C", root, "worktree", "add", "--detach", "-q", tree, revision], check=True)
        try:
            print(f"{revision}:", flush=True)
            subprocess.run([sys.executable, os.path.join(tree, "benchmarks", script), *argv], cwd=tree, check=True)
        finally:
            subprocess.run(["git", "-C", root, "worktree", "remove", "--force", tree], check=True)


if __name__ == "__main__":
    main()
