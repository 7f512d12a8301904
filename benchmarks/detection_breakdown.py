"""Where does Eq. (8)'s d come from, and which detector d' separates failed key-pose steps?

Algorithm 1 rolls back when d = D(P~, P+) > tau (sgf.self_correcting_step, Eq. 8). On the scripted
expert's steps d barely separates failures from successes (AUROC ~0.55). This benchmark runs the
expert's plan (env.expert(), made at reset and followed blindly, never rolled back: evaluate.py's
'expert-off' condition) for each task and seed twice: with failure injection (slip, disturbance,
pose noise) and without (clean, the same seed). At every key pose it takes the pre-observation,
the executed action and the post-observation, the ground truth tasks.step_failed(info), and the
foresight of sgf.self_correcting_step lines 3-12 with each Gaussian's semantic label. It prints

  1. on the clean steps, a breakdown of d's error (mean and median, cm^2): the sampling floor,
     the reconstruction, do-nothing, d itself, its static (table) and moving (object) parts, and
     how much of the post cloud the arm newly reveals or hides;
  2. on the injected runs, one ablation table: the AUROC of candidate detectors d' (Eq. 8; the
     model-free Chamfer; objects only; visibility-aware; a robust outlier share; combinations;
     the simulator's counterfactual as a ceiling) over all steps, over the steps up to each
     episode's first failure, and per event type;

and writes every step's record to --out (JSON, distances in m^2) so a threshold can be chosen
later without re-running. The defaults (10 tasks x 8 episodes, clean and injected) take about 5
minutes on one CPU core.

    python benchmarks/detection_breakdown.py --checkpoint runs/default/checkpoint.pt
    python benchmarks/detection_breakdown.py --tasks open_drawer,stack_blocks --episodes 2

The clouds are those of evaluate.py: the front camera's points inside the workspace without the
robot's own pixels (evaluate.scene_cloud) and the foresight without robot Gaussians
(evaluate.policy_input's foresight_mask). The environments render the front camera only
(n_views=0): the supervision views change neither the physics nor the policy's input.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate  # noqa: E402
import sgf  # noqa: E402
import tasks  # noqa: E402
import train  # noqa: E402

OBJECT_MOVED_M = 0.01  # as benchmarks/foresight_quality.py: objects moved when their Chamfer > (1 cm)^2
OUTLIER_M = 0.015  # the robust statistic: a point is an outlier when its nearest neighbour is > 1.5 cm away
ROBOT_DILATION_PX = 2  # the robot mask grows by this many pixels (~2.4 cm at the workspace centre)
SAMPLING_POINTS = 2048  # the sampling floor compares two disjoint subsamples of this size (Config.n_gaussians)
MISSING_M2 = 0.04  # d' when exactly one of two clouds is empty: (20 cm)^2; measured objects-only d' <= 0.026
ROBOT = tasks.SEMANTIC_CLASSES.index("robot")
TABLE = tasks.SEMANTIC_CLASSES.index("table")
EVENT_CATEGORIES = ("slip at grasp", "slip during a move", "disturbance", "pose noise", "carried lost grasp")
CM2 = 1e4  # m^2 -> cm^2
PER_OBJECT_MIN_POINTS = sgf.OBJECT_MIN_POINTS  # an object smaller than this on both sides is left out


# ----------------------------------------------------------------------------------------------
# Candidate detectors: small pure functions on clouds (they may move into sgf.py)
# ----------------------------------------------------------------------------------------------

def _check_cloud(name: str, x: torch.Tensor) -> None:
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be [N,3], got {list(x.shape)}")


def chamfer_or_missing(x: torch.Tensor, y: torch.Tensor, missing: float = MISSING_M2) -> float:
    """Eq. (8) for clouds x [N,3], y [M,3] that may be empty: 0 when both are, `missing` when
    exactly one is (an object predicted but not seen, or seen but not predicted)."""
    _check_cloud("x", x)
    _check_cloud("y", y)
    if len(x) == 0 or len(y) == 0:
        return 0.0 if len(x) == len(y) else float(missing)
    return float(sgf.chamfer_distance(x, y.to(x)))


def _share(x: torch.Tensor, y: torch.Tensor) -> float:
    """sgf.outlier_share at OUTLIER_M, as a float."""
    return float(sgf.outlier_share(x, y, OUTLIER_M))


def dilate(mask: torch.Tensor, pixels: int = ROBOT_DILATION_PX) -> torch.Tensor:
    """Grow a [H,W] bool mask by `pixels` in every direction (a (2p+1)^2 square)."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H,W], got {list(mask.shape)}")
    if pixels <= 0:
        return mask.clone()
    grown = F.max_pool2d(mask[None, None].float(), 2 * pixels + 1, stride=1, padding=pixels)  # [1,1,H,W]
    return grown[0, 0] > 0.5


def on_visible_pixels(pixels: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
    """Which of the points on row-major pixels [N] (-1: off the image) fall on a pixel that is
    not `hidden` [H,W] bool -> [N] bool. Off-image points count as not visible."""
    flat = hidden.reshape(-1)
    ok = pixels >= 0
    keep = torch.zeros_like(ok)
    keep[ok] = ~flat[pixels[ok]]
    return keep


def per_object_outliers(x: torch.Tensor, x_labels: torch.Tensor, post: "LabelledCloud", camera: sgf.Camera,
                        robot_before: torch.Tensor, min_points: int = PER_OBJECT_MIN_POINTS) -> float:
    """sgf.object_outlier_distance between x [N,3] (labels x_labels [N]) and the post cloud, as a float."""
    return float(sgf.object_outlier_distance(x, x_labels, post.points, post.labels, camera, robot_before, post.robot,
                                             min_points))


def failure_categories(info: dict) -> list:
    """The event types behind tasks.step_failed(info), in EVENT_CATEGORIES' order. A failed step
    with no event of its own ran with a hand that had lost its object in an earlier step."""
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


# ----------------------------------------------------------------------------------------------
# Observations as labelled clouds, and the foresight of Algorithm 1 lines 3-12
# ----------------------------------------------------------------------------------------------

@dataclass
class LabelledCloud:
    """evaluate.scene_cloud's points (front camera, inside the workspace, robot excluded), with
    each point's semantic label and pixel, and the frame's robot mask."""
    points: torch.Tensor  # [P,3] world
    labels: torch.Tensor  # [P] tasks.SEMANTIC_CLASSES index
    pixels: torch.Tensor  # [P] row-major pixel index
    robot: torch.Tensor  # [H,W] bool, the robot's pixels in this frame

    @property
    def objects(self) -> torch.Tensor:
        return ~torch.isin(self.labels, torch.tensor(sgf.NOT_OBJECTS))  # [P] bool


def labelled_cloud(obs: dict, camera: sgf.Camera) -> LabelledCloud:
    points = sgf.depth_to_points(torch.as_tensor(obs["depth"][0]), camera)  # [H*W,3]
    seg = torch.as_tensor(obs["seg"][0].astype(np.int64))  # [H,W]
    keep = sgf.in_bounds(points, tasks.WORKSPACE_BOUNDS) & (seg.reshape(-1) != ROBOT)  # = evaluate.scene_cloud
    return LabelledCloud(points=points[keep], labels=seg.reshape(-1)[keep],
                         pixels=torch.nonzero(keep).squeeze(1), robot=seg == ROBOT)


class ForesightRecorder:
    """Forward hooks that keep the last outputs of f_reg (Omega, Algorithm 1 line 10) and
    f_predict (Omega+, line 11): the foresight is the one sgf.self_correcting_step computed, with
    the executed action, not a second computation of it."""

    def __init__(self, model: sgf.ForesightPolicy):
        self.outputs = {}
        self.handles = [module.register_forward_hook(self._keep(name))
                        for name, module in (("Omega", model.f_reg), ("Omega_plus", model.f_predict))]

    def _keep(self, name: str):
        def hook(module, inputs, output):
            self.outputs[name] = output
        return hook

    def take(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The means of Omega and Omega+ of the last step, each [N,3] (batch of one)."""
        return self.outputs.pop("Omega")["means"][0], self.outputs.pop("Omega_plus")["means"][0]

    def close(self) -> None:
        for handle in self.handles:
            handle.remove()


# ----------------------------------------------------------------------------------------------
# One step's measurements: the breakdown of d and every candidate d'
# ----------------------------------------------------------------------------------------------

DETECTORS = (  # (record key, what it is); the ablation table's rows in this order
    ("eq8", "a. Eq. (8) d: foresight vs post (reference)"),
    ("free", "b. model-free: Chamfer(pre, post)"),
    ("objects", "c. objects only: foresight vs post"),
    ("free_objects", "c'. objects only, model-free (pre vs post)"),
    ("visible", "d. visibility-aware: foresight vs post"),
    ("free_visible", "d'. visibility-aware, model-free"),
    ("outliers_visible", "e. outlier share > 1.5 cm, visibility-aware"),
    ("outliers_objects", "e. outlier share > 1.5 cm, objects only"),
    ("objects_visible", "f. objects + visibility-aware, Chamfer"),
    ("outliers_objects_visible", "f. objects + visibility-aware + outlier share"),
    ("free_outliers_objects_visible", "f'. objects + visibility + outlier share, model-free"),
    ("sgf_visible_outliers", "g. sgf.visible_outlier_distance: both clouds off the arm's pixels of either frame, outlier share"),
    ("free_sgf_visible_outliers", "g'. the same, model-free (pre vs post)"),
    ("per_object_outliers", "h. the largest sgf.visible_outlier_distance of one object (>= 20 points)"),
    ("free_per_object_outliers", "h'. the same, model-free (pre vs post)"),
    ("cf_objects", "ceiling: counterfactual objects Chamfer (post vs clean post)"),
    ("cf_outliers_objects", "ceiling: counterfactual objects outlier share"),
)


def measure_step(pre: LabelledCloud, post: LabelledCloud, current: torch.Tensor, future: torch.Tensor,
                 labels: torch.Tensor, camera: sgf.Camera, d: float, generator: torch.Generator,
                 clean_post: LabelledCloud | None) -> dict:
    """pre / post: the observations before and after the action; current, future [N,3]: the
    means of Omega and Omega+; labels [N]: each Gaussian's pixel class; d: Eq. (8) as
    self_correcting_step computed it; clean_post: the same step of the clean run (or None)."""
    non_robot = labels != ROBOT
    P_tilde, P_labels = future[non_robot], labels[non_robot]  # Algorithm 1 line 12, foresight_mask
    P_plus = post.points
    t_objects = ~torch.isin(P_labels, torch.tensor(sgf.NOT_OBJECTS))
    pre_obj, post_obj = pre.objects, post.objects

    # the breakdown of d's error
    perm = torch.randperm(len(P_plus), generator=generator)
    k = min(SAMPLING_POINTS, len(P_plus) // 2)
    free_objects = chamfer_or_missing(pre.points[pre_obj], post.points[post_obj])
    r = {"n_pre": len(pre.points), "n_post": len(P_plus), "n_foresight": len(P_tilde),
         "sampling_floor": chamfer_or_missing(P_plus[perm[:k]], P_plus[perm[k:2 * k]]),
         "perfect_foresight": chamfer_or_missing(P_plus[sgf.subsample(len(P_plus), len(P_tilde))], P_plus),
         "reconstruction": chamfer_or_missing(current[non_robot], pre.points),
         "free": chamfer_or_missing(pre.points, P_plus),
         "eq8": d,
         "table": chamfer_or_missing(P_tilde[P_labels == TABLE], post.points[post.labels == TABLE]),
         "objects": chamfer_or_missing(P_tilde[t_objects], post.points[post_obj]),
         "free_objects": free_objects,
         "objects_moved": free_objects > OBJECT_MOVED_M ** 2,
         "object_sides_empty": int(not t_objects.any()) + int(not post_obj.any()),  # 0, 1 (-> MISSING_M2) or 2
         "revealed_share": pre.robot.reshape(-1)[post.pixels].float().mean().item(),
         "hidden_share": post.robot.reshape(-1)[pre.pixels].float().mean().item()}

    # visibility: drop what the arm hides after the step and what it revealed
    t_visible = on_visible_pixels(sgf.pixel_of(P_tilde, camera), dilate(post.robot))  # foresight on the post arm
    post_visible = on_visible_pixels(post.pixels, dilate(pre.robot))  # post points where the pre arm was
    pre_visible = on_visible_pixels(pre.pixels, dilate(post.robot))
    r["visible"] = chamfer_or_missing(P_tilde[t_visible], P_plus[post_visible])
    r["free_visible"] = chamfer_or_missing(pre.points[pre_visible], P_plus[post_visible])
    r["outliers_visible"] = _share(P_tilde[t_visible], P_plus[post_visible])
    r["outliers_objects"] = _share(P_tilde[t_objects], post.points[post_obj])
    r["objects_visible"] = chamfer_or_missing(P_tilde[t_objects & t_visible], P_plus[post_obj & post_visible])
    r["outliers_objects_visible"] = _share(P_tilde[t_objects & t_visible], P_plus[post_obj & post_visible])
    r["free_outliers_objects_visible"] = _share(pre.points[pre_obj & pre_visible],
                                                       P_plus[post_obj & post_visible])
    r["visible_kept"] = 0.5 * (t_visible.float().mean().item() + post_visible.float().mean().item())
    r["sgf_visible_outliers"] = float(sgf.visible_outlier_distance(P_tilde, P_plus, camera, pre.robot, post.robot))
    r["free_sgf_visible_outliers"] = float(sgf.visible_outlier_distance(pre.points, P_plus, camera, pre.robot, post.robot))
    r["per_object_outliers"] = per_object_outliers(P_tilde, P_labels, post, camera, pre.robot)
    r["free_per_object_outliers"] = per_object_outliers(pre.points, pre.labels, post, camera, pre.robot)

    # the simulator's counterfactual: the same step index of the same seed without injection
    if clean_post is not None:
        r["cf_objects"] = chamfer_or_missing(post.points[post_obj], clean_post.points[clean_post.objects])
        r["cf_outliers_objects"] = _share(post.points[post_obj], clean_post.points[clean_post.objects])
    return r


# ----------------------------------------------------------------------------------------------
# Running the expert's blind plan (evaluate.run_episode's 'expert-off')
# ----------------------------------------------------------------------------------------------

def run_expert(env, model, recorder: ForesightRecorder, cfg, vocab, seed: int,
               clean_posts: list | None = None) -> tuple[list, list]:
    """One episode of the expert's plan with no rollback; returns the step records and the post
    clouds. clean_posts: the clean run's post clouds of the same seed, for the counterfactual."""
    obs = env.reset(seed)
    camera = env.cameras[0]
    a_prev, plan = evaluate.start_pose(obs), env.expert()
    generator = torch.Generator().manual_seed(seed)
    records, posts, first_failure = [], [], None
    for k in range(env.max_steps):
        if env.success():
            break
        try:
            a = evaluate.expert_batch(next(plan))
        except StopIteration:  # the expert's plan is spent
            break
        infos = []

        def execute(action):
            o, info = env.step(evaluate.to_env_action(action))
            infos.append(info)
            return o

        batch = evaluate.policy_input(obs, env, cfg, vocab, k, ignore_robot=True)
        outcome = sgf.self_correcting_step(model, batch, a_prev, execute,
                                           lambda o: evaluate.scene_cloud(o, camera, True), math.inf, act=lambda: a)
        current, future = recorder.take()
        labels = batch["point_labels"][0]
        if not torch.equal(future[labels != ROBOT], outcome.predicted_points):
            raise RuntimeError("the foresight differs from sgf.self_correcting_step's P~")
        pre, post = labelled_cloud(obs, camera), labelled_cloud(outcome.observation, camera)
        if not torch.equal(post.points, outcome.observed_points):
            raise RuntimeError("the labelled post cloud differs from evaluate.scene_cloud")
        info = infos[0]
        failure = tasks.step_failed(info)
        first_failure = k if (failure and first_failure is None) else first_failure
        clean_post = clean_posts[k] if clean_posts is not None and k < len(clean_posts) else None
        records.append({"step": k, "failure": failure, "categories": failure_categories(info),
                        "events": [e.get("type") + (f":{e['phase']}" if "phase" in e else "") for e in info["events"]],
                        "until_first_failure": first_failure is None or first_failure == k,
                        "ok": bool(info.get("ok", True)),
                        "action": {"position": a["position"][0].tolist(), "quaternion": a["quaternion"][0].tolist(),
                                   "gripper_open": bool(a["gripper_open"][0] > 0.5)},
                        **measure_step(pre, post, current, future, labels, camera, outcome.d, generator, clean_post)})
        posts.append(post)
        a_prev = outcome.action
        obs = outcome.observation
        if info.get("done"):
            break
    return records, posts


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
            ("do-nothing: pre cloud vs post cloud", clean, "free", CM2, "cm^2"),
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
    to each episode's first failure (what Algorithm 1 must catch), and per event type (that
    type's failed steps against every step without failure)."""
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
            row.append(f"{evaluate.auroc(s[sel], y[sel]):.3f}".replace("nan", "-"))
        rows.append(row)
    return evaluate.markdown_table(header, rows)


# ----------------------------------------------------------------------------------------------
# The benchmark
# ----------------------------------------------------------------------------------------------

def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default="runs/default/checkpoint.pt", help="a train.py checkpoint")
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
        model, cfg, vocab, payload = train.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}")
    model.eval()
    recorder = ForesightRecorder(model)
    injection = dict(slip_prob=args.slip_prob, disturbance_prob=args.disturbance_prob, pose_noise=args.pose_noise)
    records, start = [], time.perf_counter()
    total = len(args.task_names) * args.episodes
    for t, task in enumerate(args.task_names):
        clean_env = tasks.make(task, image_size=cfg.image_size, n_views=0)
        injected_env = tasks.make(task, image_size=cfg.image_size, n_views=0, **injection)
        try:
            for i in range(args.episodes):
                seed = tasks.SPLIT_SEEDS[args.split] + i
                clean, posts = run_expert(clean_env, model, recorder, cfg, vocab, seed)
                clean_success = clean_env.success()
                injected, _ = run_expert(injected_env, model, recorder, cfg, vocab, seed, clean_posts=posts)
                for run, rs, success in (("clean", clean, clean_success), ("injected", injected, injected_env.success())):
                    records += [{"task": task, "seed": seed, "run": run, "episode_success": bool(success), **r}
                                for r in rs]
                n = t * args.episodes + i + 1
                rate = n / (time.perf_counter() - start)
                print(f"\r[detection] {n}/{total} episodes ({task}), {rate * 60:.1f}/min, "
                      f"eta {(total - n) / rate / 60:.1f} min   ", end="", file=sys.stderr, flush=True)
        finally:
            clean_env.close()
            injected_env.close()
    recorder.close()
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
    print("Per event type: that type's failed steps against every step without failure. The ceiling "
          "compares with the clean run's step of the same index: after a first event the two runs "
          "differ for good, so it also fires on later steps that did not fail.\n")

    meta = {"checkpoint": args.checkpoint, "iteration": iteration, "tasks": args.task_names,
            "episodes": args.episodes, "split": args.split, **injection, "wall_s": wall, "units": "m^2",
            "outlier_m": OUTLIER_M, "robot_dilation_px": ROBOT_DILATION_PX, "missing_m2": MISSING_M2,
            "detectors": dict(DETECTORS)}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "records": records}, f)
    print(f"per-step records: {args.out}")
    return {"meta": meta, "records": records}


if __name__ == "__main__":
    main()
