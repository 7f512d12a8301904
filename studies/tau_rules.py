"""Does choosing tau by validation success (Table 5's rule) beat the label-free quantile rule?

Table 5's rule: over the taus at SWEEP_QUANTILES of d on the clean validation steps, the one whose
corrected rows succeed most often on the validation episodes (with this run's failure injection;
never a failure label). The protocol then runs at that tau; compare its tables with evaluate.py's
at the quantile rule's tau.

    python studies/tau_rules.py --out runs/reference/tau_rules

It takes evaluate.py's flags; its report is evaluate.py's, in OUT/results.md.
"""
from __future__ import annotations

import dataclasses
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

import evaluate  # noqa: E402
import tasks  # noqa: E402

SWEEP_QUANTILES = (0.5, 0.7, 0.8, 0.9, 0.95)  # the candidate taus, as quantiles of the clean validation d


def best_tau(taus: list, success: list) -> float:
    """The tau of the best validation success; of equal ones the largest (the fewest rollbacks)."""
    best = max(success)
    return max(t for t, s in zip(taus, success) if s == best)


def validation_sweep(args: evaluate.Args) -> tuple[float, str]:
    """(tau, where it comes from) by Table 5's rule on the validation episodes."""
    names = tasks.resolve_tasks(args.tasks)
    corrected = [r for r in evaluate.protocol_rows(args) if r.endswith("on")]
    if args.val_episodes < 1 or not corrected:
        raise SystemExit("tau_rules.py: error: the rule needs validation episodes and a row with Algorithm 1")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "episodes.jsonl")
    done = evaluate.load_done(path)
    val = evaluate.run_jobs(evaluate.make_jobs("val", names, [0], args.val_episodes, ["off"], None, args, split="val",
                                               injection=evaluate.CLEAN), args, path, done)
    steps = [s for r in val for s in r["steps"]]
    taus = sorted({evaluate.choose_tau(steps, q) for q in SWEEP_QUANTILES})
    success = [100.0 * np.mean([r["success"] for r in evaluate.run_jobs(
        evaluate.make_jobs("valsweep", names, [0], args.val_episodes, corrected, t, args, split="val"),
        args, path, done)]) for t in taus]
    tau = best_tau(taus, success)
    return tau, ("the best success of " + ", ".join(corrected) + f" on {args.val_episodes} validation episodes per "
                 "task over the taus at the " + ", ".join(f"{q:.0%}" for q in SWEEP_QUANTILES)
                 + " quantiles of d on the clean validation steps: "
                 + ", ".join(f"{t:.3g} -> {s:.1f} %" for t, s in zip(taus, success)))


def parse_args(argv=None) -> evaluate.Args:
    return evaluate.parse_args(argv, __doc__, out="runs/reference/tau_rules")


def main(argv=None) -> dict:
    args = parse_args(argv)

    def run():
        tau, source = validation_sweep(args)
        return evaluate.run_evaluation(dataclasses.replace(args, tau=tau), tau_source=source)
    return evaluate.interruptible(run, args.out)


if __name__ == "__main__":
    main()
