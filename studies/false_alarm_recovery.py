"""Does the scripted expert recover from a false alarm, a rollback after a step that was fine?

For every task and test seed (tasks.SPLIT_SEEDS["test"] + i) it runs the clean expert (no failure
injection) and forces one rollback after key pose j of the plan, as evaluate.run_episode does when
its detector fires: a_prev is the pose before the step (at reset the start gripper pose, gripper
state from proprio[0] > 0.5, avoid_collisions on), the arm executes
sgf.rollback_target(a_prev, Config.rollback_noise, Config.bounds, generator) through
train.env_action, env.expert() plans afresh from the live state and is followed to the end,
within budget_factor x the expert's key poses (the rollback counts as a key pose). Every j of the
clean plan is tried (or one random j per seed with --random-position). With --alarm-prob p the
detector instead cries wolf after each step with probability p, up to Config.max_rollbacks times
(what a detector with false-positive rate p does in evaluate.py). Prints the success rate per task
and per rollback position j, next to the clean expert's.

    python studies/false_alarm_recovery.py                 # Table 1's ten tasks, 10 test seeds each
    python studies/false_alarm_recovery.py --seeds 10 --tasks open_drawer,push_buttons
    python studies/false_alarm_recovery.py --alarm-prob 0.5 --seeds 20

Target: success after false alarms as high as the clean expert's, on every task and every j.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate  # noqa: E402
import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

FAST = dict(image_size=16, n_views=0)  # rendering does not change the physics; it only costs time


def clean_key_poses(env, seed: int) -> tuple:
    """(key poses, success) of the clean expert episode of `seed`."""
    env.reset(seed)
    n = 0
    for action in env.expert():
        env.step(action)
        n += 1
    return n, bool(env.success())


def episode_with_false_alarms(env, seed: int, alarm, budget: int, cfg: sgf.Config,
                              keep_gripper: bool = False) -> dict:
    """evaluate.run_episode's loop over the clean expert with a detector that fires only on steps
    that were fine: alarm(kept) -> bool is asked after each executed key pose (kept: key poses
    kept so far, 0-based index of this one) while a rollback is allowed (fewer than
    cfg.max_rollbacks so far and room left in the budget). keep_gripper: the rollback keeps the
    hand's current gripper state instead of a_prev's (a proposed change to the rollback, simulated
    here without touching sgf.py)."""
    obs = env.reset(seed)
    generator = torch.Generator().manual_seed(seed)
    a_prev = evaluate.start_pose(obs)
    plan = env.expert()
    executed, kept, rollbacks, errors = 0, 0, 0, []
    while executed < budget and not env.success():
        try:
            action = train.policy_action(next(plan))  # a batch of one, as evaluate.run_episode's actor gives
        except StopIteration:  # the plan is spent
            break
        allow = rollbacks < cfg.max_rollbacks and executed + 1 < budget  # evaluate.run_episode's `allow`
        _, info = env.step(train.env_action(action))
        executed += 1
        if not info["ok"]:
            errors.append(info["error"])
        if allow and alarm(kept):  # Algorithm 1 lines 15-16, on a false alarm
            target = sgf.rollback_target(a_prev, cfg.rollback_noise, cfg.bounds, generator)
            if keep_gripper:
                target["gripper_open"] = bool(env.robot.gripper_open)
            _, info = env.step(train.env_action(target))
            executed += 1
            rollbacks += 1
            if not info["ok"]:
                errors.append("rollback: " + info["error"])
            plan = env.expert()  # re-plan from the live state
        else:
            a_prev = action
            kept += 1
    return {"success": bool(env.success()), "rollbacks": rollbacks, "key_poses": executed, "errors": errors}


def once_after(j: int):
    """A detector that raises one false alarm, right after kept key pose j."""
    fired = []

    def alarm(kept: int) -> bool:
        if kept == j and not fired:
            fired.append(kept)
            return True
        return False
    return alarm


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seeds", type=int, default=10, help="test seeds per task")
    parser.add_argument("--tasks", default="", help="comma-separated task names, table2 or all16; empty: Table 1's ten")
    parser.add_argument("--random-position", action="store_true",
                        help="one random rollback position j per seed instead of every j")
    parser.add_argument("--alarm-prob", type=float, default=None,
                        help="instead of one rollback: a false alarm after each step with this probability "
                             "(up to Config.max_rollbacks per episode); None: one forced rollback")
    parser.add_argument("--keep-gripper", action="store_true",
                        help="simulate a rollback that keeps the hand's gripper state instead of a_prev's")
    parser.add_argument("--budget-factor", type=float, default=3.0, help="key-pose budget / the expert's key poses")
    parser.add_argument("--verbose", action="store_true", help="print every failed episode")
    args = parser.parse_args()
    try:
        names = tasks.resolve_tasks(args.tasks)
    except ValueError as e:
        parser.error(str(e))
    cfg = sgf.Config()
    rng = np.random.default_rng(0)
    mode = (f"false alarms with probability {args.alarm_prob} per step" if args.alarm_prob is not None
            else "one false alarm after key pose j")
    gripper = "the hand's current" if args.keep_gripper else "a_prev's"
    print(f"{mode}; the rollback keeps {gripper} gripper state; budget {args.budget_factor} x the expert's "
          f"key poses; {args.seeds} test seeds per task\n")
    print("| task | clean expert | after false alarms | per rollback position j | mean rollbacks | s |")
    print("| --- | --- | --- | --- | --- | --- |")
    total_ok = total = 0
    for name in names:
        env = tasks.make(name, **FAST)
        start = time.time()
        clean_ok, by_j, rollbacks = 0, {}, []
        for i in range(args.seeds):
            seed = tasks.SPLIT_SEEDS["test"] + i
            n, ok = clean_key_poses(env, seed)
            clean_ok += ok
            keyframes = evaluate.expert_keyframes(name, seed, None, FAST["image_size"], FAST["n_views"])
            budget = tasks.key_pose_budget(args.budget_factor, keyframes)
            if args.alarm_prob is not None:
                episode_rng = np.random.default_rng([seed, 7])
                alarms = {"any": lambda kept: bool(episode_rng.random() < args.alarm_prob)}
            else:
                positions = [int(rng.integers(n))] if args.random_position else range(n)
                alarms = {j: once_after(j) for j in positions}
            for j, alarm in alarms.items():
                r = episode_with_false_alarms(env, seed, alarm, budget, cfg, args.keep_gripper)
                by_j.setdefault(j, []).append(r["success"])
                rollbacks.append(r["rollbacks"])
                if args.verbose and not r["success"]:
                    print(f"  {name} seed {seed} j={j}: failed after {r['key_poses']}/{budget} key poses, "
                          f"{r['rollbacks']} rollbacks{'; ' + '; '.join(r['errors']) if r['errors'] else ''}",
                          file=sys.stderr)
        env.close()
        results = [s for v in by_j.values() for s in v]
        total_ok += sum(results)
        total += len(results)
        per_j = ", ".join(f"j={j}: {100 * np.mean(v):.0f}% ({len(v)})" for j, v in sorted(by_j.items())
                          if j != "any") or "-"
        print(f"| {name} | {100 * clean_ok / args.seeds:.0f}% | {100 * np.mean(results):.0f}% | {per_j} | "
              f"{np.mean(rollbacks):.2f} | {time.time() - start:.0f} |", flush=True)
    print(f"\nall tasks after false alarms: {total_ok}/{total} ({100 * total_ok / max(total, 1):.1f}%)")


if __name__ == "__main__":
    main()
