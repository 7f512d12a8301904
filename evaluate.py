"""The paper's protocol: closed-loop episodes of the foresight policy without and with
self-correction (Algorithm 1), at CPU scale on the PyBullet suite of tasks.py.

It chooses tau without a failure label on clean validation episodes, then writes the paper's
Table 1 (success per task; Table 2 with --tasks table2), Table 3 (by category, without and with
self-correction), Table 4 (visual perturbations) and Table 5 (success against tau). After the
clean protocol it runs the learned policy under injected slips and knocks, an extra beside the paper.

    python evaluate.py                                   # the committed reference, the paper's protocol, then
                                                         # the learned policy under injected failures (an extra)
    python evaluate.py --checkpoint runs/default/weights.pt --out runs/default/eval
    python evaluate.py --quick --out runs/reference/eval_quick   # a first look: Tables 1 and 3, 3 episodes a cell

Read top to bottom: the protocol (main, run_evaluation); one episode (run_episode, Algorithm 1
at every key pose, and StepDistances: each detector's d on a step, the default one from sgf.py);
the label-free tau rule; the tables. A fence ends the method; below it lies the plumbing (the
command line, jobs, the resume log, the worker processes). The studies beyond the paper
(studies/README.md) are scripts built on run_episode and run_evaluation.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import hashlib
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

try:  # importing torch, pybullet and the tasks takes seconds: a Ctrl-C then stops with one line too
    import numpy as np
    import torch

    import sgf
    import tasks
    import train
except KeyboardInterrupt:
    print("\ninterrupted while starting: nothing was run", file=sys.stderr, flush=True)
    raise SystemExit(130)


TABLE4_TASKS = ("open_drawer", "reach_and_drag")  # the paper's Colosseum tasks
DETECTORS = ("eq8", "visible-outliers", "object-outliers")  # the d that Algorithm 1 thresholds, see Args.detector
DETECTOR_KEYS = {"eq8": "eq8", "visible-outliers": "visible_outliers",  # -> the key of each step's log
                 "object-outliers": "object_outliers"}
TAU_UNITS = {"eq8": "m^2", "visible-outliers": "share of points", "object-outliers": "share of an object's points"}

# without validation episodes: the tau rule's value for reference/ on the 399 clean validation steps of 40
# episodes of its policy
FALLBACK_TAU = {"visible-outliers": 0.0446, "object-outliers": 0.974}

ORACLE_TAU = 0.5  # the oracle detector's d is 1 on a failed step and 0 otherwise
# A row (condition) is an actor and a detector: '' the learned policy or 'expert-' the scripted
# expert's plan (studies/expert_plan.py), then 'off' (never roll back), 'on' (Algorithm 1 with the
# foresight's d) or 'oracle' (Algorithm 1 with a truth as d: the simulator's; studies/policy_oracle.py's
# 'policy-oracle' is the expert's verdict on the policy's own steps).
ROW_MEANINGS = {  # the report's legend of its rows, the protocol's and those of the studies that share its report
    "off": "the checkpoint's policy without self-correction (for the full Eq. (11) training: ManiGaussian-style)",
    "on": "the same policy with Algorithm 1 (self-correction)",
    "oracle": "Algorithm 1 with the simulator's truth as d (the ceiling; it sees injected failures only)",
    "policy-oracle": "Algorithm 1 with the policy-failure oracle as d (a step failed when the scripted expert could "
                     "finish from before it but not after it, or the hand closed on nothing where the expert's next "
                     "key pose grasps; the ceiling on the clean protocol)",
    "expert-off": "the scripted expert's plan, made at reset and followed blindly",
    "expert-on": "that plan wrapped in Algorithm 1",
    "expert-oracle": "that plan with the simulator's truth as d",
}

IGNORE_ROBOT = True  # d compares the scene without the robot's own body (self-filtering)
EPISODE_VIEWS = 0  # an episode renders the front camera alone: the supervision ring serves training only, and
# rendering changes no physics, only the time


# ----------------------------------------------------------------------------------------------
# The protocol: main -> tau from clean validation episodes -> Tables 1-3, Table 5, Table 4 -> the injected-failure extra
# ----------------------------------------------------------------------------------------------

def main(argv=None) -> dict:
    args = parse_args(argv)
    return interruptible(lambda: run_evaluation(args), args.out)


def run_evaluation(args: Args, report: str = "results", rows: list | None = None, episode=None,
                   judged: str = "off", tau_source: str = "given by --tau", tag_test=None, workers=None,
                   tables=()) -> dict:
    """Every table of `args`, written to OUT/REPORT.md and OUT/REPORT.csv; returns the summary.
    A study changes what runs: `rows` (default protocol_rows), `episode` (default run_episode; a
    study's runs it with its own actor or execution), `judged` (the row whose clean validation steps set tau), `tau_source`
    (where a given tau came from), `tag_test` (jobs -> jobs, applied to the test jobs) and `tables`
    (its own table writers, see write_reports). Every
    episode runs in `workers` (a tasks.Workers; None: --workers processes started for this run)."""
    if workers is None:  # one set of worker processes for every table: none starts again, none waits for a table to end
        with tasks.Workers(args.workers) as workers:
            return run_evaluation(args, report, rows, episode, judged, tau_source, tag_test, workers, tables)
    names = tasks.resolve_tasks(args.tasks)
    seeds = [int(s) for s in args.seeds.split(",")]
    cfg, baselines = checked_checkpoints(args, names)
    run = runner(args, episode, workers)  # run(jobs, reuse=()) -> their results, from OUT/episodes.jsonl or run now
    t0 = time.perf_counter()

    # Choose tau without failure labels and never on test: the clean validation episodes of the
    # actor d will judge (no injection, no correction) give d on steps that went as planned; tau is
    # a high quantile of it. The other detectors' thresholds come from the same steps.
    conditions, protocol = (protocol_rows(args), True) if rows is None else (rows, False)
    tau, val_steps = args.tau, []
    if args.val_episodes > 0:
        val = run(make_jobs("val", names, [0], args.val_episodes, [judged], None, args, split="val", injection=CLEAN))
        val_steps = [s for r in val for s in r["steps"]]
    if tau is None and val_steps:
        tau = choose_tau(val_steps, args.tau_quantile)
        alarms = sum(s["d"] > tau for s in val_steps) / len(val_steps)
        tau_source = (f"the d whose false-alarm rate is closest to {1 - args.tau_quantile:.0%} (it is {alarms:.1%}) "
                      f"over {len(val_steps)} key-pose steps of {args.val_episodes * len(names)} clean validation "
                      f"episodes of {'the learned policy' if judged == 'off' else 'the scripted expert'} without "
                      f"correction: their {args.tau_quantile:.0%} quantile, but for ties")
    if tau is None:
        tau, tau_source = fallback_tau(args, cfg)
    corrected_rows = [c for c in conditions if c.endswith("on")]
    rows = conditions + [baseline_row(name) for name, _ in baselines]  # every row of Tables 1, 3 and 4

    def baseline_jobs(phase, task_names, job_seeds, episodes, perturbation=None):
        return [j for name, path in baselines for j in make_jobs(phase, task_names, job_seeds, episodes, [baseline_row(name)],
                                                                 tau, args, perturbation=perturbation, checkpoint=path)]
    test_jobs = make_jobs("test", names, seeds, args.episodes, conditions, tau, args)
    test = run((tag_test(test_jobs) if tag_test else test_jobs) + baseline_jobs("test", names, seeds, args.episodes))

    sweep = []
    if args.sweep != "none" and corrected_rows:
        for t in sweep_taus(args, tau):
            jobs = make_jobs("sweep", names, [0], args.sweep_episodes, corrected_rows, t, args)
            sweep.append((t, run(jobs, reuse=test + [r for _, rs in sweep for r in rs])))

    perts = [] if args.perturbations == "none" else (
        list(tasks.PERTURBATIONS) if args.perturbations == "all" else args.perturbations.split(","))
    p_tasks = [t for t in TABLE4_TASKS if t in names]
    policy_rows = [c for c in conditions if not c.startswith("expert-") and not c.endswith("oracle")] or conditions[:1]
    ran = run([j for p in perts for j in make_jobs("perturb", p_tasks, [0], args.perturbation_episodes, policy_rows,
                                                   tau, args, perturbation=p)
               + baseline_jobs("perturb", p_tasks, [0], args.perturbation_episodes, p)])
    perturbed = [(p, [r for r in ran if r["perturbation"] == p]) for p in perts]
    wall = time.perf_counter() - t0

    summary = write_reports(args, names, seeds, rows, tau, val_steps, tau_source, test, sweep, perturbed, wall, report,
                            tables)
    if protocol and args.injected_episodes and args.self_correction == "both" and not any(
            getattr(args, k) for k in CLEAN):
        summary["injected"] = run_evaluation(injected_experiment(args), "results_injected", workers=workers)
        with open(os.path.join(args.out, "results_injected.md")) as f:
            extra = f.read().replace("\n#", "\n##").removeprefix("# ")
        with open(os.path.join(args.out, f"{report}.md"), "a") as f:
            f.write("\n# An extra experiment beside the paper's protocol: where execution fails\n\n## " + extra)
    return summary


def protocol_rows(args: Args) -> list[str]:
    """The learned policy's rows: without and/or with Algorithm 1, and with failures injected, the
    simulator's truth as d (the ceiling: it sees injected failures only)."""
    rows = {"on": ["on"], "off": ["off"], "both": ["off", "on"]}[args.self_correction]
    return rows + (["oracle"] if any(getattr(args, k) for k in CLEAN) else [])


def injected_experiment(args: Args) -> Args:
    """The extra experiment of a clean run: where execution fails, the learned policy with and
    without Algorithm 1 and with the simulator's truth as d, on the same test seeds, with tau from
    the same clean validation episodes (the same keys, so they are not run again)."""
    return dataclasses.replace(args, **tasks.INJECTED_FAILURES, episodes=args.injected_episodes, self_correction="both",
                               baselines="", perturbations="none", sweep="none", injected_episodes=0)


def baseline_row(name: str) -> str:
    """The row (condition) of the baseline called `name`: its checkpoint without self-correction."""
    return f"{name}-off"


# ----------------------------------------------------------------------------------------------
# One episode: the policy in the loop, Algorithm 1 at every key pose
# ----------------------------------------------------------------------------------------------

class Execution:
    """Line 6 of Algorithm 1 on the env, for one episode: execute(a) steps the env and keeps each
    call's info in `infos` (a step's, then its rollback's; the episode clears it before each
    step). `truth` is line 14's d of the 'oracle' rows: the simulator's word on the step. A study
    that labels steps subclasses it (step_labels, and its own truth)."""

    def __init__(self, env):
        self.env, self.infos = env, []

    def execute(self, a: dict) -> dict:
        o, info = self.env.step(train.env_action(a))
        self.infos.append({**info, "observation": o})
        return o

    def truth(self, P_tilde, P_plus, o_plus) -> float:
        """1 on a step the simulator calls failed, else 0."""
        return float(tasks.step_failed(self.infos[0]))

    def step_labels(self) -> dict:
        """What a study adds to a step's log (called once per step, after it and any rollback)."""
        return {}


@torch.inference_mode()  # nothing of an episode is ever differentiated
def run_episode(job: dict, on_step=None, actor=None, execution=Execution) -> dict:
    """Run one episode; job holds checkpoint, task, env seed, condition, tau, injection, ...
    The condition's last word is the detector: 'off' (never roll back), 'on' (Algorithm 1 with
    job['detector']) or 'oracle' (the execution's truth as d). `actor`, when given, makes line 4's
    a in place of the policy: actor(env) has next() -> a batch of one action (StopIteration when
    done) and replan() after a rollback. on_step, when given, is called after each key-pose step
    with its log entry plus what a picture of it needs: tau, the observations before and after,
    the policy's input, the foresight cloud, the env's info of the step."""
    model, cfg, vocab = train.cached_model(job["checkpoint"], job["device"])
    budget = tasks.key_pose_budget(job["budget_factor"], expert_keyframes(
        job["task"], job["env_seed"], job["perturbation"], cfg.image_size, EPISODE_VIEWS))
    env = tasks.make(job["task"], image_size=cfg.image_size, n_views=EPISODE_VIEWS, slip_prob=job["slip_prob"],
                     pose_noise=job["pose_noise"], disturbance_prob=job["disturbance_prob"], max_steps=budget)
    start = time.perf_counter()
    try:
        obs = env.reset(job["env_seed"], perturbation=job["perturbation"])
        generator = torch.Generator().manual_seed(job["env_seed"])
        a_prev = start_pose(obs)
        timestep, executed, rollbacks, log = 0, 0, 0, []
        detector = job["condition"].rpartition("-")[2]
        plan = actor(env) if actor is not None else None
        run = execution(env)
        while executed < budget and not env.success():
            run.infos = []
            o_before, o = obs, policy_input(obs, env, cfg, vocab, timestep, job["ignore_robot"])
            step_d = StepDistances(env.cameras[0], obs, o, job["ignore_robot"])
            allow = rollbacks < cfg.max_rollbacks and executed + 1 < budget
            oracle = detector == "oracle"
            line14, used = (run.truth, "oracle") if oracle else (step_d.line14(job["detector"]), job["detector"])
            tau = math.inf if detector == "off" or not allow else (ORACLE_TAU if oracle else job["tau"])
            try:
                outcome = sgf.self_correcting_step(model, o, a_prev, run.execute, step_d.cloud_of, tau, generator,
                                                   act=plan.next if plan is not None else None, distance=line14)
            except StopIteration:  # the actor's plan is spent
                break
            info, obs = run.infos[0], outcome.observation  # the step's info; a rollback's follows it
            P_tilde, P_plus, after = outcome.predicted_points, outcome.observed_points, info["observation"]
            executed += len(run.infos)
            step = {"d": outcome.d, "failure": tasks.step_failed(info),
                    "events": [e.get("type") for e in info.get("events", [])], "grasp_lost": bool(info.get("grasp_lost")),
                    "rolled_back": outcome.rolled_back, "ok": bool(info.get("ok", True))}
            step.update(run.step_labels())
            if job.get("every_detector", True):  # every detector's d (studies/failure_detection.py); Algorithm 1's is outcome.d
                step.update(step_d.every(P_tilde, P_plus, after, {DETECTOR_KEYS.get(used): outcome.d}))
            log.append(step)
            if on_step is not None:
                on_step({**step, "tau": tau, "before": o_before, "after": after, "batch": o, "predicted": P_tilde,
                         "camera": env.cameras[0], "info": info})
            if outcome.rolled_back:
                rollbacks += 1  # the arm is back at a^-: same key-pose index, replan from there
                if plan is not None:
                    plan.replan()
            else:
                a_prev = {k: outcome.action[k] for k in ("position", "quaternion", "gripper_open", "avoid_collisions")}
                timestep += 1
        success = bool(env.success())
    finally:
        env.close()
    return {**{k: job[k] for k in ("key", "phase", "condition", "task", "seed", "episode", "env_seed", "tau",
                                   "perturbation")},
            "success": success, "key_poses": executed, "budget": budget, "rollbacks": rollbacks,
            "wall_s": time.perf_counter() - start, "steps": log}


def start_pose(obs: dict) -> dict:
    """a^- at reset (Algorithm 1 line 1): the gripper's pose and open state as the observation gives them."""
    pose = np.asarray(obs["gripper_pose"], dtype=np.float64)
    return {"position": torch.tensor(pose[:3], dtype=torch.float32),
            "quaternion": torch.tensor(pose[3:], dtype=torch.float32),
            "gripper_open": bool(obs["proprio"][0] > 0.5), "avoid_collisions": True}


def policy_input(obs: dict, env, cfg: sgf.Config, vocab: sgf.Vocabulary, timestep: int,
                 ignore_robot: bool) -> dict:
    """A live observation -> a batch of one for the policy; with ignore_robot, the Gaussians that
    come from the robot's own pixels do not count for d (foresight_mask)."""
    batch = train.policy_batch(obs, env.cameras[0], cfg, vocab, timestep)
    if ignore_robot:
        batch["foresight_mask"] = batch["point_labels"] != train.ROBOT_LABEL
    return batch


def scene_cloud(obs: dict, camera: sgf.Camera, ignore_robot: bool, labels: bool = False):
    """The front camera's world cloud inside the workspace, without the robot's own points when
    ignore_robot (what a real robot does by self-filtering with its forward kinematics); with
    `labels`, (cloud, the semantic label of each of its points)."""
    points, keep = sgf.workspace_cloud(torch.as_tensor(obs["depth"][0]), camera, tasks.WORKSPACE_BOUNDS)
    seg = torch.as_tensor(obs["seg"][0].astype(np.int64)).reshape(-1)
    if ignore_robot:
        keep &= seg != train.ROBOT_LABEL
    return (points[keep], seg[keep]) if labels else points[keep]


def robot_pixels(obs: dict) -> torch.Tensor:
    """[H,W] bool: the front camera's pixels that show the robot (what self-filtering knows)."""
    return torch.as_tensor(obs["seg"][0].astype(np.int64)) == train.ROBOT_LABEL


@functools.lru_cache(maxsize=None)
def expert_keyframes(task: str, seed: int, perturbation, image_size: int, n_views: int) -> int:
    """Key poses of the clean expert episode; every condition of a (task, seed) shares one run."""
    env = tasks.make(task, image_size=image_size, n_views=n_views)
    try:
        env.reset(seed, perturbation=perturbation)
        return sum(1 for _ in env.expert())
    finally:
        env.close()


# ----------------------------------------------------------------------------------------------
# The default d (sgf.object_outlier_distance, beside Eq. (8)) and the other detectors on one step
# ----------------------------------------------------------------------------------------------

NOT_OBJECTS = tuple(tasks.SEMANTIC_CLASSES.index(c) for c in ("background", "table", "robot"))


class StepDistances:
    """The distances of one key-pose step that start from observation `obs` (`o`: its policy
    input): the clouds Algorithm 1 compares (scene_cloud) and each detector's d, as functions of
    (P~, P+, o+) as sgf.self_correcting_step's `distance` takes them."""

    def __init__(self, camera: sgf.Camera, obs: dict, o: dict, ignore_robot: bool):
        self.camera, self.ignore_robot = camera, ignore_robot
        self.before, self.before_labels = scene_cloud(obs, camera, ignore_robot, labels=True)
        self.robot_before = robot_pixels(obs)
        labels = o["point_labels"][0]  # of the Gaussians; P~ keeps those of foresight_mask
        self.tilde_labels = labels[o["foresight_mask"][0]] if "foresight_mask" in o else labels
        self._seen = (None, None, None)  # (observation, its scene cloud, their labels): the last one asked for

    def cloud_and_labels(self, o: dict) -> tuple:
        if self._seen[0] is not o:
            self._seen = (o, *scene_cloud(o, self.camera, self.ignore_robot, labels=True))
        return self._seen[1:]

    def cloud_of(self, o: dict) -> torch.Tensor:
        return self.cloud_and_labels(o)[0]

    def visible_outliers(self, P_tilde, P_plus, o_plus) -> torch.Tensor:
        return sgf.visible_outlier_distance(P_tilde, P_plus, self.camera, self.robot_before, robot_pixels(o_plus))

    def object_outliers(self, P_tilde, P_plus, o_plus, P_labels=None) -> torch.Tensor:
        """P_labels: the labels of P_tilde's points (default: the foresight's Gaussians')."""
        return sgf.object_outlier_distance(P_tilde, self.tilde_labels if P_labels is None else P_labels, P_plus,
                                           self.cloud_and_labels(o_plus)[1], self.camera, self.robot_before,
                                           robot_pixels(o_plus), NOT_OBJECTS)

    def line14(self, detector: str):
        """The `distance` for sgf.self_correcting_step: None is Eq. (8) itself."""
        return {"eq8": None, "visible-outliers": self.visible_outliers, "object-outliers": self.object_outliers}[detector]

    def every(self, P_tilde, P_plus, o_plus, known: dict) -> dict:
        """Every detector's d, for studies/failure_detection.py (the ones in `known` are not computed again)."""
        pick = lambda key, f: known[key] if key in known else float(f())  # noqa: E731
        return {"d_free": float(sgf.chamfer_distance(self.before, P_plus)),
                "eq8": pick("eq8", lambda: sgf.chamfer_distance(P_tilde, P_plus)),
                "visible_outliers": pick("visible_outliers", lambda: self.visible_outliers(P_tilde, P_plus, o_plus)),
                "visible_outliers_free": float(self.visible_outliers(self.before, P_plus, o_plus)),
                "object_outliers": pick("object_outliers", lambda: self.object_outliers(P_tilde, P_plus, o_plus)),
                "object_outliers_free": float(self.object_outliers(self.before, P_plus, o_plus, self.before_labels))}


# ----------------------------------------------------------------------------------------------
# The label-free tau rule, and Table 5's taus around it
# ----------------------------------------------------------------------------------------------

def choose_tau(steps: list, quantile: float, key: str = "d") -> float:
    """The label-free threshold: over the key-pose steps of clean episodes of the actor that d will
    judge, the observed d whose false-alarm rate (the share of those steps with d above it) is
    closest to 1 - quantile, the larger of two as close. That is d's `quantile` but where many
    steps share one value: a share of points saturates at 1, and when more than 1 - quantile of
    the steps sit there, the quantile is 1, a threshold no step can pass. Nothing here reads a
    failure label."""
    d = np.sort(np.array([s[key] for s in steps], dtype=float))
    if not len(d):
        return math.inf
    values = np.unique(d)
    above = len(d) - np.searchsorted(d, values, side="right")  # steps with d > each value
    gap = np.abs(above - (1.0 - quantile) * len(d))
    return float(values[len(values) - 1 - np.argmin(gap[::-1])])  # argmin of the reversed: the larger on a tie


def fallback_tau(args: Args, cfg: sgf.Config) -> tuple[float, str]:
    """tau when neither --tau nor validation episodes give one: (tau, where it comes from)."""
    if args.detector == "eq8":
        return cfg.tau, "the checkpoint's Config.tau"
    return FALLBACK_TAU[args.detector], "the reference run's value of the quantile rule"


def sweep_taus(args: Args, tau: float) -> list[float]:
    """Table 5's taus: --sweep's, or with 'auto' 0.5-3 x the chosen tau, those of a share capped at 1
    (d <= 1, so every tau from 1 on gives the row without correction)."""
    if args.sweep != "auto":
        return [float(t) for t in args.sweep.split(",")]
    taus = [tau * f for f in (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)]
    return sorted({min(t, 1.0) for t in taus}) if TAU_UNITS[args.detector].startswith("share") else taus


# ----------------------------------------------------------------------------------------------
# The tables: Tables 1-5 (the report's wall-time line, wall_lines, lies below the fence)
# ----------------------------------------------------------------------------------------------

def write_reports(args, names, seeds, conditions, tau, val_steps, tau_source, test, sweep, perturbed, wall,
                  name: str = "results", tables=()) -> dict:
    """Write `name`.md and `name`.csv under args.out, one section per table, print the markdown and
    return the headline numbers (each row's average success). Each of `tables` (a study's) is
    called as table(args, tau, val_steps, test, md, rows_csv, summary) after Table 3 and adds its
    sections, csv rows and numbers."""
    md, rows_csv = report_header(args, names, seeds, conditions, tau, tau_source), []
    first = success_tables(names, seeds, conditions, test, md, rows_csv)
    summary = category_table(conditions, first, test, md, rows_csv)
    for table in tables:  # a study's tables (studies/failure_detection.py)
        table(args, tau, val_steps, test, md, rows_csv, summary)
    if sweep:
        threshold_table(args, sweep, test, conditions, md, rows_csv)
    if perturbed:
        perturbation_table(args, perturbed, test, conditions, md, rows_csv)
    md += wall_lines(args, test, sweep, perturbed, wall)
    text = "\n".join(md)
    with open(os.path.join(args.out, f"{name}.md"), "w") as f:
        f.write(text)
    write_csv(os.path.join(args.out, f"{name}.csv"), rows_csv)
    print(text)
    return summary


def report_header(args, names, seeds, conditions, tau, tau_source) -> list[str]:
    """The report's title, what ran (episodes, injection, budget, detector and tau) and the legend of its rows."""
    md = [f"# Evaluation of {args.checkpoint}\n"]
    episodes = "Test episodes" if args.split == "test" else "Validation episodes (--split val)"
    if args.quick:
        n, full = args.episodes * len(seeds) * len(names), Args.episodes * len(Args.seeds.split(",")) * len(names)
        md.append(f"--quick: a first look, not a result: {n} episodes a row, so a row's average has a standard "
                  f"error of up to {50 / math.sqrt(n):.1f} points (the main command: {full}).\n")
    md.append(f"{episodes}: {args.episodes} per task x seeds {seeds}; failure injection: slip {args.slip_prob}, "
              f"pose noise {args.pose_noise} m, disturbance {args.disturbance_prob}; key-pose budget "
              f"{args.budget_factor} x the expert's. Detector d: {args.detector}; tau = {tau:.3g} {TAU_UNITS[args.detector]} "
              f"({tau_source}).\n")
    meanings = {**ROW_MEANINGS, **{baseline_row(name): f"the baseline checkpoint {path} without self-correction"
                                   for name, path in parse_baselines(args.baselines)}}
    md.append("Rows: " + "; ".join(f"`{c}`: {meanings[c]}" for c in conditions) + ".\n")
    return md


def success_tables(names, seeds, conditions, test, md, rows_csv) -> dict:
    """Table 1 (the paper's ten tasks) and Table 2 (HiveFormer's six): success per task. Returns
    each row's per-seed success on Table 1's tasks (all tasks where none of them ran), which
    Table 3 and the averages use."""
    tables = {c: success_by(test, c, names, seeds) for c in conditions}
    groups = [("1", "Table 1: success rate (%) per task", [n for n in names if n not in tasks.TABLE2_TASK_NAMES]),
              ("2", "Table 2: success rate (%) on HiveFormer's tasks", [n for n in names if n in tasks.TABLE2_TASK_NAMES])]
    for number, title, group in groups:
        if not group:
            continue
        header = ["condition"] + [n.replace("_", " ") for n in group] + ["Average: mean+-std over seeds (best seed)"]
        rows = []
        for c in conditions:
            rows.append([c] + [fmt(np.nanmean(tables[c][n])) for n in group]
                        + [average_cell({n: tables[c][n] for n in group})])
            for n in group:
                for si, rate in zip(seeds, tables[c][n]):
                    rows_csv.append({"table": number, "condition": c, "task": n, "seed": si, "success": rate})
        md.append(f"## {title}\n\n" + markdown_table(header, rows) + "\n")
    first = [n for n in names if n not in tasks.TABLE2_TASK_NAMES] or list(names)
    return {c: {n: tables[c][n] for n in first} for c in conditions}


def success_by(results: list, condition: str, names, seeds) -> dict:
    """{task: [success rate per seed]} in percent."""
    table = {}
    for task in names:
        table[task] = []
        for s in seeds:
            rs = [r["success"] for r in results if r["condition"] == condition and r["task"] == task and r["seed"] == s]
            table[task].append(100.0 * np.mean(rs) if rs else float("nan"))
    return table


def average_row(table: dict) -> tuple[float, float, float]:
    """Average over tasks: (mean over tasks and seeds, std over seeds, best seed)."""
    per_seed = np.nanmean(np.array(list(table.values())), axis=0)  # [seeds]
    return float(per_seed.mean()), float(per_seed.std()), float(per_seed.max())


def average_cell(table: dict) -> str:
    m, s, best = average_row(table)
    return f"{m:.1f}+-{s:.1f} (best {best:.1f})"


def category_table(conditions, tables, test, md, rows_csv) -> dict:
    """Table 3: the categories, without / with self-correction; then what self-correction adds and
    how often each correcting row rolled back. Returns each row's average success."""
    cats = ["Planning", "Long", "Tools", "Motion", "Screw", "Occlusion"]
    rows = []
    for c in conditions:
        g = categories_of(tables[c])
        rows.append([c] + [fmt(g.get(k, float("nan"))) for k in cats] + [average_cell(tables[c])])
        for k in cats:
            rows_csv.append({"table": "3", "condition": c, "task": k, "seed": "", "success": g.get(k, float("nan"))})
    md.append("## Table 3: self-correction ablation by category (%)\n\n" + markdown_table(["condition"] + cats + ["Average"], rows) + "\n")
    summary = {c: average_row(tables[c])[0] for c in conditions}
    for actor, prefix in (("the learned policy", ""), ("the scripted expert's plan", "expert-")):
        if prefix + "on" in summary and prefix + "off" in summary:
            md.append(f"Self-correction adds {summary[prefix + 'on'] - summary[prefix + 'off']:+.1f} points of "
                      f"average success to {actor}.\n")
    for c in [c for c in conditions if c.endswith("on") or c.endswith("oracle")]:
        runs = [r for r in test if r["condition"] == c]
        if runs:  # how often Algorithm 1 fired, and whether the episodes it fired in ended well
            fired = [r["success"] for r in runs if r["rollbacks"]]
            rate = 100.0 * np.mean(fired) if fired else float("nan")
            md.append(f"`{c}` rolled back {sum(r['rollbacks'] for r in runs)} times in {len(runs)} test episodes "
                      f"({len(fired)} episodes had a rollback, {fmt(rate)} % of them succeeded).\n")
    return summary


def categories_of(table: dict) -> dict:
    groups = {}
    for task, rates in table.items():
        if task in tasks.CATEGORIES:  # Table 2's tasks have no category
            groups.setdefault(tasks.CATEGORIES[task], []).append(np.nanmean(rates))
    return {c: float(np.mean(v)) for c, v in groups.items()}


def threshold_table(args, sweep, test, conditions, md, rows_csv) -> None:
    """Table 5: success against tau, beside each swept row's level without correction."""
    swept, series, references = sweep_summary(sweep, test, conditions, args.sweep_episodes)
    rows = []
    for n, (t, _) in enumerate(sweep):
        rows.append([f"{t:.3g}"] + [f"{fmt(ys[n][0])} +- {fmt(ys[n][1])}" for ys in series])
        rows_csv += [{"table": "5", "condition": c, "task": "all", "seed": 0, "success": ys[n][0], "tau": t}
                     for c, ys in zip(swept, series)]
    rows.append(["without correction (" + ", ".join(name for name, _ in references) + ")"]
                + [fmt(level) for _, level in references])
    md.append(f"## Table 5: success (%) against tau ({args.sweep_episodes} episodes per task, seed 0; +- one "
              f"standard error)\n\n" + markdown_table([f"tau ({TAU_UNITS[args.detector]})"] + swept, rows) + "\n")


def sweep_summary(sweep: list, test: list, rows: list, episodes: int) -> tuple[list, list, list]:
    """Table 5: the swept rows (in `rows` order), each one's (success, standard error) per tau, and
    each one's row without correction on the same episodes (test seed 0, the first `episodes`)
    as (name, success)."""
    swept = sorted({r["condition"] for _, rs in sweep for r in rs}, key=rows.index)
    series = [[mean_and_error([r["success"] for r in rs if r["condition"] == c]) for _, rs in sweep] for c in swept]
    uncorrected = [next(off for off, on in TWINS.items() if on == c) for c in swept]
    references = [(off, mean_and_error([r["success"] for r in test if r["condition"] == off and r["seed"] == 0
                                        and r["episode"] < episodes])[0]) for off in uncorrected]
    return swept, series, references


def mean_and_error(successes: list) -> tuple[float, float]:
    """Success (%) of these episodes and its standard error (%): the sample std over sqrt(n)."""
    x = 100.0 * np.asarray(successes, dtype=float)
    if len(x) == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def perturbation_table(args, perturbed, test, conditions, md, rows_csv) -> None:
    """Table 4: success under each visual perturbation, below the unperturbed cell of Table 1's episodes."""
    rows = []
    cols = sorted({(r["condition"], r["task"]) for _, rs in perturbed for r in rs},
                  key=lambda ct: (ct[1], conditions.index(ct[0])))
    row = ["none (Table 1's test episodes)"]
    for c, t in cols:  # the unperturbed cell, for reference
        row.append(fmt(100.0 * np.mean([r["success"] for r in test if r["task"] == t and r["condition"] == c])))
    rows.append(row)
    for p, rs in perturbed:
        row = [p]
        for c, t in cols:
            rate = 100.0 * np.mean([r["success"] for r in rs if r["task"] == t and r["condition"] == c])
            row.append(fmt(rate))
            rows_csv.append({"table": "4", "condition": f"{c} {p}", "task": t, "seed": 0, "success": rate})
        rows.append(row)
    md.append(f"## Table 4: success (%) under visual perturbations ({args.perturbation_episodes} episodes per cell, "
              f"seed 0)\n\n"
              + markdown_table(["perturbation"] + [f"{t} ({c})" for c, t in cols], rows) + "\n")


# ==============================================================================================
# The method ends here. Below: the command line, the jobs and their keys, the twin copies, the resume
# log, the worker processes and the signals (plumbing a reader of the protocol may skip)
# ==============================================================================================

# Every episode of a run goes to one set of --workers processes. Every finished episode is
# appended to OUT/episodes.jsonl under a key that names the checkpoint by its content; a rerun
# with the same OUT skips them, and another checkpoint runs its own. Ctrl-C or SIGTERM cancels the
# running episodes and exits with 130; the same command continues.


# ----------------------------------------------------------------------------------------------
# The command line: Args (what --help shows), then parse_args
# ----------------------------------------------------------------------------------------------

arg = train.arg  # a dataclass field that carries its --help text


def setting(default, help: str):
    """A field of Args that is not a flag of its own: `--set NAME=VALUE` changes it (the studies and
    the tests use it; the paper's protocol never needs it)."""
    return dataclasses.field(default=default, metadata={"help": help, "flag": False})


@dataclass
class Args:
    checkpoint: str = arg("reference/weights.pt", "a train.py checkpoint or weights.pt; the default is the "
                          "committed reference run")
    baselines: str = arg("", "more rows: comma-separated NAME=CHECKPOINT, each run without self-correction "
                             "(e.g. peract=runs/peract/weights.pt)")
    tasks: str = arg("", "comma-separated task names, 'table2' (Table 2's six) or 'all16'; empty or 'all': "
                         "Table 1's ten (tasks.TASK_NAMES)")
    episodes: int = arg(25, "test episodes per task and seed (paper: 25)")
    seeds: str = arg("0,1,2", "comma-separated evaluation seeds (paper: 3)")
    tau: float | None = arg(None, "threshold on d (m^2 for eq8, a share of points for visible-outliers and object-outliers); "
                                  "None: chosen on the validation episodes", type=float)
    self_correction: str = arg("both", "run the learned policy with Algorithm 1's rollback on, off or both")
    slip_prob: float = arg(0.0, "failure injection (0: the paper's protocol): probability that a grasp slips; "
                                "with any injection the simulator's truth as d is a row too")
    disturbance_prob: float = arg(0.0, "failure injection: probability of a nudge after a step (e.g. 0.1)")
    perturbations: str = arg("all", "Table 4: comma-separated tasks.PERTURBATIONS, 'all' or 'none'")
    detector: str = arg("object-outliers", "d: 'eq8' (the paper's Chamfer), 'visible-outliers' "
                                            "(visible_outlier_distance) or 'object-outliers' "
                                            "(object_outlier_distance, per task object)")
    workers: int = arg(2, "parallel episode processes")
    out: str = arg("runs/reference/eval", "folder for episodes.jsonl (the resume log), results.md and results.csv; "
                                          "another --checkpoint's default is the eval folder beside it")
    quick: bool = arg(False, "a first look: Tables 1 and 3 from 3 test episodes per task and seed, into OUT_quick "
                             "(its numbers are mostly noise)")
    # Settings (--set NAME=VALUE)
    sweep: str = setting("auto", "Table 5's taus: comma-separated, 'auto' (0.5-3 x the chosen tau) or 'none'")
    sweep_episodes: int = setting(8, "episodes per task for each swept tau (seed 0 only)")
    perturbation_episodes: int = setting(25, "episodes per Table 4 task and perturbation (seed 0 only; paper: 25)")
    val_episodes: int = setting(4, "clean validation episodes per task, without correction, whose d sets tau")
    tau_quantile: float = setting(0.95, "tau = the d of those steps whose false-alarm rate is closest to 1 - this")
    injected_episodes: int = setting(3, "after a clean run with self-correction both: test episodes per task and "
                                        "seed of the learned policy under tasks.INJECTED_FAILURES, into "
                                        "OUT/results_injected.md (0: none)")
    pose_noise: float = setting(0.0, "failure injection: sigma of the commanded position noise, m")
    budget_factor: float = setting(3.0, "key-pose budget per episode = this x the expert's key poses")
    split: str = setting("test", "the tables' episodes: 'test', or 'val' to compare recipes without the test split "
                                 "(with seeds 1,2: seed 0's first val_episodes choose tau)")
    device: str = setting("cpu", "'cpu' or 'cuda'")


QUICK = {"episodes": 3, "val_episodes": 2, "sweep": "none", "perturbations": "none", "injected_episodes": 0}  # --quick
SETTINGS = [f for f in dataclasses.fields(Args) if not f.metadata.get("flag", True)]


def parse_setting(text: str) -> tuple[str, object]:
    """'NAME=VALUE' of one of SETTINGS -> (name, the value in the field's type)."""
    name, sep, value = text.partition("=")
    field = next((f for f in SETTINGS if f.name == name.strip().replace("-", "_")), None)
    if not sep or field is None:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(f.name for f in SETTINGS)}; "
                                         f"got {text!r}")
    try:
        return field.name, type(field.default)(value.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{field.name} takes a {type(field.default).__name__}, got {value!r}")


def parse_args(argv=None, description: str | None = None, **defaults) -> Args:
    """The command line -> Args; a study gives its own description and `defaults` (Args field -> value)."""
    unknown = set(defaults) - {f.name for f in dataclasses.fields(Args)}
    assert not unknown, f"not fields of evaluate.Args: {sorted(unknown)}"
    default = {f.name: defaults.get(f.name, f.default) for f in dataclasses.fields(Args)}
    p = argparse.ArgumentParser(description=" ".join((description or __doc__).split("\n\n")[0].split()),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    train.add_arguments(p, [f for f in dataclasses.fields(Args) if f not in SETTINGS], default)
    p.add_argument("--set", dest="settings", type=parse_setting, action="append", default=argparse.SUPPRESS,
                   metavar="NAME=VALUE", help="change a setting that has no flag (repeatable); each shown as NAME=its default: what it "
                   "is: " + "; ".join(f"{f.name}={default[f.name]}: {f.metadata['help']}" for f in SETTINGS))
    parsed = vars(p.parse_args(argv))
    settings = {f.name: default[f.name] for f in SETTINGS} | dict(parsed.pop("settings", []))
    args = Args(**parsed, **settings)
    if args.out == default["out"]:  # the default folder is the checkpoint's own (the reference's is runs/reference/eval)
        if os.path.abspath(args.checkpoint) != os.path.abspath(Args.checkpoint):
            args.out = os.path.join(os.path.dirname(args.checkpoint) or ".", os.path.basename(args.out))
        args.out += "_quick" if args.quick else ""
    if args.quick:  # the counts the command line left at their defaults
        for name, value in QUICK.items():
            if getattr(args, name) == default[name]:
                setattr(args, name, value)
    for problem in argument_problems(args):
        p.error(problem)  # one line "evaluate.py: error: ...", exit 2, before anything runs or is written
    return args


def parse_baselines(text: str) -> list[tuple[str, str]]:
    """'name=path,name2=path2' -> [(name, path), ...]; ValueError says what is wrong."""
    pairs = []
    for item in [t for t in text.split(",") if t.strip()]:
        name, sep, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not sep or not name or not path:
            raise ValueError(f"expected NAME=CHECKPOINT, got {item!r}")
        if name == "expert" or KEY_SEPARATOR in name or name in [n for n, _ in pairs]:
            raise ValueError(f"baseline name {name!r} is reserved or given twice")
        pairs.append((name, path))
    return pairs


def checked_checkpoints(args: Args, names: list) -> tuple[sgf.Config, list]:
    """The checkpoint's Config and the baselines [(name, path)], every checkpoint loaded once before
    anything runs (one line and exit where one is unusable); a warning names the words of these
    tasks' instructions that the checkpoint's vocabulary lacks."""
    _, cfg, vocab = check_checkpoint(args)
    unknown = unknown_words(names, vocab)
    if unknown:
        print(f"warning: the checkpoint's vocabulary lacks {len(unknown)} words of these tasks' instructions; the "
              f"policy reads each as the unknown token: {', '.join(unknown)}", file=sys.stderr)
    baselines = parse_baselines(args.baselines)
    for name, path in baselines:
        try:
            train.cached_model(path, args.device)
        except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
            raise SystemExit(f"evaluate.py: error: --baselines: cannot use {name}'s checkpoint {path}: {e}")
    return cfg, baselines


def check_checkpoint(args: Args):
    if not os.path.exists(args.checkpoint):
        raise SystemExit(f"error: checkpoint {args.checkpoint} does not exist (train one with `python train.py`)")
    try:
        return train.cached_model(args.checkpoint, args.device)
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
        raise SystemExit(f"error: cannot use checkpoint {args.checkpoint}: {e}")


def unknown_words(names, vocab: sgf.Vocabulary) -> list[str]:
    """The words of these tasks' instructions that the vocabulary lacks (sgf.Vocabulary.encode
    maps them to sgf.UNKNOWN): a model trained on Table 1's ten has never seen Table 2's nouns."""
    return sorted(set(tasks.instruction_vocabulary(names)) - set(vocab.words))


def argument_problems(args: Args) -> list[str]:
    """What is wrong with the arguments, one sentence each (empty when they can run)."""
    problems = []
    if args.self_correction not in ("on", "off", "both"):
        problems.append(f"--self-correction must be on, off or both, got {args.self_correction!r}")
    try:
        tasks.resolve_tasks(args.tasks)
    except ValueError as e:
        problems.append(f"--tasks: {e}")
    seeds = [s.strip() for s in args.seeds.split(",")]
    if not all(s.isdigit() for s in seeds):
        problems.append(f"--seeds must be comma-separated non-negative integers, e.g. 0,1,2; got {args.seeds!r}")
    if args.tau is not None and not (math.isfinite(args.tau) and args.tau >= 0):
        problems.append(f"--tau must be a finite number >= 0 ({TAU_UNITS.get(args.detector, 'the units of --detector')}), "
                        f"got {args.tau}")
    if args.split not in ("test", "val"):
        problems.append(f"--set split= must be test or val, got {args.split!r}")
    if not 0.0 < args.tau_quantile < 1.0:
        problems.append(f"--set tau_quantile= must lie in (0, 1), got {args.tau_quantile}")
    for name in ("episodes", "workers"):
        if getattr(args, name) < 1:
            problems.append(f"--{name} must be at least 1, got {getattr(args, name)}")
    for name in ("val_episodes", "sweep_episodes", "perturbation_episodes", "injected_episodes"):
        if getattr(args, name) < 0:
            problems.append(f"--set {name}= must be at least 0, got {getattr(args, name)}")
    for name in ("slip_prob", "disturbance_prob"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            problems.append(f"--{name.replace('_', '-')} is a probability in [0, 1], got {getattr(args, name)}")
    if not (math.isfinite(args.pose_noise) and args.pose_noise >= 0):
        problems.append(f"--set pose_noise= must be a finite number >= 0 (m), got {args.pose_noise}")
    if not (math.isfinite(args.budget_factor) and args.budget_factor > 0):
        problems.append(f"--set budget_factor= must be positive, got {args.budget_factor}")
    bad = [q for q in args.perturbations.split(",") if q not in tasks.PERTURBATIONS]
    if args.perturbations not in ("all", "none") and bad:
        problems.append(f"--perturbations: unknown {', '.join(bad)}; valid: all, none or a list of "
                        f"{', '.join(tasks.PERTURBATIONS)}")
    if args.sweep not in ("auto", "none"):
        try:
            if not all(float(t) >= 0 for t in args.sweep.split(",")):
                raise ValueError
        except ValueError:
            problems.append(f"--set sweep= must be auto, none or comma-separated taus >= 0, got {args.sweep!r}")
    problem = train.out_folder_problem(Path(args.out))
    if problem:
        problems.append(f"--out {args.out}: {problem}")
    if args.device not in ("cpu", "cuda"):
        problems.append(f"--set device= must be cpu or cuda, got {args.device!r}")
    try:
        for name, path in parse_baselines(args.baselines):
            if not os.path.isfile(path):
                problems.append(f"--baselines: {name}'s checkpoint {path} does not exist")
    except ValueError as e:
        problems.append(f"--baselines: {e}")
    if args.detector not in DETECTORS:
        problems.append(f"--detector must be one of {', '.join(DETECTORS)}, got {args.detector!r}")
    return problems


# ----------------------------------------------------------------------------------------------
# The report's files: a cell's number, a markdown table, the csv
# ----------------------------------------------------------------------------------------------

def fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


def markdown_table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_csv(path: str, rows_csv: list) -> None:
    """The report's csv: one row per cell, the common columns first, then any a table adds."""
    fields = list(dict.fromkeys(["table", "condition", "task", "seed", "success", "tau"] + [k for r in rows_csv for k in r]))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for row in rows_csv:
            w.writerow({k: row.get(k, "") for k in fields})


# ----------------------------------------------------------------------------------------------
# Jobs and their keys
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class JobKey:
    """What an episode's result depends on, the checkpoint by its content. A job's "key" in the
    resume log is text() of one; parse() reads it back; no other code knows the text's layout."""
    phase: str  # val, test, sweep, perturb
    condition: str  # the row, e.g. 'off', 'on', 'oracle', 'expert-on'
    task: str
    seed: int
    episode: int
    tau: float | None  # None on the rows that never read it ('off', 'oracle')
    perturbation: str | None
    slip_prob: float
    pose_noise: float
    disturbance_prob: float
    budget_factor: float
    ignore_robot: bool
    detector: str
    checkpoint: str  # checkpoint_id
    split: str
    study: str = ""  # a study's mark on its jobs, e.g. studies/policy_oracle.py's 'policy-labels'

    def text(self) -> str:
        values = [getattr(self, f.name) for f in dataclasses.fields(self)]
        return KEY_SEPARATOR.join(str(v) for v in (values if self.study else values[:-1]))

    @classmethod
    def parse(cls, text: str) -> JobKey:
        f = text.split(KEY_SEPARATOR)
        if len(f) not in (15, 16):
            raise ValueError(f"not a job key: {text!r}")
        optional = lambda value, kind: None if value == "None" else kind(value)  # noqa: E731
        return cls(f[0], f[1], f[2], int(f[3]), int(f[4]), optional(f[5], float), optional(f[6], str), float(f[7]),
                   float(f[8]), float(f[9]), float(f[10]), f[11] == "True", f[12], f[13], f[14], *f[15:])


KEY_SEPARATOR = "|"  # parse_baselines refuses it in a row's name


def make_jobs(phase, names, seeds, episodes, conditions, tau, args, split=None, perturbation=None,
              injection: dict | None = None, checkpoint: str | None = None) -> list:
    """One job per (condition, task, seed, episode); `injection` (slip_prob, pose_noise,
    disturbance_prob) replaces the command line's failure injection, e.g. CLEAN; `checkpoint`
    replaces --checkpoint (a baseline's row); `split` replaces --split. A job's key names everything
    its result depends on, the checkpoint by its content."""
    inj = {k: getattr(args, k) for k in CLEAN} if injection is None else injection
    split = split or args.split
    jobs = []
    for condition in conditions:
        for task in names:
            for s in seeds:
                for i in range(episodes):
                    env_seed = tasks.SPLIT_SEEDS[split] + 1000 * s + i
                    used_tau = tau if condition.endswith("on") else None  # 'off' and 'oracle' never read it
                    key = JobKey(phase, condition, task, s, i, used_tau, perturbation, inj["slip_prob"],
                                 inj["pose_noise"], inj["disturbance_prob"], args.budget_factor, IGNORE_ROBOT,
                                 args.detector, checkpoint_id(checkpoint or args.checkpoint), split).text()
                    # studies/failure_detection.py scores every detector on the test steps of runs with
                    # an injected failure, with thresholds from the validation steps; elsewhere d alone
                    every = phase == "val" or any(inj[k] for k in CLEAN)
                    jobs.append({"key": key, "phase": phase, "condition": condition, "task": task, "seed": s,
                                 "every_detector": every, "episode": i, "env_seed": env_seed, "tau": tau,
                                 "perturbation": perturbation, "checkpoint": checkpoint or args.checkpoint,
                                 "device": args.device, **inj, "budget_factor": args.budget_factor,
                                 "ignore_robot": IGNORE_ROBOT, "detector": args.detector})
    return jobs


CLEAN = {"slip_prob": 0.0, "pose_noise": 0.0, "disturbance_prob": 0.0}


@functools.lru_cache(maxsize=None)
def content_id(path: str, stamp: tuple) -> str:
    """The first 12 hex digits of the SHA-256 of the file at `path` (stamp: its size and mtime,
    so that a rewritten file is hashed again): what names an evaluated checkpoint in the resume
    log, so that no episode of one model is ever reported for another."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()[:12]


def checkpoint_id(path: str) -> str:
    status = os.stat(path)
    return content_id(os.path.abspath(path), (status.st_size, status.st_mtime_ns))


# ----------------------------------------------------------------------------------------------
# Twin copies: an episode that another job's result already gives is copied, not run
# ----------------------------------------------------------------------------------------------

def run_jobs(jobs: list, args: Args, results_path: str, done: dict, episode=None, workers=None,
             reuse: list = ()) -> list:
    """The results of `jobs`: those in `done`, copies, and the rest run (appending each result to
    results_path as it comes) in `workers` (a tasks.Workers; None: --workers new processes).
    A job that one of the results `reuse` already gives is copied (copy_unfired). Some jobs wait
    for another job of the same episode (LEADS): an 'off' episode is its 'on' twin (same seed,
    same actions, the same d at every step) until the twin's first rollback, and an 'oracle'
    episode (the simulator's truth as d) is the 'off' one until its first failed step. So such a
    job waits: if the episode it waits for never got there, the job is not run and its result is
    that one's, marked `repeats` (the key of the run it repeats); otherwise it starts then."""
    if reuse:
        copy_unfired(jobs, list(reuse), results_path, done)
    todo = [j for j in jobs if j["key"] not in done]
    out = [done[j["key"]] for j in jobs if j["key"] in done]
    keys = {(j["condition"], episode_of(j)): j["key"] for j in jobs if j.get("condition") in LEADS.values()}
    waiting = {}  # the key of the job waited for -> the job that waits
    for j in todo:
        lead = keys.get((LEADS[j["condition"]], episode_of(j))) if j.get("condition") in LEADS else None
        if lead is not None:
            waiting[lead] = j

    def lead_done(lead: dict) -> list:
        """The job waiting for `lead`'s result: [] when copied from it (and so on down the chain), [job] to run."""
        j = waiting.pop(lead["key"], None)
        if j is None:
            return []
        if not repeats(j, lead):
            return [j]
        copy = {**lead, **{k: j[k] for k in ("key", "condition", "tau")}, "repeats": lead.get("repeats", lead["key"])}
        if j["condition"] in FOLLOWS:  # the truth's d on each step: 0, no step failed
            copy["steps"] = [{**step, "d": 0.0} for step in lead["steps"]]
        record([copy], results_path, done)
        out.append(copy)
        return lead_done(copy)
    waiting_keys = {j["key"] for j in waiting.values()}
    start = [j for j in todo if j["key"] not in waiting_keys]  # all but the jobs that wait
    for key in [key for key in waiting if key in done]:  # what they wait for finished before (a resumed run)
        start += lead_done(done[key])
    out += _run(args, results_path, done, start, episode, workers, then=lead_done)
    return out


TWINS = {"off": "on", "expert-off": "expert-on"}  # a condition without rollbacks, and the one that may roll back
FOLLOWS = {"oracle": "off", "expert-oracle": "expert-off"}  # the simulator's truth as d, and the run it rolls back from
LEADS = {**TWINS, **FOLLOWS}  # a condition -> the condition of the same episode whose result it waits for


def copies_by_kind(results: list) -> tuple[int, int, int]:
    """How many of `results` are copies, not run: of an 'off' twin (TWINS), of a run without the
    simulator's truth as d (FOLLOWS), and of a run at another tau (copy_unfired)."""
    copies = [r for r in results if "repeats" in r]
    twins, truths = (sum(r["condition"] in rows for r in copies) for rows in (TWINS, FOLLOWS))
    return twins, truths, len(copies) - twins - truths


def repeats(job: dict, lead: dict) -> bool:
    """Is `job`'s episode `lead`'s (LEADS) step for step? An 'off' one is, when its twin never
    rolled back; an 'oracle' one, when no step of the run without rollbacks failed."""
    if job["condition"] in FOLLOWS:
        return not any(step["failure"] for step in lead["steps"])
    return lead["rollbacks"] == 0


def episode_of(job: dict) -> JobKey:
    """What the jobs of one episode share, whatever their condition and tau."""
    return dataclasses.replace(JobKey.parse(job["key"]), condition="", tau=None)


def copy_unfired(jobs: list, runs: list, results_path: str, done: dict) -> list:
    """The results of the 'on' jobs at tau that `runs` already holds: a run of the same episode
    that decided every step as this tau decides it. A step rolls back when d > tau, so a run at
    tau' (tau' = inf for the 'off' twin) whose every d lies on the same side of tau as of tau'
    is the job's episode step for step. They are recorded as the jobs' own, marked `repeats`,
    and not run."""
    def same_episode(r: dict) -> JobKey:  # whichever table ran it, with or without rollbacks
        return dataclasses.replace(episode_of(r), phase="", condition=TWINS.get(r["condition"], r["condition"]))
    runs_of = {}
    for r in runs:
        runs_of.setdefault(same_episode(r), []).append(r)

    def same_decisions(r: dict, tau: float) -> bool:
        ran_at = math.inf if r["condition"] in TWINS else r["tau"]
        return all((s["d"] > tau) == (s["d"] > ran_at) for s in r["steps"])
    copies = []
    for j in jobs:
        same = [r for r in runs_of.get(same_episode(j), []) if same_decisions(r, j["tau"])]
        if j["key"] not in done and same:
            copies.append({**same[0], **{k: j[k] for k in ("key", "phase", "condition", "tau")}, "repeats": same[0]["key"]})
    record(copies, results_path, done)
    return copies


# ----------------------------------------------------------------------------------------------
# The resume log and the worker processes
# ----------------------------------------------------------------------------------------------

def runner(args: Args, episode=None, workers=None):
    """run(jobs, reuse=()) -> the jobs' results (run_jobs) for one evaluation: the finished ones
    from OUT/episodes.jsonl, the rest run in `workers` and appended to it; WALL_BY_PHASE starts
    afresh."""
    os.makedirs(args.out, exist_ok=True)
    results_path = os.path.join(args.out, "episodes.jsonl")
    done = load_done(results_path)
    WALL_BY_PHASE.clear()
    return lambda jobs, reuse=(): run_jobs(jobs, args, results_path, done, episode, workers, reuse)


def record(results: list, results_path: str, done: dict) -> None:
    with open(results_path, "a") as f:
        for r in results:
            f.write(json.dumps(r) + "\n")
            done[r["key"]] = r


def _run(args: Args, results_path: str, done: dict, todo: list, episode=None, workers=None, then=None) -> list:
    """episode (a study's; None: run_episode) on each of `todo` and on the jobs then(result) adds,
    in `workers` (None: --workers new processes), with a progress line."""
    out = []
    if not todo:
        return out
    if workers is None:
        with tasks.Workers(args.workers) as workers:
            return _run(args, results_path, done, todo, episode, workers, then)
    start, total = time.perf_counter(), len(todo)

    def count(result: dict) -> list:
        nonlocal total
        more = then(result) if then else []
        total += len(more)
        return more
    for n, r in enumerate(workers.run(episode or run_episode, todo, then=count), 1):
        record([r], results_path, done)
        out.append(r)
        rate = n / (time.perf_counter() - start)
        print(f"\r[{todo[0]['phase']}] {n}/{total} episodes, {rate * 60:.1f}/min, "
              f"eta {(total - n) / rate / 60:.1f} min   ", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    spent = WALL_BY_PHASE.setdefault(todo[0]["phase"], [0.0, 0])
    spent[0] += time.perf_counter() - start
    spent[1] += len(out)
    return out


WALL_BY_PHASE = {}  # phase -> [seconds, episodes] run by this process now; the report's time line


def wall_lines(args, test, sweep, perturbed, wall) -> list[str]:
    """The run's wall time, its speed per worker, and the wall time by part of the protocol."""
    every = test + [r for _, rs in list(sweep) + list(perturbed) for r in rs]
    ran = [r for r in test if "repeats" not in r]
    twins, truths, retuned = copies_by_kind(every)
    md = [f"Wall time {wall / 60:.1f} min for the episodes run now; "
          f"{np.mean([r['wall_s'] for r in ran]) if ran else float('nan'):.1f} s per test episode in a worker, "
          f"{len(ran) / max(sum(r['wall_s'] for r in ran), 1e-9) * 60 * args.workers:.1f} episodes per minute "
          f"with {args.workers} workers ({len(every)} episodes in all, of which copies not run twice: {twins} episodes "
          f"without self-correction whose twin with it never rolled back, {truths} with the simulator's truth as d "
          f"where no step failed without it, and {retuned} with self-correction whose every "
          f"step a run at another tau decided alike).\n"]
    if WALL_BY_PHASE:
        md.append("Wall time by part (episodes run now): " + ", ".join(
            f"{PHASE_NAMES.get(p, p)} {t / 60:.1f} min ({n} episodes)" for p, (t, n) in WALL_BY_PHASE.items()) + ".\n")
    return md


PHASE_NAMES = {"val": "validation", "valsweep": "tau's validation sweep", "test": "Tables 1-3",
               "sweep": "Table 5", "perturb": "Table 4"}


def load_done(path: str) -> dict:
    """The finished episodes of OUT/episodes.jsonl by key. A last line cut short by an interrupted
    run is reported and cut off the file (its episode runs again), and the file is left ending in a
    newline, so that the next record starts on a line of its own; other unreadable lines are
    reported and skipped."""
    done = {}
    if not os.path.exists(path):
        return done
    with open(path, "rb") as f:
        lines = f.read().splitlines(keepends=True)
    unreadable = []
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
            done[record["key"]] = record
        except (ValueError, KeyError, TypeError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            unreadable.append(number)
    if unreadable and unreadable[-1] == len(lines) and not lines[-1].endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(sum(len(line) for line in lines[:-1]))
        print(f"{path}: dropped its last line, cut short by an interrupted run (that episode runs again)",
              file=sys.stderr)
        unreadable.pop()
    elif lines and not lines[-1].endswith(b"\n"):  # a whole record whose newline was never written
        with open(path, "ab") as f:
            f.write(b"\n")
    if unreadable:
        print(f"{path}: skipped unreadable line(s) {', '.join(map(str, unreadable))} (those episodes run again)",
              file=sys.stderr)
    return done


# ----------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM
# ----------------------------------------------------------------------------------------------

def interruptible(run, out: str):
    """run() with Ctrl-C and SIGTERM stopping it in one line, exit 130, the finished episodes kept."""
    previous = signal.signal(signal.SIGTERM, interrupt)
    # Ctrl-C stops the run even when it was started with SIGINT ignored, as a shell does for a
    # command it puts in the background ('&') or as CI runners do
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run()
    except KeyboardInterrupt:
        print(f"\ninterrupted: every finished episode is kept in {os.path.join(out, 'episodes.jsonl')}; "
              f"the same command continues from there", file=sys.stderr, flush=True)
        raise SystemExit(train.EXIT_INTERRUPTED)
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)


def interrupt(signum, frame):
    """SIGTERM (kill, a job scheduler) stops the evaluation as Ctrl-C does."""
    raise KeyboardInterrupt


if __name__ == "__main__":
    main()
