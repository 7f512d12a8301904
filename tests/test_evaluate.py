"""evaluate.py: the detection metrics against brute force, the PNG writer against a decoder, and a
subprocess smoke run on a tiny checkpoint whose tables parse and which resumes without rerunning
episodes; missing and mismatched checkpoints stop with a message."""
from __future__ import annotations

import base64
import csv
import dataclasses
import itertools
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import evaluate
import sgf
import tasks
import train
from run_scripts import run_scripts, run_until_stopped, tiny_checkpoint_path, wait_or_stop

ROOT = Path(__file__).resolve().parent.parent
TASK = "open_drawer"


# ----------------------------------------------------------------------------------------------
# The label-free tau rule
# ----------------------------------------------------------------------------------------------

def test_choose_tau_is_the_quantile_of_d_over_clean_steps():
    steps = [{"d": float(d), "d_free": float(10 * d)} for d in range(101)]  # d = 0..100
    assert evaluate.choose_tau(steps, 0.95) == pytest.approx(95.0)
    assert evaluate.choose_tau(steps, 0.5, key="d_free") == pytest.approx(500.0)
    assert evaluate.choose_tau([], 0.95) == float("inf")  # no clean steps: never roll back


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=40), st.randoms(use_true_random=False))
def test_choose_tau_reads_no_failure_label(ds, rng):
    """The label-free rule: shuffled (or absent) failure labels give the same tau."""
    labels = [i % 3 == 0 for i in range(len(ds))]
    shuffled = list(labels)
    rng.shuffle(shuffled)
    with_labels = [{"d": d, "failure": y} for d, y in zip(ds, labels)]
    with_shuffled = [{"d": d, "failure": y} for d, y in zip(ds, shuffled)]
    without = [{"d": d} for d in ds]
    assert evaluate.choose_tau(with_labels, 0.9) == evaluate.choose_tau(with_shuffled, 0.9) == evaluate.choose_tau(without, 0.9)


def test_failure_ground_truth():
    assert tasks.step_failed({"events": [{"type": "slip"}]})
    assert tasks.step_failed({"events": [], "grasp_lost": True})
    assert tasks.step_failed({"events": [{"type": "pose_noise", "offset": [0.02, 0, 0]}]})
    assert not tasks.step_failed({"events": [{"type": "pose_noise", "offset": [0.002, 0, 0]}]})
    assert not tasks.step_failed({"events": [], "grasp_lost": False})


# ----------------------------------------------------------------------------------------------
# PNG
# ----------------------------------------------------------------------------------------------

def read_png(path: Path) -> np.ndarray:
    """Decode an 8-bit RGB, filter-0 PNG (what write_png writes), checking every chunk's CRC."""
    return decode_png(path.read_bytes())


def decode_png(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF, tag
        chunks[tag] = chunks.get(tag, b"") + body
        pos += 12 + length
    w, h, depth, color, _, _, _ = struct.unpack(">IIBBBBB", chunks[b"IHDR"])
    assert (depth, color) == (8, 2) and b"IEND" in chunks
    raw = zlib.decompress(chunks[b"IDAT"])
    assert len(raw) == h * (1 + 3 * w)
    rows = np.frombuffer(raw, np.uint8).reshape(h, 1 + 3 * w)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(h, w, 3)


def test_png_round_trip(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    tasks.write_png(str(tmp_path / "x.png"), image)
    np.testing.assert_array_equal(read_png(tmp_path / "x.png"), image)


# ----------------------------------------------------------------------------------------------
# The resume log, OUT/episodes.jsonl
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("cut, reported", [
    (lambda text: text[:-10], True),  # the last record cut inside
    (lambda text: text[:-1], False),  # a whole record whose newline was never written
    (lambda text: text + '{"key": "k', True),  # a fourth record cut just after it began
    (lambda text: text, False),  # nothing wrong
], ids=["cut inside a record", "newline missing", "cut after a record began", "intact"])
def test_a_cut_last_line_of_the_resume_log_is_dropped_once_and_appending_starts_a_fresh_line(
        cut, reported, tmp_path, capsys, monkeypatch):
    path = tmp_path / "episodes.jsonl"
    text = "".join(json.dumps({"key": f"k{i}", "success": True}) + "\n" for i in range(3))
    path.write_text(cut(text))
    done = evaluate.load_done(str(path))
    err = capsys.readouterr().err
    assert (f"{path}: dropped its last line" in err) == reported and len(err.splitlines()) == int(reported)

    monkeypatch.setattr(evaluate, "run_episode", lambda job: {"key": job["key"], "success": False})
    jobs = [{"key": f"k{i}", "phase": "test"} for i in range(4)]
    evaluate.run_jobs(jobs, evaluate.Args(workers=1), str(path), done)
    keys = [json.loads(line)["key"] for line in path.read_text().splitlines()]  # every line parses
    assert sorted(keys) == ["k0", "k1", "k2", "k3"]  # each episode once: only the lost one ran again
    capsys.readouterr()
    assert set(evaluate.load_done(str(path))) == {"k0", "k1", "k2", "k3"} and capsys.readouterr().err == ""


def test_an_unreadable_line_inside_the_resume_log_is_reported_and_skipped(tmp_path, capsys):
    path = tmp_path / "episodes.jsonl"
    path.write_text('{"key": "k0"}\nnot json\n{"key": "k2"}\n')
    assert set(evaluate.load_done(str(path))) == {"k0", "k2"}
    assert capsys.readouterr().err.strip() == f"{path}: skipped unreadable line(s) 2 (those episodes run again)"


# ----------------------------------------------------------------------------------------------
# The script on a tiny checkpoint
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> Path:
    return tiny_checkpoint  # trained on TASK


def evaluate_until_stopped(stop, *argv: str) -> subprocess.CompletedProcess:
    """run_evaluate for a test's early work (conftest.py's starts_early): killed if the session ends."""
    return run_until_stopped([sys.executable, str(ROOT / "evaluate.py"), *argv], stop)


def run_evaluate(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "evaluate.py"), *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


def parse_markdown_tables(text: str) -> list:
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            current.append([c.strip() for c in line.strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def smoke_runs(folder: Path, stop) -> dict:
    """The smoke run and the same command again (early work: conftest.py's starts_early)."""
    out = folder / "eval"
    argv = ["--checkpoint", str(tiny_checkpoint_path()), "--tasks", TASK, "--episodes", "1", "--seeds", "0,1",
            "--set", "val_episodes=1", "--set", "sweep=auto", "--set", "sweep_episodes=1", "--perturbations", "light_color",
            "--set", "perturbation_episodes=1", "--slip-prob", "0.5", "--set", "pose_noise=0.05",
            "--workers", "1", "--out", str(out)]
    first = evaluate_until_stopped(stop, *argv)
    episodes = (out / "episodes.jsonl").read_text().splitlines() if first.returncode == 0 else []
    return {"out": out, "first": first, "episodes": episodes,
            "second": evaluate_until_stopped(stop, *argv) if first.returncode == 0 else None}


@pytest.mark.starts_early(body=smoke_runs, seconds=35)
def test_smoke_run_writes_tables_and_resumes(started):
    out, first = started["out"], started["first"]
    assert first.returncode == 0, first.stderr[-2000:]

    tables = parse_markdown_tables((out / "results.md").read_text())
    assert len(tables) == 4  # Table 1, Table 3, Table 5, Table 4 (no detection table: studies/failure_detection.py)
    for table in tables:
        assert len(table) >= 3 and all(len(row) == len(table[0]) for row in table)
        assert set(table[1]) == {"---"}
    table1 = tables[0]
    run = ["off", "on", "oracle"]  # with failures injected, the simulator's truth as d is a row too
    assert [row[0] for row in table1[2:]] == run
    for row in table1[2:]:
        assert 0.0 <= float(row[1]) <= 100.0

    rows = list(csv.DictReader(open(out / "results.csv")))
    t1 = [r for r in rows if r["table"] == "1"]
    assert {(r["condition"], r["seed"]) for r in t1} == {(c, s) for c in run for s in ("0", "1")}
    assert all(0.0 <= float(r["success"]) <= 100.0 for r in t1)
    assert len([r for r in rows if r["table"] == "5"]) == 6  # six taus x the one row with correction

    assert not list(out.glob("*.svg")) and not list(out.glob("*.png"))  # figures are studies/figures.py's
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for c in ("on", "oracle"):  # how often each corrected row fired
        runs = [r for r in records if r["phase"] == "test" and r["condition"] == c]
        assert (f"`{c}` rolled back {sum(r['rollbacks'] for r in runs)} times in {len(runs)} test episodes"
                in (out / "results.md").read_text())
    assert "## Figures" not in (out / "results.md").read_text()

    episodes = started["episodes"]  # as the first run left them
    # validation (the learned policy, clean, no correction), test (three conditions x two seeds), the
    # sweep (six taus x the corrected condition) and the perturbation (off and on)
    assert len(episodes) == 1 + 3 * 2 + 6 + 2
    val = [json.loads(line) for line in episodes if json.loads(line)["phase"] == "val"]
    assert [r["condition"] for r in val] == ["off"] and "|0.0|0.0|0.0|" in val[0]["key"]  # no injection
    second = started["second"]
    assert second.returncode == 0, second.stderr[-2000:]
    assert (out / "episodes.jsonl").read_text().splitlines() == episodes  # nothing was run again


def interrupted_run(folder: Path, stop_session, signal_name: str) -> dict:
    """evaluate.py stopped by `signal_name` once it recorded an episode, then (after Ctrl-C) the
    same command again; early work (conftest.py's starts_early)."""
    out = folder / "eval"
    log = out / "episodes.jsonl"
    argv = [sys.executable, str(ROOT / "evaluate.py"), "--checkpoint", str(tiny_checkpoint_path()), "--tasks", TASK,
            "--episodes", "6", "--seeds", "0", "--self-correction", "off", "--set", "val_episodes=0", "--set", "sweep=none",
            "--perturbations", "none", "--workers", "2", "--out", str(out)]
    run = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    result = {"log": log, "recorded": False, "waited": math.inf, "returncode": None, "err": ""}
    try:
        recorded = lambda: log.exists() and "\n" in log.read_text()  # noqa: E731
        result["recorded"] = wait_or_stop(run, stop_session, timeout=120, until=recorded, poll=0.05) is None
        if result["recorded"]:
            if signal_name == "Ctrl-C":
                os.killpg(run.pid, signal.SIGINT)
            else:
                run.send_signal(signal.SIGTERM)
            sent = time.monotonic()
            _, result["err"] = run.communicate(timeout=10)
            result["waited"] = time.monotonic() - sent
    except subprocess.TimeoutExpired:
        pass
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.communicate()
    result["returncode"] = run.returncode
    result["kept"] = log.read_text().splitlines() if log.exists() else []
    if signal_name == "Ctrl-C" and result["returncode"] == 130:
        result["again"] = run_until_stopped(argv, stop_session, timeout=300)
        result["lines"] = log.read_text().splitlines()
    return result


def interrupted_by_ctrl_c(folder: Path, stop) -> dict:
    return interrupted_run(folder, stop, "Ctrl-C")


def interrupted_by_sigterm(folder: Path, stop) -> dict:
    return interrupted_run(folder, stop, "SIGTERM")


def check_interrupted_run(started: dict, signal_name: str) -> None:
    """Ctrl-C in a terminal reaches evaluate.py and its workers (one process group); SIGTERM (kill,
    a scheduler) reaches evaluate.py alone. Either way: the running episodes are cancelled, no
    traceback, one line saying how to go on, exit 130 at once; the rerun runs only what is left."""
    err, log = started["err"], started["log"]
    assert started["recorded"], "the run ended before it recorded an episode"
    assert started["returncode"] == 130 and started["waited"] < 10, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-2000:]
    assert err.strip().splitlines()[-1] == (f"interrupted: every finished episode is kept in {log}; "
                                            f"the same command continues from there")
    kept = started["kept"]
    assert 1 <= len(kept) < 6  # the finished ones, and not the rest of the queue
    if signal_name == "Ctrl-C":
        again, lines = started["again"], started["lines"]
        assert again.returncode == 0, again.stderr[-2000:]
        assert lines[:len(kept)] == kept and len({json.loads(line)["key"] for line in lines}) == len(lines) == 6


@pytest.mark.starts_early(body=interrupted_by_ctrl_c, seconds=25)
def test_an_interrupted_run_keeps_its_episodes_exits_130_and_the_same_command_resumes_ctrl_c(started):
    check_interrupted_run(started, "Ctrl-C")


@pytest.mark.starts_early(body=interrupted_by_sigterm, seconds=8)
def test_an_interrupted_run_keeps_its_episodes_exits_130_and_the_same_command_resumes_sigterm(started):
    check_interrupted_run(started, "SIGTERM")


@pytest.fixture(scope="module")
def refused(checkpoint, tmp_path_factory) -> dict:
    """{case: (the returncode, stdout and stderr of `python evaluate.py ...`, its --out)} for a
    missing, a corrupt and a mismatched checkpoint and an unknown task, all in one interpreter."""
    tmp = tmp_path_factory.mktemp("refused")
    (tmp / "bad.pt").write_bytes(b"not a checkpoint")
    payload = torch.load(checkpoint, weights_only=True)
    payload["config"]["latent_dim"] = 48  # the weights no longer fit the model this config builds
    torch.save(payload, tmp / "other.pt")
    cases = {"missing": ["--checkpoint", str(tmp / "nope.pt"), "--tasks", TASK],
             "corrupt": ["--checkpoint", str(tmp / "bad.pt"), "--tasks", TASK],
             "mismatched": ["--checkpoint", str(tmp / "other.pt"), "--tasks", TASK],
             "unknown task": ["--checkpoint", str(checkpoint), "--tasks", "fly_to_the_moon"]}
    outs = {case: tmp / case.replace(" ", "_") / "e" for case in cases}
    runs = run_scripts([["evaluate.py", *argv, "--out", str(outs[case])] for case, argv in cases.items()],
                       tmp / "runs.json")
    return {case: (run, outs[case]) for case, run in zip(cases, runs)}


def test_missing_checkpoint_is_a_clear_error(refused):
    r, out = refused["missing"]
    assert r["returncode"] != 0
    assert "does not exist" in r["stderr"]
    assert not out.exists()


def test_corrupt_checkpoint_is_a_clear_error(refused):
    r, _ = refused["corrupt"]
    assert r["returncode"] != 0
    assert "cannot use checkpoint" in r["stderr"]


def test_mismatched_checkpoint_is_a_clear_error(refused):
    r, _ = refused["mismatched"]
    assert r["returncode"] != 0
    assert "does not match" in r["stderr"]


def test_unknown_task_is_a_clear_error(refused):
    r, _ = refused["unknown task"]
    assert r["returncode"] != 0
    assert "unknown task" in r["stderr"] and "open_drawer" in r["stderr"]


def test_on_off_flags_alone_mean_on_and_garbage_is_refused(capsys):
    assert evaluate.parse_args(["--quick"]).quick is True
    assert evaluate.parse_args(["--quick", "off"]).quick is False
    with pytest.raises(SystemExit) as e:
        evaluate.parse_args(["--quick", "maybe"])
    assert e.value.code == 2 and "expected on or off" in capsys.readouterr().err


@pytest.mark.parametrize("argv, phrase", [
    (["--seeds", "a,b"], "--seeds must be"), (["--seeds", ""], "--seeds must be"),
    (["--tau", "-1"], "--tau must be"), (["--tau", "nan"], "--tau must be"),
    (["--episodes", "0"], "--episodes must be at least 1"), (["--episodes", "-3"], "--episodes must be at least 1"),
    (["--slip-prob", "2"], "--slip-prob is a probability"), (["--perturbations", "bogus"], "unknown bogus"),
    (["--set", "budget_factor=0"], "--set budget_factor= must be positive"), (["--workers", "0"], "--workers must be"),
    (["--tasks", "nope"], "unknown task(s) nope"), (["--set", "tau_quantile=1.5"], "--set tau_quantile="),
    (["--set", "nope=1"], "expected NAME=VALUE with NAME one of sweep,"), (["--set", "val_episodes"], "NAME=VALUE"),
    (["--set", "val_episodes=x"], "val_episodes takes a int, got 'x'"), (["--detector", "x"], "--detector"),
    (["--baselines", "peract"], "expected NAME=CHECKPOINT"), (["--baselines", "p=/no/such.pt"], "does not exist"),
    (["--baselines", "expert=README.md"], "reserved"), (["--baselines", "a=README.md,a=README.md"], "given twice"),
])
def test_bad_arguments_get_one_error_line_and_exit_2(argv, phrase, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.parse_args(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and phrase in err and "Traceback" not in err


def test_out_that_is_a_file_is_refused_before_anything_is_written(tmp_path, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("keep me")
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--out", str(blocker / "eval")])
    assert "is a file, not a folder" in capsys.readouterr().err and blocker.read_text() == "keep me"


def test_the_default_protocol_is_the_papers_but_for_the_detector():
    """The paper's protocol: no failure injection, 25 test episodes x 3 seeds, the learned policy
    with and without self-correction, rollback noise 1 mm; on the committed reference run. Not the
    paper's: the detector (object_outlier_distance rather than Eq. 8) on the scene without the
    robot, tau by the label-free rule on clean validation steps (their 95 % quantile, but for ties)."""
    a = evaluate.parse_args([])
    assert (a.slip_prob, a.disturbance_prob, a.pose_noise) == (0.0, 0.0, 0.0)
    assert (a.episodes, a.seeds, a.self_correction) == (25, "0,1,2", "both")
    assert a.checkpoint == "reference/weights.pt" and (ROOT / a.checkpoint).is_file()
    assert (a.detector, evaluate.IGNORE_ROBOT, a.tau, a.tau_quantile) == ("object-outliers", True, None, 0.95)
    assert a.val_episodes > 0 and sgf.Config().rollback_noise == 0.001


def baselines_run(folder: Path, stop) -> dict:
    checkpoint, out = tiny_checkpoint_path(), folder / "eval"
    first = evaluate_until_stopped(stop, "--checkpoint", str(checkpoint), "--baselines", f"peract={checkpoint}",
                                   "--tasks", f"{TASK},{tasks.TABLE2_TASK_NAMES[1]}", "--episodes", "1", "--seeds", "0",
                                   "--set", "val_episodes=0", "--tau", "0.1", "--set", "sweep=none", "--perturbations",
                                   "light_color", "--set", "perturbation_episodes=1", "--set", "injected_episodes=0",
                                   "--workers", "1",
                                   "--out", str(out))
    return {"out": out, "checkpoint": checkpoint, "first": first}


@pytest.mark.starts_early(body=baselines_run, seconds=9)
def test_baselines_are_rows_of_tables_1_2_3_and_4(started):
    """A second checkpoint given as a baseline runs without self-correction beside the main
    conditions, in Table 1, Table 2 (a task of HiveFormer's six gets a table of its own), Table 3
    and every Table 4 cell, including the unperturbed one; and a run left at the default protocol
    injects no failure into any episode."""
    out, checkpoint, first = started["out"], started["checkpoint"], started["first"]
    second = tasks.TABLE2_TASK_NAMES[1]
    assert first.returncode == 0, first.stderr[-2000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    # run with the default injection: no step of any episode saw a slip, a disturbance or pose noise
    assert sum(len(r["steps"]) for r in records) > 0
    assert not [e for r in records for step in r["steps"] for e in step["events"]]
    by_phase = {(r["phase"], r["condition"]) for r in records}
    assert {("test", "off"), ("test", "on"), ("test", "peract-off"), ("perturb", "off"), ("perturb", "on"),
            ("perturb", "peract-off")} <= by_phase
    text = (out / "results.md").read_text()
    assert "## Table 1:" in text and "## Table 2:" in text
    assert f"`peract-off`: the baseline checkpoint {checkpoint} without self-correction" in text  # the legend
    assert "Failure detection" not in text and "AUROC" not in text  # not the protocol's (studies/failure_detection.py)
    tables = parse_markdown_tables(text)
    table1, table2, table3, table4 = tables[0], tables[1], tables[2], tables[-1]
    assert table1[0][1:-1] == [TASK.replace("_", " ")] and table2[0][1:-1] == [second.replace("_", " ")]
    for table in (table1, table2, table3):
        assert [r[0] for r in table[2:]] == ["off", "on", "peract-off"]
    assert f"{TASK} (peract-off)" in table4[0] and table4[2][0].startswith("none") and table4[3][0] == "light_color"
    assert f"{second} (" not in " ".join(table4[0])  # Table 4 is the paper's two tasks only
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert {(r["table"], r["task"]) for r in rows if r["table"] in ("1", "2")} == {("1", TASK), ("2", second)}


def test_quick_runs_table_1s_protocol_with_fewer_episodes_and_keeps_what_the_command_line_says():
    full, quick = evaluate.parse_args([]), evaluate.parse_args(["--quick"])
    assert quick.episodes < full.episodes and quick.val_episodes < full.val_episodes
    assert (quick.sweep, quick.perturbations, quick.injected_episodes) == ("none", "none", 0)
    same = {k for k in dataclasses.asdict(full) if k not in evaluate.QUICK and k not in ("quick", "out")}
    assert {k: getattr(quick, k) for k in same} == {k: getattr(full, k) for k in same}  # the paper's clean protocol
    assert quick.out == full.out + "_quick"  # the full protocol's report is not overwritten
    given = evaluate.parse_args(["--quick", "--episodes", "5", "--perturbations", "light_color", "--out", "x"])
    assert (given.episodes, given.perturbations, given.out) == (5, "light_color", "x")


def test_ctrl_c_while_evaluate_starts_prints_one_line_and_exits_130():
    """A Ctrl-C during the imports (torch, pybullet: seconds on a cold machine) gives one line,
    not a traceback. The interrupt is made to land in `import torch` itself: the script runs
    with __import__ wrapped to raise KeyboardInterrupt there, as SIGINT would."""
    code = ("import builtins, runpy, sys\n"
            "real = builtins.__import__\n"
            "def interrupted(name, *args, **kwargs):\n"
            "    if name == 'torch':\n"
            "        raise KeyboardInterrupt\n"
            "    return real(name, *args, **kwargs)\n"
            "builtins.__import__ = interrupted\n"
            "sys.argv = ['evaluate.py', '--help']\n"
            "runpy.run_path('evaluate.py', run_name='__main__')\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 130, (run.stdout[-500:], run.stderr[-2000:])
    assert "Traceback" not in run.stderr and run.stderr.strip() == "interrupted while starting: nothing was run"
    assert "usage" not in run.stdout  # it stopped before parsing the arguments


def test_only_runs_with_injected_failures_log_every_detector(tmp_path):
    """The detection table scores four detectors on the test steps of runs with injected
    failures, thresholds from the validation steps: those jobs compute all four; the clean
    protocol's test jobs (no label to score) compute Algorithm 1's d alone."""
    clean = evaluate.parse_args(["--out", str(tmp_path)])
    injected = evaluate.parse_args(["--out", str(tmp_path), "--slip-prob", "0.3"])
    for args, want in ((clean, False), (injected, True)):
        test = evaluate.make_jobs("test", ["open_drawer"], [0], 1, ["off", "on"], 0.1, args)
        val = evaluate.make_jobs("val", ["open_drawer"], [0], 1, ["expert-off"], None, args, injection=evaluate.CLEAN)
        assert [j["every_detector"] for j in test] == [want, want] and val[0]["every_detector"]


@pytest.mark.parametrize("tau, copied", [(math.inf, True), (-1.0, False)])
def test_an_off_episode_is_its_on_twin_when_the_twin_never_rolled_back(checkpoint, tmp_path, tau, copied):
    """run_jobs does not run an 'off' episode again when its 'on' twin (same episode) never rolled
    back: the copy equals what running it gives, but for its key, condition and wall time. A twin
    that rolled back leaves the 'off' episode to run for real."""
    args = evaluate.parse_args(["--checkpoint", str(checkpoint), "--workers", "1", "--out", str(tmp_path / "e")])
    jobs = evaluate.make_jobs("test", [TASK], [0], 1, ["off", "on"], tau, args)
    done = {}
    results = {r["condition"]: r for r in evaluate.run_jobs(jobs, args, str(tmp_path / "episodes.jsonl"), done)}
    assert set(results) == {"off", "on"} and set(done) == {j["key"] for j in jobs}
    assert (results["on"]["rollbacks"] == 0) == copied
    assert ("repeats" in results["off"]) == copied
    if copied:
        assert results["off"]["repeats"] == results["on"]["key"]
        real = evaluate.run_episode(next(j for j in jobs if j["condition"] == "off"))
        drop = {"repeats", "wall_s"}
        assert {k: v for k, v in results["off"].items() if k not in drop} == {k: v for k, v in real.items() if k != "wall_s"}
    lines = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["key"] for r in lines) == sorted(done)  # the copy is kept for a resumed run too


def test_the_action_adapters_go_both_ways_and_the_budget_rounds_up():
    """train.policy_action makes a simulator Action the policy's batch of one (decode's shapes and
    dtypes); train.env_action gives the Action back. tasks.key_pose_budget: factor x the expert's
    key poses, rounded up, at least one."""
    a = tasks.Action(position=np.array([0.4, -0.1, 0.2]), quaternion=np.array(tasks.top_down(0.3)),
                     gripper_open=False, avoid_collisions=True)
    batch = train.policy_action(a)
    assert [tuple(batch[k].shape) for k in ("position", "quaternion", "gripper_open", "avoid_collisions")] == [
        (1, 3), (1, 4), (1,), (1,)]
    assert batch["position"].dtype == torch.float32 and batch["gripper_open"].tolist() == [0.0]
    back = train.env_action(batch)
    np.testing.assert_allclose(back.position, a.position, atol=1e-7)
    np.testing.assert_allclose(back.quaternion, a.quaternion, atol=1e-7)
    assert (back.gripper_open, back.avoid_collisions) == (False, True)
    assert train.env_action(train.policy_action(a._replace(gripper_open=True))).gripper_open
    assert [tasks.key_pose_budget(f, n) for f, n in ((3.0, 4), (2.5, 3), (0.1, 2), (3.0, 0))] == [12, 8, 1, 1]


def key_of(condition: str, tau) -> str:
    """The key of a hand-made job: test episode 0 of TASK, seed 0, clean, with `condition` and `tau`."""
    return evaluate.JobKey("test", condition, TASK, 0, 0, tau, None, 0.0, 0.0, 0.0, 3.0, True, "object-outliers",
                           "0123456789ab", "test").text()


def test_a_jobs_key_reads_back_as_what_the_job_ran(tmp_path):
    """make_jobs writes each job's key with JobKey.text; JobKey.parse gives back the job's own fields,
    and a study's mark (policy-labels) survives the round trip."""
    args = evaluate.parse_args(["--out", str(tmp_path), "--slip-prob", "0.3", "--set", "budget_factor=2"])
    jobs = evaluate.make_jobs("sweep", [TASK], [1], 2, ["off", "on"], 0.25, args, perturbation="distractor")
    for job in jobs:
        key = evaluate.JobKey.parse(job["key"])
        assert key.text() == job["key"]
        assert (key.phase, key.condition, key.task, key.seed, key.episode, key.perturbation) == (
            "sweep", job["condition"], TASK, 1, job["episode"], "distractor")
        assert key.tau == (0.25 if job["condition"] == "on" else None)
        assert (key.slip_prob, key.pose_noise, key.disturbance_prob, key.budget_factor) == (0.3, 0.0, 0.0, 2.0)
        assert key.checkpoint == evaluate.checkpoint_id(args.checkpoint) and key.split == "test" and key.study == ""
        marked = dataclasses.replace(key, study="policy-labels").text()
        assert marked == job["key"] + "|policy-labels" and evaluate.JobKey.parse(marked).study == "policy-labels"
    with pytest.raises(ValueError):
        evaluate.JobKey.parse("test|on|open_drawer")


@pytest.mark.parametrize("rollbacks", [0, 1])
def test_an_off_job_whose_twin_finished_in_an_earlier_run_is_copied_or_run_now(rollbacks, tmp_path, monkeypatch):
    """A resumed run: the 'on' twin is in the log already. Without a rollback the 'off' job is its
    copy and nothing runs; with one, the 'off' job runs (and only it)."""
    ran = []
    monkeypatch.setattr(evaluate, "run_episode", lambda job: ran.append(job["key"]) or {**job, "rollbacks": 0})
    jobs = [{"key": key_of(c, tau), "phase": "test", "condition": c, "tau": tau}
            for c, tau in (("off", None), ("on", 0.5))]
    off, on = jobs
    done = {on["key"]: {**on, "rollbacks": rollbacks, "steps": []}}
    results = evaluate.run_jobs(jobs, evaluate.Args(workers=1), str(tmp_path / "episodes.jsonl"), done)
    assert sorted(r["key"] for r in results) == sorted(j["key"] for j in jobs) == sorted(done)
    copy = next(r for r in results if r["key"] == off["key"])
    assert ran == ([] if rollbacks == 0 else [off["key"]])
    assert copy.get("repeats") == (on["key"] if rollbacks == 0 else None)


@pytest.mark.parametrize("disturbance, copied", [(0.0, True), (1.0, False)])
def test_an_oracle_episode_is_the_off_one_when_no_step_of_it_failed(checkpoint, tmp_path, disturbance, copied):
    """The simulator's truth as d rolls back only after a failed step: where the 'off' episode
    had none, run_jobs does not run the 'oracle' one, and the copy (d 0 at every step) equals
    what running it gives, but for its wall time. A nudge after every step (a failure each) makes
    it run for real."""
    args = evaluate.parse_args(["--checkpoint", str(checkpoint), "--workers", "1", "--out", str(tmp_path / "e"),
                                "--disturbance-prob", str(disturbance)])
    jobs = evaluate.make_jobs("test", [TASK], [0], 1, ["off", "on", "oracle"], math.inf, args)
    done = {}
    results = {r["condition"]: r for r in evaluate.run_jobs(jobs, args, str(tmp_path / "episodes.jsonl"), done)}
    assert set(results) == {"off", "on", "oracle"} and set(done) == {j["key"] for j in jobs}
    assert (not any(s["failure"] for s in results["off"]["steps"])) == copied
    assert ("repeats" in results["oracle"]) == copied
    if copied:
        assert results["oracle"]["repeats"] == results["on"]["key"]  # 'off' is a copy of 'on' too (tau inf)
        real = evaluate.run_episode(next(j for j in jobs if j["condition"] == "oracle"))
        assert [s["d"] for s in real["steps"]] == [0.0] * len(real["steps"])
        assert ({k: v for k, v in results["oracle"].items() if k not in ("repeats", "wall_s")}
                == {k: v for k, v in real.items() if k != "wall_s"})
    else:
        assert results["oracle"]["rollbacks"] > 0


@pytest.mark.parametrize("failed", [False, True])
def test_a_resumed_run_copies_down_the_chain_on_off_oracle(failed, tmp_path, monkeypatch):
    """A resumed run with only the 'on' episode in the log (no rollback): 'off' is its copy and
    'oracle' the copy of that, nothing runs; where a step of it failed, 'oracle' runs (and only it)."""
    ran = []
    monkeypatch.setattr(evaluate, "run_episode", lambda job: ran.append(job["key"]) or {**job, "rollbacks": 1,
                                                                                        "steps": []})
    jobs = [{"key": key_of(c, tau), "phase": "test", "condition": c, "tau": tau}
            for c, tau in (("off", None), ("on", 0.5), ("oracle", None))]
    off, on, oracle = jobs
    steps = [{"d": 0.1, "failure": False}, {"d": 0.7, "failure": failed}]
    done = {on["key"]: {**on, "rollbacks": 0, "steps": steps}}
    results = {r["key"]: r for r in evaluate.run_jobs(jobs, evaluate.Args(workers=1), str(tmp_path / "episodes.jsonl"),
                                                      done)}
    assert sorted(results) == sorted(j["key"] for j in jobs) == sorted(done)
    assert results[off["key"]]["repeats"] == on["key"] and results[off["key"]]["steps"] == steps
    assert ran == ([oracle["key"]] if failed else [])
    if not failed:
        assert results[oracle["key"]]["repeats"] == on["key"] and results[oracle["key"]]["condition"] == "oracle"
        assert [s["d"] for s in results[oracle["key"]]["steps"]] == [0.0, 0.0]


@pytest.mark.parametrize("tau, copied", [(1e9, True), (-1.0, False)])
def test_a_swept_episode_whose_off_twin_never_saw_d_above_tau_is_that_episode(checkpoint, tmp_path, tau, copied):
    """Table 5's sweep does not run an 'on' episode at tau whose 'off' twin (the same test
    episode) kept d <= tau at every step: the copy equals what running it gives, but for its
    wall time. A twin that saw d above tau leaves the episode to run."""
    args = evaluate.parse_args(["--checkpoint", str(checkpoint), "--workers", "1", "--out", str(tmp_path / "e")])
    path, done = str(tmp_path / "episodes.jsonl"), {}
    runs = evaluate.run_jobs(evaluate.make_jobs("test", [TASK], [0], 1, ["off"], tau, args), args, path, done)
    swept = evaluate.make_jobs("sweep", [TASK], [0], 1, ["on"], tau, args)
    copies = evaluate.copy_unfired(swept, runs, path, done)
    assert len(copies) == int(copied) and (swept[0]["key"] in done) == copied
    if copied:
        real = evaluate.run_episode(swept[0])
        assert copies[0]["repeats"] == runs[0]["key"]
        assert ({k: v for k, v in copies[0].items() if k not in ("repeats", "wall_s")}
                == {k: v for k, v in real.items() if k != "wall_s"})



def test_a_swept_episode_at_the_tests_tau_is_the_test_episode(checkpoint, tmp_path):
    """The sweep's point at the chosen tau reuses the test's 'on' episode; so does a tau that
    decides every one of its steps alike (no d between the two taus), and the copy equals what
    running it gives. At a tau that decides a step otherwise (and with an 'off' twin that saw d
    above it), the episode runs."""
    args = evaluate.parse_args(["--checkpoint", str(checkpoint), "--workers", "1", "--out", str(tmp_path / "e")])
    path, done = str(tmp_path / "episodes.jsonl"), {}
    runs = evaluate.run_jobs(evaluate.make_jobs("test", [TASK], [0], 1, ["off", "on"], -1.0, args), args, path, done)
    on = next(r for r in runs if r["condition"] == "on")
    copies = evaluate.copy_unfired(evaluate.make_jobs("sweep", [TASK], [0], 1, ["on"], -1.0, args), runs, path, done)
    assert [c["repeats"] for c in copies] == [on["key"]] and copies[0]["rollbacks"] == on["rollbacks"] > 0
    alike = evaluate.make_jobs("sweep", [TASK], [0], 1, ["on"], -0.5, args)  # every d >= 0 > -0.5 > -1
    copies = evaluate.copy_unfired(alike, runs, path, done)
    assert [c["repeats"] for c in copies] == [on["key"]]
    real = evaluate.run_episode(alike[0])
    assert ({k: v for k, v in copies[0].items() if k not in ("repeats", "wall_s")}
            == {k: v for k, v in real.items() if k != "wall_s"})
    off = next(r for r in runs if r["condition"] == "off")
    # at the 'on' run's smallest d its step no longer rolls back, and the 'off' twin saw a d above it
    smallest = min(s["d"] for s in on["steps"])
    assert smallest < max(s["d"] for s in off["steps"])
    assert evaluate.copy_unfired(evaluate.make_jobs("sweep", [TASK], [0], 1, ["on"], smallest, args), runs, path,
                                 done) == []


def test_table_5s_automatic_taus_of_a_share_stop_at_1_and_eq_8s_do_not():
    share = evaluate.parse_args(["--detector", "object-outliers"])
    assert evaluate.sweep_taus(share, 0.8) == pytest.approx([0.4, 0.6, 0.8, 1.0])
    assert evaluate.sweep_taus(share, 0.1) == pytest.approx([0.05, 0.075, 0.1, 0.15, 0.2, 0.3])
    assert evaluate.sweep_taus(evaluate.parse_args(["--detector", "eq8"]), 0.8) == pytest.approx(
        [0.4, 0.6, 0.8, 1.2, 1.6, 2.4])
    assert evaluate.sweep_taus(evaluate.parse_args(["--set", "sweep=0.5,2"]), 0.8) == [0.5, 2.0]


def test_mean_and_error_by_hand():
    assert evaluate.mean_and_error([True, False, True, True]) == pytest.approx((75.0, 50.0 / 2))  # std 0.5, n 4
    assert evaluate.mean_and_error([True]) == (100.0, 0.0)


def test_the_average_column_is_the_mean_over_tasks_and_seeds_the_std_over_seeds_and_the_best_seed():
    """Two tasks x three seeds by hand: task a succeeds in 50, 100 and 50 % of its episodes per
    seed, task b in 20, 40 and 20 %, so the per-seed averages are 35, 70 and 35 and the column
    reads their mean 46.7, their (population) std 16.5 and the best seed 70."""
    outcomes = {("a", 0): [1, 0], ("a", 1): [1], ("a", 2): [0, 1],
                ("b", 0): [0, 0, 0, 0, 1], ("b", 1): [1, 1, 0, 0, 0], ("b", 2): [0, 1, 0, 0, 0]}
    episodes = [{"condition": "on", "task": task, "seed": seed, "success": bool(x)}
                for (task, seed), xs in outcomes.items() for x in xs]
    episodes.append({"condition": "off", "task": "a", "seed": 0, "success": True})  # another row's episode
    table = evaluate.success_by(episodes, "on", ["a", "b"], [0, 1, 2])
    assert table == {"a": [50.0, 100.0, 50.0], "b": [20.0, 40.0, 20.0]}
    mean, std, best = evaluate.average_row(table)
    assert mean == pytest.approx(140.0 / 3) and best == 70.0
    assert std == pytest.approx(math.sqrt(((35 - 140 / 3) ** 2 * 2 + (70 - 140 / 3) ** 2) / 3))
