"""train.py: two-phase training of the foresight policy on cached expert demos.

Paper: S. Pan et al., "Self-Correcting Robot Manipulation via Gaussian-Splatted Foresight",
sections "Foresight-driven self-correcting manipulation" (the two phases, Eq. 11) and
"Implementation details" (LAMB, lr 5e-4, cosine schedule, batch 2, SE(3) augmentation,
3000 of 300k iterations in phase 1).

    python train.py                                  # ten tasks x 20 demos, two processes, under an hour on 2 cores
    python train.py --resume                         # continue runs/default exactly where it stopped
    python train.py --tasks stack_blocks --iterations 500 --set n_gaussians=512 --out runs/small
    python train.py --processes 1                    # the same run in one process (batch 4 in one step)
    torchrun --nproc_per_node 2 train.py --out runs/ddp   # the ranks started by torchrun instead (gloo / nccl)

Writes OUT/checkpoint.pt (atomically), OUT/config.json and OUT/metrics.jsonl (one JSON object per
logged iteration). Ctrl-C finishes the current iteration, writes a checkpoint and exits; --resume
then continues bitwise-identically on CPU (at the same torch thread count), because everything
random about iteration i (which transitions, which augmentation, any dropout) is drawn from seeds
that depend only on (--seed, i).

References: You et al. 2019, "Large Batch Optimization for Deep Learning: Training BERT in 76
minutes" (LAMB); Shridhar et al. 2022, "Perceiver-Actor" (PerAct: SE(3) augmentation, LAMB).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

import sgf
import tasks


# The default run: ten tasks x 20 demos and sgf.Config's iterations (its one source), two processes
# of one thread each at global batch 4. Measured on this machine: generating the 200 demos takes
# ~40 s, a phase-1 step 0.6 s and a phase-2 step 0.9-1.3 s (docs/learning_probes.md).
DEFAULT_ITERATIONS = sgf.Config.iterations

SEED_STRIDE = 1_000_003  # a prime: the seeds of (seed, iteration) pairs never collide for i < stride
CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_KEYS = ("model", "iteration", "config", "vocab", "args")  # plus "optimizer" in a resumable one
WEIGHTS_NAME = "weights.pt"  # the same without the optimiser state: what evaluate.py needs, a third of the size
PHASE1_NAME = "phase1.pt"  # the resumable state at phase 1's end: what --branch-from starts a baseline from
EXIT_INTERRUPTED = 130  # the shell's code for "stopped by SIGINT"
LAUNCHED_ENV = "SGF_LAUNCHED_RANK"  # set in the ranks launch_ranks starts


# ----------------------------------------------------------------------------------------------
# LAMB (You et al. 2019, Algorithm 2) and the cosine schedule
# ----------------------------------------------------------------------------------------------

class Lamb(torch.optim.Optimizer):
    """Adam's moments with bias correction, decoupled weight decay, and a per-tensor trust ratio
    ||w|| / ||update|| that scales each layer's step to its weights' size (1 where either norm is 0).

    A parameter group with trust=False takes plain AdamW steps. make_optimizer puts biases,
    norms, embeddings and zero-initialised layers there, as common LAMB implementations do: under
    the trust ratio a weight grows at most x(1 + lr) per step, so a zero-initialised layer (the
    last layer of f_predict) would stay near zero for the whole run. The trust ratio is clamped
    to max_trust (the phi of You et al. bounds it too)."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-6, weight_decay: float = 0.0,
                 trust: bool = True, max_trust: float = 10.0):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, weight_decay=weight_decay, trust=trust,
                                      max_trust=max_trust))

    @torch.no_grad()
    def step(self):
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for w in group["params"]:
                if w.grad is None:
                    continue
                state = self.state[w]
                if not state:
                    state["step"] = 0
                    state["m"] = torch.zeros_like(w)
                    state["v"] = torch.zeros_like(w)
                state["step"] += 1
                t, m, v = state["step"], state["m"], state["v"]
                m.mul_(beta1).add_(w.grad, alpha=1 - beta1)                      # m_t = b1 m + (1-b1) g
                v.mul_(beta2).addcmul_(w.grad, w.grad, value=1 - beta2)          # v_t = b2 v + (1-b2) g^2
                m_hat, v_hat = m / (1 - beta1 ** t), v / (1 - beta2 ** t)        # bias correction
                update = m_hat / (v_hat.sqrt() + group["eps"]) + group["weight_decay"] * w
                if group["trust"]:
                    w_norm, u_norm = w.norm(), update.norm()
                    trust = torch.where((w_norm > 0) & (u_norm > 0), w_norm / u_norm, torch.ones_like(w_norm))
                    update = update * trust.clamp(max=group["max_trust"])
                w.sub_(group["lr"] * update)                                     # w -= lr * phi(||w||)/||r|| * r


def lr_at(base_lr: float, iteration: int, iterations: int, warmup: int = 0) -> float:
    """Linear warm-up from base_lr / warmup over the first `warmup` iterations, then cosine decay
    to 0 at the end."""
    if iteration < warmup:
        return base_lr * (iteration + 1) / warmup
    return 0.5 * base_lr * (1.0 + math.cos(math.pi * (iteration - warmup) / max(iterations - warmup, 1)))


def phase_of(iteration: int, cfg: sgf.Config) -> int:
    """Phase 1 (l_action only) for the first round(phase1_fraction * iterations) steps, then Eq. (11)."""
    return 1 if iteration < round(cfg.phase1_fraction * cfg.iterations) else 2


# ----------------------------------------------------------------------------------------------
# Model and optimiser
# ----------------------------------------------------------------------------------------------

class PolicyLoss(nn.Module):
    """Routes ForesightPolicy.losses through forward(), which DistributedDataParallel needs in
    order to average the gradients."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict, phase: int) -> dict[str, torch.Tensor]:
        # Only 'total' is backpropagated; detaching the reported terms keeps DDP from waiting
        # for gradients that phase 1 never produces.
        losses = self.policy.losses(batch, phase)
        return {k: v if k == "total" else v.detach() for k, v in losses.items()}


def trust_ratio_split(model: nn.Module) -> tuple[list, list]:
    """(the weights of conv and linear layers that get LAMB's trust ratio, all the others):
    biases, norms, embeddings, learned positions and latents, and the zero-initialised last layer
    of f_predict take plain Adam steps."""
    zero_init = {id(p) for p in getattr(model, "zero_initialised", lambda: [])()}
    adapted = {id(m.weight) for m in model.modules()
               if isinstance(m, (nn.Linear, nn.Conv3d)) and id(m.weight) not in zero_init}
    params = [p for p in model.parameters() if p.requires_grad]
    return [p for p in params if id(p) in adapted], [p for p in params if id(p) not in adapted]


def make_optimizer(model: nn.Module, cfg: sgf.Config) -> torch.optim.Optimizer:
    adapted, plain = trust_ratio_split(model)
    groups = [dict(params=adapted, weight_decay=cfg.weight_decay), dict(params=plain, weight_decay=0.0, trust=False)]
    return Lamb(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def wrap_for_training(model: nn.Module, device: torch.device, ranks: Ranks) -> nn.Module:
    loss_module = PolicyLoss(model)
    if not ranks.enabled:
        return loss_module
    # Phase 1 leaves the Gaussian regressor and predictor without gradients, hence find_unused.
    return nn.parallel.DistributedDataParallel(
        loss_module, device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=True)


def train_step(trainer: nn.Module, optimizer: torch.optim.Optimizer, batch: dict, phase: int, lr: float,
               grad_clip: float = 0.0) -> dict:
    for group in optimizer.param_groups:
        group["lr"] = lr
    optimizer.zero_grad(set_to_none=True)
    losses = trainer(batch, phase)
    losses["total"].backward()
    if grad_clip > 0:  # a spike's gradient would otherwise dominate LAMB's / Adam's moments for many steps
        nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
    optimizer.step()
    return {k: v.detach() for k, v in losses.items()}


# ----------------------------------------------------------------------------------------------
# The training loop
# ----------------------------------------------------------------------------------------------

PHASE2_COST = 1.6  # a phase-2 iteration costs about this many phase-1 iterations (renders); for the ETA only
PHASE3_COST = 0.5  # a phase-3 step (two threads, float32), caching included, per phase-1 iteration (bfloat16);
# for the ETA only (benchmarks/bench_train.py's step ratios applied to the float32 run's 1.47 and 0.37)


def eta_seconds(i: int, cfg: sgf.Config, seconds_per_iteration: dict, stop_at: int = 0) -> float:
    """Time left after iteration i, phase 3 included unless --stop-at ends the run before it,
    from this run's mean seconds per iteration of each phase (a phase not seen yet is estimated
    from the other with PHASE2_COST, phase 3 with PHASE3_COST)."""
    switch = round(cfg.phase1_fraction * cfg.iterations)
    stopped = 0 < stop_at <= cfg.iterations
    end = stop_at if stopped else cfg.iterations
    s1 = seconds_per_iteration.get(1, seconds_per_iteration.get(2, 0.0) / PHASE2_COST)
    s2 = seconds_per_iteration.get(2, s1 * PHASE2_COST)
    return (max(min(switch, end) - i, 0) * s1 + max(end - max(i, switch), 0) * s2
            + (0 if stopped else cfg.foresight_iterations * s1 * PHASE3_COST))


def train(model, optimizer, trainer, demos, cfg, vocab, args: Args, ranks: Ranks, device, start: int,
          ckpt_path: Path, metrics, accuracy_sets: dict) -> bool:
    """Iterations start..cfg.iterations-1; returns 'finished', 'stopped' (--stop-at) or
    'interrupted' (a signal).
    accuracy_sets maps a name ('train', 'val') to accuracy_batches, measured every eval_every."""
    pairs = transition_index(demos)
    run_start = time.time()
    spent, counted = {1: 0.0, 2: 0.0}, {1: 0, 2: 0}  # seconds and iterations per phase, this process
    warmup = round(cfg.warmup_fraction * cfg.iterations)
    with StopRequest() as stop:
        for i in range(start, cfg.iterations):
            step_start = time.time()
            generator = seed_iteration(args.seed, i, ranks.rank)
            batch = to_device(sample_batch(pairs, demos, cfg, vocab, generator, ranks), device)
            phase, lr = phase_of(i, cfg), lr_at(cfg.lr, i, cfg.iterations, warmup)
            losses = train_step(trainer, optimizer, batch, phase, lr, cfg.grad_clip)
            done = i + 1
            spent[phase] += time.time() - step_start
            counted[phase] += 1

            if done % args.log_every == 0 or done == cfg.iterations:
                losses = mean_over_ranks(losses, ranks)
                if ranks.is_main:
                    rates = {p: spent[p] / counted[p] for p in (1, 2) if counted[p]}
                    record = dict(iteration=done, iterations=cfg.iterations, phase=phase, lr=lr,
                                  **{f"loss_{k}": v for k, v in losses.items()},
                                  **{f"acc_{k}": v for k, v in model.action_accuracy(batch).items()},
                                  it_per_s=1.0 / rates[phase], eta_s=eta_seconds(done, cfg, rates, args.stop_at),
                                  elapsed_s=time.time() - run_start)
                    if accuracy_sets and (done % args.eval_every == 0 or done == cfg.iterations):
                        for name, batches in accuracy_sets.items():
                            record.update({f"{name}_{k}": v for k, v in measure_accuracy(model, batches, device).items()})
                    metrics.write(json.dumps(record) + "\n")
                    print(progress_line(record), flush=True)

            interrupted = stop.agreed(ranks, device)
            stopping = interrupted or done == args.stop_at
            if ranks.is_main and (done % args.checkpoint_every == 0 or done == cfg.iterations or stopping):
                save_checkpoint(ckpt_path, model, optimizer, done, cfg, vocab, args)
            if ranks.is_main and done == round(cfg.phase1_fraction * cfg.iterations):
                save_checkpoint(ckpt_path.parent / PHASE1_NAME, model, optimizer, done, cfg, vocab, args)
            if stopping:
                if ranks.is_main:
                    print(f"stopped at iteration {done}; checkpoint written to {ckpt_path} "
                          f"(continue with --resume)", flush=True)
                return "interrupted" if interrupted else "stopped"
    return "finished"


# ----------------------------------------------------------------------------------------------
# Phase 3: f_predict alone, on the frozen final features (not in the paper)
# ----------------------------------------------------------------------------------------------

FORESIGHT_KEYS = ("point_labels", "gripper_pose", "action_position", "action_quaternion", "grip", "next_points",
                  "next_point_labels", "front_K", "front_T", "robot_pixels", "next_robot_pixels")
ROLLOUT_SEED_OFFSET = 50_000  # the policy's rollouts use training-split seeds from here on: scenes no demo shows
ROLLOUT_BUDGET = 3  # key poses per rollout = this x the expert's (evaluate.py's --budget-factor)


def policy_batch(obs: dict, camera: sgf.Camera, cfg: sgf.Config, vocab, timestep: int) -> dict:
    """A live observation -> the policy's input, a batch of one."""
    return collate([observation_tensors(
        obs["rgb"][0], obs["depth"][0], camera.K, camera.world_to_camera, obs["proprio"], obs["gripper_pose"],
        timestep, obs["instruction"], cfg, vocab, seg=obs["seg"][0])])


def env_action(a: dict) -> tasks.Action:
    """The policy's action, one (position [3], quaternion [4], gripper_open, avoid_collisions) or a
    batch of one ([1,3], [1,4], [1], [1]), as the simulator takes it; policy_action is the way back."""
    first = lambda x: torch.as_tensor(x).reshape(-1)[0]  # noqa: E731
    return tasks.Action(position=np.asarray(a["position"], dtype=np.float64).reshape(3),
                        quaternion=np.asarray(a["quaternion"], dtype=np.float64).reshape(4),
                        gripper_open=bool(first(a["gripper_open"]) > 0.5),
                        avoid_collisions=bool(first(a["avoid_collisions"])))


def policy_action(action: tasks.Action) -> dict:
    """A simulator Action (e.g. the scripted expert's) as the policy's action batch of one, as
    policy.decode returns it: position [1,3], quaternion [1,4], gripper_open [1] (1.0 open),
    avoid_collisions [1] bool."""
    return {"position": torch.tensor(np.asarray(action.position, dtype=np.float32)[None]),
            "quaternion": torch.tensor(np.asarray(action.quaternion, dtype=np.float32)[None]),
            "gripper_open": torch.tensor([float(action.gripper_open)]),
            "avoid_collisions": torch.tensor([bool(action.avoid_collisions)])}


def policy_rollout(job: tuple) -> dict:
    """(checkpoint, task, seed, injection) -> one episode of the checkpoint's policy without
    correction, recorded as a demo (tasks.record_episode: with the true motion and which steps
    had an injected failure)."""
    checkpoint, task, seed, injection = job
    torch.set_num_threads(1)  # each worker is one core
    model, cfg, vocab = cached_model(checkpoint)
    env = tasks.make(task, image_size=cfg.image_size, n_views=cfg.n_views, **injection)
    try:
        env.reset(seed)
        env.max_steps = tasks.key_pose_budget(ROLLOUT_BUDGET, sum(1 for _ in env.expert()))  # the plan, not executed
        obs = env.reset(seed)

        def choose(o: dict, k: int) -> tasks.Action | None:
            return None if env.success() else env_action(model.act(policy_batch(o, env.cameras[0], cfg, vocab, k))[0])
        return tasks.record_episode(env, obs, choose)
    finally:
        env.close()


def policy_rollouts(checkpoint: Path, cfg: sgf.Config, task_names: list[str], workers: int, stop) -> list[dict]:
    """cfg.foresight_rollouts episodes per task of the checkpoint's policy, clean and again with
    tasks.INJECTED_FAILURES, on training scenes: the states the foresight will judge (data for
    f_predict only, never for the policy). Returns what ran before `stop` (a StopRequest) was
    requested."""
    jobs = [(str(checkpoint), task, tasks.SPLIT_SEEDS["train"] + ROLLOUT_SEED_OFFSET + i, injection)
            for injection in ({}, tasks.INJECTED_FAILURES) for task in task_names for i in range(cfg.foresight_rollouts)]
    start, episodes = time.time(), []
    for n, episode in enumerate(tasks.in_processes(policy_rollout, jobs, workers, ordered=True), 1):
        if stop.requested:
            break
        episodes.append(episode)
        rate = n / (time.time() - start)
        print(f"\rphase 3: the policy's rollouts {n}/{len(jobs)}, eta {(len(jobs) - n) / rate / 60:.1f} min   ",
              end="", flush=True)
    print(flush=True)
    return episodes


def foresight_transitions(demos: list[dict]) -> list[tuple[int, int]]:
    """The (demo, keyframe) pairs phase 3 fits: every one but the steps with an injected failure,
    whose outcome no foresight of the action can know (a rollout's step_failed)."""
    return [(i, k) for i, k in transition_index(demos) if not demos[i]["step_failed"][k]]


@torch.no_grad()
def cache_gaussians(model, demos: list[dict], cfg: sgf.Config, vocab, device, chunk: int = 16) -> list[dict]:
    """Every foresight transition of `demos` (un-augmented) -> Omega = f_reg(f_sem(o)) and what
    phase 3's loss needs, as a batch of one each (on CPU): f_sem and f_reg are frozen in phase 3, so they
    run once per transition instead of once per step."""
    pairs, cached = foresight_transitions(demos), []
    for j in range(0, len(pairs), chunk):
        batch = to_device(collate([make_example(demos[i], k, cfg, vocab) for i, k in pairs[j:j + chunk]]), device)
        current = model.f_reg(model.f_sem(batch["voxels"]), batch["points"], batch["point_colors"])
        for b in range(batch["voxels"].shape[0]):
            example = {key: batch[key][b].cpu() for key in FORESIGHT_KEYS + ("point_flow",) if key in batch}
            example["gripper_open"] = sgf.gripper_was_open(batch)[b].cpu()
            example.update({f"g_{key}": value[b].cpu() for key, value in current.items()})
            cached.append(example)
    return cached


# ----------------------------------------------------------------------------------------------
# What the front camera sees in both frames (sgf.visible_points): phase 3's loss compares only that,
# as the default d does (not in the paper)
# ----------------------------------------------------------------------------------------------

ROBOT_LABEL = tasks.SEMANTIC_CLASSES.index("robot")  # its Gaussians and points are left out


def foresight_fit_loss(predicted: dict, batch: dict, cfg: sgf.Config) -> dict:
    """Phase 3's loss (not in the paper): Eq. (7)'s Chamfer term on the points failure detection
    compares, per semantic class, plus lambda_still x the mean squared residual delta_i, plus
    lambda_flow x the squared error of each scene Gaussian's motion Delta mu_i against the true
    motion of the point it was regressed from (batch["point_flow"], privileged: the simulator's
    link poses, training only, as the labels are), averaged over what moves more than
    sgf.OUTLIER_RADIUS and what does not in each class, so that one carried block among several
    weighs as much as the blocks that stay.

    Detection compares the foresight of the scene with the observed scene where the front camera
    sees it in both frames (visible_outlier_distance), so the loss does too: the robot's own
    Gaussians and points are left out, and so is whatever lies on the arm's pixels (dilated)
    before or after the action. Each class (the label of a Gaussian's pixel, the label of an
    observed point's) is compared with itself and the classes are averaged, so that a moved
    block weighs as much as the table: in one Chamfer over the whole cloud, a few dozen block
    Gaussians 5 cm off barely register. A class seen on one side only is skipped."""
    chamfer, still, flow = (predicted["means"].new_zeros(()) for _ in range(3))
    if cfg.lambda_flow > 0 and "point_flow" not in batch:
        raise ValueError("lambda_flow > 0 needs batch['point_flow']: demos recorded with front_flow "
                         "(tasks.run_expert_episode writes it; delete older cached demos)")
    B, (H, W) = predicted["means"].shape[0], batch["robot_pixels"].shape[-2:]
    for b in range(B):
        camera = sgf.Camera(K=batch["front_K"][b], world_to_camera=batch["front_T"][b], width=W, height=H)
        hidden = batch["robot_pixels"][b] | batch["next_robot_pixels"][b]  # [H,W]
        mu, labels = predicted["means"][b], batch["point_labels"][b]  # [N,3], [N]
        obs, obs_labels = batch["next_points"][b], batch["next_point_labels"][b]  # [M,3], [M]
        keep = (labels != ROBOT_LABEL) & sgf.visible_points(mu.detach(), camera, hidden)  # [N]
        obs_keep = (obs_labels != ROBOT_LABEL) & sgf.visible_points(obs, camera, hidden)  # [M]
        terms = [sgf.chamfer_distance(mu[keep & (labels == c)], obs[obs_keep & (obs_labels == c)])
                 for c in torch.unique(labels[keep]).tolist() if bool((obs_keep & (obs_labels == c)).any())]
        if terms:
            chamfer = chamfer + torch.stack(terms).mean()
        scene = labels != ROBOT_LABEL
        if bool(scene.any()):
            still = still + (predicted["residual"][b][scene] ** 2).sum(-1).mean()
        if cfg.lambda_flow > 0 and bool(scene.any()):
            error = ((predicted["motion"][b] - batch["point_flow"][b]) ** 2).sum(-1)  # [N], m^2
            moving = batch["point_flow"][b].norm(dim=-1) > sgf.OUTLIER_RADIUS  # [N]
            group = labels * 2 + moving.long()  # each class split into what moves and what stays
            flow = flow + torch.stack([error[group == g].mean() for g in torch.unique(group[scene]).tolist()]).mean()
    chamfer, still, flow = chamfer / B, still / B, flow / B
    return {"fit": cfg.lambda_p * (chamfer + cfg.lambda_still * still + cfg.lambda_flow * flow),
            "fit_chamfer": chamfer, "fit_still": still, "fit_flow": flow}


def phase3_losses(model, batch: dict) -> dict:
    """Phase 3's loss on a collated batch of cache_gaussians examples, the expert's action driving f_predict."""
    current = {key[2:]: value for key, value in batch.items() if key.startswith("g_")}
    future = model.f_predict(current, batch["gripper_pose"], batch["gripper_open"], batch["action_position"],
                             batch["action_quaternion"], batch["grip"].to(batch["gripper_open"].dtype))
    return foresight_fit_loss(future, batch, model.cfg)


def fit_foresight(model, demos: list[dict], val_demos: list[dict], cfg: sgf.Config, vocab, args: Args, device,
                  metrics, stop=None) -> dict | None:
    """Phase 3: f_predict starts again from its initial state ('nothing moves') and is fit alone
    by Adam on foresight_fit_loss over cfg.foresight_iterations steps; f_sem, f_reg and
    f_action are frozen. Returns the final validation losses (when val_demos are given), or None
    when `stop` (a StopRequest) was requested before the last step."""
    start = time.time()
    torch.manual_seed(iteration_seed(args.seed, cfg.iterations))  # f_predict's fresh initial weights
    model.f_predict = sgf.ForesightPredictor(cfg).to(device)
    model.eval()
    train_set = cache_gaussians(model, demos, cfg, vocab, device)
    val_set = cache_gaussians(model, val_demos, cfg, vocab, device) if val_demos else []
    if stop is not None and stop.requested:
        return None
    print(f"phase 3: f_predict alone on {len(train_set)} cached transitions ({time.time() - start:.0f} s to cache), "
          f"{cfg.foresight_iterations} steps of {cfg.foresight_batch}", flush=True)
    optimizer = torch.optim.Adam(model.f_predict.parameters(), lr=cfg.foresight_lr)
    generator = torch.Generator().manual_seed(iteration_seed(args.seed, cfg.iterations + 1))
    loop_start = time.time()
    for j in range(cfg.foresight_iterations):
        lr = lr_at(cfg.foresight_lr, j, cfg.foresight_iterations)
        for group in optimizer.param_groups:
            group["lr"] = lr
        picks = torch.randint(len(train_set), (cfg.foresight_batch,), generator=generator).tolist()
        losses = phase3_losses(model, to_device(collate([train_set[p] for p in picks]), device))
        optimizer.zero_grad(set_to_none=True)
        losses["fit"].backward()
        optimizer.step()
        done = j + 1
        if stop is not None and stop.requested:
            return None
        if done % args.log_every == 0 or done == cfg.foresight_iterations:
            rate = (time.time() - loop_start) / done
            record = dict(iteration=cfg.iterations + done, iterations=cfg.iterations + cfg.foresight_iterations,
                          phase=3, lr=lr, **{f"loss_{k}": float(v.detach()) for k, v in losses.items()},
                          it_per_s=1.0 / rate, eta_s=rate * (cfg.foresight_iterations - done),
                          elapsed_s=time.time() - start)
            if metrics is not None:
                metrics.write(json.dumps(record) + "\n")
            print(progress_line(record), flush=True)
    result = {}
    if val_set:
        with torch.no_grad():
            totals = [phase3_losses(model, to_device(collate([e]), device)) for e in val_set]
        result = {f"val_{k}": float(np.mean([float(t[k]) for t in totals])) for k in totals[0]}
        print("phase 3 validation: " + ", ".join(f"{k} {v:.3g}" for k, v in result.items()), flush=True)
    return result


PHASE3_FIELDS = ("residual_bound", "foresight_iterations", "foresight_rollouts", "foresight_batch",
                 "foresight_lr", "lambda_still", "lambda_flow")  # what --foresight-from may change: phase 3 alone reads them


def run_phase3(args: Args, cfg: sgf.Config, vocab, task_names: list[str], ckpt_path: Path, device) -> nn.Module:
    """Phase 3 on the finished phases 1-2 in ckpt_path; writes ckpt_path (its iteration:
    cfg.iterations + cfg.foresight_iterations), the weights and the metrics. Ctrl-C stops it
    without writing: the checkpoint of phases 1-2 stays, and --resume runs phase 3 again."""
    payload = torch.load(ckpt_path, map_location=device, weights_only=True)
    total = cfg.iterations + cfg.foresight_iterations
    if not cfg.iterations <= int(payload["iteration"]) < total:  # stopped early (--stop-at), or phase 3 is done
        return load_checkpoint(ckpt_path, device)[0]
    model = sgf.ForesightPolicy(cfg, vocab).to(device)
    kept = {k: v for k, v in payload["model"].items() if not k.startswith("f_predict.")}  # refit from zero below
    missing, unexpected = model.load_state_dict(kept, strict=False)
    if unexpected or any(not k.startswith("f_predict.") for k in missing):
        fail(f"{ckpt_path} does not fit this model: missing {missing}, unexpected {unexpected}")
    with StopRequest() as stop:  # from here on, Ctrl-C stops phase 3 cleanly, even while it loads
        demos = load_demos(ensure_demos(args, cfg, task_names, Ranks()), cfg)
        if cfg.foresight_rollouts and not stop.requested:
            demos += policy_rollouts(ckpt_path, cfg, task_names, args.workers, stop)
        val_demos = load_demos(ensure_demos(args, cfg, task_names, Ranks(), split="val", count=args.val_demos),
                               cfg) if args.val_demos else []
        metrics = open_metrics(ckpt_path.parent, cfg.iterations)  # drops the records of an interrupted phase 3
        try:
            result = None if stop.requested else fit_foresight(model, demos, val_demos, cfg, vocab, args, device,
                                                               metrics, stop)
        finally:
            metrics.close()
    if result is None:
        print(f"phase 3 stopped; {ckpt_path} holds phases 1-2 (continue with --resume)", flush=True)
        raise SystemExit(EXIT_INTERRUPTED)
    payload = {**payload, "model": model.state_dict(), "iteration": total, "config": dataclasses.asdict(cfg),
               "args": dataclasses.asdict(args), "phase3": result}
    atomic_write(ckpt_path, lambda tmp: torch.save(payload, tmp))
    export_and_report(ckpt_path)
    return model


# ----------------------------------------------------------------------------------------------
# Examples: a keyframe transition of a demo -> the policy's tensors (with PerAct's SE(3) augmentation)
# ----------------------------------------------------------------------------------------------

def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[...,3,3] rotation matrices -> [...,4] unit quaternions with w >= 0 (Shepperd's method)."""
    m = R.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # four candidate solutions; take the one with the largest, best-conditioned denominator
    cand = torch.stack([
        torch.stack([1 + trace, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
    ], dim=1)  # (B, 4 candidates, 4)
    diag = torch.stack([1 + trace, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                        1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    best = diag.argmax(dim=-1)  # (B,)
    q = cand[torch.arange(m.shape[0], device=R.device), best]  # (B, 4)
    q = sgf.quat_normalize(q)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def yaw_transform(translation: torch.Tensor, yaw_deg: float, bounds) -> torch.Tensor:
    """[4,4]: rotate by yaw about the workspace centre's vertical axis, then translate."""
    b = sgf._as_bounds(bounds, translation)
    centre = (b[0] + b[1]) / 2
    Rz = sgf.quat_to_matrix(sgf.euler_to_quat(torch.tensor([0.0, 0.0, yaw_deg], dtype=translation.dtype)))
    T = torch.eye(4, dtype=translation.dtype)
    T[:3, :3] = Rz
    T[:3, 3] = centre + translation - Rz @ centre
    return T


def sample_augmentation(generator: torch.Generator, cfg: sgf.Config) -> dict:
    """One SE(3) augmentation (translation, yaw) and a choice of supervision views."""
    t = (torch.rand(3, generator=generator) * 2 - 1) * cfg.aug_translation
    t[2] = 0.0  # the table sits at the bottom of the workspace; moving it up or down crops it
    yaw = float((torch.rand(1, generator=generator) * 2 - 1) * cfg.aug_yaw)
    views = torch.randperm(cfg.n_views, generator=generator)[: cfg.render_views]
    if not cfg.aug_red_blue:  # no draw, so the other augmentations keep their random stream
        return {"translation": t, "yaw": yaw, "views": views}
    return {"translation": t, "yaw": yaw, "views": views,
            "red_blue": bool(torch.rand(1, generator=generator) < cfg.aug_red_blue)}


# Colour-swap augmentation. Exchanging the red and blue channels maps RLBench's palette onto itself
# (red <-> blue, maroon <-> navy, yellow <-> cyan, orange <-> azure, rose <-> violet, olive <-> teal;
# the other eight stay), and a pixel's shading scales its colour, so it scales the swapped colour the
# same way. Applied to the pixels of the objects the tasks paint from the palette, and to the colour
# words of the instruction, it makes another scene of the same task with the same expert actions:
# every object keeps its place, and the one the instruction names is still the one it names.
PAINTED_CLASSES = tuple(tasks.SEMANTIC_CLASSES.index(c) for c in ("block", "target", "button", "jar", "ball", "item"))
RED_BLUE_WORDS = {word: {rgb: w for w, rgb in sgf.PALETTE.items()}[(r, g, b)[::-1]]
                  for word, (r, g, b) in sgf.PALETTE.items()}  # a KeyError here: the palette lost the symmetry


def swap_red_blue(rgb: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """rgb uint8 [...,H,W,3] with its semantic ids [...,H,W]: the red and blue channels exchanged
    on the pixels of PAINTED_CLASSES."""
    out = rgb.copy()
    painted = np.isin(seg, PAINTED_CLASSES)
    out[painted] = rgb[painted][:, ::-1]
    return out


def swap_red_blue_words(instruction: str) -> str:
    return re.sub(r"[A-Za-z]+", lambda m: RED_BLUE_WORDS.get(m.group(0).lower(), m.group(0)), instruction)


def demo_instruction(demo: dict) -> str:
    """The demo's instruction as text (a loaded demo holds it as a 0-d numpy array)."""
    instruction = demo["instruction"]
    return str(instruction.item() if hasattr(instruction, "item") else instruction)


def red_blue_swapped(demo: dict, k: int) -> dict:
    """The demo with observations k and k+1 and the instruction colour-swapped (the others as they were)."""
    rgb = demo["rgb"].copy()
    rgb[k: k + 2] = swap_red_blue(demo["rgb"][k: k + 2], demo["seg"][k: k + 2])
    return {**demo, "rgb": rgb, "instruction": swap_red_blue_words(demo_instruction(demo))}


HALF_TURN_Z = (0.0, 0.0, 0.0, 1.0)  # a half turn about the gripper's own approach (z) axis


def canonical_grasp(q: torch.Tensor) -> torch.Tensor:
    """The parallel gripper is the same under a half turn about its approach axis: of q [4] and
    q * HALF_TURN_Z, keep the one whose Euler yaw lies in [-90, 90) degrees, as the expert does
    (tasks._half_turn). An augmentation yaw must not push a label to the other, equivalent side."""
    flipped = sgf.quat_multiply(q, torch.tensor(HALF_TURN_Z, dtype=q.dtype))
    yaw = sgf.quat_to_euler(q)[..., 2]
    return q if -90.0 <= float(yaw) < 90.0 else flipped


def subsample(n: int, count: int) -> torch.Tensor:
    """`count` indices spread evenly over range(n) (repeating when n < count)."""
    if n == 0:
        raise ValueError("the observation has no points inside the workspace bounds")
    return torch.linspace(0, n - 1, count).round().long()


def float_camera(K, world_to_camera, image) -> sgf.Camera:
    """A camera from arrays of any dtype, in float32 as the model works, sized as `image` [H,W,...]."""
    return sgf.Camera(K=torch.as_tensor(K, dtype=torch.float32), width=image.shape[1], height=image.shape[0],
                      world_to_camera=torch.as_tensor(world_to_camera, dtype=torch.float32))


def front_cloud(depth, rgb, K, T, bounds, aug: torch.Tensor):
    """Front-camera depth [H,W] and rgb [H,W,3] -> world points and colours inside bounds, and
    the [H*W] mask of the pixels they came from. Every input may be an array of any dtype: the
    work is float32, as the model's."""
    points, keep = sgf.workspace_cloud(torch.as_tensor(depth, dtype=torch.float32), float_camera(K, T, depth), bounds,
                                       torch.as_tensor(aug, dtype=torch.float32))
    colors = torch.as_tensor(rgb).reshape(-1, 3).float() / 255.0
    return points[keep], colors[keep], keep


def workspace_pixels(depth, K, world_to_camera, bounds, aug: torch.Tensor) -> torch.Tensor:
    """Depth [V,H,W] of V cameras (K [V,3,3], world_to_camera [V,4,4]) -> [V,H,W] bool: the pixels
    whose point, moved by `aug` [4,4], lies inside the workspace (what the Gaussians can explain).
    Computed in float32, whatever the inputs' dtype."""
    aug = torch.as_tensor(aug, dtype=torch.float32)
    return torch.stack([sgf.workspace_cloud(torch.as_tensor(image, dtype=torch.float32), float_camera(k, t, image),
                                            bounds, aug)[1].reshape(image.shape)
                        for image, k, t in zip(depth, K, world_to_camera)])


def observation_tensors(rgb, depth, K, world_to_camera, proprio, gripper_pose, timestep: int,
                        instruction: str, cfg: sgf.Config, vocab: sgf.Vocabulary,
                        aug: torch.Tensor | None = None, seg=None, flow=None) -> dict:
    """One observation -> the policy's inputs: front rgb [H,W,3] uint8, depth [H,W], its camera
    (K [3,3], world_to_camera [4,4]), proprio [3], gripper pose [7], the keyframe counter and the
    instruction. `aug` [4,4] moves the whole scene rigidly (SE(3) augmentation). With the front
    segmentation `seg` [H,W], each point (and so each Gaussian) keeps its pixel's label; with the
    front flow `flow` [H,W,3] (privileged, tasks.scene_flow), its true motion to the next frame."""
    aug = torch.eye(4) if aug is None else torch.as_tensor(aug, dtype=torch.float32)  # float32, as front_cloud
    points, colors, keep = front_cloud(depth, rgb, K, world_to_camera, cfg.bounds, aug)
    pick = subsample(points.shape[0], cfg.n_gaussians)
    labels = torch.zeros(points.shape[0], dtype=torch.long) if seg is None else \
        torch.as_tensor(seg.astype("int64") if hasattr(seg, "astype") else seg).reshape(-1)[keep]
    q_aug = matrix_to_quat(aug[:3, :3])
    pose = torch.as_tensor(gripper_pose, dtype=torch.float32)
    extra = {} if flow is None else {  # a motion turns with the scene: R_aug v for every row v
        "point_flow": (torch.as_tensor(flow, dtype=torch.float32).reshape(-1, 3)[keep] @ aug[:3, :3].T)[pick]}  # [N,3]
    voxels = sgf.voxelize(points, colors, cfg.bounds, cfg.voxel_resolution)  # [10,R,R,R]
    tokens = vocab.encode(instruction, cfg.max_tokens)  # [L]
    if cfg.color_prior:  # [10+3,R,R,R]: where the instruction's colours are
        voxels = torch.cat([voxels, sgf.color_match(voxels[None], sgf.word_colors(vocab)[tokens][None])[0]])
    return {**extra,
        "voxels": voxels,
        "points": points[pick], "point_colors": colors[pick],  # [N,3], [N,3]
        "point_labels": labels[pick],  # [N] semantic label of each point's pixel (0 if unknown)
        "tokens": tokens,
        "proprio": torch.cat([torch.as_tensor(proprio, dtype=torch.float32),
                              torch.tensor([timestep * cfg.timestep_scale])]),  # [4]
        "gripper_pose": torch.cat([sgf.transform_points(aug, pose[None, :3])[0],
                                   sgf.quat_multiply(q_aug, pose[3:])]),  # [7]
    }


def make_example(demo: dict, k: int, cfg: sgf.Config, vocab: sgf.Vocabulary, augment: dict | None = None) -> dict:
    """Transition k of a demo (observation k, action k, observation k+1) -> model tensors.

    With `augment`, the clouds, supervision cameras, gripper pose and action are moved together
    by one rigid transform (skipped when it would push the action or gripper out of bounds), and
    with its "red_blue" the scene's painted objects and colour words swap red and blue.
    """
    bounds = cfg.bounds
    if augment is not None and augment.get("red_blue"):
        demo = red_blue_swapped(demo, k)
    aug = torch.eye(4)
    pos = torch.as_tensor(demo["action_position"][k], dtype=torch.float32)
    grip_pos = torch.as_tensor(demo["gripper_pose"][k][:3], dtype=torch.float32)
    if augment is not None:
        T = yaw_transform(augment["translation"].float(), augment["yaw"], bounds)
        if bool(sgf.in_bounds(sgf.transform_points(T, torch.stack([pos, grip_pos])), bounds).all()):
            aug = T
    views = (augment or {}).get("views")
    sup = 1 + (torch.arange(cfg.render_views) if views is None else views)  # front camera is 0
    sup = sup.numpy()

    K, W2C = demo["intrinsics"], demo["world_to_camera"]
    example = observation_tensors(demo["rgb"][k, 0], demo["depth"][k, 0], K[0], W2C[0], demo["proprio"][k],
                                  demo["gripper_pose"][k], int(demo["timestep"][k]), demo_instruction(demo), cfg, vocab, aug,
                                  seg=demo["seg"][k, 0], flow=demo["front_flow"][k] if "front_flow" in demo else None)
    next_points, _, next_keep = front_cloud(demo["depth"][k + 1, 0], demo["rgb"][k + 1, 0], K[0], W2C[0], bounds, aug)
    next_pick = subsample(next_points.shape[0], cfg.n_gaussians)
    next_seg = torch.as_tensor(demo["seg"][k + 1, 0].astype("int64"))  # [H,W]
    action_pos = sgf.transform_points(aug, pos[None])[0]
    action_quat = canonical_grasp(sgf.quat_multiply(matrix_to_quat(aug[:3, :3]),
                                                    torch.as_tensor(demo["action_quaternion"][k], dtype=torch.float32)))
    example.update({
        "next_points": next_points[next_pick],  # [N,3]
        "next_point_labels": next_seg.reshape(-1)[next_keep][next_pick],  # [N] (privileged: training only)
        "front_K": torch.as_tensor(K[0], dtype=torch.float32),  # [3,3]
        "front_T": torch.as_tensor(W2C[0], dtype=torch.float32) @ torch.linalg.inv(aug),  # [4,4] of the moved scene
        "robot_pixels": torch.as_tensor(demo["seg"][k, 0] == ROBOT_LABEL),  # [H,W] bool, the arm before
        "next_robot_pixels": next_seg == ROBOT_LABEL,  # [H,W] bool, the arm after
        "trans_index": sgf.point_to_voxel(action_pos, bounds, cfg.voxel_resolution),  # [3]
        "rot_bins": sgf.discretize_rotation(action_quat, cfg.rotation_bins),  # [3]
        "grip": torch.tensor(int(bool(demo["action_gripper_open"][k]))),
        "coll": torch.tensor(int(bool(demo["action_avoid_collisions"][k]))),
        "action_position": action_pos, "action_quaternion": action_quat,  # [3], [4]
        "sup_K": torch.as_tensor(K[sup], dtype=torch.float32),  # [r,3,3]
        "sup_T": torch.as_tensor(W2C[sup], dtype=torch.float32) @ torch.linalg.inv(aug),  # [r,4,4]
        "sup_rgb": torch.as_tensor(demo["rgb"][k, sup]).float() / 255.0,  # [r,H,W,3]
        "sup_seg": torch.as_tensor(demo["seg"][k, sup].astype("int64")),  # [r,H,W]
        "next_sup_rgb": torch.as_tensor(demo["rgb"][k + 1, sup]).float() / 255.0,
        "next_sup_seg": torch.as_tensor(demo["seg"][k + 1, sup].astype("int64")),
        "sup_mask": workspace_pixels(demo["depth"][k, sup], K[sup], W2C[sup], bounds, aug),  # [r,H,W]
        "next_sup_mask": workspace_pixels(demo["depth"][k + 1, sup], K[sup], W2C[sup], bounds, aug),
    })
    return example


def collate(examples: list) -> dict:
    """Stack a list of make_example dicts along a new batch dimension."""
    return {key: torch.stack([e[key] for e in examples]) for key in examples[0]}


def transition_index(demos: list[dict]) -> list[tuple[int, int]]:
    """Every (demo, keyframe) pair that make_example can turn into a training example."""
    return [(i, k) for i, demo in enumerate(demos) for k in range(len(demo["action_position"]))]


def sample_batch(pairs, demos, cfg: sgf.Config, vocab, generator: torch.Generator, ranks: Ranks) -> dict:
    """Iteration i's global batch of cfg.batch_size examples is drawn from the iteration's
    generator alone; each rank keeps its own disjoint slice of it."""
    picks = torch.randint(len(pairs), (cfg.batch_size,), generator=generator).tolist()
    augments = [sample_augmentation(generator, cfg) for _ in picks]
    share = cfg.batch_size // ranks.world_size
    mine = range(ranks.rank * share, (ranks.rank + 1) * share)
    return collate([make_example(demos[pairs[picks[j]][0]], pairs[picks[j]][1], cfg, vocab,
                                         augment=augments[j]) for j in mine])


ACCURACY_TRANSITIONS = 120  # training transitions (spread over the demos) whose accuracy is logged


def accuracy_batches(demos: list[dict], cfg: sgf.Config, vocab, limit: int | None = None, size: int = 16) -> list:
    """Un-augmented examples of every transition of `demos` (or `limit` of them, spread evenly),
    collated into batches for action_accuracy."""
    pairs = transition_index(demos)
    if limit is not None and len(pairs) > limit:
        pairs = [pairs[int(j)] for j in np.linspace(0, len(pairs) - 1, limit).round()]
    examples = [make_example(demos[i], k, cfg, vocab) for i, k in pairs]
    return [collate(examples[j:j + size]) for j in range(0, len(examples), size)]


def measure_accuracy(model: nn.Module, batches: list, device) -> dict[str, float]:
    """Action accuracy (sgf.ForesightPolicy.action_accuracy) over all examples of `batches`."""
    totals, n = {}, 0
    for batch in batches:
        b = batch["voxels"].shape[0]
        for k, v in model.action_accuracy(to_device(batch, device)).items():
            totals[k] = totals.get(k, 0.0) + v * b
        n += b
    return {k: v / n for k, v in totals.items()}


def to_device(batch, device: torch.device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ==============================================================================================
# The recipe ends here. Below it: the command line (main and its arguments), seeding, the demos on
# disk, processes, checkpoints, logging and Ctrl-C, which the recipe and main call
# ==============================================================================================


# ----------------------------------------------------------------------------------------------
# The command line: main, then its arguments
# ----------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> nn.Module:
    """Runs train.py with `argv` (sys.argv by default) and returns the trained policy."""
    # every check that can fail runs before anything is written
    args = parse_args(argv)
    task_names = parse_tasks(args.tasks)
    cfg = make_config(args)
    check_args(args, cfg)
    torch.set_num_threads(args.threads)
    # Table 1's words always (the vocabulary of the reference run and of any run on the ten), plus
    # those of the Table 2 tasks this run trains on
    vocab = sgf.Vocabulary(tasks.instruction_vocabulary(
        tasks.TASK_NAMES + tuple(n for n in task_names if n not in tasks.TASK_NAMES)))
    ckpt_path = prepare_out(args)
    if args.foresight_from:
        torch.set_num_threads(args.processes * args.threads)
        return foresight_from_main(args, cfg, vocab, task_names, ckpt_path)
    if args.processes > 1 and "WORLD_SIZE" not in os.environ:  # this process only starts the ranks
        return launcher_main(args, cfg, vocab, task_names, ckpt_path, argv)
    ranks = setup_distributed(args.device)
    if cfg.batch_size % ranks.world_size:
        fail(f"batch_size {cfg.batch_size} does not split over {ranks.world_size} processes; "
             f"use --set batch_size=<a multiple of {ranks.world_size}>")
    device = pick_device(args, ranks)
    seed_everything(args.seed)
    model, optimizer, start = starting_point(args, cfg, vocab, ckpt_path, device)
    demos, accuracy_sets = training_data(args, cfg, vocab, task_names, ranks)
    if ranks.is_main:
        print(f"{len(demos)} demos, {len(transition_index(demos))} transitions, tasks: {', '.join(task_names)}; "
              f"{sum(p.numel() for p in model.parameters()):,} parameters; device {device}, "
              f"{ranks.world_size} process(es); iterations {start}..{cfg.iterations}, phase 2 (Eq. 11) from "
              f"{round(cfg.phase1_fraction * cfg.iterations)}", flush=True)

    metrics = None  # the outputs: rank 0 only
    if ranks.is_main:
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        write_config(ckpt_path.parent, cfg, vocab, args, ranks)
        metrics = open_metrics(ckpt_path.parent, start)
    trainer = wrap_for_training(model, device, ranks)
    try:
        outcome = train(model, optimizer, trainer, demos, cfg, vocab, args, ranks, device, start, ckpt_path, metrics,
                        accuracy_sets)
        barrier(ranks)  # the ranks leave together: one that tore gloo down while rank 0 still wrote its checkpoint aborted
    finally:
        if metrics is not None:
            metrics.close()
        if ranks.enabled:
            dist.destroy_process_group()
    if outcome == "interrupted":
        raise SystemExit(EXIT_INTERRUPTED)
    launched = os.environ.get(LAUNCHED_ENV) == "1"  # by launch_ranks, whose process runs phase 3
    if outcome == "finished" and ranks.is_main:
        if cfg.foresight_iterations and not launched:
            return run_phase3(args, cfg, vocab, task_names, ckpt_path, device)
        if not cfg.foresight_iterations:
            export_and_report(ckpt_path)
    return model


def launcher_main(args: Args, cfg: sgf.Config, vocab, task_names: list[str], ckpt_path: Path, argv) -> nn.Module:
    """--processes N without torchrun: start the N ranks of phases 1-2, then run phase 3 here, on
    every core, once they are done."""
    code = launch_ranks(sys.argv[1:] if argv is None else list(argv), args.processes)
    if code != 0:
        raise SystemExit(code)
    if cfg.foresight_iterations and not 0 < args.stop_at <= cfg.iterations:  # --stop-at stopped the ranks
        torch.set_num_threads(args.processes * args.threads)
        return run_phase3(args, cfg, vocab, task_names, ckpt_path, torch.device(args.device))
    return load_checkpoint(ckpt_path)[0]


def starting_point(args: Args, cfg: sgf.Config, vocab, ckpt_path: Path, device) -> tuple:
    """(model, optimizer, first iteration): new, or the checkpoint's on --resume, or another
    run's phase-1 state on --branch-from."""
    if not (args.resume or args.branch_from):
        model = sgf.ForesightPolicy(cfg, vocab).to(device)
        return model, make_optimizer(model, cfg), 0
    flag, path = ("--resume", ckpt_path) if args.resume else ("--branch-from", args.branch_from)
    try:
        saved, _, _, payload = load_checkpoint(path, device)
    except (FileNotFoundError, ValueError) as e:
        fail(f"{flag}: {e}")
    if args.resume:
        check_resume_matches(payload, cfg, vocab, args, ckpt_path)
        if "optimizer" not in payload:
            fail(f"--resume: {ckpt_path} holds weights only (no optimiser state); it cannot be resumed")
        model = saved
    else:
        check_branch_point(payload, cfg, vocab, args, args.branch_from)
        model = sgf.ForesightPolicy(cfg, vocab).to(device)  # this run's Config (its loss weights)
        model.load_state_dict(payload["model"])
    optimizer = make_optimizer(model, cfg)
    optimizer.load_state_dict(payload["optimizer"])
    return model, optimizer, int(payload["iteration"])


def training_data(args: Args, cfg: sgf.Config, vocab, task_names: list[str], ranks: Ranks) -> tuple[list, dict]:
    """The training demos in memory, and (rank 0) the un-augmented transitions whose accuracy is
    logged every --eval-every iterations: 'train' and, with --val-demos, 'val'."""
    demos = load_demos(ensure_demos(args, cfg, task_names, ranks), cfg)
    val_paths = ensure_demos(args, cfg, task_names, ranks, split="val", count=args.val_demos) if args.val_demos else {}
    accuracy_sets = {}
    if ranks.is_main:
        accuracy_sets["train"] = accuracy_batches(demos, cfg, vocab, limit=ACCURACY_TRANSITIONS)
        if val_paths:
            accuracy_sets["val"] = accuracy_batches(load_demos(val_paths, cfg), cfg, vocab)
    return demos, accuracy_sets


# ----------------------------------------------------------------------------------------------
# Arguments
# ----------------------------------------------------------------------------------------------

def arg(default, help: str, **argparse_options):
    """A dataclass field that carries its command-line help."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=dict(help=help, **argparse_options))
    return field(default=default, metadata=dict(help=help, **argparse_options))


@dataclass
class Args:
    tasks: str = arg("all", "comma-separated task names, 'all' (Table 1's ten, tasks.TASK_NAMES), 'table2' "
                            "(Table 2's six) or 'all16'")
    demos_per_task: int = arg(20, "expert demos per task (paper: 20)")
    iterations: int = arg(DEFAULT_ITERATIONS, "optimiser steps in all, both phases (paper: 300000)")
    seed: int = arg(0, "seeds model initialisation and every iteration's data and augmentation")
    out: str = arg("runs/default", "folder for checkpoint.pt, config.json and metrics.jsonl")
    resume: bool = arg(False, "continue from OUT/checkpoint.pt; the flags must match the original run")
    branch_from: str = arg("", "start this run from CHECKPOINT's phase-1 state (weights, optimiser, iteration) "
                               "instead of iteration 0; only phase 2's loss weights may differ, so the result "
                               "is the run from scratch, bit for bit (e.g. the PerAct-style baseline "
                               "--set lambda_cur=0 --set lambda_pre=0 from the reference's iteration 4000)",
                           metavar="CHECKPOINT")
    foresight_from: str = arg("", "run phase 3 only, on CHECKPOINT's finished phases 1-2: f_sem, f_action and f_reg "
                                  "are kept and f_predict is fit again from zero with this run's foresight settings "
                                  "(sgf.Config's residual_bound, foresight_*, lambda_still, lambda_flow), in minutes "
                                  "instead of the policy's hour", metavar="CHECKPOINT")
    device: str = arg("cpu", "'cpu' or 'cuda' (under torchrun each rank takes cuda:LOCAL_RANK)")
    cache: str = arg("cache/demos", "demo cache; missing demos are generated into it")
    workers: int = arg(2, "processes for demo generation")
    processes: int = arg(2, "data-parallel processes on this machine, one torch thread each (what torchrun "
                            "--nproc_per_node does; each takes batch_size / processes of every batch); 1 runs here")
    threads: int = arg(1, "torch threads; 1 is as fast as 2 for phase 1 on two cores and does not collapse when "
                          "anything else runs (2 threads under load: 3.2 -> 0.24 it/s)")
    log_every: int = arg(50, "iterations between progress lines and metrics.jsonl records")
    checkpoint_every: int = arg(250, "iterations between checkpoints (one is always written at the end)")
    stop_at: int = arg(0, "stop after this many iterations with a resumable checkpoint, as Ctrl-C does "
                          "(0: run to --iterations); the schedule stays that of --iterations")
    val_demos: int = arg(2, "held-out validation demos per task whose action accuracy is logged (0: none)")
    eval_every: int = arg(500, "iterations between accuracy measurements on training and validation transitions")
    overrides: list = arg([], "override a sgf.Config field, e.g. --set n_gaussians=512 (repeatable)",
                          flag="--set", action="append", metavar="KEY=VALUE")


def parse_args(argv: list[str] | None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_arguments(parser, dataclasses.fields(Args), {f.name: f.default if f.default is not dataclasses.MISSING
                                                     else f.default_factory() for f in dataclasses.fields(Args)})
    return Args(**vars(parser.parse_args(argv)))


def add_arguments(parser: argparse.ArgumentParser, fields, defaults: dict) -> None:
    """A flag for each dataclass field, from its metadata (help, and argparse options such as
    flag=, action=, type=): --name VALUE in the type of its default, a bool --name [on|off]."""
    for f in fields:
        options = dict(f.metadata)
        flag, help, default = options.pop("flag", "--" + f.name.replace("_", "-")), options.pop("help"), defaults[f.name]
        if isinstance(default, bool):  # the flag alone means on
            parser.add_argument(flag, dest=f.name, type=on_off, nargs="?", const=True, default=default,
                                metavar="on|off", help=help + "; the flag alone means on", **options)
        elif isinstance(default, list):
            parser.add_argument(flag, dest=f.name, default=default, help=help, **options)
        else:
            parser.add_argument(flag, dest=f.name, type=options.pop("type", type(default)), default=default,
                                help=help, **options)


def on_off(text: str) -> bool:
    """'on' / 'off' (or true/false, yes/no, 1/0) -> bool; anything else is an error."""
    value = {"on": True, "true": True, "yes": True, "1": True, "off": False, "false": False, "no": False,
             "0": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return value


def fail(message: str) -> None:
    """Stop with a clear message and a non-zero exit status (2, as argparse does)."""
    print(f"train.py: error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def parse_tasks(spec: str) -> list[str]:
    try:
        return tasks.resolve_tasks(spec)
    except ValueError as e:
        fail(str(e))


def parse_override_value(text: str, current):
    """A --set value as JSON (3, 0.5, true, [0, 1]) or else a bare string, checked against the
    type of the field's default."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    kind = type(current)
    if kind is float and type(value) is int:
        return float(value)
    if kind is tuple and type(value) is list:
        return tuple(value)
    if type(value) is not kind:
        raise ValueError(f"expected {kind.__name__}, got {text!r}")
    return value


def make_config(args: Args) -> sgf.Config:
    """sgf.Config defaults, then each --set KEY=VALUE, then --iterations (which scales phase 3's
    steps and rollouts too, unless --set gives them)."""
    cfg = sgf.Config()
    changes = {}
    for item in args.overrides:
        key, sep, text = item.partition("=")
        if not sep or not hasattr(cfg, key):
            fail(f"--set {item!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(dataclasses.asdict(cfg)))}")
        try:
            changes[key] = parse_override_value(text, getattr(cfg, key))
        except ValueError as e:
            fail(f"--set {item!r}: {e}")
    if "iterations" in changes:
        fail("set the number of iterations with --iterations, not --set")
    if args.iterations < 1:
        fail(f"--iterations must be at least 1, got {args.iterations}")
    changes["iterations"] = args.iterations
    for key in ("foresight_iterations", "foresight_rollouts"):  # phase 3 keeps the default run's proportions
        if key not in changes and getattr(cfg, key):
            changes[key] = max(1, round(getattr(cfg, key) * args.iterations / DEFAULT_ITERATIONS))
    try:
        cfg = dataclasses.replace(cfg, **changes)
    except ValueError as e:
        fail(f"--set: {e}")
    if cfg.bfloat16 and not has_bfloat16_units(args.device):
        if os.environ.get(LAUNCHED_ENV) != "1" and os.environ.get("RANK", "0") == "0":  # one line a run, not a rank
            print(f"bfloat16: no bfloat16 units on this {args.device} (it would run slower), training in float32",
                  flush=True)
        cfg = dataclasses.replace(cfg, bfloat16=False)
    return cfg


def check_args(args: Args, cfg: sgf.Config) -> None:
    if args.demos_per_task < 1:
        fail(f"--demos-per-task must be at least 1, got {args.demos_per_task}")
    if args.stop_at < 0:
        fail(f"--stop-at must be at least 0, got {args.stop_at}")
    if args.log_every < 1 or args.checkpoint_every < 1:
        fail("--log-every and --checkpoint-every must be at least 1")
    if args.threads < 1:
        fail(f"--threads must be at least 1, got {args.threads}")
    if args.device not in ("cpu", "cuda"):
        fail(f"--device must be 'cpu' or 'cuda', got {args.device!r}")
    if args.device == "cuda" and not torch.cuda.is_available():
        fail("--device cuda was asked for but torch.cuda.is_available() is False")
    if args.processes < 1:
        fail(f"--processes must be at least 1, got {args.processes}")
    if cfg.batch_size % args.processes:
        fail(f"batch_size {cfg.batch_size} does not split over {args.processes} processes; "
             f"use --set batch_size=<a multiple of {args.processes}>")


# ----------------------------------------------------------------------------------------------
# Seeding: the only places that seed anything
# ----------------------------------------------------------------------------------------------

def seed_everything(seed: int) -> None:
    """Seeds model initialisation (and numpy/random for any library that uses them)."""
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def iteration_seed(seed: int, iteration: int) -> int:
    """The one seed behind iteration `iteration`: its batch, its augmentation, its dropout."""
    return seed * SEED_STRIDE + iteration


def seed_iteration(seed: int, iteration: int, rank: int) -> torch.Generator:
    """A generator for the data of iteration i (the same on every rank), and the global torch
    RNG reseeded per rank for anything random inside the model. Both depend on (seed, i) only,
    which is what makes --resume exact."""
    torch.manual_seed(iteration_seed(seed, iteration) * SEED_STRIDE + rank)
    return torch.Generator().manual_seed(iteration_seed(seed, iteration))


# ----------------------------------------------------------------------------------------------
# Demos: generate what is missing, then hold every demo in memory
# ----------------------------------------------------------------------------------------------

def demo_paths(args: Args, task_names: list[str], split: str = "train", count: int | None = None) -> dict[str, list[str]]:
    count = args.demos_per_task if count is None else count
    return {t: sorted(tasks.list_demos(args.cache, [t], split))[:count] for t in task_names}


def ensure_demos(args: Args, cfg: sgf.Config, task_names: list[str], ranks: Ranks, split: str = "train",
                 count: int | None = None) -> dict[str, list[str]]:
    """Rank 0 generates the demos the cache lacks or cannot read; every rank then lists the same files."""
    count = args.demos_per_task if count is None else count
    if ranks.is_main:
        short = [t for t, paths in demo_paths(args, task_names, split, count).items()
                 if len(paths) < count or any(tasks.demo_problem(p) for p in paths)]  # generate_demos names each broken file
        if short:
            print(f"generating {split} demos for {', '.join(short)} into {args.cache} ...", flush=True)
            start, threads = time.time(), torch.get_num_threads()
            counts = tasks.generate_demos(short, count, args.cache, split=split,
                                          workers=args.workers, image_size=cfg.image_size,
                                          n_views=cfg.n_views)
            torch.set_num_threads(threads)  # with workers=1 the demo worker runs here and pins torch to 1 thread
            print(f"  {counts.get('kept', 0)} kept, {counts.get('dropped', 0)} dropped (expert failed), "
                  f"{counts.get('skipped', 0)} already cached; {time.time() - start:.0f} s", flush=True)
    barrier(ranks)
    paths = demo_paths(args, task_names, split, count)
    empty = [t for t, p in paths.items() if not p]
    if empty:
        fail(f"no {split} demos for {', '.join(empty)} in {args.cache} after generation "
             f"(did the expert fail on every seed? see tasks.generate_demos' counts above)")
    for t, p in paths.items():
        if len(p) < count and ranks.is_main:
            print(f"warning: {t} has {len(p)} {split} demos, fewer than the {count} asked for", flush=True)
    return paths


def load_demos(paths: dict[str, list[str]], cfg: sgf.Config) -> list[dict]:
    demos = []
    for path in (p for task in sorted(paths) for p in paths[task]):
        try:
            demos.append(tasks.load_demo(path))
        except tasks.BrokenDemo as e:  # one generate_demos could not write again (its name is not a seed's)
            fail(str(e))
        check_demo_fits(demos[-1], cfg, path)
    return demos


def check_demo_fits(demo: dict, cfg: sgf.Config, path: str) -> None:
    """A cache made at another image size or with fewer views cannot feed this config."""
    frames, views, height, width = demo["rgb"].shape[:4]  # [K+1, 1 + M, H, W, 3]
    if (height, width) != (cfg.image_size, cfg.image_size) or views < 1 + cfg.n_views:
        fail(f"{path} holds {height}x{width} images from {views} cameras, but this config needs "
             f"{cfg.image_size}x{cfg.image_size} and 1 + {cfg.n_views}; pass a --cache for these sizes")


# ----------------------------------------------------------------------------------------------
# Distributed setup: torchrun sets WORLD_SIZE, RANK and LOCAL_RANK; without them this is one process
# ----------------------------------------------------------------------------------------------

@dataclass
class Ranks:
    """Which data-parallel process this is, of how many."""
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_kind: str) -> Ranks:
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Ranks()
    ranks = Ranks(rank=int(os.environ["RANK"]), local_rank=int(os.environ.get("LOCAL_RANK", "0")),
                  world_size=world_size)
    if device_kind == "cuda":
        torch.cuda.set_device(ranks.local_rank)
    else:  # share the cores between the ranks on this machine instead of oversubscribing them
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world_size))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
    dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")
    return ranks


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_ranks(argv: list[str], n: int) -> int:
    """Run this script as n data-parallel ranks on this machine, as `torchrun --nproc_per_node n`
    would, and wait for them. Returns their exit code (the first that is not 0). The ranks have a
    process group of their own, so a Ctrl-C reaches them once, forwarded from here: they finish
    the iteration and checkpoint; a second Ctrl-C aborts them. If one rank fails, the others stop."""
    env = {**os.environ, LAUNCHED_ENV: "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
           "WORLD_SIZE": str(n), "LOCAL_WORLD_SIZE": str(n)}
    processes = [subprocess.Popen([sys.executable, os.path.abspath(__file__), *argv], start_new_session=True,
                                  env={**env, "RANK": str(r), "LOCAL_RANK": str(r)}) for r in range(n)]

    def forward(signum, frame):
        for p in processes:
            if p.poll() is None:
                p.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while any(p.poll() is None for p in processes):
            failed = [p for p in processes if p.poll() not in (None, 0, EXIT_INTERRUPTED)]  # 130: stopped, checkpointing
            if failed:  # a rank that died leaves the others waiting in an all-reduce
                for p in processes:
                    if p.poll() is None:
                        p.kill()
            time.sleep(0.2)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return next((p.returncode for p in processes if p.returncode != 0), 0)


def has_bfloat16_units(device_kind: str) -> bool:
    """Whether bfloat16 arithmetic is native here: on a CPU without AVX512-BF16 or AMX, autocast
    emulates it and a step gets slower, not faster."""
    if device_kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def pick_device(args: Args, ranks: Ranks) -> torch.device:
    if args.device == "cuda":
        return torch.device("cuda", ranks.local_rank if ranks.enabled else torch.cuda.current_device())
    return torch.device("cpu")


def barrier(ranks: Ranks) -> None:
    if ranks.enabled:
        dist.barrier()


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------

def atomic_write(path: Path, write) -> None:
    """write(tmp_path), then rename over `path`: a reader sees the old file or the new one, never half."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(path: Path, model, optimizer, iteration: int, cfg, vocab, args: Args) -> None:
    payload = dict(model=model.state_dict(), optimizer=optimizer.state_dict(), iteration=iteration,
                   config=dataclasses.asdict(cfg), vocab=list(vocab.words), args=dataclasses.asdict(args),
                   threads=torch.get_num_threads())
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


def export_weights(checkpoint: Path, weights: Path) -> None:
    """Write the checkpoint without its optimiser state (weights only, loadable by
    load_checkpoint and evaluate.py, not resumable)."""
    payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
    payload.pop("optimizer", None)
    atomic_write(weights, lambda tmp: torch.save(payload, tmp))


def export_and_report(checkpoint: Path) -> None:
    """A finished run's last step: weights.pt beside the checkpoint, and where both are."""
    export_weights(checkpoint, checkpoint.parent / WEIGHTS_NAME)
    print(f"done: {checkpoint} (resumable) and {checkpoint.parent / WEIGHTS_NAME} (weights only, for evaluate.py)",
          flush=True)


def load_checkpoint(path, device="cpu"):
    """(model, cfg, vocab, payload) from a train.py checkpoint; FileNotFoundError if it is missing,
    ValueError if it is unreadable, incomplete or does not fit this sgf.ForesightPolicy."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises several types for a truncated or foreign file
        raise ValueError(f"{path} is not a readable checkpoint: {type(e).__name__}: {e}") from e
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(payload, dict) or k not in payload]
    if missing:
        raise ValueError(f"{path} is not a train.py checkpoint: missing {missing}")
    try:
        cfg = sgf.Config(**payload["config"])
        vocab = sgf.Vocabulary(list(payload["vocab"]))
        model = sgf.ForesightPolicy(cfg, vocab).to(device)
        model.load_state_dict(payload["model"])
    except (TypeError, RuntimeError, ValueError) as e:
        raise ValueError(f"{path} does not match this version of sgf.ForesightPolicy: {e}") from e
    return model, cfg, vocab, payload


_MODELS = {}  # per process: (checkpoint path, device) -> (model, cfg, vocab)


def cached_model(checkpoint: str, device: str = "cpu") -> tuple:
    """(model in eval mode, cfg, vocab) of a checkpoint, loaded once per process (an episode
    worker's first load also pins it to one torch thread: each worker is one core)."""
    if (checkpoint, device) not in _MODELS:
        torch.set_num_threads(1)
        model, cfg, vocab, _ = load_checkpoint(checkpoint, device=device)
        _MODELS[checkpoint, device] = (model.eval(), cfg, vocab)
    return _MODELS[checkpoint, device]


def comparable(record: dict) -> dict:
    """JSON round trip, so that tuples and lists (checkpoint vs command line) compare equal."""
    return json.loads(json.dumps(record))


RUN_DEFINING_ARGS = ("tasks", "demos_per_task", "seed")


def settings_diffs(payload: dict, cfg: sgf.Config, vocab, args: Args, ignore=()) -> list[str]:
    """How a checkpoint's run differs from this one: Config fields (but `ignore`), the
    run-defining arguments and the vocabulary, one line each."""
    saved_cfg, want_cfg = comparable(payload["config"]), comparable(dataclasses.asdict(cfg))
    diffs = [f"{k}: checkpoint {saved_cfg.get(k)!r}, now {want_cfg.get(k)!r}"
             for k in sorted(set(saved_cfg) | set(want_cfg)) if saved_cfg.get(k) != want_cfg.get(k) and k not in ignore]
    diffs += [f"--{k.replace('_', '-')}: checkpoint {payload['args'].get(k)!r}, now {getattr(args, k)!r}"
              for k in RUN_DEFINING_ARGS if payload["args"].get(k) != getattr(args, k)]
    if list(payload["vocab"]) != list(vocab.words):
        diffs.append("instruction vocabulary differs from tasks.instruction_vocabulary()")
    return diffs


def check_resume_matches(payload: dict, cfg: sgf.Config, vocab, args: Args, path: Path) -> None:
    """Resuming continues the same run: same Config, vocabulary, tasks, demos and seed."""
    diffs = settings_diffs(payload, cfg, vocab, args)
    if diffs:
        fail(f"--resume: {path} was trained with different settings; pass the original flags "
             f"(or use another --out):\n  " + "\n  ".join(diffs))
    if payload.get("threads", torch.get_num_threads()) != torch.get_num_threads():
        print(f"warning: the checkpoint was written with {payload['threads']} torch threads and this run has "
              f"{torch.get_num_threads()}; CPU results are bitwise repeatable only at the same thread count",
              flush=True)


def out_folder_problem(out: Path) -> str | None:
    """Why `out` cannot become an output folder (the nearest part of it that exists is a file,
    or is not writable), or None."""
    out = Path(os.path.abspath(out))
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        return f"{existing} is a file, not a folder"
    if existing is not None and not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def prepare_out(args: Args) -> Path:
    """Refuse to overwrite an earlier run unless asked to resume it."""
    out = Path(args.out)
    path = out / CHECKPOINT_NAME
    problem = out_folder_problem(out)
    if problem:
        fail(f"--out {args.out}: {problem}")
    if path.exists() and not args.resume:
        fail(f"{path} already exists; pass --resume to continue that run or --out for a new one")
    if args.resume and not path.is_file():
        fail(f"--resume: no checkpoint at {path}")
    if args.resume and args.branch_from:
        fail("--resume and --branch-from: give one (--resume continues OUT's own run)")
    return path


# ----------------------------------------------------------------------------------------------
# Logging: config.json once, metrics.jsonl one line per logged iteration, a progress line
# ----------------------------------------------------------------------------------------------

def write_config(out: Path, cfg, vocab, args: Args, ranks: Ranks) -> None:
    record = dict(config=dataclasses.asdict(cfg), args=dataclasses.asdict(args), vocab=list(vocab.words),
                  world_size=ranks.world_size, threads=torch.get_num_threads(), torch=torch.__version__)
    atomic_write(out / "config.json", lambda tmp: tmp.write_text(json.dumps(record, indent=2) + "\n"))


def open_metrics(out: Path, start_iteration: int):
    """metrics.jsonl, cut back to the checkpoint's iteration on resume so no record appears twice."""
    path = out / "metrics.jsonl"
    kept = []
    if start_iteration > 0 and path.exists():
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["iteration"] <= start_iteration:
                    kept.append(line + "\n")
            except (json.JSONDecodeError, KeyError):  # a line cut short by a crash
                continue
    atomic_write(path, lambda tmp: tmp.write_text("".join(kept)))
    return open(path, "a", buffering=1)


def mean_over_ranks(values: dict[str, torch.Tensor], ranks: Ranks) -> dict[str, float]:
    if ranks.enabled:
        names = sorted(values)
        stacked = torch.stack([values[k].float() for k in names])
        dist.all_reduce(stacked)
        return {k: float(v) / ranks.world_size for k, v in zip(names, stacked)}
    return {k: float(v) for k, v in values.items()}


def progress_line(record: dict) -> str:
    losses = " ".join(f"{k} {record['loss_' + k]:.4f}" for k in record_losses(record))
    eta = round(record["eta_s"])
    accuracy = "".join(f" | {name} voxel<=1 {100 * record[name + '_trans_1']:.0f}% rot<=1 {100 * record[name + '_rot_1']:.0f}%"
                       for name in ("train", "val") if name + "_trans_1" in record)
    return (f"it {record['iteration']:>6}/{record['iterations']} | phase {record['phase']} | {losses} | "
            f"lr {record['lr']:.2e} | {record['it_per_s']:.2f} it/s | ETA {eta // 60}m{eta % 60:02d}s{accuracy}")


def record_losses(record: dict) -> list[str]:
    """Loss names, Eq. (11)'s total and its terms first, then the four action terms."""
    names = [k[len("loss_"):] for k in record if k.startswith("loss_")]
    first = [n for n in ("total", "action", "cur", "pre") if n in names]
    return first + [n for n in names if n not in first]


# ----------------------------------------------------------------------------------------------
# Ctrl-C: finish the iteration, checkpoint, exit (a second Ctrl-C stops at once)
# ----------------------------------------------------------------------------------------------

class StopRequest:
    """SIGINT/SIGTERM set a flag that the loop checks between iterations, so a checkpoint never
    holds a half-applied optimiser step. Under torchrun the ranks agree on the flag each step."""

    def __init__(self):
        self.requested = False
        self.previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self.handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def handle(self, signum, frame):
        print("\ninterrupt: stopping after this iteration (Ctrl-C again to abort without a checkpoint)",
              file=sys.stderr, flush=True)
        self.requested = True
        signal.signal(signum, self.previous[signum])

    def agreed(self, ranks: Ranks, device: torch.device) -> bool:
        if not ranks.enabled:
            return self.requested
        flag = torch.tensor([float(self.requested)], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())


# ----------------------------------------------------------------------------------------------
# Starting from another run: --branch-from (the PerAct-style row, from phase 1) and --foresight-from
# (phase 3 alone, for the foresight probes)
# ----------------------------------------------------------------------------------------------

def foresight_from_main(args: Args, cfg: sgf.Config, vocab, task_names: list[str], ckpt_path: Path) -> nn.Module:
    """--foresight-from CHECKPOINT: phase 3 alone on another run's finished phases 1-2, into --out
    (with that run's metrics of phases 1-2 copied beside it, when its folder has them)."""
    source = Path(args.foresight_from)
    try:
        _, _, _, payload = load_checkpoint(source)
    except (FileNotFoundError, ValueError) as e:
        fail(f"--foresight-from: {e}")
    diffs = settings_diffs(payload, cfg, vocab, args, ignore=PHASE3_FIELDS)
    if diffs:
        fail(f"--foresight-from {source}: it was trained with other settings than phase 3's:\n  " + "\n  ".join(diffs))
    if int(payload["iteration"]) < cfg.iterations:
        fail(f"--foresight-from {source}: its iteration {payload['iteration']} has not finished phases 1-2 "
             f"({cfg.iterations})")
    if args.resume or args.branch_from:
        fail("--foresight-from runs phase 3 alone; it takes neither --resume nor --branch-from")
    device = torch.device(args.device)
    ckpt_path.parent.mkdir(parents=True, exist_ok=True)
    write_config(ckpt_path.parent, cfg, vocab, args, Ranks())
    done = [line for line in (source.parent / "metrics.jsonl").read_text().splitlines()
            if json.loads(line)["iteration"] <= cfg.iterations] if (source.parent / "metrics.jsonl").is_file() else []
    atomic_write(ckpt_path.parent / "metrics.jsonl", lambda tmp: tmp.write_text("".join(l + "\n" for l in done)))
    atomic_write(ckpt_path, lambda tmp: torch.save({**payload, "iteration": cfg.iterations}, tmp))
    return run_phase3(args, cfg, vocab, task_names, ckpt_path, device)


PHASE2_ONLY_FIELDS = ("lambda_cur", "lambda_pre", "lambda_sem", "lambda_p")  # no effect on phase 1


def check_branch_point(payload: dict, cfg: sgf.Config, vocab, args: Args, path: str) -> None:
    """--branch-from: the checkpoint is this run's own phase 1, so that branching from it gives
    the run from scratch exactly: same Config but phase 2's loss weights, same vocabulary, tasks,
    demos and seed, and an iteration inside phase 1."""
    diffs = settings_diffs(payload, cfg, vocab, args, ignore=PHASE2_ONLY_FIELDS)
    if diffs:
        fail(f"--branch-from {path}: it was trained with other settings than phase 2's loss weights:\n  "
             + "\n  ".join(diffs))
    if "optimizer" not in payload:
        fail(f"--branch-from {path}: it holds weights only (no optimiser state)")
    if int(payload["iteration"]) > round(cfg.phase1_fraction * cfg.iterations):
        fail(f"--branch-from {path}: its iteration {payload['iteration']} is past phase 1 "
             f"(which ends at {round(cfg.phase1_fraction * cfg.iterations)})")


if __name__ == "__main__":
    main()

