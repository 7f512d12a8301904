"""How much does Algorithm 1 add to the scripted expert's plan where execution fails?

The scripted expert's plan, made at reset and followed blindly (planned afresh from the live state
after a rollback), under injected slips and knocks (tasks.INJECTED_FAILURES): without correction,
with Algorithm 1 and with the simulator's truth as d. tau comes from the expert's own clean
validation steps. A perfect plan whose execution fails is where a rollback can pay most.

    python studies/expert_plan.py --out runs/reference/expert_plan   # 10 test episodes per task x 3 seeds

It takes evaluate.py's flags; its report is evaluate.py's with studies/failure_detection.py's
tables, in OUT/results.md.
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import evaluate  # noqa: E402
import failure_detection  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402


class ExpertPlan:
    """run_episode's actor: the expert's key poses planned at reset, planned again after a rollback."""

    def __init__(self, env):
        self.env, self.plan = env, env.expert()

    def next(self) -> dict:
        return train.policy_action(next(self.plan))  # line 4's a; StopIteration when the plan is spent

    def replan(self) -> None:
        self.plan = self.env.expert()


def episode(job: dict, on_step=None) -> dict:
    """evaluate.run_episode with the expert's plan as the actor."""
    return evaluate.run_episode(job, on_step=on_step, actor=ExpertPlan)


DEFAULTS = {**tasks.INJECTED_FAILURES, "episodes": 10, "perturbations": "none", "sweep": "none",
            "out": "runs/reference/expert_plan"}  # evaluate.Args fields this study runs with by default


def parse_args(argv=None) -> evaluate.Args:
    return evaluate.parse_args(argv, __doc__, **DEFAULTS)


def main(argv=None) -> dict:
    args = parse_args(argv)
    rows = ["expert-" + r for r in evaluate.protocol_rows(args)]
    return evaluate.interruptible(lambda: evaluate.run_evaluation(args, rows=rows, episode=episode, judged="expert-off",
                                                                  tables=[failure_detection.detection_tables]),
                                  args.out)


if __name__ == "__main__":
    main()
