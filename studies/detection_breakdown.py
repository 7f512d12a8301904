"""Where does Eq. (8)'s d come from, and which detector d' separates failed key-pose steps?

Algorithm 1 rolls back when d = D(P~, P+) > tau (sgf.self_correcting_step, Eq. 8). This study runs
evaluate.run_episode on the scripted expert's plan ('expert-off': the plan made at reset,
followed blindly, never rolled back) for each task and seed twice: with failure injection (slip,
disturbance, pose noise) and without (clean, the same seed). From each key-pose step's on_step
frame (the observations before and after, the policy's input, the foresight P~ of Algorithm 1
lines 3-12, the env's info) it prints

  1. on the clean steps, a breakdown of d's error (mean and median, cm^2): the sampling floor,
     the reconstruction, do-nothing, d itself, its static (table) and moving (object) parts, and
     how much of the post cloud the arm newly reveals or hides;
  2. on the injected runs, one ablation table: the AUROC of candidate detectors d' (Eq. 8; the
     model-free Chamfer; objects only; visibility-aware; the outlier share; combinations; the
     simulator's counterfactual as a ceiling) over all steps, over the steps up to each
     episode's first failure, and per kind of failure;

and writes every step's record to --out (JSON, distances in m^2) so a threshold can be chosen
later without re-running. The rows that studies/failure_detection.py's table also has (Eq. 8, the
model-free Chamfer, sgf.visible_outlier_distance, sgf.object_outlier_distance, with and without
the model) are run_episode's own logged values.

    python studies/detection_breakdown.py --checkpoint reference/weights.pt --out runs/reference/detection_breakdown.json
    python studies/detection_breakdown.py --tasks open_drawer,stack_blocks --episodes 2 --out runs/probe/breakdown.json

Without --out the records go next to the checkpoint (reference/detection_breakdown.json).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate  # noqa: E402
import expert_plan  # noqa: E402
import failure_detection  # noqa: E402
import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

OBJECT_MOVED_M = 0.01  # as studies/foresight_quality.py: objects moved when their Chamfer > (1 cm)^2
SAMPLING_POINTS = 2048  # the sampling floor compares two disjoint subsamples of this size (Config.n_gaussians)
MISSING_M2 = 0.04  # d' when exactly one of two clouds is empty: (20 cm)^2; measured objects-only d' <= 0.026
TABLE = tasks.SEMANTIC_CLASSES.index("table")
EVENT_CATEGORIES = ("slip at grasp", "slip during a move", "disturbance", "pose noise", "carried lost grasp")
CM2 = 1e4  # m^2 -> cm^2


def chamfer_or_missing(x: torch.Tensor, y: torch.Tensor, missing: float = MISSING_M2) -> float:
    """Eq. (8) for clouds x [N,3], y [M,3] that may be empty: 0 when both are, `missing` when
    exactly one is (an object predicted but not seen, or seen but not predicted)."""
    for name, c in (("x", x), ("y", y)):
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"{name} must be [N,3], got {list(c.shape)}")
    if len(x) == 0 or len(y) == 0:
        return 0.0 if len(x) == len(y) else float(missing)
    return float(sgf.chamfer_distance(x, y.to(x)))


def share(x: torch.Tensor, y: torch.Tensor) -> float:
    return float(sgf.outlier_share(x, y))


def failure_categories(info: dict) -> list:
    """The kinds of failure behind tasks.step_failed(info), in EVENT_CATEGORIES' order. A failed
    step with no event of its own ran with a hand that had lost its object in an earlier step."""
    cats = set()
    for e in info.get("events", []):
        if e.get("type") == "slip":
            cats.add("slip at grasp" if e.get("phase") == "grasp" else "slip during a move")
        elif e.get("type") == "disturbance":
            cats.add("disturbance")
        elif e.get("type") == "pose_noise" and float(np.linalg.norm(e.get("offset", 0.0))) > tasks.POSE_NOISE_FAILURE:
            cats.add("pose noise")
    if tasks.step_failed(info) and not cats:
        cats.add("carried lost grasp")
    return [c for c in EVENT_CATEGORIES if c in cats]


@dataclass
class LabelledCloud:
    """evaluate.scene_cloud's points with their semantic labels, and the frame's robot pixels."""
    points: torch.Tensor  # [P,3] world
    labels: torch.Tensor  # [P] tasks.SEMANTIC_CLASSES index
    robot: torch.Tensor  # [H,W] bool

    @property
    def objects(self) -> torch.Tensor:
        return ~torch.isin(self.labels, torch.tensor(evaluate.NOT_OBJECTS))  # [P] bool


def labelled_cloud(obs: dict, camera: sgf.Camera) -> LabelledCloud:
    points, labels = evaluate.scene_cloud(obs, camera, True, labels=True)
    return LabelledCloud(points, labels, evaluate.robot_pixels(obs))


# ----------------------------------------------------------------------------------------------
# One step's measurements: the breakdown of d and every candidate d'
# ----------------------------------------------------------------------------------------------

DETECTORS = (  # (record key, what it is); the ablation table's rows in this order
    ("eq8", "a. Eq. (8) d: foresight vs post (reference)"),
    ("d_free", "b. model-free: Chamfer(pre, post)"),
    ("objects", "c. objects only: foresight vs post"),
    ("free_objects", "c'. objects only, model-free (pre vs post)"),
    ("visible", "d. visibility-aware: foresight vs post"),
    ("free_visible", "d'. visibility-aware, model-free"),
    ("outliers_visible", "e. outlier share > 1.5 cm, visibility-aware"),
    ("outliers_objects", "e. outlier share > 1.5 cm, objects only"),
    ("objects_visible", "f. objects + visibility-aware, Chamfer"),
    ("outliers_objects_visible", "f. objects + visibility-aware + outlier share"),
    ("free_outliers_objects_visible", "f'. objects + visibility + outlier share, model-free"),
    ("visible_outliers", "g. sgf.visible_outlier_distance: both clouds off the arm's pixels of either frame, outlier share"),
    ("visible_outliers_free", "g'. the same, model-free (pre vs post)"),
    ("object_outliers", "h. sgf.object_outlier_distance: the largest share of one object (>= 20 points)"),
    ("object_outliers_free", "h'. the same, model-free (pre vs post)"),
    ("cf_objects", "ceiling: counterfactual objects Chamfer (post vs clean post)"),
    ("cf_outliers_objects", "ceiling: counterfactual objects outlier share"),
)


def measure_step(frame: dict, current: torch.Tensor, generator: torch.Generator,
                 clean_post: LabelledCloud | None) -> dict:
    """frame: run_episode's on_step frame; current [N',3]: the means of Omega without the robot's
    Gaussians (as P~); clean_post: the same step of the clean run (or None). The d's that
    run_episode logs (DETECTORS' a, b, g, h) are in the frame already."""
    camera, o = frame["camera"], frame["batch"]
    pre, post = labelled_cloud(frame["before"], camera), labelled_cloud(frame["after"], camera)
    P_tilde, P_plus = frame["predicted"], post.points
    P_labels = o["point_labels"][0][o["foresight_mask"][0]]
    t_objects = ~torch.isin(P_labels, torch.tensor(evaluate.NOT_OBJECTS))
    pre_obj, post_obj = pre.objects, post.objects

    # the breakdown of d's error
    perm = torch.randperm(len(P_plus), generator=generator)
    k = min(SAMPLING_POINTS, len(P_plus) // 2)
    free_objects = chamfer_or_missing(pre.points[pre_obj], P_plus[post_obj])
    r = {"n_pre": len(pre.points), "n_post": len(P_plus), "n_foresight": len(P_tilde),
         "sampling_floor": chamfer_or_missing(P_plus[perm[:k]], P_plus[perm[k:2 * k]]),
         "perfect_foresight": chamfer_or_missing(P_plus[train.subsample(len(P_plus), len(P_tilde))], P_plus),
         "reconstruction": chamfer_or_missing(current, pre.points),
         "table": chamfer_or_missing(P_tilde[P_labels == TABLE], P_plus[post.labels == TABLE]),
         "objects": chamfer_or_missing(P_tilde[t_objects], P_plus[post_obj]),
         "free_objects": free_objects,
         "objects_moved": free_objects > OBJECT_MOVED_M ** 2,
         "revealed_share": (~sgf.visible_points(P_plus, camera, pre.robot, dilation=0)).float().mean().item(),
         "hidden_share": (~sgf.visible_points(pre.points, camera, post.robot, dilation=0)).float().mean().item()}

    # visibility: leave out what lies on the arm's pixels (dilated) of the other frame
    t_visible = sgf.visible_points(P_tilde, camera, post.robot)
    post_visible = sgf.visible_points(P_plus, camera, pre.robot)
    pre_visible = sgf.visible_points(pre.points, camera, post.robot)
    r["visible"] = chamfer_or_missing(P_tilde[t_visible], P_plus[post_visible])
    r["free_visible"] = chamfer_or_missing(pre.points[pre_visible], P_plus[post_visible])
    r["outliers_visible"] = share(P_tilde[t_visible], P_plus[post_visible])
    r["outliers_objects"] = share(P_tilde[t_objects], P_plus[post_obj])
    r["objects_visible"] = chamfer_or_missing(P_tilde[t_objects & t_visible], P_plus[post_obj & post_visible])
    r["outliers_objects_visible"] = share(P_tilde[t_objects & t_visible], P_plus[post_obj & post_visible])
    r["free_outliers_objects_visible"] = share(pre.points[pre_obj & pre_visible], P_plus[post_obj & post_visible])
    r["visible_kept"] = 0.5 * (t_visible.float().mean().item() + post_visible.float().mean().item())

    # the simulator's counterfactual: the same step index of the same seed without injection
    if clean_post is not None:
        r["cf_objects"] = chamfer_or_missing(P_plus[post_obj], clean_post.points[clean_post.objects])
        r["cf_outliers_objects"] = share(P_plus[post_obj], clean_post.points[clean_post.objects])
    return r


def measured_episode(job: dict, model, clean_posts: list | None = None) -> tuple[dict, list, list]:
    """run_episode(job) with every step measured; returns its record, the step records and the
    post clouds. clean_posts: the clean run's post clouds of the same seed, for the counterfactual."""
    frames = []
    record = expert_plan.episode(job, on_step=frames.append)
    generator = torch.Generator().manual_seed(job["env_seed"])
    steps, posts, first_failure = [], [], None
    for k, f in enumerate(frames):
        o = f["batch"]
        with torch.no_grad():  # Omega of Algorithm 1 line 10, for the reconstruction row
            current = model.f_reg(model.f_sem(o["voxels"]), o["points"], o["point_colors"])["means"][0]
        first_failure = k if (f["failure"] and first_failure is None) else first_failure
        clean_post = clean_posts[k] if clean_posts is not None and k < len(clean_posts) else None
        logged = {key: f[key] for key, _ in DETECTORS if key in f}
        steps.append({"step": k, "failure": f["failure"], "categories": failure_categories(f["info"]),
                      "events": f["events"], "until_first_failure": first_failure is None or first_failure == k,
                      **logged, **measure_step(f, current[o["foresight_mask"][0]], generator, clean_post)})
        posts.append(labelled_cloud(f["after"], f["camera"]))
    return record, steps, posts


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------

def mean_median(values, scale: float) -> tuple[str, str]:
    v = np.asarray(values, dtype=float) * scale
    return (f"{v.mean():.2f}", f"{np.median(v):.2f}") if len(v) else ("-", "-")


def breakdown_table(clean: list) -> str:
    """Where d's error comes from, on the clean steps."""
    moved = [r for r in clean if r["objects_moved"]]
    rows = []
    for label, sel, key, scale, unit in (
            ("sampling floor: two disjoint random subsamples of the post cloud", clean, "sampling_floor", CM2, "cm^2"),
            ("floor of d: a perfect foresight's N points vs the post cloud", clean, "perfect_foresight", CM2, "cm^2"),
            ("reconstruction: current Gaussians vs pre cloud", clean, "reconstruction", CM2, "cm^2"),
            ("do-nothing: pre cloud vs post cloud", clean, "d_free", CM2, "cm^2"),
            ("foresight d, Eq. (8)", clean, "eq8", CM2, "cm^2"),
            ("static part: table, foresight vs post", clean, "table", CM2, "cm^2"),
            ("moved part: objects, foresight vs post (objects moved)", moved, "objects", CM2, "cm^2"),
            ("moved part: objects, do-nothing (objects moved)", moved, "free_objects", CM2, "cm^2"),
            ("occlusion: post points on pre-frame robot pixels (revealed)", clean, "revealed_share", 100, "%"),
            ("occlusion: pre points on post-frame robot pixels (hidden)", clean, "hidden_share", 100, "%"),
            ("visibility-aware clouds: share of points kept", clean, "visible_kept", 100, "%")):
        rows.append([label, unit, len(sel), *mean_median([r[key] for r in sel], scale)])
    return evaluate.markdown_table(["quantity", "unit", "steps", "mean", "median"], rows)


def ablation_table(injected: list) -> str:
    """AUROC of each d' against tasks.step_failed on the injected runs: all steps, the steps up
    to each episode's first failure (what Algorithm 1 must catch), and per kind of failure (its
    failed steps against every step without failure)."""
    y = np.array([r["failure"] for r in injected], dtype=bool)
    first = np.array([r["until_first_failure"] for r in injected], dtype=bool)
    cats = {c: np.array([c in r["categories"] for r in injected], dtype=bool) for c in EVENT_CATEGORIES}
    header = ["detector d'", f"all ({y.sum()}/{len(y)})", f"to 1st failure ({(y & first).sum()}/{first.sum()})"]
    header += [f"{c} ({m.sum()})" for c, m in cats.items()]
    rows = []
    for key, label in DETECTORS:
        has = np.array([key in r for r in injected], dtype=bool)
        s = np.array([r.get(key, np.nan) for r in injected], dtype=float)
        row = [label + ("" if has.all() else f" [{has.sum()} steps]")]
        for sel in [has, has & first] + [has & (m | ~y) for m in cats.values()]:
            row.append(f"{failure_detection.auroc(s[sel], y[sel]):.3f}".replace("nan", "-"))
        rows.append(row)
    return evaluate.markdown_table(header, rows)


# ----------------------------------------------------------------------------------------------
# The study
# ----------------------------------------------------------------------------------------------

def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default=evaluate.Args.checkpoint, help="a train.py checkpoint")
    p.add_argument("--tasks", default=",".join(tasks.TASK_NAMES), help="comma-separated task names")
    p.add_argument("--episodes", type=int, default=8, help="episodes per task")
    p.add_argument("--split", default="val", choices=tuple(tasks.SPLIT_SEEDS),
                   help="episode i has seed tasks.SPLIT_SEEDS[split] + i")
    p.add_argument("--slip-prob", type=float, default=0.3, help="failure injection: a grasp slips")
    p.add_argument("--disturbance-prob", type=float, default=0.1, help="failure injection: an object is nudged")
    p.add_argument("--pose-noise", type=float, default=0.0, help="failure injection: position noise sigma, m")
    p.add_argument("--out", default="", help="JSON of the per-step records; empty: next to the checkpoint")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args(argv)
    args.task_names = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in args.task_names if t not in tasks.TASK_NAMES]
    if unknown:
        p.error(f"unknown task(s) {unknown}; valid: {', '.join(tasks.TASK_NAMES)}")
    if args.episodes <= 0:
        p.error("--episodes must be positive")
    args.out = args.out or os.path.join(os.path.dirname(args.checkpoint) or ".", "detection_breakdown.json")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        model, _, _, payload = train.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}")
    model.eval()
    injection = dict(slip_prob=args.slip_prob, pose_noise=args.pose_noise, disturbance_prob=args.disturbance_prob)
    episodes = evaluate.parse_args(["--checkpoint", args.checkpoint, "--set", f"split={args.split}", "--workers", "1",
                                    "--out", os.path.dirname(os.path.abspath(args.out))])

    def jobs(task, inj):  # the expert's blind plan, every detector's d logged (studies/failure_detection.py)
        return [{**j, "every_detector": True} for j in evaluate.make_jobs(
            "breakdown", [task], [0], args.episodes, ["expert-off"], None, episodes, injection=inj)]
    records, start, total = [], time.perf_counter(), len(args.task_names) * args.episodes
    for t, task in enumerate(args.task_names):
        for i, (clean_job, injected_job) in enumerate(zip(jobs(task, evaluate.CLEAN), jobs(task, injection))):
            clean, clean_steps, posts = measured_episode(clean_job, model)
            injected, injected_steps, _ = measured_episode(injected_job, model, clean_posts=posts)
            for run, record, steps in (("clean", clean, clean_steps), ("injected", injected, injected_steps)):
                records += [{"task": task, "seed": record["env_seed"], "run": run,
                             "episode_success": record["success"], **r} for r in steps]
            n = t * args.episodes + i + 1
            rate = n / (time.perf_counter() - start)
            print(f"\r[detection] {n}/{total} episodes ({task}), {rate * 60:.1f}/min, "
                  f"eta {(total - n) / rate / 60:.1f} min   ", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    wall = time.perf_counter() - start

    clean = [r for r in records if r["run"] == "clean"]
    injected = [r for r in records if r["run"] == "injected"]
    iteration = int(payload["iteration"])
    print(f"checkpoint {args.checkpoint} (iteration {iteration}); {len(args.task_names)} tasks x {args.episodes} "
          f"episodes of the '{args.split}' split; injection: slip {args.slip_prob}, disturbance "
          f"{args.disturbance_prob}, pose noise {args.pose_noise} m; {wall:.0f} s\n")
    print(f"## Where d comes from: clean expert steps ({len(clean)} steps, "
          f"{sum(r['objects_moved'] for r in clean)} with objects moved > {100 * OBJECT_MOVED_M:.0f} cm)\n")
    print(breakdown_table(clean) + "\n")
    print(f"Clouds: post {np.mean([r['n_post'] for r in clean]):.0f} points on average, foresight "
          f"{np.mean([r['n_foresight'] for r in clean]):.0f} Gaussians; the disjoint subsamples have "
          f"min({SAMPLING_POINTS}, half the post cloud) points each.\n")
    print(f"## AUROC of candidate detectors against tasks.step_failed, injected runs "
          f"({sum(r['failure'] for r in injected)} failures in {len(injected)} steps)\n")
    print(ablation_table(injected) + "\n")
    print("Per kind of failure: its failed steps against every step without failure. The ceiling "
          "compares with the clean run's step of the same index: after a first event the two runs "
          "differ for good, so it also fires on later steps that did not fail.\n")

    meta = {"checkpoint": args.checkpoint, "iteration": iteration, "tasks": args.task_names,
            "episodes": args.episodes, "split": args.split, **injection, "wall_s": wall, "units": "m^2",
            "outlier_m": sgf.OUTLIER_RADIUS, "robot_dilation_px": sgf.ROBOT_DILATION_PX, "missing_m2": MISSING_M2,
            "detectors": dict(DETECTORS)}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "records": records}, f)
    print(f"per-step records: {args.out}")
    return {"meta": meta, "records": records}


if __name__ == "__main__":
    main()
