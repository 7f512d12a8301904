"""What did Algorithm 1's rollbacks undo in a finished evaluation, and what followed them (its episodes.jsonl)?

    python studies/rollback_outcomes.py                # runs/reference/eval_injected/episodes.jsonl
    python studies/rollback_outcomes.py --episodes runs/probe/episodes.jsonl

A log can hold several runs (another checkpoint, injection, budget or detector writes its own
keys into the same OUT); each setting of its test episodes is reported on its own. For each
condition: its success, what each rollback undid (the injected event of the step, a lost grasp,
or nothing: a false alarm) with the share of those episodes that succeed, whether the step after
a rollback failed again, and how many of the failed episodes that rolled back ran out of their
key-pose budget. Then, paired by episode (task, seed, index), what each correcting condition won
and lost against its actor's uncorrected row ('off', 'expert-off'); and how many failed steps the
uncorrected episodes met, by outcome.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate  # noqa: E402


def undone(step: dict) -> str:
    """What a rolled-back step's rollback undid."""
    if step["events"]:
        return "+".join(sorted(set(step["events"])))
    return "grasp lost" if step["grasp_lost"] else ("failed" if step["failure"] else "false alarm")


def outcomes(episodes: list[dict]) -> dict:
    """One condition's rollbacks: {undone: [rollbacks, of them in successful episodes]}, what followed
    each rollback, and (failed episodes that rolled back, of them out of budget)."""
    kinds, after, failed = collections.defaultdict(lambda: [0, 0]), collections.Counter(), [0, 0]
    for e in episodes:
        steps = e["steps"]
        fired = [i for i, s in enumerate(steps) if s["rolled_back"]]
        for i in fired:
            kinds[undone(steps[i])][0] += 1
            kinds[undone(steps[i])][1] += e["success"]
            after["episode ended" if i + 1 == len(steps) else
                  "next step failed" if steps[i + 1]["failure"] else "next step fine"] += 1
        if fired and not e["success"]:
            failed[0] += 1
            failed[1] += e["key_poses"] >= e["budget"]
    return {"undone": dict(kinds), "after": dict(after), "failed_out_of_budget": failed}


def paired(off: list[dict], other: list[dict]) -> tuple[int, int]:
    """(episodes `other` wins that 'off' lost, episodes it loses that 'off' won), same task, seed and index."""
    key = lambda e: (e["task"], e["seed"], e["episode"])  # noqa: E731
    base = {key(e): e["success"] for e in off}
    won = sum(e["success"] and not base[key(e)] for e in other if key(e) in base)
    lost = sum(base[key(e)] and not e["success"] for e in other if key(e) in base)
    return won, lost


def setting_of(episode: dict) -> str:
    """What an episode's run was, from its key (evaluate.JobKey): its injection, budget, detector,
    checkpoint and split, not the condition, the episode and tau, which only 'on' reads."""
    k = evaluate.JobKey.parse(episode["key"])
    return (f"slip {k.slip_prob}, pose noise {k.pose_noise}, disturbance {k.disturbance_prob}, budget "
            f"{k.budget_factor} x, detector {k.detector}, checkpoint {k.checkpoint}, split {k.split}"
            + (", policy labels" if k.study else ""))


def report_setting(episodes: list[dict]) -> dict:
    """Print and return the outcomes of one setting's episodes, condition by condition."""
    by = collections.defaultdict(list)
    for e in episodes:
        by[e["condition"]].append(e)
    report = {}
    for c, runs in by.items():
        uncorrected = "expert-off" if c.startswith("expert-") else "off"  # its actor's row without correction
        detector = c.rpartition("-")[2]  # off, on or oracle
        r = report[c] = dict(outcomes(runs), episodes=len(runs),
                             success=100.0 * sum(e["success"] for e in runs) / len(runs))
        print(f"{c}: {r['episodes']} episodes, {r['success']:.1f} % succeed")
        for kind, (n, ok) in sorted(r["undone"].items(), key=lambda kv: -kv[1][0]):
            print(f"  rollbacks undoing {kind}: {n} ({100 * ok / n:.0f} % of them in episodes that succeed)")
        if r["undone"]:
            print(f"  after a rollback: {r['after']}")
            print(f"  failed episodes that rolled back: {r['failed_out_of_budget'][0]}, "
                  f"{r['failed_out_of_budget'][1]} of them out of key-pose budget")
        if detector == "off":
            met = collections.Counter((min(sum(s["failure"] for s in e["steps"]), 3), e["success"]) for e in runs)
            r["failed_steps"] = {f"{n}{'+' if n == 3 else ''} failed, {'success' if ok else 'failure'}": count
                                 for (n, ok), count in sorted(met.items())}
            print(f"  episodes by failed steps met (3: three or more): {r['failed_steps']}")
        elif uncorrected in by:
            r["won_lost_vs_off"] = paired(by[uncorrected], runs)
            print(f"  paired with {uncorrected}: won {r['won_lost_vs_off'][0]}, lost {r['won_lost_vs_off'][1]}")
    return report


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--episodes", default="runs/reference/eval_injected/episodes.jsonl",
                   help="an evaluate.py episodes.jsonl (the default: where docs/detection.md's injected run writes it)")
    args = p.parse_args(argv)
    try:
        with open(args.episodes) as f:
            test = [e for e in map(json.loads, f) if e["phase"] == "test"]
    except OSError as e:
        p.error(f"--episodes: {e}")
    if not test:
        p.error(f"{args.episodes} holds no test episodes")
    settings = collections.defaultdict(list)
    for e in test:
        settings[setting_of(e)].append(e)
    report = {}
    for setting, episodes in settings.items():
        print(f"== {setting}")
        report[setting] = report_setting(episodes)
    return report


if __name__ == "__main__":
    main()
