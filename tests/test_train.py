"""train.py at tiny budgets: LAMB against a hand computation, exact resume (after a crash and after
Ctrl-C), two-process DDP, a subprocess smoke run, and bad input that must stop before it overwrites
anything."""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

import tasks
import train
from run_scripts import TINY, run_until_stopped, wait_or_stop  # TINY: a model small enough for a few steps a second on two cores

ROOT = Path(__file__).resolve().parent.parent

PHASE3 = 2  # TINY's phase-3 steps
TASK = tasks.TASK_NAMES[0]


def tiny_argv(cache: Path, out: Path, iterations: int = 4, *extra: str) -> list[str]:
    argv = ["--tasks", TASK, "--demos-per-task", "2", "--iterations", str(iterations), "--seed", "3",
            "--cache", str(cache), "--out", str(out), "--log-every", "1", "--checkpoint-every", "2",
            "--workers", "1", "--processes", "1"]
    for item in TINY:
        argv += ["--set", item]
    return argv + list(extra)


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> Path:
    """Two demos of one task at the tiny sizes, generated once per test session."""
    path = tmp_path_factory.mktemp("demos")
    threads = torch.get_num_threads()
    tasks.generate_demos([TASK], 2, str(path), split="train", workers=1, image_size=16, n_views=1)
    torch.set_num_threads(threads)  # the in-process demo worker pins torch to one thread
    assert len(tasks.list_demos(str(path), [TASK], "train")) == 2
    return path


@pytest.fixture(scope="session")
def finished_run(cache, tmp_path_factory) -> Path:
    """A completed 4-iteration run, for the tests that only read or try to overwrite one."""
    out = tmp_path_factory.mktemp("run") / "out"
    train.main(tiny_argv(cache, out))
    return out


@pytest.fixture(scope="session")
def launched_run(cache, tmp_path_factory) -> tuple[Path, dict]:
    """The same 4-iteration run started as two ranks by --processes 2 (phase 3 in the launching
    process), and the state dict main() returned, for the tests that compare against one."""
    out = tmp_path_factory.mktemp("launched") / "out"
    model = train.main(tiny_argv(cache, out, 4, "--processes", "2"))
    return out, model.state_dict()


def losses(out: Path) -> list[dict]:
    """metrics.jsonl without its timing fields."""
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k not in ("it_per_s", "eta_s", "elapsed_s")} for row in rows]


def snapshot(folder: Path) -> dict:
    """Every file's bytes and mtime, to prove a refused command touched nothing."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def expect_refusal(argv: list[str], capsys, *phrases: str) -> str:
    with pytest.raises(SystemExit) as stop:
        train.main(argv)
    assert stop.value.code not in (0, None)
    err = capsys.readouterr().err
    for phrase in phrases:
        assert phrase in err, err
    return err


# ----------------------------------------------------------------------------------------------
# LAMB and the schedule
# ----------------------------------------------------------------------------------------------

def test_lamb_first_step_matches_hand_computation():
    w = torch.nn.Parameter(torch.tensor([3.0, 4.0], dtype=torch.float64))
    zero = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))  # ||w|| = 0 -> trust ratio 1
    w.grad = torch.tensor([1.0, -2.0], dtype=torch.float64)
    zero.grad = torch.tensor([0.5, 0.0], dtype=torch.float64)
    lr, wd, eps = 0.1, 0.01, 1e-6
    train.Lamb([w, zero], lr=lr, eps=eps, weight_decay=wd).step()

    # Step 1: m_hat = g and v_hat = g^2 after bias correction, so r = g / (|g| + eps).
    r = [1.0 / (1.0 + eps) + wd * 3.0, -2.0 / (2.0 + eps) + wd * 4.0]
    trust = 5.0 / math.hypot(*r)  # ||w|| = 5
    assert w.detach().tolist() == pytest.approx([3.0 - lr * trust * r[0], 4.0 - lr * trust * r[1]], rel=1e-12)
    assert zero.detach().tolist() == pytest.approx([-lr * 0.5 / (0.5 + eps), 0.0], rel=1e-12)


def test_lamb_second_step_uses_bias_corrected_moments():
    w = torch.nn.Parameter(torch.tensor([2.0], dtype=torch.float64))
    opt = train.Lamb([w], lr=0.01, betas=(0.9, 0.999), eps=0.0)
    for g in (1.0, 3.0):
        w.grad = torch.tensor([g], dtype=torch.float64)
        before = float(w.detach())
        opt.step()
    m = (0.9 * 0.1 * 1.0 + 0.1 * 3.0) / (1 - 0.9 ** 2)
    v = (0.999 * 0.001 * 1.0 + 0.001 * 9.0) / (1 - 0.999 ** 2)
    r = m / math.sqrt(v)
    assert float(w.detach()) == pytest.approx(before - 0.01 * (abs(before) / abs(r)) * r, rel=1e-12)


def test_lamb_clamps_the_trust_ratio_and_its_plain_group_takes_adam_steps():
    big = torch.nn.Parameter(torch.tensor([300.0, 400.0], dtype=torch.float64))  # ||w|| = 500
    plain = torch.nn.Parameter(torch.tensor([3.0, 4.0], dtype=torch.float64))
    big.grad = torch.tensor([1.0, -1.0], dtype=torch.float64)
    plain.grad = torch.tensor([2.0, -0.5], dtype=torch.float64)
    lr, eps = 0.01, 1e-6
    train.Lamb([dict(params=[big]), dict(params=[plain], trust=False)], lr=lr, eps=eps, max_trust=10.0).step()
    r = [1.0 / (1.0 + eps), -1.0 / (1.0 + eps)]  # first step: g / (|g| + eps)
    assert big.detach().tolist() == pytest.approx([300.0 - lr * 10.0 * r[0], 400.0 - lr * 10.0 * r[1]], rel=1e-12)
    assert plain.detach().tolist() == pytest.approx([3.0 - lr * 2.0 / (2.0 + eps), 4.0 + lr * 0.5 / (0.5 + eps)], rel=1e-12)


def test_trust_ratio_covers_conv_and_linear_weights_only():
    """Biases, norms, embeddings, positions, latents and f_predict's zero-initialised last layer
    take plain steps; every parameter is in exactly one group."""
    policy = train.sgf.ForesightPolicy(train.sgf.Config(), train.sgf.Vocabulary(["a b"]))
    adapted, plain = train.trust_ratio_split(policy)
    ids = lambda ps: {id(p) for p in ps}
    assert ids(adapted).isdisjoint(ids(plain)) and len(adapted) + len(plain) == len(list(policy.parameters()))
    assert all(p.ndim >= 2 for p in adapted)
    for p in (policy.f_predict.mlp[-1].weight, policy.f_action.language.embed.weight, policy.f_action.latents,
              policy.f_action.patch_position, policy.f_action.encode.norm_q.weight, policy.f_sem.stem[0].bias):
        assert id(p) in ids(plain)
    assert id(policy.f_sem.stem[0].weight) in ids(adapted) and id(policy.f_predict.mlp[0].weight) in ids(adapted)


def test_zero_initialised_predictor_layer_grows_under_the_default_optimizer():
    """Under a trust ratio on every tensor, f_predict's zero-initialised last layer stayed at norm
    ~0.01 for a whole run; with it in the plain group, a steady gradient grows it at Adam's pace."""
    cfg = train.sgf.Config()
    policy = train.sgf.ForesightPolicy(cfg, train.sgf.Vocabulary(["a b"]))
    opt = train.make_optimizer(policy, cfg)
    w = policy.f_predict.mlp[-1].weight
    for _ in range(200):
        opt.zero_grad()
        w.grad = torch.ones_like(w)
        opt.step()
    assert w.norm().item() > 0.5 * 200 * cfg.lr * math.sqrt(w.numel())  # ~ lr per element per step


def test_schedule_warms_up_then_decays_and_phases():
    assert train.lr_at(5e-4, 0, 100) == 5e-4
    assert train.lr_at(5e-4, 50, 100) == pytest.approx(2.5e-4)
    assert train.lr_at(5e-4, 100, 100) == pytest.approx(0.0, abs=1e-20)
    assert [train.lr_at(1.0, i, 110, warmup=10) for i in (0, 4, 9)] == pytest.approx([0.1, 0.5, 1.0])
    assert train.lr_at(1.0, 10, 110, warmup=10) == 1.0 and train.lr_at(1.0, 60, 110, warmup=10) == pytest.approx(0.5)
    cfg = train.sgf.Config(iterations=300_000, phase1_fraction=0.01)
    assert [train.phase_of(i, cfg) for i in (0, 2999, 3000)] == [1, 1, 2]  # paper: 3000 of 300k


def test_iteration_data_depends_only_on_seed_and_iteration():
    a = torch.randint(1000, (4,), generator=train.seed_iteration(7, 12, rank=0))
    torch.rand(100)  # whatever ran before must not matter
    b = torch.randint(1000, (4,), generator=train.seed_iteration(7, 12, rank=1))
    c = torch.randint(1000, (4,), generator=train.seed_iteration(7, 13, rank=0))
    assert torch.equal(a, b) and not torch.equal(a, c)


# ----------------------------------------------------------------------------------------------
# Exact resume
# ----------------------------------------------------------------------------------------------

def interrupt_at(monkeypatch, call: int, how: str):
    """Make train_step fail on its `call`-th call: a crash (RuntimeError before the step) or a
    Ctrl-C (SIGINT delivered while the step runs)."""
    real, calls = train.train_step, {"n": 0}

    def step(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call and how == "crash":
            raise RuntimeError("simulated crash")
        if calls["n"] == call and how == "sigint":
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "train_step", step)


def test_resume_after_crash_and_ctrl_c_equals_uninterrupted_run(cache, tmp_path, monkeypatch):
    n = 6
    straight = train.main(tiny_argv(cache, tmp_path / "straight", n))

    out = tmp_path / "pieces"
    with monkeypatch.context() as m:  # crash in iteration 4: checkpoint 2, metrics 1..3 on disk
        interrupt_at(m, 4, "crash")
        with pytest.raises(RuntimeError, match="simulated crash"):
            train.main(tiny_argv(cache, out, n))
    assert [r["iteration"] for r in losses(out)] == [1, 2, 3]
    with monkeypatch.context() as m:  # Ctrl-C in the 2nd resumed step (iteration 4): checkpoint 4
        interrupt_at(m, 2, "sigint")
        with pytest.raises(SystemExit) as stop:
            train.main(tiny_argv(cache, out, n, "--resume"))
        assert stop.value.code == train.EXIT_INTERRUPTED
    assert torch.load(out / "checkpoint.pt", weights_only=True)["iteration"] == 4
    resumed = train.main(tiny_argv(cache, out, n, "--resume"))

    assert losses(out) == losses(tmp_path / "straight")  # bitwise: same floats, no duplicates
    assert [r["phase"] for r in losses(out)] == [1, 1, 1, 2, 2, 2] + [3] * PHASE3
    for (name, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name


# ----------------------------------------------------------------------------------------------
# Phase 3: f_predict alone on the frozen features
# ----------------------------------------------------------------------------------------------

NO_PHASE3 = ["--set", "foresight_iterations=0"]


def same_weights(a: dict, b: dict, f_predict: bool) -> bool:
    """Are the two state dicts equal on f_predict's tensors (f_predict=True) or on all the others?"""
    keys = [k for k in a if k.startswith("f_predict.") == f_predict]
    return bool(keys) and all(torch.equal(a[k], b[k]) for k in keys)


def test_phase_3_fits_f_predict_alone_after_phases_1_and_2(cache, finished_run, tmp_path):
    """The finished run = the same run without phase 3, then phase 3: every other weight is
    untouched, f_predict is new, the checkpoint counts the phase-3 steps and metrics.jsonl ends
    with their records."""
    without = train.main(tiny_argv(cache, tmp_path / "without", 4, *NO_PHASE3)).state_dict()
    payload = torch.load(finished_run / "checkpoint.pt", weights_only=True)
    assert payload["iteration"] == 4 + PHASE3
    assert same_weights(payload["model"], without, f_predict=False)
    assert not same_weights(payload["model"], without, f_predict=True)
    rows = losses(finished_run)
    assert [(r["iteration"], r["phase"]) for r in rows[-PHASE3:]] == [(5, 3), (6, 3)]
    assert all(math.isfinite(r["loss_fit"]) and r["loss_fit"] >= 0 for r in rows[-PHASE3:])
    assert losses(tmp_path / "without") == rows[:-PHASE3]  # phases 1-2 are those of the run without phase 3
    weights = torch.load(finished_run / train.WEIGHTS_NAME, weights_only=True)
    assert weights["iteration"] == 4 + PHASE3 and same_weights(weights["model"], payload["model"], f_predict=True)


def test_foresight_from_refits_f_predict_on_another_runs_phases_1_and_2(cache, finished_run, tmp_path):
    """--foresight-from with other phase-3 settings: phases 1-2 (weights, metrics) are the
    source's, f_predict is fit again and differs."""
    source = train.main(tiny_argv(cache, tmp_path / "source", 4, *NO_PHASE3)).state_dict()
    out = tmp_path / "refit"
    refit = train.main(tiny_argv(cache, out, 4, "--set", "lambda_still=5.0", "--set", "residual_bound=0.002",
                                 "--foresight-from", str(tmp_path / "source" / "checkpoint.pt"))).state_dict()
    assert same_weights(refit, source, f_predict=False)
    assert not same_weights(refit, source, f_predict=True)
    finished = torch.load(finished_run / "checkpoint.pt", weights_only=True)["model"]
    assert not same_weights(refit, finished, f_predict=True)  # its own phase-3 settings
    assert losses(out)[:-PHASE3] == losses(tmp_path / "source")
    assert json.loads((out / "config.json").read_text())["config"]["lambda_still"] == 5.0


@pytest.mark.parametrize("extra, phrase", [
    (["--set", "n_gaussians=64"], "n_gaussians"),  # not a phase-3 setting
    (["--seed", "4"], "--seed"),
])
def test_foresight_from_another_recipe_is_refused(cache, finished_run, tmp_path, capsys, extra, phrase):
    argv = tiny_argv(cache, tmp_path / "r", 4, "--foresight-from", str(finished_run / "checkpoint.pt"))
    expect_refusal(argv + extra, capsys, phrase)
    assert not (tmp_path / "r").exists()


def test_foresight_from_an_unfinished_run_is_refused(cache, tmp_path, capsys):
    train.main(tiny_argv(cache, tmp_path / "half", 4, "--stop-at", "2"))
    expect_refusal(tiny_argv(cache, tmp_path / "r", 4, "--foresight-from", str(tmp_path / "half" / "checkpoint.pt")),
                   capsys, "has not finished phases 1-2")


def test_ctrl_c_in_phase_3_keeps_phases_1_and_2_and_resume_finishes_the_run(cache, finished_run, tmp_path, monkeypatch):
    out = tmp_path / "stopped"
    real, calls = train.phase3_losses, {"n": 0}

    def losses_then_sigint(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(train, "phase3_losses", losses_then_sigint)
        with pytest.raises(SystemExit) as stop:
            train.main(tiny_argv(cache, out, 4))
        assert stop.value.code == train.EXIT_INTERRUPTED
    assert torch.load(out / "checkpoint.pt", weights_only=True)["iteration"] == 4
    assert [r["phase"] for r in losses(out)] == [1, 1, 2, 2]
    resumed = train.main(tiny_argv(cache, out, 4, "--resume")).state_dict()
    assert losses(out) == losses(finished_run)
    finished = torch.load(finished_run / "checkpoint.pt", weights_only=True)["model"]
    assert same_weights(resumed, finished, f_predict=False) and same_weights(resumed, finished, f_predict=True)


BASELINE = ["--set", "lambda_cur=0", "--set", "lambda_pre=0"]  # PerAct-style: l_action only


def test_branching_from_phase_1_equals_the_run_from_scratch(cache, tmp_path):
    """The PerAct-style baseline branched from the full model's phase-1 checkpoint is the
    baseline trained from scratch, bit for bit; its phase 2 is l_action alone."""
    n = 6  # TINY: phase 1 is iterations 1-3
    straight = train.main(tiny_argv(cache, tmp_path / "straight", n, *BASELINE))
    train.main(tiny_argv(cache, tmp_path / "full", n, "--stop-at", "3"))
    branched = train.main(tiny_argv(cache, tmp_path / "branch", n, *BASELINE,
                                    "--branch-from", str(tmp_path / "full" / "checkpoint.pt")))
    assert losses(tmp_path / "branch") == losses(tmp_path / "straight")[3:]
    assert all("cur" not in r and "pre" not in r for r in losses(tmp_path / "straight"))
    for (name, a), b in zip(straight.state_dict().items(), branched.state_dict().values()):
        assert torch.equal(a, b), name


def test_a_full_run_leaves_its_phase_1_state_to_branch_from(cache, tmp_path):
    """Without --stop-at, the run writes phase1.pt at phase 1's end, and the baseline branched
    from it is the one trained from scratch."""
    n = 6  # TINY: phase 1 is iterations 1-3
    train.main(tiny_argv(cache, tmp_path / "full", n))
    assert torch.load(tmp_path / "full" / train.PHASE1_NAME, weights_only=True)["iteration"] == 3
    straight = train.main(tiny_argv(cache, tmp_path / "straight", n, *BASELINE))
    branched = train.main(tiny_argv(cache, tmp_path / "branch", n, *BASELINE,
                                    "--branch-from", str(tmp_path / "full" / train.PHASE1_NAME)))
    for (name, a), b in zip(straight.state_dict().items(), branched.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("extra, phrase", [
    (["--set", "n_gaussians=64"], "n_gaussians"),  # not only phase 2's loss weights
    (["--seed", "4"], "--seed"),
])
def test_branching_from_another_run_is_refused(cache, finished_run, tmp_path, capsys, extra, phrase):
    argv = tiny_argv(cache, tmp_path / "b", 4, *BASELINE, "--branch-from", str(finished_run / "checkpoint.pt"))
    with pytest.raises(SystemExit) as stop:
        train.main(argv + extra)
    assert stop.value.code == 2 and phrase in capsys.readouterr().err


def test_branching_from_past_phase_1_is_refused(cache, finished_run, tmp_path, capsys):
    argv = tiny_argv(cache, tmp_path / "b", 4, *BASELINE, "--branch-from", str(finished_run / "checkpoint.pt"))
    with pytest.raises(SystemExit) as stop:
        train.main(argv)
    assert stop.value.code == 2 and "past phase 1" in capsys.readouterr().err


def test_load_checkpoint_restores_the_trained_model(finished_run):
    model, cfg, vocab, payload = train.load_checkpoint(finished_run / "checkpoint.pt")
    assert payload["iteration"] == cfg.iterations + cfg.foresight_iterations == 4 + PHASE3
    assert cfg.image_size == 16 and list(vocab.words) == payload["vocab"]
    config = json.loads((finished_run / "config.json").read_text())
    assert config["config"]["n_gaussians"] == 128 and config["args"]["seed"] == 3
    assert len(losses(finished_run)) == 4 + PHASE3


# ----------------------------------------------------------------------------------------------
# Data-parallel: two gloo processes end with the same parameters
# ----------------------------------------------------------------------------------------------

def ddp_worker(rank: int, world_size: int, port: int, argv: list[str], result_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world_size),
                      RANK=str(rank), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world_size))
    model = train.main(argv)
    torch.save(model.state_dict(), os.path.join(result_dir, f"rank{rank}.pt"))


def test_two_process_gloo_run_keeps_ranks_identical(cache, tmp_path):
    out = tmp_path / "ddp"
    mp.spawn(ddp_worker, args=(2, train.free_port(), tiny_argv(cache, out, 3, *NO_PHASE3), str(tmp_path)), nprocs=2)
    rank0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    saved = torch.load(out / "checkpoint.pt", weights_only=True)["model"]
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name
        assert torch.equal(rank0[name], saved[name]), name
    assert [r["iteration"] for r in losses(out)] == [1, 2, 3]


def test_processes_flag_runs_the_same_ranks_as_torchrun(cache, launched_run, tmp_path):
    """--processes 2 starts the two ranks itself: the same parameters as two ranks started
    with torchrun's environment (mp.spawn above), and main() returns the trained model. Phase 3
    runs once, in rank 0 under torchrun and in the launching process here (on both cores, so its
    f_predict may differ from rank 0's in the last bits)."""
    spawned = tmp_path / "spawned"
    mp.spawn(ddp_worker, args=(2, train.free_port(), tiny_argv(cache, spawned, 4), str(tmp_path)), nprocs=2)
    launched, model = launched_run
    want = torch.load(spawned / "checkpoint.pt", weights_only=True)["model"]
    got = torch.load(launched / "checkpoint.pt", weights_only=True)["model"]
    assert same_weights(want, got, f_predict=False)
    assert all(torch.equal(model[name], got[name]) for name in got)
    assert json.loads((launched / "config.json").read_text())["world_size"] == 2
    for run in (spawned, launched):
        assert [r["iteration"] for r in losses(run)] == [1, 2, 3, 4, 5, 6]
        assert [r["phase"] for r in losses(run)][-PHASE3:] == [3] * PHASE3


def ranks_stopped_by_ctrl_c(folder: Path, stop) -> dict:
    """Early work (conftest.py): a 16-iteration run of two ranks started by --processes 2 in a
    subprocess (making its own two demos), SIGINT to the launching process once it has logged an
    iteration, then the same command with --resume."""
    out, n = folder / "ranks", 16
    argv = [sys.executable, str(ROOT / "train.py"),
            *tiny_argv(folder / "demos", out, n, "--processes", "2", "--checkpoint-every", "1000")]
    log = folder / "output.txt"
    with log.open("w") as sink:
        run = subprocess.Popen(argv, cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
        logged = wait_or_stop(run, stop, 300, until=lambda: "\nit " in "\n" + log.read_text(), poll=0.05)
        if logged is None:  # still running: the first iteration is logged
            run.send_signal(signal.SIGINT)
            wait_or_stop(run, stop, 120)
    def iteration() -> int | None:
        checkpoint = out / "checkpoint.pt"
        return torch.load(checkpoint, weights_only=True)["iteration"] if checkpoint.exists() else None

    result = {"n": n, "returncode": run.returncode, "output": log.read_text(), "stopped": iteration()}
    result["resumed"] = run_until_stopped(argv + ["--resume"], stop, timeout=300)
    result["finished"] = iteration()
    return result


@pytest.mark.starts_early(body=ranks_stopped_by_ctrl_c, seconds=17)
def test_ctrl_c_stops_both_ranks_with_a_resumable_checkpoint(started):
    """SIGINT to the launching process reaches each rank once: they finish the iteration, write
    a checkpoint and exit 130; --resume then finishes the run."""
    n, output = started["n"], started["output"]
    assert started["returncode"] == train.EXIT_INTERRUPTED, output
    assert 1 <= started["stopped"] < n and "stopped at iteration" in output
    assert started["resumed"].returncode == 0, started["resumed"].stderr[-2000:]
    assert started["finished"] == n + PHASE3


def test_a_batch_that_does_not_split_over_the_processes_is_refused(cache, tmp_path, capsys):
    with pytest.raises(SystemExit):
        train.main(tiny_argv(cache, tmp_path / "odd", 2, "--processes", "2", "--set", "batch_size=3"))
    assert "does not split over 2 processes" in capsys.readouterr().err
    assert not (tmp_path / "odd").exists()


# ----------------------------------------------------------------------------------------------
# The script as a user runs it
# ----------------------------------------------------------------------------------------------

def test_subprocess_smoke_run_writes_checkpoint_config_and_metrics(cache, tmp_path, finished_run):
    out = tmp_path / "smoke"
    # CPU results are bitwise repeatable at the same thread count: give the fresh process the
    # count the in-process run had (earlier tests in the session may have changed it)
    threads = json.loads((finished_run / "config.json").read_text())["threads"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    run = subprocess.run([sys.executable, str(ROOT / "train.py"), *tiny_argv(cache, out, 4)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 0, run.stderr
    assert {p.name for p in out.iterdir()} == {train.CHECKPOINT_NAME, train.PHASE1_NAME, train.WEIGHTS_NAME,
                                               "config.json", "metrics.jsonl"}
    weights = torch.load(out / "weights.pt", weights_only=True)
    assert "optimizer" not in weights and weights["iteration"] == 4 + PHASE3
    model, _, _, _ = train.load_checkpoint(out / "weights.pt")  # what evaluate.py loads
    full, _, _, _ = train.load_checkpoint(out / "checkpoint.pt")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), full.state_dict().values()))
    assert "phase 2" in run.stdout and "it/s" in run.stdout and "ETA" in run.stdout
    assert json.loads((out / "config.json").read_text())["config"]["iterations"] == 4
    assert losses(out) == losses(finished_run)  # a fresh process repeats the in-process run bitwise


# ----------------------------------------------------------------------------------------------
# Bad input: a clear message, a non-zero exit, nothing overwritten
# ----------------------------------------------------------------------------------------------

def test_unknown_task_lists_the_valid_names(cache, tmp_path, capsys):
    argv = tiny_argv(cache, tmp_path / "out")
    argv[argv.index(TASK)] = "no_such_task"
    expect_refusal(argv, capsys, "no_such_task", *tasks.TASK_NAMES)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("processes", ["1", "2"])
def test_stop_at_ends_early_with_a_resumable_checkpoint_and_the_full_schedule(cache, tmp_path, processes, request):
    """--stop-at 2 of 4 iterations writes the checkpoint at 2 (exit 0) and runs no phase 3, in
    one process or from the launcher of two; --resume then finishes the 4-iteration run exactly
    as one uninterrupted run (finished_run, or launched_run for two)."""
    whole = request.getfixturevalue("finished_run") if processes == "1" else request.getfixturevalue("launched_run")[0]
    split = tmp_path / "split"
    train.main(tiny_argv(cache, split, 4, "--stop-at", "2", "--processes", processes))
    assert torch.load(split / "checkpoint.pt", weights_only=True)["iteration"] == 2
    assert [r["phase"] for r in losses(split)] == [1, 1]
    assert not (split / "weights.pt").exists()  # written only by a finished run
    train.main(tiny_argv(cache, split, 4, "--resume", "--processes", processes))
    assert losses(split) == losses(whole)


@pytest.mark.parametrize("processes", ["1", "2"])
def test_stop_at_the_end_of_phase_2_runs_no_phase_3(cache, tmp_path, processes):
    """--stop-at N of N iterations stops after phase 2 (what a baseline without a foresight needs),
    in one process or from the launcher of two: no phase-3 record, no weights.pt."""
    out = tmp_path / "out"
    train.main(tiny_argv(cache, out, 4, "--stop-at", "4", "--processes", processes))
    assert torch.load(out / "checkpoint.pt", weights_only=True)["iteration"] == 4
    assert [r["phase"] for r in losses(out)] == [1, 1, 2, 2] and not (out / "weights.pt").exists()


def test_resume_without_a_checkpoint_is_refused(cache, tmp_path, capsys):
    expect_refusal(tiny_argv(cache, tmp_path / "out", 4, "--resume"), capsys, "no checkpoint")
    assert not (tmp_path / "out").exists()


def test_corrupt_checkpoint_is_refused_and_left_alone(cache, tmp_path, capsys, finished_run):
    out = tmp_path / "out"
    out.mkdir()
    for p in finished_run.iterdir():
        (out / p.name).write_bytes(p.read_bytes())
    (out / "checkpoint.pt").write_bytes((finished_run / "checkpoint.pt").read_bytes()[:1000])  # truncated
    before = snapshot(out)
    expect_refusal(tiny_argv(cache, out, 4, "--resume"), capsys, "not a readable checkpoint")
    assert snapshot(out) == before
    with pytest.raises(ValueError):
        train.load_checkpoint(out / "checkpoint.pt")
    with pytest.raises(FileNotFoundError):
        train.load_checkpoint(out / "missing.pt")


@pytest.mark.parametrize("change, phrase", [(["--set", "n_gaussians=64"], "n_gaussians"),
                                            (["--seed", "4"], "--seed"),
                                            (["--iterations", "8"], "iterations")])
def test_resume_with_different_settings_is_refused(cache, finished_run, capsys, change, phrase):
    before = snapshot(finished_run)
    argv = tiny_argv(cache, finished_run, 4, "--resume")
    flag = change[0] if change[0] != "--set" else None
    if flag:  # replace the flag's value rather than repeating the flag
        argv[argv.index(flag) + 1] = change[1]
    else:
        argv += change
    expect_refusal(argv, capsys, "different settings", phrase)
    assert snapshot(finished_run) == before


def test_existing_run_is_not_overwritten_without_resume(cache, finished_run, capsys):
    before = snapshot(finished_run)
    expect_refusal(tiny_argv(cache, finished_run), capsys, "already exists", "--resume")
    assert snapshot(finished_run) == before


def test_empty_demo_folder_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(tasks, "generate_demos", lambda *args, **kwargs: {"kept": 0, "dropped": 2})
    (tmp_path / "cache" / TASK).mkdir(parents=True)
    expect_refusal(tiny_argv(tmp_path / "cache", tmp_path / "out"), capsys, "no train demos", TASK)
    assert not (tmp_path / "out").exists()


def copy_with_a_cut_demo(cache: Path, to: Path) -> tuple[Path, dict]:
    """A copy of the cache whose first training demo lost its second half; and that demo."""
    shutil.copytree(cache, to)
    path = Path(tasks.list_demos(str(to), [TASK], "train")[0])
    demo = tasks.load_demo(str(path))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path, demo


def test_a_cut_demo_in_the_cache_is_named_and_generated_again(cache, tmp_path, capsys):
    path, demo = copy_with_a_cut_demo(cache, tmp_path / "cache")
    train.main(tiny_argv(tmp_path / "cache", tmp_path / "out", 2, "--val-demos", "0"))
    assert f"{path} is not a readable demo (empty, cut short or not an .npz file); generating it again" \
        in capsys.readouterr().err
    assert all(np.array_equal(tasks.load_demo(str(path))[k], demo[k]) for k in tasks.DEMO_KEYS)


def test_a_broken_demo_that_is_not_generated_again_is_refused_naming_it(cache, tmp_path, capsys, monkeypatch):
    path, _ = copy_with_a_cut_demo(cache, tmp_path / "cache")
    monkeypatch.setattr(tasks, "generate_demos", lambda *args, **kwargs: {})
    err = expect_refusal(tiny_argv(tmp_path / "cache", tmp_path / "out", 2, "--val-demos", "0"), capsys,
                         f"train.py: error: {path} is not a readable demo", "delete it")
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_cache_at_other_sizes_is_refused(cache, tmp_path, capsys):
    argv = tiny_argv(cache, tmp_path / "out") + ["--set", "image_size=32"]
    expect_refusal(argv, capsys, "16x16", "--cache")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("item, phrase", [("no_such_field=1", "KEY one of"), ("n_gaussians=1.5", "expected int"),
                                          ("n_gaussians", "KEY=VALUE"),
                                          ("n_gaussians=-5", "n_gaussians must be a positive integer"),
                                          ("lr=NaN", "lr must be a finite number"),
                                          ("phase1_fraction=1.5", "phase1_fraction must lie in [0, 1]"),
                                          ("voxel_resolution=15", "voxel_resolution must be even")])
def test_bad_config_override_is_refused(cache, tmp_path, capsys, item, phrase):
    expect_refusal(tiny_argv(cache, tmp_path / "out") + ["--set", item], capsys, phrase)
    assert not (tmp_path / "out").exists()


def test_out_that_is_a_file_or_under_a_file_is_refused(cache, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me")
    for out in (blocker, blocker / "run"):
        expect_refusal(tiny_argv(cache, out), capsys, "is a file, not a folder")
    assert blocker.read_text() == "keep me"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message for a machine without CUDA")
def test_cuda_without_a_gpu_is_refused(cache, tmp_path, capsys):
    expect_refusal(tiny_argv(cache, tmp_path / "out") + ["--device", "cuda"], capsys, "cuda")
    assert not (tmp_path / "out").exists()


def test_train_step_clips_the_global_gradient_norm():
    """With grad_clip c, one SGD step moves the parameters by lr x c when the gradient is larger."""
    w = torch.nn.Parameter(torch.zeros(4))
    target = torch.tensor([30.0, 40.0, 0.0, 0.0])  # the gradient of -w.target is -target, norm 50
    opt = torch.optim.SGD([w], lr=0.1)
    train.train_step(lambda batch, phase: {"total": -(w * target).sum()}, opt, None, 1, 0.1, grad_clip=2.0)
    assert float(w.detach().norm()) == pytest.approx(0.1 * 2.0)
    train.train_step(lambda batch, phase: {"total": -(w * target).sum()}, opt, None, 1, 0.1)  # no clip
    assert float((w.detach() - torch.tensor([0.12, 0.16, 0, 0])).norm()) == pytest.approx(0.1 * 50.0)


def test_the_eta_counts_what_is_left_of_every_phase():
    cfg = train.sgf.Config(iterations=100, phase1_fraction=0.8, foresight_iterations=50)
    rates = {1: 1.0, 2: 3.0}
    assert train.eta_seconds(0, cfg, rates) == pytest.approx(80 * 1.0 + 20 * 3.0 + 50 * train.PHASE3_COST)
    assert train.eta_seconds(90, cfg, rates) == pytest.approx(10 * 3.0 + 50 * train.PHASE3_COST)
    assert train.eta_seconds(100, cfg, {1: 2.0}) == pytest.approx(50 * 2.0 * train.PHASE3_COST)
    assert train.eta_seconds(0, cfg, rates, stop_at=50) == pytest.approx(50 * 1.0)  # --stop-at: no phase 3
    assert train.eta_seconds(80, cfg, rates, stop_at=100) == pytest.approx(20 * 3.0)
    assert train.eta_seconds(0, cfg, rates, stop_at=500) == train.eta_seconds(0, cfg, rates)  # never reached
