"""What would a perfect detector of the policy's own failures add on the clean protocol?

Every test step of the learned policy is labelled by the scripted expert, tried from the states
before and after it (tasks.expert_probe, ~0.2 s a step): the step failed when the expert could
finish from before it but no longer from after it, or when the hand closed on nothing where the
expert's own next key pose would have grasped. The report scores every detector against that
label and adds the row 'policy-oracle': Algorithm 1 with the label as d, the ceiling of
self-correction on clean execution.

    python studies/policy_oracle.py --out runs/reference/policy_oracle   # 10 test episodes per task x 3 seeds

It takes evaluate.py's flags; its report is evaluate.py's with studies/failure_detection.py's
tables, in OUT/results.md.
"""
from __future__ import annotations

import dataclasses
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import evaluate  # noqa: E402
import failure_detection  # noqa: E402
import train  # noqa: E402

ROW = "policy-oracle"


def policy_failure(before: dict, after: dict) -> bool:
    """The verdict on one executed step, from tasks.expert_probe of the states before and after it
    (`after`: the step's info with its probe and closed_on_nothing)."""
    lost = before["finishes"] and not after["probe"]["finishes"]
    return bool(lost or (after["closed_on_nothing"] and before["first_grasps"]))


class LabelledExecution(evaluate.Execution):
    """Line 6 that also probes the expert from the state each call leaves and notes whether the hand
    closed on nothing; `probe` is the one from before the step. Its truth is the verdict."""

    def __init__(self, env):
        super().__init__(env)
        self.probe = env.expert_probe()

    def execute(self, a: dict) -> dict:
        env = self.env
        action, was_open = train.env_action(a), env.robot.gripper_open
        o, info = env.step(action)
        info = {**info, "probe": env.expert_probe(),
                "closed_on_nothing": bool(was_open and not action.gripper_open and env.held() is None)}
        self.infos.append({**info, "observation": o})
        return o

    def truth(self, P_tilde, P_plus, o_plus) -> float:
        """1 on a step the expert's probes call failed, else 0."""
        return float(policy_failure(self.probe, self.infos[0]))

    def step_labels(self) -> dict:
        step = self.infos[0]
        labels = {"policy_failure": policy_failure(self.probe, step), "expert_could_finish": self.probe["finishes"],
                  "expert_can_finish": step["probe"]["finishes"], "closed_on_nothing": step["closed_on_nothing"]}
        self.probe = self.infos[-1]["probe"]  # after the step, or after its rollback
        return labels


def labelled(jobs: list) -> list:
    """The test jobs, each labelled (its key says so: a labelled result is not an unlabelled one)."""
    return [{**j, "key": dataclasses.replace(evaluate.JobKey.parse(j["key"]), study="policy-labels").text(),
             "label_policy": True, "every_detector": True} for j in jobs]


def episode(job: dict, on_step=None) -> dict:
    """evaluate.run_episode, with the labelled execution on labelled jobs and on the oracle's row."""
    if job.get("label_policy") or job["condition"] == ROW:
        return evaluate.run_episode(job, on_step=on_step, execution=LabelledExecution)
    return evaluate.run_episode(job, on_step=on_step)


DEFAULTS = {"episodes": 10, "perturbations": "none", "sweep": "none",
            "out": "runs/reference/policy_oracle"}  # evaluate.Args fields this study runs with by default


def parse_args(argv=None) -> evaluate.Args:
    return evaluate.parse_args(argv, __doc__, **DEFAULTS)


def main(argv=None) -> dict:
    args = parse_args(argv)
    rows = evaluate.protocol_rows(args) + [ROW]
    return evaluate.interruptible(lambda: evaluate.run_evaluation(args, rows=rows, episode=episode, tag_test=labelled,
                                                                  tables=[failure_detection.detection_tables]),
                                  args.out)


if __name__ == "__main__":
    main()
