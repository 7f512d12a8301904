"""How well does each detector's d find the failed key-pose steps of an evaluation?

The paper thresholds one d (Eq. 8). Every step that evaluate.run_episode logs under injected
failures (and on validation) carries six: Eq. (8), the outlier shares of evaluate.py's default
detector, and each of them model-free (the cloud before the action against the one after). This
study scores them on the uncorrected runs of each actor: precision and recall at each detector's
label-free tau (the same quantile rule on the same clean validation steps), the AUROC, and the
AUROC by kind of injected failure. Its episodes are those of the main command's injected-failure
extra (the same keys), so after `python evaluate.py` it runs none of them again.

    python studies/failure_detection.py --out runs/reference/eval   # its report: OUT/failure_detection.md

It takes evaluate.py's flags. studies/expert_plan.py and studies/policy_oracle.py print these
tables in their reports too (the policy-failure oracle's labels beside the injected ones).
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import evaluate  # noqa: E402

DETECTOR_ROWS = (("eq8", "foresight, Eq. (8) Chamfer (m^2)"),
                 ("visible_outliers", "foresight, visible outlier share (not Eq. 8)"),
                 ("d_free", "model-free: Chamfer(pre, post) (m^2)"),
                 ("visible_outliers_free", "model-free: visible outlier share(pre, post)"),
                 ("object_outliers", "foresight, the largest visible outlier share of one object (not Eq. 8)"),
                 ("object_outliers_free", "model-free: the largest visible outlier share of one object(pre, post)"))
FAILURE_EVENTS = ("slip", "disturbance", "pose_noise", "grasp_lost")  # the kinds of failure the AUROC table splits


def detection_tables(args, tau, val_steps, test, md, rows_csv, summary) -> None:
    """Failure detection on the uncorrected runs of each actor, against the injected ground truth
    and (studies/policy_oracle.py) the actor's own failures; then the AUROC by kind of injected
    failure. Each row's threshold is the label-free quantile rule on the clean validation steps
    (the row of --detector is the tau Algorithm 1 used). A table writer of evaluate.write_reports."""
    used = evaluate.DETECTOR_KEYS[args.detector]
    for prefix, actor in (("", "learned policy"), ("expert-", "scripted expert")):
        base = [s for r in test if r["condition"] == prefix + "off" for s in r["steps"]]
        if not base:
            continue
        injected, labelled = any(s["failure"] for s in base), all("policy_failure" in s for s in base)
        if not (injected or labelled):  # the clean protocol: nothing to score d against
            md.append(f"No failure was injected into the {actor}'s {len(base)} key-pose steps, so there is no label "
                      "to score the detectors against (this table needs --slip-prob or --disturbance-prob, or "
                      "studies/policy_oracle.py for the actor's own failures).\n")
            continue
        for label_key, tag in ([("failure", "")] if injected else []) + ([("policy_failure", "policy_")] if labelled else []):
            y = [s[label_key] for s in base]
            det = []
            for key, label in DETECTOR_ROWS:
                scores = [s[key] for s in base]
                threshold = tau if key == used else evaluate.choose_tau(val_steps, args.tau_quantile, key)
                p, r = precision_recall(np.array(scores) > threshold, y)
                det.append([label + (" (used)" if key == used else ""), f"{threshold:.3g}",
                            evaluate.fmt(100 * p), evaluate.fmt(100 * r), f"{auroc(scores, y):.3f}"])
                summary[f"{prefix}{tag}auroc_{key}"] = auroc(scores, y)
                rows_csv.append({"table": f"{tag}detection", "condition": f"{prefix}{key}", "task": "", "seed": "",
                                 "success": "", "tau": threshold, "precision": det[-1][2], "recall": det[-1][3],
                                 "auroc": det[-1][4]})
            if label_key == "failure":
                title = f"Failure detection, {actor} without correction ({sum(y)} failures in {len(y)} key-pose steps)"
            else:
                lost = sum(s["expert_could_finish"] and not s["expert_can_finish"] for s in base)
                nothing = sum(s["policy_failure"] for s in base) - lost
                title = (f"Detecting the {actor}'s own failures without correction (the policy-failure oracle: {sum(y)} "
                         f"of {len(y)} key-pose steps failed; after {lost} the expert could no longer finish, "
                         f"{nothing} closed the hand on nothing)")
            md.append(f"## {title}\n\n" + evaluate.markdown_table(
                ["detector", "threshold", "precision (%)", "recall (%)", "AUROC"], det) + "\n")
            summary[prefix + tag + "auroc"] = summary[f"{prefix}{tag}auroc_{used}"]
        if injected:
            md += failure_kind_table(base)


def event_of(step: dict, event: str) -> bool:
    """Did this logged step have `event` (an injected event type, or 'grasp_lost': the hand ran without its object)?"""
    return bool(step.get("grasp_lost")) if event == "grasp_lost" else event in step.get("events", [])


def precision_recall(flags, labels) -> tuple[float, float]:
    flags, labels = np.asarray(flags, dtype=bool), np.asarray(labels, dtype=bool)
    tp = (flags & labels).sum()
    precision = tp / flags.sum() if flags.sum() else float("nan")
    recall = tp / labels.sum() if labels.sum() else float("nan")
    return float(precision), float(recall)


def auroc(scores, labels) -> float:
    """Area under the ROC curve by the rank-sum (Mann-Whitney U) statistic; ties count half."""
    scores, labels = np.asarray(scores, dtype=float), np.asarray(labels, dtype=bool)
    pos, neg = scores[labels], scores[~labels]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def failure_kind_table(base: list) -> list[str]:
    """Each detector's AUROC on each kind of injected failure, its steps against the correct ones."""
    by_event = []
    correct = [s for s in base if not s["failure"]]
    for event in FAILURE_EVENTS:
        hit = [s for s in base if s["failure"] and event_of(s, event)]
        if hit and correct:
            labels = [1] * len(hit) + [0] * len(correct)
            by_event.append([event, str(len(hit))] + [f"{auroc([s[key] for s in hit + correct], labels):.3f}"
                                                      for key, _ in DETECTOR_ROWS])
    if not by_event:
        return []
    return [f"AUROC by kind of failure (its steps against the {len(correct)} correct ones):\n\n"
            + evaluate.markdown_table(["failure", "steps"] + [label for _, label in DETECTOR_ROWS], by_event) + "\n"]


PROTOCOL, EXTRA = evaluate.Args(), evaluate.injected_experiment(evaluate.Args())  # the main command's injected extra
DEFAULTS = {f.name: getattr(EXTRA, f.name) for f in dataclasses.fields(EXTRA)
            if getattr(EXTRA, f.name) != getattr(PROTOCOL, f.name)}  # what the extra changes: its settings, its keys


def parse_args(argv=None) -> evaluate.Args:
    return evaluate.parse_args(argv, __doc__, **DEFAULTS)


def main(argv=None) -> dict:
    args = parse_args(argv)
    return evaluate.interruptible(lambda: evaluate.run_evaluation(args, report="failure_detection",
                                                                  tables=[detection_tables]), args.out)


if __name__ == "__main__":
    main()
